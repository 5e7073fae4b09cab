"""The ROS 2 node suite as separate processes over DDS (SPEC 5): replayed artist and maze
bags reach the recorder complete, the live learner / planner agree with the ``pbd learn``
/ ``pbd plan`` CLI on the source bags, every service misuse answers success=False and the
node keeps running, and ``pbd demo`` executes a safe plan along the answered branch."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

pytest.importorskip("rclpy")

from live_suite import call_when_fresh, driving, move_arm, wait_at_rest
from nav_msgs.msg import Path as PathMsg
from trajectory_msgs.msg import JointTrajectory

from pbd_core.model import TaskModel
from pbd_msgs_py import convert
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration, read_plan
from pbd_nodes.bag_player import raw_messages
from pbd_nodes.clients import SpinningNode
from pbd_nodes.launcher import DOMAIN_ENV, Launcher, domain_id_for

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("artist", "maze")
REPLAY_RATE = {"artist": 10.0, "maze": 20.0}
"""Playback rate factors (artist 44 s of demonstrations, maze 173 s): the player and the
recorder use reliable keep-all QoS, so a fast replay slows down rather than drops."""
STARTS = ("demo_000", "demo_003")
"""Plans are compared from these demos' starts (in artist one of each branch)."""
NODES = ("recorder", "learner", "planner", "teacher_query")


def _pbd(*args: str) -> str:
    run = subprocess.run([sys.executable, "-m", "pbd_nodes.cli", *args], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, f"pbd {' '.join(args)}: {run.stdout}{run.stderr}"
    return run.stdout


@dataclass
class OfflineCli:
    """What ``pbd learn`` and ``pbd plan --json`` make of a scenario's source bags."""

    source: Path
    model: TaskModel
    plans: dict[str, Any]
    """Per start demo: the plan bag (`read_plan`) and the printed JSON metrics."""


@pytest.fixture(scope="module")
def source_bags(tmp_path_factory: pytest.TempPathFactory) -> Callable[[str], Path]:
    """The committed bags of a scenario (written by ``pbd scenario`` when absent)."""

    def get(scenario: str) -> Path:
        committed = ROOT / "bags" / scenario
        if committed.is_dir() and iter_demo_dirs(committed):
            return committed
        out = tmp_path_factory.mktemp(f"{scenario}_src")
        _pbd("scenario", scenario, "-o", str(out), "--seed", "0")
        return out

    return get


@pytest.fixture(scope="module")
def offline_cli(tmp_path_factory: pytest.TempPathFactory,
                source_bags: Callable[[str], Path]) -> Callable[[str], OfflineCli]:
    made: dict[str, OfflineCli] = {}

    def get(scenario: str) -> OfflineCli:
        if scenario in made:
            return made[scenario]
        tmp = tmp_path_factory.mktemp(f"cli_{scenario}")
        source = source_bags(scenario)
        model_dir = tmp / "model"
        _pbd("learn", str(source), "-o", str(model_dir), "--seed", "0")
        plans: dict[str, Any] = {}
        for name in STARTS:
            bag = tmp / f"plan_{name}"
            printed = json.loads(_pbd("plan", str(model_dir), "--start-from-demo", name, "-o",
                                      str(bag), "--json"))
            plans[name] = SimpleNamespace(bag=read_plan(bag), metrics=printed["plan"])
        made[scenario] = OfflineCli(source, TaskModel.load(model_dir), plans)
        return made[scenario]

    return get


class Suite:
    def __init__(self, launcher: Launcher, client: SpinningNode, root: Path) -> None:
        self.launcher, self.client, self.root = launcher, client, root
        self.bag_dir = root / "live"
        self.arm_started = False

    def call(self, service: str, timeout: float = 120.0) -> tuple[bool, str]:
        return self.client.call(service, timeout)

    def alive(self) -> None:
        dead = [n for n in self.launcher.check() if not n.startswith("bag_player")]
        assert dead == [], f"nodes died; logs in {self.launcher.log_dir}"

    def use(self, scenario: str) -> Path:
        """Point every node's ``bag_dir`` at the scenario's own directory (set live)."""
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        self.bag_dir = self.root / scenario
        value = ParameterValue(type=ParameterType.PARAMETER_STRING,
                               string_value=str(self.bag_dir))
        for node in NODES:
            cli = self.client.node.create_client(SetParameters, f"/{node}/set_parameters")
            assert cli.wait_for_service(timeout_sec=10.0), node
            done = threading.Event()
            future = cli.call_async(SetParameters.Request(
                parameters=[Parameter(name="bag_dir", value=value)]))
            future.add_done_callback(lambda _f, d=done: d.set())
            assert done.wait(10.0), f"{node}: set_parameters did not answer"
            assert all(r.successful for r in future.result().results), node
            self.client.node.destroy_client(cli)
        return self.bag_dir


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Suite]:
    tmp = tmp_path_factory.mktemp("suite")
    domain = domain_id_for(os.getpid())
    launcher = Launcher(tmp / "logs", domain_id=domain)
    for node in NODES:
        launcher.start(node, {"bag_dir": str(tmp / "live")})
    with driving(launcher, "test_driver", ("/recorder/start", "/learner/learn",
                                           "/planner/plan", "/teacher_query/ask")) as client:
        yield Suite(launcher, client, tmp)


def test_misuse_before_data_answers_false_with_a_reason(suite: Suite) -> None:
    ok, msg = suite.call("/recorder/stop")
    assert not ok and "not recording" in msg
    ok, msg = suite.call("/learner/learn")
    assert not ok and "record demonstrations" in msg
    ok, msg = suite.call("/planner/plan")
    assert not ok and "no model" in msg
    ok, msg = suite.call("/teacher_query/ask")
    assert not ok and "no model" in msg
    ok, msg = suite.call("/teacher_query/prefer_a")
    assert not ok and msg
    ok, msg = suite.call("/recorder/start")
    assert ok
    ok, msg = suite.call("/recorder/start")
    assert not ok and "already recording" in msg
    ok, msg = suite.call("/recorder/stop")
    assert not ok and "no message arrived" in msg
    assert not list(suite.bag_dir.glob("demo_*"))
    suite.alive()


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_replayed_bags_are_recorded_complete(
    suite: Suite, source_bags: Callable[[str], Path], scenario: str
) -> None:
    source = source_bags(scenario)
    sources = iter_demo_dirs(source)
    bag_dir = suite.use(scenario)
    player = suite.launcher.start("bag_player", {"bags": [str(source)],
                                                 "rate": REPLAY_RATE[scenario]},
                                  name=f"bag_player_{scenario}")
    assert player.process.wait(240) == 0, player.log_path.read_text()
    live = iter_demo_dirs(bag_dir)
    assert [p.name for p in live] == [p.name for p in sources]
    for src, rec in zip(sources, live, strict=True):
        a, b = raw_messages(src, "/joint_states"), raw_messages(rec, "/joint_states")
        assert len(b) == len(a)
        assert [d for _, d in b] == [d for _, d in a]
        assert (rec / "metadata.yaml").is_file()
    # the same bytes decode the same; that the recorded bags read back is checked on one
    da, db = read_demonstration(sources[0]), read_demonstration(live[0])
    np.testing.assert_array_equal(db.positions, da.positions)
    np.testing.assert_array_equal(db.stamps, da.stamps)
    suite.alive()


def _start_arm(suite: Suite) -> None:
    """sim_wam as the arm (started after the replays: it publishes /joint_states too)."""
    if not suite.arm_started:
        suite.launcher.start("sim_wam", {"scenario": "artist", "max_demos": 1})
        suite.arm_started = True
        assert suite.client.triggers.wait_for("/sim_wam/go_to_start", 60.0)
        call_when_fresh(suite.client, "/planner/plan", 120.0)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_live_learner_and_planner_match_the_cli(
    suite: Suite, offline_cli: Callable[[str], OfflineCli], scenario: str
) -> None:
    ref = offline_cli(scenario)
    bag_dir = suite.use(scenario)
    ok, msg = suite.call("/learner/learn", 300.0)
    assert ok, msg
    assert f"{len(ref.model.questions)} question(s)" in msg
    live = TaskModel.load(bag_dir / "model")
    assert live.summary()["questions"] == ref.model.summary()["questions"]
    assert live.summary()["inter_links"] == ref.model.summary()["inter_links"]
    assert live.summary()["points_per_demo"] == ref.model.summary()["points_per_demo"]

    first = not suite.arm_started
    _start_arm(suite)
    trajs = suite.client.inbox(JointTrajectory, "/plan/joint_trajectory")
    paths = suite.client.inbox(PathMsg, "/plan/path")
    if first:
        ok, msg = suite.call("/planner/plan")
        assert not ok and "outside the demonstrated start region" in msg
    names = ref.model.robot.joint_names
    for name in STARTS:
        expected = ref.plans[name]
        move_arm(suite.client, names, ref.model.start_of(name))
        wait_at_rest(suite.client)  # the planner then measures no speed
        seen_t, seen_p = len(trajs), len(paths)
        ok, msg = suite.call("/planner/plan")
        assert ok, msg
        assert ("reached the goal" in msg) == expected.metrics["reached_goal"], msg
        traj = trajs.wait(timeout=10, start=seen_t)
        assert traj is not None
        got_names, Q, T = convert.joint_trajectory_arrays(traj)
        assert got_names == names == expected.bag.joint_names
        assert len(Q) == expected.metrics["points"]
        np.testing.assert_allclose(Q, expected.bag.configurations, atol=1e-9, rtol=0)
        np.testing.assert_allclose(T, expected.bag.time_from_start, atol=1e-9, rtol=0)
        path = paths.wait(timeout=10, start=seen_p)
        assert path is not None and path.header.frame_id == "wam_base"
        np.testing.assert_allclose(convert.path_arrays(path), expected.bag.tool_poses,
                                   atol=1e-9, rtol=0)
    suite.alive()


def test_teacher_query_shows_and_records_the_answer(
    suite: Suite, offline_cli: Callable[[str], OfflineCli]
) -> None:
    from std_msgs.msg import String

    offline_model = offline_cli("artist").model
    assert offline_model.questions, "the artist demonstrations must raise a question"
    suite.use("artist")
    _start_arm(suite)
    ok, msg = suite.call("/teacher_query/prefer_a")
    assert not ok and "/teacher_query/ask" in msg
    questions = suite.client.inbox(String, "/pbd/question")
    ok, msg = suite.call("/teacher_query/ask", 180.0)
    assert ok, msg
    q = json.loads(questions.wait(timeout=10).data)
    assert q["id"] == offline_model.questions[0].id
    ok, msg = suite.call("/teacher_query/prefer_b")
    assert ok, msg
    answers = json.loads((suite.bag_dir / "model" / "answers.json").read_text())
    assert [a["answer"] for a in answers["answers"]] == ["b"]
    ok, msg = suite.call("/teacher_query/prefer_a")
    assert not ok and "no open question" in msg
    suite.alive()


def test_pbd_demo_runs_the_whole_loop(tmp_path: Path) -> None:
    _run_and_check_demo(tmp_path, [], ROOT / "bags" / "artist", 0)


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["ur5", "panda"])
def test_pbd_demo_runs_the_whole_loop_on_another_arm(tmp_path: Path, robot: str) -> None:
    _run_and_check_demo(tmp_path, ["--robot", robot], ROOT / "bags" / robot / "artist",
                        {"ur5": 7, "panda": 13}[robot])


def _run_and_check_demo(tmp_path: Path, args: list[str], committed_bags: Path,
                        offset: int) -> None:
    """``pbd demo ARGS`` runs the loop on the simulated arm: the demos it records are the
    committed ones of that arm, the questions are answered as the ground truth says, and
    the plan executed on the arm is safe, reaches the goal and follows the answer."""
    from pbd_nodes.sim_wam import scripted_answer

    out = tmp_path / "demo"
    suite_domain = domain_id_for(os.getpid())
    domain = 1 + (suite_domain + offset) % 100  # differs from the module's suite (1..100)
    env = {**os.environ, "ROS_DOMAIN_ID": str(domain)}  # watchable from the user's shell
    run = subprocess.run([sys.executable, "-m", "pbd_nodes.cli", "demo", *args, "-o", str(out)],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert f"ROS_DOMAIN_ID={domain}" in run.stdout
    assert f"export ROS_DOMAIN_ID={domain}" in run.stdout and "rviz2 -d " in run.stdout
    assert [p.name for p in iter_demo_dirs(out / "bags")] == [f"demo_{i:03d}" for i in range(6)]
    for bag in iter_demo_dirs(out / "bags"):
        # the arm played what the scripted teacher performs: every recorded sample lies on
        # the committed demonstration (its samples are 1 mrad apart; the sim interpolates)
        committed = read_demonstration(committed_bags / bag.name).positions
        off, _ = cKDTree(committed).query(read_demonstration(bag).positions)
        assert off.max() < 0.005, f"{bag.name}: {off.max():.4f} rad off the committed demo"
    assert (out / "model" / "model.json").is_file()
    assert (out / "report" / "report.json").is_file()
    log = (out / "demo.log").read_text()
    assert "x4 speed" in log and "executed on the arm" in log
    assert "nodes shut down cleanly" in log
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["exit_codes"].values()) == {0}

    # the answers are the scripted teacher's (labels of the committed artist bags, which
    # sim_wam's scripted teacher performs with the same seed)
    truth = json.loads((committed_bags / "ground_truth.json").read_text())
    labels = truth["labels"]
    teacher = SimpleNamespace(name="artist", names=list(labels), labels=list(labels.values()),
                              strategies=truth["strategies"])
    assert metrics["questions"]
    assert metrics["answers"] == {q["id"]: scripted_answer(teacher, q)
                                  for q in metrics["questions"]}
    assert set(metrics["answers"].values()) <= {"a", "b"}

    # the plan executed on the arm, checked against the learned model
    final = metrics["final_plan"]
    plan = read_plan(out / "plan")
    assert final["poses"] == len(plan.configurations) > 10
    assert final["unsafe_poses"] == 0
    assert final["unsafe_segments"] == 0
    assert final["reached_goal"] and final["goal_distance"] < 0.01
    assert final["follows_answered_branch"]
    asked = {q["id"]: q for q in metrics["questions"]}
    for b in final["branches"]:
        q = asked[b["question"]]
        answered = metrics["answers"][b["question"]]
        assert b["answer"] == answered == b["followed_branch"]
        assert b["followed_demos"] == q[f"branch_{answered}"]
        assert {labels[d] for d in b["followed_demos"]} == {truth["strategies"][0]}, log
        assert b[f"fidelity_{answered}"] < 0.5 * b[f"fidelity_{'b' if answered == 'a' else 'a'}"]
    model = TaskModel.load(out / "model")
    robot = model.robot
    tool = robot.tool_positions(plan.configurations)
    np.testing.assert_allclose(plan.tool_poses[:, :3, 3], tool, atol=1e-9)


def test_pbd_demo_keeps_an_earlier_output(tmp_path: Path) -> None:
    """Bad arguments fail before anything is created; an earlier output is never touched
    (a second run takes the next free directory)."""
    used = tmp_path / "pbd_demo_out"
    (used / "bags" / "demo_000").mkdir(parents=True)
    for args, env, why in (([], {DOMAIN_ENV: "400"}, "400 is outside 0..101"),
                           (["--domain-id", "-3"], {}, "--domain-id: -3 is outside 0..101"),
                           (["--scenario", "nope"], {}, "--scenario 'nope': not one of"),
                           (["--seed", "-1"], {}, "--seed must be a non-negative integer")):
        environ = {k: v for k, v in os.environ.items() if k != "ROS_DOMAIN_ID"}
        run = subprocess.run([sys.executable, "-m", "pbd_nodes.cli", "demo", *args],
                             cwd=tmp_path, env={**environ, **env}, capture_output=True,
                             text=True, timeout=120)
        assert run.returncode == 2 and why in run.stderr, (args, run.stderr)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["pbd_demo_out"]
    assert [p.name for p in (used / "bags").iterdir()] == ["demo_000"]
    from pbd_nodes.demo import free_output

    assert free_output(used) == tmp_path / "pbd_demo_out-2"
