"""A plan that follows the local consensus of the chosen strategy's demonstrations
(thesis sec. 6.2, eq. 6.3-6.4, applied along the whole walk): the demos' points near
each plan point, averaged with a robust weight, give a target inside their local spread;
the plan is moved toward it, inside the occupancy grid, by a bounded smoothing QP lifted
to the joints."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from pbd_core.occupancy import OccupancyGrid
from pbd_core.plan import Plan
from pbd_core.planner_context import RETRACE_RADIUS, PlannerContext, closest_per_demo
from pbd_core.protocols import Robot

CONSENSUS_REACH = 0.02
"""Tool-space distance (m) beyond which a demonstration's point does not count toward the
local consensus (Tukey's biweight): the wobble and drift of a person's demos (a few mm)
are averaged, a detour or a correction of one demo (1-5 cm) is left out."""
CONSENSUS_LINKS = 2
"""Walk steps whose neighbours' graph reach gives the candidate points of a step."""
CONSENSUS_RAMP = 6
"""Steps over which a demonstration's weight in the consensus ramps in and out, so that
a demo joining or leaving the agreeing set moves the consensus gradually."""
CONSENSUS_STIFFNESS = 40.0
"""Scale (in plan steps, d_u each) of the smoothing of `follow_consensus`: between the
demos' spread it keeps wiggles no shorter than about this many steps."""
CONSENSUS_TOLERANCE = 0.0005
"""Margin (m) added to the demos' spread around the consensus within which
`follow_consensus` keeps the tool point (the IK and the resolution of the demos'
resampling)."""
CONSENSUS_ROUNDS = 16
"""Rounds of `follow_consensus` that pin failing poses to the walk before it keeps the
walk."""
POSTURE_STIFFNESS = 8.0
"""Smoothing (plan steps) of the walk's configurations that gives the posture and tool
orientation of the smoothed plan."""
QP_ITERS = 40
SHRINK_WINDOW = 2


SHRINK_STEP = 0.0005
"""How far (m) `smooth` pulls in the box edge a failing pose lies against, per round."""
SHRINK_PATIENCE = 4
"""Rounds of small pulls before a failing pose goes to its anchor at once."""


"""Poses on either side of a failing one whose box `smooth` narrows toward the walk."""


def local_consensus(
    ctx: PlannerContext, usable: np.ndarray, P: np.ndarray, history: Sequence[np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Per walk pose, where the followed demonstrations agree (tool point) and the box
    of their spread around it: ``(consensus (n, 3), spread (n, 3, 2))``, the spread as
    the range ``[lo, hi]`` (m) of the agreeing demos along the local frame's axes
    (`_local_frames`: along the path, sideways, up).

    The candidates of step ``k`` are the points graph-reachable (`HOPS` links) from the
    neighbours of the last `CONSENSUS_LINKS` steps, usable by this plan (the answered
    branch, sec. 6.4), the closest of each demonstration to the pose, never behind that
    demonstration's progress; each is replaced by the nearest point of its demo's tool
    path to the walk's tool point (the cross-section). Their tool points are combined by
    an M-estimate (Tukey's biweight, `CONSENSUS_REACH`) started at the median, each
    demo's weight ramped over `CONSENSUS_RAMP` steps where it joins or leaves: the
    density the refinement of Alg 6.2 climbs, taken over the whole agreeing set instead
    of the plan's own few neighbours (thesis 6.3, "close to the clusters of points").
    """
    n, nd = len(P), ctx.n_demos
    pts, demo = ctx.points, ctx.demo
    match = np.full((n, nd), -1, dtype=np.int64)
    for k in range(n):
        src = np.concatenate(list(history[max(0, k - CONSENSUS_LINKS + 1) : k + 1]))
        cand = ctx.reachable(src)
        cand = cand[usable[cand]]
        if cand.size == 0:
            continue
        diff = pts[cand] - P[k]
        keep = closest_per_demo(cand, np.einsum("ij,ij->i", diff, diff), demo[cand])
        match[k, demo[cand[keep]]] = cand[keep]
    present = match >= 0
    # a demo's progress never goes back (a point behind it is a later or earlier pass)
    idx = np.where(present, ctx.index[np.maximum(match, 0)], -1)
    present &= idx >= np.maximum.accumulate(idx, axis=0) - ctx.hops
    walk_tool = np.asarray(_walk_tools(ctx, P, history), dtype=np.float64)
    T = _cross_section(ctx, np.maximum(match, 0), walk_tool)
    ramp = _ramp(present, CONSENSUS_RAMP)
    Tz = np.where(present[..., None], T, 0.0)
    centre, w = biweight_centre(T, present, ramp, walk_tool)
    frames = _local_frames(walk_tool)
    rel = np.einsum("kab,kjb->kja", frames, Tz - centre[:, None])
    inlier = (w > 0.25 * w.max(axis=1, keepdims=True)) & (w > 0)
    lo = np.min(np.where(inlier[..., None], rel, np.inf), axis=1)
    hi = np.max(np.where(inlier[..., None], rel, -np.inf), axis=1)
    lo = np.where(np.isfinite(lo), np.minimum(lo, 0.0), 0.0)
    hi = np.where(np.isfinite(hi), np.maximum(hi, 0.0), 0.0)
    return centre, np.stack([lo, hi], axis=2)


def biweight_centre(T: np.ndarray, present: np.ndarray, weight: np.ndarray,
                    fallback: np.ndarray, rounds: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Per row ``k``, the M-estimate of the points ``T[k, j]`` (``present[k, j]``; each
    weighted ``weight[k, j]``) under Tukey's biweight (`CONSENSUS_REACH`), started at
    their median (``fallback[k]`` for a row with none): ``(centre (n, 3), final weights
    (n, m))``, 0 for a point beyond the reach."""
    with warnings.catch_warnings():  # a row with no point has an all-NaN median
        warnings.simplefilter("ignore", RuntimeWarning)
        centre = np.nanmedian(np.where(present[..., None], T, np.nan), axis=1)
    empty = ~present.any(axis=1)
    centre[empty] = fallback[empty]
    Tz = np.where(present[..., None], T, 0.0)
    w = weight
    for _ in range(rounds):
        d2 = np.sum((Tz - centre[:, None]) ** 2, axis=2)
        u = np.clip(1.0 - d2 / CONSENSUS_REACH**2, 0.0, 1.0)
        w = weight * u * u
        tot = w.sum(axis=1)
        ok = tot > 1e-9
        centre[ok] = np.einsum("kj,kjd->kd", w[ok], Tz[ok]) / tot[ok, None]
    return centre, w


def _walk_tools(ctx: PlannerContext, P: np.ndarray, history: Sequence[np.ndarray]) -> np.ndarray:
    """Tool points of the walk's poses: in workspace the points themselves; in joint space
    the neighbours' tool points moved by the pose's offset (to first order) -- computed
    exactly by the caller's robot where it matters; here only the cross-section needs
    them, so the weighted neighbour tool point is close enough."""
    if ctx.space == "workspace":
        return P
    out = np.empty((len(P), 3))
    for k, h in enumerate(history):
        d = np.linalg.norm(ctx.points[h] - P[k], axis=1)
        w = 1.0 / (ctx.d_u + d)
        out[k] = (w / w.sum()) @ ctx.tool_positions[h]
    return out


def _cross_section(ctx: PlannerContext, match: np.ndarray, X: np.ndarray) -> np.ndarray:
    """For each step (row) and demo (column): the point nearest ``X[k]`` on the tool path
    of that demo around its matched point (the segments to the points before and
    after)."""
    tp = ctx.tool_positions
    first = ctx.first[ctx.demo[match]]
    last = ctx.last[ctx.demo[match]]
    best = tp[match]
    bd = np.sum((best - X[:, None]) ** 2, axis=2)
    for step in (-1, 1):
        other = np.clip(match + step, first, last)
        A, B = tp[match], tp[other]
        AB = B - A
        L2 = np.maximum(np.sum(AB * AB, axis=2), 1e-30)
        t = np.clip(np.sum((X[:, None] - A) * AB, axis=2) / L2, 0.0, 1.0)
        Y = A + t[..., None] * AB
        d = np.sum((Y - X[:, None]) ** 2, axis=2)
        better = d < bd
        best = np.where(better[..., None], Y, best)
        bd = np.where(better, d, bd)
    return best


def _local_frames(X: np.ndarray) -> np.ndarray:
    """Per point of a tool path, rows (along the path, sideways, up): the tangent, the
    horizontal normal and their cross product (any perpendicular pair where the path is
    vertical)."""
    from scipy.ndimage import gaussian_filter1d

    T = np.gradient(gaussian_filter1d(X, 2.0, axis=0, mode="nearest"), axis=0)
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-12)
    N = np.cross(np.array([0.0, 0.0, 1.0]), T)
    weak = np.linalg.norm(N, axis=1) < 0.2
    N[weak] = np.cross(np.array([1.0, 0.0, 0.0]), T[weak])
    N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    U = np.cross(T, N)
    return np.stack([T, N, U], axis=1)


def _ramp(present: np.ndarray, steps: int) -> np.ndarray:
    """Per column of ``present`` (steps x demos), 1 inside a run of presence, falling
    linearly to 0 within ``steps`` of its ends, 0 where absent."""
    n = len(present)
    k = np.arange(n)[:, None]
    last_off = np.maximum.accumulate(np.where(~present, k, -steps), axis=0)
    next_off = np.minimum.accumulate(np.where(~present, k, n - 1 + steps)[::-1], axis=0)[::-1]
    gap = np.minimum(k - last_off, next_off - k).astype(np.float64)
    return np.where(present, np.clip(gap / steps, 0.0, 1.0), 0.0)


def smooth_in_box(C: np.ndarray, frames: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                  stiffness: float, iters: int = QP_ITERS) -> np.ndarray:
    """The smoothest path between the demonstrations' spread: ``x_k = C_k + F_k^T r_k``
    (``F_k = frames[k]``: along the path, sideways, up) minimising
    ``s^4 sum |x_(k-1) - 2 x_k + x_(k+1)|^2 + sum |r_k|^2`` with ``lo_k <= r_k <= hi_k``.

    A box-constrained least-squares problem whose Hessian is banded (each pose couples
    with the two before and after it), solved by `_box_qp`. Returns a path inside the
    boxes.
    """

    n = len(C)
    V = np.swapaxes(frames, 1, 2)  # (n, 3, 3): columns are the frame axes
    mu = float(stiffness) ** 4
    m = 3 * n
    u = 8  # half bandwidth: coordinates of poses two apart
    coef = np.array([1.0, -2.0, 1.0])
    d = C[:-2] - 2.0 * C[1:-1] + C[2:]  # second differences of the centres (n-2, 3)
    r = np.arange(n - 2)
    g = np.zeros(m)
    pq = np.array([(p_, q) for p_ in range(3) for q in range(3)])
    rows, cols, vals = [], [], []
    for i in range(3):
        Vi = V[i : n - 2 + i]
        np.add.at(g, (3 * (r + i))[:, None] + np.arange(3),
                  -mu * coef[i] * np.einsum("rdp,rd->rp", Vi, d))
        for j in range(3):
            blk = mu * coef[i] * coef[j] * np.einsum("rdp,rdq->rpq", Vi, V[j : n - 2 + j])
            rows.append(((3 * (r + i))[:, None] + pq[:, 0]).reshape(-1))
            cols.append(((3 * (r + j))[:, None] + pq[:, 1]).reshape(-1))
            vals.append(blk[:, pq[:, 0], pq[:, 1]].reshape(-1))
    A = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(m, m)).tocsr() + sp.identity(m, format="csr")
    H = np.zeros((u + 1, m))  # upper banded storage: H[u - k, j] = A[j - k, j]
    for k in range(u + 1):
        H[u - k, k:] = A.diagonal(k)
    y = _box_qp(H, g, lo.reshape(-1), hi.reshape(-1), iters)
    return C + np.einsum("kdp,kp->kd", V, y.reshape(n, 3))


def _box_qp(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
            iters: int) -> np.ndarray:
    """argmin 1/2 y^T A y - g^T y subject to lo <= y <= hi, ``A`` symmetric positive
    definite in upper banded storage ``H``: a primal-dual interior-point method (Wright,
    "Primal-dual interior-point methods", SIAM 1997, ch. 1 and 4; centring 0.1, steps to
    0.99 of the boundary), one banded Cholesky solve per iteration. Coordinates with
    ``lo == hi`` are held there."""
    from scipy.linalg import cho_solve_banded, cholesky_banded

    u = H.shape[0] - 1
    fixed = hi - lo <= 1e-12
    free = ~fixed
    width = np.where(free, hi - lo, 1.0)
    big = 1e8 * max(1.0, float(H[u].max()))
    y = np.where(fixed, lo, np.clip(0.0, lo + 0.1 * width, hi - 0.1 * width))
    scale = max(1.0, float(np.max(np.abs(g))))
    z1 = np.where(free, scale, 0.0)
    z2 = np.where(free, scale, 0.0)
    for _ in range(int(iters)):
        s1 = np.where(free, y - lo, 1.0)
        s2 = np.where(free, hi - y, 1.0)
        rd = np.where(free, _banded_matvec(H, y) - g - z1 + z2, 0.0)
        gap = float(np.sum(s1 * z1 + s2 * z2)) / max(1, 2 * int(free.sum()))
        if gap < 1e-10 * scale and float(np.max(np.abs(rd))) < 1e-8 * scale:
            break
        tau = 0.1 * gap
        Hk = H.copy()
        Hk[u] += np.where(free, z1 / s1 + z2 / s2, big)
        rhs = np.where(free, -rd + (tau / s1 - z1) - (tau / s2 - z2), 0.0)
        dy = cho_solve_banded((cholesky_banded(Hk), False), rhs)
        dy[fixed] = 0.0
        dz1 = np.where(free, (tau - s1 * z1 - z1 * dy) / s1, 0.0)
        dz2 = np.where(free, (tau - s2 * z2 + z2 * dy) / s2, 0.0)
        alpha = 1.0
        for v, dv in ((s1, dy), (s2, -dy), (z1, dz1), (z2, dz2)):
            neg = free & (dv < 0)
            if neg.any():
                alpha = min(alpha, 0.99 * float(np.min(-v[neg] / dv[neg])))
        y = y + alpha * dy
        z1 = z1 + alpha * dz1
        z2 = z2 + alpha * dz2
    return np.clip(y, lo, hi)


def _banded_matvec(H: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``A y`` for the symmetric ``A`` in upper banded storage ``H`` (diagonal last)."""
    u = H.shape[0] - 1
    out = H[u] * y
    m = len(y)
    for k in range(1, u + 1):
        band = H[u - k, k:]  # A[i, i + k], i = 0 .. m-k-1
        out[: m - k] += band * y[k:]
        out[k:] += band * y[: m - k]
    return out


def tool_move_steps(robot: Robot, Q: np.ndarray) -> np.ndarray:
    """Per configuration, the (J, 3) map from a tool-point move to the joint move that
    makes it with the tool orientation held (damped least squares through the tool
    Jacobian)."""
    J = np.stack([np.asarray(robot.tool_jacobian(q), dtype=np.float64) for q in Q])
    Jt = np.swapaxes(J, 1, 2)
    A = J @ Jt + 1e-8 * np.eye(6)
    return Jt @ np.linalg.solve(A, np.eye(6)[None, :, :3].repeat(len(Q), axis=0))


def lift_to_tool_path(robot: Robot, Q_ref: np.ndarray, steps: np.ndarray, target: np.ndarray,
          lower: np.ndarray, upper: np.ndarray, iters: int = 2) -> np.ndarray:
    """Configurations near ``Q_ref`` putting the tool point on ``target`` with the tool
    orientation of ``Q_ref`` held (`tool_move_steps` of ``Q_ref``, Newton steps with the
    Jacobian kept: the moves are millimetres)."""
    Q = Q_ref.copy()
    for _ in range(iters):
        dx = target - np.asarray(robot.tool_positions(Q), dtype=np.float64)
        Q = np.clip(Q + np.einsum("kjd,kd->kj", steps, dx), lower, upper)
    return Q


def smoothing_spline(Q0: np.ndarray, weight: np.ndarray, stiffness: float) -> np.ndarray:
    """argmin_Q sum_i w_i |q_i - q0_i|^2 + s^4 sum_i |q_(i-1) - 2 q_i + q_(i+1)|^2: one
    pentadiagonal solve (D^T D of the second difference D) shared by all joints."""
    from scipy.linalg import solve_banded

    n = len(Q0)
    mu = float(stiffness) ** 4
    main = np.full(n, 6.0)
    main[[0, -1]], main[[1, -2]] = 1.0, 5.0
    off1 = np.full(n - 1, -4.0)
    off1[[0, -1]] = -2.0
    ab = np.zeros((5, n))
    ab[2] = weight + mu * main
    ab[1, 1:] = ab[3, :-1] = mu * off1
    ab[0, 2:] = ab[4, :-2] = mu
    return np.ascontiguousarray(solve_banded((2, 2), ab, weight[:, None] * Q0))


LANE_STEP = 0.001
"""Sideways spacing (m) of the offsets `_lane` screens against the occupancy grid."""
LANE_MARGIN = 0.0
"""How far (m) beyond the agreeing demos' spread `_lane` looks sideways for safe space:
none, the plan keeps inside the demos' spread (a maze's walls stand 1.5 mm from its
demonstrations, nearer than the grid's buffer)."""
CORNER_CURVATURE = 60.0
"""Curvature (1/m) of the demos' consensus or the walk above which a turn is part of the
task (a maze corner): there the plan keeps near the walk, cutting no corner a wall may
stand at."""
LANE_SLOPE = 2
"""Largest sideways move of the lane per plan step, in `LANE_STEP` units."""
LANE_CONSENSUS_M = 0.002
"""Distance (m) from the consensus that costs as much as one `LANE_STEP` of sideways
move per step in the lane's choice."""
LANE_AXIS_EVERY = 2
"""Every how many axis samples of a capsule the lane screening checks."""


def _lane(grid: OccupancyGrid, robot: Robot, Q_ref: np.ndarray, C: np.ndarray, frames: np.ndarray,
          lo: np.ndarray, hi: np.ndarray, walk_side: np.ndarray,
          heights: Sequence[np.ndarray] = (),
          margin: np.ndarray | float = LANE_MARGIN) -> tuple[np.ndarray, np.ndarray,
                                                             np.ndarray]:
    """The sideways corridor of `smooth`: per pose, a range ``[lo, hi]`` (m) of sideways
    offsets from the consensus in which the final link and tool, moved there with the
    orientation of ``Q_ref``, lie in the occupancy grid, and the offset chosen in it.

    The grid marks only what the demonstrations swept (plus one voxel), so between
    demos lying apart it has gaps. Offsets `LANE_STEP` apart, from ``lo`` to ``hi`` (the
    demos' spread) widened by ``margin`` (per pose), are screened at each of ``heights`` (m, up
    from ``C``; 0 if none), capsule axes subsampled; a dynamic programme picks, pose by
    pose, among the offsets whose neighbours on either side are safe too, the offset
    nearest the consensus (`LANE_CONSENSUS_M`) that the lane can reach by small
    moves (beyond `LANE_SLOPE` steps per pose ten times as costly), from the walk's start
    to its end; the walk's own offset always counts as safe (its pose passed the full
    check). The corridor is the run of safe offsets around the chosen one; the chosen
    offsets, smoothed where that keeps them a step from unsafe ones, are the anchors.
    """
    n = len(C)
    margin = np.broadcast_to(np.asarray(margin, dtype=np.float64), (n,))
    off = np.arange(np.floor((lo.min() - margin.max()) / LANE_STEP),
                    np.ceil((hi.max() + margin.max()) / LANE_STEP) + 1) * LANE_STEP
    m = len(off)
    P0, P1, _ = robot.collision_capsules(Q_ref, links=grid.links)
    tool_ref = np.asarray(robot.tool_positions(Q_ref), dtype=np.float64)
    axes = []
    for X in grid.axis_samples(P0, P1):
        Xs = X[:, :: LANE_AXIS_EVERY]
        if (X.shape[1] - 1) % LANE_AXIS_EVERY:
            Xs = np.concatenate([Xs, X[:, -1:]], axis=1)
        axes.append(Xs)
    # only the offsets within the demos' spread (and the margin) are screened
    inside = (off[None] >= (lo - margin)[:, None]) & (off[None] <= (hi + margin)[:, None])
    rows, cols = np.nonzero(inside)
    ok = np.ones(len(rows), dtype=bool)
    for h in (list(heights) or [np.zeros(n)]):
        # translation of the capsules for each screened pose and offset
        D = (C - tool_ref + h[:, None] * frames[:, 2])[rows] + off[cols, None] * frames[rows, 1]
        for k_cap, Xs in enumerate(axes):
            pts = Xs[rows] + D[:, None, :]
            ok &= grid.points_safe(pts, float(grid.radius[k_cap])).all(axis=1)
    safe = np.zeros((n, m), dtype=bool)
    safe[rows, cols] = ok
    safe[:, [0, -1]] = False
    # the chosen offsets keep a step from anything unsafe; the corridor need not
    firm = safe.copy()
    firm[:, 1:-1] &= safe[:, :-2] & safe[:, 2:]
    walk_idx = np.clip(np.rint((walk_side - off[0]) / LANE_STEP).astype(np.int64), 0, m - 1)
    firm[np.arange(n), walk_idx] = True
    safe[np.arange(n), walk_idx] = True
    cost = np.where(firm, (off[None] / LANE_CONSENSUS_M) ** 2, np.inf)
    # moving d steps sideways costs d^2, beyond LANE_SLOPE ten times as much
    d = np.arange(m)[:, None] - np.arange(m)[None]
    move = (d * d).astype(np.float64)
    move[np.abs(d) > LANE_SLOPE] *= 10.0
    acc = np.full(m, np.inf)
    acc[walk_idx[0]] = 0.0
    back = np.zeros((n, m), dtype=np.int64)
    for k in range(1, n):
        tot = acc[None, :] + move  # rows: to, columns: from
        arg = np.argmin(tot, axis=1)
        acc = tot[np.arange(m), arg] + cost[k]
        back[k] = arg
    j = int(walk_idx[-1]) if np.isfinite(acc[walk_idx[-1]]) else int(np.argmin(acc))
    path = np.empty(n, dtype=np.int64)
    for k in range(n - 1, -1, -1):
        path[k] = j
        j = back[k, j]
    # the run of safe offsets around the chosen one
    col = np.arange(m)[None]
    unsafe = ~safe
    left = np.where(unsafe & (col < path[:, None]), col, -1).max(axis=1) + 1
    right = np.where(unsafe & (col > path[:, None]), col, m).min(axis=1) - 1
    chosen = off[path]
    # the chosen offsets smoothed, kept where they stay a step inside the run
    from scipy.ndimage import uniform_filter1d

    smoothed = uniform_filter1d(chosen, 7, mode="nearest")
    j_s = np.clip(np.rint((smoothed - off[0]) / LANE_STEP).astype(np.int64), 0, m - 1)
    keep = firm[np.arange(n), j_s] & firm[np.arange(n), np.clip(j_s + np.sign(
        smoothed - off[j_s]).astype(np.int64), 0, m - 1)]
    anchor = np.where(keep, smoothed, chosen)
    return np.minimum(off[left], anchor), np.maximum(off[right], anchor), anchor


def _sharp_turns(X: np.ndarray) -> np.ndarray:
    """Per point of a path, whether it lies within three points of a sharp turn
    (`CORNER_CURVATURE`, the path lightly smoothed first: not its jitter)."""
    from scipy.ndimage import gaussian_filter1d, maximum_filter1d

    k = np.zeros(len(X))
    if len(X) >= 3:
        S = gaussian_filter1d(X, 1.0, axis=0, mode="nearest")
        a, b, c = S[:-2], S[1:-1], S[2:]
        area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        den = (np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - b, axis=1)
               * np.linalg.norm(c - a, axis=1))
        k[1:-1] = np.where(den > 0, 2.0 * area2 / np.maximum(den, 1e-300), 0.0)
    return maximum_filter1d((k > CORNER_CURVATURE).astype(np.float64), 7) > 0


def _screen_heights(lo: np.ndarray, hi: np.ndarray, resolution: float) -> list[np.ndarray]:
    """Heights at which `_lane` screens: the box's bottom and top, or its middle alone
    when the box is under half a voxel high everywhere (a brush on a board)."""
    if float(np.max(hi - lo)) <= 0.5 * resolution:
        return [0.5 * (lo + hi)]
    return [lo, hi]


TURN_BACK_DEG = 120.0
"""Turn (deg) over two steps either side of a pose above which `smooth` treats the walk as
turning back on itself there (the bumper's touch points)."""


def turning_back(X: np.ndarray) -> np.ndarray:
    """Per point of a path, whether the path turns back on itself there (by more than
    `TURN_BACK_DEG` over two steps either side, coming back within 1.5 steps)."""
    out = np.zeros(len(X), dtype=bool)
    if len(X) < 5:
        return out
    a = X[2:-2] - X[:-4]
    b = X[4:] - X[2:-2]
    cos = np.einsum("ij,ij->i", a, b) / np.maximum(
        np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-18)
    # and comes back along itself (a U-turn into a parallel corridor does not)
    step = float(np.median(np.linalg.norm(np.diff(X, axis=0), axis=1)))
    close = np.linalg.norm(X[4:] - X[:-4], axis=1) < 1.5 * step
    out[2:-2] = (cos < np.cos(np.radians(TURN_BACK_DEG))) & close
    return out


RETRACE_MATCH = 0.003
"""Distance (m) within which the way out of a turn-back still runs along the way in."""


def _retrace_turn_backs(robot: Robot, grid: OccupancyGrid, Q: np.ndarray, walk_tool: np.ndarray,
                        unsafe_before: np.ndarray) -> np.ndarray:
    """Where the demonstrations turn back on themselves (`turning_back` of the walk: a
    touch point) the plan goes back out exactly the way it came in, as the task does:
    the poses after the turn repeat those before it, in reverse, as far as the two ways
    run within `RETRACE_MATCH` of each other and every segment of the way out passes the
    grid check."""
    turn = turning_back(walk_tool)
    if not turn.any():
        return Q
    tool = np.asarray(robot.tool_positions(Q), dtype=np.float64)
    out = Q.copy()
    n = len(Q)
    for run in np.split(np.flatnonzero(turn), np.flatnonzero(np.diff(np.flatnonzero(turn)) > 1)
                        + 1):
        # the apex: the pose farthest along the way in
        start = max(int(run[0]) - 4, 0)
        lo_, hi_ = max(int(run[0]) - 2, 1), min(int(run[-1]) + 3, n - 2)
        a = lo_ + int(np.argmax(np.linalg.norm(tool[lo_:hi_] - tool[start], axis=1)))
        # each pose of the way out, matched to the nearest earlier pose of the way in
        src: list[int] = []
        j = a
        for k in range(a + 1, n - 1):
            cand = np.arange(max(j - 3, 0), j)
            if cand.size == 0:
                break
            d = np.linalg.norm(tool[cand] - tool[k], axis=1)
            i = int(np.argmin(d))
            if d[i] > RETRACE_MATCH:
                break
            j = int(cand[i])
            src.append(j)
        while src:
            trial = out.copy()
            trial[a + 1 : a + 1 + len(src)] = out[src]
            e = min(a + len(src), n - 2)
            # every segment from the apex to the one rejoining the plan: a way-out
            # segment may join two way-in poses that were not consecutive
            if grid is None or bool(np.all(
                    grid.segment_safe(robot, trial[a : e + 1], trial[a + 1 : e + 2])
                    | unsafe_before[a : e + 1])):
                out = trial
                break
            src.pop()
    return out


def _without_returns(plan: Plan, robot: Robot, grid: OccupancyGrid | None, gap: int,
                     returns: Callable[[np.ndarray, cKDTree, float, int, int], bool]) -> Plan:
    """The walk without the stretches from a pose ``k`` to the last later one ``j`` (more
    than ``gap`` poses on) within half a step of it for which ``returns(tool, tree, step,
    k, j)`` holds (the walk's tool points, their k-d tree, the median step) and the
    straight segment that replaces the stretch passes the grid check; the scan goes on
    from ``j``."""
    tool = np.asarray(robot.tool_positions(plan.configurations), dtype=np.float64)
    n = len(tool)
    step = float(np.median(np.linalg.norm(np.diff(tool, axis=0), axis=1))) if n > 1 else 0.0
    if step <= 0.0:
        return plan
    tree = cKDTree(tool)
    keep = np.ones(n, dtype=bool)
    k = 0
    while k < n - 1 - gap:
        cut = None
        for j in sorted((j for j in tree.query_ball_point(tool[k], 0.5 * step) if j > k + gap),
                        reverse=True):
            if returns(tool, tree, step, k, j) and (grid is None or bool(grid.segment_safe(
                    robot, plan.configurations[k : k + 1], plan.configurations[j : j + 1])[0])):
                cut = j
                break
        if cut is None:
            k += 1
            continue
        keep[k + 1 : cut] = False
        k = cut
    return plan if keep.all() else plan.subset(np.flatnonzero(keep))


def _without_retraces(plan: Plan, robot: Robot, grid: OccupancyGrid) -> Plan:
    """The walk without the stretches where it went out and came back over itself (it
    followed a demo's backtrack where no other demo was near): from a pose to a later one
    within half a step of it, when most poses between lie within `RETRACE_RADIUS` steps
    of another pose between that is not their neighbour (the way out and the way back
    pass each other; a loop of the task does not), the walk then sets off the same way
    again (forward, back and forward: the way out of a touch point leads elsewhere), and
    the straight segment that replaces the stretch passes the grid check."""

    def retraced(tool: np.ndarray, tree: cKDTree, step: float, k: int, j: int) -> bool:
        mid = np.arange(k + 1, j)
        pairs = tree.query_ball_point(tool[mid], RETRACE_RADIUS * step)
        folded = np.mean([any(abs(q - i) > 2 and k < q < j for q in pr)
                          for i, pr in zip(mid.tolist(), pairs, strict=True)])
        # and then goes the same way out again (a touch point's way out leads elsewhere)
        again = j + 2 < len(tool) and all(float(np.linalg.norm(tool[j + m] - tool[k + m]))
                                          <= RETRACE_RADIUS * step for m in (1, 2))
        return bool(folded >= 0.8 and again)

    return _without_returns(plan, robot, grid, 3, retraced)


DITHER_RADIUS = 2.0
"""Steps (tool path, median walk steps) within which the walk's poses between two
visits of one place make a knot `_without_dithers` takes out."""


def _without_dithers(plan: Plan, robot: Robot, grid: OccupancyGrid | None) -> Plan:
    """The walk without the knots where it went to and fro on the spot: at a corner where
    the walk lags its neighbours, the segment check (sec. 6.3) turns its steps back to a
    demonstrated pose behind it until the neighbours are marched on (sec. 6.2). From a
    pose to the last later one within half a step of it, when every pose between lies
    within `DITHER_RADIUS` steps of it, the walk turns back at least twice between them
    (a touch point turns back once) and the straight segment that replaces the knot
    passes the grid check."""

    def knot(tool: np.ndarray, tree: cKDTree, step: float, k: int, j: int) -> bool:
        d = np.diff(tool[k : j + 2], axis=0)
        turns_back = int(np.count_nonzero(np.einsum("ij,ij->i", d[:-1], d[1:]) < 0.0))
        return turns_back >= 2 and float(np.max(np.linalg.norm(
            tool[k + 1 : j] - tool[k], axis=1))) <= DITHER_RADIUS * step

    return _without_returns(plan, robot, grid, 1, knot)


def _without_stalls(plan: Plan, robot: Robot, grid: OccupancyGrid | None) -> Plan:
    """The walk without the poses where it stood still (steps of `STALL_STEPS`, sec. 6.2
    marching): a pose is kept when its tool point has moved a quarter of the median step
    since the last kept one (the ends are kept), and where the joint-space segment that
    would replace a still stretch fails the grid check (the arm moved while its tool
    point stood) the stretch is kept."""
    tool = np.asarray(robot.tool_positions(plan.configurations), dtype=np.float64)
    step = float(np.median(np.linalg.norm(np.diff(tool, axis=0), axis=1)))
    keep = np.zeros(len(tool), dtype=bool)
    keep[0] = keep[-1] = True
    last = tool[0]
    for k in range(1, len(tool) - 1):
        if float(np.linalg.norm(tool[k] - last)) >= 0.25 * step:
            keep[k] = True
            last = tool[k]
    if keep.all():
        return plan
    kept = np.flatnonzero(keep)
    if grid is not None:
        Q = np.asarray(plan.configurations, dtype=np.float64)
        joins = np.flatnonzero(np.diff(kept) > 1)
        bad = joins[~grid.segment_safe(robot, Q[kept[joins]], Q[kept[joins + 1]])]
        for i in bad.tolist():
            keep[kept[i] : kept[i + 1]] = True
        kept = np.flatnonzero(keep)
    return plan if keep.all() else plan.subset(kept)


def follow_consensus(
    plan: Plan,
    robot: Robot,
    grid: OccupancyGrid,
    *,
    stiffness: float = CONSENSUS_STIFFNESS,
    tolerance: float = CONSENSUS_TOLERANCE,
    rounds: int = CONSENSUS_ROUNDS,
) -> Plan:
    """Draw a finished walk onto the local consensus of the demonstrations, smoothly,
    without leaving the safe space or the demonstrations' spread.

    Alg 6.1 places each pose from its few neighbours, so the walk keeps the wobble of
    the demos it follows and kinks where a neighbour joins or leaves (sec. 6.2). Here the
    tool path is the smoothest path (`smooth_in_box`, ``stiffness`` steps) that stays,
    at every pose, inside the box the agreeing demonstrations span around their
    consensus (`Plan.consensus`, `Plan.spread`, `local_consensus`; never narrower than
    where the walk itself lies, ``tolerance`` along the path), narrowed sideways to the
    corridor of the occupancy grid nearest the consensus (`_lane`). The configurations
    follow it from the smoothed walk (`POSTURE_STIFFNESS`), the tool orientation held
    (`lift_to_tool_path`). Where a pose fails the occupancy-grid check (sec. 6.3: the pose, and the
    segment to the next pose), the boxes around it shrink toward the walk (which passed
    those checks) and the path is solved again; after ``rounds`` the walk is kept. A pose
    or segment unsafe in the walk already (an arm started just outside the swept space)
    is not held against the plan. This is the "other cost functions" extension of
    sec. 6.3, applied after the walk so that it is symmetric in time; timing is
    recomputed from the demonstrated speeds. A plan without a consensus (a partial plan)
    is returned unchanged.
    """
    if (len(plan) < 5 or stiffness <= 0 or plan.consensus is None
            or len(plan.consensus) != len(plan)):
        return plan
    plan = _without_dithers(_without_retraces(_without_stalls(plan, robot, grid), robot, grid),
                            robot, grid)
    Q0 = np.asarray(plan.configurations, dtype=np.float64)
    n = len(Q0)
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    tool0 = np.asarray(robot.tool_positions(Q0), dtype=np.float64)
    C = np.asarray(plan.consensus, dtype=np.float64)
    frames = _local_frames(tool0)
    box = (np.zeros((n, 3, 2)) if plan.spread is None
           else np.asarray(plan.spread, dtype=np.float64))
    walk_rel = np.einsum("kab,kb->ka", frames, tool0 - C)
    # the box of the demos' spread, over a few poses either side (the spread of a handful
    # of demos is jagged pose to pose), always holding the walk
    from scipy.ndimage import maximum_filter1d, minimum_filter1d

    lo = minimum_filter1d(np.minimum(box[..., 0], walk_rel), 5, axis=0)
    hi = maximum_filter1d(np.maximum(box[..., 1], walk_rel), 5, axis=0)
    # and sideways ``tolerance`` wider (no wider: in a maze the walls stand 1.5 mm from
    # the demonstrations)
    lo[:, 1] -= tolerance
    hi[:, 1] += tolerance
    # along the path a pose may slide a fifth of a step, so the path can even its spacing
    along = 0.2 * float(np.median(np.linalg.norm(np.diff(tool0, axis=0), axis=1)))
    lo[:, 0] = walk_rel[:, 0] - along
    hi[:, 0] = walk_rel[:, 0] + along
    # at the task's sharp turns (a maze corner) the plan keeps near the walk: the demos'
    # cross-sections are ill-defined there, and cutting the corner is what a wall forbids
    corner = _sharp_turns(C) | _sharp_turns(tool0)
    lo[corner] = walk_rel[corner] - tolerance
    hi[corner] = walk_rel[corner] + tolerance
    lo[corner, 0] = hi[corner, 0] = walk_rel[corner, 0]
    Q_ref = np.clip(smoothing_spline(Q0, np.r_[1e12, np.ones(n - 2), 1e12], POSTURE_STIFFNESS),
                    lower, upper)
    steps = tool_move_steps(robot, Q_ref)
    # the safe anchor of each pose: the walk's place along the path and height, the
    # lane's chosen offset sideways (the walk's own where there is no grid)
    anchor = walk_rel.copy()
    if grid is not None:
        # screened where the path will lie along itself: at the walk's place
        base = C + frames[:, 0] * walk_rel[:, :1]
        lo[:, 1], hi[:, 1], anchor[:, 1] = _lane(grid, robot, Q_ref, base, frames, lo[:, 1],
                                                 hi[:, 1], walk_rel[:, 1],
                                                 _screen_heights(lo[:, 2], hi[:, 2],
                                                                 grid.resolution))
    pose_unsafe_before = (np.zeros(n, dtype=bool) if grid is None
                          else ~grid.poses_safe(robot, Q0))
    unsafe_before = (np.zeros(n - 1, dtype=bool) if grid is None
                     else ~grid.segment_safe(robot, Q0[:-1], Q0[1:]))
    # where a pose fails, its box (and its neighbours') is pulled in from the side the
    # pose lies on, toward the anchor; a pose failing at its anchor takes the walk's pose
    # (which passed the grid checks)
    walk = np.zeros(n, dtype=bool)
    walk[[0, -1]] = True
    # where the walk turns back on itself (a touch point) it keeps its own poses: the
    # cross-section of the demos is undefined there, and the turn is the task
    walk |= np.convolve(turning_back(tool0), np.ones(3), mode="same") > 0
    lo = np.minimum(lo, anchor)
    hi = np.maximum(hi, anchor)
    Q = None
    for round_ in range(int(rounds)):
        centre = np.where(walk[:, None], walk_rel, anchor)
        lo_k = np.where(walk[:, None], 0.0, lo - centre)
        hi_k = np.where(walk[:, None], 0.0, hi - centre)
        X = smooth_in_box(C + np.einsum("kab,ka->kb", frames, centre), frames, lo_k, hi_k,
                          stiffness)
        cand = lift_to_tool_path(robot, Q_ref, steps, X, lower, upper)
        cand[walk] = Q0[walk]
        if grid is None:
            Q = cand
            break
        bad = ~grid.poses_safe(robot, cand) & ~pose_unsafe_before
        seg = ~grid.segment_safe(robot, cand[:-1], cand[1:]) & ~unsafe_before
        bad[:-1] |= seg
        bad[1:] |= seg
        if not bad.any():
            Q = cand
            break
        at_anchor = np.all(hi[:, 1:] - lo[:, 1:] <= 1e-9, axis=1)
        walk |= bad & at_anchor
        # pull the box edge the pose lies against in by a step (half that next to it)
        near = np.convolve(bad, np.ones(2 * SHRINK_WINDOW + 1), mode="same") > 0
        step = np.where(bad, SHRINK_STEP, np.where(near, 0.5 * SHRINK_STEP, 0.0))
        if round_ >= SHRINK_PATIENCE:  # then straight to the anchor, and on to the walk
            step = np.where(np.convolve(bad, np.ones(3), mode="same") > 0, np.inf, step)
        rel = np.einsum("kab,kb->ka", frames, X - C)
        at_once = np.isinf(step)
        for c_ in (1, 2):
            low_side = (rel[:, c_] - lo[:, c_] < hi[:, c_] - rel[:, c_]) | at_once
            high_side = ~low_side | at_once
            lo[:, c_] = np.where(low_side, np.minimum(lo[:, c_] + step, anchor[:, c_]),
                                 lo[:, c_])
            hi[:, c_] = np.where(high_side, np.maximum(hi[:, c_] - step, anchor[:, c_]),
                                 hi[:, c_])
    if Q is None:
        return plan
    Q = _retrace_turn_backs(robot, grid, Q, tool0, unsafe_before)
    return plan.retimed(robot, Q)
