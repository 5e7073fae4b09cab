"""Scenario library and scripted teacher (SPEC 8): ground truth holds in the committed bags."""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np
import pytest

from pbd_core import scenarios
from pbd_core.errors import ScenarioError
from pbd_core.metrics import resample_path
from pbd_core.robot import ROBOTS, RobotModel
from pbd_core.scenarios import (
    SCENARIOS,
    gap_bridge_demonstration,
    generate,
    geometry,
    library,
    nominal_paths,
    novice,
)
from pbd_core.scenarios import teacher as tch
from pbd_msgs_py.read import read_demonstration
from pbd_msgs_py.write import write_demonstration

BAGS = Path(__file__).resolve().parents[1] / "bags"
ROOTS = {"expert": BAGS, "novice": BAGS / "novice"}
"""Committed bag sets of each teacher profile: ``bags/NAME`` and ``bags/novice/NAME``."""


@cache
def robot() -> RobotModel:
    return RobotModel.wam()


@cache
def committed(name: str, teacher: str = "expert") -> tuple[dict, dict[str, np.ndarray], dict]:
    """Ground truth, tool paths (FK of the bag's joint states) and demos of a bag set."""
    root = ROOTS[teacher] / name
    gt = json.loads((root / "ground_truth.json").read_text())
    demos = {d["name"]: read_demonstration(root / d["name"]) for d in gt["demos"]}
    paths = {n: robot().tool_positions(d.for_robot(robot()).positions) for n, d in demos.items()}
    return gt, paths, demos


@pytest.mark.slow
def test_generation_is_deterministic_and_seed_dependent() -> None:
    a = generate("perturbation", seed=3, max_demos=1)
    b = generate("perturbation", seed=3, max_demos=1)
    c = generate("perturbation", seed=4, max_demos=1)
    assert np.array_equal(a.demos[0].positions, b.demos[0].positions)
    assert a.imperfections == b.imperfections
    assert a.demos[0].positions.shape != c.demos[0].positions.shape or not np.allclose(
        a.demos[0].positions, c.demos[0].positions)


def test_unknown_scenario_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError, match="maze"):
        generate("mazes")


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.slow
def test_committed_bags_load_and_match_ground_truth(name: str, teacher: str) -> None:
    gt, _paths, demos = committed(name, teacher)
    assert gt.get("teacher", "expert") == teacher
    assert sorted(demos) == sorted(p.name for p in (ROOTS[teacher] / name).glob("demo_*"))
    assert [d["name"] for d in gt["demos"]] == [f"demo_{i:03d}" for i in range(len(demos))]
    for d in gt["demos"]:
        demo = demos[d["name"]]
        assert len(demo) == d["samples"]
        dt = np.diff(demo.stamps)
        assert np.allclose(dt, 1.0 / tch.RATE, atol=1e-6)
    labels = gt["labels"]
    assert set(labels.values()) == set(gt["strategies"])
    for a, b in gt["splits"]:
        assert a and b and not set(a) & set(b)
        assert set(a) | set(b) <= set(gt["strategies"])
    assert set(gt["imperfections"]) == set(labels)


@pytest.mark.slow
def test_scenario_sizes_follow_the_thesis() -> None:
    for teacher in ROOTS:
        counts = {n: len(committed(n, teacher)[1]) for n in SCENARIOS}
        assert counts == {"maze": 6, "perturbation": 6, "loop": 6, "splits": 12, "artist": 6,
                          "gap": 6, "bumper": 6, "teacher9": 9}, teacher
    gt = committed("splits")[0]
    per = {s: list(gt["labels"].values()).count(s) for s in gt["strategies"]}
    assert per == {"A1": 3, "A2": 3, "B1": 3, "B2": 3}
    assert next(sorted(map(sorted, s)) for s in gt["splits"]) == [["A1", "A2"], ["B1", "B2"]]
    t9 = sorted(list(committed("teacher9")[0]["labels"].values()).count(s)
                for s in committed("teacher9")[0]["strategies"])
    assert t9 == [1, 2, 3, 3]
    # the WAM's expert and novice libraries (the other robots' sets, bags/<robot>/, are
    # bounded on their own)
    total = sum(f.stat().st_size for f in BAGS.rglob("*")
                if f.is_file() and f.relative_to(BAGS).parts[0] not in ROBOTS)
    assert total < 40e6


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.slow
def test_maze_demos_stay_inside_the_corridors(teacher: str) -> None:
    """The wand never touches a wall, and stays between the board and the top of the
    2 cm walls (the expert within 2 mm of their middle)."""
    gt, paths, _ = committed("maze", teacher)
    ex = gt["extra"]
    centre = np.asarray(ex["centreline"])
    limit = ex["corridor_half_width"] - ex["wand_radius"]
    for name, P in paths.items():
        d = geometry.distance_to_polyline(P[::5], centre)
        assert d.max() <= limit, (name, d.max())
        if teacher == "expert":
            assert abs(np.median(P[:, 2]) - centre[0, 2]) < 2e-3
        up = library.MAZE_WALL_H / 2 - ex["wand_radius"]
        assert np.max(np.abs(P[:, 2] - centre[0, 2])) <= up, name
    lengths = [np.linalg.norm(np.diff(_forward(P, gt, n), axis=0), axis=1).sum()
               for n, P in paths.items()]
    assert 1.0 <= np.mean(lengths) <= 1.6


@pytest.mark.slow
def test_maze_has_a_parallel_section_with_a_wall_between() -> None:
    gt, _, _ = committed("maze")
    C = np.asarray(gt["extra"]["centreline"])[:, :2]
    i, j = gt["extra"]["parallel_segments"]
    d_i, d_j = C[i + 1] - C[i], C[j + 1] - C[j]
    cross = d_i[0] * d_j[1] - d_i[1] * d_j[0]
    assert abs(cross) < 1e-9 * np.linalg.norm(d_i) * np.linalg.norm(d_j)
    gap = geometry.distance_to_polyline(C[j : j + 2], C[i : i + 2])
    assert np.all((gap >= 0.012) & (gap <= 0.020))
    mid = (C[i] + C[i + 1] + C[j] + C[j + 1]) / 4
    walls = [o for o in gt["obstacles"] if o["kind"] == "wall"]
    near = [w for w in walls if geometry.distance_to_polyline(
        np.array([mid]), np.array([w["p0"][:2], w["p1"][:2]]))[0] < gap.min() / 2]
    assert near, "no wall separates the parallel corridors"
    kinds = {e["kind"] for v in gt["imperfections"].values() for e in v}
    assert {"backtrack", "false_start", "jitter", "pause"} <= kinds
    n_bt = sum(any(e["kind"] == "backtrack" for e in v) for v in gt["imperfections"].values())
    n_fs = sum(any(e["kind"] == "false_start" for e in v) for v in gt["imperfections"].values())
    assert (n_bt, n_fs) == (1, 1)


@pytest.mark.slow
def test_maze_backtrack_reverses_along_the_corridor() -> None:
    gt, paths, demos = committed("maze")
    name, ev = next((n, e) for n, v in gt["imperfections"].items() for e in v
                    if e["kind"] == "backtrack")
    t = demos[name].stamps - demos[name].stamps[0]
    P = paths[name]
    seg = P[(t >= ev["t0"]) & (t <= ev["t1"])]
    far = np.max(np.linalg.norm(seg - seg[0], axis=1))
    assert 0.02 <= far <= 0.035
    assert np.linalg.norm(seg[-1] - seg[0]) < 0.005


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.slow
def test_loop_demos_cross_themselves_and_bypass_demos_do_not(teacher: str) -> None:
    gt, paths, _ = committed("loop", teacher)
    for name, P in paths.items():
        n = geometry.self_intersections(resample_path(_forward(P, gt, name), 0.005))
        if gt["labels"][name] == "loop":
            assert n >= 1, name
        else:
            assert n == 0, name


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.slow
def test_artist_demos_start_and_end_in_the_circles_and_pass_on_their_side(
        teacher: str) -> None:
    gt, paths, _ = committed("artist", teacher)
    ex = gt["extra"]
    dowel = ex["dowel"]
    r_dowel = gt["obstacles"][0]["radius"]
    for name, P in paths.items():
        for end, circ in ((P[0], ex["start_circle"]), (P[-1], ex["goal_circle"])):
            assert np.linalg.norm(end[:2] - np.asarray(circ["center"][:2])) <= circ["radius"]
        side = geometry.side_of_point(P, dowel)
        assert (side < 0) == (gt["labels"][name] == "left"), name
        clear = np.min(np.linalg.norm(P[:, :2] - np.asarray(dowel[:2]), axis=1))
        assert clear > r_dowel + 0.02
    if teacher == "expert":
        assert sum(any(e["kind"] == "detour" for e in v)
                   for v in gt["imperfections"].values()) == 1


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.slow
def test_splits_demos_pass_each_dowel_on_their_strategy_side(teacher: str) -> None:
    gt, paths, _ = committed("splits", teacher)
    d1, d2 = (o["center"] for o in gt["obstacles"])
    for name, P in paths.items():
        lab = gt["labels"][name]
        s1, s2 = geometry.side_of_point(P, d1), geometry.side_of_point(P, d2)
        assert (s1 < 0) == (lab[0] == "A") and (s2 < 0) == (lab[1] == "1"), name


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.slow
def test_gap_clusters_are_far_apart_and_the_bridge_goes_between(teacher: str) -> None:
    gt, paths, _ = committed("gap", teacher)
    assert gt["obstacles"] == []
    mids = {n: P[np.argmin(np.abs(P[:, 1])), 0] for n, P in paths.items()}
    near = [x for n, x in mids.items() if gt["labels"][n] == "near"]
    far = [x for n, x in mids.items() if gt["labels"][n] == "far"]
    # the novice's detours lead away from the other cluster, never toward it
    assert 0.06 <= np.mean(far) - np.mean(near) <= (0.08 if teacher == "expert" else 0.12)
    assert min(far) - max(near) > 0.05
    sc = generate("gap", seed=0, max_demos=0)
    bridge = gap_bridge_demonstration(sc, seed=0)
    B = robot().tool_positions(bridge.positions)
    xb = B[np.argmin(np.abs(B[:, 1])), 0]
    assert max(near) + 0.02 < xb < min(far) - 0.02
    assert bridge.name == "demo_000"


@pytest.mark.parametrize("teacher", list(ROOTS))
@pytest.mark.slow
def test_bumper_touches_three_points_with_tilted_tool(teacher: str) -> None:
    gt, _, demos = committed("bumper", teacher)
    pts = np.asarray(gt["extra"]["touch_points"])
    for d in demos.values():
        Q = d.for_robot(robot()).positions[::10]
        P = robot().tool_positions(Q)
        R = robot().tool_poses(Q)[:, :3, :3]
        tilts = []
        for p in pts:
            k = int(np.argmin(np.linalg.norm(P - p, axis=1)))
            assert np.linalg.norm(P[k] - p) < 0.004
            tilts.append(np.degrees(np.arccos(-R[k][2, 2])))
        assert all(18.0 <= a <= 32.0 for a in tilts), tilts


def test_tremor_is_band_limited_at_cited_levels() -> None:
    rng = np.random.default_rng(1)
    x, _p = tch.tremor(rng, 5000)
    f = np.fft.rfftfreq(5000, 1.0 / tch.RATE)
    power = np.sum(np.abs(np.fft.rfft(x, axis=0)) ** 2, axis=1)
    band = (f >= 8.0) & (f <= 12.0)
    assert power[band].sum() / power.sum() > 0.99
    amp = np.sqrt(2.0) * np.sqrt(np.mean(x * x, axis=0))
    lo = tch.TREMOR_PEAK_ACCEL_G[0] * tch.G / (2 * np.pi * 12.0) ** 2
    hi = tch.TREMOR_PEAK_ACCEL_G[1] * tch.G / (2 * np.pi * 8.0) ** 2
    assert np.all((amp >= lo * 0.99) & (amp <= hi * 1.01)) and hi < 1e-4


@pytest.mark.slow
def test_recorded_demos_show_tremor_encoder_steps_and_pauses() -> None:
    gt, paths, demos = committed("perturbation")
    name = "demo_000"
    P, demo = paths[name], demos[name].for_robot(robot())
    # Tremor: above 5 Hz the tool path's power peaks inside 8-12 Hz.
    hp = P - np.apply_along_axis(lambda c: np.convolve(c, np.ones(51) / 51, "same"), 0, P)
    hp = hp[100:-100]
    f = np.fft.rfftfreq(len(hp), 1.0 / tch.RATE)
    pw = np.sum(np.abs(np.fft.rfft(hp, axis=0)) ** 2, axis=1)
    hi = f > 5.0
    assert 8.0 <= f[hi][np.argmax(pw[hi])] <= 12.0
    # Encoder quantisation: joint steps are whole counts.
    steps = np.diff(demo.positions, axis=0) / tch.ENCODER_STEP
    assert np.max(np.abs(steps - np.round(steps))) < 0.1
    # Pauses last 0.3-1 s and the hand is (nearly) still during them.
    t = demo.stamps - demo.stamps[0]
    for e in gt["imperfections"][name]:
        if e["kind"] == "pause":
            assert 0.3 - 1e-6 <= e["t1"] - e["t0"] <= 1.0 + 1e-6
            seg = P[(t >= e["t0"] + 0.05) & (t <= e["t1"] - 0.05)]
            assert np.max(np.linalg.norm(seg - seg.mean(0), axis=1)) < 5e-4


def test_demos_vary_within_a_strategy_but_stay_close_in_joint_space() -> None:
    _, paths, demos = committed("gap")
    names = ["demo_000", "demo_002"]
    A, B = (resample_path(paths[n], 0.005) for n in names)
    k = min(len(A), len(B))
    lateral = np.abs(A[:k, 0] - B[:k, 0])
    assert 2e-4 < lateral.max() < 0.02
    qa, qb = (demos[n].positions for n in names)
    assert np.max(np.abs(qa[0] - qb[0])) < np.radians(15)


SINGLE_IMPERFECTIONS = {"maze": {"backtrack": 1, "false_start": 1}, "artist": {"detour": 1}}
"""Demos per scenario with a backtrack, false start or detour (none elsewhere)."""


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.slow
def test_ground_truth_records_every_imperfection_the_teacher_applies(name: str) -> None:
    """Per demo, the committed ground truth lists what the gestures ask for: one tremor
    record at the cited level, the pauses and speed changes, and the single backtrack,
    false start or detour; the encoder quantisation (not listed) shows in the joints."""
    gt, paths, demos = committed(name)
    layout, _ = scenarios._layout(name, gt["seed"])
    singles = {"backtrack": 0, "false_start": 0, "detour": 0}
    for g, d in zip(layout.gestures, gt["demos"], strict=True):
        events = gt["imperfections"][d["name"]]
        kinds = [e["kind"] for e in events]
        assert set(kinds) <= {"jitter", "pause", "speed_change", *singles}, kinds
        (jit,) = (e for e in events if e["kind"] == "jitter")
        assert jit["band_hz"] == list(tch.TREMOR_BAND)
        assert tch.TREMOR_PEAK_ACCEL_G[0] <= jit["peak_accel_g"] <= tch.TREMOR_PEAK_ACCEL_G[1]
        assert jit["t1"] == pytest.approx(d["duration_s"], abs=1e-3)
        assert kinds.count("pause") == g.pauses
        assert kinds.count("speed_change") == g.speed_changes
        for e in events:
            assert 0.0 <= e["t0"] <= e["t1"] <= d["duration_s"] + 1e-3
            if e["kind"] == "pause":
                assert tch.PAUSE_S[0] - 1e-6 <= e["t1"] - e["t0"] <= tch.PAUSE_S[1] + 1e-6
                t = demos[d["name"]].stamps - demos[d["name"]].stamps[0]
                still = paths[d["name"]][(t >= e["t0"] + 0.05) & (t <= e["t1"] - 0.05)]
                assert np.max(np.linalg.norm(still - still.mean(0), axis=1)) < 5e-4
            if e["kind"] == "speed_change":
                assert tch.SPEED_CHANGE[0] <= abs(e["factor"] - 1.0) <= tch.SPEED_CHANGE[1]
        assert ("backtrack" in kinds) == (g.backtrack is not None)
        assert ("false_start" in kinds) == (g.false_start is not None)
        assert ("detour" in kinds) == (g.detour is not None)
        for k in singles:
            singles[k] += k in kinds
        Q = demos[d["name"]].for_robot(robot()).positions
        steps = np.diff(Q, axis=0) / tch.ENCODER_STEP
        assert np.max(np.abs(steps - np.round(steps))) < 0.1
    assert {k: v for k, v in singles.items() if v} == SINGLE_IMPERFECTIONS.get(name, {})


def _elbow_swivel_deg(q: np.ndarray) -> float:
    """Angle of the elbow about the shoulder-wrist axis, from the upward vertical (deg):
    the WAM's one redundant degree of freedom for a given tool point."""
    frames = robot().link_poses(q)
    s, e, w = frames[0][:3, 3], frames[2][:3, 3], frames[4][:3, 3]
    u = (w - s) / np.linalg.norm(w - s)
    el = (e - s) - ((e - s) @ u) * u
    up = np.array([0.0, 0.0, 1.0]) - u[2] * u
    return float(np.degrees(np.arctan2(u @ np.cross(up, el), up @ el)))


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.slow
def test_null_space_posture_varies_between_demos(name: str) -> None:  # expert
    """The teacher draws each demo's preferred j3 in +-4 deg; the IK reaches part of it:
    at the first sample the elbow swivel spreads 1.2-3.1 deg across the demos of the
    committed scenarios while their tool points start within 6 mm of each other."""
    gt, paths, demos = committed(name)
    names = [d["name"] for d in gt["demos"]]
    swivel = [_elbow_swivel_deg(demos[n].positions[0]) for n in names]
    starts = np.array([paths[n][0] for n in names])
    assert np.ptp(starts, axis=0).max() < 0.006
    assert 1.0 <= np.ptp(swivel) <= 8.0, swivel


@pytest.mark.parametrize(("name", "teacher"), [
    *((n, "expert") for n in SCENARIOS), ("perturbation", "novice"), ("bumper", "novice")])
@pytest.mark.slow
def test_generator_reproduces_the_committed_first_demo(name: str, teacher: str,
                                                       tmp_path: Path) -> None:
    """``generate(name, seed, teacher=...)`` written as a bag reads back equal to the
    committed ``bags/NAME/demo_000`` (``bags/novice/NAME``) (positions at the bag's
    2**-20 rad resolution, stamps)."""
    root = ROOTS[teacher] / name
    gt = json.loads((root / "ground_truth.json").read_text())
    sc = generate(name, seed=gt["seed"], robot=robot(), max_demos=1, teacher=teacher)
    ours = read_demonstration(write_demonstration(sc.demos[0], tmp_path / "demo_000"))
    theirs = read_demonstration(root / "demo_000")
    assert ours.joint_names == theirs.joint_names
    assert np.array_equal(ours.stamps, theirs.stamps)
    assert np.array_equal(ours.positions, theirs.positions)
    assert scenarios._clean(sc.imperfections["demo_000"]) == gt["imperfections"]["demo_000"]


def test_demos_solved_in_parallel_are_the_demos_solved_one_by_one() -> None:
    """``pbd scenario`` solves each demonstration's IK in its own process (``workers``):
    the scenario, the committed bags' draws included, is the same to the bit, with the
    rig moved between placements too."""
    steps: list[tuple[int, int]] = []
    one = generate("artist", seed=0, max_demos=3, placements=2)
    many = generate("artist", seed=0, max_demos=3, placements=2, workers=2,
                    progress=lambda k, n: steps.append((k, n)))
    assert steps == [(1, 3), (2, 3), (3, 3)]
    for a, b in zip(one.demos, many.demos, strict=True):
        assert np.array_equal(a.positions, b.positions) and np.array_equal(a.stamps, b.stamps)
        assert np.array_equal(a.task_frame, b.task_frame)
    assert scenarios._clean(one.to_json()) == scenarios._clean(many.to_json())


@pytest.mark.parametrize("name", ["maze", "loop"])
@pytest.mark.slow
def test_nominal_paths_are_what_the_committed_demos_perform(name: str) -> None:
    """The noise-free paths behind the committed bags (seed 0): one per demo, and each
    demo's tool point stays near its own (the maze's 5 mm corridor holds it tightest)."""
    from pbd_core.metrics import fidelity
    from pbd_msgs_py.read import iter_demo_dirs

    robot = RobotModel.wam()
    demos = [read_demonstration(p) for p in iter_demo_dirs(BAGS / name)]
    noms = nominal_paths(name)
    assert len(noms) == len(demos)
    bound = 0.002 if name == "maze" else 0.01
    for nominal, demo in zip(noms, demos, strict=True):
        assert fidelity(nominal, robot.tool_positions(demo.positions)) < bound
    with pytest.raises(ScenarioError, match="unknown scenario"):
        nominal_paths("labyrinth")


RETRACES = ("backtrack", "false_start", "end_overshoot")


def _forward(P: np.ndarray, gt: dict, name: str) -> np.ndarray:
    """The tool path without the stretches the teacher went back over (backtracks,
    restarts, the overshoot past the goal): what it demonstrates of the task's shape."""
    t = np.arange(len(P)) / tch.RATE
    keep = np.ones(len(P), dtype=bool)
    for e in gt["imperfections"][name]:
        if e["kind"] in RETRACES:
            keep &= (t < e["t0"]) | (t > e["t1"])
    return P[keep]


def _length(P: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(resample_path(P[::5], 0.005), axis=0), axis=1).sum())


@pytest.mark.parametrize("name", SCENARIOS)
@pytest.mark.slow
def test_novice_demos_are_as_imperfect_as_the_facts_say(name: str) -> None:
    """The committed novice sets (``bags/novice``): the length spread of each thesis
    Table 6.3 group reaches the table's (6 % where it has none); stand-still at start
    and end plus one hesitation, 1.3-6.5 s in all; cruise speeds within 30 % of their
    mean; 3-8 mm drift; 1-5 cm detours and backtracks; one demo in five (at least one)
    overshoots its goal by 10 cm and comes back (not in the maze, whose corridor ends
    there); the maze and the bumper overshoot their turns."""
    gt, paths, _ = committed(name, "novice")
    names = [d["name"] for d in gt["demos"]]
    labels = [gt["labels"][n] for n in names]
    lengths = np.array([_length(paths[n]) for n in names])
    for idx, spread in novice._groups(name, labels):
        group = lengths[idx]
        assert np.std(group) / np.mean(group) >= spread, (idx, group)
    overshoots = 0
    speeds = []
    for n in names:
        ev = gt["imperfections"][n]
        kinds = [e["kind"] for e in ev]
        duration = next(d["duration_s"] for d in gt["demos"] if d["name"] == n)
        still = [e for e in ev if e["kind"] == "standstill"]
        assert len(still) == 2 and still[0]["t0"] == 0.0
        assert still[1]["t1"] == pytest.approx(duration, abs=2e-3)
        assert kinds.count("hesitation") == 1
        held = sum(e["t1"] - e["t0"] for e in ev if e["kind"] in ("standstill", "hesitation"))
        assert novice.STANDSTILL_S[0] - 1e-3 <= held <= novice.STANDSTILL_S[1] + 0.6, held
        (drift,) = (e for e in ev if e["kind"] == "drift")
        assert novice.DRIFT_PEAK_M[0] <= drift["peak_m"] <= novice.DRIFT_PEAK_M[1]
        (speed,) = (e for e in ev if e["kind"] == "speed")
        speeds.append(speed["cruise_mps"])
        for e in ev:
            if e["kind"] == "detour":
                assert novice.DETOUR_M[0] <= e["amplitude_m"] <= novice.DETOUR_M[1]
            if e["kind"] == "backtrack":
                assert novice.BACKTRACK_M[0] - 1e-3 <= e["distance_m"] <= novice.BACKTRACK_M[1]
        if "end_overshoot" in kinds:
            overshoots += 1
            e = next(e for e in ev if e["kind"] == "end_overshoot")
            P = paths[n]
            t = np.arange(len(P)) / tch.RATE
            seg = P[(t >= e["t0"]) & (t <= e["t1"])]
            assert np.max(np.linalg.norm(seg - P[-1], axis=1)) == pytest.approx(0.10, abs=0.01)
        # a correction: sideways, back along the path or, where the strategies part or
        # join almost everywhere (the two-dowel boards), back to the start or the goal
        assert any(k in kinds for k in ("detour", "backtrack", "false_start",
                                        "end_overshoot")), n
    speeds_ = np.asarray(speeds)
    assert np.all(np.abs(speeds_ / np.mean(speeds_) - 1.0) <= novice.SPEED_SPREAD + 0.05)
    if name == "maze":
        assert overshoots == 0
    else:
        assert overshoots >= max(1, round(len(names) * novice.END_OVERSHOOT_SHARE))
    turns = sum(e["kind"] == "turn_overshoot" for v in gt["imperfections"].values() for e in v)
    assert (turns > 0) == (name in ("maze", "bumper"))


@pytest.mark.slow
def test_a_novice_artist_whose_corrections_run_short_still_reaches_the_spread() -> None:
    """Seed 8's artist: every demo overshooting the goal lifts the short ones as much as
    the long ones, so the set came 0.5 points short of Table 6.3's 30 % and `pbd
    scenario` refused it; the longest demos now restart more, and the set reaches the
    table's spread."""
    sc = generate("artist", seed=8, teacher="novice", workers=2)
    lengths = np.array([_length(sc.tool_paths[d.name]) for d in sc.demos])
    ((_, spread),) = novice._groups("artist", sc.labels)
    assert np.std(lengths) / np.mean(lengths) >= spread, lengths
    assert any(e["kind"] == "false_start" for v in sc.imperfections.values() for e in v)
