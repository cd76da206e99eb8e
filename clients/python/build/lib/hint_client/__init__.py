"""Python client of the HInt planning service (hint.planner.v1).

    from hint_client import PlannerClient
    client = PlannerClient("localhost:50051", ca="certs/ca.pem", token=open("robot.token").read())
    print(client.list_robots())

With ca= the channel is TLS (add cert= and key= for mutual TLS); without it plaintext, for a
server started with --insecure. token= is sent as `authorization: Bearer TOKEN` on every call.
    reply = client.plan("jackal", image_bytes, state=[0.0, 0.0], goal=(1.0, 5.0))

Images are 54 x 96 x 3 bytes (row-major, channel-last). Frames: x left, y forward (metres), yaw
positive to the right. Stubs are generated from proto/planner.proto by generate.sh.
"""
import time

import grpc

from . import planner_pb2 as pb
from . import planner_pb2_grpc as pb_grpc

__all__ = ["PlannerClient", "pb"]

PLANNERS = {
    "hint-mppi": pb.PLANNER_KIND_HINT_MPPI,
    "hint-cem": pb.PLANNER_KIND_HINT_CEM,
    "hierarchy": pb.PLANNER_KIND_HIERARCHY,
}


class PlannerClient:
    """A connection to a hint-server, with a deadline per call and retries on UNAVAILABLE."""

    def __init__(self, address, timeout_s=2.0, attempts=4, backoff_s=0.05, ca=None, cert=None,
                 key=None, token=None, domain=None):
        if (cert is None) != (key is None):
            raise ValueError("mutual TLS needs both cert= and key=")
        if ca is not None:
            def read(path):
                with open(path, "rb") as f:
                    return f.read()
            creds = grpc.ssl_channel_credentials(
                root_certificates=read(ca),
                private_key=read(key) if key else None,
                certificate_chain=read(cert) if cert else None,
            )
            options = [("grpc.ssl_target_name_override", domain)] if domain else []
            self.channel = grpc.secure_channel(address, creds, options=options)
        elif cert is not None:
            raise ValueError("cert= and key= need ca= (TLS)")
        else:
            self.channel = grpc.insecure_channel(address)
        self.metadata = [("authorization", "Bearer " + token.strip())] if token else None
        self.stub = pb_grpc.PlannerStub(self.channel)
        self.timeout_s = timeout_s
        self.attempts = attempts
        self.backoff_s = backoff_s

    def _call(self, method, request):
        wait = self.backoff_s
        for attempt in range(1, self.attempts + 1):
            try:
                return method(request, timeout=self.timeout_s, metadata=self.metadata)
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.UNAVAILABLE or attempt == self.attempts:
                    raise
                time.sleep(wait)
                wait *= 2

    def list_robots(self):
        """Robots served, the perception model and the server's limits."""
        return self._call(self.stub.ListRobots, pb.ListRobotsRequest())

    def request(self, robot, image, state=(), goal=(0.0, 5.0), planner="hint-mppi", samples=0,
                warm_start=(), seed=0, previous_image=None, request_id="", goal_radius=0.0,
                exact_samples=False):
        """A PlanRequest with these fields (for plan() and stream()).

        goal_radius: radius of the goal region in metres; a predicted pose inside it counts as
        arrived (0: a point goal). exact_samples: plan with exactly `samples` or not at all; by
        default an overloaded server plans with fewer samples in time rather than answer
        DEADLINE_EXCEEDED, and says so (response.degraded, response.round_samples)."""
        req = pb.PlanRequest(
            robot=robot,
            image=pb.Image(height=54, width=96, channels=3, data=bytes(image)),
            state=list(state),
            goal=pb.Goal(x=goal[0], y=goal[1], radius=goal_radius),
            planner=PLANNERS[planner],
            mppi=pb.MppiParams(samples=samples),
            warm_start=list(warm_start),
            seed=seed,
            request_id=request_id,
            exact_samples=exact_samples,
        )
        if previous_image is not None:
            req.previous_image.CopyFrom(pb.Image(height=54, width=96, channels=3, data=bytes(previous_image)))
        return req

    def plan(self, robot, image, **fields):
        """One plan; returns a PlanResponse (first_action, actions, pose_changes, degraded, ...).
        Takes the fields of request()."""
        return self._call(self.stub.Plan, self.request(robot, image, **fields))

    def stream(self, requests, timeout_s=None):
        """One PlanStream: sends the PlanRequests of the iterable `requests` (e.g. a generator
        fed by the control loop) and yields a PlanResponse per request, in order. A request that
        fails (invalid, refused under load, past its deadline) yields a response whose `error`
        is set (check `response.HasField("error")`: error.code is the gRPC status code) and the
        stream goes on; an error of the stream itself (credentials revoked, the server shutting
        down) raises grpc.RpcError."""
        for response in self.stub.PlanStream(iter(requests), timeout=timeout_s, metadata=self.metadata):
            yield response

    def report(self, steps, timeout_s=None):
        """Outcome reports (the client-streaming Report RPC): sends one StepReport per executed
        step of the iterable `steps` and returns the server's ReportSummary (accepted,
        uncaptured, unknown, invalid) once the iterable ends. Each item is a StepReport or a
        dict of its fields: plan_id (the PlanResponse's plan_id whose first action was
        executed), action (as executed), dx, dy, dyaw (odometry: the pose after the step in the
        robot frame before it) and collision (the bump sensor fired). A server started with
        --capture joins them to the plans it captured into training data; one without answers
        FAILED_PRECONDITION, and a report on another robot's plan PERMISSION_DENIED
        (grpc.RpcError)."""
        def messages():
            for s in steps:
                yield s if isinstance(s, pb.StepReport) else pb.StepReport(**s)
        return self.stub.Report(messages(), timeout=timeout_s, metadata=self.metadata)

    def close(self):
        self.channel.close()
