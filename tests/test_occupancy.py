"""Occupancy grid and SDF (thesis 5.3, 6.3; SPEC 4 "Safety") on the real WAM model."""

from __future__ import annotations

import numpy as np
import pytest

from pbd_core.errors import LearningError, ModelError
from pbd_core.occupancy import NearestSafeVoxelField, OccupancyGrid
from pbd_core.robot import RobotModel

DOWN = np.array([0.0, 0.0, -1.0])
X0, Y0, Y1, Z0 = 0.5, -0.1, 0.1, 0.3


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel.wam()


def _line_demo(robot: RobotModel, dx: float, n: int = 60, seed: int | None = None) -> np.ndarray:
    """Tool pointing down along y at x = X0 + dx; with a seed, 0.3 mm jitter and a
    different null-space posture."""
    s = np.linspace(0.0, 1.0, n)
    P = np.stack([np.full(n, X0 + dx), Y0 + (Y1 - Y0) * s, np.full(n, Z0)], axis=1)
    posture = robot.mid_configuration.copy()
    if seed is not None:
        rng = np.random.default_rng(seed)
        P = P + rng.normal(scale=3e-4, size=P.shape)
        posture[2] += 0.3
    return robot.track(P, robot.mid_configuration, directions=DOWN, posture=posture)


@pytest.fixture(scope="module")
def demos(robot: RobotModel) -> dict[str, np.ndarray]:
    return {
        "a": _line_demo(robot, 0.0),
        "b": _line_demo(robot, 0.003),
        "c": _line_demo(robot, 0.03),
        "noisy": _line_demo(robot, -0.001, seed=3),
        "coarse": _line_demo(robot, 0.05, n=9),
    }


@pytest.fixture(scope="module")
def grid_ab(robot: RobotModel, demos: dict[str, np.ndarray]) -> OccupancyGrid:
    return OccupancyGrid.build(robot, [demos["a"], demos["b"]])


@pytest.fixture(scope="module")
def grid_ac(robot: RobotModel, demos: dict[str, np.ndarray]) -> OccupancyGrid:
    return OccupancyGrid.build(robot, [demos["a"], demos["c"]])


def test_every_demonstrated_pose_and_step_is_safe(robot, demos) -> None:
    grid = OccupancyGrid.build(robot, [demos["a"], demos["noisy"], demos["coarse"]])
    for name in ("a", "noisy", "coarse"):
        Q = demos[name]
        assert grid.poses_safe(robot, Q).all(), name
        # Consecutive samples (2.5 cm apart in the coarse demo) are swept without holes.
        assert grid.segment_safe(robot, Q[:-1], Q[1:]).all(), name
    mid = 0.5 * (demos["coarse"][:-1] + demos["coarse"][1:])
    assert grid.poses_safe(robot, mid).all()
    assert grid.summary()["links"] == "final"


def test_marks_the_swept_volume_and_no_more(robot, demos, grid_ab) -> None:
    tips = robot.tool_positions(demos["a"][5:-5])
    sideways = np.array([1.0, 0.0, 0.0])
    # At the wand tip only the 1 mm wand (+ one-voxel buffer) sweeps.
    assert grid_ab.marked_at(tips).all()
    assert grid_ab.marked_at(tips + 0.0045 * sideways).all()  # between the two demos
    assert not grid_ab.marked_at(tips - 0.006 * sideways).any()
    assert not grid_ab.marked_at(tips + 0.012 * sideways).any()
    assert not grid_ab.marked_at(tips + np.array([0.0, 0.0, -0.006])).any()  # below the tip
    assert not grid_ab.marked_at(np.array([[5.0, 5.0, 5.0]])).any()  # outside the grid
    s = grid_ab.summary()
    assert s["voxels"] == np.prod(s["shape"]) and 0 < s["marked"] < s["voxels"]


def test_pose_moved_two_cm_sideways_is_unsafe(robot, demos, grid_ab) -> None:
    q = demos["a"][30]
    p = robot.tool_position(q)
    for offset in ([0.02, 0.0, 0.0], [-0.02, 0.0, 0.0], [0.0, 0.0, 0.02]):
        q_off = robot.ik(p + np.array(offset), q, target_direction=DOWN)
        assert not grid_ab.poses_safe(robot, q_off[None])[0], offset


def test_sdf_correction_returns_pose_to_safety_toward_demos(robot, demos, grid_ab) -> None:
    sdf = grid_ab.nearest_safe_voxel_field()
    demo_tips = robot.tool_positions(np.concatenate([demos["a"], demos["b"]]))
    for i, dx in ((20, 0.02), (40, -0.015)):
        q = demos["a"][i]
        p = robot.tool_position(q)
        q_off = robot.ik(p + np.array([dx, 0.0, 0.0]), q, target_direction=DOWN)
        assert not grid_ab.poses_safe(robot, q_off[None])[0]
        q_new, ok = sdf.correct(robot, q_off)
        assert ok and grid_ab.poses_safe(robot, q_new[None])[0]
        before = np.linalg.norm(demo_tips - robot.tool_position(q_off), axis=1).min()
        after = np.linalg.norm(demo_tips - robot.tool_position(q_new), axis=1).min()
        assert before > 0.012 and after < 0.006
    safe_q = demos["b"][10]
    assert np.array_equal(sdf.correct(robot, safe_q)[0], safe_q)


def test_sdf_centre_moves_a_pose_off_the_edge_of_the_swept_space(robot, demos) -> None:
    """A pose the SDF corrected lies on the outermost voxels its wand may occupy;
    `centre` moves it inward (every wand sample at least a voxel from the unknown space),
    keeps it safe and leaves a pose already inside where it is."""
    grid = OccupancyGrid.build(robot, [demos["a"]])
    sdf = grid.nearest_safe_voxel_field()
    q = demos["a"][30]
    q_off = robot.ik(robot.tool_position(q) + np.array([0.006, 0.0, 0.0]), q,
                     target_direction=DOWN)
    q_edge, ok = sdf.correct(robot, q_off)
    assert ok

    def wand_clearance(q_: np.ndarray) -> float:
        P0, P1, _ = robot.collision_capsules(q_[None], links=grid.links)
        return float(grid.clearance(grid.axis_samples(P0, P1)[-1]).min())

    assert wand_clearance(q_edge) <= grid.resolution + 1e-9  # on the edge
    q_in = sdf.centre(robot, q_edge)
    assert grid.poses_safe(robot, q_in[None])[0]
    assert wand_clearance(q_in) > grid.resolution + 1e-9
    assert np.linalg.norm(robot.tool_position(q_in) - robot.tool_position(q_edge)) < 0.004
    assert np.array_equal(sdf.centre(robot, q), q)
    # bounded: a plan replaces one step by it, so it moves no farther than told
    bound = 0.25 * float(np.linalg.norm(q_in - q_edge))
    q_short = sdf.centre(robot, q_edge, max_move=bound)
    assert 0.0 < np.linalg.norm(q_short - q_edge) <= bound + 1e-12
    assert grid.poses_safe(robot, q_short[None])[0]


def test_sdf_vectors_point_to_safe_voxels(grid_ab) -> None:
    sdf = NearestSafeVoxelField(grid_ab)
    rng = np.random.default_rng(0)
    lo, hi = grid_ab.bounds
    X = rng.uniform(lo, hi, size=(2000, 3))
    for k, r in enumerate(grid_ab.radius):
        V = sdf.correction(X, k)
        assert grid_ab.points_safe(X + V, r).all()
        unsafe = ~grid_ab.points_safe(X, r)
        assert unsafe.any() and np.all(np.linalg.norm(V[~unsafe], axis=1) == 0)
        # The vector reaches the nearest allowed voxel: no allowed voxel is closer.
        d = sdf.distance(X[unsafe][:50], k)
        assert np.allclose(d, np.linalg.norm(V[unsafe][:50], axis=1), atol=grid_ab.resolution)


def test_point_checks_and_correct_point(robot, demos, grid_ab) -> None:
    sdf = grid_ab.nearest_safe_voxel_field()
    tips = robot.tool_positions(demos["b"])
    assert grid_ab.points_safe(tips, radius=0.001).all()
    assert not grid_ab.points_safe(tips, radius=0.01).any()  # the wand sweep is thin
    x = tips[25] + np.array([0.02, 0.0, 0.0])
    assert not grid_ab.points_safe(x[None])[0]
    x_new, ok = sdf.correct_point(x)
    assert ok and grid_ab.points_safe(x_new[None])[0]
    assert np.linalg.norm(x_new - tips[25]) < 0.006
    far = np.array([3.0, 0.0, 0.3])  # outside the grid: brought back in
    assert sdf.correct_point(far)[1]


def test_segment_safe_between_close_and_far_demos(robot, demos, grid_ab, grid_ac) -> None:
    A, B, C = demos["a"], demos["b"], demos["c"]
    assert grid_ab.segment_safe(robot, A, B).all()  # 3 mm apart: swept in between
    gap = grid_ac.segment_safe(robot, A, C)  # 3 cm apart: unknown gap
    assert gap.shape == (len(A),) and not gap.any()
    mixed = grid_ac.segment_safe(robot, np.stack([A[3], A[3]]), np.stack([A[9], C[3]]))
    assert mixed.tolist() == [True, False]


def test_check_line_returns_last_safe_pose(robot, demos, grid_ac) -> None:
    A, C = demos["a"], demos["c"]
    q, ok = grid_ac.check_line(robot, A[5], A[15])
    assert ok and np.array_equal(q, A[15])
    last, ok = grid_ac.check_line(robot, A[30], C[30])
    assert not ok and grid_ac.poses_safe(robot, last[None])[0]
    moved = robot.tool_position(last) - robot.tool_position(A[30])
    assert 0.001 < moved[0] < 0.006  # left A's swath on the way to C
    step = last + 0.1 * (C[30] - A[30])  # 3 mm further along the line
    assert not grid_ac.poses_safe(robot, step[None])[0]
    side = robot.tool_position(A[30]) + np.array([0.015, 0.0, 0.0])
    q_off = robot.ik(side, A[30], target_direction=DOWN)
    start, ok = grid_ac.check_line(robot, q_off, A[30])
    assert not ok and np.array_equal(start, q_off)  # unsafe start: nothing safe on the line


def test_arrays_round_trip(tmp_path, robot, demos, grid_ab) -> None:
    path = tmp_path / "model.npz"
    np.savez_compressed(path, **grid_ab.to_arrays(prefix="occupancy_"), other=np.arange(3))
    with np.load(path) as f:
        grid = OccupancyGrid.from_arrays(f, prefix="occupancy_")
    assert np.array_equal(grid.marked, grid_ab.marked)
    assert np.array_equal(grid.origin, grid_ab.origin) and grid.shape == grid_ab.shape
    a, b = grid.summary(), grid_ab.summary()
    assert a.pop("sdf_bytes") == 0
    b.pop("sdf_bytes")
    assert a == b
    rng = np.random.default_rng(1)
    Q = demos["a"][rng.integers(0, 60, 40)] + rng.normal(scale=0.02, size=(40, 7))
    safe = grid.poses_safe(robot, Q)
    assert np.array_equal(safe, grid_ab.poses_safe(robot, Q)) and 0 < safe.sum() < 40
    arrays = grid_ab.to_arrays()
    del arrays["radius"]
    with pytest.raises(ModelError, match="radius"):
        OccupancyGrid.from_arrays(arrays)
    arrays = grid_ab.to_arrays()
    arrays["marked_bits"] = arrays["marked_bits"][:-10]
    with pytest.raises(ModelError, match="bytes"):
        OccupancyGrid.from_arrays(arrays)


def test_all_links_and_bad_input(robot, demos) -> None:
    grid = OccupancyGrid.build(robot, [demos["a"]], links="all", resolution=0.01)
    assert len(grid.radius) == len(robot.capsule_specs("all"))
    assert grid.poses_safe(robot, demos["a"]).all()
    final = OccupancyGrid.build(robot, [demos["a"]], resolution=0.01)
    with pytest.raises(ModelError, match="capsules"):
        final.capsules_safe(*robot.collision_capsules(demos["a"], links="all")[:2])
    with pytest.raises(ModelError, match="tool_offset"):
        final.poses_safe(RobotModel.wam(tool_offset=0.15), demos["a"][:3])
    with pytest.raises(LearningError, match="coarser resolution or links='final'"):
        OccupancyGrid.build(robot, [demos["a"]], links="all", max_voxels=10**6)
    with pytest.raises(LearningError):
        OccupancyGrid.build(robot, [])
    with pytest.raises(LearningError):
        OccupancyGrid.build(robot, [demos["a"]], resolution=0.0)
    with pytest.raises(LearningError):
        OccupancyGrid.build(robot, [np.full((3, 7), np.nan)])


def test_fast_checks_match_exact_clearance_and_dense_walk(robot, demos, grid_ac) -> None:
    grid = grid_ac
    rng = np.random.default_rng(2)
    lo, hi = grid.bounds
    X = rng.uniform(lo - 0.01, hi + 0.01, size=(4000, 3))
    tips = robot.tool_positions(demos["a"])
    X = np.concatenate([X, tips + rng.normal(scale=0.004, size=tips.shape)])
    exact = grid._clearance_at(X)
    for r in (*grid.radius, 0.0, 0.005):
        thr = int(np.floor((r / grid.resolution) ** 2 + 1e-9))
        assert np.array_equal(grid.points_safe(X, r), exact > thr), r
    assert np.array_equal(grid.marked_at(X), exact > 0)
    # Coarse-to-fine segment_safe == every pose of the walk check_line takes is safe.
    A, C = demos["a"], demos["c"]
    ia, ib = rng.integers(0, len(A), 60), rng.integers(0, len(A), 60)
    QA = np.concatenate([A[ia], A[ia]])
    QB = np.concatenate([A[ib], A[ib] + rng.uniform(0, 1, (60, 1)) * (C[ib] - A[ib])])
    fast = grid.segment_safe(robot, QA, QB)
    walk = [grid.poses_safe(robot, grid._segment_poses(robot, a[None], b[None])[0]).all()
            for a, b in zip(QA, QB, strict=True)]
    assert np.array_equal(fast, walk) and 0 < fast.sum() < len(fast)
    # Stored levels and recomputed ones (older files without them) give the same grid.
    arrays = grid.to_arrays()
    old = {k: v for k, v in arrays.items() if k != "level"}
    for g in (OccupancyGrid.from_arrays(arrays), OccupancyGrid.from_arrays(old)):
        assert np.array_equal(g.points_safe(X, grid.radius[0]), exact > grid._safe_thr[0])
    # The SDF is cheap until it is queried.
    fresh = OccupancyGrid.from_arrays(arrays)
    sdf = fresh.nearest_safe_voxel_field()
    assert fresh.summary()["sdf_bytes"] == 0
    sdf.correction(X[:5])
    assert fresh.summary()["sdf_bytes"] > 0


@pytest.mark.parametrize("cap", [4, 121, 700])
def test_band_distance_is_the_exact_distance_transform_within_its_cap(cap: int) -> None:
    """The band-limited squared distances (uint8 and uint16 passes, slabs, the transposed
    last pass) equal scipy's exact EDT wherever they are <= cap, and exceed cap elsewhere;
    with ``need`` they are exact on the needed voxels."""
    from scipy import ndimage

    from pbd_core.distance_transform import band_sq_dist

    rng = np.random.default_rng(cap)
    features = rng.uniform(size=(23, 41, 37)) < 0.002
    features[5, 7, 3] = True
    exact = ndimage.distance_transform_edt(~features) ** 2
    got = band_sq_dist(features, cap).astype(float)
    near = exact <= cap + 1e-9
    np.testing.assert_array_equal(got[near], np.rint(exact[near]))
    assert np.all(got[~near] > cap)
    need = rng.uniform(size=features.shape) < 0.3
    got = band_sq_dist(features, cap, need=need).astype(float)
    sel = need & near
    np.testing.assert_array_equal(got[sel], np.rint(exact[sel]))
    assert np.all(got[need & ~near] > cap)
