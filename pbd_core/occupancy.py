"""Occupancy grid of the demonstrated swept volume and its signed distance field.

Thesis 5.3: every voxel the robot occupied during a demonstration is known to be
free of static obstacles; every other voxel is unknown, i.e. unsafe. Thesis 6.3:
a signed distance field (SDF) stores, for every voxel, the vector to the nearest
safe cell, and the planner uses it to push unsafe poses back into the known-safe
space (through the Jacobian when planning in joint space).

The robot is a set of capsules (segment ``P0``-``P1`` with radius ``r_k``) from
``robot.collision_capsules(Q, links)``; by default the final link and the tool.

Voxel ``(i, j, k)`` has its centre at ``origin + resolution * (i, j, k)``; a point
belongs to the voxel whose centre is nearest (`OccupancyGrid.voxel_index`). Every
distance test is done on exact integer squared voxel distances, so the guarantee
"every demonstrated pose is safe" holds bit for bit, not up to rounding.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np
from scipy.spatial import cKDTree

from pbd_core.distance_transform import clearance_levels, clearance_sq, dilate
from pbd_core.errors import LearningError, ModelError

DEFAULT_RESOLUTION = 0.002
DEFAULT_MARGIN = 3
DEFAULT_MAX_VOXELS = 50_000_000
_EPS = 1e-9
_CHUNK_POINTS = 1 << 18
SEGMENT_STEP = 1.0
"""Largest capsule-end move (voxels) between the poses `segment_safe` tests."""


class CapsuleRobot(Protocol):
    """What the grid needs of a robot (`pbd_core.robot.RobotModel` provides it).

    A robot may also tell, as ``per_pose_capsules_below``, the number of poses below
    which `collision_capsules` computes every pose on its own (so a pose's capsules do
    not depend on the other poses of the call); `OccupancyGrid.check_line` then gets
    the capsules of a line's ends and midpoint in one call.
    """

    lower: np.ndarray
    upper: np.ndarray

    def collision_capsules(
        self, Q: np.ndarray, links: str = "final"
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...


def _sq_threshold(distance: float, resolution: float) -> int:
    """Largest integer squared voxel distance that is within ``distance`` (m)."""
    return math.floor((distance / resolution) ** 2 + _EPS)


def _voxel_float(X: np.ndarray, origin: np.ndarray, resolution: float) -> np.ndarray:
    """Nearest voxel ``rint((X - origin) / resolution)`` of points ``X`` (..., 3), as floats.

    The single rounding rule of the module: marking and every check go through it.
    """
    u = np.subtract(X, origin, dtype=float)
    u /= resolution
    return np.rint(u, out=u)


def _fill_axis_points(P0: np.ndarray, P1: np.ndarray, ts: Sequence[np.ndarray]) -> np.ndarray:
    """Axis samples ``a + t (b - a)`` of capsules (N, K, 3), concatenated over ``k``:
    (N, sum(len(t)), 3)."""
    X = np.empty((len(P0), sum(len(t) for t in ts), 3))
    o = 0
    for k, t in enumerate(ts):
        a = P0[:, k]
        seg = X[:, o : o + len(t)]
        np.multiply(t[None, :, None], (P1[:, k] - a)[:, None, :], out=seg)
        seg += a[:, None, :]
        o += len(t)
    return X


def _axis_voxels(
    P0: np.ndarray, P1: np.ndarray, ts: Sequence[np.ndarray], origin: np.ndarray,
    resolution: float,
) -> np.ndarray:
    """Voxel coordinates (rounded, float32) of every axis sample of capsules
    (N, K, 3), concatenated over ``k``: (N, 3, sum(len(t))).

    The one rule by which the sweep is marked and every pose is checked, so a
    demonstrated pose lands on exactly the voxels it marked. The capsule ends are
    taken to voxel units in float64, the samples ``a + t (b - a)`` in float32
    (exact to ~1e-5 voxel on any grid this module allows).
    """
    A = ((P0 - origin) / resolution).astype(np.float32)
    D = ((P1 - origin) / resolution).astype(np.float32) - A
    U = np.empty((len(P0), 3, sum(len(t) for t in ts)), dtype=np.float32)
    o = 0
    for k, t in enumerate(ts):
        seg = U[:, :, o : o + len(t)]
        np.multiply(D[:, k, :, None], t.astype(np.float32, copy=False), out=seg)
        seg += A[:, k, :, None]
        o += len(t)
    return np.rint(U, out=U)


def _flat_index(U: np.ndarray, strides: np.ndarray, cells: int, offset: float = 0.0) -> np.ndarray:
    """Flat index (intp) ``sum_i U[:, i] strides[i] + offset`` of integral voxel
    coordinates ``U`` (N, 3, S) into an array of ``cells`` voxels (float32
    arithmetic is exact below 2**24)."""
    dtype = np.float32 if U.dtype == np.float32 and cells < (1 << 24) else np.float64
    f = U[:, 2].astype(dtype)
    if offset:
        f += dtype(offset)
    for i in (0, 1):
        f += U[:, i] * dtype(strides[i])
    return f.astype(np.intp)


def _configurations(robot: CapsuleRobot, demo: Any) -> np.ndarray:
    """Joint configurations (N, J) of an array, a `Trajectory` or a `Demonstration`."""
    if hasattr(demo, "configurations"):
        Q = demo.configurations
    elif hasattr(demo, "for_robot"):
        Q = demo.for_robot(robot).positions
    else:
        Q = demo
    Q = np.asarray(Q, dtype=float)
    if Q.ndim == 1:
        Q = Q[None, :]
    if Q.ndim != 2 or len(Q) == 0 or not np.all(np.isfinite(Q)):
        name = getattr(demo, "name", "demonstration")
        raise LearningError(f"{name}: configurations must be a finite, non-empty (N, J) array")
    return Q


def _interpolate(QA: np.ndarray, QB: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses ``QA[s] + j/n[s] (QB[s]-QA[s])`` for ``j = 0..n[s]``, stacked, and the
    segment index of each pose."""
    n = np.maximum(np.asarray(n, dtype=np.int64), 1)
    seg = np.repeat(np.arange(len(n)), n + 1)
    starts = np.concatenate(([0], np.cumsum(n + 1)[:-1]))
    j = np.arange(len(seg)) - np.repeat(starts, n + 1)
    t = (j / n[seg])[:, None]
    Q = QA[seg] + t * (QB[seg] - QA[seg])
    Q[j == n[seg]] = QB[seg[j == n[seg]]]
    return Q, seg


def _interpolate_one(qa: np.ndarray, qb: np.ndarray, n: int) -> np.ndarray:
    """`_interpolate` of the single segment ``qa`` -> ``qb``: poses (n + 1, J)."""
    n = max(n, 1)
    Q = qa + (np.arange(n + 1, dtype=np.int64) / np.int64(n))[:, None] * (qb - qa)
    Q[-1] = qb
    return Q


class OccupancyGrid:
    """Voxels swept by the robot's capsules over the demonstrations (thesis 5.3).

    ``marked`` (bool, shape ``shape``) holds the known-safe voxels. A pose is safe
    iff every voxel its capsules occupy is marked, tested through the clearance
    (squared distance from each voxel centre to the nearest unmarked one):
    capsule ``k`` is safe iff each of its ``samples[k]`` axis samples lands in a
    voxel inside the grid whose clearance exceeds ``radius[k]``. Points outside
    the grid are unsafe.

    The checks read a compact ``uint8`` level per voxel (how many of the capsules'
    squared-radius thresholds its clearance exceeds), padded by one unknown voxel on
    every side so that a point outside the grid needs no separate test; the exact
    clearance (`clearance`) is computed only when asked for.

    Build one with `OccupancyGrid.build` (from a robot and demonstrations) or
    `OccupancyGrid.from_capsules` (from swept capsule segments).
    """

    def __init__(
        self,
        marked: np.ndarray,
        origin: np.ndarray,
        resolution: float,
        radius: np.ndarray,
        samples: np.ndarray,
        *,
        buffer: float,
        links: str = "final",
        level: np.ndarray | None = None,
    ) -> None:
        marked = np.ascontiguousarray(marked, dtype=bool)
        origin = np.asarray(origin, dtype=float).reshape(-1)
        radius = np.asarray(radius, dtype=float).reshape(-1)
        samples = np.asarray(samples, dtype=np.int64).reshape(-1)
        if marked.ndim != 3 or origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ModelError("occupancy grid: marked must be 3-D and origin 3 finite numbers")
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise ModelError(f"occupancy grid: resolution must be > 0 m, got {resolution!r}")
        if radius.shape != samples.shape or len(radius) == 0 or np.any(radius < 0):
            raise ModelError("occupancy grid: radius and samples must be (K,), radius >= 0")
        if np.any(samples < 2):
            raise ModelError("occupancy grid: every capsule needs at least 2 axis samples")
        self.marked = marked
        self.origin = origin
        self.resolution = float(resolution)
        self.radius = radius
        self.samples = samples
        self.buffer = float(buffer)
        self.links = str(links)
        self._radius_list = radius.tolist()
        self._max_length = (self.samples - 1) * 0.5 * self.resolution + 1e-9
        """Longest capsule (m) the axis samples cover (`_capsules` checks the robot's)."""
        self._safe_thr = np.array([_sq_threshold(r, self.resolution) for r in radius])
        self._levels = np.unique(np.concatenate([[0], self._safe_thr])).astype(np.int64)
        if len(self._levels) > 254:
            raise ModelError("occupancy grid: too many distinct capsule radii")
        need = np.searchsorted(self._levels, self._safe_thr).astype(np.uint8)
        self._ts = [np.linspace(0.0, 1.0, int(n)) for n in samples]
        self._ts32 = [t.astype(np.float32) for t in self._ts]
        self._need_s = np.repeat(need, samples)
        self._cap_start = np.concatenate([[0], np.cumsum(samples)])
        if level is None:
            level = clearance_levels(marked, self._levels)
        elif level.shape != marked.shape or level.dtype != np.uint8:
            raise ModelError("occupancy grid: stored clearance levels do not fit the grid")
        self._level = np.ascontiguousarray(level)
        padded = np.zeros(tuple(s + 2 for s in marked.shape), dtype=np.uint8)
        padded[1:-1, 1:-1, 1:-1] = level
        self._level_flat = padded.reshape(-1)
        ps = padded.shape
        self._strides = np.array([ps[1] * ps[2], ps[2], 1], dtype=float)
        self._flat_offset = float(self._strides.sum())
        self._hi = np.array(marked.shape, dtype=float)
        self._hi32 = self._hi.astype(np.float32)
        self._clear: np.ndarray | None = None
        self._sdf: NearestSafeVoxelField | None = None

    # ------------------------------------------------------------------ building

    @classmethod
    def build(
        cls,
        robot: CapsuleRobot | Sequence[CapsuleRobot],
        demonstrations: Iterable[Any],
        *,
        resolution: float = DEFAULT_RESOLUTION,
        buffer: float | None = None,
        links: str = "final",
        margin: int = DEFAULT_MARGIN,
        max_voxels: int = DEFAULT_MAX_VOXELS,
    ) -> OccupancyGrid:
        """Sweep the robot's capsules over every demonstration (thesis 5.3).

        ``demonstrations``: (N, J) joint arrays, `Trajectory` or `Demonstration`
        objects. ``robot`` is one robot for all of them or a sequence with one robot
        per demonstration (e.g. `pbd_core.task_frame.FramedRobot` s, each giving the
        capsules in the task frame of its demonstration). Consecutive samples are
        joined by joint-space interpolation until no capsule end moves more than
        ``resolution / 2`` between poses, so the sweep has no holes (SPEC 4
        "consecutive samples overlap").

        ``buffer`` (m, default one voxel, ``resolution``) is the thesis's
        "conservative buffer around the robot's position that is also considered
        safe to occupy" (5.3): snapping an axis sample to its voxel centre moves it
        by up to ``sqrt(3)/2`` voxel, so without a buffer the marked volume would
        fall short of the surface the robot really swept, and a sub-voxel tool
        (the WAM's 1 mm wand) would mark a one-voxel sheet with gaps between
        demonstrations a few millimetres apart that the teacher's wand spanned.
        One voxel restores the swept volume up to that quantisation and no more.
        ``margin`` voxels of unknown space pad the bounding box; a grid of more
        than ``max_voxels`` voxels raises `LearningError` (coarsen ``resolution``).
        """
        if resolution <= 0 or not math.isfinite(resolution):
            raise LearningError(f"occupancy resolution must be > 0 m, got {resolution!r}")
        step = 0.5 * resolution
        demos = list(demonstrations)
        if hasattr(robot, "collision_capsules"):
            robots: list[CapsuleRobot] = [robot] * len(demos)  # type: ignore[list-item]
        else:
            robots = list(robot)  # type: ignore[arg-type]
            if len(robots) != len(demos):
                raise LearningError(
                    f"{len(robots)} robots given for {len(demos)} demonstrations; give one "
                    "robot, or one per demonstration"
                )
        P0s: list[np.ndarray] = []
        P1s: list[np.ndarray] = []
        radius: np.ndarray | None = None
        for rob, demo in zip(robots, demos, strict=True):
            Q = _configurations(rob, demo)
            P0, P1, radius = cls._densify(rob, Q, step, links)
            P0s.append(P0)
            P1s.append(P1)
        if not P0s or radius is None:
            raise LearningError("occupancy grid needs at least one demonstration")
        return cls.from_capsules(
            np.concatenate(P0s),
            np.concatenate(P1s),
            radius,
            resolution=resolution,
            buffer=buffer,
            links=links,
            margin=margin,
            max_voxels=max_voxels,
        )

    @staticmethod
    def _densify(
        robot: CapsuleRobot, Q: np.ndarray, step: float, links: str
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Capsules of ``Q`` with poses inserted until no capsule end moves > ``step``.

        Only the inserted poses go through forward kinematics again; the given poses
        keep their capsules bit for bit."""
        P0, P1, radius = robot.collision_capsules(Q, links=links)
        for _ in range(6):
            if len(Q) < 2:
                break
            move = np.maximum(
                np.linalg.norm(np.diff(P0, axis=0), axis=2),
                np.linalg.norm(np.diff(P1, axis=0), axis=2),
            ).max(axis=1)
            if move.max() <= step:
                break
            n = np.where(move > step, np.ceil(move / (0.8 * step)), 1).astype(np.int64)
            reps = n - 1
            seg = np.repeat(np.arange(len(n)), reps)
            starts = np.cumsum(reps) - reps
            j = np.arange(len(seg)) - np.repeat(starts, reps) + 1
            t = (j / n[seg])[:, None]
            Qn = Q[seg] + t * (Q[seg + 1] - Q[seg])
            N0, N1, _ = robot.collision_capsules(Qn, links=links)
            at = seg + 1
            Q = np.insert(Q, at, Qn, axis=0)
            P0 = np.insert(P0, at, N0, axis=0)
            P1 = np.insert(P1, at, N1, axis=0)
        return P0, P1, radius

    @classmethod
    def from_capsules(
        cls,
        P0: np.ndarray,
        P1: np.ndarray,
        radius: np.ndarray,
        *,
        resolution: float = DEFAULT_RESOLUTION,
        buffer: float | None = None,
        links: str = "final",
        margin: int = DEFAULT_MARGIN,
        max_voxels: int = DEFAULT_MAX_VOXELS,
    ) -> OccupancyGrid:
        """Mark the voxels swept by capsules ``P0``/``P1`` (M, K, 3), ``radius`` (K,).

        Each capsule axis is sampled every ``resolution / 2`` or closer; the voxels
        hit by the samples of capsule ``k`` are dilated (exact, band-limited EDT) by
        ``radius[k] + buffer``. The poses must already be dense (`build` makes
        them so). See `build` for ``buffer`` (default ``resolution``).
        """
        P0 = np.asarray(P0, dtype=float)
        P1 = np.asarray(P1, dtype=float)
        radius = np.asarray(radius, dtype=float).reshape(-1)
        if P0.shape != P1.shape or P0.ndim != 3 or P0.shape[1:] != (len(radius), 3):
            raise LearningError("capsules must be P0, P1 (M, K, 3) with radius (K,)")
        if len(P0) == 0 or not (np.all(np.isfinite(P0)) and np.all(np.isfinite(P1))):
            raise LearningError("capsule segments must be finite and non-empty")
        buffer = resolution if buffer is None else float(buffer)
        if buffer < 0 or not math.isfinite(buffer):
            raise LearningError(f"occupancy buffer must be >= 0 m, got {buffer!r}")
        if int(margin) < 1:
            raise LearningError(f"occupancy margin must be >= 1 voxel, got {margin!r}")
        length = np.linalg.norm(P1 - P0, axis=2).max(axis=0)
        samples = np.maximum(2, np.ceil(length / (0.5 * resolution)).astype(np.int64) + 1)

        pad = float(radius.max()) + buffer + (int(margin) + 1) * resolution
        lo = np.minimum(P0.min(axis=(0, 1)), P1.min(axis=(0, 1))) - pad
        hi = np.maximum(P0.max(axis=(0, 1)), P1.max(axis=(0, 1))) + pad
        origin = np.floor(lo / resolution) * resolution
        shape = tuple(int(s) for s in np.ceil((hi - origin) / resolution).astype(int) + 1)
        voxels = math.prod(shape)
        if voxels > max_voxels:
            raise LearningError(
                f"occupancy grid of {shape} = {voxels:.3g} voxels at {resolution * 1e3:.3g} mm "
                f"exceeds max_voxels={max_voxels:.3g}; use a coarser resolution"
                + (" or links='final'" if links != "final" else "")
            )
        marked = np.zeros(shape, dtype=bool)
        strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=float)

        # Capsules of equal radius share one axis mask and one distance transform.
        for r in np.unique(radius):
            axis = np.zeros(shape, dtype=bool)
            flat = axis.reshape(-1)
            for k in np.flatnonzero(radius == r):
                t = np.linspace(0.0, 1.0, int(samples[k]))
                per = max(1, _CHUNK_POINTS // len(t))
                for s in range(0, len(P0), per):
                    sl = (slice(s, s + per), slice(k, k + 1))
                    U = _axis_voxels(P0[sl], P1[sl], [t], origin, resolution)
                    flat[_flat_index(U, strides, voxels)] = True
            dilate(axis, _sq_threshold(float(r) + buffer, resolution), marked)
        return cls(marked, origin, resolution, radius, samples, buffer=buffer, links=links)

    # ------------------------------------------------------------------ geometry

    @property
    def shape(self) -> tuple[int, int, int]:
        """Grid shape (nx, ny, nz)."""
        return self.marked.shape  # type: ignore[return-value]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Centres of the first and last voxel (m, base frame)."""
        return self.origin.copy(), self.origin + self.resolution * (np.array(self.shape) - 1)

    def voxel_index(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Voxel ``(..., 3)`` int64 of points ``X`` (..., 3) and whether it is inside."""
        idx = _voxel_float(np.asarray(X, dtype=float), self.origin, self.resolution)
        idx = idx.astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=-1)
        return idx, inside

    def voxel_centers(self, idx: np.ndarray) -> np.ndarray:
        """Centres (..., 3) of voxels ``idx`` (..., 3)."""
        return self.origin + self.resolution * np.asarray(idx, dtype=float)

    def _flat(self, X: np.ndarray) -> np.ndarray:
        """Flat index (...,) into the padded level array of points ``X`` (..., 3);
        points outside the grid land in the unknown padding."""
        u = _voxel_float(X, self.origin, self.resolution)
        np.clip(u, -1.0, self._hi, out=u)
        f = u.reshape(-1, 3) @ self._strides
        f += self._flat_offset
        return f.astype(np.intp).reshape(u.shape[:-1])

    def _level_at(self, X: np.ndarray) -> np.ndarray:
        return self._level_flat.take(self._flat(np.asarray(X, dtype=float)))

    @property
    def _clear_sq(self) -> np.ndarray:
        """Exact squared clearance (int32) of every voxel, computed on first use."""
        if self._clear is None:
            self._clear = clearance_sq(self.marked)
        return self._clear

    def _clearance_at(self, X: np.ndarray) -> np.ndarray:
        """Squared clearance (voxels) at points ``X`` (..., 3); -1 outside the grid."""
        idx, inside = self.voxel_index(X)
        c = np.full(inside.shape, -1, dtype=np.int64)
        i = idx[inside]
        c[inside] = self._clear_sq[i[:, 0], i[:, 1], i[:, 2]]
        return c

    def marked_at(self, X: np.ndarray) -> np.ndarray:
        """Whether the voxel of each point ``X`` (..., 3) is marked (False outside)."""
        return self._level_at(X) > 0

    def clearance(self, X: np.ndarray) -> np.ndarray:
        """Distance (m) from the voxel centre of each point to the nearest unmarked
        voxel centre (0 on unmarked voxels and outside the grid)."""
        c = np.maximum(self._clearance_at(X), 0)
        return np.sqrt(c) * self.resolution

    def points_safe(self, X: np.ndarray, radius: float = 0.0) -> np.ndarray:
        """Whether a ball of ``radius`` around each capsule-axis point ``X`` (..., 3)
        lies in marked voxels (the point-only check of a tool-point planner)."""
        thr = _sq_threshold(float(radius), self.resolution)
        i = int(np.searchsorted(self._levels, thr))
        if i < len(self._levels) and self._levels[i] == thr:
            return self._level_at(X) > i
        return self._clearance_at(X) > thr

    def _allowed(self, k: int) -> np.ndarray:
        """Voxels (bool, grid shape) where capsule ``k``'s axis may lie."""
        return self._level > self._need_s[self._cap_start[k]]

    def axis_samples(self, P0: np.ndarray, P1: np.ndarray) -> list[np.ndarray]:
        """Axis samples of every capsule: list over k of (N, samples[k], 3)."""
        P0, P1 = self._check_capsules(P0, P1)
        X = _fill_axis_points(P0, P1, self._ts)
        c = self._cap_start
        return [X[:, c[k] : c[k + 1]] for k in range(len(self._ts))]

    def _check_capsules(self, P0: np.ndarray, P1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P0, P1 = np.asarray(P0, dtype=float), np.asarray(P1, dtype=float)
        K = len(self.radius)
        if P0.shape != P1.shape or P0.ndim != 3 or P0.shape[1:] != (K, 3):
            raise ModelError(
                f"occupancy grid was built for {K} capsules (links={self.links!r}); "
                f"got capsule arrays of shape {P0.shape}"
            )
        return P0, P1

    def _sample_safe(self, P0: np.ndarray, P1: np.ndarray) -> np.ndarray:
        """Per pose and axis sample, whether the sample is allowed: (M, S) bool."""
        U = _axis_voxels(P0, P1, self._ts32, self.origin, self.resolution)
        np.maximum(U, np.float32(-1.0), out=U)
        np.minimum(U, self._hi32[:, None], out=U)
        f = _flat_index(U, self._strides, len(self._level_flat), self._flat_offset)
        return self._level_flat.take(f) > self._need_s

    def capsules_safe(self, P0: np.ndarray, P1: np.ndarray) -> np.ndarray:
        """Per pose, whether every capsule (M, K, 3) lies in marked voxels: (M,) bool."""
        P0, P1 = self._check_capsules(P0, P1)
        ok = np.ones(len(P0), dtype=bool)
        per = max(1, _CHUNK_POINTS // int(self.samples.sum()))
        for s in range(0, len(P0), per):
            ok[s : s + per] = self._sample_safe(P0[s : s + per], P1[s : s + per]).all(axis=1)
        return ok

    # ------------------------------------------------------------------ robot poses

    def _capsules(self, robot: CapsuleRobot, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        P0, P1, radius = robot.collision_capsules(Q, links=self.links)
        if np.asarray(radius).tolist() != self._radius_list and (
            len(radius) != len(self.radius) or not np.allclose(radius, self.radius)
        ):
            raise ModelError(
                f"robot capsules (radii {np.round(radius, 4).tolist()}) do not match the "
                f"occupancy grid's (radii {np.round(self.radius, 4).tolist()})"
            )
        if len(P0):
            D = P1 - P0
            length = np.sqrt(np.add.reduce(D * D, axis=2)).max(axis=0)
            if np.any(length > self._max_length):
                raise ModelError(
                    "robot capsules are longer than the occupancy grid was built for "
                    "(a different tool_offset?); rebuild the grid for this robot"
                )
        return P0, P1

    def poses_safe(self, robot: CapsuleRobot, Q: np.ndarray) -> np.ndarray:
        """Whether each configuration of ``Q`` (N, J) lies in the known-safe space."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        out = np.ones(len(Q), dtype=bool)
        if len(Q) == 0:
            return out
        per = 1 << 15
        for s in range(0, len(Q), per):
            out[s : s + per] = self.capsules_safe(*self._capsules(robot, Q[s : s + per]))
        return out

    def _pose_counts(
        self,
        A: tuple[np.ndarray, np.ndarray],
        M: tuple[np.ndarray, np.ndarray],
        B: tuple[np.ndarray, np.ndarray],
    ) -> np.ndarray:
        """Intervals per segment so that consecutive capsule ends move at most
        ``SEGMENT_STEP`` voxels, from the arc length through the midpoint capsules."""

        def arc(a: np.ndarray, m: np.ndarray, b: np.ndarray) -> np.ndarray:
            return (np.linalg.norm(m - a, axis=2) + np.linalg.norm(b - m, axis=2)).max(axis=1)

        length = np.maximum(arc(A[0], M[0], B[0]), arc(A[1], M[1], B[1]))
        step = SEGMENT_STEP * self.resolution
        return np.maximum(np.ceil(1.25 * length / step).astype(np.int64), 1)

    def _line_count(self, P0: np.ndarray, P1: np.ndarray) -> int:
        """`_pose_counts` of one segment from the capsules (3, K, 3) of its start,
        midpoint and end."""
        E = np.stack((P0, P1))
        D = E[:, 1:] - E[:, :-1]
        arc = np.sqrt(np.add.reduce(D * D, axis=3)).sum(axis=1)
        return max(math.ceil(1.25 * float(arc.max()) / (SEGMENT_STEP * self.resolution)), 1)

    def _segment_poses(
        self, robot: CapsuleRobot, QA: np.ndarray, QB: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Poses along straight joint-space segments, consecutive capsule ends at most
        ``SEGMENT_STEP`` voxels apart (estimated through the segment midpoints)."""
        n = self._pose_counts(
            self._capsules(robot, QA), self._capsules(robot, 0.5 * (QA + QB)),
            self._capsules(robot, QB),
        )
        return _interpolate(QA, QB, n)

    def path_safe(self, robot: CapsuleRobot, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Safety of a joint path ``Q`` (N, J): its poses (N,) and the straight segments
        between consecutive poses (N - 1,), as `poses_safe` and `segment_safe`."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        segments = (self.segment_safe(robot, Q[:-1], Q[1:]) if len(Q) > 1
                    else np.ones(0, dtype=bool))
        return self.poses_safe(robot, Q), segments

    def segment_safe(self, robot: CapsuleRobot, QA: np.ndarray, QB: np.ndarray) -> np.ndarray:
        """Whether each straight joint-space segment ``QA[s]`` -> ``QB[s]`` (K, J) stays
        in the known-safe space (the SafetyCheck of thesis Alg 5.1): (K,) bool.

        The poses are those of `check_line`; they are tested coarse to fine (shared
        end poses once, then the midpoints, then every 8th, 4th, 2nd pose and the
        rest), and a segment stops being sampled at its first unsafe pose.
        """
        QA = np.atleast_2d(np.asarray(QA, dtype=float))
        QB = np.atleast_2d(np.asarray(QB, dtype=float))
        if QA.shape != QB.shape:
            raise ModelError(f"segment ends differ in shape: {QA.shape} vs {QB.shape}")
        S = len(QA)
        if S == 0:
            return np.ones(0, dtype=bool)
        ends, inv = np.unique(np.concatenate([QA, QB]), axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        E0, E1 = self._capsules(robot, ends)
        end_ok = self.capsules_safe(E0, E1)
        ia, ib = inv[:S], inv[S:]
        ok = end_ok[ia] & end_ok[ib]
        live = np.flatnonzero(ok)
        if len(live) == 0:
            return ok
        M0, M1 = self._capsules(robot, 0.5 * (QA[live] + QB[live]))
        mid_ok = self.capsules_safe(M0, M1)
        ok[live] = mid_ok
        n = self._pose_counts(
            (E0[ia[live]], E1[ia[live]]), (M0, M1), (E0[ib[live]], E1[ib[live]])
        )
        live, n = live[mid_ok], n[mid_ok]
        reps = np.maximum(n - 1, 0)
        seg = np.repeat(live, reps)
        nn = np.repeat(n, reps)
        starts = np.cumsum(reps) - reps
        j = np.arange(len(seg)) - np.repeat(starts, reps) + 1
        keep = 2 * j != nn  # the midpoint is done
        seg, nn, j = seg[keep], nn[keep], j[keep]
        rank = np.full(len(j), 3)
        for r, stride in ((2, 2), (1, 4), (0, 8)):
            rank[j % stride == 0] = r
        for r in range(4):
            sel = np.flatnonzero(rank == r)
            sel = sel[ok[seg[sel]]]
            if len(sel) == 0:
                continue
            s = seg[sel]
            t = (j[sel] / nn[sel])[:, None]
            bad = ~self.poses_safe(robot, QA[s] + t * (QB[s] - QA[s]))
            ok[s[bad]] = False
        return ok

    def check_line(
        self, robot: CapsuleRobot, qa: np.ndarray, qb: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """``CheckLine`` of thesis Alg 6.1: walk the joint-space line ``qa`` -> ``qb``;
        return ``(qb, True)`` if all of it is safe, else the last safe pose before the
        first unsafe one (``qa`` itself if ``qa`` is unsafe) and False."""
        qa = np.asarray(qa, dtype=float).reshape(-1)
        qb = np.asarray(qb, dtype=float).reshape(-1)
        QA, QB = qa[None], qb[None]
        per_pose = int(getattr(robot, "per_pose_capsules_below", 0))
        if per_pose <= 3:
            Q, _ = self._segment_poses(robot, QA, QB)
            ok = self.poses_safe(robot, Q)
        else:
            # Small calls are computed pose by pose: the ends and the midpoint go in one
            # call, then only the inner poses of the line (the same capsules as
            # `_segment_poses` and `poses_safe` compute, fewer robot calls).
            P0, P1 = self._capsules(robot, np.concatenate([QA, 0.5 * (QA + QB), QB]))
            Q = _interpolate_one(qa, qb, self._line_count(P0, P1))
            if len(Q) >= per_pose:
                ok = self.poses_safe(robot, Q)
            else:
                if len(Q) > 2:
                    I0, I1 = self._capsules(robot, Q[1:-1])
                    P0 = np.concatenate([P0[:1], I0, P0[2:]])
                    P1 = np.concatenate([P1[:1], I1, P1[2:]])
                else:
                    P0, P1 = P0[::2], P1[::2]
                ok = self.capsules_safe(P0, P1)
        if ok.all():
            return qb.copy(), True
        first = int(np.argmin(ok))
        return Q[max(first - 1, 0)].copy(), False

    # ------------------------------------------------------------------ SDF, I/O

    def nearest_safe_voxel_field(self) -> NearestSafeVoxelField:
        """The grid's `NearestSafeVoxelField` (cheap: each capsule class's field is built
        on its first query, then cached)."""
        if self._sdf is None:
            self._sdf = NearestSafeVoxelField(self)
        return self._sdf

    def to_arrays(self, prefix: str = "") -> dict[str, np.ndarray]:
        """Plain numpy arrays (for an ``.npz``); `from_arrays` restores the grid."""
        p = prefix
        return {
            f"{p}marked_bits": np.packbits(self.marked.reshape(-1)),
            f"{p}level": self._level.reshape(-1).copy(),
            f"{p}shape": np.array(self.shape, dtype=np.int64),
            f"{p}origin": self.origin.copy(),
            f"{p}resolution": np.array(self.resolution),
            f"{p}radius": self.radius.copy(),
            f"{p}samples": self.samples.copy(),
            f"{p}buffer": np.array(self.buffer),
            f"{p}links": np.array(self.links),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any], prefix: str = "") -> OccupancyGrid:
        """Inverse of `to_arrays`; raises `ModelError` on missing or malformed arrays.

        The clearance levels are recomputed when absent (older files) or when they do
        not match the marked voxels."""
        p = prefix
        try:
            shape = tuple(int(s) for s in np.asarray(arrays[f"{p}shape"]).reshape(-1))
            bits = np.asarray(arrays[f"{p}marked_bits"], dtype=np.uint8)
            n = int(np.prod(shape))
            if len(shape) != 3 or bits.size != (n + 7) // 8:
                raise ModelError(f"occupancy grid: {bits.size} bytes do not fit shape {shape}")
            marked = np.unpackbits(bits, count=n).astype(bool).reshape(shape)
            level = arrays.get(f"{p}level", None)
            if level is not None:
                level = np.asarray(level)
                if level.dtype != np.uint8 or level.size != n:
                    level = None
                else:
                    level = level.reshape(shape)
                    if not np.array_equal(level > 0, marked):
                        level = None
            return cls(
                marked,
                np.asarray(arrays[f"{p}origin"], dtype=float),
                float(np.asarray(arrays[f"{p}resolution"])),
                np.asarray(arrays[f"{p}radius"], dtype=float),
                np.asarray(arrays[f"{p}samples"], dtype=np.int64),
                buffer=float(np.asarray(arrays[f"{p}buffer"])),
                links=str(np.asarray(arrays[f"{p}links"])),
                level=level,
            )
        except KeyError as exc:
            raise ModelError(f"occupancy grid: missing array {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise ModelError(f"occupancy grid: malformed arrays ({exc})") from exc

    def summary(self) -> dict[str, Any]:
        """Shape, resolution, marked voxel count and memory of the grid."""
        lo, hi = self.bounds
        marked = int(np.count_nonzero(self.marked))
        nbytes = self.marked.nbytes + self._level.nbytes + self._level_flat.nbytes
        return {
            "shape": list(self.shape),
            "resolution": self.resolution,
            "buffer": self.buffer,
            "links": self.links,
            "radius": self.radius.tolist(),
            "voxels": int(self.marked.size),
            "marked": marked,
            "marked_fraction": marked / self.marked.size,
            "marked_volume_m3": marked * self.resolution**3,
            "bounds": [lo.tolist(), hi.tolist()],
            "bytes": int(nbytes),
            "sdf_bytes": 0 if self._sdf is None else self._sdf.nbytes,
        }


def _interior(region: np.ndarray) -> np.ndarray:
    """Voxels of ``region`` whose six face neighbours are in it too (one erosion)."""
    inner = region.copy()
    inner[0], inner[-1] = False, False
    inner[:, 0], inner[:, -1] = False, False
    inner[:, :, 0], inner[:, :, -1] = False, False
    for a in range(3):
        lo = tuple(slice(None, -1) if i == a else slice(None) for i in range(3))
        hi = tuple(slice(1, None) if i == a else slice(None) for i in range(3))
        inner[hi] &= region[lo]
        inner[lo] &= region[hi]
    return inner


class NearestSafeVoxelField:
    """Vectors to the nearest safe voxel, per capsule radius: what the thesis calls the
    signed distance field of sec. 6.3, though only its direction and length outside the
    safe space are kept (no sign, nothing inside).

    For a capsule of radius ``r`` a voxel is *allowed* when its clearance exceeds
    ``r`` (the capsule's axis may lie there). The vector of a voxel points to the
    centre of the nearest allowed voxel (exact Euclidean nearest, as the EDT's
    feature transform would give; zero on allowed voxels). It is answered from a
    k-d tree of the allowed region's surface voxels (the nearest allowed voxel of an
    outside voxel always lies on that surface), built for each radius on its first
    query; capsules of equal radius share one tree.
    """

    def __init__(self, grid: OccupancyGrid) -> None:
        self.grid = grid
        radii, self._class = np.unique(grid.radius, return_inverse=True)
        self.radii = radii
        self._class = self._class.reshape(-1)
        self._fields: dict[tuple[int, int], tuple[cKDTree, np.ndarray] | None] = {}
        self._regions: dict[tuple[int, int], np.ndarray] = {}

    def prepare(self) -> NearestSafeVoxelField:
        """Build every radius's field now instead of on first query; returns self."""
        for c in range(len(self.radii)):
            self._field(c)
        return self

    def _field(self, c: int, depth: int = 0) -> tuple[cKDTree, np.ndarray] | None:
        """k-d tree over the surface voxels of capsule class ``c``'s allowed region,
        eroded ``depth`` times (6-connected): the region's interior at that depth."""
        key = (c, depth)
        if key not in self._fields:
            if depth == 0:
                k = int(np.flatnonzero(self._class == c)[0])
                region = self.grid._allowed(k)
            else:
                region = self._region(c, depth)
            inner = _interior(region)
            self._regions[(c, depth + 1)] = inner
            if not region.any():
                self._fields[key] = None
            else:
                surface = np.argwhere(region & ~inner).astype(np.int32)
                tree = cKDTree(surface.astype(float), balanced_tree=False)
                self._fields[key] = (tree, surface)
        return self._fields[key]

    def _region(self, c: int, depth: int) -> np.ndarray:
        """Capsule class ``c``'s allowed region eroded ``depth`` times (6-connected)."""
        if (c, depth) not in self._regions:
            self._field(c, depth - 1)
        return self._regions[(c, depth)]

    @property
    def nbytes(self) -> int:
        """Memory of the fields built so far (surface voxels and k-d tree arrays)."""
        total = sum(r.nbytes for r in self._regions.values())
        for f in self._fields.values():
            if f is not None:
                tree, surface = f
                total += surface.nbytes + tree.data.nbytes + tree.indices.nbytes
        return int(total)

    def _target(self, X: np.ndarray, k: int, depth: int = 0) -> np.ndarray:
        """Per point, the voxel nearest it in capsule ``k``'s allowed region eroded
        ``depth`` times (its own voxel where it lies in that region)."""
        c = int(self._class[k])
        field = self._field(c, depth)
        if field is None:
            raise ModelError(
                f"no voxel of the occupancy grid is deep enough for capsule {k} "
                f"(radius {self.grid.radius[k]:.4g} m)"
            )
        tree, surface = field
        idx, _ = self.grid.voxel_index(X)
        idx = np.clip(idx, 0, np.array(self.grid.shape) - 1)
        region = self.grid._allowed(k) if depth == 0 else self._region(c, depth)
        allowed = region[idx[..., 0], idx[..., 1], idx[..., 2]]
        out = idx.copy()
        far = ~allowed
        if far.any():
            _, i = tree.query(idx[far].astype(float))
            out[far] = surface[i]
        return out

    def correction(self, points: np.ndarray, k: int | None = None) -> np.ndarray:
        """Vectors (N, 3) that move each point onto the centre of the nearest voxel where
        capsule ``k``'s axis may lie (zero where it already may); ``k=None`` takes
        the thinnest capsule (the tool). Points outside the grid are brought in."""
        k = self._default_k(k)
        X = np.asarray(points, dtype=float).reshape(-1, 3)
        vec = self.grid.voxel_centers(self._target(X, k)) - X
        vec[self.grid.points_safe(X, float(self.grid.radius[k]))] = 0.0
        return vec

    def distance(self, points: np.ndarray, k: int | None = None) -> np.ndarray:
        """Distance (m) from each point's voxel to the nearest allowed voxel of capsule
        ``k`` (0 where allowed)."""
        k = self._default_k(k)
        X = np.asarray(points, dtype=float).reshape(-1, 3)
        idx, _ = self.grid.voxel_index(X)
        idx = np.clip(idx, 0, np.array(self.grid.shape) - 1)
        return np.linalg.norm(self._target(X, k) - idx, axis=1) * self.grid.resolution

    def _default_k(self, k: int | None) -> int:
        if k is None:
            return int(np.argmin(self.grid.radius))
        if not 0 <= int(k) < len(self.grid.radius):
            raise ModelError(f"capsule index {k} out of range 0..{len(self.grid.radius) - 1}")
        return int(k)

    def correct_point(
        self, x: np.ndarray, k: int | None = None, *, max_iters: int = 3
    ) -> tuple[np.ndarray, bool]:
        """Move a workspace point into the known-safe space of capsule ``k`` (default
        the tool): ``(x_new, ok)`` (thesis 6.3, workspace planning)."""
        k = self._default_k(k)
        x = np.asarray(x, dtype=float).reshape(3).copy()
        r = float(self.grid.radius[k])
        for _ in range(max_iters):
            if self.grid.points_safe(x[None], r)[0]:
                return x, True
            x = x + self.correction(x[None], k)[0]
        return x, bool(self.grid.points_safe(x[None], r)[0])

    def correct(
        self,
        robot: CapsuleRobot,
        q: np.ndarray,
        *,
        max_iters: int = 20,
        damping: float = 1e-2,
        max_step: float = 0.2,
    ) -> tuple[np.ndarray, bool]:
        """Move an unsafe configuration into the known-safe space (thesis 6.3).

        Each iteration takes the unsafe axis samples of every capsule, asks the SDF
        for the displacement to the centre of the nearest allowed voxel, and solves
        the damped least squares step ``dq = (J^T J + λ² I)^-1 J^T d`` where the rows
        of ``J`` are the Jacobians of those axis points (interpolated between the
        capsule-end Jacobians, central differences of ``collision_capsules``, so any
        capsule on any link is handled). ``dq`` is capped at ``max_step`` rad and
        the result clipped into the joint limits. Returns ``(q_new, ok)``.
        """
        grid = self.grid
        q = np.asarray(q, dtype=float).reshape(-1).copy()
        lower, upper = _joint_limits(robot, q)
        c = grid._cap_start
        for it in range(max_iters + 1):
            P0, P1 = grid._capsules(robot, q[None])
            X = _fill_axis_points(P0, P1, grid._ts)[0]
            safe = grid._sample_safe(P0, P1)[0]
            if safe.all():
                return q, True
            if it == max_iters:
                break
            pulls = []
            for k in range(len(grid._ts)):
                u = ~safe[c[k] : c[k + 1]]
                pulls.append((u, self.correction(X[c[k] : c[k + 1]][u], k)))
            q = np.clip(q + self._dls_step(robot, q, pulls, damping, max_step), lower, upper)
        return q, False

    def centre(
        self,
        robot: CapsuleRobot,
        q: np.ndarray,
        *,
        depth: int = 1,
        max_iters: int = 3,
        damping: float = 0.1,
        reach: float = 2.0,
        max_move: float = math.inf,
    ) -> np.ndarray:
        """A safe configuration moved off the boundary of the known-safe space.

        The SDF's correction (`correct`) puts a capsule on the outermost voxels where it
        may lie, so a plan corrected there rides the boundary of the swept space, and a
        voxel-sized step of that boundary blocks every straight line onward. Here the
        axis samples on the boundary are pulled toward the nearest voxel of the
        allowed region eroded ``depth`` times (samples more than ``reach`` voxels from
        it are left alone: that capsule has no interior there), the samples inside
        held, by the damped least squares step of `correct`, for at most ``max_iters``
        steps, each kept only while the pose stays safe, and never farther than
        ``max_move`` (rad, Euclidean) from ``q``. Returns ``q`` itself when it is unsafe
        or already inside.
        """
        grid = self.grid
        q = np.asarray(q, dtype=float).reshape(-1).copy()
        q_from = q.copy()
        lower, upper = _joint_limits(robot, q)
        c = grid._cap_start
        far = (reach * grid.resolution) ** 2
        for _ in range(max_iters):
            P0, P1 = grid._capsules(robot, q[None])
            if not grid._sample_safe(P0, P1)[0].all():
                break
            X = _fill_axis_points(P0, P1, grid._ts)[0]
            pulls = []
            for k in range(len(grid._ts)):
                Xk = X[c[k] : c[k + 1]]
                d = grid.voxel_centers(self._target(Xk, k, depth)) - Xk
                d2 = np.einsum("ij,ij->i", d, d)
                d[d2 > far] = 0.0
                d[np.abs(d).max(axis=1) <= 0.5 * grid.resolution] = 0.0  # inside already
                pulls.append((np.ones(len(Xk), dtype=bool), d))
            if not any(np.any(v) for _, v in pulls):
                break
            trial = np.clip(q + self._dls_step(robot, q, pulls, damping, 0.2), lower, upper)
            moved = float(np.linalg.norm(trial - q_from))
            if moved > max_move:
                trial = np.clip(q_from + (trial - q_from) * (max_move / moved), lower, upper)
            if np.array_equal(trial, q) or not grid.poses_safe(robot, trial[None])[0]:
                break
            q = trial
        return q

    def _dls_step(
        self,
        robot: CapsuleRobot,
        q: np.ndarray,
        pulls: Sequence[tuple[np.ndarray, np.ndarray]],
        damping: float,
        max_step: float,
    ) -> np.ndarray:
        """The damped least squares joint step moving the axis samples ``pulls[k][0]``
        (bool over capsule ``k``'s samples) of each capsule by ``pulls[k][1]``."""
        grid = self.grid
        J_n = len(q)
        eps = 1e-6
        Qd = np.concatenate([q + eps * np.eye(J_n), q - eps * np.eye(J_n)])
        D0, D1 = grid._capsules(robot, Qd)
        JP0 = np.moveaxis((D0[:J_n] - D0[J_n:]) / (2 * eps), 0, -1)  # (K, 3, J)
        JP1 = np.moveaxis((D1[:J_n] - D1[J_n:]) / (2 * eps), 0, -1)
        rows, rhs = [], []
        for k, (sel, vec) in enumerate(pulls):
            if not sel.any():
                continue
            t = grid._ts[k][sel][:, None, None]
            rows.append(((1.0 - t) * JP0[k] + t * JP1[k]).reshape(-1, J_n))
            rhs.append(vec.reshape(-1))
        J = np.concatenate(rows)
        d = np.concatenate(rhs)
        w = 1.0 / math.sqrt(len(d) / 3)
        J, d = w * J, w * d
        dq = np.linalg.solve(J.T @ J + damping**2 * np.eye(J_n), J.T @ d)
        norm = float(np.linalg.norm(dq))
        if norm > max_step:
            dq *= max_step / norm
        return dq


def _joint_limits(robot: CapsuleRobot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lower = np.asarray(getattr(robot, "lower", np.full(q.shape, -np.inf)), dtype=float)
    upper = np.asarray(getattr(robot, "upper", np.full(q.shape, np.inf)), dtype=float)
    return lower, upper


def build_grid(
    robot: CapsuleRobot,
    demonstrations: Sequence[Any],
    **options: Any,
) -> tuple[OccupancyGrid, NearestSafeVoxelField]:
    """`OccupancyGrid.build` followed by its `NearestSafeVoxelField`."""
    grid = OccupancyGrid.build(robot, demonstrations, **options)
    return grid, grid.nearest_safe_voxel_field()
