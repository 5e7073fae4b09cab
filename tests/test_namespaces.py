"""Two complete suites side by side on one ROS domain, in ``/arm1`` and ``/arm2`` (SPEC
5: every name is relative or node-private and moves with ``__ns``): each suite's recorder
records only its own arm's /joint_states into its own ``bag_dir``, each learner learns
its own demos, and each planner plans only from its own arm, with no crosstalk."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import wait_streaming
from sensor_msgs.msg import JointState

from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from pbd_nodes.clients import SpinningNode
from pbd_nodes.launcher import Launcher, domain_id_for
from pbd_nodes.qos import JOINT_STATES_QOS

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SUITES = {"/arm1": "artist", "/arm2": "perturbation"}
"""Namespace -> the scenario whose first two committed demos that arm replays."""


def test_two_namespaced_suites_do_not_cross(tmp_path: Path) -> None:
    launcher = Launcher(tmp_path / "logs", domain_id=1 + (domain_id_for(os.getpid()) + 53) % 100)
    bag_dirs = {ns: tmp_path / ns.strip("/") for ns in SUITES}
    sources = {ns: iter_demo_dirs(ROOT / "bags" / sc)[:2] for ns, sc in SUITES.items()}
    try:
        for ns in SUITES:
            for node in ("recorder", "learner", "planner"):
                launcher.start(node, {"bag_dir": str(bag_dirs[ns])}, namespace=ns)
        with SpinningNode("ns_driver", launcher.domain_id, threads=1) as client:
            for ns in SUITES:
                for service in ("recorder/start", "learner/learn", "planner/plan"):
                    assert client.triggers.wait_for(f"{ns}/{service}", 60.0), (ns, service)
            assert not client.triggers.wait_for("/recorder/start", 1.0)
            players = [launcher.start("bag_player", {"bags": [str(b) for b in sources[ns]],
                                                     "rate": 20.0}, namespace=ns)
                       for ns in SUITES]
            for player in players:
                assert player.process.wait(120) == 0, player.log_path.read_text()
            for ns in SUITES:
                recorded = iter_demo_dirs(bag_dirs[ns])
                assert [d.name for d in recorded] == ["demo_000", "demo_001"], ns
                for src, got in zip(sources[ns], recorded, strict=True):
                    a, b = read_demonstration(src), read_demonstration(got)
                    assert len(a) == len(b), (ns, got)
                    np.testing.assert_array_equal(a.positions, b.positions)
            for ns in SUITES:
                ok, msg = client.call(f"{ns}/learner/learn", 300.0)
                assert ok and "learned from 2 demos" in msg, (ns, msg)
                assert (bag_dirs[ns] / "model" / "model.json").is_file()
            # only /arm1's arm publishes joint states now: /arm1 plans; /arm2's planner
            # still holds its own arm's last replayed state, long stale
            q0 = read_demonstration(sources["/arm1"][0]).positions[0]
            pub = client.node.create_publisher(JointState, "/arm1/joint_states",
                                               JOINT_STATES_QOS)
            stop = threading.Event()

            def stream() -> None:
                msg = JointState(name=[f"wam_j{i}" for i in range(1, 8)],
                                 position=[float(v) for v in q0])
                while not stop.is_set():
                    msg.header.stamp = client.node.get_clock().now().to_msg()
                    pub.publish(msg)
                    time.sleep(0.01)  # the 100 Hz period

            streamer = threading.Thread(target=stream, daemon=True)
            streamer.start()
            try:
                wait_streaming(client, pub)  # /arm1's planner and recorder receive it
                ok, msg = client.call("/arm1/planner/plan", 120.0)
                assert ok and "planned" in msg, msg
                ok, msg = client.call("/arm2/planner/plan", 120.0)
                # refused for want of its own arm's fresh state (stale, or never seen when
                # the replay's messages were missed): never planned from /arm1's
                assert not ok and ("the newest /arm2/joint_states message is" in msg
                                   or "no /arm2/joint_states received yet" in msg), msg
            finally:
                stop.set()
                streamer.join(2.0)
            topics = dict(client.node.get_topic_names_and_types())
            assert "/arm1/plan/joint_trajectory" in topics and "/joint_states" not in topics
    finally:
        codes = launcher.shutdown()
    assert all(c == 0 for c in codes.values()), codes
