"""Planner (thesis Alg 6.1 / 6.2) on synthetic demonstrations with the real WAM model,
neighbor graph and occupancy grid."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pbd_core import metrics
from pbd_core.demonstration import Demonstration, Trajectory, resample
from pbd_core.errors import PlanningError, StartRegionError
from pbd_core.neighbor_graph import NeighborGraph
from pbd_core.occupancy import OccupancyGrid
from pbd_core.plan import Plan
from pbd_core.planner import (
    _make_safe,
    plan,
    refine,
    start_region_distance,
    weighted_point_extension,
)
from pbd_core.planner_context import PlannerContext
from pbd_core.robot import RobotModel
from pbd_core.scenarios.geometry import self_intersections

DOWN = np.array([0.0, 0.0, -1.0])
Z = -0.30
D_U = 0.005
PathFn = Callable[[np.ndarray], np.ndarray]


# ---------------------------------------------------------------------- synthetic teacher


def _smooth_noise(rng: np.random.Generator, n: int, sigma: float, width: int, dim: int = 3):
    x = rng.normal(size=(n + 4 * width, dim))
    k = np.exp(-0.5 * (np.arange(-2 * width, 2 * width + 1) / width) ** 2)
    k /= k.sum()
    out = np.stack([np.convolve(x[:, j], k, mode="same") for j in range(dim)], 1)
    out = out[2 * width : 2 * width + n]
    return sigma * out / (out.std(axis=0, keepdims=True) + 1e-12)


def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3 - 2 * u)


def _bump(s: np.ndarray, a: float, b: float) -> np.ndarray:
    """0 outside [a, b], rising smoothly to 1 over the first and last quarter."""
    q = 0.25 * (b - a)
    return _smoothstep((s - a) / q) * _smoothstep((b - s) / q)


def _workspace_demo(
    robot: RobotModel,
    path: PathFn,
    rng: np.random.Generator,
    name: str,
    *,
    n: int = 500,
    wobble: float = 0.004,
    jitter: float = 0.0008,
    speed: float = 0.08,
) -> Demonstration:
    """A tool path on the board with low-frequency wobble and tremor, tracked by IK with
    a posture that varies between demos."""
    s = np.linspace(0.0, 1.0, n)
    P = path(s)
    scale = np.array([1.0, 1.0, 0.3])
    P = P + _smooth_noise(rng, n, wobble, 40) * scale + _smooth_noise(rng, n, jitter, 2) * scale
    P[0] = path(s[:1])[0] + rng.normal(scale=0.001, size=3) * scale
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    v = speed * (1.0 + 0.3 * np.sin(2 * np.pi * s[1:] * rng.uniform(1, 3)))
    t = np.concatenate([[0.0], np.cumsum(seg / v)])
    posture = robot.mid_configuration + rng.normal(scale=0.15, size=robot.n_joints)
    q0 = robot.ik(P[0], posture, target_direction=DOWN, posture=posture)
    Q = robot.track(P, q0, directions=DOWN, posture=posture)
    return Demonstration.from_samples(name, robot.joint_names, t, Q)


def _model(
    robot: RobotModel, demos: list[Demonstration], space: str, d_u: float
) -> tuple[list[Trajectory], OccupancyGrid, NeighborGraph]:
    trajs = [resample(d, robot, space=space, d_u=d_u) for d in demos]
    grid = OccupancyGrid.build(robot, trajs)
    configs = np.concatenate([t.configurations for t in trajs])

    def link_safe(ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
        return grid.segment_safe(robot, configs[ia], configs[ib])

    graph = NeighborGraph.build([t.points for t in trajs], d_u=d_u, link_safe=link_safe)
    return trajs, grid, graph


def _s_curve(s: np.ndarray) -> np.ndarray:
    return np.stack([0.6 + 0.05 * np.sin(1.5 * np.pi * s), -0.2 + 0.4 * s, np.full_like(s, Z)], 1)


LOOP_B, LOOP_A = 0.035, 0.015
LOOP_X0 = 0.58
LOOP_BOTTOM = np.array([LOOP_X0, 0.0])
"""The far side of the loop from the lead-in and lead-out lines (x = LOOP_X0 + 2 b)."""
LOOP_CENTER = np.array([LOOP_X0 + 0.025, 0.0])


def _loop_polyline() -> np.ndarray:
    """Lead-in along +y, one prolate-cycloid loop (crossing itself), lead-out."""
    phi = np.linspace(-np.pi, np.pi, 2000)
    cyc = np.stack([LOOP_X0 + LOOP_B * (1 - np.cos(phi)), LOOP_A * phi - LOOP_B * np.sin(phi)], 1)
    x_top = LOOP_X0 + 2 * LOOP_B
    lead_in = np.stack([np.full(200, x_top), np.linspace(-0.2, cyc[0, 1], 200)], 1)
    lead_out = np.stack([np.full(200, x_top), np.linspace(cyc[-1, 1], 0.2, 200)], 1)
    P = np.concatenate([lead_in[:-1], cyc, lead_out[1:]])
    return np.column_stack([P, np.full(len(P), Z)])


_LOOP = _loop_polyline()
_LOOP_S = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(_LOOP, axis=0), axis=1))])


def _loop(s: np.ndarray) -> np.ndarray:
    u = np.asarray(s) * _LOOP_S[-1]
    return np.stack([np.interp(u, _LOOP_S, _LOOP[:, k]) for k in range(3)], 1)


def _branch(sign: float) -> PathFn:
    def path(s: np.ndarray) -> np.ndarray:
        x = 0.6 + sign * 0.045 * _bump(s, 0.3, 0.7)
        return np.stack([x, -0.2 + 0.4 * s, np.full_like(s, Z)], 1)

    return path


def _straight(s: np.ndarray) -> np.ndarray:
    return np.stack([np.full_like(s, 0.6), -0.2 + 0.4 * s, np.full_like(s, Z)], 1)


def _detour(s: np.ndarray) -> np.ndarray:
    P = _straight(s)
    P[:, 0] += 0.05 * _bump(s, 0.4, 0.6)
    return P


# ---------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.wam()


def _make_s_curve(robot: RobotModel):
    rng = np.random.default_rng(1)
    demos = [_workspace_demo(robot, _s_curve, rng, f"demo_{i:03d}") for i in range(6)]
    return _model(robot, demos, "workspace", D_U)


def _make_joint_set(robot: RobotModel):
    """Noisy joint-space demonstrations: a shared joint-space motion with per-demo
    posture offsets and tremor in every joint."""
    rng = np.random.default_rng(2)
    qa = np.array([-0.3, 0.6, 0.1, 1.6, -0.2, 0.5, 0.0])
    qb = np.array([0.4, 0.9, -0.2, 1.2, 0.3, 0.2, 0.4])
    bend = np.array([0.0, 0.15, 0.2, -0.2, 0.0, 0.1, 0.0])
    demos = []
    n = 600
    s = np.linspace(0, 1, n)[:, None]
    for i in range(6):
        Q = qa + (qb - qa) * s + bend * np.sin(np.pi * s)
        Q = Q + _smooth_noise(rng, n, 0.005, 60, 7) + _smooth_noise(rng, n, 0.001, 2, 7)
        t = np.linspace(0, 6.0 * rng.uniform(0.8, 1.2), n)
        demos.append(Demonstration.from_samples(f"demo_{i:03d}", robot.joint_names, t, Q))
    return _model(robot, demos, "joint", 0.01)


def _make_loop_set(robot: RobotModel):
    rng = np.random.default_rng(3)
    demos = [
        _workspace_demo(robot, _loop, rng, f"demo_{i:03d}", n=900, wobble=0.003)
        for i in range(5)
    ]
    return _model(robot, demos, "workspace", D_U)


def _make_branch_set(robot: RobotModel):
    rng = np.random.default_rng(4)
    demos = [
        _workspace_demo(robot, _branch(+1.0 if i < 3 else -1.0), rng, f"demo_{i:03d}")
        for i in range(6)
    ]
    return _model(robot, demos, "workspace", D_U)


@pytest.fixture(scope="module")
def s_curve(robot: RobotModel):
    return _make_s_curve(robot)


@pytest.fixture(scope="module")
def joint_set(robot: RobotModel):
    return _make_joint_set(robot)


@pytest.fixture(scope="module")
def loop_set(robot: RobotModel):
    return _make_loop_set(robot)


@pytest.fixture(scope="module")
def branch_set(robot: RobotModel):
    return _make_branch_set(robot)


def _mean_demo(trajs: list[Trajectory]) -> tuple[float, float]:
    length = np.mean([metrics.path_length(t.tool_positions) for t in trajs])
    curv = np.mean([metrics.curvature_stats(t.tool_positions)["mean"] for t in trajs])
    return float(length), float(curv)


def _check_quality(p: Plan, trajs: list[Trajectory], robot: RobotModel, grid: OccupancyGrid):
    assert p.reached_goal and p.stop_reason == "goal"
    length, curv = _mean_demo(trajs)
    assert metrics.path_length(p.tool_positions) <= length
    assert metrics.curvature_stats(p.tool_positions)["mean"] < 0.9 * curv
    followed = [trajs[k].tool_positions for k in p.followed_demos()]
    assert metrics.fidelity(p.tool_positions, followed) < 0.02
    ends = np.array([t.tool_positions[-1] for t in trajs])
    assert np.min(np.linalg.norm(ends - p.tool_positions[-1], axis=1)) < 0.01
    assert np.linalg.norm(p.tool_positions[-1] - ends.mean(axis=0)) < 0.01
    assert grid.poses_safe(robot, p.configurations).all()


# ---------------------------------------------------------------------- building blocks


def test_weighted_point_extension_steps_d_u_along_the_weighted_action() -> None:
    nb = np.array([[0.0, 0.01], [0.0, -0.01], [0.0, 0.05]])
    succ = nb + np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]) * 0.005
    p_plus, w = weighted_point_extension(np.zeros(2), nb, succ, 0.005)
    assert np.isclose(np.linalg.norm(p_plus), 0.005)
    # the far neighbour (weight 1/(d_u + 0.05)) pulls the direction up only a little
    assert w[2] < w[0] == pytest.approx(w[1])
    assert 0.0 < p_plus[1] < 0.3 * p_plus[0]
    with pytest.raises(PlanningError):
        weighted_point_extension(np.zeros(2), nb[:2], nb[:2] * np.array([[1, 1], [1, 1]])
                                 + np.array([[1, 0], [-1, 0]]) * 0.005, 0.005)


def test_refine_moves_halfway_to_the_neighbour_cluster() -> None:
    d_u = 0.005
    cluster = np.array([[0.0, 0.0], [0.0005, 0.0], [0.0, 0.0005]])
    p = np.array([0.004, 0.0])
    out = refine(p, cluster, d_u)
    peak = cluster.mean(axis=0)
    assert np.linalg.norm(out - (0.5 * p + 0.5 * peak)) < 2e-4
    assert np.allclose(refine(p, np.empty((0, 2)), d_u), p)


def test_start_region_distance_is_distance_to_the_hull_of_first_points(s_curve) -> None:
    trajs, _, graph = s_curve
    F = np.array([t.points[0] for t in trajs])
    assert start_region_distance(graph, F.mean(axis=0)) < 1e-6
    assert start_region_distance(graph, F[2]) < 1e-6
    far = F.mean(axis=0) + np.array([0.0, 0.0, 0.2])
    d = start_region_distance(graph, far)
    assert 0.19 < d <= 0.2 + 1e-9


# ---------------------------------------------------------------------- plans


def test_workspace_plan_reaches_goal_smoother_shorter_close_and_safe(robot, s_curve) -> None:
    trajs, grid, graph = s_curve
    start = trajs[2].configurations[0]
    p = plan(graph, trajs, start, robot=robot, grid=grid, sdf=grid.nearest_safe_voxel_field())
    _check_quality(p, trajs, robot, grid)
    assert p.space == "workspace" and p.points.shape[1] == 3
    assert np.allclose(p.points, p.tool_positions, atol=2e-4)
    assert len(p.neighbor_history) == len(p)
    assert all(3 <= len(h) <= len(trajs) for h in p.neighbor_history)
    assert np.allclose(p.configurations[0], start)


def test_joint_space_plan_reaches_goal_smoother_shorter_close_and_safe(robot, joint_set) -> None:
    trajs, grid, graph = joint_set
    ctx = PlannerContext(graph, trajs)
    p = plan(ctx, trajs[0].configurations[0], robot=robot, grid=grid,
             sdf=grid.nearest_safe_voxel_field())
    _check_quality(p, trajs, robot, grid)
    assert p.space == "joint"
    assert np.array_equal(p.points, p.configurations)
    assert np.all(p.configurations >= robot.lower) and np.all(p.configurations <= robot.upper)
    steps = np.linalg.norm(np.diff(p.points, axis=0), axis=1)
    assert np.all(steps <= 0.01 * 2.0)


def test_plan_does_not_follow_a_detour(robot) -> None:
    rng = np.random.default_rng(5)
    demos = [_workspace_demo(robot, _straight, rng, f"demo_{i:03d}") for i in range(5)]
    demos.append(_workspace_demo(robot, _detour, rng, "demo_005"))
    trajs, grid, graph = _model(robot, demos, "workspace", D_U)
    p = plan(graph, trajs, trajs[5].configurations[0], robot=robot, grid=grid,
             sdf=grid.nearest_safe_voxel_field())
    assert p.reached_goal
    apex = np.array([0.65, 0.0, Z])
    assert np.min(np.linalg.norm(p.tool_positions - apex, axis=1)) > 0.035
    assert np.max(np.abs(p.tool_positions[:, 0] - 0.6)) < 0.015
    assert metrics.path_length(p.tool_positions) < metrics.path_length(trajs[5].tool_positions)


@pytest.mark.slow
def test_plan_does_the_non_markovian_loop(robot, loop_set) -> None:
    trajs, grid, graph = loop_set
    for t in trajs:
        assert self_intersections(t.tool_positions) >= 1
    p = plan(graph, trajs, trajs[1].configurations[0], robot=robot, grid=grid,
             sdf=grid.nearest_safe_voxel_field())
    assert p.reached_goal
    xy = p.tool_positions[:, :2]
    # it goes all the way round the dowel: far side, and crossing its own path
    assert np.min(np.linalg.norm(xy - LOOP_BOTTOM, axis=1)) < 0.01
    assert self_intersections(p.tool_positions) >= 1
    angle = np.unwrap(np.arctan2(xy[:, 1] - LOOP_CENTER[1], xy[:, 0] - LOOP_CENTER[0]))
    assert abs(angle[-1] - angle[0]) > 1.5 * np.pi
    length, _ = _mean_demo(trajs)
    assert 0.85 * length < metrics.path_length(p.tool_positions) <= length
    # the neighbours never jump ahead to the second pass of the crossing
    prog = np.array([np.median(graph.index[h] / (np.diff(graph.offsets)[graph.demo[h]] - 1))
                     for h in p.neighbor_history])
    assert np.all(np.diff(prog) < 0.1)


@pytest.mark.parametrize("keep", ["a", "b"])
@pytest.mark.slow
def test_forbidden_points_are_never_neighbours_and_select_a_branch(robot, branch_set, keep):
    trajs, grid, graph = branch_set
    sign = {"a": 1.0, "b": -1.0}[keep]
    other = np.array([3, 4, 5]) if keep == "a" else np.array([0, 1, 2])
    y = graph.points[:, 1]
    forbidden = np.isin(graph.demo, other) & (y > -0.1) & (y < 0.04)
    p = plan(graph, trajs, trajs[0].configurations[0], robot=robot, grid=grid,
             sdf=grid.nearest_safe_voxel_field(), forbidden=forbidden)
    assert p.reached_goal
    used = np.concatenate(p.neighbor_history)
    assert not forbidden[used].any()
    mid = np.argmin(np.abs(p.tool_positions[:, 1]))
    assert sign * (p.tool_positions[mid, 0] - 0.6) > 0.03
    inside = np.abs(p.tool_positions[:, 1]) < 0.03
    branch = [trajs[k].tool_positions for k in range(6) if k not in other]
    assert metrics.fidelity(p.tool_positions[inside], branch) < 0.01


@pytest.mark.slow
def test_sdf_corrections_keep_every_pose_in_the_known_safe_space(robot) -> None:
    # two demos per branch: the third neighbour comes from the other branch, and the
    # blend pulls the plan into unknown space near the split unless it is corrected
    rng = np.random.default_rng(4)
    demos = [_workspace_demo(robot, _branch(+1.0 if i < 2 else -1.0), rng, f"demo_{i:03d}")
             for i in range(4)]
    trajs, grid, graph = _model(robot, demos, "workspace", D_U)
    bare = plan(graph, trajs, trajs[0].configurations[0], robot=robot)
    assert bare.corrections == 0
    assert not grid.poses_safe(robot, bare.configurations).all()
    safe = plan(graph, trajs, trajs[0].configurations[0], robot=robot, grid=grid,
                sdf=grid.nearest_safe_voxel_field())
    assert safe.reached_goal and safe.corrections > 0
    assert grid.poses_safe(robot, safe.configurations).all()
    Q = safe.configurations
    assert grid.segment_safe(robot, Q[:-1], Q[1:]).all()


def test_a_step_leaving_the_grid_from_a_safe_pose_is_never_taken_unchecked(robot) -> None:
    """From a safe pose on the edge of the swept space, a step whose straight segment
    leaves it is corrected onto a checked segment or refused (sec. 6.3), never kept."""
    rng = np.random.default_rng(4)
    demos = [_workspace_demo(robot, _branch(+1.0 if i < 2 else -1.0), rng, f"demo_{i:03d}")
             for i in range(4)]
    trajs, grid, _ = _model(robot, demos, "workspace", D_U)
    sdf = grid.nearest_safe_voxel_field()
    lower, upper = np.asarray(robot.lower), np.asarray(robot.upper)
    # across the 9 cm gap between the branches halfway along, from the last safe pose
    # on the way out of one branch
    mid = [len(t.configurations) // 2 for t in trajs]
    qa, qb = trajs[0].configurations[mid[0]], trajs[2].configurations[mid[2]]
    edge, ok = grid.check_line(robot, qa, qb)
    assert not ok and grid.poses_safe(robot, np.stack([edge, qb])).all()
    q, _, verified = _make_safe(robot, grid, sdf, edge, qb, lower, upper)
    # no checked way across and no neighbour to fall back on: refused, or the pose moved
    # off the edge by a checked segment (not across: the gap is never jumped)
    if q is not None:
        assert verified and grid.segment_safe(robot, edge[None], q[None])[0]
        assert grid.poses_safe(robot, q[None])[0]
        assert np.linalg.norm(robot.tool_position(q) - robot.tool_position(edge)) < 0.004
    fallback = np.concatenate(
        [t.configurations[k - 3 : k + 4] for t, k in zip(trajs, mid, strict=True)]
    )
    q, n, verified = _make_safe(robot, grid, sdf, edge, qb, lower, upper, fallback=fallback)
    assert q is not None and n == 1 and verified
    assert grid.segment_safe(robot, edge[None], q[None])[0]
    # from an unsafe pose no segment passes: a safe pose is the way back in
    out = edge + 0.5 * (qb - edge)
    assert not grid.poses_safe(robot, out[None])[0]
    q, _, verified = _make_safe(robot, grid, sdf, out, qb, lower, upper, from_safe=False)
    assert q is not None and not verified and grid.poses_safe(robot, q[None])[0]


def test_start_outside_the_start_region_raises_with_the_distance(robot, s_curve, joint_set):
    trajs, grid, graph = joint_set
    q = trajs[0].configurations[0].copy()
    q[0] += 0.4
    with pytest.raises(StartRegionError) as err:
        plan(graph, trajs, q, robot=robot, grid=grid)
    assert err.value.distance > err.value.tolerance > 0
    assert err.value.distance == pytest.approx(start_region_distance(graph, q), rel=1e-6)
    assert "rad" in str(err.value)
    # a start a little off the first points is accepted
    q_ok = trajs[0].configurations[0] + 0.005
    assert plan(graph, trajs, q_ok, robot=robot, grid=grid,
                sdf=grid.nearest_safe_voxel_field()).reached_goal

    wtrajs, _, wgraph = s_curve
    q = wtrajs[0].configurations[0].copy()
    q[0] += 0.5
    with pytest.raises(StartRegionError) as err:
        plan(wgraph, wtrajs, q, robot=robot)
    assert " m " in str(err.value) and err.value.distance > 0.1


def test_timing_follows_demo_speed_and_respects_velocity_limits(robot, joint_set) -> None:
    trajs, grid, graph = joint_set
    p = plan(graph, trajs, trajs[0].configurations[0], robot=robot, grid=grid)
    t = p.time_from_start
    assert t[0] == 0.0 and np.all(np.diff(t) > 0)
    demo_durations = [tr.times[-1] for tr in trajs]
    assert 0.7 * min(demo_durations) < t[-1] < 1.3 * max(demo_durations)
    rate = np.abs(np.diff(p.configurations, axis=0)) / np.diff(t)[:, None]
    assert np.all(rate <= robot.velocity_limits * (1 + 1e-9))

    # demonstrations 40 times too fast for the arm: the limits, not the demos, set the time
    fast = [Trajectory(tr.name, tr.space, tr.d_u, tr.points, tr.configurations,
                       tr.tool_positions, tr.times / 40.0) for tr in trajs]
    pf = plan(graph, fast, fast[0].configurations[0], robot=robot, grid=grid)
    tf = pf.time_from_start
    assert np.all(np.diff(tf) > 0)
    rate = np.abs(np.diff(pf.configurations, axis=0)) / np.diff(tf)[:, None]
    assert np.all(rate <= robot.velocity_limits * (1 + 1e-9))
    assert np.max(rate / robot.velocity_limits) > 0.95
    assert tf[-1] > 2.0 * t[-1] / 40.0


def test_stop_callback_gives_a_partial_plan(robot, s_curve) -> None:
    trajs, _, graph = s_curve
    seen: list[int] = []

    def stop(step: int, partial: Plan) -> bool:
        seen.append(len(partial))
        return metrics.path_length(partial.tool_positions) > 0.1

    p = plan(graph, trajs, trajs[0].configurations[0], robot=robot, stop=stop)
    assert not p.reached_goal and p.stop_reason == "stopped"
    assert 0.1 < metrics.path_length(p.tool_positions) < 0.1 + 2 * D_U
    assert seen == list(range(2, len(p) + 1))
    assert np.all(np.diff(p.time_from_start) > 0)


def test_plan_is_deterministic_and_bounded_by_max_steps(robot, s_curve) -> None:
    trajs, grid, graph = s_curve
    ctx = PlannerContext(graph, trajs)
    a = plan(ctx, trajs[3].configurations[0], robot=robot, grid=grid)
    b = plan(ctx, trajs[3].configurations[0], robot=robot, grid=grid)
    assert np.array_equal(a.configurations, b.configurations)
    c = plan(ctx, trajs[3].configurations[0], robot=robot, max_steps=10)
    assert len(c) == 11 and c.stop_reason == "max_steps" and not c.reached_goal


def test_bad_inputs_raise_planning_errors(robot, s_curve) -> None:
    trajs, _, graph = s_curve
    with pytest.raises(PlanningError, match="7 finite joint values"):
        plan(graph, trajs, np.zeros(3), robot=robot)
    with pytest.raises(PlanningError, match="forbidden"):
        plan(graph, trajs, trajs[0].configurations[0], robot=robot,
             forbidden=np.zeros(5, dtype=bool))
    with pytest.raises(PlanningError, match="disagree"):
        PlannerContext(graph, trajs[:-1])


def test_plan_step_is_fast_with_twelve_demos(robot) -> None:
    rng = np.random.default_rng(7)
    qa = np.array([-0.3, 0.6, 0.1, 1.6, -0.2, 0.5, 0.0])
    qb = np.array([0.4, 0.9, -0.2, 1.2, 0.3, 0.2, 0.4])
    n = 500
    s = np.linspace(0, 1, n)[:, None]
    trajs = []
    for i in range(12):
        Q = qa + (qb - qa) * s + _smooth_noise(rng, n, 0.01, 50, 7)
        Q += _smooth_noise(rng, n, 0.001, 2, 7)
        demo = Demonstration.from_samples(f"demo_{i:03d}", robot.joint_names,
                                          np.linspace(0, 5, n), Q)
        trajs.append(resample(demo, robot, space="joint", d_u=0.0025))
    graph = NeighborGraph.build([t.points for t in trajs], d_u=0.0025)
    ctx = PlannerContext(graph, trajs)
    plan(ctx, trajs[0].configurations[0], robot=robot, max_steps=20)
    t0 = time.perf_counter()
    p = plan(ctx, trajs[0].configurations[0], robot=robot)
    per_step = (time.perf_counter() - t0) / len(p)
    assert p.reached_goal
    assert per_step < 3e-3


LOOP_BAGS = Path(__file__).resolve().parents[1] / "bags" / "loop"


@pytest.mark.slow
def test_loop_scenario_bags_plan_goes_round_the_dowel() -> None:
    from pbd_core.model import Learner
    from pbd_msgs_py.read import read_demonstrations

    truth = json.loads((LOOP_BAGS / "ground_truth.json").read_text())
    dirs = sorted(p for p in LOOP_BAGS.iterdir() if p.name.startswith("demo_"))
    model = Learner(space="workspace").fit(read_demonstrations(dirs))
    loops = [i for i, n in enumerate(model.demo_names) if truth["labels"][n] == "loop"]
    bypass = next(i for i, n in enumerate(model.demo_names) if truth["labels"][n] != "loop")
    dowel = np.array(truth["obstacles"][0]["center"][:2])
    forbidden = ~np.isin(model.graph.demo, loops)
    p = plan(model.context, model.start_of(model.demo_names[bypass]), robot=model.robot,
             grid=model.grid, sdf=model.sdf, forbidden=forbidden)
    assert p.reached_goal
    xy = p.tool_positions[:, :2]
    turn = np.unwrap(np.arctan2(xy[:, 1] - dowel[1], xy[:, 0] - dowel[0]))
    assert abs(turn[-1] - turn[0]) > 2.5 * np.pi
    assert self_intersections(p.tool_positions) >= 1
    assert model.grid.poses_safe(model.robot, p.configurations).all()
    followed = [model.trajectories[k].tool_positions for k in loops]
    assert metrics.fidelity(p.tool_positions, followed) < 0.01


def test_going_forward_again_after_a_backtrack_is_skipped_but_a_touch_after_one_is_not(
) -> None:
    """After a backtrack (a marked run) the demo's way forward again over the ground it
    backed over is marked too, up to where it turned back. After points marked at the top
    of a touch, the way down to the touch point and back up is not: it goes away from
    there first, so it is the task, not ground covered again."""
    from pbd_core.planner_context import _mark_repasses

    r = 0.015
    # along x to 0.10, back to 0.06, forward again to 0.20 (steps of 0.01)
    x = np.concatenate([np.arange(0.0, 0.10, 0.01), np.arange(0.10, 0.06, -0.01),
                        np.arange(0.06, 0.205, 0.01)])
    X = np.zeros((len(x), 7))
    X[:, 0] = x
    marked = np.zeros(len(x), dtype=bool)
    marked[10:14] = True  # the backtrack 0.10 -> 0.07
    _mark_repasses(X, marked, r)
    assert marked[10:17].all() and not marked[:10].any()
    assert not marked[np.flatnonzero(x > 0.105)].any()

    # along x to 0.10, down 0.05 to a touch point and back up, then on along x
    down = np.arange(0.0, 0.055, 0.01)
    path = np.concatenate([np.c_[np.arange(0.0, 0.10, 0.01), np.zeros(10)],
                           np.c_[np.full(len(down), 0.10), -down],
                           np.c_[np.full(len(down) - 1, 0.10), -down[::-1][1:]],
                           np.c_[np.arange(0.11, 0.20, 0.01), np.zeros(9)]])
    T = np.zeros((len(path), 7))
    T[:, :2] = path
    marked = np.zeros(len(T), dtype=bool)
    marked[10:12] = True  # two points at the top of the touch looked like a backtrack
    _mark_repasses(T, marked, r)
    assert np.flatnonzero(marked).tolist() == [10, 11]


def test_an_overshoot_past_the_goal_made_in_another_posture_is_a_retrace() -> None:
    """A demo whose tool goes 10 cm past its goal and back, the arm coming back in a
    posture 0.03 rad away from the one it passed the goal in (more than `retraces` looks
    for in the joint space): with the tool points the way out past the goal and back is
    marked, and nothing before it; a demo that stands at its goal turning the wrist is
    not marked."""
    from pbd_core.planner_context import retraces

    s = np.linspace(0.0, 1.0, 121)
    tool = np.zeros((121, 3))
    tool[:, 1] = np.where(s <= 0.75, s / 0.75 * 0.6, 0.6 + 0.1 * np.sin(np.pi * (s - 0.75) / 0.25))
    joints = np.zeros((121, 7))
    joints[:, 0] = tool[:, 1] * 2.0
    joints[:, 5] = np.where(s > 0.75, 0.03, 0.0)  # the wrist turned on the way back
    d_u = 0.01
    offsets = np.array([0, 121])
    assert not retraces(joints, offsets, d_u).any()  # the joint space alone misses it
    marked = retraces(joints, offsets, d_u, tool)
    assert marked[95:119].all() and not marked[:90].any()

    stand = np.zeros((60, 7))
    stand[:40, 0] = np.linspace(0.0, 1.2, 40)
    stand[40:, 0] = 1.2
    stand[40:, 6] = np.linspace(0.0, 0.3, 20)  # the wrist turns, the tool stands
    stand_tool = np.zeros((60, 3))
    stand_tool[:, 1] = stand[:, 0] / 2.0
    assert not retraces(stand, np.array([0, 60]), d_u, stand_tool).any()
