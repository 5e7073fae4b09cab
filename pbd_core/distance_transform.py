"""Exact squared Euclidean distances on voxel grids, computed only within a band: how
far each voxel lies from the nearest feature voxel when that is at most a cap (the
capsule radii of the occupancy grid, `pbd_core.occupancy`), by separable min-plus passes
along the three axes (Felzenszwalb and Huttenlocher, "Distance transforms of sampled
functions", Theory of Computing 8, 2012, restricted to the band), checked against
`scipy.ndimage.distance_transform_edt` where the band is the whole grid."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from pbd_core.errors import ModelError

SLAB = 8
"""Voxels along axis 0 per slab of the band distance transform's axis 1 and 2 passes."""


def _isqrt_reach(cap: int) -> int:
    """Largest offset ``o`` with ``o * o <= cap``."""
    return math.isqrt(max(int(cap), 0))


def _min_plus(
    g: np.ndarray, out: np.ndarray, tmp: np.ndarray, axis: int, reach: int, big: int
) -> None:
    """``out = min(big, min_{|o| <= reach} g[.. x + o ..] + o²)`` along ``axis`` (``out``
    and ``tmp`` have the shape and dtype of ``g``; the sums must not overflow)."""
    m = g.shape[axis]
    out[...] = g
    for o in range(1, min(reach, m - 1) + 1):
        o2 = g.dtype.type(o * o)
        hi = tuple(slice(o, None) if i == axis else slice(None) for i in range(g.ndim))
        lo = tuple(slice(None, m - o) if i == axis else slice(None) for i in range(g.ndim))
        t = tmp[lo]
        np.add(g[lo], o2, out=t)
        np.minimum(out[hi], t, out=out[hi])
        np.add(g[hi], o2, out=t)
        np.minimum(out[lo], t, out=out[lo])
    np.minimum(out, g.dtype.type(big), out=out)


def band_sq_dist(
    features: np.ndarray, cap: int, need: np.ndarray | None = None
) -> np.ndarray:
    """Exact squared voxel distance from every voxel to the nearest ``True`` voxel,
    saturated at ``cap + 1`` (so exact wherever it is ``<= cap``); unsigned integers.

    The squared Euclidean distance is separable (min over axis 0, then 1, then 2 of
    ``offset² + partial``); offsets beyond ``isqrt(cap)`` cannot reach ``cap``, so
    each pass is a short min-plus sweep (in ``uint8`` when ``2 cap + 1 <= 255``)
    instead of a full distance transform. The passes along axes 1 and 2 run on slabs
    of `SLAB` voxels along axis 0, each on the bounding box, grown by the reach, of
    the slab's voxels with a feature within reach along axis 0 (or, given ``need``,
    of its ``need`` voxels). Outside the boxes the result is the axis-0 pass: 0 on
    the features, ``cap + 1`` where no feature is within reach, and with ``need``
    at least the exact value elsewhere (exact on ``need`` and on the features).
    """
    cap = int(cap)
    big = cap + 1
    if 2 * cap + 1 <= np.iinfo(np.uint8).max:
        dtype: type = np.uint8
    elif big < np.iinfo(np.uint16).max // 2:
        dtype = np.uint16
    else:
        _, d2 = _nearest_feature(features)
        return np.minimum(d2, big).astype(np.uint16)
    reach = _isqrt_reach(cap)
    g0 = np.where(features, dtype(0), dtype(big))
    g = np.empty_like(g0)
    _min_plus(g0, g, g0.copy(), 0, reach, big)
    del g0
    out = g.copy()
    _, ny, nz = g.shape
    for s in range(0, g.shape[0], SLAB):
        sub = g[s : s + SLAB]
        active = sub < big if need is None else need[s : s + SLAB]
        ys = np.flatnonzero(active.any(axis=(0, 2)))
        if len(ys) == 0:
            continue
        zs = np.flatnonzero(active.any(axis=(0, 1)))
        box = (
            slice(None),
            slice(max(int(ys[0]) - reach, 0), min(int(ys[-1]) + reach + 1, ny)),
            slice(max(int(zs[0]) - reach, 0), min(int(zs[-1]) + reach + 1, nz)),
        )
        a = np.ascontiguousarray(sub[box])
        b = np.empty_like(a)
        tmp = np.empty_like(a)
        _min_plus(a, b, tmp, 1, reach, big)
        # the axis-2 pass on a transposed copy: shifts along a non-innermost axis run on
        # long contiguous rows (2-3x faster than along the innermost one)
        bt = np.ascontiguousarray(b.transpose(0, 2, 1))
        at = np.empty_like(bt)
        _min_plus(bt, at, tmp.reshape(bt.shape), 1, reach, big)
        out[s : s + SLAB][box] = at.transpose(0, 2, 1)
    return out


def _crop(features: np.ndarray, reach: int) -> tuple[slice, slice, slice] | None:
    """Bounding box of ``features`` grown by ``reach`` voxels (None if empty)."""
    cells = [np.flatnonzero(features.any(axis=tuple(j for j in range(3) if j != a)))
             for a in range(3)]
    if any(len(c) == 0 for c in cells):
        return None
    return tuple(  # type: ignore[return-value]
        slice(max(int(c[0]) - reach, 0), min(int(c[-1]) + reach + 1, features.shape[a]))
        for a, c in enumerate(cells)
    )


def _nearest_feature(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For every voxel the index of the nearest ``True`` voxel and the exact squared
    distance to it in voxels (int32), from `scipy.ndimage.distance_transform_edt`."""
    idx = ndimage.distance_transform_edt(~features, return_distances=False, return_indices=True)
    d2 = np.zeros(features.shape, dtype=np.int32)
    for a in range(features.ndim):
        shape = [1] * features.ndim
        shape[a] = features.shape[a]
        diff = idx[a] - np.arange(features.shape[a], dtype=np.int32).reshape(shape)
        d2 += diff * diff
    return idx, d2


def dilate(features: np.ndarray, thr: int, out: np.ndarray) -> None:
    """Set ``out`` on every voxel within squared voxel distance ``thr`` of a feature
    (exact, on the features' bounding box)."""
    crop = _crop(features, _isqrt_reach(thr) + 1)
    if crop is None:
        return
    out[crop] |= band_sq_dist(features[crop], thr) <= thr


def clearance_sq(marked: np.ndarray) -> np.ndarray:
    """Squared voxel distance (int32) from every voxel centre to the nearest unmarked
    voxel centre; 0 on unmarked voxels."""
    if marked.all():
        raise ModelError("occupancy grid has no unmarked voxel; its border must be unknown space")
    _, d2 = _nearest_feature(~marked)
    return d2


def clearance_levels(marked: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Per voxel, how many of the sorted squared thresholds ``levels`` its squared
    clearance exceeds (uint8); the band EDT only has to reach ``levels[-1]``."""
    if marked.all():
        raise ModelError("occupancy grid has no unmarked voxel; its border must be unknown space")
    out = np.zeros(marked.shape, dtype=np.uint8)
    cap = int(levels[-1])
    crop = _crop(marked, _isqrt_reach(cap) + 1)
    if crop is None:
        return out
    d2 = band_sq_dist(~marked[crop], cap, need=marked[crop])
    view = out[crop]
    for lv in levels:
        view += d2 > lv
    return out
