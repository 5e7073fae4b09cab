"""Services under concurrency and restarts: /planner/plan while /learner/learn runs, two
plans at once, answers arriving during /teacher_query/ask (no deadlock; each call
succeeds or says why); learner, planner and teacher_query SIGKILLed (the learner in the
middle of a learn) and restarted keep the model and the answers, and plan the same."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import wait_at_rest
from trajectory_msgs.msg import JointTrajectory

from pbd_core.model import TaskModel
from pbd_msgs_py import convert
from pbd_nodes import service
from pbd_nodes.clients import SpinningNode
from pbd_nodes.launcher import Launched, Launcher, domain_id_for

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ("learner", "planner", "teacher_query")


def wait_ready(node: Launched, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while "ready:" not in node.log_path.read_text(errors="replace"):
        assert node.process.poll() is None, node.log_path.read_text()
        assert time.monotonic() < deadline, f"{node.name} not ready"
        time.sleep(0.1)


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.bag_dir = tmp / "bags"
        shutil.copytree(ROOT / "bags" / "artist", self.bag_dir)
        self.launcher = Launcher(tmp / "logs", domain_id=1 + (domain_id_for() + 67) % 100)
        self.sim = self.launcher.start("sim_wam", {"scenario": "artist"})
        self.nodes = {n: self.launcher.start(n, {"bag_dir": str(self.bag_dir)}) for n in SERVICES}
        for n in self.nodes.values():
            wait_ready(n)
        self.client = self._client()
        self.trajs = self.client.inbox(JointTrajectory, "/plan/joint_trajectory")

    def _client(self) -> SpinningNode:
        c = SpinningNode(f"rel_driver{len(self.launcher.nodes)}", self.launcher.domain_id)
        for name in ("/learner/learn", "/planner/plan", "/teacher_query/ask"):
            assert c.triggers.wait_for(name, 60.0), f"{name} does not answer"
        return c

    def call(self, service: str, timeout: float = 180.0) -> tuple[bool, str]:
        return self.client.call(service, timeout)

    def restart(self, *names: str) -> None:
        for n in names:
            self.nodes[n].process.kill()
            self.nodes[n].process.wait(10)
        for n in names:
            self.nodes[n] = self.launcher.start(n, {"bag_dir": str(self.bag_dir)},
                                                name=f"{n}{len(self.launcher.nodes)}")
        for n in names:
            wait_ready(self.nodes[n])
        self.client.close()  # fresh clients match the new servers at once
        self.client = self._client()  # returns once each service answers
        self.trajs = self.client.inbox(JointTrajectory, "/plan/joint_trajectory")

    def move_to_start(self, model: Any) -> None:
        from std_msgs.msg import String

        from pbd_nodes.qos import COMMAND_QOS

        status = self.client.inbox(String, "/wam/status", COMMAND_QOS)
        pub = self.client.node.create_publisher(JointTrajectory, "/wam/command", COMMAND_QOS)
        deadline = time.monotonic() + 10
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        q0 = model.start_of(model.demo_names[0])
        traj = convert.joint_trajectory(model.robot.joint_names, q0[None, :], [1.0],
                                        stamp=time.time(), flavor="rclpy")
        pub.publish(traj)
        assert status.wait(lambda m: json.loads(m.data)["event"] == "done", timeout=30)
        wait_at_rest(self.client)  # the planner then measures no speed

    def plan(self) -> np.ndarray:
        start = len(self.trajs)
        deadline = time.monotonic() + 30.0
        while True:  # a planner just (re)started may not have the arm's /joint_states yet
            ok, msg = self.call("/planner/plan")
            if ok or "/joint_states" not in msg or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert ok, msg
        traj = self.trajs.wait(timeout=10, start=start)
        assert traj is not None
        return convert.joint_trajectory_arrays(traj)[1]

    def alive(self) -> None:
        for node in (self.sim, *self.nodes.values()):
            assert node.process.poll() is None, f"{node.name} died; see {node.log_path}"


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    r = Rig(tmp_path_factory.mktemp("rel_srv"))
    try:
        ok, msg = r.call("/learner/learn", 300.0)
        assert ok, msg
        yield r
    finally:
        r.client.close()
        r.launcher.shutdown()


def _in_threads(*calls: Any) -> list[Any]:
    out: list[Any] = [None] * len(calls)

    def run(i: int, fn: Any) -> None:
        out[i] = fn()

    threads = [threading.Thread(target=run, args=(i, fn)) for i, fn in enumerate(calls)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(300)
    assert not any(t.is_alive() for t in threads), "a call never returned (deadlock)"
    return out


def test_two_plans_at_once_and_plans_during_learn(rig: Rig) -> None:
    model = TaskModel.load(rig.bag_dir / "model")
    rig.move_to_start(model)
    reference = rig.plan()
    (a_ok, a_msg), (b_ok, b_msg) = _in_threads(lambda: rig.call("/planner/plan"),
                                             lambda: rig.call("/planner/plan"))
    assert a_ok and b_ok and a_msg == b_msg, (a_msg, b_msg)

    learning = threading.Event()
    learning.set()
    answers: list[tuple[bool, str]] = []

    def plans() -> int:
        n = 0
        while learning.is_set():
            answers.append(rig.call("/planner/plan", 60.0))
            n += 1
        return n

    def learn() -> tuple[bool, str]:
        try:
            return rig.call("/learner/learn", 300.0)
        finally:
            learning.clear()

    (l_ok, l_msg), n = _in_threads(learn, plans)
    assert l_ok, l_msg
    assert n >= 1 and all(ok or msg for ok, msg in answers)
    assert all(ok for ok, _ in answers), [m for ok, m in answers if not ok]
    np.testing.assert_array_equal(rig.plan(), reference)
    rig.alive()


def test_answers_during_ask_are_refused_with_a_reason(rig: Rig) -> None:
    model = TaskModel.load(rig.bag_dir / "model")
    assert model.questions, "the artist demonstrations must raise a question"
    rig.move_to_start(model)
    during: list[tuple[bool, str]] = []

    def ask() -> tuple[bool, str]:
        return rig.call("/teacher_query/ask", 240.0)

    def answer_early() -> None:
        time.sleep(1.5)  # answers sent 1.5 s into the ask, while it still runs
        during.append(rig.call("/teacher_query/prefer_a", 10.0))
        during.append(rig.call("/teacher_query/ask", 10.0))

    (ok, msg), _ = _in_threads(ask, answer_early)
    assert ok, msg
    assert [d[0] for d in during] == [False, False], during
    assert all("busy" in m and "/teacher_query/ask" in m for _, m in during), during
    ok, msg = rig.call("/teacher_query/prefer_a")
    assert ok, msg
    rig.alive()


def _wait_for_save(model_dir: Path, timeout: float) -> bool:
    """Poll (every ms) until a save's temporary ``.model.saving-*`` directory appears next to
    ``model_dir``; False when none appeared within ``timeout``."""
    deadline = time.monotonic() + timeout
    prefix = f".{model_dir.name}.saving-"
    while time.monotonic() < deadline:
        if any(n.startswith(prefix) and n != f"{prefix}old"
               for n in os.listdir(model_dir.parent)):
            return True
        time.sleep(0.001)
    return False


def test_a_save_killed_between_its_renames_loses_nothing(tmp_path: Path) -> None:
    from pbd_core.model import Learner, TaskModel
    from pbd_core.model_storage import STALE_SAVE_SECONDS
    from pbd_msgs_py.read import iter_demo_dirs, read_demonstration

    demos = [read_demonstration(p) for p in list(iter_demo_dirs(ROOT / "bags" / "artist"))[:2]]
    model = Learner().fit(demos)
    path = model.save(tmp_path / "model")
    arrays = (path / "arrays.npz").read_bytes()
    # killed between the renames: the new model complete in its temporary directory,
    # the previous one moved aside, none in place
    stale = tmp_path / ".model.saving-k1ll3d"
    shutil.copytree(path, stale)
    os.replace(path, tmp_path / ".model.old")
    long_ago = time.time() - 2 * STALE_SAVE_SECONDS
    os.utime(stale, (long_ago, long_ago))
    running = tmp_path / ".model.saving-running"  # a save writing right now
    running.mkdir()
    mine = tmp_path / ".model.bak"  # somebody's own copy: never touched
    mine.mkdir()
    os.utime(mine, (long_ago, long_ago))
    assert not (path / "model.json").exists()
    loaded = TaskModel.load(path)
    assert loaded.demo_names == model.demo_names
    assert (path / "arrays.npz").read_bytes() == arrays
    assert not (tmp_path / ".model.old").exists() and not stale.exists()
    assert running.is_dir()
    # and the next save replaces it as usual
    loaded.save(path)
    assert TaskModel.load(path).demo_names == model.demo_names
    assert sorted(p.name for p in tmp_path.iterdir()) == [".model.bak", ".model.saving-running",
                                                          "model"]


def test_kill_and_restart_keep_model_answers_and_plan(rig: Rig) -> None:
    model_dir = rig.bag_dir / "model"
    before = TaskModel.load(model_dir)
    answers = json.loads((model_dir / "answers.json").read_text())
    rig.move_to_start(before)
    planned = rig.plan()

    if before.questions and not answers["answers"]:  # this test run on its own
        service.answer(model_dir, before.questions[0].id, "a")
        answers = json.loads((model_dir / "answers.json").read_text())
    assert answers["answers"], answers  # an answer that must survive the restarts

    # the learner dies in the middle of a learn, while it writes the new model: the
    # saved model stays whole
    killed = threading.Event()
    learn_result: list[tuple[bool, str]] = []
    worker = threading.Thread(target=lambda: learn_result.append(rig.client.call(
        "/learner/learn", 120.0, abort=lambda: "killed" if killed.is_set() else None)))
    worker.start()
    saving = _wait_for_save(model_dir, timeout=60.0)
    learner_pid = rig.nodes["learner"].process.pid
    rig.restart(*SERVICES)
    killed.set()
    worker.join(60)
    assert saving, "no save of the learn was seen before the kill"
    # the save takes tens of ms: on a loaded machine the kill may land just after it;
    # either way the model on disk must be whole (the state between the save's two
    # renames is rebuilt exactly in test_a_save_killed_between_its_renames_loses_nothing)
    assert learn_result, "the learn call neither answered nor saw the kill"
    assert rig.nodes["learner"].process.pid != learner_pid
    after = TaskModel.load(model_dir)
    assert after.demo_names == before.demo_names
    assert json.loads((model_dir / "answers.json").read_text()) == answers
    rig.move_to_start(after)
    np.testing.assert_array_equal(rig.plan(), planned)
    if before.questions:
        ok, msg = rig.call("/teacher_query/prefer_b")
        assert not ok and "no open question" in msg, msg
    ok, msg = rig.call("/learner/learn", 300.0)  # the answers carry over into a new learn
    assert ok, msg
    assert json.loads((model_dir / "answers.json").read_text()) == answers
    np.testing.assert_array_equal(rig.plan(), planned)
    rig.alive()


def test_a_fifo_in_the_bag_directory_is_refused_and_the_learner_keeps_answering(
        rig: Rig) -> None:
    fifo_demo = rig.bag_dir / "demo_099"
    fifo_demo.mkdir()
    os.mkfifo(fifo_demo / "demo_099.mcap")
    try:
        t0 = time.monotonic()
        ok, msg = rig.call("/learner/learn", 120.0)
        assert not ok and "demo_099.mcap" in msg and "FIFO" in msg, msg
        assert time.monotonic() - t0 < 60.0  # refused before opening, not after a hang
    finally:
        shutil.rmtree(fifo_demo)
    ok, msg = rig.call("/learner/learn", 300.0)
    assert ok, msg
    rig.alive()
