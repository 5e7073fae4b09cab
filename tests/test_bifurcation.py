"""Bifurcation detection (thesis Alg 7.1-7.3) on synthetic neighbor graphs."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pbd_core.bifurcation import (
    detect_bifurcations,
    missing_neighbors,
    normalized_cut,
    num_neighbor_demos,
    partition_scores,
)
from pbd_core.neighbor_graph import NeighborGraph


# --------------------------------------------------------------------------- graphs
def radius_graph(
    trajs: list[np.ndarray], r: float = 1.0, drop: float = 0.0, seed: int = 0
) -> NeighborGraph:
    """Link every point to its nearest point on each other demo within ``r`` moving the
    same way, then drop a random share of the links (the jitter of a real graph)."""
    rng = np.random.default_rng(seed)
    offsets = np.r_[0, np.cumsum([len(t) for t in trajs])].astype(np.int64)
    pts = np.concatenate(trajs)
    demo = np.repeat(np.arange(len(trajs)), [len(t) for t in trajs])
    links = []
    for i, ti in enumerate(trajs):
        di = np.gradient(ti, axis=0)
        for j, tj in enumerate(trajs):
            if i == j:
                continue
            dj = np.gradient(tj, axis=0)
            d, k = cKDTree(tj).query(ti, distance_upper_bound=r)
            ok = np.isfinite(d)
            a = np.flatnonzero(ok)
            a = a[np.einsum("ij,ij->i", di[a], dj[k[a]]) > 0]
            u, v = offsets[i] + a, offsets[j] + k[a]
            links.append(np.c_[np.minimum(u, v), np.maximum(u, v)])
    L = np.unique(np.concatenate(links), axis=0)
    L = L[rng.random(len(L)) >= drop]
    return NeighborGraph(
        offsets=offsets,
        points=pts,
        demo=demo,
        index=np.arange(len(pts)) - offsets[demo],
        inter_links=L.astype(np.int64),
        d_u=1.0,
    )


def line(n: int, y: float, rng: np.random.Generator, jitter: float = 0.03) -> np.ndarray:
    return np.c_[np.arange(n, dtype=float), y + rng.normal(0, jitter, n)]


def two_groups(seed: int, *, k: int = 40, n: int = 80, slope: float = 1.0) -> list[np.ndarray]:
    """Six demos together until x = k, then three veer left and three right."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(6):
        t = line(n, 0.15 * i, rng)
        s = -1.0 if i < 3 else 1.0
        t[:, 1] += s * slope * np.clip(t[:, 0] - k, 0, 10)
        out.append(t)
    return out


def uniform(seed: int, n_demo: int = 6, n: int = 100) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [line(n, 0.15 * i, rng, 0.05) for i in range(n_demo)]


def nested(seed: int) -> list[np.ndarray]:
    """12 demos: A|B split at x = 30, then A splits into A1|A2 at x = 60."""
    rng = np.random.default_rng(seed)
    out = []
    for s, (sa, sb) in enumerate([(-1, -1), (-1, 1), (1, 0), (1, 0)]):
        for i in range(3):
            t = line(100, 0.15 * (3 * s + i) - 0.9, rng)
            x = t[:, 0]
            t[:, 1] += sa * np.clip(x - 30, 0, 8) + sb * np.clip(x - 60, 0, 8)
            out.append(t)
    return out


def ragged(seed: int, early: int, *, k: int = 40) -> list[np.ndarray]:
    """``two_groups`` where demo 2 leaves every other demo ``early`` points before the
    split and joins its group (0, 1) again 4 points after it (a demo a little off the
    bundle into the fork, as after a false start)."""
    trajs = two_groups(seed, k=k)
    x = trajs[2][:, 0]
    trajs[2][(x >= k - early) & (x <= k + 4), 1] -= 1.5
    return trajs


def drifting(seed: int, *, k: int = 40, off: int = 25) -> list[np.ndarray]:
    """``two_groups`` where demo 2 runs beside its group (0, 1), out of reach of every
    other demo, from the split for ``off`` points (a person's drift or detour where the
    strategies part), then joins it again."""
    trajs = two_groups(seed, k=k)
    x = trajs[2][:, 0]
    trajs[2][:, 1] -= 1.5 * np.clip(np.minimum(x - k + 3, k + off - x) / 2, 0, 1)
    return trajs


def arriving(seed: int, *, k: int = 40) -> list[np.ndarray]:
    """``two_groups`` and a seventh demo that runs far from all of them and joins the
    second group at the split."""
    t = line(80, 0.45, np.random.default_rng(seed + 7))
    x = t[:, 0]
    t[:, 1] += np.clip(x - k, 0, 10) + np.where(x < k, 20.0, 0.0)
    return [*two_groups(seed, k=k), t]


def with_detour(seed: int, length: int, height: float = 3.0) -> list[np.ndarray]:
    trajs = uniform(seed)
    x = trajs[2][:, 0]
    trajs[2][:, 1] += height * np.clip(np.minimum((x - 40) / 3, (40 + length - x) / 3), 0, 1)
    return trajs


def with_backtrack(seed: int, at: int = 40, back: int = 8) -> list[np.ndarray]:
    trajs = uniform(seed)
    rng = np.random.default_rng(seed + 100)
    x = np.r_[np.arange(at), np.arange(at, at - back, -1), np.arange(at - back, 100)]
    trajs[2] = np.c_[x.astype(float), 0.3 + rng.normal(0, 0.05, len(x))]
    return trajs


def singleton(seed: int, length: int = 40, height: float = 8.0) -> list[np.ndarray]:
    """Seven demos; the last leaves the others at x = 30 for ``length`` points."""
    rng = np.random.default_rng(seed)
    trajs = [line(100, 0.15 * i, rng) for i in range(7)]
    x = trajs[6][:, 0]
    trajs[6][:, 1] += height * np.clip(np.minimum((x - 30) / 2, (30 + length - x) / 2), 0, 1)
    return trajs


# --------------------------------------------------------------------------- Alg 7.1
def brute_force(adj: np.ndarray) -> tuple[np.ndarray, float]:
    """Every labelling of every vertex, scored with explicit loops over vertex pairs."""
    n = len(adj)
    best, best_p = -np.inf, None
    for p in itertools.product([0, 1], repeat=n):
        total = 0.0
        for side in (0, 1):
            members = [i for i in range(n) if p[i] == side]
            vol = sum(adj[i][i] for i in members)
            if not members or vol == 0:
                continue
            assoc = cut = 0.0
            for i in members:
                assoc += adj[i][i] - sum(adj[i][j] for j in range(n) if j != i)
                for j in range(n):
                    if j == i:
                        continue
                    if p[j] == side:
                        assoc += adj[i][j]
                    else:
                        cut += adj[i][j]
            total += (assoc - cut) / vol
        if total > best + 1e-12:
            best, best_p = total, p
    return np.array(best_p, dtype=bool), best


def random_metagraph(rng: np.random.Generator, n: int) -> np.ndarray:
    W = rng.integers(0, 6, (n, n)).astype(float)
    W = np.triu(W, 1)
    W = W + W.T
    if rng.random() < 0.5:  # plant two groups
        g = rng.random(n) < 0.5
        W[g[:, None] != g[None, :]] *= rng.random() * 0.3
    W[np.diag_indices(n)] = W.sum(axis=1)
    return W


@pytest.mark.parametrize("seed", range(25))
def test_exact_cut_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 8))
    W = random_metagraph(rng, n)
    labels, score = normalized_cut(W)
    _, best = brute_force(W)
    assert score == pytest.approx(best, abs=1e-9)
    assert partition_scores(W, labels[None])[0] == pytest.approx(best, abs=1e-9)
    assert not labels[0]


def test_empty_side_scores_zero_and_no_split_can_win() -> None:
    W = np.ones((5, 5)) - np.eye(5)
    W[np.diag_indices(5)] = W.sum(axis=1)
    none = np.zeros((1, 5), dtype=bool)
    assert partition_scores(W, none)[0] == pytest.approx(1.0)
    assert partition_scores(W, ~none)[0] == pytest.approx(1.0)
    labels, score = normalized_cut(W)
    assert not labels.any() and score == pytest.approx(1.0)
    # a vertex without links is a zero side, not a division by zero
    Z = np.zeros((3, 3))
    labels, score = normalized_cut(Z)
    assert np.isfinite(score) and score == 0.0 and not labels.any()


def test_two_clean_groups_split() -> None:
    W = np.zeros((6, 6))
    W[:3, :3] = 10
    W[3:, 3:] = 10
    W[0, 5] = W[5, 0] = 1
    np.fill_diagonal(W, 0)
    W[np.diag_indices(6)] = W.sum(axis=1)
    labels, score = normalized_cut(W)
    assert labels.tolist() == [False, False, False, True, True, True]
    assert score > 1.8


def test_spectral_cut_beyond_exact_limit() -> None:
    rng = np.random.default_rng(3)
    n = 24
    g = np.arange(n) >= 9
    W = rng.integers(3, 8, (n, n)).astype(float)
    W[g[:, None] != g[None, :]] = rng.integers(0, 2, (n, n))[g[:, None] != g[None, :]]
    W = np.triu(W, 1)
    W = W + W.T
    W[np.diag_indices(n)] = W.sum(axis=1)
    labels, score = normalized_cut(W)
    assert labels.tolist() == g.tolist()
    assert score > 1.5
    # and the same graph made uniform: no split
    U = np.full((n, n), 4.0) - 4.0 * np.eye(n)
    U[np.diag_indices(n)] = U.sum(axis=1)
    labels, score = normalized_cut(U)
    assert not labels.any() and score == pytest.approx(1.0)


def test_exact_cut_16_demos_under_a_second() -> None:
    W = random_metagraph(np.random.default_rng(0), 16)
    best = np.inf
    for _ in range(3):  # best of three: the machine may be busy with other work
        t0 = time.perf_counter()
        normalized_cut(W)
        best = min(best, time.perf_counter() - t0)
    assert best < 1.0


# --------------------------------------------------------------------------- Alg 7.2
def test_num_neighbors_and_missing_match_definition() -> None:
    g = radius_graph(two_groups(0))
    nn = num_neighbor_demos(g)
    assert np.array_equal(nn, g.num_neighbor_demos())
    miss = missing_neighbors(g)
    for p in np.flatnonzero(miss):
        d, i = g.demo[p], g.index[p]
        ahead = nn[p + 1 : p + 4][: g.offsets[d + 1] - p - 1]
        assert nn[p] > ahead.max()
        assert i == 0 or nn[p] >= nn[p - 1]
        assert miss[p] == nn[p] - ahead.min()
    # a clean split at x = 40: every demo's point 40 loses the other group
    assert set(g.index[miss > 0]) == {40}


@pytest.mark.parametrize(("seed", "drop", "slope"), [(0, 0.0, 1.0), (1, 0.3, 1.0),
                                                      (2, 0.5, 0.3), (3, 0.3, 0.15)])
def test_two_group_bifurcation_found(seed: int, drop: float, slope: float) -> None:
    g = radius_graph(two_groups(seed, slope=slope), drop=drop, seed=seed)
    bifs = detect_bifurcations(g)
    assert len(bifs) == 1
    b = bifs[0]
    assert (b.partition_a, b.partition_b) == ((0, 1, 2), (3, 4, 5))
    assert b.kind == "cut" and 1.25 < b.score <= 2.0
    assert set(b.split_index) == set(range(6))
    assert all(38 <= i <= 44 for i in b.split_index.values())
    assert b.neighborhood.adj_matrix.shape == (6, 6)
    assert np.allclose(b.neighborhood.adj_matrix, b.neighborhood.adj_matrix.T)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("drop", [0.2, 0.5, 0.7])
def test_uniformly_noisy_links_raise_nothing(seed: int, drop: float) -> None:
    g = radius_graph(uniform(seed), drop=drop, seed=seed)
    assert missing_neighbors(g).any()  # the thesis' first loop fires on the jitter...
    assert detect_bifurcations(g) == []  # ...but no split beats "no split"


@pytest.mark.parametrize("seed", range(3))
def test_nested_splits(seed: int) -> None:
    g = radius_graph(nested(seed), drop=0.2, seed=seed)
    bifs = detect_bifurcations(g)
    parts = [(b.partition_a, b.partition_b) for b in bifs]
    assert parts == [(tuple(range(6)), tuple(range(6, 12))), ((0, 1, 2), (3, 4, 5))]
    assert all(29 <= i <= 32 for i in bifs[0].split_index.values())
    assert all(59 <= i <= 62 for i in bifs[1].split_index.values())


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("early", [3, 4])
def test_demo_leaving_its_group_a_little_early_stays_in_its_branch(seed: int,
                                                                   early: int) -> None:
    g = radius_graph(ragged(seed, early), drop=0.2, seed=seed)
    bifs = detect_bifurcations(g)
    assert [(b.partition_a, b.partition_b) for b in bifs] == [((0, 1, 2), (3, 4, 5))]
    assert 40 - early - 2 <= bifs[0].split_index[2] <= 46


@pytest.mark.parametrize("seed", range(3))
def test_demo_going_its_own_way_from_the_split_is_on_the_side_it_goes_with(seed: int) -> None:
    g = radius_graph(drifting(seed), drop=0.2, seed=seed)
    bifs = detect_bifurcations(g)
    assert [(b.partition_a, b.partition_b) for b in bifs] == [((0, 1, 2), (3, 4, 5))]
    assert 34 <= bifs[0].split_index[2] <= 42


@pytest.mark.parametrize("seed", range(3))
def test_demo_arriving_at_the_split_from_elsewhere_is_in_no_branch(seed: int) -> None:
    g = radius_graph(arriving(seed), drop=0.2, seed=seed)
    bifs = detect_bifurcations(g)
    assert [(b.partition_a, b.partition_b) for b in bifs] == [((0, 1, 2), (3, 4, 5))]


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("length", [8, 15, 19])
def test_brief_detour_is_not_a_question(seed: int, length: int) -> None:
    g = radius_graph(with_detour(seed, length), drop=0.2, seed=seed)
    assert missing_neighbors(g)[g.offsets[2] + 38 : g.offsets[2] + 42].any()
    assert detect_bifurcations(g) == []


@pytest.mark.parametrize("seed", range(3))
def test_backtrack_is_not_a_question(seed: int) -> None:
    g = radius_graph(with_backtrack(seed), drop=0.2, seed=seed)
    assert detect_bifurcations(g) == []


@pytest.mark.parametrize("seed", range(3))
def test_persistent_singleton_strategy_found(seed: int) -> None:
    g = radius_graph(singleton(seed), drop=0.2, seed=seed)
    bifs = detect_bifurcations(g)
    assert len(bifs) == 1
    b = bifs[0]
    assert b.kind == "singleton"
    assert (b.partition_a, b.partition_b) == ((0, 1, 2, 3, 4, 5), (6,))
    assert 27 <= b.split_index[6] <= 31


@pytest.mark.parametrize("seed", range(2))
def test_demo_slightly_off_the_bundle_is_not_a_strategy(seed: int) -> None:
    # unlinked both ways for 40 points, but only just beyond the link radius (like a
    # demo of the same strategy a little off the bundle: the artist scenario in joint space)
    g = radius_graph(singleton(seed, height=0.95), drop=0.2, seed=seed)
    assert detect_bifurcations(g) == []


def test_detection_is_deterministic() -> None:
    g = radius_graph(nested(5), drop=0.3, seed=5)
    a = detect_bifurcations(g)
    b = detect_bifurcations(g)
    assert [x.to_dict() for x in a] == [x.to_dict() for x in b]
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x.neighborhood.points, y.neighborhood.points)


def test_no_links_no_bifurcations() -> None:
    g = radius_graph(two_groups(0), r=1e-9)
    assert len(g.inter_links) == 0
    assert detect_bifurcations(g) == []


# --------------------------------------------------------------------------- real graph
def _safe_within(points: np.ndarray, radius: float):
    def link_safe(ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
        return np.linalg.norm(points[ia] - points[ib], axis=1) < radius

    return link_safe


def _paths_3d(seed: int, split: bool) -> list[np.ndarray]:
    """Six 3-D tool paths at 5 mm spacing; with ``split`` three pass an obstacle left and
    three right (6 cm apart), else all pass on the same side with 2 mm jitter."""
    rng = np.random.default_rng(seed)
    out = []
    y = np.arange(0.0, 0.6, 0.005)
    for i in range(6):
        side = (-1.0 if i % 2 else 1.0) if split else 1.0
        bump = 0.03 * np.clip(np.minimum((y - 0.2) / 0.04, (0.4 - y) / 0.04), 0, 1)
        x = side * bump + 0.002 * np.cumsum(rng.normal(0, 0.3, len(y))) / 3
        z = rng.normal(0, 0.0007, len(y))
        out.append(np.c_[x, y, z])
    return out


def test_on_neighbor_graph_build() -> None:
    for seed in range(2):
        trajs = _paths_3d(seed, split=True)
        pts = np.concatenate(trajs)
        g = NeighborGraph.build(trajs, d_u=0.005, link_safe=_safe_within(pts, 0.015))
        bifs = detect_bifurcations(g)
        assert len(bifs) == 1
        b = bifs[0]
        assert {b.partition_a, b.partition_b} == {(0, 2, 4), (1, 3, 5)}
        # the split is where the paths start to part (y = 0.2 m, point 40)
        assert all(36 <= i <= 46 for i in b.split_index.values())
        same = _paths_3d(seed, split=False)
        pts = np.concatenate(same)
        g = NeighborGraph.build(same, d_u=0.005, link_safe=_safe_within(pts, 0.015))
        assert detect_bifurcations(g) == []
