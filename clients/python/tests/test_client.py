#!/usr/bin/env python3
"""Talks to a real hint-server (address in HINT_SERVER; TLS with the CA in HINT_CA and the token
in HINT_TOKEN when set): list, plan, warm start, the error statuses of bad input, and a missing
token. Run by the Rust end-to-end test tests/tests/python_client.rs, which starts
the server."""
import os
import sys
import unittest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import grpc  # noqa: E402

from hint_client import PlannerClient  # noqa: E402

IMAGE = bytes((i * 7) % 256 for i in range(54 * 96 * 3))


class ClientTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.client = PlannerClient(os.environ["HINT_SERVER"], timeout_s=20.0,
                                   ca=os.environ.get("HINT_CA"), token=os.environ.get("HINT_TOKEN"))

    def test_list_robots(self):
        info = self.client.list_robots()
        names = [r.robot for r in info.robots]
        self.assertIn("jackal-limited", names)
        self.assertEqual(info.perception.horizon, 10)
        horizons = {r.robot: r.horizon for r in info.robots}
        # The limited Jackal is planned two horizons ahead (perception-long/ of the repository).
        self.assertEqual((horizons["jackal"], horizons["jackal-limited"]), (10, 20))

    def test_a_robot_planned_two_horizons_ahead(self):
        r = self.client.plan("jackal-limited", IMAGE, state=[0.0, 0.0], goal=(1.0, 5.0),
                             samples=256, seed=1)
        self.assertEqual((r.horizon, len(r.actions), len(r.collision_probabilities)), (20, 40, 20))
        self.assertTrue(r.backend.endswith(", 2 x 10 steps"), r.backend)

    def test_plan_and_warm_start(self):
        r = self.client.plan("jackal", IMAGE, state=[0.0, 0.0], goal=(1.0, 5.0), samples=256, seed=1)
        self.assertEqual(len(r.actions), 20)
        self.assertEqual(len(r.collision_probabilities), 10)
        self.assertTrue(0.0 <= r.first_action[0] <= 1.2)
        r2 = self.client.plan("jackal", IMAGE, state=[0.0, 0.0], goal=(1.0, 5.0), samples=256, seed=1,
                              warm_start=list(r.actions))
        self.assertEqual(len(r2.actions), 20)

    def test_a_stream_carries_a_request_error_and_goes_on(self):
        c = self.client
        requests = [
            c.request("jackal", IMAGE, state=[0.0, 0.0], goal=(1.0, 5.0), samples=256, request_id="a"),
            c.request("tank", IMAGE, request_id="b"),
            c.request("jackal", IMAGE, state=[0.0, 0.0], goal=(1.0, 5.0), samples=256, request_id="c"),
        ]
        replies = list(c.stream(requests, timeout_s=60.0))
        self.assertEqual([r.request_id for r in replies], ["a", "b", "c"])
        self.assertFalse(replies[0].HasField("error"))
        self.assertTrue(replies[1].HasField("error"))
        self.assertEqual(replies[1].error.code, grpc.StatusCode.NOT_FOUND.value[0])
        self.assertIn("tank", replies[1].error.message)
        self.assertEqual(len(replies[2].actions), 20, "the stream went on after the error")

    def test_report_outcomes(self):
        """The server captures every plan here: a report on the client's own plan is joined to
        it; one on a plan id the server never issued is counted as unknown, not an error."""
        r = self.client.plan("jackal", IMAGE, state=[0.0, 0.0], goal=(1.0, 5.0), samples=256, seed=2)
        self.assertTrue(r.plan_id)
        summary = self.client.report([
            dict(plan_id=r.plan_id, action=list(r.first_action), dx=0.0, dy=0.2, dyaw=0.01),
            dict(plan_id="0-never-issued", action=[0.0, 0.0], dy=0.1),
        ], timeout_s=20.0)
        self.assertEqual((summary.accepted, summary.unknown), (1, 1))

    def test_bad_input_statuses(self):
        with self.assertRaises(grpc.RpcError) as e:
            self.client.plan("tank", IMAGE)
        self.assertEqual(e.exception.code(), grpc.StatusCode.NOT_FOUND)
        with self.assertRaises(grpc.RpcError) as e:
            self.client.plan("jackal", IMAGE[:100], state=[0.0, 0.0])
        self.assertEqual(e.exception.code(), grpc.StatusCode.INVALID_ARGUMENT)
        self.assertIn("image.data", e.exception.details())

    def test_reflection_v1alpha(self):
        """grpcio-reflection's descriptor database speaks grpc.reflection.v1alpha."""
        from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
            ProtoReflectionDescriptorDatabase,
        )
        db = ProtoReflectionDescriptorDatabase(self.client.channel)
        self.assertIn("hint.planner.v1.Planner", list(db.get_services()))
        fd = db.FindFileContainingSymbol("hint.planner.v1.Planner")
        self.assertIn("PlanRequest", [m.name for m in fd.message_type])

    @unittest.skipUnless(os.environ.get("HINT_TOKEN"), "the server has no tokens")
    def test_no_token_is_unauthenticated(self):
        anonymous = PlannerClient(os.environ["HINT_SERVER"], timeout_s=20.0, ca=os.environ.get("HINT_CA"))
        with self.assertRaises(grpc.RpcError) as e:
            anonymous.list_robots()
        self.assertEqual(e.exception.code(), grpc.StatusCode.UNAUTHENTICATED)


if __name__ == "__main__":
    unittest.main()
