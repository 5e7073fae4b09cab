"""Bifurcation detection in the neighbor graph (thesis ch. 7.1, Alg 7.1-7.3).

A bifurcation is a place where demonstrations that were linked in the neighbor
graph split into groups whose inter-trajectory links are dense within each group
and (nearly) absent between them. Detection follows Alg 7.2: find points where
the number of linked demonstrations drops (vectorised first loop), build a
*metagraph* (one vertex per demonstration, link counts over the next ``delta2``
points) around each such point, partition it with the normalized cut (Alg 7.1),
and coalesce the points that give the same partition into *cut neighborhoods*
(Alg 7.3).

Robustness beyond the thesis (SPEC 4):

* the score of Alg 7.1 is corrected so that "no split" scores 1 and a split only
  wins when its normalized cut is below 1/2; a split must also beat "no split"
  by ``min_gain``, so uniformly linked but noisy demonstrations raise nothing;
* a side made of one demonstration has no links within itself, so it never wins
  the cut: a demo that loses its links briefly (jitter, a detour, a backtrack)
  is not a strategy. A *singleton strategy* (the one the thesis missed in its
  fig. 7.7) is reported only when the disconnection is persistent and two-sided:
  for ``singleton_window`` points neither the lone demo links to the others nor
  the others link back to it (a detour or backtrack keeps the others linked to
  the demo's return, so it does not qualify), and it runs far from them (a demo
  merely a little off the bundle is not a strategy);
* nearby neighborhoods with the same partition are merged; of two nearby ones
  that both split their shared demos (the same split with another demo attached,
  or crossing readings), only the better supported one is kept;
* the demos do not all lose their links at the same point: one a little off the
  bundle leaves it a few points early (and is then linked to nothing at the
  point where the others drop). A demo whose links to an accepted point's demo
  ended up to ``delta2 // 2`` points before it joins its partition when the cut
  with it keeps the other demos' sides. A demo that did not follow the others into the cut (linked
  over less than half of the ``delta2`` points before it: a section of another
  strategy arriving there) takes no part in it;
* a demo that came into a split with both sides and leaves on its own (a person's
  detour or drift where the strategies part) has no links after it to be cut by: it
  joins the side its next points lie nearer to (`_with_strays`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.sparse as sp
from scipy.spatial import cKDTree

from pbd_core.neighbor_graph import NeighborGraph

EXACT_MAX = 20
"""Largest vertex count for which ``normalized_cut`` enumerates every partition."""
STRAY_WINDOW = 2
"""Look-ahead (in ``delta2`` windows) over which `_with_strays` compares a demo that came
into a split with both sides but was linked to neither after it with each side's demos."""
STRAY_VOTE = 0.8
"""Share of a stray demo's look-ahead points that must lie nearer one side's demos than
the other's for `_with_strays` to put it on that side."""

_CHUNK_ELEMENTS = 1 << 22


# --------------------------------------------------------------------------- Alg 7.1
def _volumes(adj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    W = np.array(adj, dtype=float)
    diag = np.diag(W).copy()
    np.fill_diagonal(W, 0.0)
    W = 0.5 * (W + W.T)
    vol = np.maximum(diag, W.sum(axis=1))
    return W, vol


def partition_scores(adj: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Normalized-cut score (Alg 7.1, corrected) of each row of ``labels`` (K, n) bool.

    For a side ``S`` with volume ``vol(S)`` (sum of the diagonal) and the links
    ``cut`` crossing to the other side, the side scores
    ``(assoc(S) - cut) / vol(S) = 1 - 2 cut / vol(S)``; an empty side, or one
    with no links at all, scores 0. "No split" scores 1; a split scores
    ``2 - 2 Ncut`` (Shi & Malik's Ncut), so it wins when ``Ncut < 1/2``.
    """
    W, vol = _volumes(adj)
    X = np.atleast_2d(np.asarray(labels, dtype=float))
    return _scores(W, vol, X)


def _scores(W: np.ndarray, vol: np.ndarray, X: np.ndarray) -> np.ndarray:
    cut = np.einsum("kj,kj->k", X @ W, 1.0 - X)
    vol_b = X @ vol
    vol_a = vol.sum() - vol_b
    with np.errstate(divide="ignore", invalid="ignore"):
        side_a = np.where(vol_a > 0, 1.0 - 2.0 * cut / vol_a, 0.0)
        side_b = np.where(vol_b > 0, 1.0 - 2.0 * cut / vol_b, 0.0)
    return side_a + side_b


def _bit_rows(start: int, stop: int, n: int) -> np.ndarray:
    idx = np.arange(start, stop, dtype=np.int64)
    X = np.zeros((stop - start, n))
    if n > 1:
        X[:, 1:] = (idx[:, None] >> np.arange(n - 1, dtype=np.int64)) & 1
    return X


def normalized_cut(adj: np.ndarray, *, exact_max: int = EXACT_MAX) -> tuple[np.ndarray, float]:
    """Best two-way partition of a metagraph (thesis Alg 7.1, SPEC 4 corrections).

    ``adj`` is a symmetric (n, n) matrix: off-diagonal entries count the links
    between two vertices (demonstrations), the diagonal holds each vertex's
    degree (volume; values above the off-diagonal row sum count as links within
    the vertex). Returns ``(labels, score)``: ``labels[i]`` is True for the
    vertices of the second side (vertex 0 is always on the first side) and
    ``score`` is ``partition_scores`` of that partition. All-False labels mean
    "no split" (score 1, or 0 for a graph without links).

    Up to ``exact_max`` vertices, all 2**(n-1) partitions are scored exactly,
    vectorised over a bit matrix in chunks (ties go to the first partition in
    binary order, so "no split" wins ties). Beyond that the spectral relaxation
    of normalized cuts is used (Shi & Malik 2000): the second-smallest
    generalized eigenvector of ``(D - W) y = lambda D y`` is thresholded at
    every gap between its sorted values and the best-scoring split (or "no
    split") is returned; this is approximate.
    """
    A = np.asarray(adj, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"adjacency must be square, got shape {A.shape}")
    n = A.shape[0]
    if n == 0:
        return np.zeros(0, dtype=bool), 0.0
    W, vol = _volumes(A)
    if n <= exact_max:
        total = 1 << (n - 1)
        chunk = max(1, _CHUNK_ELEMENTS // max(n, 1))
        best_score, best_row = -np.inf, np.zeros(n)
        for start in range(0, total, chunk):
            X = _bit_rows(start, min(total, start + chunk), n)
            s = _scores(W, vol, X)
            k = int(np.argmax(s))
            if s[k] > best_score:
                best_score, best_row = float(s[k]), X[k]
        return best_row.astype(bool), best_score
    return _spectral_cut(W, vol)


def _spectral_cut(W: np.ndarray, vol: np.ndarray) -> tuple[np.ndarray, float]:
    n = len(vol)
    active = np.flatnonzero(vol > 0)
    candidates = [np.zeros(n)]
    if len(active) >= 2:
        Wa = W[np.ix_(active, active)]
        Da = np.diag(vol[active])
        _, vecs = scipy.linalg.eigh(Da - Wa, Da)
        for col in range(1, min(3, len(active))):
            y = vecs[:, col]
            order = np.argsort(y, kind="stable")
            for cut_at in range(1, len(active)):
                x = np.zeros(n)
                x[active[order[cut_at:]]] = 1.0
                candidates.append(x)
    X = np.array(candidates)
    X[X[:, 0] == 1.0] = 1.0 - X[X[:, 0] == 1.0]
    s = _scores(W, vol, X)
    k = int(np.argmax(s))
    return X[k].astype(bool), float(s[k])


# --------------------------------------------------------------------------- types
@dataclass(frozen=True)
class CutNeighborhood:
    """Points just before a bifurcation (Alg 7.2/7.3).

    ``points`` are global point indices, ``score`` the summed drop in linked
    demonstrations (the thesis' ``missing``), ``adj_matrix`` the (T, T)
    metagraph: inter-trajectory link counts between demonstrations over the
    next ``delta2`` points, symmetric, with each vertex's degree on the diagonal.
    """

    points: np.ndarray
    score: float
    adj_matrix: np.ndarray


@dataclass(frozen=True)
class Bifurcation:
    """Demonstrations splitting into two strategies at a cut neighborhood.

    ``partition_a``/``partition_b`` are sorted demo indices (``a`` holds the
    lowest index); ``score`` is the normalized-cut score of the split (at most
    2); ``split_index`` maps each involved demo to the index along it where the
    split is (its last neighborhood point). ``kind`` is ``"cut"`` or
    ``"singleton"`` (a lone, persistently disconnected demonstration).
    """

    neighborhood: CutNeighborhood
    partition_a: tuple[int, ...]
    partition_b: tuple[int, ...]
    score: float
    split_index: dict[int, int] = field(default_factory=dict)
    kind: str = "cut"

    @property
    def demos(self) -> tuple[int, ...]:
        return tuple(sorted(self.partition_a + self.partition_b))

    def to_dict(self) -> dict[str, Any]:
        return {
            "partition_a": list(self.partition_a),
            "partition_b": list(self.partition_b),
            "score": float(self.score),
            "split_index": {str(k): int(v) for k, v in self.split_index.items()},
            "kind": self.kind,
            "points": len(self.neighborhood.points),
        }


# --------------------------------------------------------------------------- helpers
@dataclass
class _Layout:
    offsets: np.ndarray
    demo: np.ndarray
    index: np.ndarray
    end: np.ndarray  # last global index of each point's demo
    links: np.ndarray  # (L, 2) undirected inter-trajectory links

    @property
    def P(self) -> int:  # noqa: N802
        return int(self.offsets[-1])

    @property
    def T(self) -> int:  # noqa: N802
        return len(self.offsets) - 1


def _layout(graph: NeighborGraph) -> _Layout:
    offsets = np.asarray(graph.offsets, dtype=np.int64)
    lengths = np.diff(offsets)
    T = len(lengths)
    demo = np.repeat(np.arange(T), lengths)
    index = np.arange(offsets[-1]) - offsets[demo]
    end = offsets[demo + 1] - 1
    links = np.asarray(graph.inter_links, dtype=np.int64).reshape(-1, 2)
    if len(links):
        links = links[demo[links[:, 0]] != demo[links[:, 1]]]
    return _Layout(offsets, demo, index, end, links)


def _link_counts(lay: _Layout) -> np.ndarray:
    """(P, T): inter-trajectory links of each point to each demonstration."""
    P, T = lay.P, lay.T
    u, v = lay.links[:, 0], lay.links[:, 1]
    flat = np.concatenate([u * T + lay.demo[v], v * T + lay.demo[u]])
    return np.bincount(flat, minlength=P * T).reshape(P, T).astype(float)


def num_neighbor_demos(graph: NeighborGraph) -> np.ndarray:
    """NumNeighbors of Alg 7.2: distinct other demonstrations linked to each point."""
    lay = _layout(graph)
    return (_link_counts(lay) > 0).sum(axis=1)


def missing_neighbors(graph: NeighborGraph, *, delta1: int = 3) -> np.ndarray:
    """First loop of Alg 7.2, vectorised: the drop in linked demos at each point.

    ``missing[pt] = nn[pt] - min(nn[pt+1..pt+delta1])`` where ``nn[pt]`` exceeds
    every ``nn`` of the next ``delta1`` points along pt's own demonstration and
    is at least ``nn[pt-1]``; 0 elsewhere (and at a demo's last point).
    """
    lay = _layout(graph)
    nn = (_link_counts(lay) > 0).sum(axis=1)
    return _missing(nn, lay, delta1)


def _missing(nn: np.ndarray, lay: _Layout, delta1: int) -> np.ndarray:
    P = lay.P
    pts = np.arange(P)
    greater = np.ones(P, dtype=bool)
    low = np.full(P, np.iinfo(np.int64).max)
    for k in range(1, delta1 + 1):
        q = pts + k
        valid = q <= lay.end
        nq = nn[np.minimum(q, P - 1)] if P else nn
        greater &= ~valid | (nn > nq)
        low = np.where(valid, np.minimum(low, nq), low)
    has_next = pts + 1 <= lay.end
    prev = np.where(lay.index > 0, nn[np.maximum(pts - 1, 0)], -1)
    ok = greater & has_next & (nn >= prev)
    return np.where(ok, nn - np.where(has_next, low, 0), 0).astype(int)


def _undirected(lay: _Layout) -> sp.csr_matrix:
    P = lay.P
    same = np.flatnonzero(np.arange(max(P - 1, 0)) < lay.end[: max(P - 1, 0)])
    rows = np.concatenate([same, same + 1, lay.links[:, 0], lay.links[:, 1], np.arange(P)])
    cols = np.concatenate([same + 1, same, lay.links[:, 1], lay.links[:, 0], np.arange(P)])
    return sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(P, P))


def _with_degrees(M: np.ndarray, inv: np.ndarray) -> np.ndarray:
    """``M`` restricted to demos ``inv``, with each vertex's degree on the diagonal."""
    adj = M[np.ix_(inv, inv)].copy()
    adj[np.diag_indices(len(inv))] = M[inv].sum(axis=1)
    return adj


def _windowed_metagraphs(
    lay: _Layout, lo: np.ndarray, win_hi: np.ndarray, has: np.ndarray, *, slack: int
) -> np.ndarray:
    """(C, T, T) metagraphs (Alg 7.2 lines 19-26) over per-demo look-ahead windows.

    A link counts for a candidate when it leaves the window ``lo..win_hi`` of its
    demo and lands within ``slack`` points of the window of the other demo. A link
    to a demo without a window, or to a far part of it (a later section passing
    the same place: the non-Markovian loop, or a branch that joins another
    strategy after the split), says nothing about the split and is ignored.
    """
    P, T = lay.P, lay.T
    C = lo.shape[0]
    out = np.zeros(C * T * T)
    has = has & (win_hi >= lo)
    if C == 0 or not has.any() or len(lay.links) == 0:
        return out.reshape(C, T, T)
    src = np.r_[lay.links[:, 0], lay.links[:, 1]]
    dst = np.r_[lay.links[:, 1], lay.links[:, 0]]
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    starts = lay.offsets[:-1][None, :]
    ends = lay.offsets[1:][None, :] - 1
    t_lo = np.where(has, np.maximum(lo - slack, starts), P)
    t_hi = np.where(has, np.minimum(win_hi + slack, ends), -1)
    cand, dem = np.nonzero(has)
    first = np.searchsorted(src, lo[cand, dem], side="left")
    last = np.searchsorted(src, win_hi[cand, dem], side="right")
    n = last - first
    rows = np.repeat(np.arange(len(cand)), n)
    k = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + np.repeat(first, n)
    c, q = cand[rows], dst[k]
    dq = lay.demo[q]
    ok = (q >= t_lo[c, dq]) & (q <= t_hi[c, dq])
    flat = (c[ok] * T + dem[rows][ok]) * T + dq[ok]
    out += np.bincount(flat, minlength=C * T * T)
    M = out.reshape(C, T, T)
    M[:, np.arange(T), np.arange(T)] = 0.0
    return M + M.transpose(0, 2, 1)


def _lambda2(M: np.ndarray) -> np.ndarray:
    """Second-smallest eigenvalue of the normalized Laplacian of each (T, T) metagraph.

    A lower bound on the normalized cut of every split (Shi & Malik's relaxation),
    used to skip metagraphs where no split can win.
    """
    vol = M.sum(axis=2)
    inv = np.where(vol > 0, 1.0 / np.sqrt(np.where(vol > 0, vol, 1.0)), 0.0)
    N = inv[:, :, None] * M * inv[:, None, :]
    L = np.eye(M.shape[1])[None] - N
    ev = np.linalg.eigvalsh(L)
    return ev[:, 1] if M.shape[1] > 1 else np.ones(len(M))


# --------------------------------------------------------------------------- Alg 7.2
def detect_bifurcations(
    graph: NeighborGraph,
    *,
    delta1: int = 3,
    delta2: int = 10,
    min_gain: float = 0.25,
    singleton_window: int | None = None,
    gap_scale: float = 1.5,
    far_scale: float = 4.0,
    exact_max: int = EXACT_MAX,
) -> list[Bifurcation]:
    """Find where demonstrations split into strategies (thesis Alg 7.2 + 7.3).

    ``graph`` is a ``NeighborGraph`` (``offsets`` and ``inter_links`` are read,
    ``points`` for singleton strategies). For each point where the number of
    linked demonstrations drops (first loop of Alg 7.2), the demos linked to it
    form the metagraph's vertices; a link counts when both its ends lie in the
    look-ahead windows of their demos (``delta2`` points from where the drop is
    complete, ``delta1`` ahead). The normalized cut of that metagraph must score
    above ``1 + min_gain`` (Ncut below ``(1 - min_gain) / 2``), hold over twice
    the window (a transient loss of links is not a strategy) and separate demos
    that were linked across the cut over the ``delta2`` points before it (two
    strategies crossing are not a split); demos linked over less than half of
    those points are left out of it, and demos whose links to the point's demo
    ended up to ``delta2 // 2`` points before it are added when the cut with
    them keeps the other demos' sides. Accepted points near each other
    (hop distance below ``delta1`` or overlapping windows) whose partitions
    agree on their shared demos are coalesced into one cut neighborhood whose
    partition is their union (Alg 7.3).

    A lone demonstration is a strategy only when it had followed a group of
    demos, it and that group then stay unlinked for ``singleton_window`` points
    (default ``2 * delta2``) and its median distance to them there exceeds
    ``gap_scale`` times the 95th percentile of inter-link lengths if it goes on
    with another strategy (thesis fig. 7.7), ``far_scale`` times if it comes back
    to the group it left (else it is that group's strategy, done a little
    differently). Returns the bifurcations ordered by mean position
    along the task.
    """
    lay = _layout(graph)
    P, T = lay.P, lay.T
    if P == 0 or T < 2 or len(lay.links) == 0:
        return []
    s_win = 2 * delta2 if singleton_window is None else int(singleton_window)
    R = _link_counts(lay)
    nn = (R > 0).sum(axis=1)
    missing = _missing(nn, lay, delta1)
    cands = np.flatnonzero(missing > 0)
    if len(cands) == 0:
        return []
    CS = np.vstack([np.zeros((1, T)), np.cumsum(R, axis=0)])

    # pts = {c} U inter-linked points of c (Alg 7.2 line 14), per-demo index span
    A = sp.csr_matrix(
        (np.ones(2 * len(lay.links)), (np.r_[lay.links[:, 0], lay.links[:, 1]],
                                       np.r_[lay.links[:, 1], lay.links[:, 0]])),
        shape=(P, P),
    )
    sub = A[cands]
    pair_c = np.r_[np.arange(len(cands)), np.repeat(np.arange(len(cands)), np.diff(sub.indptr))]
    pair_q = np.r_[cands, sub.indices]
    C = len(cands)
    lo = np.full((C, T), P, dtype=np.int64)
    hi = np.full((C, T), -1, dtype=np.int64)
    np.minimum.at(lo, (pair_c, lay.demo[pair_q]), pair_q)
    np.maximum.at(hi, (pair_c, lay.demo[pair_q]), pair_q)
    has = hi >= 0
    threshold = 1.0 + min_gain
    win_lo, win_hi, M, cuts = _cut_trials(
        lay, A, lo, hi, has, delta1=delta1, delta2=delta2, threshold=threshold,
        exact_max=exact_max,
    )
    # a ragged drop: a demo of the group that left c's neighbors a few points before c
    # (it ran a little off them into the split) is at this place too; it joins the
    # partition of an accepted point when the cut with it agrees on the other demos
    late = _late_partners(A, lay, cands, has, delta2 // 2)
    ext = np.array([ci for ci in cuts if (late[ci] >= 0).any()], dtype=np.int64)
    win_lo_c, win_hi_c, has_c, M_c = win_lo, win_hi, has, M
    if len(ext):
        has_e = has[ext] | (late[ext] >= 0)
        lo_e = np.where(has[ext], lo[ext], late[ext])
        hi_e = np.where(has[ext], hi[ext], late[ext])
        wl_e, wh_e, M_e, cuts_e = _cut_trials(
            lay, A, lo_e, hi_e, has_e, delta1=delta1, delta2=delta2, threshold=threshold,
            exact_max=exact_max,
        )
        win_lo_c, win_hi_c, has_c, M_c = win_lo.copy(), win_hi.copy(), has.copy(), M.copy()
        for j, ci in enumerate(ext):
            if j in cuts_e and _extends(cuts[ci], cuts_e[j]):
                cuts[ci] = cuts_e[j]
                win_lo_c[ci], win_hi_c[ci], has_c[ci], M_c[ci] = wl_e[j], wh_e[j], has_e[j], M_e[j]
    accepted: list[tuple[int, tuple[int, ...], tuple[int, ...], float, str]] = [
        (ci, a, b, sc, "cut") for ci, (a, b, sc) in sorted(cuts.items())
    ]

    # singleton strategies: a demo that drops every link, persistently and both ways,
    # and moves well away from the others (not just a demo a little off the bundle)
    full = missing == nn
    points = getattr(graph, "points", None)
    points = None if points is None else np.asarray(points, dtype=float)
    link_scale = 0.0
    if points is not None and len(points) == P:
        link_scale = float(
            np.percentile(np.linalg.norm(points[lay.links[:, 0]] - points[lay.links[:, 1]],
                                         axis=1), 95)
        )
    else:
        points = None
    for ci in np.flatnonzero(full[cands]):
        c = int(cands[ci])
        d = int(lay.demo[c])
        ahead = nn[c + 1 : min(c + delta1, int(lay.end[c])) + 1]
        z = c + 1 + int(np.argmax(ahead == 0))
        if z + s_win - 1 > lay.end[c]:
            continue
        before = np.arange(max(int(lay.offsets[d]), c - delta2), z)
        row = A[before]
        nbr = row.indices
        if len(nbr) == 0:
            continue
        last = np.full(T, -1, dtype=np.int64)
        np.maximum.at(last, lay.demo[nbr], nbr)
        others = np.flatnonzero(last >= 0)
        # it followed them before (most of the points before the drop were linked; a
        # strategy crossing another one links only briefly)
        if 2 * int((R[before][:, others].sum(axis=1) > 0).sum()) < len(before):
            continue
        # no link back to the demos it left (crossing another strategy is allowed)
        if R[z : z + s_win][:, others].sum() > 0:
            continue
        o_lo = last[others] + 1
        o_hi = o_lo + s_win
        if np.any(o_hi > lay.offsets[1:][others] - 1):
            continue
        back = CS[o_hi + 1, d] - CS[o_lo, d]
        if back.sum() > 0:
            continue
        Mo = (CS[o_hi + 1] - CS[o_lo])[:, others]
        Mo[np.arange(len(others)), np.arange(len(others))] = 0.0
        Mo = Mo + Mo.T
        vol_rest = Mo.sum()
        if len(others) >= 2 and vol_rest <= 0:
            continue
        if points is None:
            continue
        gap = _median_gap(points, np.arange(z, z + s_win), o_lo, s_win, lay)
        joins_other = _joins_other(R, z, int(lay.end[c]), others, max(delta1, delta2 // 2))
        if gap <= (gap_scale if joins_other else far_scale) * link_scale:
            continue
        cut_rest = M[ci, d, others].sum()
        denom = vol_rest + cut_rest
        score = 2.0 - (2.0 * cut_rest / denom if denom > 0 else 0.0)
        rest = tuple(int(o) for o in others)
        a, b = ((d,), rest) if d < min(rest) else (rest, (d,))
        accepted.append((ci, a, b, float(score), "singleton"))

    if not accepted:
        return []
    found = _coalesce(accepted, cands, missing, M_c, win_lo_c, win_hi_c, has_c, lay, delta1)
    return found if points is None else [_with_strays(b, lay, points, delta2) for b in found]


def _cut_trials(
    lay: _Layout,
    A: sp.csr_matrix,
    lo: np.ndarray,
    hi: np.ndarray,
    has: np.ndarray,
    *,
    delta1: int,
    delta2: int,
    threshold: float,
    exact_max: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[int, tuple[tuple[int, ...], tuple[int, ...],
                                                               float]]]:
    """Alg 7.2 lines 14-30 for candidate rows with per-demo spans ``lo..hi`` of pts.

    Returns the look-ahead windows, the (C, T, T) metagraphs and, per accepted row,
    ``(side_a, side_b, score)``: the normalized cut scores above ``threshold``, holds
    over twice the window and separates demos linked across it before. A demo that
    did not follow the others into the cut (linked over fewer than half of its
    ``delta2`` points before it: it arrives from another strategy, as where a branch
    joins another after a split) takes no part in the partition.
    """
    P, T = lay.P, lay.T
    C = lo.shape[0]
    ends = np.broadcast_to(lay.offsets[1:] - 1, (C, T))
    starts = np.broadcast_to(lay.offsets[:-1], (C, T))
    win_lo = np.where(has, np.minimum(lo + delta1, ends), P)
    win_hi = np.where(has, np.minimum(hi + delta1 + delta2, ends), -1)
    room = np.all(~has | (hi + delta1 + delta2 <= ends), axis=1)
    M = _windowed_metagraphs(lay, win_lo, win_hi, has, slack=delta2)
    cuts: dict[int, tuple[tuple[int, ...], tuple[int, ...], float]] = {}
    promising = np.flatnonzero(room & (_lambda2(M) < (2.0 - threshold) / 2.0))
    if len(promising) == 0:
        return win_lo, win_hi, M, cuts
    followed = _followed(lay, A, lo[promising], has[promising], delta2)
    trials: list[tuple[int, np.ndarray, np.ndarray]] = []
    for k, ci in enumerate(promising):
        vol = M[ci].sum(axis=1)
        inv = np.flatnonzero(has[ci] & (vol > 0) & (followed[k] >= 0.5))
        if len(inv) < 4:
            continue
        adj = M[ci][np.ix_(inv, inv)].copy()
        adj[np.diag_indices(len(inv))] = vol[inv]
        labels, score = normalized_cut(adj, exact_max=exact_max)
        if score > threshold and labels.any():
            trials.append((int(ci), inv, labels))
    if not trials:
        return win_lo, win_hi, M, cuts
    # persistence over twice the window, and links across the cut before it
    rows = np.array([t[0] for t in trials])
    h = has[rows]
    long_hi = np.where(h, np.minimum(hi[rows] + delta1 + 2 * delta2, ends[rows]), -1)
    pre_lo = np.where(h, np.maximum(lo[rows] - delta2, starts[rows]), P)
    pre_hi = np.where(h, lo[rows] - 1, -1)
    h_pre = h & (pre_hi >= pre_lo)
    M_long = _windowed_metagraphs(lay, win_lo[rows], long_hi, h, slack=delta2)
    M_pre = _windowed_metagraphs(lay, pre_lo, pre_hi, h_pre, slack=delta2)
    for k, (ci, inv, labels) in enumerate(trials):
        keep = partition_scores(_with_degrees(M_long[k], inv), labels[None])[0] > threshold
        keep &= partition_scores(_with_degrees(M_pre[k], inv), labels[None])[0] < 1.0
        if keep:
            sc = float(partition_scores(_with_degrees(M[ci], inv), labels[None])[0])
            cuts[ci] = (tuple(int(d) for d in inv[~labels]), tuple(int(d) for d in inv[labels]),
                        sc)
    return win_lo, win_hi, M, cuts


def _followed(lay: _Layout, A: sp.csr_matrix, lo: np.ndarray, has: np.ndarray,
              delta2: int) -> np.ndarray:
    """(C, T): share of each demo's ``delta2`` points before ``lo`` linked to another demo
    with a span (near that demo's own points before it); 1 without such points."""
    C, T = lo.shape
    out = np.ones((C, T))
    starts = np.broadcast_to(lay.offsets[:-1], (C, T))
    pre_lo = np.maximum(lo - delta2, starts)
    k, d = np.nonzero(has & (lo > pre_lo))
    if len(k) == 0:
        return out
    n = (lo - pre_lo)[k, d]
    row = np.repeat(np.arange(len(k)), n)
    p = np.repeat(pre_lo[k, d], n) + np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    deg = np.diff(A.indptr)[p]
    e = np.repeat(np.arange(len(p)), deg)
    q = A.indices[np.repeat(A.indptr[p], deg) + np.arange(int(deg.sum()))
                  - np.repeat(np.cumsum(deg) - deg, deg)]
    kk, dq = k[row[e]], lay.demo[q]
    ok = ((dq != d[row[e]]) & has[kk, dq] & (q >= pre_lo[kk, dq] - delta2)
          & (q < lo[kk, dq] + delta2))
    linked = np.zeros(len(p))
    linked[e[ok]] = 1.0
    out[k, d] = np.bincount(row, weights=linked, minlength=len(k)) / n
    return out


def _late_partners(
    A: sp.csr_matrix, lay: _Layout, cands: np.ndarray, has: np.ndarray, lookback: int
) -> np.ndarray:
    """(C, T): for each candidate, the last point of every other demo without a link to
    it that was linked to one of the ``lookback`` points before it on its demo; -1
    where none."""
    C, T = has.shape
    late = np.full((C, T), -1, dtype=np.int64)
    for k in range(1, lookback + 1):
        rows = np.flatnonzero(lay.index[cands] >= k)
        sub = A[cands[rows] - k]
        np.maximum.at(late, (np.repeat(rows, np.diff(sub.indptr)), lay.demo[sub.indices]),
                      sub.indices)
    late[has] = -1
    late[np.arange(C), lay.demo[cands]] = -1
    return late


def _extends(
    base: tuple[tuple[int, ...], tuple[int, ...], float],
    wider: tuple[tuple[int, ...], tuple[int, ...], float],
) -> bool:
    """Whether ``wider`` adds demos to ``base`` and keeps every demo of ``base`` on its side."""
    a, b = set(base[0]), set(base[1])
    wa, wb = set(wider[0]), set(wider[1])
    grows = len(wa | wb) > len(a | b)
    return grows and ((a <= wa and b <= wb) or (a <= wb and b <= wa))


def _median_gap(
    points: np.ndarray, lone: np.ndarray, o_lo: np.ndarray, s_win: int, lay: _Layout
) -> float:
    """Median distance from the lone demo's points to the windows of the demos it left."""
    rest = np.concatenate([np.arange(a, a + s_win) for a in o_lo])
    rest = rest[rest <= lay.end[rest]] if len(rest) else rest
    if len(rest) == 0:
        return 0.0
    dist, _ = cKDTree(points[rest]).query(points[lone])
    return float(np.median(dist))


def _joins_other(R: np.ndarray, z: int, end: int, others: np.ndarray, run: int) -> bool:
    """Whether a demo, alone from point ``z``, next follows (``run`` consecutive linked
    points) demos other than the ones it left: it continues with another strategy."""
    linked = R[z : end + 1] > 0
    anyl = linked.any(axis=1).astype(int)
    if len(anyl) < run:
        return False
    full = np.flatnonzero(np.convolve(anyl, np.ones(run, dtype=int), "valid") == run)
    if len(full) == 0:
        return False
    seen = np.flatnonzero(linked[full[0] : full[0] + run].any(axis=0))
    return bool(np.setdiff1d(seen, others).size)


def _key(a: tuple[int, ...], b: tuple[int, ...]) -> tuple[tuple[int, ...], tuple[int, ...]]:
    return (a, b) if min(a) < min(b) else (b, a)


def _coalesce(
    accepted: list[tuple[int, tuple[int, ...], tuple[int, ...], float, str]],
    cands: np.ndarray,
    missing: np.ndarray,
    M: np.ndarray,
    lo: np.ndarray,
    win_hi: np.ndarray,
    has: np.ndarray,
    lay: _Layout,
    delta1: int,
) -> list[Bifurcation]:
    """Alg 7.3: group accepted points near each other whose partitions agree."""
    P, T = lay.P, lay.T
    n = len(accepted)
    ci = np.array([x[0] for x in accepted])

    # hop distance < delta1 between the pts sets (limited BFS on the sparse graph)
    A = sp.csr_matrix((np.ones(len(lay.links)), (lay.links[:, 0], lay.links[:, 1])), shape=(P, P))
    A = A + A.T
    pts_rows, pts_cols = [], []
    for r, c in enumerate(ci):
        row = A[cands[c]].indices
        pts = np.r_[cands[c], row]
        pts_rows.append(np.full(len(pts), r))
        pts_cols.append(pts)
    rr, cc = np.concatenate(pts_rows), np.concatenate(pts_cols)
    S0 = sp.csr_matrix((np.ones(len(rr)), (rr, cc)), shape=(n, P))
    U = _undirected(lay).astype(float)
    S = S0.copy()
    for _ in range(max(delta1 - 1, 0)):
        S = (S @ U).astype(bool).astype(float)
    near = (S @ S0.T).toarray() > 0
    # windows overlapping on a shared demo
    wl = np.where(has[ci], lo[ci], P)
    wh = np.where(has[ci], win_hi[ci], -1)
    overlap = (
        (wl[:, None, :] <= wh[None, :, :]) & (wl[None, :, :] <= wh[:, None, :])
    ).any(axis=2)
    close = near | near.T | overlap
    # best first: join a nearby group whose partition agrees on the shared demos (the
    # union is the neighborhood's partition); a nearby reading that splits the shared
    # demos differently is a weaker view of the same place and is dropped
    order = sorted(range(n), key=lambda r: (-accepted[r][3], r))
    groups: list[dict[str, Any]] = []
    for r in order:
        _, a, b, score, kind = accepted[r]
        target: tuple[dict[str, Any], tuple[tuple[int, ...], tuple[int, ...]]] | None = None
        drop = False
        for grp in groups:
            if not close[r, grp["members"]].any() or not _crossing(a, b, grp["a"], grp["b"]):
                continue
            merged = _merge(grp["a"], grp["b"], a, b) if grp["kind"] == kind else None
            if merged is None:
                drop = True
            else:
                target = (grp, merged)
            break
        if drop:
            continue
        if target is not None:
            grp, (ma, mb) = target
            grp["members"].append(r)
            grp["a"], grp["b"] = ma, mb
        else:
            groups.append({"members": [r], "a": a, "b": b, "kind": kind, "best": score,
                           "first": r})
    for grp in groups:
        grp["members"] = np.array(sorted(grp["members"]))
        grp["a"], grp["b"] = _key(grp["a"], grp["b"])
    kept = list(range(len(groups)))

    out: list[Bifurcation] = []
    lengths = np.diff(lay.offsets)
    for g in kept:
        grp = groups[g]
        members = grp["members"]
        pts = np.unique(S0[members].indices)
        adj = M[ci[members]].sum(axis=0)
        adj[np.diag_indices(T)] = adj.sum(axis=1)
        involved = np.array(sorted(grp["a"] + grp["b"]))
        if grp["kind"] == "cut":
            sub = adj[np.ix_(involved, involved)]
            labels = np.isin(involved, grp["b"])[None, :]
            score = float(partition_scores(sub, labels)[0])
        else:
            score = max(accepted[m][3] for m in members)
        split: dict[int, int] = {}
        fractions: list[float] = []
        for d in involved:
            on_d = pts[lay.demo[pts] == d]
            if len(on_d):
                split[int(d)] = int(lay.index[on_d.max()])
                fractions.append(split[int(d)] / max(int(lengths[d]) - 1, 1))
        missing_demos = [int(d) for d in involved if int(d) not in split]
        if missing_demos:
            window = np.zeros(P, dtype=bool)
            for m in ci[members]:
                for d in np.flatnonzero(has[m]):
                    window[lo[m, d] : win_hi[m, d] + 1] = True
            for d in missing_demos:
                split[d] = _first_linked(d, window, lay, fractions, lengths)
        split = dict(sorted(split.items()))
        score_n = float(missing[cands[ci[members]]].sum())
        hood = CutNeighborhood(points=pts, score=score_n, adj_matrix=adj)
        out.append(Bifurcation(hood, grp["a"], grp["b"], score, split, grp["kind"]))
    out.sort(key=lambda b: (_earliness(b, lengths), b.partition_a, b.partition_b))
    return out


def _with_strays(b: Bifurcation, lay: _Layout, points: np.ndarray, delta2: int) -> Bifurcation:
    """``b`` with the demos the cut left out that came into its split with both sides
    put on the side they went on with.

    A person's demo that leaves the bundle for a detour or a drift right where the
    strategies part is linked to demos of both sides over the ``delta2`` points before
    the split, and to none just after it: the metagraph has no links to place it by
    (Alg 7.2), so the cut leaves it out, and a plan from it would follow it alone. A
    demo left out of the cut that was linked to demos of both sides before it joins the
    side of the split's demos it is linked to over the ``delta2`` points after its last
    link into it (none when it is linked to both); linked to none of them there, it joins
    the side whose demos its next ``STRAY_WINDOW * delta2`` points lie nearer to,
    point by point in the graph's space, when at least ``STRAY_VOTE`` of them agree; its
    split index is that last link's point. A demo linked only to one side, or to neither,
    before the split (one arriving from another strategy, or the demos of an earlier
    branch at a nested split) is not touched; nor is a singleton strategy's split."""
    if b.kind != "cut":
        return b
    sides = (b.partition_a, b.partition_b)
    before = np.zeros(lay.P, dtype=bool)
    for d, i in b.split_index.items():
        at = int(lay.offsets[d]) + i
        before[max(int(lay.offsets[d]), at - delta2) : at + 1] = True
    ahead = STRAY_WINDOW * delta2
    trees = []
    for side in sides:
        ids = [np.arange(int(lay.offsets[d]) + b.split_index[d] + 1,
                         min(int(lay.offsets[d]) + b.split_index[d] + 1 + ahead + delta2,
                             int(lay.offsets[d + 1])))
               for d in side]
        trees.append(cKDTree(points[np.concatenate(ids)]) if sum(map(len, ids)) else None)
    if trees[0] is None or trees[1] is None:
        return b
    u, v = lay.links[:, 0], lay.links[:, 1]
    added: list[list[int]] = [[], []]
    split = dict(b.split_index)
    for d in range(lay.T):
        if d in split:
            continue
        into_u = (lay.demo[u] == d) & before[v]
        into_v = (lay.demo[v] == d) & before[u]
        mine = np.r_[u[into_u], v[into_v]]
        theirs = set(lay.demo[np.r_[v[into_u], u[into_v]]].tolist())
        if not (theirs & set(sides[0]) and theirs & set(sides[1])):
            continue
        z = int(mine.max())
        nxt = np.arange(z + 1, min(z + 1 + ahead, int(lay.offsets[d + 1])))
        if len(nxt) < delta2:
            continue
        just_after = np.zeros(lay.P, dtype=bool)
        just_after[nxt[:delta2]] = True
        went_on = set(np.r_[lay.demo[v[just_after[u]]], lay.demo[u[just_after[v]]]].tolist())
        on_a, on_b = bool(went_on & set(sides[0])), bool(went_on & set(sides[1]))
        if on_a or on_b:
            # it went on linked to one side only: that side's, though it was linked over
            # too few points before the split for the cut to hold it
            side = None if on_a and on_b else 0 if on_a else 1
        else:
            nearer_a = np.mean(trees[0].query(points[nxt])[0] < trees[1].query(points[nxt])[0])
            side = 0 if nearer_a >= STRAY_VOTE else 1 if nearer_a <= 1.0 - STRAY_VOTE else None
        if side is not None:
            added[side].append(d)
            split[d] = int(lay.index[z])
    if not added[0] and not added[1]:
        return b
    a, bb = (tuple(sorted(s + tuple(x))) for s, x in zip(sides, added, strict=True))
    return Bifurcation(b.neighborhood, a, bb, b.score, dict(sorted(split.items())), b.kind)


def _first_linked(
    d: int, window: np.ndarray, lay: _Layout, fractions: list[float], lengths: np.ndarray
) -> int:
    """Split index on a demo without neighborhood points: its first point linked
    to the neighborhood's look-ahead window, else the other demos' mean fraction."""
    links = lay.links
    a = window[links[:, 0]] & (lay.demo[links[:, 1]] == d)
    b = window[links[:, 1]] & (lay.demo[links[:, 0]] == d)
    hit = np.r_[links[a, 1], links[b, 0]]
    if len(hit):
        return int(lay.index[hit.min()])
    frac = float(np.mean(fractions)) if fractions else 0.0
    return round(frac * (int(lengths[d]) - 1))


def _earliness(b: Bifurcation, lengths: np.ndarray) -> float:
    fr = [b.split_index[d] / max(int(lengths[d]) - 1, 1) for d in b.split_index]
    return float(np.mean(fr)) if fr else 0.0


def _merge(
    a1: tuple[int, ...], b1: tuple[int, ...], a2: tuple[int, ...], b2: tuple[int, ...]
) -> tuple[tuple[int, ...], tuple[int, ...]] | None:
    """Union of two bipartitions that agree on their shared demos (either orientation)."""
    shared = set(a1 + b1) & set(a2 + b2)
    s_a1, s_b1 = set(a1) & shared, set(b1) & shared
    if (set(a2) & shared, set(b2) & shared) == (s_b1, s_a1):
        a2, b2 = b2, a2
    elif (set(a2) & shared, set(b2) & shared) != (s_a1, s_b1):
        return None
    a, b = set(a1) | set(a2), set(b1) | set(b2)
    if a & b:
        return None
    return tuple(sorted(a)), tuple(sorted(b))


def _crossing(
    a1: tuple[int, ...], b1: tuple[int, ...], a2: tuple[int, ...], b2: tuple[int, ...]
) -> bool:
    """Two nearby bipartitions are one question when both split their shared demos:
    either the same split seen with a different set of attached demos, or two
    crossing readings of one place (a nested split leaves one side empty)."""
    shared = set(a1 + b1) & set(a2 + b2)
    return bool(set(a1) & shared and set(b1) & shared and set(a2) & shared and set(b2) & shared)
