"""Walks that leave the demonstrations' consensus with one demonstration, put back on it.

Alg 6.1 places each pose from its few neighbours, nearest first (sec. 6.2). Where one
demonstration leaves the others for a detour or a correction (a person's hand-guided
demos do so by 1-5 cm) and the walk is following that demonstration, its neighbours are
that demonstration's own points: the others lie centimetres away in the tool space and
farther in the joint space (their null-space postures differ), so the walk reproduces the
detour. Here the finished walk is compared, pose by pose, with where the other
demonstrations of the strategy agree (`consensus_of_all`: every usable demonstration's
tool path, not only those the walk's neighbours link to); a stretch where the walk lies
more than `DETOUR_MIN` from that consensus, and comes back to it, is replaced by the
recorded poses of the agreeing demonstration nearest the consensus. The known-safe space
around the tool is a tube of the tool's radius about each demonstration (a point between
two demonstrations a few millimetres apart is unknown space), so the plan switches onto
that demonstration, and off it, only where the walk passes within `SWITCH_REACH` of it,
each switch a segment that passes the occupancy-grid checks of sec. 6.3. The rest of the
plan is untouched, and so is a plan in a task frame.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from pbd_core.consensus import biweight_centre
from pbd_core.demonstration import true_runs
from pbd_core.metrics import path_length
from pbd_core.occupancy import OccupancyGrid
from pbd_core.planner_context import PlannerContext
from pbd_core.protocols import Robot

DETOUR_MIN = 0.01
"""Distance (m) of the walk's tool point from the consensus of the other demonstrations
beyond which the walk is following one demonstration's detour: more than the slow drift
between a person's demos (3-8 mm), less than their detours and corrections (1-5 cm)."""
DETOUR_SHARED = 0.015
"""Distance (m) from the walk's tool point within which a neighbour lent by another
demonstration shows that demonstration going the walk's way: the drift between a
person's demos (3-8 mm) with room to spare, short of the top of a detour (1-5 cm off)."""
DETOUR_JOIN = 0.003
"""Distance (m) from the consensus within which the walk is back on it: the stretch
replaced lies between two such poses."""
SWITCH_REACH = 0.003
"""Largest distance (m) of the walk's tool point from another demonstration's tool path
where the walk may switch onto it: the occupancy grid around the tool is a tube of the
tool's radius plus a voxel about each demonstration, and the switch must stay inside."""
DETOUR_REACH = 0.06
"""Tool-space radius (m) within which a demonstration lends its nearest point to the
consensus of `consensus_of_all` (the largest detours of a person's demos, 5 cm)."""
DETOUR_MIN_POSES = 3
"""Shortest run of poses off the consensus that is taken for a detour."""
DETOUR_MAX_SHARE = 0.5
"""Largest share of the walk a detour may take, its poses off the consensus and those at
its top where none is known (a walk that is mostly off the consensus is another strategy,
not a detour), and a replacement, unless `DETOUR_LEAD` allows it more."""
DETOUR_LEAD = 1.0
"""How far before a detour and after it (in lengths of the detour, in poses) the walk may
switch onto the agreeing demonstration: the drift of a few millimetres that leads a
person's demo into a detour keeps the walk off every other demo until the detour, so the
switch can come that much earlier and later; a replacement this much longer than the
detour, and longer than `DETOUR_MAX_SHARE` of the walk, is not put back."""


@dataclass(frozen=True)
class AllConsensus:
    """Per walk pose: where the usable demonstrations agree (``centre`` (n, 3), NaN where
    fewer than two do) and the graph point of each demo that counts (``points``
    (n, demos), -1 where it does not); per demo its usable points and their k-d tree
    over the tool points (``trees``, None for a demo with none)."""

    centre: np.ndarray
    points: np.ndarray
    trees: list[tuple[np.ndarray, cKDTree] | None]


def consensus_of_all(ctx: PlannerContext, usable: np.ndarray, X: np.ndarray) -> AllConsensus:
    """For each walk tool point ``X[k]``: the nearest usable tool point of every
    demonstration within `DETOUR_REACH`, never behind that demo's progress, combined as
    `local_consensus` combines its candidates (`biweight_centre`). A demo's point counts
    when it is an inlier; the centre is NaN unless at least two demos and a majority of
    those near agree."""
    n, nd = len(X), ctx.n_demos
    tp = ctx.tool_positions
    index = ctx.index
    hops = ctx.hops
    match = np.full((n, nd), -1, dtype=np.int64)
    trees: list[tuple[np.ndarray, cKDTree] | None] = []
    for j in range(nd):
        ids = np.arange(ctx.first[j], ctx.last[j] + 1)
        ids = ids[usable[ids]]
        if ids.size == 0:
            trees.append(None)
            continue
        tree = cKDTree(tp[ids])
        trees.append((ids, tree))
        kk = min(8, ids.size)
        dist, nn = tree.query(X, k=kk, distance_upper_bound=DETOUR_REACH)
        found = np.asarray(dist).reshape(n, kk) < np.inf
        cand = ids[np.where(found, np.asarray(nn).reshape(n, kk), 0)]
        cand_idx = np.where(found, index[cand], -1).tolist()
        cand = cand.tolist()
        column = match[:, j]
        progress = -1
        for k in range(n):  # nearest first, never behind the demo's progress
            for c, i in zip(cand[k], cand_idx[k], strict=True):
                if i >= 0 and i >= progress - hops:
                    column[k] = c
                    progress = max(progress, i)
                    break
    present = match >= 0
    centre, w = biweight_centre(tp[np.maximum(match, 0)], present,
                                present.astype(np.float64), X)
    inl = w > 0.0
    have, support = present.sum(axis=1), inl.sum(axis=1)
    agreed = (have >= 2) & (support >= 2) & (2 * support > have)
    return AllConsensus(np.where(agreed[:, None], centre, np.nan),
                        np.where(agreed[:, None] & inl, match, -1), trees)


@dataclass(frozen=True)
class Detour:
    """A stretch ``[start, stop]`` of the walk (both ends kept) and the recorded graph
    points whose poses replace the poses strictly between them, with each one's
    neighbours (graph points)."""

    start: int
    stop: int
    points: np.ndarray
    neighbors: list[np.ndarray]


def find_detours(ctx: PlannerContext, robot: Robot, grid: OccupancyGrid | None,
                 usable: np.ndarray, Q: np.ndarray,
                 history: Sequence[np.ndarray]) -> list[Detour]:
    """The stretches of the walk ``Q`` (its neighbours per pose: ``history``) that follow
    one demonstration off the others' consensus, each with the recorded poses of the
    agreeing demonstration nearest the consensus that replace it (see the module). A
    stretch where two or more demonstrations lend the walk neighbours that lie along it
    (within `DETOUR_SHARED` of its tool point; the graph may link a detour to demos
    centimetres away) is theirs in common (another way of doing the task, before a
    question separates it), not a detour."""
    n = len(Q)
    if n < 2 * DETOUR_MIN_POSES + 2 or robot.task_frame is not None:
        # (in a task frame the recorded poses are those of the rig where it stood then)
        return []
    # a walk that follows one demonstration alone has neighbours along it from that one
    # only (the graph may link it to others centimetres away): where no stretch of it
    # does, there is nothing to look for (and the consensus is not built)
    X = np.asarray(robot.tool_positions(Q), dtype=np.float64)
    along = _along_walk(ctx, X, history)
    demo = ctx.demo
    alone = np.array([h.size > 0 and demo[h].min() == demo[h].max() for h in along])
    if not any(b - a >= DETOUR_MIN_POSES for a, b in true_runs(alone)):
        return []
    agree = consensus_of_all(ctx, usable, X)
    off = np.linalg.norm(X - agree.centre, axis=1)
    known = np.isfinite(off)
    far = known & (off > DETOUR_MIN)
    near = known & (off <= DETOUR_JOIN)
    out: list[Detour] = []
    for a, b in true_runs(far):
        if b - a < DETOUR_MIN_POSES or a == 0 or b >= n:  # it has to leave and come back
            continue
        # back to where the walk is on the consensus again, across poses where too few
        # demos lie near for one (the top of a detour: the others are centimetres away)
        lo, hi = a - 1, b
        while lo > 0 and not near[lo]:
            lo -= 1
        while hi < n - 1 and not near[hi]:
            hi += 1
        stretch = _off_stretch(far | ~known, a, b)
        if not (near[lo] and near[hi]) or stretch > DETOUR_MAX_SHARE * n:
            continue
        floor = out[-1].stop if out else 1
        if lo <= floor:
            continue
        lenders = np.zeros(ctx.n_demos)
        for h in along[a:b]:
            lenders[np.unique(ctx.demo[h])] += 1.0
        if np.count_nonzero(lenders >= 0.5 * (b - a)) >= 2:
            continue
        longest = int(max(DETOUR_MAX_SHARE * n, (1.0 + 2.0 * DETOUR_LEAD) * stretch))
        detour = _along_agreeing_demo(ctx, robot, grid, agree, Q, X, a, b, floor, longest)
        if detour is not None:
            out.append(detour)
    return out


def _along_walk(ctx: PlannerContext, X: np.ndarray,
                history: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Per walk pose, its neighbours (graph points) whose tool points lie within
    `DETOUR_SHARED` of the walk's tool point ``X[k]``: the demos going the walk's way."""
    tp = ctx.tool_positions
    return [h[np.linalg.norm(tp[h] - X[k], axis=1) <= DETOUR_SHARED]
            for k, h in enumerate(history)]


def _off_stretch(off: np.ndarray, a: int, b: int) -> int:
    """Length of the run of ``off`` poses around ``a..b-1``: the detour with the poses
    where no consensus is known at its top, not the drift of a few millimetres that may
    lead into it and out of it (a person's demo drifts by 3-8 mm)."""
    lo, hi = a, b
    while lo > 0 and off[lo - 1]:
        lo -= 1
    while hi < len(off) and off[hi]:
        hi += 1
    return hi - lo


def _along_agreeing_demo(ctx: PlannerContext, robot: Robot, grid: OccupancyGrid | None,
                         agree: AllConsensus, Q: np.ndarray, X: np.ndarray, a: int, b: int,
                         floor: int, longest: int) -> Detour | None:
    """The walk off the consensus on ``a..b-1`` replaced by the recorded poses of the
    agreeing demonstration nearest the consensus there, switched onto where the walk
    passes within `SWITCH_REACH` of it before ``a`` (not before pose ``floor``) and off
    after ``b``, at most ``longest`` poses apart, each pose and segment checked, and no
    longer than the walk it replaces (a detour is a way around); None when no
    demonstration allows it."""
    centres = agree.centre[a:b]
    counted = agree.points[a:b]
    order = []
    for j in range(ctx.n_demos):
        mine = counted[:, j] >= 0
        if mine.mean() < 0.9:
            continue
        d = np.linalg.norm(ctx.tool_positions[counted[mine, j]] - centres[mine], axis=1)
        order.append((float(np.mean(d)), j))
    for _, j in sorted(order):
        kept = agree.trees[j]
        if kept is None or kept[0].size < 2:
            continue
        ids, tree = kept
        dist, nn = tree.query(X)
        cand_in = [k for k in range(a - 1, floor - 1, -1) if dist[k] <= SWITCH_REACH]
        cand_out = [k for k in range(b, min(len(X) - 1, a + longest))
                    if dist[k] <= SWITCH_REACH]
        for k_in, i_in, k_out, i_out in _switches(ctx, robot, grid, Q, ids, nn, cand_in,
                                                  cand_out, longest):
            pts = ids[i_in:i_out + 1]
            if path_length(np.vstack([X[k_in], ctx.tool_positions[pts], X[k_out]])) > (
                    path_length(X[k_in:k_out + 1])):
                continue  # no way around: that demo goes another way of its own
            if grid is not None:  # the recorded poses, and every step between them (a
                # retrace the walk skips leaves two recorded poses next to each other)
                full = np.concatenate([Q[k_in:k_in + 1], ctx.configurations[pts],
                                       Q[k_out:k_out + 1]])
                if not (grid.poses_safe(robot, full).all()
                        and grid.segment_safe(robot, full[:-1], full[1:]).all()):
                    continue
            neighbors = []
            for p in pts.tolist():
                k = int(np.clip(np.argmin(np.linalg.norm(
                    X[k_in:k_out + 1] - ctx.tool_positions[p], axis=1)) + k_in, a, b - 1))
                others = agree.points[k]
                neighbors.append(np.unique(np.r_[p, others[others >= 0]]))
            return Detour(k_in, k_out, pts, neighbors)
    return None


def _switches(ctx: PlannerContext, robot: Robot, grid: OccupancyGrid | None, Q: np.ndarray,
              ids: np.ndarray, nn: np.ndarray, cand_in: list[int], cand_out: list[int],
              longest: int) -> Iterator[tuple[int, int, int, int]]:
    """The walk poses where the switch onto and off a demonstration (its usable points
    ``ids``, the nearest of each walk pose ``nn``) can be made, latest switch on and
    earliest switch off first, at most ``longest`` poses apart, with the demonstration's
    points there: ``(k_in, i_in, k_out, i_out)``, ``i_in < i_out``, both switching
    segments passing the grid checks."""

    def safe(qa: np.ndarray, qb: np.ndarray) -> bool:
        return grid is None or bool(grid.segment_safe(robot, qa[None], qb[None])[0])

    for k_in in cand_in:
        i_in = int(nn[k_in])
        if not safe(Q[k_in], ctx.configurations[ids[i_in]]):
            continue
        for k_out in cand_out:
            i_out = int(nn[k_out])
            if k_out - k_in <= longest and i_out > i_in and safe(
                    ctx.configurations[ids[i_out]], Q[k_out]):
                yield k_in, i_in, k_out, i_out
                break
