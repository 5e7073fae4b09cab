"""The node suite on the UR5 and the Panda over real DDS (SPEC 5): sim_wam simulates the
robot it is given and publishes its URDF on the latched /robot_description; the learner
takes the robot by name or from that topic, refuses bags of another robot naming both; the
question is shown on the arm and answered; the planner refuses joint states of another
robot naming both, and executes a safe plan that reaches the goal along the answer."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import call_when_fresh, driving, wait_at_rest
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory

from pbd_core.model import TaskModel
from pbd_core.robot import RobotModel, ur5_urdf_path
from pbd_msgs_py import convert
from pbd_msgs_py.read import iter_demo_dirs
from pbd_nodes import service
from pbd_nodes.clients import SpinningNode
from pbd_nodes.launcher import Launcher, domain_id_for
from pbd_nodes.qos import JOINT_STATES_QOS

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("/learner/learn", "/planner/plan", "/teacher_query/ask")


def _copy_bags(bag_dir: Path, source: Path) -> None:
    if bag_dir.exists():
        shutil.rmtree(bag_dir)
    bag_dir.mkdir(parents=True)
    for demo in iter_demo_dirs(source):
        shutil.copytree(demo, bag_dir / demo.name)


def _answer_and_execute(client: SpinningNode, bag_dir: Path, robot: str) -> None:
    """Ask the top question, prefer branch a, bring the arm back and plan + execute from
    it: the executed plan is safe, reaches the goal and follows the answer."""
    assert client.triggers.wait_for("/sim_wam/go_to_start", 60.0)
    questions = client.inbox(String, "/pbd/question")
    trajs = client.inbox(JointTrajectory, "/plan/joint_trajectory")
    ok, msg = call_when_fresh(client, "/teacher_query/ask", 240.0)
    assert ok, msg
    shown = questions.wait(timeout=10.0)
    assert shown is not None
    model = TaskModel.load(bag_dir / "model")
    assert model.robot.name == robot
    assert json.loads(shown.data)["id"] == model.questions[0].id
    ok, msg = client.call("/teacher_query/prefer_a")
    assert ok, msg
    ok, msg = client.call("/sim_wam/go_to_start", 60.0)
    assert ok, msg
    wait_at_rest(client)  # the planner then measures no speed
    seen = len(trajs)
    ok, reply = client.call("/planner/plan", 240.0)
    assert ok and "reached the goal" in reply and "executed on the arm" in reply, reply
    traj = trajs.wait(timeout=10.0, start=seen)
    assert traj is not None
    names, Q, T = convert.joint_trajectory_arrays(traj)
    assert tuple(names) == model.robot.joint_names
    final = service.executed_plan_metrics(TaskModel.load(bag_dir / "model"), Q, T,
                                          reply)
    assert final["unsafe_poses"] == 0 and final["unsafe_segments"] == 0
    assert final["reached_goal"], final
    answered = next(b for b in final["branches"] if b["question"] == model.questions[0].id)
    assert answered["answer"] == "a" and answered["follows_chosen"], answered


@pytest.fixture
def launcher(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Launcher]:
    offset = 61 if "ur5" in request.node.name else 67
    with Launcher(tmp_path / "logs", domain_id=1 + (domain_id_for(os.getpid()) + offset)
                  % 100) as launcher:
        yield launcher


def test_ur5_suite_takes_the_robot_from_robot_description(tmp_path: Path,
                                                          launcher: Launcher) -> None:
    bag_dir = tmp_path / "bags"
    _copy_bags(bag_dir, ROOT / "bags" / "ur5" / "artist")
    launcher.start("sim_wam", {"robot": "ur5", "scenario": "artist", "max_demos": 1,
                               "rate": 100.0})
    launcher.start("learner", {"bag_dir": str(bag_dir), "robot": "urdf",
                               "base_link": "base_link", "tip_link": "tool0",
                               "tool_offset": 0.1})
    launcher.start("planner", {"bag_dir": str(bag_dir), "execute": True})
    launcher.start("teacher_query", {"bag_dir": str(bag_dir)})
    with driving(launcher, "robots_ur5", SERVICES) as client:
        description = client.inbox(String, "/robot_description")
        urdf = description.wait(timeout=20.0)
        assert urdf is not None and urdf.data == ur5_urdf_path().read_text()
        ok, msg = client.call("/learner/learn", 300.0)
        assert ok and "1 question(s)" in msg, msg
        stored = json.loads((bag_dir / "model" / "robot.json").read_text())
        assert (stored["name"], stored["base_link"], stored["tip_link"]) == (
            "ur5", "base_link", "tool0")
        assert (bag_dir / "model" / "robot.urdf").read_text() == urdf.data
        _answer_and_execute(client, bag_dir, "ur5")
        assert launcher.check() == []


def test_panda_suite_refuses_another_robots_bags_and_joint_states(
        tmp_path: Path, launcher: Launcher) -> None:
    bag_dir = tmp_path / "bags"
    _copy_bags(bag_dir, ROOT / "bags" / "artist")  # recorded on the WAM
    for node, extra in (("learner", {"robot": "panda"}), ("planner", {"execute": True}),
                        ("teacher_query", {})):
        launcher.start(node, {"bag_dir": str(bag_dir), **extra})
    with driving(launcher, "robots_panda", SERVICES) as client:
        ok, msg = client.call("/learner/learn", 120.0)
        assert not ok and "of the wam" in msg and "the panda" in msg, msg
        _copy_bags(bag_dir, ROOT / "bags" / "panda" / "splits")
        ok, msg = client.call("/learner/learn", 300.0)
        assert ok and "3 question(s)" in msg, msg
        # a WAM publishing /joint_states: the Panda's planner names both robots
        wam = RobotModel.wam()
        pub = client.node.create_publisher(JointState, "/joint_states", JOINT_STATES_QOS)
        stop = threading.Event()

        def publish() -> None:
            while not stop.is_set():
                pub.publish(convert.joint_state(wam.joint_names, wam.mid_configuration,
                                                time.time(), flavor="rclpy"))
                time.sleep(0.01)  # the 100 Hz period

        thread = threading.Thread(target=publish, daemon=True)
        thread.start()
        try:
            deadline = time.monotonic() + 20.0
            while True:
                ok, msg = client.call("/planner/plan", 60.0)
                if "no /joint_states received" not in msg or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert not ok and "of the wam" in msg and "the panda" in msg, msg
        finally:
            stop.set()
            thread.join(2.0)
            client.node.destroy_publisher(pub)
        launcher.start("sim_wam", {"robot": "panda", "scenario": "splits", "max_demos": 1,
                                   "rate": 100.0})
        _answer_and_execute(client, bag_dir, "panda")
        assert launcher.check() == []
        model = TaskModel.load(bag_dir / "model")
        assert np.allclose(model.robot.tool_offset, 0.1034)


def test_an_unusable_robot_stops_sim_wam_with_the_reason(tmp_path: Path) -> None:
    """Exit 2 and one line: a URDF without the limits of a joint, a robot_description
    given for a named robot."""
    broken = ur5_urdf_path().read_text().replace(
        '<limit effort="150.0" lower="-3.14159265359" upper="3.14159265359" '
        'velocity="3.15"/>', "")
    with Launcher(tmp_path / "logs", domain_id=1 + (domain_id_for(os.getpid()) + 71)
                  % 100) as launcher:
        a = launcher.start("sim_wam", {"robot": "urdf", "robot_description": broken,
                                       "base_link": "base_link", "tip_link": "tool0"},
                           name="no_limits")
        b = launcher.start("sim_wam", {"robot": "wam", "robot_description": broken},
                           name="two_robots")
        assert a.process.wait(60) == 2 and b.process.wait(60) == 2
    for n, expected in ((a, "robot_description: joint elbow_joint (revolute) has no "
                            "position limits"), (b, "set robot:=urdf")):
        lines = [ln for ln in n.log_path.read_text().splitlines() if ln.startswith("pbd-")]
        assert len(lines) == 1 and expected in lines[0], lines
