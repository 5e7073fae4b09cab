"""Graph-based trajectory planning over the neighbor graph (thesis chapter 6).

`plan` implements Alg 6.1: starting from the demonstrations' first points it
advances a plan point by the locally weighted average of the neighbours' actions
(eq. 6.1-6.4), re-selects neighbours near the new point that are close in graph
distance (sec. 6.2), refines the point toward the neighbour cluster (Alg 6.2) and
keeps it inside the demonstrated safe space (sec. 6.3). It stops when the
neighbours reach the ends of the demonstrations (the demonstrated goal).

Everything that depends only on the model (k-d tree, successor table, 3-hop
reachability, local demonstrated speeds) lives in a `PlannerContext` built once
per model, so each plan step is a handful of small numpy operations.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from scipy.optimize import nnls

from pbd_core.consensus import local_consensus
from pbd_core.detours import find_detours
from pbd_core.errors import IKError, PlanningError, StartRegionError
from pbd_core.neighbor_graph import NeighborGraph
from pbd_core.occupancy import NearestSafeVoxelField, OccupancyGrid
from pbd_core.plan import Plan, StopReason
from pbd_core.planner_context import (
    PlannerContext,
    closest_per_demo,
    graph_arrays,
    median,
    sorted_unique,
)
from pbd_core.protocols import Robot
from pbd_core.timing import time_from_start

MAX_WIDEN_HOPS = 12
"""Largest graph distance tried when fewer than three neighbours are within reach."""
MIN_NEIGHBORS = 3
BLEND = 0.5
"""Alg 6.2 blend between the extended point and the local reward maximum."""
PHASE_WINDOW = 0.15
"""Largest difference in normalised demo progress allowed for metric-only neighbours."""
FAR_WIDEN = (1.5, 2.0, 3.0)
"""Multiples of the widened radius searched for metric neighbours when none lies within
it (`_Walker._farther`)."""
START_BEGINNING = 5
"""Points at the start of each demo searched for the initial neighbours."""
LOOKAHEAD = 10
"""Points ahead along its demo within which a neighbour must not enter a forbidden
branch (the delta_2 window of Alg 7.2): such neighbours are replaced early."""
STALL_STEPS = 8
"""Steps without progress after which the neighbours are advanced along their demos."""
MAX_CORRECTION_STEPS = 2.0
"""Longest SDF correction (sec. 6.3) accepted, in lengths of the step it corrects, where
there are no recorded poses of the neighbours to measure it against (`_stays_near`)."""
FALLBACK_SPAN = 4
"""Points before and after each neighbour on its own demo whose recorded poses
`_make_safe` tries when none of the neighbours' own poses can be reached
(`_recorded_along`)."""
FALLBACK_REACH = 2.0
"""Lengths of the step's tool move within which, of the step's tool point, a
demonstrated pose `_make_safe` falls back to is preferred."""
CHECK_BATCH = 32
"""Most walk steps taken before their segments go to the occupancy grid in one call
(`OccupancyGrid.segment_safe`, the poses of `OccupancyGrid.check_line`). From the first
unsafe one the walk is taken again with that step checked and corrected (sec. 6.3), so
the plan is the one of checking every step as it is taken; the batch starts at two
steps and doubles after every batch that passes. 1 checks each step as it is taken."""
IK_TOL = 2e-6
"""Tool-point tolerance (m) of the IK that tracks a workspace plan: well below the
tens of micrometres at which a 5 mm-sampled path shows curvature."""

StopFn = Callable[[int, "Plan"], bool]


# ---------------------------------------------------------------------- helpers


def _project_rotation(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def weighted_point_extension(
    p: np.ndarray, neighbors: np.ndarray, successors: np.ndarray, d_u: float
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 6.1-6.4: ``p+ = p + d_u a_p / |a_p|`` with ``a_p`` the weighted mean action.

    ``neighbors`` (N, D) are the points ``t_n``, ``successors`` (N, D) their ``t_n+``.
    Returns ``(p+, normalised weights)``; raises `PlanningError` when the actions cancel.
    """
    d = np.sqrt(np.einsum("ij,ij->i", neighbors - p, neighbors - p))
    w = 1.0 / (d_u + d)
    w /= w.sum()
    a = w @ (successors - neighbors)
    na = float(np.sqrt(a @ a))
    if not na > 1e-12 * d_u:
        raise PlanningError("the neighbours' actions cancel out; no direction to extend the plan")
    return p + (d_u / na) * a, w


def refine(
    p_plus: np.ndarray,
    neighbors: np.ndarray,
    d_u: float,
    *,
    blend: float = BLEND,
    max_iters: int = 40,
    tol: float = 1e-2,
) -> np.ndarray:
    """Alg 6.2: blend ``p+`` with the local maximum of a sum of Gaussians (σ = d_u).

    Gradient ascent from ``p+`` with step ``d_u/10`` along the gradient, the last step
    shortened to the mean-shift point; stops when the remaining shift is below
    ``tol d_u`` or after ``max_iters`` steps. Returns ``blend p+ + (1 - blend) p*``.
    """
    nb = np.asarray(neighbors, dtype=np.float64)
    p0 = np.asarray(p_plus, dtype=np.float64)
    if nb.shape[0] == 0:
        return p0.copy()
    step = 0.1 * d_u
    stop = tol * d_u
    c = 0.5 / (d_u * d_u)
    nn = np.einsum("ij,ij->i", nb, nb)
    x = p0.copy()
    for _ in range(max_iters):
        # |n - x|^2 = |n|^2 - 2 n.x + |x|^2, shifted by its minimum against underflow
        e = nn - 2.0 * (nb @ x)
        g = np.exp(-c * (e - e.min()))
        shift = (g @ nb) / g.sum() - x
        n = math.sqrt(float(shift @ shift))
        if n <= step:
            x = x + shift
            if n <= stop:
                break
        else:
            x = x + shift * (step / n)
    return blend * p0 + (1.0 - blend) * x


# ---------------------------------------------------------------------- context


# ---------------------------------------------------------------------- start region


def _hull_distance(F: np.ndarray, x: np.ndarray) -> tuple[float, np.ndarray]:
    """Distance from ``x`` to the convex hull of the rows of ``F`` and the hull point.

    Solves ``min |F^T λ - x|`` over the simplex with NNLS on an augmented system whose
    last row enforces ``Σλ = 1`` with a large weight (works for degenerate hulls).
    """
    scale = max(float(np.max(np.abs(F - x))), 1e-12)
    M = 1e3
    A = np.vstack([(F - x).T / scale, M * np.ones((1, len(F)))])
    b = np.concatenate([np.zeros(F.shape[1]), [M]])
    lam, _ = nnls(A, b, maxiter=50 * len(F) + 100)
    lam = lam / max(lam.sum(), 1e-300)
    y = lam @ F
    return float(np.linalg.norm(y - x)), y


def start_region_distance(graph: NeighborGraph, start_point: np.ndarray) -> float:
    """Distance from ``start_point`` to the hull of the demos' first points (space units)."""
    offsets, points, _, _ = graph_arrays(graph)
    F = points[offsets[:-1]]
    x = np.asarray(start_point, dtype=np.float64).reshape(-1)
    if x.shape != (F.shape[1],):
        raise PlanningError(
            f"start point has {x.size} values; the planning space has {F.shape[1]} dimensions"
        )
    return _hull_distance(F, x)[0]


def check_start_region(
    context: PlannerContext, start_point: np.ndarray, tolerance: float | None = None
) -> float:
    """Raise `StartRegionError` when ``start_point`` lies outside the inflated start region
    (saying how far, where it is and where the nearest demonstrated start is).

    Returns the distance to the hull of the demos' first points.
    """
    tol = context.start_tolerance() if tolerance is None else float(tolerance)
    x = np.asarray(start_point, dtype=np.float64).reshape(-1)
    dist = start_region_distance(context.graph, x)
    if dist > tol:
        F = context.first_points()
        nearest = F[int(np.argmin(np.linalg.norm(F - x, axis=1)))]
        what = "the tool point" if context.space == "workspace" else "the configuration"
        where = (f"{what} is at {np.round(x, 4).tolist()}, the nearest demonstrated start at "
                 f"{np.round(nearest, 4).tolist()} {context.units}")
        raise StartRegionError(dist, tol, context.units, where)
    return dist


# ---------------------------------------------------------------------- planning


class _Walker:
    """Neighbour bookkeeping for one plan (sec. 6.2)."""

    def __init__(self, ctx: PlannerContext, forbidden: np.ndarray | None,
                 skip_retraces: bool = True) -> None:
        self.ctx = ctx
        self.skip_retraces = skip_retraces
        P = ctx.n_points
        if forbidden is None:
            self.allowed = np.ones(P, dtype=bool)
        else:
            f = np.asarray(forbidden, dtype=bool).reshape(-1)
            if f.shape != (P,):
                raise PlanningError(
                    f"forbidden mask has {f.size} entries; the graph has {P} points"
                )
            self.allowed = ~f
        # A point whose successor is forbidden heads into the other branch of a
        # bifurcation: it is replaced by points of the chosen branch (sec. 6.4).
        self.heads_allowed = self.allowed.copy()
        succ = ctx.successor
        ahead = np.arange(P)
        for _ in range(LOOKAHEAD):
            has = succ[ahead] >= 0
            ahead = np.where(has, succ[ahead], ahead)
            self.heads_allowed &= self.allowed[ahead]
        # allowed, heading into an allowed branch, and so is the successor (if any); a
        # demo going back over itself is no neighbour there, unless no other is found
        self.usable = self.allowed & self.heads_allowed
        self.usable &= (succ < 0) | self.heads_allowed[np.where(succ >= 0, succ, 0)]
        self.usable_retraces = self.usable.copy()
        if skip_retraces:
            self.usable &= ~ctx.retrace
        self.progress = np.full(ctx.n_demos, -1, dtype=np.int64)
        self.current = np.full(ctx.n_demos, -1, dtype=np.int64)
        self.min_n = min(MIN_NEIGHBORS, ctx.n_demos)
        self.phase = 0.0

    def state(self) -> tuple[np.ndarray, np.ndarray, float]:
        """What `set_neighbors` changes, for `restore`."""
        return self.progress.copy(), self.current.copy(), self.phase

    def restore(self, state: tuple[np.ndarray, np.ndarray, float]) -> None:
        self.progress[:], self.current[:], self.phase = state[0], state[1], state[2]

    def set_neighbors(self, nbrs: np.ndarray) -> None:
        ctx = self.ctx
        d, i = ctx.demo[nbrs], ctx.index[nbrs]
        self.current[:] = -1
        self.current[d] = i
        np.maximum.at(self.progress, d, i)
        self.phase = float(np.mean(ctx.phase[nbrs]))


    def _valid(self, cand: np.ndarray) -> np.ndarray:
        """Allowed, never behind a demo's progress, and a demo already followed advances
        at most ``hops`` points per step along itself, not counting the points where it
        went back over itself (`retraces`)."""
        ctx = self.ctx
        d, i = ctx.demo[cand], ctx.index[cand]
        cur = self.current[d]
        ok = self.usable[cand] & (i >= self.progress[d])
        fwd = ctx.forward_index if self.skip_retraces else ctx.index_global
        ok &= (cur < 0) | (fwd[cand] <= fwd[ctx.first[d] + np.maximum(cur, 0)] + ctx.hops)
        return cand[ok]

    def initial(self, p: np.ndarray, radius: float) -> np.ndarray:
        """The closest point of each demo's beginning; those within ``radius`` (at least
        three, at most one per demo)."""
        ctx = self.ctx
        k = np.minimum(ctx.lengths, START_BEGINNING)
        cand = np.concatenate([np.arange(f, f + n) for f, n in zip(ctx.first, k, strict=True)])
        cand = cand[self.allowed[cand]]
        if cand.size == 0:
            raise PlanningError("every start point of the demonstrations is excluded")
        dist = np.linalg.norm(ctx.points[cand] - p, axis=1)
        keep = closest_per_demo(cand, dist, ctx.demo[cand])
        dk = dist[keep]
        n = max(int(np.count_nonzero(dk <= radius)), self.min_n)
        return cand[keep[:n]]

    def extend(self, p_plus: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
        """New neighbours near ``p+`` (sec. 6.2, with the SPEC 4 widening order)."""
        ctx = self.ctx
        pts = ctx.points
        reach = ctx.reachable(nbrs)
        if self.skip_retraces:
            skip = ctx.next_kept[reach]  # past a retrace, where the demo goes on
            reach = sorted_unique(np.concatenate([reach, skip[skip >= 0]]))
        cand = self._valid(reach)
        dist = np.sqrt(np.einsum("ij,ij->i", pts[cand] - p_plus, pts[cand] - p_plus))
        order = closest_per_demo(cand, dist, ctx.demo[cand])
        inside = order[dist[order] <= ctx.d_u]
        chosen = cand[inside]
        if chosen.size >= self.min_n:
            return chosen[: ctx.n_demos]
        # Widen the radius within graph reach, then the graph distance, then metric only.
        wide = order[dist[order] <= ctx.widen_radius]
        chosen = self._fill(chosen, cand[wide])
        if chosen.size >= self.min_n:
            return chosen
        visited = ctx._scratch
        visited[reach] = True
        touched = [reach]
        frontier = reach
        try:
            for _hop in range(ctx.hops + 1, MAX_WIDEN_HOPS + 1):
                frontier = ctx.expand(frontier, visited)
                if frontier.size == 0:
                    break
                touched.append(frontier)
                more = self._valid(frontier)
                if more.size:
                    dm = np.linalg.norm(pts[more] - p_plus, axis=1)
                    om = closest_per_demo(more, dm, ctx.demo[more])
                    om = om[dm[om] <= ctx.widen_radius]
                    chosen = self._fill(chosen, more[om])
                    if chosen.size >= self.min_n:
                        return chosen
        finally:
            for t in touched:
                visited[t] = False
        chosen = self._fill(chosen, self._metric_near(p_plus, ctx.widen_radius))
        return chosen if chosen.size else self._farther(p_plus)

    def replace(self, p: np.ndarray) -> np.ndarray:
        """The closest allowed points of each demo near ``p`` (at least three), used when
        every current neighbour heads into a forbidden branch (sec. 6.4)."""
        return self._farther(p, (1.0, *FAR_WIDEN))

    def _metric_near(self, p: np.ndarray, radius: float) -> np.ndarray:
        """The closest valid point of each demo within ``radius`` of ``p`` and within
        `PHASE_WINDOW` of the walk's progress, closest first (metric neighbours only)."""
        ctx = self.ctx
        near = np.asarray(ctx.tree.query_ball_point(p, radius), dtype=np.int64)
        near = self._valid(near) if near.size else near
        if near.size:
            near = near[np.abs(ctx.phase[near] - self.phase) <= PHASE_WINDOW]
        if near.size == 0:
            return near
        dn = np.linalg.norm(ctx.points[near] - p, axis=1)
        return near[closest_per_demo(near, dn, ctx.demo[near])]

    def _farther(self, p: np.ndarray,
                 factors: Sequence[float] = FAR_WIDEN) -> np.ndarray:
        """`_metric_near` at the multiples ``factors`` of the widened radius, the first
        that finds any (at most ``min_n``): the last resort before the walk stops for
        want of neighbours. Before a split the walk may have followed the other branch's
        demos, which are no neighbours past it, to where the chosen branch's demos lie a
        little beyond the radius (sec. 6.4); the neighbours only steer, every step is
        still checked against the grid."""
        near = np.empty(0, dtype=np.int64)
        for factor in factors:
            near = self._metric_near(p, factor * self.ctx.widen_radius)
            if near.size:
                break
        return near[: self.min_n]

    def _fill(self, chosen: np.ndarray, ranked: np.ndarray) -> np.ndarray:
        """Append ``ranked`` candidates of demos not yet chosen until ``min_n`` are held."""
        if ranked.size == 0:
            return chosen
        have = np.zeros(self.ctx.n_demos, dtype=bool)
        have[self.ctx.demo[chosen]] = True
        extra = ranked[~have[self.ctx.demo[ranked]]]
        need = self.min_n - chosen.size
        return np.concatenate([chosen, extra[: max(need, 0)]])


def plan(
    graph: NeighborGraph,
    trajectories: Sequence[Any] | np.ndarray | None = None,
    start: np.ndarray | Sequence[float] | None = None,
    *,
    robot: Robot,
    grid: OccupancyGrid | None = None,
    sdf: NearestSafeVoxelField | None = None,
    space: str | None = None,
    d_u: float | None = None,
    forbidden: np.ndarray | None = None,
    max_steps: int | None = None,
    stop: StopFn | None = None,
    seed: int | np.random.Generator | None = None,
    start_q: np.ndarray | Sequence[float] | None = None,
    start_point: np.ndarray | Sequence[float] | None = None,
    start_tolerance: float | None = None,
    check_start: bool = True,
) -> Plan:
    """Plan a trajectory over the neighbor graph (Alg 6.1).

    Call as ``plan(graph, trajectories, start, robot=...)`` or
    ``plan(context, start, robot=...)`` with a `PlannerContext`. ``start`` (or
    ``start_q``) is a configuration; in workspace ``start_point`` may give a tool
    point instead. ``forbidden`` (P,) marks graph points never used as neighbours (nor
    counted in the local consensus, `local_consensus`).
    ``stop(step, partial_plan)`` returning True ends the plan early (partial plans).
    The planner is deterministic; ``seed`` only seeds IK restarts in workspace.

    Raises `StartRegionError` when the start lies outside the start region (the hull
    of the demos' first points inflated by ``start_tolerance``, default 2 d_u plus
    their spread) and `PlanningError` when no neighbours can be found at the start.
    """
    if isinstance(graph, PlannerContext):
        ctx = graph
        if start is None and trajectories is not None and not _is_trajectory_list(trajectories):
            start = trajectories  # type: ignore[assignment]
        if space is not None and space != ctx.space:
            raise PlanningError(f"model plans in {ctx.space} space, not {space}")
        if d_u is not None and abs(float(d_u) - ctx.d_u) > 1e-12 * max(ctx.d_u, 1.0):
            ctx = PlannerContext(ctx.graph, ctx.trajectories, rotations=ctx.rotations,
                                space=ctx.space, d_u=d_u)
    else:
        if trajectories is None or not _is_trajectory_list(trajectories):
            raise PlanningError("plan(graph, trajectories, start, ...) needs the trajectories")
        ctx = PlannerContext(graph, trajectories, space=space, d_u=d_u)
    if start is not None and start_q is not None:
        raise PlanningError("give the start configuration once (start or start_q)")
    q_start = start if start is not None else start_q
    options = dict(grid=grid, sdf=sdf, forbidden=forbidden, max_steps=max_steps, stop=stop,
                   seed=seed, start_tolerance=start_tolerance, check_start=check_start)
    result = _plan(ctx, robot, q_start, start_point, **options)
    if not result.reached_goal and result.stop_reason != StopReason.STOPPED and ctx.retrace.any():
        # a walk that skips the demos' retraces and gets stuck tries again with them
        again = _plan(ctx, robot, q_start, start_point, skip_retraces=False, **options)
        if again.reached_goal:
            return again
    return result


def _is_trajectory_list(x: Any) -> bool:
    return isinstance(x, list | tuple) and len(x) > 0 and hasattr(x[0], "points")


def _start_state(
    ctx: PlannerContext,
    robot: Robot,
    q_start: Any,
    start_point: Any,
    seed: int | np.random.Generator | None,
) -> tuple[np.ndarray, np.ndarray]:
    J = len(robot.joint_names)
    if q_start is not None:
        q = np.asarray(q_start, dtype=np.float64).reshape(-1)
        if q.shape != (J,) or not np.all(np.isfinite(q)):
            raise PlanningError(
                f"start configuration must be {J} finite joint values "
                f"({', '.join(robot.joint_names)}), got {q.size}"
            )
        q = np.clip(q, robot.lower, robot.upper)
        p = q.copy() if ctx.space == "joint" else np.asarray(robot.tool_position(q), dtype=float)
        return p, q
    if start_point is None:
        raise PlanningError("give a start configuration (start / start_q) or start_point")
    p = np.asarray(start_point, dtype=np.float64).reshape(-1)
    D = ctx.points.shape[1]
    if p.shape != (D,) or not np.all(np.isfinite(p)):
        raise PlanningError(f"start point must be {D} finite values in {ctx.space} space")
    if ctx.space == "joint":
        q = np.clip(p, robot.lower, robot.upper)
        return q.copy(), q
    k = int(np.argmin(np.linalg.norm(ctx.points[ctx.first] - p, axis=1)))
    q0 = ctx.configurations[ctx.first[k]]
    try:
        q = robot.ik(p, q0, posture=q0, seed=_int_seed(seed))
    except IKError as exc:
        raise PlanningError(f"start point is out of reach: {exc}") from exc
    return p, np.asarray(q, dtype=np.float64)


def _int_seed(seed: int | np.random.Generator | None) -> int:
    if seed is None:
        return 0
    if isinstance(seed, np.random.Generator):
        return int(seed.integers(0, 2**31 - 1))
    return int(seed)


def _recorded_fallback(
    ctx: PlannerContext, robot: Robot
) -> Callable[[np.ndarray], np.ndarray | None]:
    """The last-resort poses of `_make_safe` for neighbours ``nbrs``: their recorded
    configurations, swept by the demos in the robot's own frame.

    For a robot seen from a task frame (``robot.task_frame`` set) there is none: the
    demos were recorded with the rig elsewhere, so a recorded configuration puts the
    tool somewhere else relative to the rig where it is now.
    """
    if robot.task_frame is not None:
        return lambda nbrs: None
    return lambda nbrs: ctx.configurations[nbrs]


def _recorded_along(
    ctx: PlannerContext, robot: Robot
) -> Callable[[np.ndarray], np.ndarray | None]:
    """The recorded configurations of the neighbours' demos up to `FALLBACK_SPAN` points
    before and after each neighbour ``nbrs``: where the walk has drifted a few steps off
    every demo in a thin stretch of the swept space, no straight segment reaches the
    neighbours' own poses, but one often reaches their demo a little before or after
    (`_make_safe`, after ``fallback``). None for a robot seen from a task frame, as in
    `_recorded_fallback`."""
    if robot.task_frame is not None:
        return lambda nbrs: None
    offsets = np.arange(-FALLBACK_SPAN, FALLBACK_SPAN + 1)

    def along(nbrs: np.ndarray) -> np.ndarray:
        nbrs = np.asarray(nbrs, dtype=np.int64)
        d = ctx.demo[nbrs]
        idx = (ctx.index[nbrs][:, None] + offsets[None]).clip(0, ctx.lengths[d][:, None] - 1)
        return ctx.configurations[np.unique(ctx.first[d][:, None] + idx)]

    return along


def _plan(
    ctx: PlannerContext,
    robot: Robot,
    q_start: Any,
    start_point: Any,
    *,
    grid: OccupancyGrid,
    sdf: NearestSafeVoxelField,
    forbidden: np.ndarray | None,
    max_steps: int | None,
    stop: StopFn | None,
    seed: int | np.random.Generator | None,
    start_tolerance: float | None,
    check_start: bool,
    skip_retraces: bool = True,
) -> Plan:
    d_u = ctx.d_u
    joint = ctx.space == "joint"
    ik_seed = _int_seed(seed)
    p, q = _start_state(ctx, robot, q_start, start_point, seed)
    tol = ctx.start_tolerance() if start_tolerance is None else float(start_tolerance)
    if check_start:
        check_start_region(ctx, p, tol)
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    walker = _Walker(ctx, forbidden, skip_retraces=skip_retraces)
    nbrs = walker.initial(p, tol + 3.0 * d_u)
    walker.set_neighbors(nbrs)
    if max_steps is None:
        max_steps = int(3 * ctx.lengths.max() + 50)
    pts_all = ctx.points
    succ_all = ctx.successor
    rotations = None if joint else ctx.rotations_for(robot)
    recorded_fallback = _recorded_fallback(ctx, robot)
    recorded_along = _recorded_along(ctx, robot)

    points = [p.copy()]
    configs = [q.copy()]
    history = [nbrs.copy()]
    speeds = [float(ctx.speed[nbrs].mean())]
    corrections = 0
    reached, reason = False, StopReason.MAX_STEPS
    prev_safe = grid is None or bool(grid.poses_safe(robot, q[None])[0])
    stalled = 0

    def partial() -> Plan:
        return _assemble(
            ctx, robot, points, configs, history, speeds, False, StopReason.PARTIAL, corrections
        )

    # Steps whose segment is not checked yet (`CHECK_BATCH`): the state at the start of
    # each, its segment's ends.
    batched = grid is not None and stop is None and CHECK_BATCH > 1
    pending: list[tuple[tuple[Any, ...], np.ndarray, np.ndarray]] = []
    batch, first_step, checked_step = min(2, CHECK_BATCH), 1, 0

    def first_unsafe() -> int | None:
        """Index in ``pending`` of the first step whose segment the grid rejects."""
        ok = grid.segment_safe(robot, np.array([e[1] for e in pending]),
                               np.array([e[2] for e in pending]))
        return None if ok.all() else int(np.argmin(ok))

    while True:
        retake = False
        for step in range(first_step, max_steps + 1):
            state = ((step, p, q, nbrs, stalled, corrections, len(points), walker.state())
                     if batched else ())
            s = succ_all[nbrs]
            has = s >= 0
            blocked = (s >= 0) & ~walker.heads_allowed[np.where(s >= 0, s, 0)]
            if not walker.heads_allowed[nbrs].all() or blocked.all():
                keep = walker.heads_allowed[nbrs] & ~blocked
                nbrs = walker.extend(p, nbrs[keep]) if keep.any() else walker.replace(p)
                if nbrs.size == 0:
                    reason = StopReason.NO_NEIGHBORS
                    break
                s = succ_all[nbrs]
                has = s >= 0
            d_now = np.linalg.norm(pts_all[nbrs] - p, axis=1)
            w_now = 1.0 / (d_u + d_now)
            if not has.all() and (w_now[~has].sum() >= 0.5 * w_now.sum() or not has.any()):
                reached, reason = True, StopReason.GOAL
                break
            if walker.phase > 0.8:
                ends = ctx.last[ctx.demo[nbrs]]
                goal = (w_now / w_now.sum()) @ pts_all[ends]
                if float(np.linalg.norm(goal - p)) <= d_u:
                    reached, reason = True, StopReason.GOAL
                    break
            if stalled >= STALL_STEPS:
                # no progress: march the neighbours forward along their demos (sec. 6.2)
                ahead = s[has & walker.heads_allowed[np.where(s >= 0, s, 0)]]
                if ahead.size == 0 or stalled >= 4 * STALL_STEPS:
                    reason = StopReason.STALLED
                    break
                nbrs = ahead
                walker.set_neighbors(nbrs)
                s = succ_all[nbrs]
                has = s >= 0
                if not has.any():
                    reached, reason = True, StopReason.GOAL
                    break
            try:
                p_plus, _ = weighted_point_extension(p, pts_all[nbrs[has]], pts_all[s[has]], d_u)
            except PlanningError:
                reason = StopReason.STALLED
                break
            if joint:
                p_plus = np.clip(p_plus, lower, upper)
            new = walker.extend(p_plus, nbrs)
            if new.size == 0:  # the demos' retraces are all there is
                walker.usable, kept = walker.usable_retraces, walker.usable
                new = walker.extend(p_plus, nbrs)
                walker.usable = kept
            if new.size == 0:
                reason = StopReason.NO_NEIGHBORS
                break
            p_new = refine(p_plus, pts_all[new], d_u)
            dn = np.sqrt(np.einsum("ij,ij->i", pts_all[new] - p_new, pts_all[new] - p_new))
            wn = 1.0 / (d_u + dn)
            wn /= wn.sum()
            if joint:
                p_new = np.clip(p_new, lower, upper)
                q_new = p_new
            else:
                q_new = _track(
                    robot,
                    p_new,
                    q,
                    wn @ ctx.configurations[new],
                    _project_rotation(np.einsum("n,nij->ij", wn, rotations[new])),
                    ik_seed,
                )
                if q_new is None:
                    reason = StopReason.IK_FAILED
                    break
            if batched and prev_safe and step > checked_step:
                pending.append((state, q, np.asarray(q_new, dtype=np.float64)))
            elif grid is not None:
                q_safe, n_corr, _ = _make_safe(
                    robot,
                    grid,
                    sdf,
                    q,
                    q_new,
                    lower,
                    upper,
                    from_safe=prev_safe,
                    # the new neighbours' recorded poses, then the old ones' next poses
                    fallback=recorded_fallback(np.concatenate([new, s[has]])),
                    along=functools.partial(recorded_along, new),
                )
                if q_safe is None:
                    reason = StopReason.UNSAFE
                    break
                prev_safe = True  # every pose `_make_safe` returns is safe
                corrections += n_corr
                if q_safe is not q_new:
                    q_new = q_safe
                    p_new = q_new.copy() if joint else np.asarray(robot.tool_position(q_new))
            moved = float(np.linalg.norm(np.asarray(p_new) - p))
            # no progress: barely moving, or going to and fro over the last steps
            net = float(np.linalg.norm(np.asarray(p_new) - points[max(0, len(points) - 4)]))
            stalled = stalled + 1 if moved < 0.1 * d_u or net < 0.5 * d_u else 0
            p, q, nbrs = p_new, np.asarray(q_new, dtype=np.float64), new
            walker.set_neighbors(nbrs)
            points.append(p.copy())
            configs.append(q.copy())
            history.append(nbrs.copy())
            speeds.append(float(wn @ ctx.speed[nbrs]))
            if stop is not None and stop(step, partial()):
                reason = StopReason.STOPPED
                break
            if len(pending) >= batch:
                bad = first_unsafe()
                retake = bad is not None
                if retake:
                    break
                pending.clear()
                batch = min(2 * batch, CHECK_BATCH)
        if pending and not retake:  # the walk ended with steps not checked yet
            bad = first_unsafe()
            retake = bad is not None
        if not retake:
            break
        # take the walk again from the first step whose segment is unsafe, checking it
        (first_step, p, q, nbrs, stalled, corrections, kept, walker_state) = pending[bad][0]
        walker.restore(walker_state)
        del points[kept:], configs[kept:], history[kept:], speeds[kept:]
        reached, reason = False, StopReason.MAX_STEPS
        pending.clear()
        checked_step, batch = first_step, min(2, CHECK_BATCH)

    if reached:
        corrections += _approach_goal(
            ctx, robot, grid, sdf, nbrs, points, configs, history, speeds, lower, upper, ik_seed
        )
        _put_back_on_consensus(ctx, robot, grid, walker.usable, points, configs, history,
                               speeds)
    return _assemble(ctx, robot, points, configs, history, speeds, reached, reason, corrections,
                     usable=walker.usable if reached else None)


def _track(
    robot: Robot, x: np.ndarray, q_prev: np.ndarray, posture: np.ndarray, R: np.ndarray, seed: int
) -> np.ndarray | None:
    """IK for tool point ``x`` warm-started at ``q_prev``: neighbours' orientation and
    posture first, then position only."""
    try:
        return np.asarray(
            robot.ik(
                x,
                q_prev,
                target_rotation=R,
                posture=posture,
                max_iters=100,
                restarts=0,
                seed=seed,
                tol=IK_TOL,
                rot_tol=2e-2,
            ),
            dtype=np.float64,
        )
    except IKError:
        pass
    try:
        return np.asarray(
            robot.ik(x, q_prev, posture=posture, max_iters=200, restarts=2, seed=seed,
                     tol=IK_TOL),
            dtype=np.float64,
        )
    except IKError:
        return None


def _make_safe(
    robot: Robot,
    grid: OccupancyGrid,
    sdf: NearestSafeVoxelField,
    q_prev: np.ndarray,
    q_new: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    from_safe: bool = True,
    fallback: np.ndarray | None = None,
    along: Callable[[], np.ndarray | None] | None = None,
) -> tuple[np.ndarray | None, int, bool]:
    """Sec. 6.3: the segment check from the previous pose; Correct with the SDF when unsafe.

    Returns ``(pose, corrections, segment_verified)``. From a safe ``q_prev`` the
    segment to the returned pose always passes the grid check: ``q_new`` itself when
    the line to it is safe; else the SDF correction of ``q_new`` when the line to that
    is safe and it keeps the plan among its neighbours (`_stays_near`: where the swept
    space is thin in the arm's null space a correction can swing the wrist a tenth of
    a radian, and the walk then finds no neighbour); else the last safe pose of the
    line when it makes progress; else the demonstrated pose of one of the neighbours
    (``fallback``, swept by the demos; none for a robot seen from a task frame,
    `_recorded_fallback`) reached by a safe segment, one whose tool point lies within
    `FALLBACK_REACH` tool moves of the step's first; else the same for the poses of
    their demos a few points before and after them (``along()``, `_recorded_along`, only
    made when it is needed);
    else, from a safe ``q_prev`` on the edge of the swept space, ``q_prev`` moved off the edge
    (`NearestSafeVoxelField.centre`, at most a step's length) by a safe segment, so
    the next step starts from inside (a voxel-sized step of the edge otherwise blocks
    every straight line onward); else the correction that strays. Only when ``q_prev``
    itself is unsafe (``from_safe`` False: a start just outside the swept space), where
    no segment from it can pass, is a safe pose (``q_new``, its correction or a
    fallback pose) accepted with ``segment_verified`` False, so the plan can enter the
    safe space.
    ``(None, 0, False)`` when none of these is found.
    """
    # the segment check the plan is held to; the line walk only to find how far it is safe
    if bool(grid.segment_safe(robot, q_prev[None], q_new[None])[0]):
        return q_new, 0, True
    last_safe, _ = grid.check_line(robot, q_prev, q_new)
    if not from_safe and bool(grid.poses_safe(robot, q_new[None])[0]):
        return q_new, 0, False
    q_c: np.ndarray | None = None
    step = float(np.linalg.norm(q_new - q_prev))
    long_correction = False  # safe to reach, but away from the neighbours: the last resort
    if sdf is not None:
        corrected, ok = sdf.correct(robot, q_new)
        if ok:
            q_c = np.clip(np.asarray(corrected, dtype=np.float64), lower, upper)
            if bool(np.all(grid.segment_safe(robot, q_prev[None], q_c[None]))):
                if _stays_near(q_c, q_new, step, fallback):
                    return q_c, 1, True
                long_correction = True
    if from_safe:
        last_safe = np.asarray(last_safe, dtype=np.float64)
        moved = float(np.linalg.norm(last_safe - q_prev))
        if moved > 0.1 * step and bool(
                grid.segment_safe(robot, q_prev[None], last_safe[None])[0]):
            return last_safe, 1, True
    elif q_c is not None and bool(grid.poses_safe(robot, q_c[None])[0]):
        return q_c, 1, False
    def recorded() -> Iterator[np.ndarray | None]:
        yield fallback
        if along is not None:
            yield along()

    # a demonstrated pose whose tool point lies farther from the step's than
    # `FALLBACK_REACH` times the step's tool move is taken only when no nearer one is
    # safe to reach: near a corner the pose nearest the step in the joints can lie
    # centimetres back along a demo
    far = None
    for poses in recorded():
        if poses is None or not len(poses):
            continue
        # the demonstrated poses, closest to q_new first
        F = np.asarray(poses, dtype=np.float64)
        F = F[np.argsort(np.linalg.norm(F - q_new, axis=1))]
        ok = np.flatnonzero(grid.segment_safe(robot, np.repeat(q_prev[None], len(F), axis=0),
                                              F))
        if ok.size:
            ends = np.asarray(robot.tool_positions(np.stack([q_prev, q_new, *F[ok]])))
            reach = FALLBACK_REACH * float(np.linalg.norm(ends[1] - ends[0]))
            near = ok[np.linalg.norm(ends[2:] - ends[1], axis=1) <= reach]
            if near.size:
                return F[near[0]].copy(), 1, True
            if far is None:
                far = F[ok[0]].copy()
        if not from_safe:
            safe_pose = grid.poses_safe(robot, F)
            if safe_pose.any():
                return F[int(np.argmax(safe_pose))].copy(), 1, False
    if far is not None:
        return far, 1, True
    if from_safe and sdf is not None:
        # on the edge of the swept space where it steps in: off the edge, to go on from
        # there, no farther than the step it replaces (the plan stays among its neighbours)
        q_in = np.clip(sdf.centre(robot, q_prev, max_move=step), lower, upper)
        if not np.array_equal(q_in, q_prev) and bool(
                grid.segment_safe(robot, q_prev[None], q_in[None])[0]):
            return q_in, 1, True
    if long_correction:
        return q_c, 1, True
    return None, 0, False


def _stays_near(q_c: np.ndarray, q_new: np.ndarray, step: float,
                neighbours: np.ndarray | None) -> bool:
    """Whether the correction ``q_c`` of ``q_new`` keeps the plan among its neighbours:
    no farther from their recorded poses than ``q_new`` is, give or take one ``step``
    (without recorded poses: no longer than `MAX_CORRECTION_STEPS` steps)."""
    if neighbours is None or not len(neighbours):
        return float(np.linalg.norm(q_c - q_new)) <= MAX_CORRECTION_STEPS * step
    F = np.asarray(neighbours, dtype=np.float64)
    near_c = float(np.min(np.linalg.norm(F - q_c, axis=1)))
    near_new = float(np.min(np.linalg.norm(F - q_new, axis=1)))
    return near_c <= near_new + step


def _approach_goal(
    ctx: PlannerContext,
    robot: Robot,
    grid: OccupancyGrid,
    sdf: NearestSafeVoxelField,
    nbrs: np.ndarray,
    points: list[np.ndarray],
    configs: list[np.ndarray],
    history: list[np.ndarray],
    speeds: list[float],
    lower: np.ndarray,
    upper: np.ndarray,
    ik_seed: int,
) -> int:
    """Finish at the demonstrated goal: straight steps (at most d_u) to the weighted mean
    of the followed demos' last points, when it lies ahead within a few d_u."""
    d_u = ctx.d_u
    p = points[-1]
    ends = ctx.last[ctx.demo[nbrs]]
    d = np.linalg.norm(ctx.points[ends] - p, axis=1)
    w = 1.0 / (d_u + d)
    w /= w.sum()
    goal = w @ ctx.points[ends]
    gap = goal - p
    dist = float(np.linalg.norm(gap))
    if dist <= 0.25 * d_u or dist > 4.0 * d_u:
        return 0
    if len(points) >= 2 and float(gap @ (p - points[-2])) <= 0.0:
        return 0
    n = int(np.ceil(dist / d_u))
    corrections = 0
    q = configs[-1]
    posture = w @ ctx.configurations[ends]
    R = (
        None
        if ctx.space == "joint"
        else _project_rotation(np.einsum("n,nij->ij", w, ctx.rotations_for(robot)[ends]))
    )
    for k in range(1, n + 1):
        x = p + gap * (k / n)
        if ctx.space == "joint":
            x = np.clip(x, lower, upper)
            q_new: np.ndarray | None = x
        else:
            q_new = _track(robot, x, q, posture, R, ik_seed)  # type: ignore[arg-type]
            if q_new is None:
                break
        if grid is not None:
            q_safe, n_corr, verified = _make_safe(robot, grid, sdf, q, q_new, lower, upper)
            if q_safe is None or q_safe is not q_new or not verified:
                break
            corrections += n_corr
        q = np.asarray(q_new, dtype=np.float64)
        points.append(q.copy() if ctx.space == "joint" else x)
        configs.append(q.copy())
        history.append(ends.copy())
        speeds.append(float(w @ ctx.speed[ends]))
    return corrections


def _put_back_on_consensus(
    ctx: PlannerContext,
    robot: Robot,
    grid: OccupancyGrid | None,
    usable: np.ndarray,
    points: list[np.ndarray],
    configs: list[np.ndarray],
    history: list[np.ndarray],
    speeds: list[float],
) -> None:
    """Replace, in place, the stretches of a finished walk that follow one
    demonstration's detour away from the others by the recorded poses of a
    demonstration that agrees with them (`pbd_core.detours`)."""
    Q = np.asarray(configs, dtype=np.float64)
    found = find_detours(ctx, robot, grid, usable, Q, history)
    for d in reversed(found):  # from the end, so that earlier indices stay valid
        replaced = slice(d.start + 1, d.stop)
        points[replaced] = list(ctx.points[d.points])
        configs[replaced] = list(ctx.configurations[d.points])
        history[replaced] = d.neighbors
        speeds[replaced] = ctx.speed[d.points].tolist()


def _assemble(
    ctx: PlannerContext,
    robot: Robot,
    points: list[np.ndarray],
    configs: list[np.ndarray],
    history: list[np.ndarray],
    speeds: list[float],
    reached: bool,
    reason: str,
    corrections: int,
    *,
    usable: np.ndarray | None = None,
) -> Plan:
    """The plan of a walk; with ``usable`` (the points the walk could use) also the local
    consensus of the demonstrations along it (`local_consensus`)."""
    P = np.asarray(points, dtype=np.float64)
    Q = np.asarray(configs, dtype=np.float64)
    tool = np.asarray(robot.tool_positions(Q), dtype=np.float64)
    t = time_from_start(
        P,
        Q,
        np.asarray(speeds, dtype=np.float64),
        np.asarray(robot.velocity_limits, dtype=np.float64),
    )
    demos = np.unique(np.concatenate([ctx.demo[h] for h in history])) if history else []
    return Plan(
        points=P,
        configurations=Q,
        tool_positions=tool,
        time_from_start=t,
        reached_goal=reached,
        stop_reason=reason,
        corrections=int(corrections),
        neighbor_history=[h.copy() for h in history],
        demos_used=tuple(int(d) for d in demos),
        space=ctx.space,
        d_u=ctx.d_u,
        speeds=np.asarray(speeds, dtype=np.float64),
        neighbor_tools=[ctx.tool_positions[h] for h in history],
        neighbor_turn=np.array([median(ctx.turn[h]) for h in history]),
        **({} if usable is None else dict(zip(
            ("consensus", "spread"), local_consensus(ctx, usable, P, history), strict=True))),
    )


