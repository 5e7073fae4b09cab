"""Path metrics of SPEC 7: length, Menger curvature, fidelity (thesis sec. 6.4).

Every function takes tool-point paths in the base frame as ``(N, 3)`` arrays
(any dimension ``D >= 1`` works for length, resampling and curvature). The
thesis reports curvature statistics of demonstrations and plans in tables
6.1/6.2 and their cumulative histograms in fig. 6.2; ``compare_paths`` gives
the reductions of tables 6.2/6.3.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pbd_core.errors import MetricsError

DEFAULT_STEP = 0.005
"""Arc-length spacing (m) at which curvature is measured (SPEC 7: 5 mm)."""

STAT_KEYS = ("mean", "median", "p25", "p75", "p90")


def _as_path(P: Any, *, what: str = "path") -> np.ndarray:
    """Validate a path as a finite float ``(N, D)`` array with ``N >= 1``."""
    arr = np.asarray(P, dtype=float)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise MetricsError(f"{what} must be an (N, D) array of points, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MetricsError(f"{what} holds NaN or infinite coordinates")
    return arr


def _check_step(step: float) -> float:
    step = float(step)
    if not (step > 0.0 and math.isfinite(step)):
        raise MetricsError(f"step must be a positive length, got {step}")
    return step


def path_length(P: Any) -> float:
    """Sum of segment lengths of the polyline ``P`` (m)."""
    arr = _as_path(P)
    return float(np.linalg.norm(np.diff(arr, axis=0), axis=1).sum())


def resample_path(P: Any, step: float = DEFAULT_STEP) -> np.ndarray:
    """Resample ``P`` at uniform arc length (thesis sec. 4.2).

    Both end points are kept and the spacing is ``L / round(L / step)``, the
    uniform spacing closest to ``step`` that fits the length ``L`` exactly.
    Repeated points are dropped; a path without motion returns its first point.
    """
    arr = _as_path(P)
    step = _check_step(step)
    seg = np.linalg.norm(np.diff(arr, axis=0), axis=1)
    keep = np.concatenate(([True], seg > 0.0))
    arr, seg = arr[keep], seg[seg > 0.0]
    if seg.size == 0:
        return arr[:1].copy()
    s = np.concatenate(([0.0], np.cumsum(seg)))
    n_seg = max(1, round(s[-1] / step))
    targets = np.linspace(0.0, s[-1], n_seg + 1)
    idx = np.clip(np.searchsorted(s, targets, side="right") - 1, 0, seg.size - 1)
    frac = ((targets - s[idx]) / seg[idx])[:, None]
    out = arr[idx] + frac * (arr[idx + 1] - arr[idx])
    out[-1] = arr[-1]
    return out


def menger_curvature(P: Any) -> np.ndarray:
    """Menger curvature ``4 area / (|a| |b| |c|)`` at every interior point of ``P`` (1/m).

    Triangles with a (near) zero side are degenerate and get curvature 0.
    """
    arr = _as_path(P)
    if arr.shape[0] < 3:
        return np.zeros(0)
    p0, p1, p2 = arr[:-2], arr[1:-1], arr[2:]
    a, b, c = p1 - p0, p2 - p1, p2 - p0
    la, lb, lc = (np.linalg.norm(v, axis=1) for v in (a, b, c))
    if arr.shape[1] == 3:
        twice_area = np.linalg.norm(np.cross(a, c), axis=1)
    else:
        gram = np.einsum("ij,ij->i", a, a) * np.einsum("ij,ij->i", c, c)
        twice_area = np.sqrt(np.maximum(gram - np.einsum("ij,ij->i", a, c) ** 2, 0.0))
    denom = la * lb * lc
    scale = max(float(np.median(np.concatenate((la, lb)))), np.finfo(float).tiny)
    ok = np.minimum(np.minimum(la, lb), lc) > 1e-9 * scale
    k = np.zeros(arr.shape[0] - 2)
    k[ok] = 2.0 * twice_area[ok] / denom[ok]
    return k


def curvature(P: Any, step: float = DEFAULT_STEP) -> np.ndarray:
    """Curvature (1/m) at each interior point of ``P`` resampled at ``step`` (SPEC 7)."""
    return menger_curvature(resample_path(P, step))


def curvature_summary(k: Any) -> dict[str, float]:
    """Mean, median and 25/75/90th percentiles of curvature values (thesis table 6.1).

    An empty array gives NaN for every statistic.
    """
    vals = np.asarray(k, dtype=float).ravel()
    if vals.size == 0:
        return dict.fromkeys(STAT_KEYS, math.nan)
    p25, p50, p75, p90 = np.percentile(vals, [25.0, 50.0, 75.0, 90.0])
    return {
        "mean": float(vals.mean()),
        "median": float(p50),
        "p25": float(p25),
        "p75": float(p75),
        "p90": float(p90),
    }


def curvature_stats(P: Any, step: float = DEFAULT_STEP) -> dict[str, float]:
    """``curvature_summary`` of the curvature of ``P`` at ``step``."""
    return curvature_summary(curvature(P, step))


def _demo_points(demo_Ps: Any) -> np.ndarray:
    if isinstance(demo_Ps, np.ndarray) and demo_Ps.ndim == 2:
        parts = [demo_Ps]
    elif isinstance(demo_Ps, Mapping):
        parts = list(demo_Ps.values())
    else:
        parts = list(demo_Ps)
    if not parts:
        raise MetricsError("fidelity needs at least one demonstration path")
    arrs = [_as_path(p, what="demonstration path") for p in parts]
    dims = {a.shape[1] for a in arrs}
    if len(dims) != 1:
        raise MetricsError(f"demonstration paths have different dimensions {sorted(dims)}")
    return np.concatenate(arrs, axis=0)


def fidelity(plan_P: Any, demo_Ps: Any) -> float:
    """Largest distance from a plan point to the nearest demonstration point (m, SPEC 7).

    ``demo_Ps`` is one ``(M, D)`` array, a sequence of them or a mapping
    name -> array: the demos the plan followed.
    """
    plan = _as_path(plan_P, what="plan path")
    demos = _demo_points(demo_Ps)
    if demos.shape[1] != plan.shape[1]:
        raise MetricsError(
            f"plan points are {plan.shape[1]}-D but demonstration points {demos.shape[1]}-D"
        )
    dist, _ = cKDTree(demos).query(plan, k=1)
    return float(np.max(dist))


SPREAD_FLOOR = 0.001
"""Allowance (m) of `spread_excess` where the demos lie on top of each other."""


SPREAD_REACH = 0.02
"""Distance (m) within which a demo's nearest point counts toward the local spread."""


def spread_excess(plan_P: Any, demo_Ps: Sequence[Any], floor: float = SPREAD_FLOOR,
                  reach: float = SPREAD_REACH) -> float:
    """How far (m) a plan leaves the local spread of the demos it followed (SPEC 7
    fidelity, relative to how widely they spread): the largest of `spread_excesses`. At
    most 0 when every plan point lies within the demos' local spread."""
    return float(np.max(spread_excesses(plan_P, demo_Ps, floor, reach)))


def spread_excesses(plan_P: Any, demo_Ps: Sequence[Any], floor: float = SPREAD_FLOOR,
                    reach: float = SPREAD_REACH) -> np.ndarray:
    """Per plan point (N,), how far (m) it lies outside the local spread of the demos
    (`LocalSpread.excesses`)."""
    return LocalSpread(demo_Ps, floor, reach).excesses(plan_P)


class LocalSpread:
    """The local spread of a set of demonstration paths (`spread_excess`), their k-d
    trees built once for many queries."""

    def __init__(self, demo_Ps: Sequence[Any], floor: float = SPREAD_FLOOR,
                 reach: float = SPREAD_REACH) -> None:
        self.demos = [_as_path(d, what="demonstration") for d in demo_Ps]
        if not self.demos:
            raise MetricsError("spread_excess needs at least one demonstration")
        self.trees = [cKDTree(D) for D in self.demos]
        self.all = cKDTree(np.concatenate(self.demos))
        self.floor, self.reach = float(floor), float(reach)

    def _nearest(self, plan: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per plan point, each demo's nearest point (N, demos, dims) and its distance."""
        near, dist = [], []
        for D, tree in zip(self.demos, self.trees, strict=True):
            d, i = tree.query(plan, k=1)
            near.append(D[i])
            dist.append(d)
        return np.stack(near, axis=1), np.stack(dist, axis=1)

    def _excess(self, Y: np.ndarray, dist: np.ndarray) -> np.ndarray:
        local = dist <= self.reach
        pair = np.linalg.norm(Y[:, :, None] - Y[:, None], axis=3)
        pair = np.where(local[:, :, None] & local[:, None, :], pair, 0.0)
        diam = np.max(pair, axis=(1, 2))
        return np.min(dist, axis=1) - np.maximum(0.5 * diam, self.floor)

    def excesses(self, plan_P: Any) -> np.ndarray:
        """Per plan point (N,), how far (m) it lies outside the local spread of the demos:
        its distance to the nearest demo less half the spread of the demos' nearest
        points to it (the largest distance between two of those within ``reach`` of it),
        at least ``floor``."""
        plan = _as_path(plan_P, what="plan path")
        return self._excess(*self._nearest(plan))

    def nearest_points(self, plan_P: Any) -> np.ndarray:
        """Per plan point (N, dims), the nearest point of any of the demos."""
        plan = _as_path(plan_P, what="plan path")
        return np.asarray(self.all.data)[self.all.query(plan, k=1)[1]]

    def within(self, plan_P: Any, allowed: np.ndarray) -> np.ndarray:
        """Per plan point, whether its `excesses` value is at most ``allowed`` (N,); the
        spread is only measured where the nearest demo lies farther than ``floor +
        allowed``."""
        plan = _as_path(plan_P, what="plan path")
        limit = np.broadcast_to(np.asarray(allowed, dtype=np.float64), (len(plan),))
        ok = self.all.query(plan, k=1)[0] <= self.floor + limit
        far = np.flatnonzero(~ok)
        if far.size == 0:
            return ok
        Y, dist = self._nearest(plan[far])
        # half the spread lies between half and all of the farthest of the local nearest
        # points from the closest one's: only the points between the two bounds need the
        # spread itself
        local = dist <= self.reach
        closest = np.argmin(dist, axis=1)
        ref = Y[np.arange(len(far)), closest]
        radius = np.max(np.where(local, np.linalg.norm(Y - ref[:, None], axis=2), 0.0), axis=1)
        d = dist[np.arange(len(far)), closest]
        lim = limit[far]
        inside = d - np.maximum(0.5 * radius, self.floor) <= lim
        outside = d - np.maximum(radius, self.floor) > lim
        res = inside
        unsure = np.flatnonzero(~inside & ~outside)
        if unsure.size:
            res[unsure] = self._excess(Y[unsure], dist[unsure]) <= lim[unsure]
        ok[far] = res
        return ok


def _json_float(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def path_metrics(P: Any, step: float = DEFAULT_STEP) -> dict[str, Any]:
    """Length and curvature statistics of one path as a JSON-ready dict.

    ``{"length": m, "n_points": N, "curvature_points": K,
    "curvature": {"mean", "median", "p25", "p75", "p90"}}``; a statistic that
    does not exist (fewer than 3 resampled points) is ``None``.
    """
    arr = _as_path(P)
    k = curvature(arr, step)
    return {
        "length": path_length(arr),
        "n_points": int(arr.shape[0]),
        "curvature_points": int(k.size),
        "curvature": {key: _json_float(v) for key, v in curvature_summary(k).items()},
    }


def mean_metrics(per_path: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Mean over paths of the numbers in ``path_metrics`` dicts (``None`` entries skipped)."""
    items = list(per_path)

    def avg(vals: list[float | None]) -> float | None:
        good = [v for v in vals if v is not None]
        return float(np.mean(good)) if good else None

    return {
        "length": avg([m["length"] for m in items]),
        "curvature": {key: avg([m["curvature"][key] for m in items]) for key in STAT_KEYS},
    }


def _reduction(before: float | None, after: float | None) -> float | None:
    if before is None or after is None or before == 0.0:
        return None
    return float(100.0 * (before - after) / before)


def compare_paths(
    demo_Ps: Sequence[Any] | Mapping[str, Any],
    plan_Ps: Sequence[Any] | Mapping[str, Any],
    step: float = DEFAULT_STEP,
) -> dict[str, Any]:
    """Mean length / curvature of demos and plans and the plans' reductions in % (tables 6.2, 6.3).

    Also gives the standard deviation of length (table 6.3) and the worst
    ``fidelity`` of any plan to the demos.
    """
    demos = list(demo_Ps.values()) if isinstance(demo_Ps, Mapping) else list(demo_Ps)
    plans = list(plan_Ps.values()) if isinstance(plan_Ps, Mapping) else list(plan_Ps)
    if not demos or not plans:
        raise MetricsError("comparison needs at least one demonstration and one plan")
    dm = [path_metrics(p, step) for p in demos]
    pm = [path_metrics(p, step) for p in plans]
    d_mean, p_mean = mean_metrics(dm), mean_metrics(pm)
    return {
        "demos": {**d_mean, "length_std": float(np.std([m["length"] for m in dm])), "n": len(dm)},
        "plans": {**p_mean, "length_std": float(np.std([m["length"] for m in pm])), "n": len(pm)},
        "length_reduction_pct": _reduction(d_mean["length"], p_mean["length"]),
        "mean_curvature_reduction_pct": _reduction(
            d_mean["curvature"]["mean"], p_mean["curvature"]["mean"]
        ),
        "fidelity": max(fidelity(p, demos) for p in plans),
    }


def cumulative_histogram(curvatures: Any, bins: int | Any = 200) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative curvature histogram (thesis fig. 6.2).

    Returns ``(x, y)``: ``y[i]`` is the percentage of values ``<= x[i]``.
    ``bins`` is either the number of evenly spaced ``x`` from 0 to the largest
    value, or the ``x`` values themselves (share them between curves to plot
    several on one axis). An empty input gives ``y`` of NaN.
    """
    vals = np.sort(np.asarray(curvatures, dtype=float).ravel())
    if np.ndim(bins) == 0:
        n = int(bins)
        if n < 2:
            raise MetricsError(f"cumulative histogram needs at least 2 bins, got {n}")
        top = float(vals[-1]) if vals.size else 1.0
        x = np.linspace(0.0, top if top > 0.0 else 1.0, n)
    else:
        x = np.asarray(bins, dtype=float).ravel()
    if vals.size == 0:
        return x, np.full(x.shape, math.nan)
    y = 100.0 * np.searchsorted(vals, x, side="right") / vals.size
    return x, y
