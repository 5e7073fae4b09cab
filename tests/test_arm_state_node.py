"""A robot moves only when told, from the state it is really in (SPEC 5): node parameters
have fixed types (a quoted ``"false"`` never means true), the planner and teacher_query
refuse joint states older than ``joint_state_max_age`` or an arm that is still moving,
the planner accepts best-effort ``/joint_states`` publishers, and a reader whose QoS
cannot match a publisher says so."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import (
    call_when_fresh,
    driving,
    recorded_so_far,
    wait_matched,
    wait_streaming,
    wait_until,
)
from model_edits import half_swept
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from pbd_msgs_py.read import iter_demo_dirs
from pbd_nodes import service
from pbd_nodes.arm import SPEED_BASELINE
from pbd_nodes.clients import OnDemandSubscription, SpinningNode
from pbd_nodes.launcher import Launcher, domain_id_for, ros_env
from pbd_nodes.qos import COMMAND_QOS, JOINT_STATES_QOS

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE)


def _set_parameter(client: SpinningNode, node: str, name: str, value: Any) -> tuple[bool, str]:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    cli = client.node.create_client(SetParameters, f"/{node}/set_parameters")
    assert cli.wait_for_service(timeout_sec=30.0)
    done = threading.Event()
    fut = cli.call_async(SetParameters.Request(
        parameters=[Parameter(name, value=value).to_parameter_msg()]))
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(10.0)
    client.node.destroy_client(cli)
    result = fut.result().results[0]
    return bool(result.successful), str(result.reason)


def _get_parameter(client: SpinningNode, node: str, name: str) -> Any:
    from rcl_interfaces.srv import GetParameters
    from rclpy.parameter import parameter_value_to_python

    cli = client.node.create_client(GetParameters, f"/{node}/get_parameters")
    assert cli.wait_for_service(timeout_sec=30.0)
    done = threading.Event()
    fut = cli.call_async(GetParameters.Request(names=[name]))
    fut.add_done_callback(lambda _f: done.set())
    assert done.wait(10.0)
    client.node.destroy_client(cli)
    return parameter_value_to_python(fut.result().values[0])


class Streamer:
    """Publishes /joint_states from the test at 100 Hz: ``pose(t)`` while running."""

    def __init__(self, client: SpinningNode, names: list[str], qos: QoSProfile) -> None:
        self.pub = client.node.create_publisher(JointState, "/joint_states", qos)
        self.client, self.names = client, names
        self.pose: Callable[[float], np.ndarray] = lambda _t: np.zeros(len(names))
        self._run = threading.Event()
        self._lock = threading.Lock()  # held while a message is made and sent
        self._quit = False
        self.sent = 0
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        t0 = time.monotonic()
        while not self._quit:
            with self._lock:
                if self._run.is_set():
                    self.sent += 1
                    msg = JointState()
                    msg.header.stamp = self.client.node.get_clock().now().to_msg()
                    msg.name = list(self.names)
                    msg.position = [float(v) for v in self.pose(time.monotonic() - t0)]
                    self.pub.publish(msg)
            time.sleep(0.01)  # the 100 Hz period

    def stream(self, pose: Callable[[float], np.ndarray]) -> None:
        """Stream ``pose`` until the nodes' readers have matched this publisher and hold
        twice the speed baseline of it (a speed measured then is the new stream's)."""
        with self._lock:
            self.pose = pose
            self._run.set()
        wait_streaming(self.client, self.pub, span=2 * SPEED_BASELINE)

    def stop(self) -> None:
        """Stop streaming; `sent` is final once this returns."""
        with self._lock:
            self._run.clear()

    def close(self) -> None:
        self._quit = True
        self._thread.join(2.0)
        self.client.node.destroy_publisher(self.pub)


@pytest.fixture(scope="module")
def planner(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[SpinningNode, Any]]:
    """A planner on copies of the artist bags with a learned model; no arm running."""
    tmp = tmp_path_factory.mktemp("arm_state")
    bag_dir = tmp / "bags"
    for demo in iter_demo_dirs(ROOT / "bags" / "artist"):
        shutil.copytree(demo, bag_dir / demo.name)
    model = service.learn(iter_demo_dirs(bag_dir), bag_dir / "model", seed=0)
    launcher = Launcher(tmp / "logs", domain_id=1 + (domain_id_for(os.getpid()) + 29) % 100)
    launcher.start("planner", {"bag_dir": str(bag_dir)})
    launcher.start("teacher_query", {"bag_dir": str(bag_dir)})
    launcher.start("recorder", {"bag_dir": str(tmp / "recorded")})
    with driving(launcher, "arm_state_test", ("/planner/plan", "/teacher_query/ask",
                                              "/recorder/start"), threads=1) as client:
        yield client, model


def test_plans_only_from_fresh_joint_states_of_an_arm_at_rest(
        planner: tuple[SpinningNode, Any]) -> None:
    client, model = planner
    q0 = model.start_of(model.demo_names[0])
    names = list(model.robot.joint_names)
    streamer = Streamer(client, [*names[::-1], "gripper_joint"], JOINT_STATES_QOS)
    try:
        streamer.stream(lambda _t: np.concatenate([q0[::-1], [0.02]]))
        ok, msg = client.call("/planner/plan")
        assert ok and "planned" in msg, msg  # reordered names and an extra joint map by name
        streamer.stop()
        time.sleep(1.0)  # the newest joint state grows older than joint_state_max_age (0.25 s)
        ok, msg = client.call("/planner/plan")
        assert not ok, msg
        assert "s old" in msg and "joint_state_max_age=0.25" in msg, msg
        ok, msg = client.call("/teacher_query/ask")
        assert not ok and "s old" in msg and "cannot show question" in msg, msg
        # moving at twice the speed the demonstrations left their start with
        v = 2.0 * model.start_speed()
        direction = np.ones(len(names)) / np.sqrt(len(names))
        streamer.stream(lambda t: np.concatenate([(q0 + v * (t % 1.0) * direction)[::-1],
                                                  [0.02]]))
        ok, msg = client.call("/planner/plan")
        assert not ok and "the arm is moving" in msg, msg
        ok, msg = client.call("/teacher_query/ask")  # no branch is shown on a moving arm
        assert not ok and "the arm is moving" in msg and "cannot show question" in msg, msg
        streamer.stream(lambda _t: np.concatenate([q0[::-1], [0.02]]))
        ok, msg = client.call("/planner/plan")
        assert ok, msg
    finally:
        streamer.close()


def test_an_answer_is_taken_only_for_a_question_that_was_shown(
        planner: tuple[SpinningNode, Any]) -> None:
    client, model = planner
    assert model.open_questions()
    streamer = Streamer(client, list(model.robot.joint_names), JOINT_STATES_QOS)
    try:
        q0 = model.start_of(model.demo_names[0])
        streamer.stream(lambda _t: q0)
        ok, msg = client.call("/teacher_query/ask")  # no arm listens on /wam/command
        assert not ok and "nothing subscribes to /wam/command" in msg, msg
        assert "no answer is taken" in msg
        ok, msg = client.call("/teacher_query/prefer_a")
        assert not ok and "call /teacher_query/ask first" in msg, msg
        streamer.stop()
        time.sleep(1.0)  # the newest joint state grows older than joint_state_max_age (0.25 s)
        ok, msg = client.call("/teacher_query/ask")
        assert not ok and "s old" in msg, msg
    finally:
        streamer.close()


def test_best_effort_joint_states_reach_the_planner(planner: tuple[SpinningNode, Any]) -> None:
    client, model = planner
    q0 = model.start_of(model.demo_names[1])
    streamer = Streamer(client, list(model.robot.joint_names), BEST_EFFORT)
    try:
        # an earlier publisher's last sample grows older than joint_state_max_age (0.25 s):
        # only this best-effort stream can make the plan below succeed
        time.sleep(1.0)
        streamer.stream(lambda _t: q0)
        ok, msg = client.call("/planner/plan")
        assert ok and "planned" in msg, msg
    finally:
        streamer.close()


def test_a_best_effort_publisher_is_recorded_without_loss(
        planner: tuple[SpinningNode, Any]) -> None:
    client, model = planner
    streamer = Streamer(client, list(model.robot.joint_names), BEST_EFFORT)
    try:
        # the recorder sees a best-effort publisher and subscribes to match (its reader of
        # reliable samples cannot receive it); nothing may be sent before that reader matched
        wait_matched(client, streamer.pub, ready=lambda infos: any(
            i.node_name.startswith("recorder")
            and i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in infos),
            what="the recorder did not subscribe best effort to match the publisher")
        ok, msg = client.call("/recorder/start")
        assert ok, msg
        streamer.stream(lambda t: model.start_of(model.demo_names[0]) + 0.01 * t)
        time.sleep(1.5)  # a 1.5 s recording of the 100 Hz stream
        streamer.stop()
        sent = streamer.sent
        wait_until(lambda: recorded_so_far(client.call("/recorder/start")[1]) >= sent, 10.0,
                   f"the recorder did not take the {sent} messages sent", period=0.1)
        ok, msg = client.call("/recorder/stop")
        assert ok and f"with {sent} messages" in msg, (sent, msg)
    finally:
        streamer.close()


def test_parameters_of_the_wrong_type_are_refused_at_runtime(
        planner: tuple[SpinningNode, Any]) -> None:
    client, _ = planner
    for value in ("false", "true", 1, 0.0):
        ok, reason = _set_parameter(client, "planner", "execute", value)
        assert not ok and reason, (value, reason)
        assert _get_parameter(client, "planner", "execute") is False
    ok, reason = _set_parameter(client, "planner", "joint_state_max_age", -1.0)
    assert not ok and "joint_state_max_age" in reason
    ok, reason = _set_parameter(client, "planner", "execution_timeout", 30)  # an int is a float
    assert ok, reason
    assert _get_parameter(client, "planner", "execution_timeout") == 30.0
    ok, reason = _set_parameter(client, "planner", "execute", False)
    assert ok, reason


@pytest.mark.parametrize("arg", ['execute:="false"', "execute:=maybe", "execute:=1",
                                 "joint_state_max_age:=true", "seed:=-3"])
def test_parameters_of_the_wrong_type_are_refused_at_start(tmp_path: Path, arg: str) -> None:
    env = ros_env(1 + (domain_id_for(os.getpid()) + 31) % 100)
    run = subprocess.run([sys.executable, "-m", "pbd_nodes.planner", "--ros-args", "-p", arg,
                          "-p", f"bag_dir:={tmp_path}"], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stdout + run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("pbd-planner: parameter "), run.stderr
    assert "Traceback" not in run.stderr


def test_a_quoted_false_in_a_params_file_is_refused(tmp_path: Path) -> None:
    params = tmp_path / "planner.yaml"
    params.write_text('planner:\n  ros__parameters:\n    execute: "false"\n')
    env = ros_env(1 + (domain_id_for(os.getpid()) + 31) % 100)
    run = subprocess.run([sys.executable, "-m", "pbd_nodes.planner", "--ros-args",
                          "--params-file", str(params), "-p", f"bag_dir:={tmp_path}"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "must be a bool" in run.stderr, run.stderr


def test_execute_false_never_moves_the_arm(tmp_path: Path) -> None:
    bag_dir = tmp_path / "bags"
    for demo in iter_demo_dirs(ROOT / "bags" / "artist"):
        shutil.copytree(demo, bag_dir / demo.name)
    model = service.learn(iter_demo_dirs(bag_dir), bag_dir / "model", seed=0)
    q0 = model.start_of(model.demo_names[0])
    launcher = Launcher(tmp_path / "logs", domain_id=1 + (domain_id_for(os.getpid()) + 37) % 100)
    launcher.start("sim_wam", {"rate": 100.0, "initial_pose": [float(v) for v in q0]})
    launcher.start("planner", {"bag_dir": str(bag_dir), "execute": False})
    with driving(launcher, "execute_test", ("/planner/plan",), threads=1) as client:
        commands = client.inbox(JointTrajectory, "/wam/command", COMMAND_QOS)
        joints = client.inbox(JointState, "/joint_states", JOINT_STATES_QOS)
        assert joints.wait(timeout=10.0) is not None
        for value in ("false", "true", 1):
            ok, _ = _set_parameter(client, "planner", "execute", value)
            assert not ok
        # the check below for no command means something only once the planner's command
        # publisher reaches this subscription
        wait_until(lambda: commands.sub.get_publisher_count() > 0, 10.0,
                   "the planner's /wam/command publisher did not reach the test")
        ok, msg = call_when_fresh(client, "/planner/plan")  # execute is false: never moves
        assert ok and "published on /plan/joint_trajectory" in msg, msg
        time.sleep(0.5)  # time for a command the call sent to arrive (there must be none)
        assert len(commands) == 0
        last = np.asarray(joints.wait(timeout=5.0, start=len(joints)).position, float)
        np.testing.assert_allclose(last, q0, atol=1e-12)
        ok, _ = _set_parameter(client, "planner", "execute", True)
        assert ok
        # a plan that stops short of the goal is neither published nor executed
        plans = client.inbox(JointTrajectory, "/plan/joint_trajectory")
        assert plans.wait(timeout=10.0) is not None  # the plan above, latched
        seen = len(plans)
        half = half_swept(bag_dir / "model", tmp_path / "half")
        (bag_dir / "model").rename(tmp_path / "full")
        shutil.copytree(half, bag_dir / "model")
        ok, msg = call_when_fresh(client, "/planner/plan")
        assert not ok and "stops short of the goal" in msg, msg
        assert "nothing published or executed" in msg, msg
        time.sleep(0.5)  # time for a command or plan the call sent to arrive (none)
        assert len(commands) == 0 and len(plans) == seen
        shutil.rmtree(bag_dir / "model")
        (tmp_path / "full").rename(bag_dir / "model")
        ok, msg = client.call("/planner/plan", timeout=180.0)
        assert ok and "executed on the arm" in msg, msg  # the same setup does move it
        assert len(commands) == 1


def test_a_reader_reports_a_publisher_whose_qos_it_cannot_match() -> None:
    domain = 1 + (domain_id_for(os.getpid()) + 41) % 100
    with SpinningNode("qos_owner", domain, threads=1) as owner, \
            SpinningNode("qos_publisher", domain, threads=1) as other:
        reliable = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                              reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.VOLATILE)
        reader = OnDemandSubscription(owner.node, JointState, "/qos_probe", reliable,
                                      suffix="probe", raw=True)
        try:
            pub = other.node.create_publisher(JointState, "/qos_probe", BEST_EFFORT)
            deadline = time.monotonic() + 15.0
            while not reader.incompatible and time.monotonic() < deadline:
                pub.publish(JointState())
                time.sleep(0.1)
            text = reader.incompatible
            assert "offers best_effort" in text, text
            assert "requests reliable" in text and "never arrive" in text
            with reader.lock:
                assert reader.take() == []
        finally:
            reader.close()
