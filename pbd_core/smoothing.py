"""Safety-checked smoothing of a finished plan (thesis sec. 6.3): wiggles shorter than
a few steps removed where nothing holds the plan in place, never moving a pose out of
the demonstrated occupancy grid or a segment across it."""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from pbd_core.consensus import (
    TURN_BACK_DEG,
    follow_consensus,
    lift_to_tool_path,
    smoothing_spline,
    tool_move_steps,
    turning_back,
)
from pbd_core.metrics import LocalSpread, spread_excess
from pbd_core.occupancy import OccupancyGrid
from pbd_core.plan import Plan
from pbd_core.protocols import Robot

SMOOTH_STIFFNESS = 8.0
"""Scale (in plan steps) of the smoothing spline of `smooth`: wiggles shorter than about
this many steps are removed where nothing holds the plan in place."""
SMOOTH_MAX_SHIFT = 0.004
"""Largest move of a tool point by `smooth` (m): it removes kinks, not features."""
SMOOTH_TOLERANCE = 0.0005
"""Smallest cap (m) on the move of a tool point by `smooth`: where the neighbouring
demos lie close together across the path (a narrow corridor) a point moves at most
their spread, never less than this and never more than `SMOOTH_MAX_SHIFT`."""
SMOOTH_ROUNDS = 12
"""Re-weightings of the smoothing spline per pass before `smooth` gives up on a pass."""
SMOOTH_PASSES = 2
"""Passes of `smooth`, each starting from the previous result with fresh weights; every
pass is bounded by the same caps around the unsmoothed plan."""
WALK_CORNER_CURVATURE = 60.0
"""Curvature (1/m) of the demonstrated tool paths above which `smooth_walk` treats a
turn as part of the task (e.g. a maze corner) and moves the plan there by at most
`SMOOTH_TOLERANCE`."""
SCALES = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
"""Widths (plan steps, the sigma of a Gaussian along the tool path) at which
`smooth_across_scales` smooths, each tried where the narrower ones pass."""
SCALE_SLOPE = 8.0
"""Plan steps over which `smooth_across_scales` changes its width by one of `SCALES`:
a width that changes faster bends the path where it changes."""
SCALE_ROUNDS = 8
"""Rounds of `smooth_across_scales` that narrow the width around failing poses before
a pass keeps its input."""
SCALE_PASSES = 4
"""Passes of `smooth_across_scales`, each from the result of the one before."""
SCALE_TURN = 90.0
"""Largest turn (deg) of the plan and of most of the demonstrations near it across a
width of `smooth_across_scales` (between the chords to the points two widths before and
after): a wider Gaussian would pull the path in at a reversal or a sharp corner of the
task (a touch, out and back). Where only the plan or one demo turns back (a backtrack
the walk followed) it is smoothed away."""
TOUCH_SHARE = 0.75
"""Least share of the demonstrations near a turn-back of the walk (and at least two) that
turn back there too for `smooth_walk` to hold it as a touch of the task: every demo
touches, while a person's backtracks of 1-5 cm fall where they may, and where a corridor
leaves no room two of three demos may back up near each other."""
CORNER_CHORD = 0.01
"""Arc length (m) either side of a demonstrated point over which `smooth_across_scales`
measures the demo's turn there, to find the corners of the task."""
CORNER_TURN = 30.0
"""Smallest turn (deg, over `CORNER_CHORD` either side) of a corner of the task: most
demos near a plan point turn there by at least this, by less than 150 degrees (a turn
back on itself is a touch, not a corner) and by less than `CORNER_CONCENTRATION` times as
much over twice the chord."""
CORNER_CONCENTRATION = 1.5
"""How much more a demo may turn over twice `CORNER_CHORD` than over the chord at a
corner of the task: a corner turns at a point between straight runs (the same turn over
both chords), a bend keeps turning (a circle: twice the turn over twice the chord)."""


SPREAD_PULL_STIFFNESS = 8.0
"""Scale (plan steps) of the smoothing spline that spreads `into_spread`'s moves along the
path: a pose brought back inside the demonstrations' spread takes its neighbours along
over about this many steps, so the path bends gently instead of kinking."""
SPREAD_PULL_MARGIN = 0.0001
"""How far (m) inside the demonstrations' local spread `into_spread` aims a pose."""
SPREAD_PULL_ROUNDS = 6
"""Rounds of `into_spread`: each moves the poses still outside, holding those that fail
the occupancy-grid check where the round before left them."""


def _spread(plan: Plan, n: int) -> np.ndarray:
    """Per pose, how widely the neighbours' tool points lie across the path (m)."""
    tools = plan.neighbor_tools
    if tools is None or len(tools) != n:
        return np.full(n, np.inf)
    tangent = np.gradient(np.asarray(plan.tool_positions, dtype=np.float64), axis=0)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    out = np.zeros(n)
    for i, T in enumerate(tools):
        if len(T) >= 2:
            D = T - T.mean(axis=0)
            D -= np.outer(D @ tangent[i], tangent[i])
            out[i] = float(np.max(np.linalg.norm(D, axis=1)))
    return out


def _task_corners(plan: Plan, n: int) -> np.ndarray:
    """Per pose (n,), whether the plan's neighbours turn there sharply
    (`WALK_CORNER_CURVATURE`): a corner of the task, and the poses beside it."""
    if plan.neighbor_turn is None or len(plan.neighbor_turn) != n:
        return np.zeros(n, dtype=bool)
    turn = (plan.neighbor_turn > WALK_CORNER_CURVATURE).astype(float)
    return gaussian_filter1d(turn, 1.0) > 0.05


class _NewGridFailures:
    """The occupancy-grid check (sec. 6.3) of a smoothed plan against the plan ``Q0`` it
    came from: a pose or segment already unsafe in ``Q0`` (an arm started just outside
    the swept space) is not held against it. No grid: nothing fails."""

    def __init__(self, robot: Robot, grid: OccupancyGrid | None, Q0: np.ndarray) -> None:
        self.robot, self.grid = robot, grid
        if grid is not None:
            self.pose_unsafe = ~grid.poses_safe(robot, Q0)
            self.segment_unsafe = ~grid.segment_safe(robot, Q0[:-1], Q0[1:])

    def poses(self, Q: np.ndarray, at: np.ndarray | None = None) -> np.ndarray:
        """Per pose, whether it is newly unsafe; ``Q`` may hold only the poses ``at``
        (indices into ``Q0``)."""
        if self.grid is None:
            return np.zeros(len(Q), dtype=bool)
        before = self.pose_unsafe if at is None else self.pose_unsafe[at]
        return ~self.grid.poses_safe(self.robot, Q) & ~before

    def segments(self, Q: np.ndarray) -> np.ndarray:
        """Per pose, whether a segment to a neighbour is newly unsafe."""
        bad = np.zeros(len(Q), dtype=bool)
        if self.grid is None:
            return bad
        seg = ~self.grid.segment_safe(self.robot, Q[:-1], Q[1:]) & ~self.segment_unsafe
        bad[:-1] |= seg
        bad[1:] |= seg
        return bad

    def __call__(self, Q: np.ndarray) -> np.ndarray:
        """Per pose, whether it or a segment to a neighbour is newly unsafe."""
        return self.poses(Q) | self.segments(Q)


class _Polyline:
    """A tool path as a dense point set: the distance of any point to the path, and the
    path pose nearest to it (so a pose that slides along the path has not moved)."""

    def __init__(self, P: np.ndarray, step: float = 2e-4) -> None:
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        k = np.maximum(np.ceil(seg / step).astype(np.int64), 1)
        seg_of = np.repeat(np.arange(len(seg)), k)
        first = np.concatenate([[0], np.cumsum(k)[:-1]])
        w = (np.arange(int(k.sum())) - first[seg_of] + 1) / k[seg_of]
        pts = P[seg_of] + w[:, None] * (P[seg_of + 1] - P[seg_of])
        self.points = np.concatenate([P[:1], pts])
        self.pose = np.concatenate([[0], np.rint(seg_of + w).astype(np.int64)])
        self.tree = cKDTree(self.points)

    def query(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d, j = self.tree.query(X)
        return d, self.pose[j]


def smooth_walk(
    plan: Plan,
    robot: Robot,
    grid: OccupancyGrid,
    *,
    stiffness: float = SMOOTH_STIFFNESS,
    max_shift: float = SMOOTH_MAX_SHIFT,
    tolerance: float = SMOOTH_TOLERANCE,
    rounds: int = SMOOTH_ROUNDS,
    passes: int = SMOOTH_PASSES,
    turn_backs: np.ndarray | None = None,
) -> Plan:
    """Smooth a finished plan without leaving the safe space or the demonstrations.

    Alg 6.1 places each pose from the neighbours of that step alone, so a neighbour
    entering or leaving the set (sec. 6.2) leaves a small kink in the path. The
    configurations are replaced by a smoothing spline (`smoothing_spline`) that trades
    closeness to the unsmoothed poses against their second differences. Wherever a pose
    of the spline fails the occupancy-grid check (sec. 6.3, pose and segments) or moves
    its tool point off the unsmoothed path by more than the neighbouring demos spread
    across it there (between ``tolerance`` and ``max_shift``), the weight of that pose
    and its neighbours grows and the spline is solved again, so the plan bends back
    smoothly instead of kinking. A pass that finds no spline passing every check within
    ``rounds`` keeps its input; a pose or segment already unsafe in the unsmoothed plan
    (an arm started just outside the swept space) is not held against it. The ends stay
    fixed; at the task's own sharp turns (`WALK_CORNER_CURVATURE`) and at its turn-backs
    (a touch point: the poses ``turn_backs``, by default wherever the walk turns back on
    itself, `consensus.TURN_BACK_DEG`) a pose and the two beside it move at most
    ``tolerance``. This is the "other cost functions" extension of sec. 6.3, applied
    after the walk so that it is symmetric in time. Timing is recomputed from the
    demonstrated speeds.
    """
    from scipy.ndimage import maximum_filter1d

    Q0 = np.asarray(plan.configurations, dtype=np.float64)
    n = len(Q0)
    if n < 5 or stiffness <= 0 or passes < 1:
        return plan
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    tool0 = np.asarray(robot.tool_positions(Q0), dtype=np.float64)
    path = _Polyline(tool0)
    cap = np.clip(_spread(plan, n), tolerance, max_shift)
    # where the demonstrations themselves turn sharply (a corner of the task, not a kink
    # of the walk) a pose keeps within ``tolerance`` of where the walk put it: sliding
    # along the walk's chords there would cut the corner
    corner = _task_corners(plan, n)
    # and where the task turns back on itself (a touch point): sliding along the way in
    # and out there would pull the tip of the touch in
    backs = turning_back(tool0) if turn_backs is None else np.isin(np.arange(n), turn_backs)
    corner |= np.convolve(backs, np.ones(3), mode="same") > 0
    new_failures = _NewGridFailures(robot, grid, Q0)

    def failing(Q: np.ndarray) -> np.ndarray:
        tool = np.asarray(robot.tool_positions(Q), dtype=np.float64)
        d, nearest = path.query(tool)
        bad = d > cap[nearest]
        bad[corner] |= np.linalg.norm(tool[corner] - tool0[corner], axis=1) > tolerance
        if not bad.any():  # the grid only once the cheap checks pass
            bad |= new_failures(Q)
        return bad

    Q = Q0
    for _ in range(int(passes)):
        weight = np.ones(n)
        weight[[0, -1]] = 1e12
        for attempt in range(int(rounds)):
            cand = np.clip(smoothing_spline(Q, weight, stiffness), lower, upper)
            cand[[0, -1]] = Q0[[0, -1]]
            bad = failing(cand)
            if not bad.any():
                Q = cand
                break
            # the last rounds pin the failing poses where they were
            grow = np.where(bad, 1e12 if attempt >= rounds - 3 else 8.0 * weight, weight)
            weight = np.maximum(maximum_filter1d(grow, 3), weight)
    if Q is Q0:
        return plan
    return plan.retimed(robot, Q)


FINISH_BOTH_WITHIN = 0.05
"""Share by which the mean curvatures of `follow_consensus` and `smooth_walk` may differ
for `smooth` to take both through `smooth_across_scales` and `into_spread`: closer than
this, the smoother of the two before those stages is as often the rougher after them
(on the novice bumper set 16.31 against 16.65 1/m before, 11.56 against about 10.2
after)."""


def smooth(plan: Plan, robot: Robot, grid: OccupancyGrid,
           demo_tools: Sequence[np.ndarray] | None = None) -> Plan:
    """The smoother of two safe smoothings of a finished walk: `follow_consensus` (toward
    the demonstrations' local consensus, inside their spread and the grid's corridors)
    and `smooth_walk` (a smoothing spline held near the walk). Both keep every pose and
    segment in the occupancy grid and the ends fixed; the one with the lower mean
    curvature of the tool path (SPEC 7) is returned, then smoothed further inside the
    demonstrations' spread (`smooth_across_scales`) and brought back inside it where it
    lies outside (`into_spread`), given their tool paths ``demo_tools`` (the plan's
    `Plan.followed_demos` index them; `smooth_walk` then holds the walk's touches where
    those demos touch too). Where the smoother one ends outside the demos'
    local spread, the other is taken through the same stages, and the one inside (or
    nearer inside) is returned; where the two are within `FINISH_BOTH_WITHIN` of each
    other in mean curvature, both are, and the smoother of those inside (or the nearer
    inside) is returned. A stage whose result has more unsafe poses and segments than the
    walk (`OccupancyGrid.path_safe`) is passed over."""
    from pbd_core.metrics import curvature_stats

    def mean_k(p: Plan) -> float:
        return float(curvature_stats(p.tool_positions)["mean"])

    def unsafe(p: Plan) -> int:
        if grid is None:
            return 0
        poses, segments = grid.path_safe(robot, np.asarray(p.configurations))
        return int(np.count_nonzero(~poses) + np.count_nonzero(~segments))

    # no smoothing may leave the plan with more unsafe poses and segments than the walk
    # (none, unless the arm started just outside the swept space)
    limit = unsafe(plan)
    held = None if demo_tools is None else _task_turn_back_poses(plan, robot, demo_tools)
    if held is not None:
        deeper = reach_touches(plan, robot, grid, demo_tools, held)
        if unsafe(deeper) <= limit:
            plan = deeper
    smoothed = [p for p in (follow_consensus(plan, robot, grid),
                            smooth_walk(plan, robot, grid, turn_backs=held))
                if unsafe(p) <= limit]
    if demo_tools is None or not smoothed:
        out = min(smoothed, key=mean_k) if smoothed else plan
        return _split_unsafe_segments(out, robot, grid)

    def finished(p: Plan) -> Plan:
        for stage in (smooth_across_scales, into_spread):
            nxt = stage(p, robot, grid, demo_tools)
            if nxt is not p and unsafe(nxt) <= limit:
                p = nxt
        return p

    # the smoother first; the other where the smoother one ends outside the demos' local
    # spread (`smooth_walk` is held to the walk's path, not to the demos: at a corner the
    # walk cut it can carry a pose out the way the walk went, too far for `into_spread`),
    # or where the two are too close to tell before the stages that follow; of those
    # finished, the one inside the spread (or nearest inside), then the smoother
    ranked = sorted((mean_k(p), i, p) for i, p in enumerate(smoothed))
    close = len(ranked) == 2 and ranked[1][0] <= (1.0 + FINISH_BOTH_WITHIN) * ranked[0][0]
    tried: list[tuple[float, float, Plan]] = []
    for _, _, p in ranked:
        out = finished(p)
        excess = max(_spread_excess(out, robot, demo_tools), 0.0)
        tried.append((excess, mean_k(out), out))
        if excess <= 0.0 and not close:
            break
    return _split_unsafe_segments(min(tried, key=lambda t: t[:2])[2], robot, grid)


def _task_turn_back_poses(plan: Plan, robot: Robot,
                          demo_tools: Sequence[np.ndarray]) -> np.ndarray | None:
    """The apexes where the walk turns back on itself (`consensus.turning_back`) and at
    least `TOUCH_SHARE` of the demos it followed (their tool paths ``demo_tools``) that
    lie near turn back there too (by more than `SCALE_TURN`): a touch of the task, not a
    backtrack of one or two demos; None where the demos are not known (a task frame, or
    a plan that followed none)."""
    followed = plan.followed_demos()
    if robot.task_frame is not None or not followed:
        return None
    spread = LocalSpread([np.asarray(demo_tools[j], dtype=np.float64) for j in followed])
    X = np.asarray(robot.tool_positions(plan.configurations), dtype=np.float64)
    nearest = [tree.query(X) for tree in spread.trees]
    turning, near = _near_demos_flagged(nearest, spread, _demo_turns(spread, 2))
    task = (turning >= TOUCH_SHARE * near) & (turning >= 2)
    return _apexes(X, task & turning_back(X))


TOUCH_REACH = 2.0
"""Radius (walk steps) around an apex of the walk at a touch of the task within which
`reach_touches` looks for the deepest point of each demonstration: the walk steps about
one d_u, so a demo's own apex lies within a step or two of the walk's."""
TOUCH_MIN_DEPTH = 0.0005
"""Least depth (m) by which the demos' apex lies beyond the walk's for `reach_touches` to
move the walk's apex there."""


def reach_touches(plan: Plan, robot: Robot, grid: OccupancyGrid | None,
                  demo_tools: Sequence[np.ndarray], apexes: np.ndarray | None) -> Plan:
    """The walk's apex at each touch of the task (``apexes``: `_task_turn_back_poses`)
    moved to where the demonstrations it followed turn back.

    Alg 6.1 steps about d_u at a time, so where the demos go down to a point and back up
    the walk turns back wherever its step falls: up to half a step short of the point
    every demo touches, or more where its neighbours are in different phases of the
    touch (some still going down, some coming back up), whose actions cancel. Here each
    followed demo's apex is its point deepest along the walk's way in within
    `TOUCH_REACH` steps; where at least `TOUCH_SHARE` of the demos it followed (and two)
    have one, and every one of them lies more than `TOUCH_MIN_DEPTH` deeper than the
    walk's apex (the walk turned back before any demo did), the apex pose is lifted to
    their mean (`lift_to_tool_path`, tool orientation held). It is kept
    only where the pose and its segments to the poses either side pass the occupancy-grid
    check (sec. 6.3). The smoothings after it take the plan back out of each apex the way
    it came in (`follow_consensus`, `smooth_across_scales`)."""
    followed = plan.followed_demos()
    Q = np.asarray(plan.configurations, dtype=np.float64)
    n = len(Q)
    if apexes is None or len(apexes) == 0 or not followed or n < 5:
        return plan
    X = np.asarray(robot.tool_positions(Q), dtype=np.float64)
    step = float(np.median(np.linalg.norm(np.diff(X, axis=0), axis=1)))
    reach = TOUCH_REACH * step
    paths = [np.asarray(demo_tools[j], dtype=np.float64) for j in followed]
    trees = [cKDTree(T) for T in paths]
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    out = Q.copy()
    for k in np.asarray(apexes, dtype=np.int64).tolist():
        if k < 2 or k > n - 3:
            continue
        way_in = X[k] - 0.5 * (X[k - 2] + X[k + 2])
        depth_dir = way_in / max(float(np.linalg.norm(way_in)), 1e-12)
        tips = []
        for T, tree in zip(paths, trees, strict=True):
            near = tree.query_ball_point(X[k], reach)
            if near:
                depth = (T[near] - X[k]) @ depth_dir
                tips.append(T[near[int(np.argmax(depth))]])
        if len(tips) < max(2, TOUCH_SHARE * len(paths)):
            continue
        # only where the walk turns back before every one of them does
        if float(np.min((np.asarray(tips) - X[k]) @ depth_dir)) <= TOUCH_MIN_DEPTH:
            continue
        target = np.mean(tips, axis=0)
        q = lift_to_tool_path(robot, out[k : k + 1], tool_move_steps(robot, out[k : k + 1]),
                              target[None], lower, upper, iters=3)
        if grid is not None and not (
                grid.poses_safe(robot, q).all()
                and grid.segment_safe(robot, np.stack([out[k - 1], q[0]]),
                                      np.stack([q[0], out[k + 1]])).all()):
            continue
        out[k] = q[0]
    return plan if np.array_equal(out, Q) else plan.retimed(robot, out)


def _spread_excess(p: Plan, robot: Robot, demo_tools: Sequence[np.ndarray]) -> float:
    """How far (m) ``p`` leaves the local spread of the demos it followed
    (`metrics.spread_excess`); 0 for a robot seen from a task frame (the demos' tool paths
    lie in another frame) or a plan that followed none."""
    followed = p.followed_demos()
    if robot.task_frame is not None or not followed:
        return 0.0
    return spread_excess(robot.tool_positions(p.configurations),
                         [np.asarray(demo_tools[j], dtype=np.float64) for j in followed])


def smooth_across_scales(
    plan: Plan,
    robot: Robot,
    grid: OccupancyGrid | None,
    demo_tools: Sequence[np.ndarray],
    *,
    scales: Sequence[float] = SCALES,
    slope: float = SCALE_SLOPE,
    rounds: int = SCALE_ROUNDS,
    passes: int = SCALE_PASSES,
) -> Plan:
    """Smooth the tool path of a finished plan as widely as the demonstrations allow,
    pose by pose (the "other cost functions" of thesis sec. 6.3, after the walk).

    The tool path is cut at the task's corners (most demos near it turn there between
    straight runs, `CORNER_TURN`) and turn-backs (the plan and most demos turn back, a
    touch), and each piece is smoothed by a Gaussian along it at each width of
    ``scales`` with its ends held (mirrored through them), so straight runs straighten
    up to a corner and the corner stays as sharp as the demonstrations make it; after a
    turn-back the path goes back out along its smoothed way in, as the task does
    (`_smooth_pieces`). The configurations follow the tool path with the tool
    orientation held (`consensus.lift_to_tool_path`). Each pose takes the
    widest width at which it and every narrower one stay in the occupancy grid, no
    farther outside the local spread of the demos the plan followed
    (`metrics.LocalSpread`) than the input pose, and across no turn of the task within
    its piece (`SCALE_TURN`: the plan and most demos near it turn back); the width then changes
    along the path by at most one of ``scales`` per ``slope`` steps, and between two
    widths the tool points are blended.
    Where the blended plan fails a check (a pose, a segment, the spread) the widths
    around the failure narrow and it is tried again, up to ``rounds`` times, after which
    the pass keeps its input. Each of ``passes`` starts from the result of the one
    before, held to the same spread as the input plan. The ends stay fixed, and a pose
    or segment already unsafe in the input is not held against the result. For a robot
    seen from a task frame the demos' tool paths lie in another frame: the plan is
    returned as it is. Timing is recomputed from the demonstrated speeds.
    """
    Q0 = np.asarray(plan.configurations, dtype=np.float64)
    n = len(Q0)
    followed = [np.asarray(demo_tools[j], dtype=np.float64) for j in plan.followed_demos()]
    if n < 8 or grid is None or not followed or robot.task_frame is not None:
        return plan
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    spread = LocalSpread(followed)
    allowed = np.maximum(spread.excesses(robot.tool_positions(Q0)), 0.0)
    new_failures = _NewGridFailures(robot, grid, Q0)
    index = np.arange(n)

    @functools.cache
    def turns_over(m: int) -> list[np.ndarray]:
        """`_demo_turns` over ``m`` points, found once per plan."""
        return _demo_turns(spread, m)

    demo_corners = [_demo_corners(D) for D in spread.demos]

    def poses_pass(Q: np.ndarray, at: np.ndarray = index) -> np.ndarray:
        ok = spread.within(robot.tool_positions(Q), allowed[at])
        return ok & ~new_failures.poses(Q, at)

    def one_pass(Q_in: np.ndarray) -> np.ndarray | None:
        steps = tool_move_steps(robot, Q_in)

        def lift(X: np.ndarray, at: np.ndarray = index) -> np.ndarray:
            """The poses ``at`` lifted to their tool points ``X`` (ends held)."""
            Q = lift_to_tool_path(robot, Q_in[at], steps[at], X, lower, upper, iters=3)
            held = (at == 0) | (at == n - 1)
            Q[held] = Q_in[at[held]]
            return Q

        X_in = np.asarray(robot.tool_positions(Q_in), dtype=np.float64)
        nearest = [tree.query(X_in) for tree in spread.trees]
        backs = _task_turn_backs(X_in, nearest, spread, turns_over(2))
        corner = _apexes(X_in, _demos_corner(nearest, spread, demo_corners))
        ends = np.union1d(np.union1d(backs, corner), [0, n - 1])
        # a touch goes back out the way it came in: past the corner before it again
        ends = np.union1d(ends, _mirrored_corners(ends, backs, n))
        paths = np.stack([X_in] + [_smooth_pieces(X_in, ends, w, backs, spread.reach)
                                 for w in scales])
        width = np.zeros(n)  # index into ``paths``
        for k in range(1, len(paths)):
            m = math.ceil(2 * scales[k - 1])
            # only the poses that passed every narrower width can take this one
            at = np.flatnonzero(width == k - 1)
            if at.size == 0:
                break
            # a turn of the task: the plan and most of the demos near it turn there
            ok = poses_pass(lift(paths[k, at], at), at) & (
                _turn_within_pieces(X_in, ends, m)[at]
                | _demos_turn_within(nearest, spread, m, turns=turns_over(m))[at])
            width[at[ok]] = k
        for _ in range(int(rounds)):
            # the widest widths that change by at most one rung per ``slope`` steps
            w = np.min(width[None, :] + np.abs(index[:, None] - index[None, :]) / slope, axis=1)
            w[[0, -1]] = 0.0
            lo = np.minimum(np.floor(w).astype(np.int64), len(paths) - 1)
            hi = np.minimum(lo + 1, len(paths) - 1)
            f = (w - lo)[:, None]
            Q = lift((1.0 - f) * paths[lo, index] + f * paths[hi, index])
            bad = ~poses_pass(Q) | new_failures.segments(Q)
            if not bad.any():
                return Q
            width = np.where(bad, np.maximum(np.ceil(w) - 2.0, 0.0),
                             np.minimum(width, np.ceil(w)))
        return None

    Q = Q0
    for _ in range(int(passes)):
        out = one_pass(Q)
        if out is None:
            break
        Q = out
    return plan if Q is Q0 else plan.retimed(robot, Q)


def into_spread(
    plan: Plan,
    robot: Robot,
    grid: OccupancyGrid | None,
    demo_tools: Sequence[np.ndarray],
    *,
    stiffness: float = SPREAD_PULL_STIFFNESS,
    margin: float = SPREAD_PULL_MARGIN,
    rounds: int = SPREAD_PULL_ROUNDS,
) -> Plan:
    """Bring the poses of a finished plan whose tool points lie outside the local spread
    of the demos it followed (`metrics.LocalSpread`) back inside it.

    Each such tool point is moved toward the nearest demonstrated point by its excess
    (and ``margin``); the moves are spread along the path by a smoothing spline
    (``stiffness`` steps) that holds them at the poses outside and the ends at zero, and
    the configurations follow with the tool orientation held (`consensus.lift_to_tool_path`).
    The start stays where it is; the end moves only when it lies outside itself. A pose
    that then fails the occupancy-grid check (the pose, or a segment to its
    neighbours) is held where the round before left it; a pose inside the spread before
    must stay inside, one outside may only come closer. After ``rounds`` the best plan
    found is kept; where it still lies outside, the rounds are taken again from it once
    (the poses held in the first are free again). For a robot seen from a task frame the
    plan is returned as it is.
    """
    out = _into_spread_rounds(plan, robot, grid, demo_tools, stiffness, margin, rounds)
    if out is not plan and _spread_excess(out, robot, demo_tools) > 0.0:
        out = _into_spread_rounds(out, robot, grid, demo_tools, stiffness, margin, rounds)
    return out


def _into_spread_rounds(plan: Plan, robot: Robot, grid: OccupancyGrid | None,
                        demo_tools: Sequence[np.ndarray], stiffness: float, margin: float,
                        rounds: int) -> Plan:
    """The rounds of `into_spread` from ``plan``."""
    Q0 = np.asarray(plan.configurations, dtype=np.float64)
    n = len(Q0)
    followed = [np.asarray(demo_tools[j], dtype=np.float64) for j in plan.followed_demos()]
    if n < 8 or grid is None or not followed or robot.task_frame is not None:
        return plan
    spread = LocalSpread(followed)
    X0 = np.asarray(robot.tool_positions(Q0), dtype=np.float64)
    excess0 = spread.excesses(X0)
    if not np.any(excess0[1:] > 0.0):
        return plan
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    allowed = np.maximum(excess0, 0.0)
    new_failures = _NewGridFailures(robot, grid, Q0)
    steps = tool_move_steps(robot, Q0)
    held = np.zeros(n, dtype=bool)
    held[0] = True  # the start is where the arm is; the end may come inside too
    fixed = np.zeros(n, dtype=bool)
    fixed[[0, -1]] = True
    move = np.zeros((n, 3))  # the tool-point move of each pose from the input plan
    best, best_excess = Q0, float(np.max(excess0))
    Q, X, excess = Q0, X0, excess0
    for _ in range(int(rounds)):
        out = (excess > 0.0) & ~held
        if not out.any():
            break
        target = move.copy()
        toward = spread.nearest_points(X[out]) - X[out]
        toward /= np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
        target[out] += toward * (excess[out] + margin)[:, None]
        pinned = out | held | fixed
        weight = np.where(pinned, 1e12, 1.0)
        cand_move = smoothing_spline(np.where(pinned[:, None], target, 0.0), weight, stiffness)
        cand = lift_to_tool_path(robot, Q0, steps, X0 + cand_move, lower, upper, iters=3)
        cand[0] = Q0[0]
        if not out[-1]:
            cand[-1] = Q[-1]
        X_c = np.asarray(robot.tool_positions(cand), dtype=np.float64)
        bad = new_failures(cand) | ~spread.within(X_c, allowed)
        if bad.any():
            held |= bad  # held where the round before left them
            continue
        Q, X, move = cand, X_c, X_c - X0
        excess = spread.excesses(X)
        if float(np.max(excess)) < best_excess:
            best, best_excess = Q, float(np.max(excess))
    return plan if best is Q0 else plan.retimed(robot, best)


def _turn_within(X: np.ndarray, m: int) -> np.ndarray:
    """Per point of the path ``X`` (n, 3), whether it turns by at most `SCALE_TURN`
    between the chords from the point ``m`` before and to the point ``m`` after."""
    n = len(X)
    i = np.arange(n)
    a = X - X[np.maximum(i - m, 0)]
    b = X[np.minimum(i + m, n - 1)] - X
    dot = np.einsum("ij,ij->i", a, b)
    return dot >= math.cos(math.radians(SCALE_TURN)) * np.linalg.norm(a, axis=1) * (
        np.linalg.norm(b, axis=1))


def _demo_turns(spread: LocalSpread, m: int, deg: float = SCALE_TURN) -> list[np.ndarray]:
    """Per demo of ``spread``, per point, whether the demo turns by more than ``deg``
    (between the chords to its own points ``m`` before and after) within ``m`` points."""
    from scipy.ndimage import maximum_filter1d

    cos_turn = math.cos(math.radians(deg))
    out = []
    for D in spread.demos:
        i = np.arange(len(D))
        a = D - D[np.maximum(i - m, 0)]
        b = D[np.minimum(i + m, len(D) - 1)] - D
        dot = np.einsum("ij,ij->i", a, b)
        turns = dot < cos_turn * np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
        out.append(maximum_filter1d(turns, 2 * m + 1))
    return out


def _near_demos_flagged(nearest: Sequence[tuple[np.ndarray, np.ndarray]],
                        spread: LocalSpread,
                        flags: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per plan point, how many demos lie within the spread's reach of it and how many of
    those are flagged (``flags``: per demo, per point) at their point nearest it
    (``nearest``: per demo, the distance and index of that point)."""
    flagged = np.zeros(len(nearest[0][0]))
    near = np.zeros_like(flagged)
    for flag, (dist, t) in zip(flags, nearest, strict=True):
        local = dist <= spread.reach
        flagged += local & flag[t]
        near += local
    return flagged, near


def _demos_turn_within(nearest: Sequence[tuple[np.ndarray, np.ndarray]],
                       spread: LocalSpread, m: int,
                       turns: Sequence[np.ndarray] | None = None) -> np.ndarray:
    """Per plan point, whether the demonstrations near it (within the spread's reach) do
    not turn there: fewer than half of them turn by more than `SCALE_TURN` (between the
    chords to their own points ``m`` before and after) within ``m`` of their point
    nearest the plan's (``nearest``: per demo, the distance and index of that point;
    ``turns``: `_demo_turns` of ``spread`` and ``m``, when already known). A turn of
    the task (a touch, out and back) is one all the demos make; one demo's backtrack is
    not."""
    turning, near = _near_demos_flagged(
        nearest, spread, _demo_turns(spread, m) if turns is None else turns)
    return 2.0 * turning < np.maximum(near, 1.0)


def _chord_turns(D: np.ndarray, chord: float) -> np.ndarray:
    """Per point of the path ``D`` (n, 3), the angle (deg) between the chords from the
    point ``chord`` of arc length before it and to the point ``chord`` after it."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(D, axis=0), axis=1))])
    n = len(D)
    lo = np.clip(np.searchsorted(arc, arc - chord, side="right") - 1, 0, n - 1)
    hi = np.clip(np.searchsorted(arc, arc + chord, side="left"), 0, n - 1)
    a, b = D - D[lo], D[hi] - D
    cos = np.einsum("ij,ij->i", a, b) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-18)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _demo_corners(D: np.ndarray) -> np.ndarray:
    """Per point of the demo's tool path ``D``, whether it turns a corner there
    (`CORNER_TURN`, `CORNER_CONCENTRATION`)."""
    one = _chord_turns(D, CORNER_CHORD)
    two = _chord_turns(D, 2.0 * CORNER_CHORD)
    return (one >= CORNER_TURN) & (one < 150.0) & (two < CORNER_CONCENTRATION * one)


def _demos_corner(nearest: Sequence[tuple[np.ndarray, np.ndarray]], spread: LocalSpread,
                  corners: Sequence[np.ndarray]) -> np.ndarray:
    """Per plan point, whether most of the demos within the spread's reach of it (at
    least two) turn a corner at their point nearest it (``corners``: `_demo_corners` of
    each demo of ``spread``)."""
    count, near = _near_demos_flagged(nearest, spread, corners)
    return (2.0 * count > near) & (near >= 2)


def _turn_cos(X: np.ndarray, m: int) -> np.ndarray:
    """Per point of the path ``X`` (n, 3), the cosine of its turn between the chords from
    the point ``m`` before and to the point ``m`` after (1 where a chord is empty)."""
    n = len(X)
    i = np.arange(n)
    a, b = X - X[np.maximum(i - m, 0)], X[np.minimum(i + m, n - 1)] - X
    norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return np.where(norms > 0.0, np.einsum("ij,ij->i", a, b) / np.maximum(norms, 1e-300), 1.0)


def _apexes(X: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per run of ``mask`` (n,), the point of the path ``X`` where it turns most between
    the chords two points either side (its ends excepted)."""
    cos = _turn_cos(X, 2)
    idx = np.flatnonzero(mask[1:-1]) + 1
    if idx.size == 0:
        return np.zeros(0, dtype=np.int64)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    return np.asarray([int(r[np.argmin(cos[r])]) for r in runs], dtype=np.int64)


def _task_turn_backs(X: np.ndarray, nearest: Sequence[tuple[np.ndarray, np.ndarray]],
                     spread: LocalSpread, turns: Sequence[np.ndarray]) -> np.ndarray:
    """The apexes of the plan's turns by more than `consensus.TURN_BACK_DEG` (between the
    chords two points either side) where most of the demos near it turn by more than
    `SCALE_TURN` too (``turns``: `_demo_turns` of ``spread`` over two points): a touch,
    out and back, that the task makes, not one demo's backtrack."""
    task = ~_demos_turn_within(nearest, spread, 2, turns=turns)
    return _apexes(X, task & (_turn_cos(X, 2) < math.cos(math.radians(TURN_BACK_DEG))))


def _mirrored_corners(ends: np.ndarray, backs: np.ndarray, n: int) -> np.ndarray:
    """For each turn-back ``b`` of ``backs`` with an end ``c`` of ``ends`` before it and
    none as near after it, the pose ``2 b - c`` (within the plan's ``n`` poses): where the
    way out of a touch passes the corner the way in turned at."""
    out = []
    for b in np.asarray(backs, dtype=np.int64).tolist():
        before, after = ends[ends < b], ends[ends > b]
        if before.size == 0:
            continue
        m = 2 * b - int(before[-1])
        if m < n - 1 and (after.size == 0 or after[0] > m):
            out.append(m)
    return np.asarray(out, dtype=np.int64)


def _smooth_pieces(X: np.ndarray, ends: np.ndarray, width: float, backs: np.ndarray,
                   reach: float) -> np.ndarray:
    """``X`` (n, 3) smoothed by `_smooth_fixed_ends` piece by piece between the
    consecutive points ``ends`` (its corners and turn-backs, first and last point
    included), so no Gaussian reaches across a corner. After a turn-back of ``backs``
    whose way out runs within ``reach`` of its way in (reversed, at the same share of
    the arc), the path goes back exactly along the smoothed way in, and the piece after
    starts where that way began."""
    out, src = X.copy(), X.copy()
    for k in range(len(ends) - 1):
        s, e = int(ends[k]), int(ends[k + 1])
        if e - s < 2:
            out[s : e + 1] = src[s : e + 1]
            continue
        if s in backs and 0 < k < len(ends) - 2:
            c = int(ends[k - 1])
            back = _along(out[c : s + 1][::-1], e - s + 1)
            if np.max(np.linalg.norm(_along(X[c : s + 1][::-1], e - s + 1) - X[s : e + 1],
                                     axis=1)) <= reach:
                out[s : e + 1] = back
                src[e] = back[-1]
                continue
        # the tip of a turn-back (a touch point of the task) stays where it is
        out[s : e + 1] = _smooth_fixed_ends(src[s : e + 1], width,
                                            exact=bool(np.isin([s, e], backs).any()))
    return out


def _along(P: np.ndarray, m: int) -> np.ndarray:
    """``m`` points evenly spaced in arc length along the path ``P`` (its ends included)."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    t = np.linspace(0.0, arc[-1], m)
    return np.stack([np.interp(t, arc, P[:, d]) for d in range(P.shape[1])], axis=1)


def _turn_within_pieces(X: np.ndarray, ends: np.ndarray, m: int) -> np.ndarray:
    """`_turn_within` of each piece of ``X`` between consecutive ``ends``: a corner or
    turn-back at a piece's end is not counted against the points beside it."""
    out = np.ones(len(X), dtype=bool)
    for s, e in itertools.pairwise(ends):
        out[s : e + 1] &= _turn_within(X[s : e + 1], m)
    return out


def _smooth_fixed_ends(X: np.ndarray, width: float, exact: bool = False) -> np.ndarray:
    """``X`` (n, d) smoothed by a Gaussian of ``width`` samples, its ends held: the path
    is mirrored through each end point before filtering. A piece shorter than the
    Gaussian reaches past its mirrored copies and is drawn in toward its middle, ends
    too (two corners close together are rounded into one turn); with ``exact``, what
    lies off the chord between the ends is mirrored through both again and again, so
    the ends stay however wide the Gaussian and the piece tends to that chord."""
    n = len(X)
    if not exact:
        pad = min(int(4 * width) + 1, n - 1)
        ext = np.concatenate([2.0 * X[0] - X[pad:0:-1], X, 2.0 * X[-1] - X[-2 : -pad - 2 : -1]])
        return gaussian_filter1d(ext, width, axis=0, mode="nearest", truncate=4.0)[pad : pad + n]
    if n < 3:
        return X.copy()
    line = X[0] + np.linspace(0.0, 1.0, n)[:, None] * (X[-1] - X[0])
    period = np.concatenate([X - line, line[-2:0:-1] - X[-2:0:-1]])  # 2 (n - 1) long
    reps = int(np.ceil((4.0 * width + 1.0) / len(period))) + 1
    out = gaussian_filter1d(np.tile(period, (2 * reps + 1, 1)), width, axis=0, mode="wrap",
                            truncate=4.0)
    start = reps * len(period)
    return line + out[start : start + n]


def _split_unsafe_segments(plan: Plan, robot: Robot, grid: OccupancyGrid, levels: int = 3) -> Plan:
    """The plan with every segment the grid check rejects (the walk's line check samples
    a segment a little differently from `OccupancyGrid.segment_safe`) split at its
    joint-space midpoint, as long as the halves pass where the whole did not (up to
    ``levels`` halvings); each inserted pose carries its segment start's records."""
    if grid is None or len(plan) < 2:
        return plan
    for _ in range(int(levels)):
        Q = np.asarray(plan.configurations, dtype=np.float64)
        bad = np.flatnonzero(~grid.segment_safe(robot, Q[:-1], Q[1:]))
        if bad.size == 0:
            return plan
        mid = 0.5 * (Q[bad] + Q[bad + 1])
        fixable = grid.poses_safe(robot, mid)
        if not fixable.any():
            return plan
        order = np.argsort(np.concatenate([np.arange(len(Q)), bad[fixable] + 0.5]),
                           kind="stable")
        src = np.concatenate([np.arange(len(Q)), bad[fixable]])[order]
        Qn = np.concatenate([Q, mid[fixable]])[order]
        plan = plan.subset(src).retimed(robot, Qn)
    return plan
