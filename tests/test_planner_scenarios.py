"""Planner acceptance on the committed scenario bags.

Each scenario is learned once (joint space, the default) from its bags in
``bags/<name>``; plans start from every demonstration's first configuration and
follow that demonstration's own branch at every question.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pbd_core import metrics
from pbd_core.model import Learner, TaskModel
from pbd_core.plan import Plan
from pbd_core.scenarios import geometry as geo
from pbd_core.scenarios import library
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from tests.generated import novice_bags, novice_set

BAGS = Path(__file__).resolve().parents[1] / "bags"


class Learned:
    def __init__(self, name: str) -> None:
        self.gt = json.loads((BAGS / name / "ground_truth.json").read_text())
        demos = [read_demonstration(p) for p in iter_demo_dirs(BAGS / name)]
        self.model: TaskModel = Learner().fit(demos)
        robot = self.model.robot
        self.tool = [robot.tool_positions(t.configurations) for t in self.model.trajectories]
        self._plans: dict[str, Plan] = {}

    def label(self, name: str) -> str:
        return self.gt["labels"][name]

    def same_branch(self, name: str) -> list[int]:
        lab = self.label(name)
        return [i for i, n in enumerate(self.model.demo_names) if self.label(n) == lab]

    def plan_from(self, name: str, *, smooth: bool = True) -> Plan:
        if not smooth or name not in self._plans:
            i = self.model.demo_index(name)
            branches = {
                q.id: "a" if i in q.demos_a else "b"
                for q in self.model.questions
                if i in q.demos_a or i in q.demos_b
            }
            result = self.model.plan(
                self.model.start_of(name), branches=branches, smooth_result=smooth
            )
            if not smooth:
                return result
            self._plans[name] = result
        return self._plans[name]

    def unsafe(self, plan: Plan) -> int:
        return int(
            np.count_nonzero(~self.model.grid.poses_safe(self.model.robot, plan.configurations))
        )

    def unsafe_segments(self, plan: Plan) -> list[int]:
        """Plan segments that leave the occupancy grid (the SafetyCheck of Alg 5.1)."""
        Q = plan.configurations
        safe = self.model.grid.segment_safe(self.model.robot, Q[:-1], Q[1:])
        return np.flatnonzero(~safe).tolist()


_CACHE: dict[str, Learned] = {}


def learned(name: str) -> Learned:
    if name not in _CACHE:
        _CACHE[name] = Learned(name)
    return _CACHE[name]


ALL = ["maze", "perturbation", "loop", "splits", "artist", "gap", "bumper", "teacher9"]
SINGLE_STRATEGY = ["maze", "bumper"]


@pytest.mark.parametrize("name", ALL)
@pytest.mark.slow
def test_every_plan_reaches_the_goal_safely_and_close_to_its_demos(name: str) -> None:
    s = learned(name)
    for demo in s.model.demo_names:
        plan = s.plan_from(demo)
        assert plan.reached_goal, f"{name}/{demo}: {plan.stop_reason}"
        assert s.unsafe(plan) == 0, f"{name}/{demo}"
        goals = np.array([s.tool[i][-1] for i in s.same_branch(demo)])
        assert np.min(np.linalg.norm(goals - plan.tool_positions[-1], axis=1)) < 0.01
        assert np.all(np.diff(plan.time_from_start) > 0)
        qd = np.abs(np.diff(plan.configurations, axis=0)) / np.diff(plan.time_from_start)[:, None]
        assert np.all(qd <= s.model.robot.velocity_limits * (1 + 1e-9))


@pytest.mark.parametrize("name", ALL)
@pytest.mark.slow
def test_no_plan_segment_leaves_the_swept_space(name: str) -> None:
    """Every straight joint-space segment between consecutive plan poses (what the arm
    executes) stays in the occupancy grid, from every demonstration's start (sec. 6.3),
    including the maze's narrow corridors and the artist's detour."""
    s = learned(name)
    for demo in s.model.demo_names:
        assert s.unsafe_segments(s.plan_from(demo)) == [], f"{name}/{demo}"


@pytest.mark.slow
def test_the_walk_itself_keeps_every_segment_in_the_swept_space() -> None:
    """Before smoothing too (which would only keep such a segment, never repair it)."""
    s = learned("artist")
    for demo in s.model.demo_names:
        raw = s.plan_from(demo, smooth=False)
        assert raw.reached_goal and s.unsafe_segments(raw) == [], demo


@pytest.mark.slow
def test_walks_off_the_edge_of_the_swept_space_where_it_steps_in() -> None:
    """The artist learned at d_u = 0.016 rad (what the joint-space d_u becomes on
    recordings of the arm playing the artist demos at x4, whose samples carry wrist-roll
    excursions): the left branch's demos pass the dowel 12 mm apart, the walk's mean
    lands between them and is corrected onto the swept space, and where the edge of one
    demo's swept sheet steps in by a voxel every straight line onward left the grid,
    so each plan through that branch stopped there ("unsafe"). Corrections now land off
    the edge (`NearestSafeVoxelField.centre`) and every plan through it reaches its goal."""
    demos = [read_demonstration(p) for p in iter_demo_dirs(BAGS / "artist")]
    model = Learner(d_u=0.016).fit(demos)
    q = model.questions[0]
    left = [model.robot.tool_positions(model.trajectories[i].configurations)
            for i in q.demos_a]
    for demo in model.demo_names:
        plan = model.plan(model.start_of(demo), branches={q.id: "a"})
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        poses, segments = model.grid.path_safe(model.robot, plan.configurations)
        assert poses.all() and segments.all(), demo
        assert metrics.fidelity(plan.tool_positions, left) <= 0.02, demo


@pytest.mark.parametrize("name", SINGLE_STRATEGY)
@pytest.mark.slow
def test_single_strategy_plans_are_within_2cm_and_not_longer_than_the_demos(name: str) -> None:
    s = learned(name)
    mean_length = np.mean([metrics.path_length(p) for p in s.tool])
    for demo in s.model.demo_names:
        plan = s.plan_from(demo)
        assert metrics.path_length(plan.tool_positions) <= mean_length
        assert metrics.fidelity(plan.tool_positions, s.tool) <= 0.02


@pytest.mark.parametrize("name", ["perturbation", "loop", "artist", "gap"])
@pytest.mark.slow
def test_branch_plans_stay_within_2cm_of_their_branch(name: str) -> None:
    s = learned(name)
    for demo in s.model.demo_names:
        plan = s.plan_from(demo)
        branch = [s.tool[i] for i in s.same_branch(demo)]
        assert metrics.fidelity(plan.tool_positions, branch) <= 0.02, f"{name}/{demo}"


def test_plans_are_smoother_than_the_demonstrations() -> None:
    """Mean curvature (SPEC 7) of plans below their branch's demos, averaged over scenarios."""
    reductions = []
    for name in ["perturbation", "loop", "artist", "gap", "bumper", "maze"]:
        s = learned(name)
        per = []
        for demo in s.model.demo_names:
            plan = s.plan_from(demo)
            demo_curv = np.mean(
                [metrics.curvature_stats(s.tool[i])["mean"] for i in s.same_branch(demo)]
            )
            per.append(1.0 - metrics.curvature_stats(plan.tool_positions)["mean"] / demo_curv)
        reductions.append(np.mean(per))
        assert np.mean(per) > 0.0, name
    assert np.mean(reductions) > 0.10


@pytest.mark.slow
def test_maze_has_no_short_circuit_links_and_plans_stay_in_the_corridors() -> None:
    s = learned("maze")
    m, robot = s.model, s.model.robot
    configs = np.concatenate([t.configurations for t in m.trajectories])
    a, b = m.graph.inter_links.T
    assert len(a) > 0
    assert np.all(m.grid.segment_safe(robot, configs[a], configs[b]))
    # no link joins parts of the maze far apart along the corridor (the parallel section)
    centre = geo.lift(
        geo.fillet_polyline(library.MAZE_VERTICES, library.MAZE_CORNER_R), library.MAZE_Z
    )
    tool = np.concatenate(s.tool)
    along = np.abs(_progress(tool[a], centre) - _progress(tool[b], centre))
    assert np.max(along) < 0.05
    # the tool point stays in the 5 mm corridors, up to a quarter voxel of the 2 mm
    # occupancy grid (the resolution at which the demonstrated free space is known)
    half_width = s.gt["extra"]["corridor_half_width"]
    tolerance = 0.25 * m.grid.resolution
    for demo in m.demo_names:
        plan = s.plan_from(demo)
        lateral = geo.distance_to_polyline(plan.tool_positions[:, :2], centre[:, :2])
        assert lateral.max() < half_width + tolerance, f"{demo}: {lateral.max() * 1000:.2f} mm"


def test_loop_plans_do_the_loop() -> None:
    s = learned("loop")
    dowel = next(o for o in s.gt["obstacles"] if o["kind"] == "cylinder")
    c = np.asarray(dowel["center"][:2])
    for demo in s.model.demo_names:
        plan = s.plan_from(demo)
        xy = plan.tool_positions[:, :2] - c
        winding = np.sum(np.diff(np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))))
        crosses = geo.self_intersections(plan.tool_positions[:, :2])
        if s.label(demo) == "loop":
            assert abs(winding) > 1.5 * np.pi, demo
            assert crosses >= 1, demo
        else:
            assert abs(winding) < np.pi, demo
            assert crosses == 0, demo


@pytest.mark.parametrize(("name", "kind"), [("artist", "detour"), ("maze", "backtrack")])
def test_the_plan_does_not_follow_a_detour_or_backtrack(name: str, kind: str) -> None:
    s = learned(name)
    demo, event = next(
        (d, e) for d, evs in s.gt["imperfections"].items() for e in evs if e["kind"] == kind
    )
    others = [s.tool[i] for i in s.same_branch(demo) if s.model.demo_names[i] != demo]
    pts = np.asarray(event["points"])
    # the points of the deviation that no other demonstration comes near
    far = pts[np.array([metrics.fidelity(p[None], others) for p in pts]) > 0.004]
    plan = s.plan_from(demo)
    if kind == "detour":
        assert len(far) > 0
        # where the plan comes closest to each point of the detour, it is nearer to
        # the nominal demonstrations than to the detour
        for x in far:
            closest = plan.tool_positions[
                np.argmin(np.linalg.norm(plan.tool_positions - x, axis=1))
            ]
            assert np.linalg.norm(closest - x) > metrics.fidelity(closest[None], others)
        return
    else:
        # a backtrack retraces the corridor: the plan must never go back along it
        centre = geo.lift(
            geo.fillet_polyline(library.MAZE_VERTICES, library.MAZE_CORNER_R), library.MAZE_Z
        )
        progress = _progress(plan.tool_positions, centre)
        assert np.min(np.diff(progress)) > -0.003
    # the plan itself stays with the nominal demonstrations
    assert metrics.fidelity(plan.tool_positions, others) < 0.006


def _progress(P: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Arc length along ``centre`` of the closest centreline point to each of ``P``."""
    from scipy.spatial import cKDTree

    dense = geo.resample_uniform(centre, 0.0005)
    _, i = cKDTree(dense[:, :2]).query(P[:, :2])
    return geo.arc_length(dense)[i]


@pytest.mark.parametrize("name", ["perturbation", "loop"])
@pytest.mark.slow
def test_smoothing_lowers_curvature_and_keeps_to_the_walk_and_the_safe_space(name: str) -> None:
    from pbd_core.smoothing import SMOOTH_MAX_SHIFT
    from pbd_core.smoothing import smooth_walk as smooth

    s = learned(name)
    m, robot = s.model, s.model.robot
    for demo in m.demo_names[:3]:
        raw = m.plan(m.start_of(demo), smooth_result=False)
        out = smooth(raw, robot, m.grid)
        # the walk's kinks go: at least 30 % lower mean curvature (about 60-80 % here)
        assert metrics.curvature_stats(out.tool_positions)["mean"] < 0.7 * (
            metrics.curvature_stats(raw.tool_positions)["mean"]
        )
        assert np.array_equal(out.configurations[[0, -1]], raw.configurations[[0, -1]])
        assert np.all(m.grid.poses_safe(robot, out.configurations))
        was = m.grid.segment_safe(robot, raw.configurations[:-1], raw.configurations[1:])
        now = m.grid.segment_safe(robot, out.configurations[:-1], out.configurations[1:])
        assert np.all(now | ~was)
        # every smoothed tool point lies near the walked path (sliding along it is free)
        dense = metrics.resample_path(raw.tool_positions, 1e-4)
        off = np.min(np.linalg.norm(out.tool_positions[:, None] - dense[None], axis=2), axis=1)
        assert off.max() <= SMOOTH_MAX_SHIFT + 1e-4
        assert np.all(np.diff(out.time_from_start) > 0)


def test_a_start_just_outside_the_swept_space_is_still_smoothed() -> None:
    from pbd_core.smoothing import smooth

    s = learned("perturbation")
    m, robot = s.model, s.model.robot
    q0 = np.asarray(m.start_of(m.demo_names[0]), dtype=float)
    rng = np.random.default_rng(0)
    for _ in range(200):  # a start in the start region whose own pose is outside the grid
        q = q0 + rng.normal(0.0, 0.004, q0.shape)
        if not m.grid.poses_safe(robot, q[None])[0]:
            break
    else:
        pytest.fail("no unsafe start found near the demonstrated one")
    raw = m.plan(q, smooth_result=False)
    out = smooth(raw, robot, m.grid)
    assert metrics.curvature_stats(out.tool_positions)["mean"] < 0.7 * (
        metrics.curvature_stats(raw.tool_positions)["mean"]
    )
    assert np.all(m.grid.poses_safe(robot, out.configurations[1:]))


_NOVICE: dict[str, Learned] = {}


def novice(name: str) -> Learned:
    """A scenario learned from the novice teacher's set (``bags/novice/<name>``)."""
    if name not in _NOVICE:
        s = Learned.__new__(Learned)
        root = BAGS / "novice" / name
        s.gt = json.loads((root / "ground_truth.json").read_text())
        s.model = Learner().fit([read_demonstration(p) for p in iter_demo_dirs(root)])
        s.tool = [s.model.robot.tool_positions(t.configurations) for t in s.model.trajectories]
        s._plans = {}
        _NOVICE[name] = s
    return _NOVICE[name]


@pytest.mark.slow
def test_novice_plans_reach_the_goal_safely_on_their_branch() -> None:
    """On the novice's twelve two-dowel demonstrations (restarts, backtracks, drift, one
    overshooting its goal), every plan reaches its branch's goal with no pose or segment
    outside the occupancy grid and never passes between strategies."""
    from pbd_eval.evaluate import branch_analysis

    s = novice("splits")
    groups = {lab: np.concatenate([s.tool[i] for i, n in enumerate(s.model.demo_names)
                                   if s.label(n) == lab]) for lab in set(s.gt["labels"].values())}
    for demo in s.model.demo_names:
        plan = s.plan_from(demo)
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        assert s.unsafe(plan) == 0 and s.unsafe_segments(plan) == [], demo
        goals = np.array([s.tool[i][-1] for i in s.same_branch(demo)])
        assert np.min(np.linalg.norm(goals - plan.tool_positions[-1], axis=1)) < 0.01, demo
        assert not branch_analysis(plan.tool_positions, groups)["mixes"], demo


@pytest.mark.slow
@pytest.mark.parametrize(("name", "recovery", "shorter"),
                         [("perturbation", 0.85, 0.10), ("gap", 0.7, 0.10), ("maze", 0.65, 0.08)])
def test_novice_plans_recover_the_task_not_the_wobble(name: str, recovery: float,
                                                      shorter: float) -> None:
    """On the novice perturbation, gap and maze sets (backtracks, drift, hesitations) the
    plans shed the demonstrations' retraces and wobble: on average ``shorter`` than the
    demos (the maze's noise-free paths are 9 % shorter than its demos), none longer than
    its demo's noise-free path plus 2 % (a walk that stepped back to where a backtrack
    ended was 4-6 % longer), and most of the way from the demos' mean curvature to the
    noise-free paths' (in the maze, where the task is its corners, only once the plan
    rounds them as the demos do, inside their spread and clear of the walls)."""
    from pbd_core.scenarios import nominal_paths

    s = novice(name)
    noms = nominal_paths(name, seed=s.gt["seed"], teacher="novice")
    demo_len = np.mean([metrics.path_length(p) for p in s.tool])
    demo_k = np.mean([metrics.curvature_stats(p)["mean"] for p in s.tool])
    free_k = np.mean([metrics.curvature_stats(p)["mean"] for p in noms])
    lengths, ks = [], []
    for i, demo in enumerate(s.model.demo_names):
        plan = s.plan_from(demo)
        lengths.append(metrics.path_length(plan.tool_positions))
        ks.append(metrics.curvature_stats(plan.tool_positions)["mean"])
        assert lengths[-1] <= 1.02 * metrics.path_length(noms[i]), demo
        assert s.unsafe(plan) == 0 and s.unsafe_segments(plan) == [], demo
    assert np.mean(lengths) <= (1.0 - shorter) * demo_len
    assert (demo_k - np.mean(ks)) / (demo_k - free_k) >= recovery


def test_checking_the_walk_in_batches_gives_the_walk_checked_step_by_step(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The walk sends its steps to the occupancy grid in batches (`CHECK_BATCH`) and,
    from the first unsafe one, walks again with that step corrected: on the novice artist
    set, where the plan from demo_000 needs corrections, the plan is the very one of
    checking every step as it is taken, and every pose and segment of it is safe."""
    from pbd_core import planner

    s = novice("artist")
    batched = s.plan_from("demo_000", smooth=False)
    monkeypatch.setattr(planner, "CHECK_BATCH", 1)
    stepwise = s.plan_from("demo_000", smooth=False)
    assert stepwise.corrections > 0, "no step needed a correction: nothing was retaken"
    assert batched.corrections == stepwise.corrections
    assert batched.stop_reason == stepwise.stop_reason and batched.reached_goal
    np.testing.assert_array_equal(batched.configurations, stepwise.configurations)
    poses, segments = s.model.grid.path_safe(s.model.robot, batched.configurations)
    assert poses.all() and segments.all()


def test_a_step_whose_segment_fails_the_grid_check_is_not_taken() -> None:
    """The walk's line check (`OccupancyGrid.check_line`) and the segment check the plan
    is held to (`OccupancyGrid.segment_safe`, which also tests the exact midpoint)
    sample a segment a little differently. On the novice maze set this step of 0.017
    rad passes the first and fails the second; a plan that took it had an unsafe
    segment (on a novice maze set of another seed, in two plans of six). The walk takes
    only a pose whose segment passes the segment check."""
    from pbd_core.planner import _make_safe

    s = novice("maze")
    robot, grid = s.model.robot, s.model.grid
    qa = np.array([1.7157410530322809e-01, 1.1913273553463923e+00, 2.5486910897100347e-02,
                   1.7605873929196205e+00, -3.8496399879136634e-03, 1.9680182579219815e-01,
                   -1.0599681064826208e-03])
    qb = np.array([1.7750339137090787e-01, 1.1871628166799517e+00, 1.9368466846949685e-02,
                   1.7603514017651942e+00, 5.7241550959583531e-03, 1.8644144266990320e-01,
                   -1.1784765654298949e-03])
    assert grid.poses_safe(robot, np.stack([qa, qb])).all()
    assert grid.check_line(robot, qa, qb)[1]
    assert not grid.segment_safe(robot, qa[None], qb[None])[0]
    q, _, verified = _make_safe(robot, grid, grid.nearest_safe_voxel_field(), qa, qb,
                                np.asarray(robot.lower), np.asarray(robot.upper))
    assert q is not None and verified
    assert not np.array_equal(q, qb)
    assert grid.segment_safe(robot, qa[None], q[None])[0]


def test_smoothing_keeps_every_segment_a_standing_arm_moved_through() -> None:
    """On a novice teacher9 set of another seed (``bags/novice/seed3``) the walk from
    demo_000 (told its demo's sides) stands still at its tool point while the arm moves.
    The smoothing toward the demos' consensus used to drop those standing poses and join
    the poses either side by a straight segment that left the occupancy grid; the plan
    now has no pose or segment outside it, and reaches the goal."""
    d = BAGS / "novice" / "seed3" / "teacher9"
    model = Learner(seed=0).fit([read_demonstration(p) for p in iter_demo_dirs(d)])
    side = {q.id: "a" if 0 in q.demos_a else "b" for q in model.questions
            if 0 in q.demos_a or 0 in q.demos_b}
    plan = model.plan(model.start_of("demo_000"), branches=side)
    assert plan.reached_goal, plan.stop_reason
    poses, segments = model.grid.path_safe(model.robot, plan.configurations)
    assert poses.all() and segments.all()


def test_a_plan_ends_inside_the_spread_where_the_smoother_smoothing_would_leave_it(
        ) -> None:
    """A novice maze set of seed 11: at a corner the walk
    from demo_000 cuts, `smooth_walk` (the smoother of the two smoothings) carries a pose
    0.9 mm outside the demos' local spread, too far for `into_spread` to bring back. The
    plan is then made from the other smoothing: every point inside the spread, every
    pose and segment in the occupancy grid, at the goal."""
    from pbd_core.consensus import follow_consensus
    from pbd_core.smoothing import into_spread, smooth_across_scales, smooth_walk

    _, model = novice_set("maze", 11)
    robot, grid = model.robot, model.grid
    tools = [t.tool_positions for t in model.trajectories]
    walk = model.plan(model.start_of("demo_000"), smooth_result=False)
    followed = [tools[j] for j in walk.followed_demos()]

    def excess(p: Plan) -> float:
        return metrics.spread_excess(robot.tool_positions(p.configurations), followed)

    by_walk, by_consensus = smooth_walk(walk, robot, grid), follow_consensus(walk, robot, grid)
    k = [metrics.curvature_stats(p.tool_positions)["mean"] for p in (by_walk, by_consensus)]
    assert k[0] < k[1]  # the smoother one
    assert excess(into_spread(smooth_across_scales(by_walk, robot, grid, tools),
                              robot, grid, tools)) > 0.0005
    plan = model.plan(model.start_of("demo_000"))
    assert plan.reached_goal, plan.stop_reason
    assert excess(plan) <= 0.0
    poses, segments = grid.path_safe(robot, plan.configurations)
    assert poses.all() and segments.all()


def _touch_misses(X: np.ndarray, touch_points: np.ndarray) -> np.ndarray:
    """Per touch point, how close (m) the tool path ``X`` comes to it."""
    return np.min(np.linalg.norm(X[:, None] - touch_points[None], axis=2), axis=0)


@pytest.mark.slow
def test_smoothing_across_scales_removes_the_wobble_and_keeps_the_touches() -> None:
    """`smooth_across_scales` smooths as widely as the demonstrations' spread and the grid
    allow: on the novice artist set the plan from demo_000 (the demo with a detour) turns
    at least a quarter less than without it, stays in the known-safe space, no farther
    outside its demos' spread, with the same ends; on the novice bumper set, whose plans
    go out to each touch point and back, every touch is reached as closely as without
    it."""
    from pbd_core.smoothing import smooth

    for name, demo in (("artist", "demo_000"), ("bumper", "demo_001")):
        s = novice(name)
        m, robot = s.model, s.model.robot
        raw = s.plan_from(demo, smooth=False)
        before = smooth(raw, robot, m.grid)
        after = smooth(raw, robot, m.grid, s.tool)
        poses, segments = m.grid.path_safe(robot, after.configurations)
        assert poses.all() and segments.all(), name
        np.testing.assert_array_equal(after.configurations[[0, -1]],
                                      before.configurations[[0, -1]])
        followed = [s.tool[j] for j in after.followed_demos()]
        assert metrics.spread_excess(after.tool_positions, followed) <= max(
            metrics.spread_excess(before.tool_positions, followed), 0.0) + 1e-9, name
        k_before = metrics.curvature_stats(before.tool_positions)["mean"]
        k_after = metrics.curvature_stats(after.tool_positions)["mean"]
        if name == "artist":
            assert k_after < 0.75 * k_before, (k_before, k_after)
        else:
            touch = np.array(s.gt["extra"]["touch_points"])
            assert np.all(_touch_misses(after.tool_positions, touch)
                          <= _touch_misses(before.tool_positions, touch) + 5e-4)


@pytest.mark.slow
@pytest.mark.parametrize("teacher", ["expert", "novice"])
def test_bumper_plans_go_back_out_of_each_touch_the_way_they_came_in(teacher: str) -> None:
    """At each touch point the bumper's task goes down along the tool axis and back up
    the same way, with a sharp corner either side. The plans keep those corners and come
    back out of most touches along their way in (within 0.5 mm), where they used to
    round each touch into a turn of tens of 1/m: at least 70 % of the way from the
    demos' mean curvature to the noise-free paths' on both teachers' sets (and of the
    median on the novice's, whose demos wobble between the touches), 0 unsafe poses or
    segments, every goal reached, and every touch point reached within 4 mm, as the
    demos reach it (within 3.6 mm; the plans used to stop 10-12 mm short of one, and the
    walk turns back up to 7 mm short where its neighbours are in different phases of a
    touch: `smoothing.reach_touches` takes its apex on to where the demos turn back)."""
    from pbd_core.scenarios import nominal_paths

    s = learned("bumper") if teacher == "expert" else novice("bumper")
    noms = nominal_paths("bumper", seed=s.gt["seed"], teacher=teacher)
    touch = np.array(s.gt["extra"]["touch_points"])

    def recovery(stat: str, paths: list[np.ndarray]) -> float:
        demo = np.mean([metrics.curvature_stats(p)[stat] for p in s.tool])
        free = np.mean([metrics.curvature_stats(p)[stat] for p in noms])
        return float((demo - np.mean([metrics.curvature_stats(p)[stat] for p in paths]))
                     / (demo - free))

    plans = []
    for demo in s.model.demo_names:
        plan = s.plan_from(demo)
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        assert s.unsafe(plan) == 0 and s.unsafe_segments(plan) == [], demo
        X = plan.tool_positions
        retraced = 0
        for t in touch:
            a = int(np.argmin(np.linalg.norm(X - t, axis=1)))
            way_in = metrics.resample_path(X[max(a - 8, 0) : a + 1], 1e-4)
            way_out = X[a : a + 6]
            off = np.min(np.linalg.norm(way_out[:, None] - way_in[None], axis=2), axis=1)
            retraced += int(off.max() <= 5e-4)
        assert retraced >= 2, (demo, retraced)
        assert np.all(_touch_misses(X, touch) <= 0.004), (demo, _touch_misses(X, touch))
        plans.append(X)
    assert recovery("mean", plans) >= 0.7
    if teacher == "novice":
        assert recovery("median", plans) >= 0.7


def test_plans_are_brought_back_inside_the_demonstrations_spread() -> None:
    """teacher9's B2 plans came out of the walk and its smoothing up to 1.3 mm outside the
    local spread of the demos they followed (the corner of the consensus box); each is
    brought back inside (`smoothing.into_spread`): no point farther out than the spread,
    from the very start configuration asked for, safe and at the goal."""
    s = learned("teacher9")
    for demo in ("demo_003", "demo_005"):
        plan = s.plan_from(demo)
        followed = [s.tool[j] for j in plan.followed_demos()]
        excess = metrics.LocalSpread(followed).excesses(plan.tool_positions)
        assert float(np.max(excess)) <= 0.0, (demo, float(np.max(excess)))
        np.testing.assert_array_equal(plan.configurations[0], s.model.start_of(demo))
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        assert s.unsafe(plan) == 0 and s.unsafe_segments(plan) == [], demo


def test_a_plan_does_not_follow_a_demo_out_past_the_goal() -> None:
    """A novice splits set (seed 2): demo_007 (B1) goes
    10 cm past the goal and comes back holding the arm in another posture. Its plan stops
    at the goal with the other B1 demos: no point farther than 2 cm from them (it went
    the whole 10 cm out and back, 32 % longer than its noise-free path), no longer than
    that path plus 5 %, safe, at the goal."""
    from pbd_core.scenarios import nominal_paths

    scenario, model = novice_set("splits", 2)
    names = model.demo_names
    own = names.index("demo_007")
    b1 = [i for i, n in enumerate(names) if scenario.label_of(n) == "B1" and i != own]
    branches = {}
    for q in model.questions:
        if own in q.bifurcation.partition_a:
            branches[q.id] = "a"
        elif own in q.bifurcation.partition_b:
            branches[q.id] = "b"
    plan = model.plan(model.trajectories[own].configurations[0], branches=branches)
    assert plan.reached_goal, plan.stop_reason
    poses, segments = model.grid.path_safe(model.robot, plan.configurations)
    assert poses.all() and segments.all()
    others = np.concatenate([model.trajectories[i].tool_positions for i in b1])
    far = np.min(np.linalg.norm(plan.tool_positions[:, None] - others[None], axis=2), axis=1)
    assert far.max() < 0.02
    nominal = nominal_paths("splits", seed=2, teacher="novice")[own]
    assert plan.tool_path_length <= 1.05 * metrics.path_length(nominal)


def test_a_plan_that_into_spread_leaves_outside_is_brought_inside_from_where_it_got(
        ) -> None:
    """A novice maze set (seed 3): the walk from demo_001 passes 1.5 mm outside the
    demos' local spread, and the rounds of `into_spread` leave it 0.02 mm out, the
    poses they held (a round whose move fails a check holds those poses for good) still
    held. Taken again from there, the plan ends inside: every point, every pose and
    segment in the grid, at the goal."""
    _, model = novice_set("maze", 3)
    tools = [t.tool_positions for t in model.trajectories]
    plan = model.plan(model.start_of("demo_001"))
    assert plan.reached_goal, plan.stop_reason
    followed = [tools[j] for j in plan.followed_demos()]
    assert metrics.spread_excess(plan.tool_positions, followed) <= 0.0
    poses, segments = model.grid.path_safe(model.robot, plan.configurations)
    assert poses.all() and segments.all()


def test_a_walk_that_drifts_off_every_demo_in_a_thin_stretch_rejoins_one(
        tmp_path: Path) -> None:
    """A novice loop set of seed 5: at the top of the loop the walk drifts 2 d_u off every
    loop demo in joint space, where the swept space is thin. No straight segment from
    there reaches the neighbours' own recorded poses (nor their next ones), and moving
    off the edge of the swept space gains a fraction of a millimetre a step, so the walk
    used to creep to a halt with no neighbours left. It now rejoins the neighbours'
    demos a few points before or after them: every loop plan goes round the dowel to
    the goal, every pose and segment in the grid."""
    scenario, model = novice_bags("loop", 5, tmp_path)
    dowel = next(o for o in scenario.to_json()["obstacles"] if o["kind"] == "cylinder")
    c = np.asarray(dowel["center"][:2])
    loops = scenario.demos_with("loop")
    assert len(loops) == 3
    for demo in loops:
        side = {q.id: "a" if model.demo_names.index(demo) in q.demos_a else "b"
                for q in model.questions}
        plan = model.plan(model.start_of(demo), branches=side)
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        poses, segments = model.grid.path_safe(model.robot, plan.configurations)
        assert poses.all() and segments.all(), demo
        xy = plan.tool_positions[:, :2] - c
        winding = np.sum(np.diff(np.unwrap(np.arctan2(xy[:, 1], xy[:, 0]))))
        assert abs(winding) > 1.5 * np.pi, demo


def test_a_walk_led_by_the_other_branch_up_to_a_split_finds_its_own(tmp_path: Path) -> None:
    """A novice splits set of seed 1, as read back from its bags: before the B1|B2 split
    the walk from demo_008 (B1) followed B2 demos, which are no neighbours past it, and
    there every B1 demo lay just beyond the widened neighbour radius (5.13 d_u against
    5.11), so the walk stopped with no neighbours 39 steps in. It now looks farther for
    the chosen branch's demos: every plan reaches the goal, passes both dowels on its
    strategy's side, every pose and segment in the grid."""
    scenario, model = novice_bags("splits", 1, tmp_path)
    d1, d2 = (o["center"] for o in scenario.to_json()["obstacles"])
    for i, demo in enumerate(model.demo_names):
        side = {q.id: "a" if i in q.demos_a else "b" for q in model.questions}
        plan = model.plan(model.start_of(demo), branches=side)
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        poses, segments = model.grid.path_safe(model.robot, plan.configurations)
        assert poses.all() and segments.all(), demo
        lab = scenario.labels[i]
        P = plan.tool_positions
        assert (geo.side_of_point(P, d1) < 0) == (lab[0] == "A"), demo
        assert (geo.side_of_point(P, d2) < 0) == (lab[1] == "1"), demo


def test_a_walk_that_goes_to_and_fro_at_a_corner_leaves_no_knot_in_the_plan(
        tmp_path: Path) -> None:
    """A novice maze set of seed 12, as read back from its bags: at two corners walks
    lag their neighbours, and the segment check turns their steps back to a recorded
    pose behind them until the neighbours march on. `follow_consensus` kept those knots
    of a few millimetres, 1-3 rad of turning the task does not have: four of the six
    plans were 16.2-16.9 1/m in mean curvature, the demos 17.3 and the noise-free paths
    12.5. Now the knots are taken out before the plan is drawn onto the consensus:
    every plan is at least half the way from the demos' mean curvature to the task's,
    safe, at the goal."""
    from pbd_core.scenarios import nominal_paths

    _, model = novice_bags("maze", 12, tmp_path)
    robot = model.robot
    demos_k = np.concatenate([metrics.curvature(robot.tool_positions(t.configurations))
                              for t in model.trajectories]).mean()
    task_k = np.concatenate([metrics.curvature(P) for P in
                             nominal_paths("maze", seed=12, teacher="novice")]).mean()
    for demo in model.demo_names:
        plan = model.plan(model.start_of(demo))
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        poses, segments = model.grid.path_safe(robot, plan.configurations)
        assert poses.all() and segments.all(), demo
        k = metrics.curvature(plan.tool_positions).mean()
        assert (demos_k - k) / (demos_k - task_k) >= 0.5, (demo, k, demos_k, task_k)


def test_a_walk_turned_back_at_a_corner_is_not_sent_centimetres_back(tmp_path: Path) -> None:
    """A novice maze set of seed 1, as read back from its bags: at a corner the step of
    two walks failed the segment check, and of the neighbours' recorded poses the one
    nearest the step in the joints that a safe segment reached lay 22 mm back along its
    demo. The walks went back and came again, and their plans were 2.9 % longer than
    the noise-free path. A recorded pose near the step's tool point now comes first:
    every plan is at most 2 % longer than its noise-free path, safe, at the goal."""
    from pbd_core.scenarios import nominal_paths

    _, model = novice_bags("maze", 1, tmp_path)
    nominal = nominal_paths("maze", seed=1, teacher="novice")
    for demo, task in zip(model.demo_names, nominal, strict=True):
        plan = model.plan(model.start_of(demo))
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        poses, segments = model.grid.path_safe(model.robot, plan.configurations)
        assert poses.all() and segments.all(), demo
        over = metrics.path_length(plan.tool_positions) / metrics.path_length(task) - 1.0
        assert over <= 0.02, (demo, over)


def test_every_plan_touches_every_point_the_demos_touch(tmp_path: Path) -> None:
    """A novice bumper set of seed 6, as read back from its bags: every demo comes within
    3.4 mm of each touch point. One point at the top of demo_000's third touch looked
    like the start of a backtrack, and the whole way down and back up after it was taken
    for going forward again over ground already covered (`retraces`), so every plan
    skipped that touch: 53 mm short of it, 12 % shorter than the task. Now every plan
    comes within 5 mm of every touch point, safe, at the goal."""
    scenario, model = novice_bags("bumper", 6, tmp_path)
    touch = np.asarray(scenario.to_json()["extra"]["touch_points"])
    demos = [model.robot.tool_positions(t.configurations) for t in model.trajectories]
    assert max(_touch_misses(D, touch).max() for D in demos) < 0.0035
    for demo in model.demo_names:
        plan = model.plan(model.start_of(demo))
        assert plan.reached_goal, f"{demo}: {plan.stop_reason}"
        poses, segments = model.grid.path_safe(model.robot, plan.configurations)
        assert poses.all() and segments.all(), demo
        assert np.all(_touch_misses(plan.tool_positions, touch) <= 0.005), (
            demo, _touch_misses(plan.tool_positions, touch))
