"""Everything the planner needs that depends only on the model, built once per model
(thesis sec. 6.2): the demonstrations' points with their k-d tree, successor table,
graph reachability, local demonstrated speeds and turn curvature, and the retraces
(stretches where a demo goes back along its own path)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from pbd_core.demonstration import true_runs
from pbd_core.errors import PlanningError
from pbd_core.neighbor_graph import NeighborGraph
from pbd_core.protocols import Robot

SPACES = ("joint", "workspace")
"""The planning spaces: joint angles, or the tool point in the base frame."""
HOPS = 3
"""Graph links a new neighbour may be from the current ones (sec. 6.2)."""


def graph_arrays(graph: NeighborGraph) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    offsets = np.asarray(graph.offsets, dtype=np.int64)
    points = np.asarray(graph.points, dtype=np.float64)
    demo = np.asarray(graph.demo, dtype=np.int64)
    index = np.asarray(graph.index, dtype=np.int64)
    return offsets, points, demo, index


def _local_speeds(traj: Any) -> np.ndarray:
    """Demonstrated speed (planning-space units / s) at each point of ``traj``.

    Speeds below a quarter of the demo's median are raised to it, so a pause in one
    demonstration does not stop the plan.
    """
    P = np.asarray(traj.points, dtype=np.float64)
    t = np.asarray(traj.times, dtype=np.float64)
    if len(P) < 2:
        return np.ones(len(P))
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    dt = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(dt > 0, seg / np.where(dt > 0, dt, 1.0), np.nan)
    good = np.isfinite(v) & (v > 0)
    if not good.any():
        return np.ones(len(P))
    med = float(np.median(v[good]))
    v = np.where(good, v, med)
    v = np.maximum(v, 0.25 * med)
    per_point = np.empty(len(P))
    per_point[0], per_point[-1] = v[0], v[-1]
    per_point[1:-1] = 0.5 * (v[:-1] + v[1:])
    return per_point


def _turn_curvature(P: np.ndarray) -> np.ndarray:
    """Menger curvature (1/m) of a demo's tool path at each of its points (0 at the ends)."""
    P = np.asarray(P, dtype=np.float64)
    out = np.zeros(len(P))
    if len(P) >= 3:
        a = P[1:-1] - P[:-2]
        b = P[2:] - P[1:-1]
        c = P[2:] - P[:-2]
        area2 = np.linalg.norm(np.cross(a, b), axis=1)
        den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(c, axis=1)
        out[1:-1] = np.where(den > 0, 2.0 * area2 / np.maximum(den, 1e-300), 0.0)
    return out


def sorted_unique(a: np.ndarray) -> np.ndarray:
    """``np.unique(a)`` of a 1-D integer array (sorted distinct values)."""
    a = np.sort(a)
    if a.size > 1:
        a = a[np.concatenate(([True], a[1:] != a[:-1]))]
    return a


def closest_per_demo(cand: np.ndarray, dist: np.ndarray, demo: np.ndarray) -> np.ndarray:
    """Order of ``cand`` keeping only the closest candidate of each demo, closest first."""
    if cand.size == 0:
        return np.empty(0, dtype=np.int64)
    order = np.lexsort((dist, demo))
    d = demo[order]
    # the first of each demo in (demo, dist) order is its closest candidate
    first = np.concatenate(([True], d[1:] != d[:-1]))
    keep = order[first]
    return keep[np.argsort(dist[keep], kind="stable")]


def median(x: np.ndarray) -> float:
    """``np.median`` of a short 1-D float array (0 when empty; NaN if any is NaN)."""
    n = len(x)
    if n == 0:
        return 0.0
    v = np.sort(x).tolist()
    if v[-1] != v[-1]:  # np.sort puts NaN last
        return math.nan
    h = n // 2
    return float(v[h]) if n % 2 else (v[h - 1] + v[h]) / 2.0


class PlannerContext:
    """Per-model structures for `plan`: built once, reused by every plan.

    Holds the stacked points, successor table (-1 at each demo's end), 3-hop forward
    reachability (CSR of ``(A + I)^3``), a k-d tree over all points, the stacked
    configurations / tool points and the demonstrated local speeds.
    """

    def __init__(
        self,
        graph: NeighborGraph,
        trajectories: Sequence[Any],
        *,
        rotations: np.ndarray | None = None,
        space: str | None = None,
        d_u: float | None = None,
        hops: int = HOPS,
    ) -> None:
        if len(trajectories) == 0:
            raise PlanningError("cannot plan without demonstrations")
        offsets, points, demo, index = graph_arrays(graph)
        lengths = np.array([len(t.points) for t in trajectories], dtype=np.int64)
        if len(offsets) != len(trajectories) + 1 or not np.array_equal(np.diff(offsets), lengths):
            raise PlanningError(
                "neighbor graph and trajectories disagree (different demos or point counts); "
                "learn the model again"
            )
        self.graph = graph
        self.trajectories = list(trajectories)
        self.space = str(space if space is not None else trajectories[0].space)
        if self.space not in SPACES:
            raise PlanningError(f"space must be one of {SPACES}, not {self.space!r}")
        self.d_u = float(d_u if d_u is not None else trajectories[0].d_u)
        if not (np.isfinite(self.d_u) and self.d_u > 0):
            raise PlanningError(f"d_u must be a positive number, got {self.d_u!r}")
        self.hops = int(hops)
        self.offsets, self.points, self.demo, self.index = offsets, points, demo, index
        self.n_points = len(points)
        self.n_demos = len(trajectories)
        self.lengths = lengths
        self.first = offsets[:-1].copy()
        self.last = offsets[1:] - 1
        succ = np.arange(1, self.n_points + 1, dtype=np.int64)
        succ[self.last] = -1
        self.successor = succ
        self.phase = index / np.maximum(lengths[demo] - 1, 1)
        self.configurations = np.concatenate(
            [np.asarray(t.configurations, dtype=np.float64) for t in trajectories]
        )
        self.tool_positions = np.concatenate(
            [np.asarray(t.tool_positions, dtype=np.float64) for t in trajectories]
        )
        self.speed = np.concatenate([_local_speeds(t) for t in trajectories])
        self.turn = np.concatenate([_turn_curvature(t.tool_positions) for t in trajectories])
        self.tree = cKDTree(points)

        A = sp.csr_matrix(graph.adjacency, dtype=np.float64)
        A.data[:] = 1.0
        self.adjacency = A
        reach = sp.identity(self.n_points, format="csr", dtype=np.float64) + A
        R = reach
        for _ in range(self.hops - 1):
            R = R @ reach
            R.data[:] = 1.0
        R = sp.csr_matrix(R)
        R.sort_indices()
        self.reach_indptr = R.indptr.astype(np.int64)
        self.reach_indices = R.indices.astype(np.int64)
        self.adj_indptr = A.indptr.astype(np.int64)
        self.adj_indices = A.indices.astype(np.int64)
        self._reach_ptr: list[int] = self.reach_indptr.tolist()
        self._adj_ptr: list[int] = self.adj_indptr.tolist()

        links = np.asarray(getattr(graph, "inter_links", np.empty((0, 2))), dtype=np.int64)
        if links.size:
            lens = np.linalg.norm(points[links[:, 0]] - points[links[:, 1]], axis=1)
            self.widen_radius = max(5.0 * self.d_u, float(np.quantile(lens, 0.9)))
        else:
            self.widen_radius = 5.0 * self.d_u
        self.rotations: np.ndarray | None = None
        """Demonstrated tool rotations (P, 3, 3) in the planning frame, or None
        (`rotations_for`)."""
        if rotations is not None:
            R = np.asarray(rotations, dtype=np.float64)
            if R.shape != (self.n_points, 3, 3):
                raise PlanningError(f"tool rotations have shape {R.shape}; the graph has "
                                    f"{self.n_points} points")
            self.rotations = R
        self._scratch = np.zeros(self.n_points, dtype=bool)
        self.retrace = retraces(points, offsets, self.d_u, self.tool_positions)
        # per point, how many points of its demo up to it are not retraced, and the next
        # point at or after it that is not (-1: none): a demo skips its retraces
        keep = ~self.retrace
        self.forward_index = np.cumsum(keep) - np.repeat(
            np.concatenate([[0], np.cumsum(keep)[offsets[1:-1] - 1]]), lengths)
        nxt = np.where(keep, np.arange(self.n_points), self.n_points)
        nxt = np.minimum.accumulate(nxt[::-1])[::-1]
        self.next_kept = np.where(nxt <= np.repeat(self.last, lengths), nxt, -1)
        self.index_global = np.asarray(index, dtype=np.int64)

    # .................................................................. queries

    @property
    def units(self) -> str:
        return "rad" if self.space == "joint" else "m"

    def rotations_for(self, robot: Robot) -> np.ndarray:
        """The demonstrated tool rotation (P, 3, 3) at every point, the IK targets of a
        workspace plan: those given at construction (in the frame plans are made in,
        e.g. each demo's task frame), else ``robot``'s at the recorded configurations."""
        if self.rotations is not None:
            return self.rotations
        return np.asarray(robot.tool_rotations(self.configurations), dtype=np.float64)

    def first_points(self) -> np.ndarray:
        return self.points[self.first]

    def start_tolerance(self) -> float:
        """Inflation of the start region: 2 d_u plus the mean spread of the first points."""
        F = self.first_points()
        spread = float(np.mean(np.linalg.norm(F - F.mean(axis=0), axis=1)))
        return 2.0 * self.d_u + spread

    def reachable(self, sources: np.ndarray) -> np.ndarray:
        """Points at most ``hops`` forward links from ``sources`` (sources included)."""
        ip, ix = self._reach_ptr, self.reach_indices
        parts = [ix[ip[s] : ip[s + 1]] for s in sources.tolist()]
        if not parts:
            return np.empty(0, dtype=np.int64)
        return sorted_unique(np.concatenate(parts))

    def expand(self, frontier: np.ndarray, visited: np.ndarray) -> np.ndarray:
        """One forward graph hop from ``frontier``, excluding ``visited`` (marked in place)."""
        ip, ix = self._adj_ptr, self.adj_indices
        parts = [ix[ip[s] : ip[s + 1]] for s in frontier.tolist()]
        if not parts:
            return np.empty(0, dtype=np.int64)
        nxt = sorted_unique(np.concatenate(parts))
        nxt = nxt[~visited[nxt]]
        visited[nxt] = True
        return nxt


RETRACE_RADIUS = 1.5
"""Radius (in d_u) within which `retraces` looks for other passes of a demo."""
RETRACE_AWAY = 3.0
"""How far (in d_u) a demo must have gone from its start, or past its end, for a return
there to count as going back over itself."""

RETRACE_TOOL_AWAY = 0.01
"""Least distance (m) the tool goes from the start, or past the end, for a return there to
count as a restart or an overshoot (`retraces`): a person's false starts and overshoots
go 1-10 cm, an arm standing at the goal jitters by millimetres."""


def retraces(points: np.ndarray, offsets: np.ndarray, d_u: float,
             tools: np.ndarray | None = None) -> np.ndarray:
    """(P,) bool: points where a demonstration goes back over itself: before it last
    leaves its start (restarts), after it first reaches its end (out past the goal and
    back), and where within `RETRACE_RADIUS` d_u the same demo passes more often the other
    way than this way (a backtrack: forward, back and forward again; each pass a run of
    consecutive points going one way, its direction its mean action). Where it passes as often each
    way (down to a touch point and up again) nothing is marked. With the tool points
    ``tools`` (P, 3) of joint-space ``points``, a restart or an overshoot is also found by
    the tool (within `RETRACE_RADIUS` mean tool steps of the start or the end, away by
    `RETRACE_AWAY` of them and `RETRACE_TOOL_AWAY`)."""
    out = np.zeros(len(points), dtype=bool)
    r = RETRACE_RADIUS * d_u
    for lo, hi in zip(offsets[:-1].tolist(), offsets[1:].tolist(), strict=True):
        X = points[lo:hi]
        n = len(X)
        if n < 4:
            continue
        # a demo that comes back to its start (a restart) is followed from where it last
        # leaves it; one that reaches its end and goes on (past the goal and back) up to
        # where it first reaches it; by the tool as well, where the tool points of
        # joint-space points are given (a hand may come back holding another posture)
        T = None if tools is None else tools[lo:hi]
        step = 0.0 if T is None else float(np.mean(np.linalg.norm(np.diff(T, axis=0), axis=1)))
        spaces = [(X, r, RETRACE_AWAY * d_u)]
        if step > 0.0:
            spaces.append((T, RETRACE_RADIUS * step, max(RETRACE_AWAY * step,
                                                         RETRACE_TOOL_AWAY)))
        for D, reach, gone in spaces:
            for at in (0, n - 1):
                run = _went_back(D, at, reach, gone)
                if run is not None:
                    out[lo + run[0] : lo + run[1]] = True
        act = np.zeros_like(X)
        act[:-1] = X[1:] - X[:-1]
        act[-1] = act[-2]
        act /= np.maximum(np.linalg.norm(act, axis=1, keepdims=True), 1e-300)
        tree = cKDTree(X)
        ends = np.minimum(np.linalg.norm(X - X[0], axis=1), np.linalg.norm(X - X[-1], axis=1))
        for k, near in enumerate(tree.query_ball_point(X, r)):
            if out[lo + k] or ends[k] <= RETRACE_AWAY * d_u:
                continue
            near = np.sort(np.asarray(near, dtype=np.int64))
            if near.size < 2:
                continue
            # passes: runs of consecutive points going one way
            turn = np.einsum("ij,ij->i", act[near[:-1]], act[near[1:]]) < 0.0
            cut = np.flatnonzero((np.diff(near) > 1) | turn) + 1
            if cut.size == 0:
                continue  # one pass only
            same = opposite = 0
            for run in np.split(near, cut):
                c = float(act[run].sum(axis=0) @ act[k])
                if c > 0.5 * len(run):
                    same += 1
                elif c < -0.5 * len(run):
                    opposite += 1
            out[lo + k] = opposite > same
        _mark_repasses(X, out[lo:hi], r)
    return out


def _went_back(D: np.ndarray, at: int, near: float, away: float) -> tuple[int, int] | None:
    """Where the path ``D`` (n, d) goes back to its start (``at`` 0) or past its end
    (``at`` n - 1) and returns: the first half's last point within ``near`` of the start
    when an earlier one lies beyond ``away`` (the points between are a restart), or the
    second half's first point within ``near`` of the end when a later one lies beyond
    ``away`` (the points after it go out past the goal and back); None when it does not."""
    n = len(D)
    half = n // 2
    i = np.arange(half) if at == 0 else np.arange(half, n)
    d = np.linalg.norm(D[i] - D[at], axis=1)
    hit = np.flatnonzero(d <= near)
    if at == 0:
        last = int(hit.max())
        return (1, last) if np.any(d[:last] > away) else None
    first = int(hit.min())
    return (half + first + 1, n - 1) if np.any(d[first:] > away) else None


def _mark_repasses(X: np.ndarray, marked: np.ndarray, r: float) -> None:
    """Mark, in place, where a demo ``X`` going forward again after a backtrack (a
    ``marked`` run) passes over the ground it covered before it: up to its point nearest
    where it turned back (within ``r``), so that a walk skipping the backtrack goes on
    from there instead of stepping back to where the backtrack ended. A demo that first
    goes farther than ``r`` away from there (down to a touch point and back up, after a
    point marked at the top) is not going over the backtrack's ground again."""
    n = len(X)
    runs = true_runs(marked)
    for a, b in runs:
        if a == 0 or b >= n:
            continue
        d = np.linalg.norm(X[b:] - X[a - 1], axis=1)
        close = np.flatnonzero(d <= r)
        if close.size == 0 or close[0] == 0:
            continue
        j = int(close[0])
        while j + 1 < len(d) and d[j + 1] < d[j]:
            j += 1
        if np.max(d[: j + 1]) > d[0] + r:
            continue  # it goes away first (down to a touch point and up): not a repass
        marked[b : b + j] = True
