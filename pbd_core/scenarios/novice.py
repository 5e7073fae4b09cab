"""The `novice` teacher profile (SPEC 8): demonstrations as imperfect as a person's.

`expert` (`pbd_core.scenarios.teacher`, the gestures of `pbd_core.scenarios.library`) is
a steady teacher. The novice performs the same tasks (the same nominal paths, so
`pbd_core.scenarios.nominal_paths` serves both) with imperfections set from these facts
alone:

* Spread of the demonstrations' lengths (sd/mean), thesis Table 6.3: maze 3.5 %,
  perturbation upper path 7.7 %, lower 0.8 %, loop looping 0.8 %, non-looping 3.3 %,
  splits outer 4.3 %, inner 4.9 %, artist 30 % (18 demonstrations by teachers of every
  level of experience, sec. 7.3). Where the thesis gives none (gap, bumper, teacher9):
  6 %, the smallest spread of the recordings below.
* Public recordings of people hand-guiding an industrial 6-DOF arm (100 Hz, moves of
  0.25-0.46 m; the figures as measured on them are listed in project issue 13): lengths
  vary 6-20 % between demos of one task; the arm stands still for 1.3-6.5 s of a 3.5-9.4 s
  recording, at the start, at the end and in hesitations; detours and corrections of
  1-5 cm happen before the goal; one demo in five ends 10 cm from the others; at 5 mm
  resampling the median curvature is 2.5-20 1/m and the mean 6-58 1/m, peak speeds
  0.16-0.34 m/s.
* SPEC 8: slow drift of 3-8 mm where the task leaves room, standstill at start and end
  plus a hesitation, overshoot and correction at turns, +-30 % speed between demos.

How each fact becomes a gesture (every draw from a generator seeded by the scenario and
seed, independent of the expert's):

* **Room.** Nothing a novice does may break the ground truth: the maze's wand stays in
  its corridor (half-width less the wand radius, `MAZE_MARGIN` for tremor and IK) and
  between the board and the top of its 2 cm walls; the brush keeps `DOWEL_CLEARANCE` from
  a dowel's surface (the committed scenarios' check: 2 cm); where another strategy's
  path runs apart from the demo's (more than 2 mm), the demo comes at most `OTHER_SHARE`
  of that distance closer to it, and no detour or backtrack is made where the two part
  or join (`SPLIT_BAND_M`, widened by `SPLIT_MARGIN_M`): the questions stay where they
  are and ask about the strategies, not about one demo's mistake; the start and
  the goal (the artist's 5 mm circles) and the bumper's touch points stay where the expert
  has them (`taper`). `room` measures how far a point may move in a direction; after all
  deviations are added, `_project` shrinks them wherever a check still fails.
* **Drift** (`DRIFT_PEAK_M` 3-8 mm peak, drawn per demo): a slow lateral offset over
  `DRIFT_CORR_M` of path, on top of the expert's path variation, and vertically in the
  maze (its walls leave the wand 9 mm above and below) and in the bumper's free air; the
  brush on a board stays on it.
* **Corrections** (1-5 cm): one or two sideways detours per demo where the room allows
  at least 1 cm, on the side with more room, never where another demo of the set has
  one (two demos deviating together would be a strategy); in the maze's corridors there
  is no room, so its corrections are backtracks (the hand goes back along the corridor,
  as after touching a wall, and on again). Backtracks also carry the length spread.
* **Length spread.** Per strategy group of Table 6.3 (the whole scenario where it has one
  row), each demo is given a target length: the group's longest path times
  ``1 + c z_i``, with ``z_i`` one for a third of the demos (at least one; the ones that
  went wrong), plus 0.15 U(0, 1) for all, and ``c`` solved so that the targets' sd/mean is
  a little above the table's (`SPREAD_MARGIN`, `SPREAD_FLOOR`). The excess of a demo over
  its path is made of backtracks of 1-5 cm (at most `MAX_BACKTRACKS`) and, when more is
  needed, restarts: the false start of SPEC 8 (the hand sets off, returns to the start
  and begins again; at most `MAX_RESTARTS`, each turning back before the strategies
  part). The artist's 30 %, the spread of 18 teachers' demonstrations pooled, asks this
  of a set of six: two demos nearly twice as long as the task, made of three restarts
  and several backtracks each. Where the strategies part or join almost everywhere
  (the two-dowel boards), a demo's correction may be a restart alone, and where even
  every demo overshooting the goal (below) leaves the set short of its spread, the
  longest demos restart more (up to `MAX_RESTARTS_SHORT`).
* **One demo in five ends 10 cm from the others.** Our goals are fixed (the artist's
  5 mm circle, the end of a line, the bumper's home); a demo ending 10 cm away would not
  demonstrate the task. A real teacher who ends 10 cm off a fixed goal has overshot it:
  the odd demo (``round(n / 5)``, at least one, taken from the Table 6.3 groups in turn,
  the demo with the most length excess of each) runs 10 cm past the goal along its last
  direction, stops, and comes back to the goal. Not in the maze, whose corridor ends at
  the goal. Where a group's corrections along the path cannot reach its spread (the
  two-dowel boards part or join their strategies almost everywhere, leaving backtracks
  no room), more of its demos overshoot.
* **Standstill**: 1.3-6.5 s per demo, split between the start, the end and one
  hesitation (each at least 0.3 s). We keep the recordings' durations, not their share
  (30-70 % of a 3.5-9.4 s recording): our tasks are 0.56-1.4 m long, not 0.25-0.46 m.
* **Overshoot at turns**: where the nominal path turns by more than `TURN_DEG` within
  `TURN_WINDOW_M` (the maze's corners, the bumper's approaches), the hand keeps its
  incoming direction for a visuo-manual correction latency of 0.10-0.15 s (corrections
  of a guided hand movement start 100-150 ms after the error: Saunders & Knill, "Humans
  use continuous visual feedback from the hand to control fast reaching movements",
  Exp. Brain Res. 152:341, 2003; Oostwoud Wijdenes, Brenner & Smeets, "Analysis methods
  for the response latency of movement adjustments", Behav. Res. Methods 46:131, 2014)
  at its speed in the turn (the two-thirds power law of the time law), then comes back:
  an overshoot of speed x latency, bounded by the room (about a millimetre in the maze).
* **Speed**: each demo's cruise speed is the scenario's mean (of the expert's draws)
  times ``1 + 0.3 U(-1, 1)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from pbd_core.demonstration import true_runs
from pbd_core.errors import ScenarioError
from pbd_core.scenarios import geometry as geo
from pbd_core.scenarios.library import (
    MAZE_WALL_H,
    MAZE_Z,
    Layout,
)
from pbd_core.scenarios.teacher import KAPPA_REF, Gesture, smooth_noise

TABLE_6_3: dict[str, list[tuple[frozenset[str] | None, float, float]]] = {
    "maze": [(None, 1.5206, 0.0529)],
    "perturbation": [(frozenset({"upper"}), 0.6624, 0.0512),
                     (frozenset({"lower"}), 0.5807, 0.0048)],
    "loop": [(frozenset({"loop"}), 1.1327, 0.0086), (frozenset({"bypass"}), 0.5950, 0.0199)],
    "splits": [(frozenset({"A1", "B2"}), 0.7397, 0.0320),
               (frozenset({"A2", "B1"}), 1.0062, 0.0494)],
    "artist": [(None, 0.7015, 0.2112)],
}
"""Thesis Table 6.3, demonstrations' length (mean, sd) per group of strategies (None: all)."""
DEFAULT_SPREAD = 0.06
"""Length sd/mean where Table 6.3 has no row: the smallest of the public recordings."""
SPREAD_MARGIN = 1.05
SPREAD_FLOOR = 0.003
"""Target spread: `SPREAD_MARGIN` times the fact's plus `SPREAD_FLOOR`, so that tremor
and resampling do not take the set below the fact (the floor matters for the smallest,
the thesis' 0.8 %)."""
DRIFT_PEAK_M = (0.003, 0.008)
DRIFT_CORR_M = 0.15
"""Correlation length of the drift along the path (m): "slow" is over a second or two of
motion at the cruise speeds; an assumption, no figure found."""
DETOUR_M = (0.01, 0.05)
DETOUR_SPAN_M = (0.06, 0.15)
"""Length of path (m) over which a detour leaves and rejoins the path: an assumption."""
BACKTRACK_M = (0.01, 0.05)
MAX_BACKTRACKS = 8
MAX_RESTARTS = 3
MAX_RESTARTS_SHORT = 6
SHORT_STRETCH = 0.05
"""Restarts a demo may take, and how much its target length grows with each one past
`MAX_RESTARTS`, when its group's spread is still short with every demo of it overshooting
the goal (the two-dowel boards leave backtracks and restarts little room)."""
END_OVERSHOOT_M = 0.10
END_OVERSHOOT_SHARE = 1 / 5
STANDSTILL_S = (1.3, 6.5)
HESITATION_MIN_S = 0.3
SPEED_SPREAD = 0.30
CORRECTION_LATENCY_S = (0.10, 0.15)
TURN_DEG = 45.0
TURN_WINDOW_M = 0.01
MAZE_MARGIN = 0.0003
"""Room (m) kept from the maze's walls for tremor (below 0.1 mm) and the IK."""
DOWEL_CLEARANCE = 0.025
"""Smallest distance (m) of the brush from a dowel's surface."""
OTHER_SHARE = 0.1
SPLIT_BAND_M = (0.002, 0.04)
"""Distances (m) between a demo's nominal path and another strategy's over which the two
are parting (or joining): the bifurcation the questions are about."""
SPLIT_MARGIN_M = 0.03
"""Path (m) on either side of a parting kept free of detours and backtracks."""
PROBE_M = np.concatenate([np.linspace(0.0002, 0.002, 10), np.linspace(0.0025, 0.06, 116)])
"""Offsets (m) at which `room` tests a direction."""


# ------------------------------------------------------------------ room
class Room:
    """The ground truth a novice's deviations must keep (module docstring, "Room")."""

    def __init__(self, layout: Layout, label: str) -> None:
        ex = layout.extra
        self.cylinders = [(np.asarray(o["center"][:2], float), float(o["radius"]))
                          for o in layout.obstacles if o["kind"] == "cylinder"]
        self.centre = np.asarray(ex["centreline"], float) if "centreline" in ex else None
        if self.centre is not None:
            self.lateral = float(ex["corridor_half_width"]) - float(ex["wand_radius"]) \
                - MAZE_MARGIN
            self.vertical = MAZE_WALL_H / 2 - float(ex["wand_radius"]) - MAZE_MARGIN
        others = [geo.resample_uniform(g.path, 0.001)[:, :2]
                  for g, lab in zip(layout.gestures, layout.labels, strict=True) if lab != label]
        self.others = cKDTree(np.concatenate(others)) if others else None
        self.on_board = all(abs(float(np.ptp(g.path[:, 2]))) < 1e-9
                            and abs(float(g.path[0, 2]) - geo.BOARD_Z) < 1e-9
                            for g in layout.gestures)

    def splits(self, P: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Where along ``P`` (arc lengths ``s``) it parts from or joins another strategy,
        widened by `SPLIT_MARGIN_M`: no correction there, or the demo would look like a
        strategy of its own."""
        d = self.other_distance(P)
        part = (d > SPLIT_BAND_M[0]) & (d < SPLIT_BAND_M[1])
        out = np.zeros(len(P), dtype=bool)
        for i in np.flatnonzero(part[::10]) * 10:
            out |= np.abs(s - s[i]) <= SPLIT_MARGIN_M
        return out

    def other_distance(self, X: np.ndarray) -> np.ndarray:
        if self.others is None:
            return np.full(len(X), np.inf)
        return self.others.query(X[:, :2])[0]

    def ok(self, X: np.ndarray, base: np.ndarray, d_other: np.ndarray | None = None) -> np.ndarray:
        """Which points ``X`` (moved from ``base``) keep the ground truth."""
        good = np.ones(len(X), dtype=bool)
        for c, r in self.cylinders:
            good &= np.linalg.norm(X[:, :2] - c, axis=1) >= r + DOWEL_CLEARANCE
        if self.centre is not None:
            good &= geo.distance_to_polyline(X, self.centre) <= self.lateral
            good &= np.abs(X[:, 2] - MAZE_Z) <= self.vertical
        elif self.on_board:
            good &= np.abs(X[:, 2] - base[:, 2]) <= 1e-3
        if self.others is not None:
            d0 = self.other_distance(base) if d_other is None else d_other
            far = d0 > SPLIT_BAND_M[0]
            good &= ~far | (self.other_distance(X) >= (1.0 - OTHER_SHARE) * d0)
        return good

    def room(self, P: np.ndarray, D: np.ndarray) -> np.ndarray:
        """How far (m) each point of ``P`` may move along the unit directions ``D``."""
        d0 = self.other_distance(P)
        out = np.zeros(len(P))
        alive = np.ones(len(P), dtype=bool)
        for o in PROBE_M:
            idx = np.flatnonzero(alive)
            if idx.size == 0:
                break
            good = self.ok(P[idx] + o * D[idx], P[idx], d0[idx])
            out[idx[good]] = o
            alive[idx[~good]] = False
        return out


def _project(room: Room, P: np.ndarray, delta: np.ndarray, rounds: int = 40) -> np.ndarray:
    """Shrink the deviations ``delta`` of ``P`` smoothly where a point breaks the room."""
    d0 = room.other_distance(P)
    scale = np.ones(len(P))
    for _ in range(rounds):
        bad = ~room.ok(P + scale[:, None] * delta, P, d0)
        if not bad.any():
            break
        cut = gaussian_filter1d(bad.astype(float), 25.0, mode="nearest")
        scale = np.minimum(scale, np.clip(1.0 - 4.0 * cut, 0.0, 1.0) * np.where(bad, 0.7, 1.0))
    else:
        scale[~room.ok(P + scale[:, None] * delta, P, d0)] = 0.0
    return scale[:, None] * delta


# ------------------------------------------------------------------ spatial deviations
def _taper(s: np.ndarray, L: float, g: Gesture) -> np.ndarray:
    """1 where the novice may deviate, 0 at the start, the goal and the touch points."""
    t = max(float(g.taper), 0.03)
    w = np.clip(np.minimum(s, L - s) / t, 0.0, 1.0)
    for s_stop, _ in g.stops:
        w = np.minimum(w, np.clip((np.abs(s - s_stop) - 0.055) / 0.03, 0.0, 1.0))
    return w * w * (3 - 2 * w)


def _turns(P: np.ndarray, s: np.ndarray) -> list[tuple[int, np.ndarray, float]]:
    """Sharp turns of the nominal path: (index, incoming direction, angle in deg)."""
    step = float(np.median(np.diff(s)))
    h = max(1, round(0.5 * TURN_WINDOW_M / step))
    if len(P) < 2 * h + 3:
        return []
    T = np.gradient(P, axis=0)
    T /= np.maximum(np.linalg.norm(T, axis=1, keepdims=True), 1e-15)
    i = np.arange(h, len(P) - h)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", T[i - h], T[i + h]), -1, 1)))
    sharp = ang > TURN_DEG
    out = []
    for run in np.split(np.flatnonzero(sharp), np.flatnonzero(np.diff(np.flatnonzero(sharp)) > 1)
                        + 1):
        if run.size == 0:
            continue
        k = int(i[run[np.argmax(ang[run])]])
        if ang[k - h] > 170.0:  # turning back on itself (a touch point): nothing to overshoot
            continue
        out.append((k, T[max(k - h, 0)], float(ang[k - h])))
    return out


def _turn_speed(P: np.ndarray, k: int, v: float) -> float:
    """Hand speed at a turn: the two-thirds power law of the teacher's time law."""
    a, b, c = P[max(k - 15, 0)], P[k], P[min(k + 15, len(P) - 1)]
    ab, bc, ca = np.linalg.norm(b - a), np.linalg.norm(c - b), np.linalg.norm(a - c)
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
    kappa = 4.0 * area / max(ab * bc * ca, 1e-30)
    return v * min(1.0, (max(kappa, 1e-9) / KAPPA_REF) ** (-1.0 / 3.0))


def _deviate(g: Gesture, room: Room, rng: np.random.Generator, speed: float,
             taken: list[tuple[float, float]]) -> tuple[
        np.ndarray, np.ndarray | None, list[dict], int, list[tuple[float, float]]]:
    """The path with drift, detours and turn overshoots, its directions and the records;
    also the number of sideways detours made and the arc intervals of the splits.
    ``taken`` holds the detours of the demos before (fractions of their paths): a detour
    overlapping one of them is not made, so no two demos deviate together (which would
    be a strategy, not a mistake); the new ones are added to it."""
    P = geo.resample_uniform(g.path)
    s = geo.arc_length(P)
    L = float(s[-1])
    step = geo.DENSE_STEP
    dirs = None
    if g.directions is not None:
        dirs = geo.interp_path(np.asarray(g.directions, float), geo.arc_length(g.path), s)
    _, N2 = geo.tangents_normals(P)
    N = np.column_stack([N2, np.zeros(len(P))])
    w = _taper(s, L, g)
    sub = slice(None, None, 10)
    left = np.interp(s, s[sub], room.room(P[sub], N[sub]))
    right = np.interp(s, s[sub], room.room(P[sub], -N[sub]))
    records: list[dict] = []

    # path variation of the expert, then the slow drift
    lat = g.lateral * smooth_noise(rng, len(P), 0.05, step)
    peak = float(rng.uniform(*DRIFT_PEAK_M))
    drift = smooth_noise(rng, len(P), DRIFT_CORR_M, step)
    drift *= peak / max(float(np.max(np.abs(drift * w))), 1e-12)
    lat = lat + drift
    records.append({"kind": "drift", "s0": 0.0, "s1": L, "peak_m": round(peak, 5),
                    "correlation_m": DRIFT_CORR_M})
    ver = np.zeros(len(P))
    if not room.on_board:
        vpeak = float(rng.uniform(*DRIFT_PEAK_M))
        vd = smooth_noise(rng, len(P), DRIFT_CORR_M, step)
        ver = vd * vpeak / max(float(np.max(np.abs(vd * w))), 1e-12)
        records[-1]["vertical_peak_m"] = round(vpeak, 5)

    # sideways detours where the room allows at least a centimetre, away from the splits
    split = room.splits(P, s)
    detours = 0
    for _ in range(int(rng.integers(1, 3))):
        span = float(rng.uniform(*DETOUR_SPAN_M))
        for _ in range(20):
            c = float(rng.uniform(0.15 * L + span / 2, 0.9 * L - span / 2)) if 0.3 + span < L \
                else 0.5 * L
            inside = (s >= c - span / 2) & (s <= c + span / 2)
            u0, u1 = (c - span / 2) / L - 0.03, (c + span / 2) / L + 0.03
            if not split[inside].any() and all(u1 < a or u0 > b for a, b in taken):
                break
        side_room = [float(np.min(left[inside] * w[inside] + (1 - w[inside]))),
                     float(np.min(right[inside] * w[inside] + (1 - w[inside])))]
        amp = float(rng.uniform(*DETOUR_M))
        side = 0 if side_room[0] >= side_room[1] else 1
        amp = min(amp, 0.8 * side_room[side])
        if amp < DETOUR_M[0] or not np.all(w[inside] > 0.99) or split[inside].any() or any(
                not (u1 < a or u0 > b) for a, b in taken):
            continue
        taken.append((u0, u1))
        sign = 1.0 if side == 0 else -1.0
        lat = lat + sign * amp * geo.smooth_bump(s, c - span / 2, c + span / 2, plateau=0.2)
        detours += 1
        records.append({"kind": "detour", "s0": c - span / 2, "s1": c + span / 2,
                        "amplitude_m": round(amp, 4)})

    delta = (lat * w)[:, None] * N
    delta[:, 2] += ver * w
    # overshoot and correction at sharp turns
    for k, t_in, ang in _turns(P, s):
        o = _turn_speed(P, k, speed) * float(rng.uniform(*CORRECTION_LATENCY_S))
        ramp_in = (s >= s[k] - 2 * o - 0.01) & (s <= s[k])
        bump = np.zeros(len(P))
        bump[ramp_in] = (s[ramp_in] - (s[k] - 2 * o - 0.01)) / (2 * o + 0.01)
        out_end = s[k] + 3 * o + 0.03
        after = (s > s[k]) & (s <= out_end)
        bump[after] = 1.0 - (s[after] - s[k]) / (out_end - s[k])
        bump = bump * bump * (3 - 2 * bump)
        delta += (o * bump * w)[:, None] * t_in[None]
        records.append({"kind": "turn_overshoot", "s0": float(s[k]), "s1": float(out_end),
                        "overshoot_m": round(o, 5), "turn_deg": round(ang, 1)})
    delta = _project(room, P, delta)
    for e in records:
        if e["kind"] == "turn_overshoot":
            k = int(np.searchsorted(s, e["s0"]))
            e["overshoot_m"] = round(float(np.linalg.norm(delta[k])), 5)
    zones = [(float(s[a]), float(s[b - 1])) for a, b in true_runs(split)]
    return P + delta, dirs, records, detours, zones


# ------------------------------------------------------------------ length and time
def _groups(name: str, labels: Sequence[str]) -> list[tuple[list[int], float]]:
    """Demo indices and target length sd/mean per Table 6.3 group."""
    rows = TABLE_6_3.get(name)
    if rows is None:
        return [(list(range(len(labels))), DEFAULT_SPREAD)]
    out = []
    for labs, mean, sd in rows:
        idx = [i for i, lab in enumerate(labels) if labs is None or lab in labs]
        if idx:
            out.append((idx, sd / mean))
    return out


def _targets(lengths: np.ndarray, groups: list[tuple[list[int], float]],
             rng: np.random.Generator) -> np.ndarray:
    """Target lengths (module docstring, "Length spread")."""
    target = lengths.copy()
    for idx, spread in groups:
        n = len(idx)
        if n < 2:
            continue
        z = 0.15 * rng.uniform(size=n)
        z[rng.permutation(n)[: max(1, math.ceil(n / 3))]] += 1.0
        s_ = SPREAD_MARGIN * spread + SPREAD_FLOOR
        den = float(np.std(z)) - s_ * float(np.mean(z))
        if den <= 0.05:
            raise ScenarioError(f"a length spread of {spread:.0%} is out of reach for {n} demos")
        c = s_ / den
        base = float(np.max(lengths[idx]))
        target[idx] = base * (1.0 + c * z)
    return target


def _retraces(excess: float, L: float, rng: np.random.Generator,
              stops: Sequence[tuple[float, float]],
              zones: Sequence[tuple[float, float]],
              max_restarts: int = MAX_RESTARTS) -> tuple[list[tuple[float, float]],
                                                         tuple[float, int] | None]:
    """Backtracks ``(arc length, distance)`` and restarts ``(distance, count)`` adding
    ``excess`` m, the backtracks clear of the touch points and the splits, the restarts
    (at most ``max_restarts``) turning back before the strategies first part."""
    half = max(excess, 0.0) / 2.0
    if 0.0 < half < BACKTRACK_M[0]:
        half = BACKTRACK_M[0]  # the smallest correction; the spread only grows
    backs: list[tuple[float, float]] = []
    while half - sum(b for _, b in backs) >= BACKTRACK_M[0] and len(backs) < MAX_BACKTRACKS:
        b = min(float(rng.uniform(0.02, BACKTRACK_M[1])), half - sum(b for _, b in backs))
        for _ in range(200):
            at = float(rng.uniform(0.2 * L + b, 0.9 * L))
            clear = all(at - b > a + 0.01 or at < a - b0 - 0.01 for a, b0 in backs)
            clear &= all(abs(at - st) > 0.08 and abs(at - b - st) > 0.08 for st, _ in stops)
            clear &= all(at + 0.02 < z0 or at - b - 0.02 > z1 for z0, z1 in zones)
            if clear:
                backs.append((at, b))
                break
        else:
            break
    rest = half - sum(b for _, b in backs)
    reach = min([0.5 * L] + [z0 - 0.02 for z0, _ in zones])
    if rest < BACKTRACK_M[0] or reach < BACKTRACK_M[0]:
        return sorted(backs), None
    count = min(int(max_restarts), math.ceil(rest / reach))
    return sorted(backs), (min(rest / count, reach), count)


def adapt(name: str, layout: Layout, seed: int, index: int) -> Layout:
    """The layout with the novice's gestures (module docstring)."""
    rng = np.random.default_rng([int(seed), int(index), 3000])
    gs = layout.gestures
    n = len(gs)
    v_mean = float(np.mean([g.speed for g in gs]))
    speeds = v_mean * (1.0 + SPEED_SPREAD * rng.uniform(-1.0, 1.0, n))
    paths, dirs, records, lengths, corrections, zones = [], [], [], [], [], []
    taken: list[tuple[float, float]] = []
    for g, lab, v in zip(gs, layout.labels, speeds, strict=True):
        X, D, rec, detours, zone = _deviate(g, Room(layout, lab), rng, float(v), taken)
        zones.append(zone)
        paths.append(X)
        dirs.append(D)
        records.append(rec)
        lengths.append(float(geo.arc_length(X)[-1]))
        # a demo without a sideways detour makes its correction along the path
        corrections.append(0.0 if detours else 2.0 * float(rng.uniform(*BACKTRACK_M)))
    lengths_ = np.asarray(lengths)
    groups = _groups(name, layout.labels)
    target = _targets(lengths_ + np.asarray(corrections), groups, rng)
    overshoot = np.zeros(n, dtype=bool)
    can_overshoot = "centreline" not in layout.extra

    def add_overshoot(idx: list[int]) -> bool:
        free = [i for i in idx if not overshoot[i]]
        if not can_overshoot or not free:
            return False
        i = max(free, key=lambda j: target[j] - lengths_[j])
        overshoot[i] = True
        target[i] = max(target[i], lengths_[i] + 2 * END_OVERSHOOT_M)
        return True

    if can_overshoot:  # one demo in five, taking the groups in turn
        k = max(1, round(n * END_OVERSHOOT_SHARE))
        while overshoot.sum() < k:
            for idx, _ in sorted(groups, key=lambda gs_: -gs_[1]):
                if overshoot.sum() < k:
                    add_overshoot(idx)
    plans: dict[int, tuple[list[tuple[float, float]], float | None]] = {}
    restarts = np.full(n, MAX_RESTARTS)

    def realise(i: int) -> float:
        excess = float(target[i] - lengths_[i] - (2 * END_OVERSHOOT_M if overshoot[i] else 0.0))
        plans[i] = _retraces(excess, lengths[i], rng, gs[i].stops, zones[i], int(restarts[i]))
        backs, restart = plans[i]
        restarted = 0.0 if restart is None else restart[0] * restart[1]
        return float(lengths_[i] + 2 * sum(b for _, b in backs) + 2 * restarted
                     + (2 * END_OVERSHOOT_M if overshoot[i] else 0.0))

    realised = np.array([realise(i) for i in range(n)])
    # where the room for corrections along the path is too short for the group's
    # spread (the two-dowel boards part and join almost everywhere), more demos overshoot;
    # when all of them do (the short ones then come out longer), the longest target that
    # can still grow grows by `SHORT_STRETCH` with one restart more
    for idx, spread in groups:
        while len(idx) > 1 and np.std(realised[idx]) / np.mean(realised[idx]) < spread:
            if not add_overshoot(idx):
                free = [i for i in idx if restarts[i] < MAX_RESTARTS_SHORT]
                if not free:
                    raise ScenarioError(f"{name}: the novice's length spread {spread:.1%} "
                                        "does not fit the room the task leaves")
                i = max(free, key=lambda j: target[j])
                target[i] *= 1.0 + SHORT_STRETCH
                restarts[i] += 1
            for i in idx:
                realised[i] = realise(i)
    out: list[Gesture] = []
    for i, g in enumerate(gs):
        X, D, L = paths[i], dirs[i], lengths[i]
        backs, restart = plans[i]
        end = None
        if overshoot[i]:
            tail = X[-1] - X[max(0, len(X) - 50)]
            u = tail / max(float(np.linalg.norm(tail)), 1e-12)
            ext = X[-1] + np.linspace(0.0, END_OVERSHOOT_M, 501)[1:, None] * u
            X = np.concatenate([X, ext])
            if D is not None:
                D = np.concatenate([D, np.repeat(D[-1:], len(ext), axis=0)])
            end = END_OVERSHOOT_M
        still = float(rng.uniform(*STANDSTILL_S))
        share = rng.dirichlet([2.0, 2.0, 1.5])
        holds = np.maximum(HESITATION_MIN_S, share * still)
        at = 0.5 * L
        for _ in range(50):
            at = float(rng.uniform(0.25, 0.75) * L)
            if all(abs(at - a) > b + 0.03 and abs(at - a + b) > 0.03 for a, b in backs):
                break
        records[i].append({"kind": "speed", "s0": 0.0, "s1": L,
                           "cruise_mps": round(float(speeds[i]), 4),
                           "of_mean": round(float(speeds[i]) / v_mean, 4)})
        out.append(replace(
            g, path=X, directions=D, speed=float(speeds[i]), lateral=0.0, lateral_clip=None,
            detour=None, backtrack=None, false_start=None if restart is None else restart[0],
            false_starts=1 if restart is None else restart[1], pauses=0,
            start_hold=float(holds[0]), end_hold=float(holds[1]), record_standstill=True,
            hesitations=[(at, float(holds[2]))], backtracks=backs, end_overshoot=end,
            path_events=records[i]))
    return replace(layout, gestures=out)
