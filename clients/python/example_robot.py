#!/usr/bin/env python3
"""A minimal robot loop against a hint-server: plan, "execute" the first action, pass the plan
back as the warm start, repeat. A real robot would grab its camera frame and odometry here; this
example sends a synthetic image so it runs anywhere.

    python3 clients/python/example_robot.py --server localhost:50051 --ca certs/ca.pem \
        --token-file robot-1.token --robot jackal --steps 5
    python3 clients/python/example_robot.py --server 127.0.0.1:50051   # a server run --insecure
"""
import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from hint_client import PlannerClient  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", default="127.0.0.1:50051")
    ap.add_argument("--robot", default="jackal")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--ca", help="CA certificate (PEM) of the server's TLS certificate")
    ap.add_argument("--cert", help="client certificate (PEM) for mutual TLS")
    ap.add_argument("--key", help="client key (PEM) for mutual TLS")
    ap.add_argument("--token-file", help="file holding this robot's bearer token")
    args = ap.parse_args()
    token = None
    if args.token_file:
        with open(args.token_file) as f:
            token = f.read().strip()
    client = PlannerClient(args.server, ca=args.ca, cert=args.cert, key=args.key, token=token)
    info = client.list_robots()
    robot = next(r for r in info.robots if r.robot == args.robot)
    image = bytes((i * 31) % 256 for i in range(54 * 96 * 3))
    warm = []
    for step in range(args.steps):
        reply = client.plan(args.robot, image, state=[0.0] * len(robot.state_names), goal=(1.0, 6.0),
                            warm_start=warm, seed=step)
        warm = list(reply.actions)
        print(f"step {step}: action {[round(a, 3) for a in reply.first_action]} "
              f"p(collision) {max(reply.collision_probabilities):.2f} total {reply.timings.total_us / 1e3:.1f} ms")


if __name__ == "__main__":
    main()
