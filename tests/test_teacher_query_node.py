"""The teacher query over real DDS (SPEC 5; thesis 7.2): ``sim_wam``, ``recorder``,
``learner``, ``planner`` and ``teacher_query`` as separate processes learning from copies
of the committed bags. Asking shows branch a, back along it and branch b on the arm;
``no_difference`` runs the averaged plan and starts the recorder; answers without an open
question are refused and the node keeps running. Also the planner's start-region refusal
and the simulated arm's refusals (commands beyond the joint limits, a bad initial pose)."""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import driving, recorded_so_far, wait_until
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from pbd_core.errors import StartRegionError
from pbd_msgs_py import convert
from pbd_msgs_py.read import iter_demo_dirs
from pbd_nodes import service
from pbd_nodes.clients import Inbox, SpinningNode
from pbd_nodes.launcher import Launcher, domain_id_for
from pbd_nodes.qos import COMMAND_QOS, JOINT_STATES_QOS

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
ANSWERS = ("prefer_a", "prefer_b", "no_preference", "no_difference")


def _learn_offline(scenario: str) -> Any:
    out = Path(tempfile.mkdtemp(prefix=f"pbd_{scenario}_")) / "model"
    try:
        return service.learn(iter_demo_dirs(ROOT / "bags" / scenario), out, seed=0)
    finally:
        shutil.rmtree(out.parent, ignore_errors=True)


def _use_bags(bag_dir: Path, scenario: str) -> None:
    """``bag_dir`` holds copies of the committed ``scenario`` bags and no model."""
    if bag_dir.exists():
        shutil.rmtree(bag_dir)
    bag_dir.mkdir(parents=True)
    for demo in iter_demo_dirs(ROOT / "bags" / scenario):
        shutil.copytree(demo, bag_dir / demo.name)


class Suite:
    def __init__(self, launcher: Launcher, client: SpinningNode, bag_dir: Path) -> None:
        self.launcher, self.client, self.bag_dir = launcher, client, bag_dir
        self.commands = client.inbox(JointTrajectory, "/wam/command", COMMAND_QOS)
        self.status = client.inbox(String, "/wam/status", COMMAND_QOS)
        self.questions = client.inbox(String, "/pbd/question")
        self.joints: Inbox = client.inbox(JointState, "/joint_states", JOINT_STATES_QOS)
        self.command_pub = client.node.create_publisher(JointTrajectory, "/wam/command",
                                                        COMMAND_QOS)

    def call(self, service: str, timeout: float = 120.0) -> tuple[bool, str]:
        return self.client.call(service, timeout)

    def arm(self) -> np.ndarray:
        """The arm's pose on the next /joint_states message."""
        msg = self.joints.wait(timeout=5.0, start=len(self.joints))
        assert msg is not None, "no /joint_states from sim_wam"
        return np.asarray(msg.position, dtype=float)

    def assert_arm_at(self, q: np.ndarray, since: int | None = None, atol: float = 1e-9,
                      timeout: float = 10.0) -> None:
        """The arm reports pose ``q`` on /joint_states, in a message from index ``since``
        on (default: the next one), within ``timeout`` (samples sent before the motion
        ended may still be on their way; the arm may move on after it)."""
        target = np.asarray(q, dtype=float)
        msg = self.joints.wait(
            lambda m: np.allclose(np.asarray(m.position, dtype=float), target, rtol=0.0,
                                  atol=atol),
            timeout=timeout, start=len(self.joints) if since is None else since)
        if msg is None:
            np.testing.assert_allclose(self.arm(), target, rtol=0.0, atol=atol)

    def alive(self) -> None:
        assert self.launcher.check() == [], f"nodes died; logs in {self.launcher.log_dir}"


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Suite]:
    tmp = tmp_path_factory.mktemp("teacher_query")
    bag_dir = tmp / "bags"
    _use_bags(bag_dir, "artist")
    domain = 1 + (domain_id_for(os.getpid()) + 83) % 100
    launcher = Launcher(tmp / "logs", domain_id=domain)
    launcher.start("sim_wam", {"rate": 100.0, "scenario": "artist"})
    for node in ("recorder", "learner", "planner", "teacher_query"):
        launcher.start(node, {"bag_dir": str(bag_dir)})
    with driving(launcher, "teacher_query_test",
                 ("/recorder/start", "/learner/learn", "/planner/plan", "/teacher_query/ask",
                  "/sim_wam/go_to_start"), threads=1) as client:  # keeps up with /joint_states
        yield Suite(launcher, client, bag_dir)


@pytest.fixture(scope="module")
def artist() -> Any:
    return _learn_offline("artist")


def _trajectory(msg: JointTrajectory) -> tuple[str, np.ndarray, np.ndarray]:
    _, Q, T = convert.joint_trajectory_arrays(msg)
    ident = str(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
    return ident, np.asarray(Q, float), np.asarray(T, float)


def _events(suite: Suite, ident: str, until: str | None = None) -> list[tuple[str, str]]:
    """The /wam/status events of command ``ident``; with ``until``, first wait (5 s) for
    that event to arrive (it may trail the service answer)."""
    if until is not None:
        suite.status.wait(lambda m: json.loads(m.data)["id"] == ident
                          and json.loads(m.data)["event"] == until, 5.0)
    out = []
    for m in list(suite.status.messages):
        d = json.loads(m.data)
        if d["source"] == "command" and d["id"] == ident:
            out.append((d["event"], d["message"]))
    return out


def test_sim_wam_refuses_commands_beyond_the_joint_limits(suite: Suite, artist: Any) -> None:
    robot = artist.robot
    before = suite.arm()
    target = before.copy()
    target[1] = robot.upper[1] + 0.3
    seen = len(suite.status)
    traj = convert.joint_trajectory(robot.joint_names, np.vstack([before, target]),
                                    [0.2, 0.6], stamp=time.time(), flavor="rclpy")
    deadline = time.monotonic() + 10
    while suite.command_pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    suite.command_pub.publish(traj)
    ident = _trajectory(traj)[0]
    status = suite.status.wait(lambda m: json.loads(m.data)["id"] == ident, 10.0, seen)
    assert status is not None, "no /wam/status for the command"
    d = json.loads(status.data)
    assert d["event"] == "rejected"
    name = robot.joint_names[1]
    assert re.search(rf"joint {name} = [-0-9.]+ rad is beyond its upper limit "
                     rf"{robot.upper[1]:.4f} rad", d["message"]), d["message"]
    time.sleep(0.8)  # longer than the command would have run
    np.testing.assert_allclose(suite.arm(), before, atol=1e-12)
    assert [e for e, _ in _events(suite, ident)] == ["rejected"]
    suite.alive()


def test_sim_wam_refuses_a_wrongly_sized_initial_pose(tmp_path: Path) -> None:
    with Launcher(tmp_path, domain_id=1 + (domain_id_for(os.getpid()) + 84) % 100) as bad:
        node = bad.start("sim_wam", {"initial_pose": [0.1, 0.2]})
        assert node.process.wait(60) == 2
        log = node.log_path.read_text()
    assert "initial_pose" in log and "expected 7 joint positions" in log
    assert "got 2 value(s)" in log


def test_answers_with_no_model_are_refused(suite: Suite) -> None:
    ok, msg = suite.call("/teacher_query/ask")
    assert not ok and "no model" in msg
    for name in ANSWERS:
        ok, msg = suite.call(f"/teacher_query/{name}")
        assert not ok and "no model" in msg, (name, msg)
    suite.alive()


def test_planner_refusal_names_the_distance_to_the_start_region(
        suite: Suite, artist: Any) -> None:
    ok, msg = suite.call("/learner/learn", 300.0)
    assert ok, msg
    for name in ANSWERS:  # a model, but no question shown yet
        ok, msg = suite.call(f"/teacher_query/{name}")
        assert not ok and "call /teacher_query/ask first" in msg, (name, msg)
    q_now = suite.arm()
    with pytest.raises(StartRegionError) as expected:
        artist.plan(q_now)
    ok, msg = suite.call("/planner/plan")
    assert not ok
    found = re.search(r"cannot plan from the current pose: it is ([0-9.e+-]+) rad outside "
                      r"the demonstrated start region", msg)
    assert found, msg
    assert float(found.group(1)) == pytest.approx(expected.value.distance, rel=1e-3)
    assert "/sim_wam/go_to_start" in msg and "--start-from-demo" not in msg
    suite.alive()


def _nearest_demo(model: Any, q: np.ndarray) -> int:
    tool = model.robot.tool_position(q)
    return int(np.argmin([np.min(np.linalg.norm(t.tool_positions - tool, axis=1))
                          for t in model.trajectories]))


def test_ask_shows_branch_a_back_along_it_and_branch_b(suite: Suite, artist: Any) -> None:
    question = artist.questions[0]
    first = len(suite.commands)
    ok, msg = suite.call("/teacher_query/ask", 180.0)
    assert ok, msg
    shown = json.loads(suite.questions.wait(timeout=10).data)
    assert shown["id"] == question.id
    assert shown["branch_a"] == list(question.names_a(artist.demo_names))
    assert shown["branch_b"] == list(question.names_b(artist.demo_names))
    sent = [_trajectory(m) for m in suite.commands.messages[first:]]
    assert len(sent) == 3, [len(Q) for _, Q, _ in sent]
    (ia, Qa, _), (ir, Qr, _), (ib, Qb, _) = sent
    np.testing.assert_allclose(Qr, Qa[::-1][: len(Qr)], atol=1e-12)
    assert len(Qr) < len(Qa)  # back to before the split, not to the start
    expected = artist.partial_plans(question.id)
    for (_, Q, T), key in zip(sent, ("a", "reverse", "b"), strict=True):
        np.testing.assert_allclose(Q, expected[key].configurations, atol=1e-9)
        np.testing.assert_allclose(T - T[0], expected[key].time_from_start, atol=1e-6)
    assert _nearest_demo(artist, Qa[-1]) in question.demos_a
    assert _nearest_demo(artist, Qb[-1]) in question.demos_b
    for ident in (ia, ir, ib):
        assert [e for e, _ in _events(suite, ident, until="done")] == ["started", "done"]
    suite.assert_arm_at(Qb[-1])
    suite.alive()


def test_no_preference_records_the_answer_then_answers_are_refused(
        suite: Suite, artist: Any) -> None:
    ok, msg = suite.call("/teacher_query/no_preference")
    assert ok, msg
    answers = json.loads((suite.bag_dir / "model" / "answers.json").read_text())
    assert [a["answer"] for a in answers["answers"]] == ["none"]
    for name in ANSWERS:
        ok, msg = suite.call(f"/teacher_query/{name}")
        assert not ok and "no open question" in msg, (name, msg)
    ok, msg = suite.call("/teacher_query/ask")
    assert not ok and "all answered" in msg
    suite.alive()


def test_no_difference_runs_the_average_then_records(suite: Suite) -> None:
    gap = _learn_offline("gap")
    _use_bags(suite.bag_dir, "gap")
    ok, msg = suite.call("/learner/learn", 300.0)
    assert ok, msg
    ok, msg = suite.call("/teacher_query/ask", 180.0)
    assert ok, msg
    first = len(suite.commands)
    states = len(suite.joints)
    ok, msg = suite.call("/teacher_query/no_difference", 180.0)
    assert ok, msg
    assert "left the known-safe space" in msg
    sent = [_trajectory(m) for m in suite.commands.messages[first:]]
    assert len(sent) == 1
    ident, Q, _ = sent[0]
    averaged = gap.averaged_plan(gap.questions[0].id)
    np.testing.assert_allclose(Q, averaged.configurations, atol=1e-9)
    assert [e for e, _ in _events(suite, ident, until="done")] == ["started", "done"]
    suite.assert_arm_at(Q[-1], since=states, atol=1e-3)  # then the teacher takes over
    ok, msg = suite.call("/recorder/start")
    assert not ok and "already recording demo_006" in msg
    wait_until(lambda: recorded_so_far(suite.call("/recorder/start")[1]) > 0, 15.0,
               "nothing was recorded into demo_006", period=0.1)
    ok, msg = suite.call("/recorder/stop")
    assert ok, msg
    found = re.search(r"wrote (\S+) with (\d+) messages", msg)
    assert found and int(found.group(2)) > 0, msg
    assert Path(found.group(1)) == suite.bag_dir / "demo_006"
    answers = json.loads((suite.bag_dir / "model" / "answers.json").read_text())
    assert [a["answer"] for a in answers["answers"]] == ["same"]
    suite.alive()
