"""Demonstrations and their resampling at uniform arc length (thesis sec. 4.2).

A :class:`Demonstration` holds the raw joint samples of one kinesthetic
demonstration, validated: finite positions, strictly increasing stamps,
unique joint names. :func:`resample` turns it into a :class:`Trajectory`,
the sequence of points at a regular distance ``d_u`` along the path in the
planning space that the neighbor graph and the planner work on.

Joint-space ``d_u`` default (SPEC 4): :func:`comparable_joint_d_u` returns
``workspace_d_u`` times the median, over the demonstrations, of the ratio of
joint-space arc length (rad) to tool-point arc length (m), so a joint-space
resampling yields about as many points as a workspace resampling at 5 mm.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal, Protocol

import numpy as np

from pbd_core.errors import DemonstrationError, PbdError

SPACES: tuple[str, ...] = ("joint", "workspace")
MIN_MOTION: float = 2e-3
"""A demo whose median-filtered configuration never gets further than this (rad) from its
first filtered sample is rejected as one that never moved. One WAM encoder count is
1.6e-4 rad on j5/j6 (4096-count encoders behind their 1:9.48 cable drives); 2e-3 rad is about 12
counts, some 2 mm at the tool with a 1 m lever, well under one 5 mm ``d_u``, while a
still arm's +-1 count noise stays under sqrt(7) * 2 counts = 8.5e-4 rad after filtering."""
MOTION_FILTER_S: float = 0.05
"""Width (s) of the blocks whose median removes encoder-level noise before the motion
check (25 samples at 500 Hz); sparser or fewer samples are filtered over fewer (at least
5 blocks), down to none."""
SKIP_SHARE: float = 0.01
"""Largest share of a demo's samples (or messages) that may be unusable and be dropped
as strays (at least one always may); more is refused: not a recording with a few stray
samples."""
SKIP_RUN: float = 0.1
"""Longest run (s) of consecutive unusable samples dropped as strays; a longer one is a
hole in the demonstration and is refused."""
LIMIT_TOLERANCE: float = 0.02
"""Largest excursion (rad) beyond a joint limit taken as the limit itself (clipped to
it, and noted): encoder offsets and calibration put an arm resting at its stop a few
mrad past the model's limit. Further is a position the arm cannot have been in."""
MAX_POINTS: int = 200_000
"""Most points one demonstration is resampled to (a far too small ``d_u`` is refused
before memory runs out)."""


class KinematicModel(Protocol):
    """What resampling needs from a robot (``pbd_core.robot.RobotModel`` provides it)."""

    @property
    def joint_names(self) -> tuple[str, ...]: ...

    def tool_positions(self, Q: np.ndarray) -> np.ndarray: ...


class LimitedModel(KinematicModel, Protocol):
    """A robot with joint limits (``RobotModel``): ``lower``, ``upper`` (J,) rad."""

    name: str
    lower: np.ndarray
    upper: np.ndarray


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def _label(name: str, source: str) -> str:
    return f"demonstration {name!r}" + (f" ({source})" if source else "")


@dataclass(frozen=True)
class Demonstration:
    """Raw joint samples of one demonstration.

    ``stamps`` (N,) are seconds, strictly increasing; ``positions`` (N, J) are
    radians, columns follow ``joint_names``. ``source`` is the file the samples came
    from, ``notes`` records what loading repaired. Build from untrusted data with
    :meth:`from_samples`, which repairs what it can and explains what it cannot.
    """

    name: str
    joint_names: tuple[str, ...]
    stamps: np.ndarray
    positions: np.ndarray
    source: str = ""
    notes: tuple[str, ...] = field(default=())
    task_frame: np.ndarray | None = None
    """Pose (4x4, ``base_T_task``) of the task frame while the demo was recorded (the
    robust mean of the ``/pbd/task_frame`` detections), or None: taken in the base frame."""
    task_frame_id: str = ""
    """The frame the task-frame poses were given in (their ``header.frame_id``); "" when
    unnamed, which is taken as the robot's base frame."""

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.joint_names)
        stamps = _frozen(np.asarray(self.stamps, dtype=np.float64).reshape(-1))
        positions = _frozen(np.asarray(self.positions, dtype=np.float64))
        object.__setattr__(self, "joint_names", names)
        object.__setattr__(self, "stamps", stamps)
        object.__setattr__(self, "positions", positions)
        object.__setattr__(self, "notes", tuple(self.notes))
        where = _label(self.name, self.source)
        if self.task_frame is not None:
            from pbd_core.task_frame import check_transform

            try:
                frame = check_transform(self.task_frame, "task frame")
            except PbdError as exc:
                raise DemonstrationError(f"{where}: {exc}") from None
            object.__setattr__(self, "task_frame", _frozen(frame))
        _check_joint_names(names, where)
        _check_samples(stamps, positions, names, where)
        if np.any(np.diff(stamps) <= 0.0):
            i = int(np.flatnonzero(np.diff(stamps) <= 0.0)[0])
            raise DemonstrationError(
                f"{where}: stamps are not strictly increasing (sample {i + 1} at "
                f"{stamps[i + 1]:.9f} s follows {stamps[i]:.9f} s); load it with "
                "Demonstration.from_samples to repair"
            )

    @classmethod
    def from_samples(
        cls,
        name: str,
        joint_names: Sequence[str],
        stamps: np.ndarray | Sequence[float],
        positions: np.ndarray | Sequence[Sequence[float]],
        *,
        source: str = "",
        reorder: bool = False,
        notes: Iterable[str] = (),
        task_frame: np.ndarray | None = None,
        task_frame_id: str = "",
    ) -> Demonstration:
        """Validate and repair raw samples.

        Exactly duplicated stamps: later duplicates are dropped (noted). Stamps going
        backwards: an error saying how many and where, unless ``reorder`` (then a stable
        sort by stamp, noted). NaN/inf positions, fewer than 2 samples, duplicated joint
        names, or no motion (:func:`motion_excursion` under ``MIN_MOTION`` rad):
        :class:`DemonstrationError` naming the source. ``task_frame`` (4x4) is
        the task frame's pose at recording time, if one was localised.
        """
        where = _label(name, source)
        names = tuple(str(n) for n in joint_names)
        _check_joint_names(names, where)
        t = np.asarray(stamps, dtype=np.float64).reshape(-1)
        Q = np.asarray(positions, dtype=np.float64)
        if Q.ndim == 1 and len(names) == 1:
            Q = Q.reshape(-1, 1)
        _check_samples(t, Q, names, where)
        out_notes = list(notes)

        back = np.flatnonzero(np.diff(t) < 0.0)
        if back.size:
            if not reorder:
                i = int(back[0])
                raise DemonstrationError(
                    f"{where}: stamps go backwards {back.size} time(s); first at sample "
                    f"{i + 1} ({t[i + 1]:.9f} s after {t[i]:.9f} s); "
                    "pass reorder=True (pbd learn/report --reorder) to sort the samples "
                    "by stamp"
                )
            order = np.argsort(t, kind="stable")
            t, Q = t[order], Q[order]
            out_notes.append(f"reordered {t.size} samples by stamp ({back.size} backward step(s))")

        dup = np.flatnonzero(np.diff(t) == 0.0) + 1
        if dup.size:
            first = float(t[dup[0]])
            keep = np.ones(t.size, dtype=bool)
            keep[dup] = False
            t, Q = t[keep], Q[keep]
            out_notes.append(
                f"dropped {dup.size} sample(s) repeating the previous stamp "
                f"(first at {first:.9f} s)"
            )
            if t.size < 2:
                raise DemonstrationError(
                    f"{where}: {t.size} sample(s) left after dropping duplicated stamps; "
                    "a demonstration needs at least 2"
                )

        excursion = motion_excursion(t, Q)
        if excursion < MIN_MOTION:
            raise DemonstrationError(
                f"{where}: the arm never moves (largest distance from the first sample, "
                f"encoder noise filtered out, {excursion:.3g} rad < {MIN_MOTION:g} rad)"
            )
        return cls(name, names, t, Q, source=source, notes=tuple(out_notes),
                   task_frame=task_frame, task_frame_id=task_frame_id)

    @property
    def duration(self) -> float:
        """Seconds from the first to the last sample."""
        return float(self.stamps[-1] - self.stamps[0])

    def __len__(self) -> int:
        return int(self.stamps.size)

    def for_joints(self, joint_names: Sequence[str]) -> Demonstration:
        """A copy whose columns follow ``joint_names``; other joints are dropped.

        Raises :class:`DemonstrationError` listing the joints the demo lacks.
        """
        wanted = tuple(joint_names)
        index = {n: i for i, n in enumerate(self.joint_names)}
        missing = [n for n in wanted if n not in index]
        if missing:
            raise DemonstrationError(
                f"{_label(self.name, self.source)}: missing joint(s) {', '.join(missing)} "
                f"(it has {', '.join(self.joint_names)})"
            )
        if wanted == self.joint_names:
            return self
        cols = [index[n] for n in wanted]
        return replace(self, joint_names=wanted, positions=self.positions[:, cols])

    def for_robot(self, robot: KinematicModel) -> Demonstration:
        """A copy whose columns follow ``robot.joint_names`` (see :meth:`for_joints`); a
        demo of another robot raises :class:`DemonstrationError` naming both robots
        (``robot.mismatch``, where the robot has it)."""
        mismatch = getattr(robot, "mismatch", None)
        why = mismatch(self.joint_names) if mismatch is not None else ""
        if why:
            raise DemonstrationError(f"{_label(self.name, self.source)}: {why}")
        return self.for_joints(robot.joint_names)


@dataclass(frozen=True)
class Trajectory:
    """A demonstration resampled at uniform arc length ``d_u`` in the planning space.

    ``points`` (M, D) are in the planning space (D = J for ``joint``, 3 for
    ``workspace``), ``configurations`` (M, J) follow the robot's joint order,
    ``tool_positions`` (M, 3) are the forward kinematics of ``configurations``,
    ``times`` (M,) are seconds from the demonstration's first sample.
    """

    name: str
    space: str
    d_u: float
    points: np.ndarray
    configurations: np.ndarray
    tool_positions: np.ndarray
    times: np.ndarray

    def __post_init__(self) -> None:
        if self.space not in SPACES:
            raise DemonstrationError(
                f"trajectory {self.name!r}: unknown space {self.space!r} "
                f"(use one of {', '.join(SPACES)})"
            )
        for attr in ("points", "configurations", "tool_positions", "times"):
            object.__setattr__(self, attr, _frozen(getattr(self, attr)))
        m = self.times.shape[0]
        if not (
            self.points.ndim == 2
            and self.configurations.ndim == 2
            and self.tool_positions.shape == (m, 3)
            and self.points.shape[0] == m
            and self.configurations.shape[0] == m
        ):
            raise DemonstrationError(
                f"trajectory {self.name!r}: inconsistent shapes points {self.points.shape}, "
                f"configurations {self.configurations.shape}, tool_positions "
                f"{self.tool_positions.shape}, times {self.times.shape}"
            )

    def __len__(self) -> int:
        return int(self.times.shape[0])


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[(start, stop), ...]``: the runs of consecutive True entries of ``mask`` (``stop``
    exclusive)."""
    edges = np.flatnonzero(np.diff(np.concatenate(([0], np.asarray(mask, np.int8), [0]))))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def longest_run(mask: np.ndarray, t: np.ndarray) -> float:
    """Longest stretch of ``t`` (its last minus first entry) over consecutive True entries
    of ``mask``; 0 when none."""
    runs = true_runs(mask)
    if not runs:
        return 0.0
    return float(max(t[b - 1] - t[a] for a, b in runs))


def beyond_limits(Q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """(N, J) how far (rad) each value of ``Q`` lies beyond its joint's limits (0 inside)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return np.maximum(np.maximum(Q - upper, lower - Q), 0.0)


def limit_text(name: str, value: float, excess: float, lower: float, upper: float) -> str:
    """"joint j4 is 20 rad, 16.9 rad beyond its upper limit 3.1 rad"."""
    side, limit = ("upper", upper) if value > upper else ("lower", lower)
    return (f"joint {name} is {value:.6g} rad, {excess:.4g} rad beyond its {side} limit "
            f"{limit:.4g} rad")


def within_limits(demo: Demonstration, robot: LimitedModel) -> Demonstration:
    """``demo`` (columns in ``robot``'s joint order) inside ``robot``'s joint limits.

    Values at most `LIMIT_TOLERANCE` beyond a limit are clipped to it; samples further
    beyond are positions the arm cannot have been in: isolated ones (at most `SKIP_SHARE`
    of the samples, no run longer than `SKIP_RUN` s) are dropped, more is a
    :class:`DemonstrationError` naming the demo, its file, the joint, the sample, its time
    and how far (a recording of another robot, in degrees, or with another joint order).
    Each repair is a note saying which joint, how far and where.
    """
    demo = demo.for_robot(robot)
    Q, t = demo.positions, demo.stamps
    lower = np.asarray(robot.lower, dtype=np.float64)
    upper = np.asarray(robot.upper, dtype=np.float64)
    excess = beyond_limits(Q, lower, upper)
    if not excess.any():
        return demo
    names = demo.joint_names
    where = _label(demo.name, demo.source)

    def at(k: int, j: int) -> str:
        return (f"{limit_text(names[j], float(Q[k, j]), float(excess[k, j]), lower[j], upper[j])}"
                f" at sample {k} (t = {t[k] - t[0]:.3f} s)")

    notes = list(demo.notes)
    far = (excess > LIMIT_TOLERANCE).any(axis=1)
    keep = np.ones(len(t), dtype=bool)
    if far.any():
        k0 = int(np.argmax(far))
        first = at(k0, int(np.argmax(excess[k0])))
        n_far = int(far.sum())
        allowed = max(1, int(SKIP_SHARE * len(t)))
        if n_far > allowed or longest_run(far, t) > SKIP_RUN or len(t) - n_far < 2:
            k, j = np.unravel_index(int(np.argmax(excess)), excess.shape)
            raise DemonstrationError(
                f"{where}: {first}; {n_far} of {len(t)} samples lie beyond the "
                f"{robot.name}'s joint limits (most: {at(int(k), int(j))}); is it a recording "
                f"of another robot, in degrees, or with the joints in another order?")
        keep = ~far
        notes.append(f"dropped {n_far} sample(s) beyond the {robot.name}'s joint limits "
                     f"(first: {first})")
    near = (excess > 0.0) & keep[:, None]
    if near.any():
        for j in np.flatnonzero(near.any(axis=0)):
            ks = np.flatnonzero(near[:, j])
            most = float(excess[ks, j].max())
            notes.append(f"clipped joint {names[j]} into its limits at {ks.size} sample(s), at "
                         f"most {most:.3g} rad beyond (first: {at(int(ks[0]), int(j))})")
    Q = np.clip(Q[keep], lower, upper)
    return replace(demo, stamps=t[keep], positions=Q, notes=tuple(notes))


def motion_excursion(stamps: np.ndarray, positions: np.ndarray) -> float:
    """Largest distance (rad) of the configuration from its start, after medians over
    blocks of ``MOTION_FILTER_S`` remove encoder-level noise (a still arm scores ~0)."""
    t = np.asarray(stamps, dtype=np.float64)
    Q = np.asarray(positions, dtype=np.float64)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    width = int(MOTION_FILTER_S / dt) if dt > 0.0 else 1
    width = max(1, min(width, Q.shape[0] // 5))  # at least 5 blocks
    with np.errstate(all="ignore"):  # huge values overflow; the result is then inf
        if width > 1:  # medians of consecutive blocks of ``width`` samples
            m = Q.shape[0] // width
            Q = np.median(Q[: m * width].reshape(m, width, Q.shape[1]), axis=1)
        d = np.linalg.norm(Q - Q[0], axis=1)
    return float(np.max(d)) if np.all(np.isfinite(d)) else float("inf")


def _check_joint_names(names: tuple[str, ...], where: str) -> None:
    if not names:
        raise DemonstrationError(f"{where}: no joint names")
    if len(set(names)) != len(names):
        seen: set[str] = set()
        dups = sorted({n for n in names if n in seen or seen.add(n)})
        raise DemonstrationError(f"{where}: duplicated joint name(s) {', '.join(dups)}")


def _check_samples(t: np.ndarray, Q: np.ndarray, names: Sequence[str], where: str) -> None:
    """Raise `DemonstrationError` unless stamps ``t`` (N,) and positions ``Q`` (N, J) fit
    ``names``, hold at least 2 samples and are finite."""
    if Q.ndim != 2 or Q.shape != (t.size, len(names)):
        raise DemonstrationError(
            f"{where}: positions have shape {Q.shape}, expected ({t.size}, {len(names)}) "
            f"for {t.size} stamps and {len(names)} joints"
        )
    if t.size < 2:
        raise DemonstrationError(f"{where}: {t.size} sample(s); a demonstration needs at least 2")
    if not np.all(np.isfinite(t)):
        i = int(np.flatnonzero(~np.isfinite(t))[0])
        raise DemonstrationError(f"{where}: stamp of sample {i} is {t[i]}")
    _check_finite(Q, names, where)


def _check_finite(Q: np.ndarray, names: tuple[str, ...], where: str) -> None:
    bad = ~np.isfinite(Q)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise DemonstrationError(
            f"{where}: joint {names[j]} is {Q[i, j]} at sample {int(i)} "
            f"({int(bad.sum())} non-finite value(s) in all)"
        )


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length (M,) along the polyline through ``points`` (M, D), from 0."""
    P = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(seg)))


def _space_points(Q: np.ndarray, robot: KinematicModel, space: str) -> np.ndarray:
    if space == "joint":
        return Q
    if space == "workspace":
        return np.asarray(robot.tool_positions(Q), dtype=np.float64)
    raise DemonstrationError(f"unknown space {space!r} (use one of {', '.join(SPACES)})")


def resample(
    demo: Demonstration,
    robot: KinematicModel,
    *,
    space: Literal["joint", "workspace"] | str = "joint",
    d_u: float,
) -> Trajectory:
    """Resample ``demo`` at uniform arc length ``d_u`` in ``space`` (thesis sec. 4.2).

    The polyline through the samples in the planning space (joint: configurations in
    ``robot.joint_names`` order; workspace: tool points) is cut at arc lengths
    0, d_u, 2 d_u, ... and its end; configurations and times are linearly interpolated
    at the same arc-length parameters. The first and last samples are kept, so the last
    segment may be shorter than ``d_u`` (or up to 1e-9 d_u longer, where the remainder
    would be a vanishing segment). Zero-length steps (pauses) are skipped.
    """
    if space not in SPACES:
        raise DemonstrationError(f"unknown space {space!r} (use one of {', '.join(SPACES)})")
    if not (np.isfinite(d_u) and d_u > 0.0):
        raise DemonstrationError(f"d_u must be a positive length, got {d_u!r}")
    demo = demo.for_robot(robot)
    Q = demo.positions
    t = demo.stamps - demo.stamps[0]
    P = _space_points(Q, robot, space)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    keep = np.concatenate(([True], seg > 0.0))
    Q, t, P = Q[keep], t[keep], P[keep]
    s = np.concatenate(([0.0], np.cumsum(seg[seg > 0.0])))
    total = float(s[-1])
    if total <= 0.0:
        raise DemonstrationError(
            f"{_label(demo.name, demo.source)}: no motion in {space} space to resample"
        )
    if total / d_u > MAX_POINTS:
        raise DemonstrationError(
            f"{_label(demo.name, demo.source)}: d_u = {d_u:.4g} cuts its {total:.4g} long "
            f"{space} path into {total / d_u:.3g} points, more than {MAX_POINTS}; use a "
            "larger d_u")
    n = int(np.floor(total / d_u))
    u = np.arange(n + 1, dtype=np.float64) * d_u
    if total - u[-1] > 1e-9 * d_u:
        u = np.append(u, total)
    else:
        u[-1] = total
    if u.size < 2:
        u = np.array([0.0, total])
    points = np.column_stack([np.interp(u, s, P[:, k]) for k in range(P.shape[1])])
    configurations = (
        points
        if space == "joint"
        else np.column_stack([np.interp(u, s, Q[:, k]) for k in range(Q.shape[1])])
    )
    times = np.interp(u, s, t)
    tool = np.asarray(robot.tool_positions(configurations), dtype=np.float64)
    return Trajectory(
        name=demo.name,
        space=space,
        d_u=float(d_u),
        points=points,
        configurations=configurations,
        tool_positions=tool,
        times=times,
    )


def comparable_joint_d_u(
    demos: Sequence[Demonstration],
    robot: KinematicModel,
    workspace_d_u: float = 0.005,
) -> float:
    """Joint-space ``d_u`` (rad) giving about the point count of ``workspace_d_u`` (m).

    ``workspace_d_u`` times the median over ``demos`` of (joint arc length / tool-point
    arc length), both measured along the raw samples (SPEC 4).
    """
    ratios = []
    for demo in demos:
        Q = demo.for_robot(robot).positions
        joint_len = float(arc_length(Q)[-1])
        tool_len = float(arc_length(robot.tool_positions(Q))[-1])
        if tool_len > 0.0 and joint_len > 0.0:
            ratios.append(joint_len / tool_len)
    if not ratios:
        raise DemonstrationError(
            "cannot choose a joint-space d_u: no demonstration moves the tool point"
        )
    return float(workspace_d_u * np.median(ratios))
