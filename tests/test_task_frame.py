"""Task-frame-relative teaching: demos at 3 rig placements, plans for a 4th."""

from __future__ import annotations

import json
import math
import os
import re
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pbd_core.errors import (
    LearningError,
    PlanningError,
    StartRegionError,
    TaskFrameError,
)
from pbd_core.model import ORIENTATION_LIMIT_DEG, Learner, TaskModel
from pbd_core.occupancy import OccupancyGrid
from pbd_core.planner import plan as plan_walk
from pbd_core.robot import RobotModel
from pbd_core.scenarios import (
    BOARD_FRAME,
    HELD_OUT_PLACEMENT,
    detect_task_frame,
    load_ground_truth,
    maze_centreline,
    rig_frame,
)
from pbd_core.scenarios import geometry as geo
from pbd_core.task_frame import (
    FramedRobot,
    invert,
    matrix_to_pose,
    parse_pose,
    pose_to_matrix,
    robust_mean_pose,
    rotation_angle,
    transform_points,
    yaw_placement,
)
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration, read_plan
from pbd_msgs_py.write import write_demonstration
from pbd_nodes import cli

ROOT = Path(__file__).resolve().parents[1]
MAZE_RIG = ROOT / "bags" / "maze_rig"
ARTIST_RIG = ROOT / "bags" / "artist_rig"
MAZE = ROOT / "bags" / "maze"
GT = load_ground_truth(MAZE_RIG)
CORRIDOR_CLEARANCE = GT["extra"]["corridor_half_width"] - GT["extra"]["wand_radius"]
"""Largest distance (m) of the wand's axis from the corridor centreline before it touches
a wall: 2.5 mm half width minus the 1 mm wand radius."""
AXIS_TOLERANCE_DEG = 5.0


def _lateral(tool_rig: np.ndarray, centre_rig: np.ndarray) -> np.ndarray:
    """Horizontal distance (m) of rig-frame points to the rig-frame centreline."""
    return geo.distance_to_polyline(tool_rig[:, :2], centre_rig[:, :2])



def _in_rig(robot: RobotModel, Q: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    return transform_points(invert(T_true), robot.tool_positions(Q))


@pytest.fixture(scope="module")
def demos() -> list:
    return [read_demonstration(p) for p in iter_demo_dirs(MAZE_RIG)]


@pytest.fixture(scope="module")
def task_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[TaskModel, Path]:
    out = tmp_path_factory.mktemp("task") / "model"
    assert cli.main(["learn", str(MAZE_RIG), "-o", str(out), "--space", "task"]) == 0
    return TaskModel.load(out), out


@pytest.fixture(scope="module")
def held_out() -> tuple[np.ndarray, np.ndarray]:
    """(true rig frame, detected task frame) of the unseen 4th placement."""
    T = rig_frame(HELD_OUT_PLACEMENT)
    _, poses = detect_task_frame(T, 2.0, np.random.default_rng(7))
    return T, robust_mean_pose(poses)[0]


# --------------------------------------------------------------------------- helpers


def test_pose_helpers_round_trip_and_refuse_bad_quaternions() -> None:
    T = yaw_placement(0.1, -0.2, 25.0, 0.3)
    assert np.allclose(pose_to_matrix(matrix_to_pose(T)), T)
    s = ",".join(f"{v:.12g}" for v in matrix_to_pose(T))
    assert np.allclose(parse_pose(s), T)
    with pytest.raises(TaskFrameError, match="unit quaternion"):
        parse_pose("0,0,0,0,0,0,2")
    with pytest.raises(TaskFrameError, match="7 numbers"):
        parse_pose("0,0,0,1")


def test_framed_robot_expresses_kinematics_in_task_frame() -> None:
    robot = RobotModel.wam()
    T = rig_frame((0.05, 0.08, 20.0))
    fr = FramedRobot(robot, T)
    q = np.array([0.1, 1.1, 0.05, 1.7, 0.1, 0.3, 0.2])
    assert np.allclose(fr.tool_position(q), transform_points(invert(T), robot.tool_position(q)))
    assert np.allclose(fr.tool_pose(q), invert(T) @ robot.tool_pose(q))
    eps = 1e-6
    J = fr.tool_jacobian(q)
    num = np.column_stack([
        (fr.tool_position(q + eps * e) - fr.tool_position(q - eps * e)) / (2 * eps)
        for e in np.eye(7)
    ])
    assert np.allclose(J[:3], num, atol=1e-6)
    target = fr.tool_position(q) + np.array([0.01, -0.02, 0.0])
    R = fr.tool_pose(q)[:3, :3]
    q2 = fr.ik(target, q, target_rotation=R, tol=1e-6)
    assert np.linalg.norm(fr.tool_position(q2) - target) < 1e-5
    P0, P1, _ = fr.collision_capsules(q[None])
    B0, B1, _ = robot.collision_capsules(q[None])
    assert np.allclose(P0, transform_points(invert(T), B0))
    assert np.allclose(P1, transform_points(invert(T), B1))
    assert fr.joint_names == robot.joint_names and np.array_equal(fr.lower, robot.lower)


def test_robust_mean_rejects_gross_detections() -> None:
    T = rig_frame((0.02, -0.1, 25.0))
    _, poses = detect_task_frame(T, 30.0, np.random.default_rng(3))
    poses[::40, :3, 3] += 0.05  # false detections 5 cm off
    est, rejected = robust_mean_pose(poses)
    assert rejected >= len(poses[::40])
    assert np.linalg.norm(est[:3, 3] - T[:3, 3]) < 2e-4
    assert math.degrees(float(rotation_angle(est[:3, :3], T[:3, :3]))) < 0.05


@pytest.mark.slow
def test_bags_carry_the_task_frame(demos: list, tmp_path: Path) -> None:
    placements = GT["task_frames"]
    for d in demos:
        true = np.asarray(placements[d.name]["true"])
        assert d.task_frame is not None
        assert np.linalg.norm(d.task_frame[:3, 3] - true[:3, 3]) < 5e-4
        assert any("task frame: robust mean" in n for n in d.notes)
    assert len({placements[d.name]["placement"] for d in demos}) >= 3
    short = type(demos[0])(demos[0].name, demos[0].joint_names, demos[0].stamps[::20],
                           demos[0].positions[::20], task_frame=demos[0].task_frame)
    back = read_demonstration(write_demonstration(short, tmp_path / "demo_000"))
    assert np.allclose(back.task_frame, short.task_frame, atol=1e-9)
    plain = read_demonstration(next(iter(iter_demo_dirs(MAZE))))
    assert plain.task_frame is None


def test_grid_build_takes_one_robot_per_demo(demos: list) -> None:
    robot = RobotModel.wam()
    frames = [d.task_frame for d in demos[:2]]
    Q = [d.positions[::50] for d in demos[:2]]
    grid = OccupancyGrid.build([FramedRobot(robot, T) for T in frames], Q)
    for T, q in zip(frames, Q, strict=True):
        assert grid.poses_safe(FramedRobot(robot, T), q).all()
    with pytest.raises(LearningError, match="one per demonstration"):
        OccupancyGrid.build([robot], Q)


# --------------------------------------------------------------------------- acceptance


@pytest.mark.slow
def test_task_frame_plan_at_unseen_placement_stays_in_the_corridors(
    task_model: tuple[TaskModel, Path], held_out: tuple[np.ndarray, np.ndarray]
) -> None:
    model, _ = task_model
    T_true, T_seen = held_out
    assert model.in_task_frame and len(model.task_frames) == 6
    plan = model.plan(task_frame=T_seen)
    assert plan.reached_goal, plan.stop_reason
    framed = FramedRobot(model.robot, T_seen)
    assert int(np.count_nonzero(~model.grid.poses_safe(framed, plan.configurations))) == 0
    tool_rig = _in_rig(model.robot, plan.configurations, T_true)
    lateral = _lateral(tool_rig, maze_centreline())
    assert lateral.max() < CORRIDOR_CLEARANCE, lateral.max()
    # it reaches the goal of the rig where it is now, not where it was demonstrated
    goal_rig = maze_centreline()[-1]
    assert np.linalg.norm(tool_rig[-1, :2] - goal_rig[:2]) < 0.004
    # the demonstrated tool orientation (task frame), at the nearest demonstrated points
    ctx = model.context
    rots = ctx.rotations_for(framed)
    R = framed.tool_rotations(plan.configurations)
    idx = cKDTree(ctx.points).query(plan.points, k=len(model.trajectories))[1]
    axis_err = np.degrees(np.arccos(np.clip(
        np.einsum("ni,nki->nk", R[:, :, 2], rots[idx][:, :, :, 2]).max(axis=1), -1.0, 1.0)))
    assert axis_err.max() < AXIS_TOLERANCE_DEG, axis_err.max()
    # the demos' spin about the wand differs between placements (the arm's posture set
    # it): the wand is inferred symmetric about its axis, and only the axis is held
    assert model.tool_symmetry == "axial", model.symmetry_evidence
    assert model.symmetry_evidence.roll_deg > 15.0 > 5.0 > model.symmetry_evidence.axis_deg
    assert np.all(model.robot.within_limits(plan.configurations))


@pytest.mark.slow
def test_base_frame_models_fail_at_the_unseen_placement(
    demos: list, task_model: tuple[TaskModel, Path], held_out: tuple[np.ndarray, np.ndarray]
) -> None:
    model, _ = task_model
    T_true, T_seen = held_out
    start_here = model.start_for(T_seen)
    framed_true = FramedRobot(model.robot, T_true)
    for space in ("workspace", "joint"):
        base = Learner(space=space).fit(demos)
        try:
            here = base.plan(start_here)
        except StartRegionError:
            pass
        else:  # near a demonstrated start in joint space, but the rig is elsewhere
            assert space == "joint"
            unsafe = ~model.grid.poses_safe(framed_true, here.configurations)
            assert not here.reached_goal or unsafe.any()
        plan = base.plan(base.start_of(demos[0].name))
        unsafe = int(np.count_nonzero(~model.grid.poses_safe(framed_true, plan.configurations)))
        lateral = _lateral(_in_rig(model.robot, plan.configurations, T_true), maze_centreline())
        assert unsafe > 0.5 * len(plan), (space, unsafe, len(plan))
        assert np.median(lateral) > 5 * CORRIDOR_CLEARANCE, (space, np.median(lateral))


@pytest.mark.slow
def test_unreachable_placements_are_refused(task_model: tuple[TaskModel, Path]) -> None:
    model, _ = task_model
    far = rig_frame((0.5, 0.0, 0.0))
    metres, _ = model.placement_offset(far)
    with pytest.raises(PlanningError, match=f"is {100 * metres:.1f} cm and 0.0 deg outside "
                                            "the demonstrated placements"):
        model.plan(task_frame=far)
    # allowed that far, the arm cannot reach the start; the refusal says how far the rig is
    with pytest.raises(PlanningError, match=r"start region is unreachable .* the rig is "
                                            r"[0-9.]+ cm and [0-9.]+ deg outside"):
        model.plan(task_frame=far, placement_margin=(1.0, 90.0))
    with pytest.raises(PlanningError, match=r"out of reach .* at plan point \d+") as info:
        model.plan(task_frame=rig_frame((0.15, 0.0, 30.0)), placement_margin=(1.0, 90.0))
    assert "base frame" in str(info.value) and "deg outside the demonstrated" in str(info.value)


EDGE_PLACEMENT = (0.097, 0.034, -16.8)
"""A placement inside the taught envelope where the wrist cannot hold the demonstrated
tool orientation over the last quarter of the maze (base-frame target 0.83 m out)."""


def _refused_or_safe(model: TaskModel, T: np.ndarray) -> str:
    """Plan at ``T``: "refused" with a reason, or "planned" with the plan checked against
    the grid (poses and segments), the goal, the orientation, limits and joint steps."""
    try:
        plan = model.plan(task_frame=T)
    except PlanningError as exc:
        assert re.search(r"out of reach .*: .* at plan point \d+|is [0-9.]+ cm and [0-9.]+ "
                         r"deg outside the demonstrated placements", str(exc)), str(exc)
        return "refused"
    framed = FramedRobot(model.robot, T)
    Q = plan.configurations
    assert plan.reached_goal, plan.stop_reason
    assert model.grid.poses_safe(framed, Q).all()
    assert model.grid.segment_safe(framed, Q[:-1], Q[1:]).all()
    assert np.linalg.norm(np.diff(plan.tool_positions, axis=0), axis=1).max() < 2 * model.config.d_u
    assert np.abs(np.diff(Q, axis=0)).max() < 0.15
    assert model.orientation_deviation(framed, plan).max() < AXIS_TOLERANCE_DEG
    assert np.all(model.robot.within_limits(Q))
    goal = model.context.points[model.context.last].mean(axis=0)
    assert np.linalg.norm(plan.points[-1] - goal) < 2 * model.config.d_u
    return "planned"


@pytest.mark.slow
def test_a_placement_the_arm_cannot_follow_is_refused_not_planned(
    task_model: tuple[TaskModel, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model, path = task_model
    T = rig_frame(EDGE_PLACEMENT)
    # the walk itself never jumps to a pose recorded with the rig elsewhere
    raw = plan_walk(model.context, model.start_for(T), robot=FramedRobot(model.robot, T),
                    grid=model.grid, sdf=model.sdf)
    assert not raw.reached_goal
    assert np.linalg.norm(np.diff(raw.tool_positions, axis=0), axis=1).max() < 2 * model.config.d_u
    assert _refused_or_safe(model, T) == "refused"
    out = tmp_path / "plan"
    pose = "0.697,0.034,-0.3,0,0,-0.146083,0.989272"
    assert cli.main(["plan", str(path), "--task-frame", pose, "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert "out of reach" in err and "plan point" in err, err
    assert not out.exists()


@pytest.mark.slow
def test_random_placements_are_planned_safely_or_refused(
    task_model: tuple[TaskModel, Path]
) -> None:
    model, _ = task_model
    rng = np.random.default_rng(99)
    outcomes = []
    for _ in range(10):
        r, a, yaw = rng.uniform(0, 0.15), rng.uniform(0, 2 * math.pi), rng.uniform(-30, 30)
        outcomes.append(_refused_or_safe(model, rig_frame((r * math.cos(a), r * math.sin(a),
                                                           yaw))))
    assert outcomes.count("planned") >= 7, outcomes


@pytest.mark.slow
def test_the_orientation_limit_is_a_parameter_checked_after_smoothing(
    task_model: tuple[TaskModel, Path], held_out: tuple[np.ndarray, np.ndarray]
) -> None:
    model, _ = task_model
    _, T_seen = held_out
    plan = model.plan(task_frame=T_seen)
    dev = model.orientation_deviation(FramedRobot(model.robot, T_seen), plan)
    assert 0.0 < dev.max() < ORIENTATION_LIMIT_DEG == AXIS_TOLERANCE_DEG
    limit = round(dev.max() / 2, 3)
    with pytest.raises(PlanningError, match=rf"tool axis leaves .* by [0-9.]+ deg "
                                            rf"\(limit {limit:g}\) at plan point \d+"):
        model.plan(task_frame=T_seen, orientation_limit=limit)


@pytest.mark.slow
def test_cli_plans_for_a_task_frame(
    task_model: tuple[TaskModel, Path], held_out: tuple[np.ndarray, np.ndarray],
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, path = task_model
    T_true, T_seen = held_out
    pose = ",".join(f"{v:.9f}" for v in matrix_to_pose(T_seen))
    out = tmp_path / "plan"
    assert cli.main(["plan", str(path), "--task-frame", pose, "-o", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["plan"]["unsafe_poses"] == 0 and summary["plan"]["reached_goal"]
    bag = read_plan(out)
    assert bag.frame_id == "wam_base"
    rig = transform_points(invert(T_true), bag.tool_poses[:, :3, 3])
    assert _lateral(rig, maze_centreline()).max() < CORRIDOR_CLEARANCE
    bad = tmp_path / "bad"
    assert cli.main(["plan", str(path), "--task-frame", "0.6,0,-0.3,0,0,0,3", "-o",
                     str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "unit quaternion" in err and len(err.splitlines()) == 1 and not bad.exists()


@pytest.mark.slow
def test_mixed_and_frameless_sets_are_refused(demos: list) -> None:
    from dataclasses import replace

    plain = [replace(read_demonstration(p), name=f"plain_{i}")
             for i, p in enumerate(list(iter_demo_dirs(MAZE))[:2])]
    for space in ("task", "workspace", "joint"):
        with pytest.raises(LearningError, match="mixed") as info:
            Learner(space=space).fit([*demos[:2], *plain])
        assert "demo_000" in str(info.value) and "plain_1" in str(info.value)
    with pytest.raises(LearningError, match="needs the task frame"):
        Learner(space="task").fit(plain)


@pytest.fixture(scope="module")
def artist_model() -> TaskModel:
    return Learner(space="task").fit([read_demonstration(p) for p in iter_demo_dirs(ARTIST_RIG)])


@pytest.mark.slow
def test_artist_rig_keeps_its_question_and_both_branches_at_a_new_placement(
    artist_model: TaskModel, held_out: tuple[np.ndarray, np.ndarray]
) -> None:
    model = artist_model
    gt = load_ground_truth(ARTIST_RIG)
    assert model.questions, "the left/right split is lost in the task frame"
    q = model.questions[0]
    sides = {frozenset(gt["labels"][n] for n in q.names_a(model.demo_names)),
             frozenset(gt["labels"][n] for n in q.names_b(model.demo_names))}
    assert sides == {frozenset({"left"}), frozenset({"right"})}
    T_true, T_seen = held_out
    framed = FramedRobot(model.robot, T_seen)
    dowel = transform_points(invert(np.asarray(BOARD_FRAME)), np.asarray(gt["extra"]["dowel"]))
    sides_seen = set()
    for choice in ("a", "b"):
        plan = model.plan(task_frame=T_seen, branches={q.id: choice})
        assert plan.reached_goal
        assert int(np.count_nonzero(~model.grid.poses_safe(framed, plan.configurations))) == 0
        rig = _in_rig(model.robot, plan.configurations, T_true)
        mid = rig[np.argmin(np.abs(rig[:, 1] - dowel[1]))]
        sides_seen.add(int(np.sign(mid[0] - dowel[0])))
    assert sides_seen == {-1, 1}


@pytest.mark.slow
def test_artist_rig_question_is_shown_where_the_rig_is_now(
    artist_model: TaskModel, held_out: tuple[np.ndarray, np.ndarray]
) -> None:
    """The partial plans and the average of a question follow the rig to a new placement
    (thesis 7.2): safe around the rig where it is, ending in the two branches."""
    model = artist_model
    T_true, T_seen = held_out
    q = model.questions[0]
    framed_true = FramedRobot(model.robot, T_true)
    dowel = transform_points(invert(np.asarray(BOARD_FRAME)),
                             np.asarray(load_ground_truth(ARTIST_RIG)["extra"]["dowel"]))

    def side(points: np.ndarray) -> int:
        """Side of the dowel (sign of x, rig frame) where ``points`` pass the dowel's y."""
        return int(np.sign(points[np.argmin(np.abs(points[:, 1] - dowel[1])), 0] - dowel[0]))

    here = model.partial_plans(q.id, task_frame=T_seen)
    recorded = model.partial_plans(q.id)
    ends = {}
    for key in ("a", "reverse", "b"):
        Q = here[key].configurations
        assert int(np.count_nonzero(~model.grid.poses_safe(framed_true, Q))) == 0, key
        # the same motion relative to the rig, so elsewhere on the arm
        assert np.linalg.norm(here[key].tool_positions[-1]
                              - recorded[key].tool_positions[-1]) < 0.01, key
        base_gap = np.linalg.norm(model.robot.tool_positions(Q)[-1]
                                  - model.robot.tool_positions(recorded[key].configurations)[-1])
        assert base_gap > 0.05, (key, base_gap)
        assert int(np.count_nonzero(~model.grid.poses_safe(
            framed_true, recorded[key].configurations))) > 0.5 * len(recorded[key]), key
        ends[key] = _in_rig(model.robot, Q, T_true)[-1]
    np.testing.assert_allclose(here["a"].configurations[0], model.start_for(T_seen))
    sides = {c: {side(model.trajectories[d].tool_positions) for d in demos}
             for c, demos in (("a", q.demos_a), ("b", q.demos_b))}
    assert sides == {"a": {side(ends["a"][None])}, "b": {side(ends["b"][None])}}
    assert side(ends["a"][None]) != side(ends["b"][None])
    averaged = model.averaged_plan(q.id, task_frame=T_seen)
    assert averaged.stop_reason == "left the known-safe space"
    assert model.grid.poses_safe(framed_true, averaged.configurations).all()
    assert _in_rig(model.robot, averaged.configurations, T_true)[-1, 1] < dowel[1]


def _set_string_param(client: Any, node: str, name: str, value: str) -> None:
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    cli = client.node.create_client(SetParameters, f"/{node}/set_parameters")
    assert cli.wait_for_service(timeout_sec=10.0), node
    done = threading.Event()
    future = cli.call_async(SetParameters.Request(parameters=[Parameter(
        name=name, value=ParameterValue(type=ParameterType.PARAMETER_STRING,
                                        string_value=value))]))
    future.add_done_callback(lambda _f: done.set())
    assert done.wait(10.0), f"{node}: set_parameters did not answer"
    assert all(r.successful for r in future.result().results), (node, name, value)
    client.node.destroy_client(cli)


@pytest.mark.ros
def test_teacher_query_node_shows_the_question_where_the_rig_is_now(
    artist_model: TaskModel, tmp_path: Path
) -> None:
    """``/teacher_query/ask`` over DDS with a task-frame model: refused while no
    ``/pbd/task_frame`` arrives; with sim_wam's detector at an unseen placement the three
    partial plans run on the arm around the rig there; ``no_difference`` without a recent
    task frame is refused and records nothing."""
    pytest.importorskip("rclpy")
    from geometry_msgs.msg import PoseStamped
    from trajectory_msgs.msg import JointTrajectory

    from pbd_msgs_py import convert
    from pbd_nodes.clients import SpinningNode
    from pbd_nodes.launcher import Launcher, domain_id_for
    from pbd_nodes.qos import COMMAND_QOS, TASK_FRAME_QOS

    model = artist_model
    q = model.questions[0]
    bag_dir = tmp_path / "bags"
    model.save(bag_dir / "model")
    T_true = rig_frame(HELD_OUT_PLACEMENT)
    framed_true = FramedRobot(model.robot, T_true)
    expected = model.partial_plans(q.id, task_frame=T_true)
    domain = 1 + (domain_id_for(os.getpid()) + 52) % 100
    launcher = Launcher(tmp_path / "logs", domain_id=domain)
    client = None
    try:
        launcher.start("sim_wam", {"rate": 100.0, "scenario": "artist"})
        launcher.start("teacher_query", {"bag_dir": str(bag_dir), "task_frame_max_age": 1.0,
                                         "approach_speed": 2.0})
        client = SpinningNode("task_frame_query_test", domain)
        commands = client.inbox(JointTrajectory, "/wam/command", COMMAND_QOS)
        frames = client.inbox(PoseStamped, "/pbd/task_frame", TASK_FRAME_QOS)
        assert client.triggers.wait_for("/teacher_query/ask", 60.0)
        ok, msg = client.call("/teacher_query/ask")
        assert not ok and f"cannot show question {q.id}" in msg and "no pose received" in msg, msg
        _set_string_param(client, "sim_wam", "rig", ",".join(map(str, HELD_OUT_PLACEMENT)))
        assert frames.wait(timeout=10.0) is not None, "no /pbd/task_frame from sim_wam"
        # eight detections (about 0.5 s at 15 Hz) for the mean the question is shown in; no
        # command may be sent meanwhile
        assert frames.wait(timeout=10.0, start=7) is not None, \
            "sim_wam did not publish eight /pbd/task_frame poses"
        assert len(commands) == 0
        ok, msg = client.call("/teacher_query/ask", 180.0)
        found = re.search(r"in the task frame (\S+) \(x,y,z", msg)
        assert ok and found, msg
        T_node = parse_pose(found.group(1))
        assert np.linalg.norm(T_node[:3, 3] - T_true[:3, 3]) < 2e-3
        framed_node = FramedRobot(model.robot, T_node)
        sent = [np.asarray(convert.joint_trajectory_arrays(m)[1], float)
                for m in commands.messages]
        assert len(sent) == 3
        for Q, key in zip(sent, ("a", "reverse", "b"), strict=True):
            unsafe = ~model.grid.poses_safe(framed_node, Q)
            assert not unsafe.any(), (key, np.flatnonzero(unsafe))
            end = framed_true.tool_positions(Q[-1:])[0]
            assert np.linalg.norm(end - expected[key].tool_positions[-1]) < 0.005, key
        _set_string_param(client, "sim_wam", "rig", "")
        time.sleep(1.5)  # the last pose grows older than task_frame_max_age (1 s)
        ok, msg = client.call("/teacher_query/no_difference")
        assert not ok and "answer not recorded" in msg and "s old" in msg, msg
        answers = json.loads((bag_dir / "model" / "answers.json").read_text())
        assert answers["answers"] == []
        assert launcher.check() == [], f"nodes died; logs in {launcher.log_dir}"
    finally:
        if client is not None:
            client.close()
        codes = launcher.shutdown()
    assert all(c == 0 for c in codes.values()), codes


@pytest.mark.slow
def test_task_frame_bags_of_any_arm_name_its_base_frame(tmp_path: Path) -> None:
    """Task-frame poses given in the robot's own base frame (the UR5's, not the WAM's) are
    read and learned from; poses in a frame that is not the chosen robot's base frame, or
    in several frames, are refused naming the frames."""
    from dataclasses import replace

    from pbd_core.errors import BagError
    from pbd_msgs_py.read import read_task_frame
    from pbd_nodes.service import load_demos

    ur5 = RobotModel.from_name("ur5")
    T = np.eye(4)
    T[:3, 3] = [0.4, 0.1, 0.0]
    src = [read_demonstration(p) for p in iter_demo_dirs(ROOT / "bags" / "ur5" / "maze")][:2]
    (tmp_path / "ours").mkdir()
    (tmp_path / "camera").mkdir()
    ours = [write_demonstration(replace(d, task_frame=T, task_frame_id=ur5.base_link),
                                tmp_path / "ours" / d.name) for d in src]
    demos = load_demos(ours, robot="ur5")
    assert all(d.task_frame_id == ur5.base_link for d in demos)
    assert np.allclose(demos[0].task_frame, T)
    assert np.allclose(read_task_frame(ours[0], base_frame=ur5.base_link)[0], T)
    camera = write_demonstration(replace(src[0], task_frame=T, task_frame_id="camera_link"),
                                 tmp_path / "camera" / "demo_000")
    with pytest.raises(BagError, match=f"camera_link.*{ur5.base_link}"):
        load_demos([camera], robot="ur5")
    with pytest.raises(BagError, match=f"camera_link.*{ur5.base_link}"):
        read_task_frame(camera, base_frame=ur5.base_link)
