"""Task frame in practice: a wand held upright (not rolled with the rig) at three rig
placements spanning +-20 deg and +-5 cm; plans wherever the rig is inside their range,
from wherever the arm is, and refusals that name the cause."""

from __future__ import annotations

import contextlib
import io
import math
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pbd_core.errors import PlanningError
from pbd_core.model import ORIENTATION_LIMIT_DEG, Learner, TaskModel
from pbd_core.robot import RobotModel
from pbd_core.scenarios import (
    SPREAD_PLACEMENTS,
    detected_task_frame,
    generate,
    library,
    load_ground_truth,
    maze_centreline,
    rig_frame,
    user_start,
)
from pbd_core.scenarios import geometry as geo
from pbd_core.task_frame import (
    FramedRobot,
    invert,
    matrix_to_pose,
    transform_points,
)
from pbd_core.tool_symmetry import axis_and_roll
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration, read_plan
from pbd_msgs_py.scenario_bags import write_scenario
from pbd_nodes import cli

PLACEMENTS = SPREAD_PLACEMENTS
"""Rig placements (dx m, dy m, yaw deg) of the three demonstrations."""
CLEARANCE = library.MAZE_HALF_WIDTH - library.WAND_RADIUS
"""Largest distance (m) of the wand's axis from the corridor centreline: 1.5 mm."""
ROLL_OFF = 0.3
"""How far (rad) the user's wrist roll (the last joint) is off at the start."""




def _pose_text(T: np.ndarray) -> str:
    return ",".join(f"{v:.9f}" for v in matrix_to_pose(T))


@pytest.fixture(scope="module")
def wand(tmp_path_factory: pytest.TempPathFactory) -> SimpleNamespace:
    """The demos written as bags and learned with ``pbd learn --space task``."""
    tmp = tmp_path_factory.mktemp("wand")
    scenario = generate("maze", placements=PLACEMENTS, tool_roll="base", max_demos=3)
    write_scenario(scenario, tmp / "bags")
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        assert cli.main(["learn", str(tmp / "bags"), "-o", str(tmp / "model"),
                         "--space", "task"]) == 0
    return SimpleNamespace(scenario=scenario, path=tmp / "model",
                           model=TaskModel.load(tmp / "model"), printed=out.getvalue())


@pytest.mark.slow
def test_the_teacher_keeps_the_wand_axis_and_its_roll_where_asked(tmp_path: Path) -> None:
    """``tool_roll``: held in the base frame, the roll relative to the rig turns with the
    rig's yaw (40 deg apart); rolled with the rig (``pbd scenario --tool-roll rig``, rig
    yaws 0 and 20 deg), it stays put relative to the rig (1-2 deg of hand noise). The
    axis stays vertical either way; the learner infers ``none`` for the second."""
    robot = RobotModel.wam()
    rolls = {}
    sc = generate("maze", placements=[PLACEMENTS[1], PLACEMENTS[2]], tool_roll="base",
                  max_demos=2)
    with contextlib.redirect_stdout(io.StringIO()):
        assert cli.main(["scenario", "maze", "-o", str(tmp_path), "--placements", "2",
                         "--max-demos", "2", "--tool-roll", "rig"]) == 0
    assert load_ground_truth(tmp_path)["tool_roll"] == "rig"
    demos = {"base": sc.demos, "rig": [read_demonstration(p) for p in iter_demo_dirs(tmp_path)]}
    for mode in ("base", "rig"):
        rolls[mode] = []
        for d in demos[mode]:
            R = FramedRobot(robot, d.task_frame).tool_rotations(d.positions[::100])
            tilt, _ = axis_and_roll(R, np.diag([1.0, -1.0, -1.0]))
            assert math.degrees(float(tilt.max())) < 3.0, mode
            spin = np.degrees(np.unwrap(np.arctan2(R[:, 1, 0], R[:, 0, 0])))
            assert np.ptp(spin) < 0.5, (mode, np.ptp(spin))  # held along the path
            rolls[mode].append(float(spin[0]))
        if mode == "rig":
            model = Learner(space="task").fit(demos[mode])
            assert model.tool_symmetry == "none", model.symmetry_evidence
    gap = {m: abs((r[0] - r[1] + 180.0) % 360.0 - 180.0) for m, r in rolls.items()}
    assert gap["base"] == pytest.approx(40.0, abs=5.0) and gap["rig"] < 5.0, gap


@pytest.mark.slow
def test_the_tool_symmetry_is_inferred_and_reported_at_learn_time(wand: SimpleNamespace) -> None:
    model = wand.model
    assert model.config.tool_symmetry is None and model.tool_symmetry == "axial"
    ev = model.symmetry_evidence
    assert ev.roll_deg > 20.0 and ev.axis_deg < 5.0, ev
    assert re.search(r"tool symmetry: axial \(inferred: at \d+ links .* roll about the tool "
                     r"axis differs by [0-9.]+ deg", wand.printed), wand.printed
    assert model.summary()["tool_symmetry"]["setting"] == "axial"
    given = Learner(space="task", tool_symmetry="none").fit(wand.scenario.demos)
    assert given.tool_symmetry == "none" and not given.summary()["tool_symmetry"]["inferred"]



@pytest.mark.slow
def test_plans_at_ten_unseen_placements_from_rolled_starts(wand: SimpleNamespace) -> None:
    """Every plan made, from the arm's own pose (first a turn in place, tool point still),
    0 unsafe poses and segments, the corridor kept relative to the rig, the goal
    reached."""
    model = wand.model
    rng = np.random.default_rng(15)
    centre = maze_centreline()
    figures = []
    for i in range(10):
        w = rng.dirichlet([0.6, 0.6, 0.6])
        placement = w @ np.asarray(PLACEMENTS)
        T_true = rig_frame(placement)
        T = detected_task_frame(T_true, np.random.default_rng(i))
        q0 = user_start(model, T, rng, roll=ROLL_OFF)
        plan = model.plan(q0, task_frame=T)
        framed = FramedRobot(model.robot, T)
        Q = plan.configurations
        np.testing.assert_allclose(Q[0], q0, atol=1e-12)  # from where the arm is
        a = plan.aligned_start
        assert a > 0
        held = framed.tool_positions(Q[: a + 1])
        assert np.linalg.norm(held - held[0], axis=1).max() < 1e-4
        assert np.abs(np.diff(Q, axis=0)).max() < 0.15
        poses, segments = model.grid.path_safe(framed, Q)
        tool_rig = transform_points(invert(T_true), model.robot.tool_positions(Q))
        lateral = geo.distance_to_polyline(tool_rig[:, :2], centre[:, :2])
        goal = float(np.linalg.norm(tool_rig[-1, :2] - centre[-1, :2]))
        axis = model.orientation_deviation(framed, plan)[a:]
        figures.append((np.round(placement, 3).tolist(), int((~poses).sum()),
                        int((~segments).sum()), lateral.max(), axis.max(), goal))
        assert plan.reached_goal and poses.all() and segments.all(), figures[-1]
        assert lateral.max() < CLEARANCE and goal < 0.004, figures[-1]
        assert axis.max() < ORIENTATION_LIMIT_DEG, figures[-1]
    print("placement, unsafe poses, unsafe segments, lateral max m, axis deg, goal m")
    for row in figures:
        print(row)


@pytest.mark.slow
def test_a_rolled_start_is_turned_back_when_the_whole_tool_frame_is_held(
    wand: SimpleNamespace,
) -> None:
    """With ``tool_symmetry="none"`` the start alignment turns the wrist back onto the
    demonstrated roll and the plan holds the whole tool frame; a start whose wand is
    tilted into the walls is refused at the turn, saying so."""
    model = Learner(space="task", tool_symmetry="none").fit(wand.scenario.demos)
    T = detected_task_frame(rig_frame((0.01, -0.01, 5.0)), np.random.default_rng(3))
    framed = FramedRobot(model.robot, T)
    q0 = user_start(model, T, np.random.default_rng(2), roll=ROLL_OFF)
    plan = model.plan(q0, task_frame=T)
    a = plan.aligned_start
    _, R, _ = model.demonstrated_start(framed)
    tilt, roll = axis_and_roll(framed.tool_rotations(plan.configurations[[0, a]]), R)
    assert math.degrees(roll[0]) > 10.0 and math.degrees(max(tilt[1], roll[1])) < 1.0
    assert plan.reached_goal and model.grid.path_safe(framed, plan.configurations)[0].all()
    assert model.orientation_deviation(framed, plan)[a:].max() < ORIENTATION_LIMIT_DEG
    tilted = framed.ik(framed.tool_position(q0), q0, target_direction=[0.5, 0.0, -0.866])
    with pytest.raises(PlanningError, match=r"free space at plan point 0, while the arm "
                                            r"turns in place at the start"):
        model.plan(tilted, task_frame=T)


@pytest.mark.slow
def test_placements_well_outside_the_demonstrated_ones_are_refused_saying_how_far(
    wand: SimpleNamespace,
) -> None:
    model = wand.model
    for placement, deg in (((0.15, 0.0, 40.0), 20.0), ((0.0, -0.15, -40.0), 20.0)):
        T = rig_frame(placement)
        metres, degrees = model.placement_offset(T)
        assert degrees == pytest.approx(deg, abs=0.5) and metres > 0.05
        with pytest.raises(PlanningError) as info:
            model.plan(task_frame=T)
        found = re.search(r"is ([0-9.]+) cm and ([0-9.]+) deg outside the demonstrated "
                          r"placements", str(info.value))
        assert found, str(info.value)
        assert float(found.group(1)) == pytest.approx(100 * metres, abs=0.05)
        assert float(found.group(2)) == pytest.approx(degrees, abs=0.05)
    inside = rig_frame(np.mean(PLACEMENTS, axis=0))
    assert model.outside_placements(inside) == ""


@pytest.mark.slow
def test_start_from_demo_is_that_start_relative_to_the_rig_where_it_is_now(
    wand: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--start-from-demo`` with ``--task-frame`` starts where that demo started relative
    to its rig; refusals never suggest the option just given."""
    T_true = rig_frame((0.02, 0.0, 8.0))
    T = detected_task_frame(T_true, np.random.default_rng(8))
    out = tmp_path / "plan"
    assert cli.main(["plan", str(wand.path), "--task-frame", _pose_text(T),
                     "--start-from-demo", "demo_002", "-o", str(out)]) == 0
    capsys.readouterr()
    demo = wand.scenario.demos[2]
    start_rig = transform_points(invert(wand.scenario.task_frames[demo.name]),
                                 wand.model.robot.tool_position(demo.positions[0]))
    first = transform_points(invert(T_true), read_plan(out).tool_poses[0, :3, 3])
    assert np.linalg.norm(first - start_rig) < 0.003
    far = _pose_text(rig_frame((0.15, 0.0, 40.0)))
    assert cli.main(["plan", str(wand.path), "--task-frame", far, "--start-from-demo",
                     "demo_002", "-o", str(tmp_path / "far")]) == 2
    err = capsys.readouterr().err
    assert "outside the demonstrated placements" in err and "--start-from-demo" not in err
    away = wand.model.start_for(T) + np.array([0.3, 0, 0, 0, 0, 0, 0])
    assert cli.main(["plan", str(wand.path), "--task-frame", _pose_text(T), "--start",
                     ",".join(f"{v:.6f}" for v in away), "-o", str(tmp_path / "away")]) == 2
    err = capsys.readouterr().err
    assert "outside the demonstrated start region" in err and "--start-from-demo NAME" in err


@pytest.mark.slow
def test_negative_values_need_no_equals_sign(
    wand: SimpleNamespace, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    T = detected_task_frame(rig_frame((-0.02, -0.03, -10.0)), np.random.default_rng(4))
    q = wand.model.start_for(T)
    assert q[0] < 0
    start = ",".join(f"{v:.9f}" for v in q)
    assert cli.main(["plan", str(wand.path), "--start", start, "--task-frame",
                     _pose_text(T), "-o", str(tmp_path / "plan")]) == 0
    assert read_plan(tmp_path / "plan").configurations[0, 0] == pytest.approx(q[0], abs=1e-9)
    capsys.readouterr()
    assert cli.main(["plan", str(wand.path), "--task-frame", "-0.6,0,-0.3,0,0,0,1",
                     "-o", str(tmp_path / "behind")]) == 2
    err = capsys.readouterr().err
    assert "outside the demonstrated placements" in err and "expected one argument" not in err
