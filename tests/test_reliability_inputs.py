"""Bad input never crashes pbd: every decoder / converter in ``pbd_msgs_py`` and bag
loading either give the right answer or a ``PbdError`` (hypothesis), and damaged MCAP
files (cut at every chunk boundary, flipped bytes) give back what is readable."""

from __future__ import annotations

import itertools
import math
import struct
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from pbd_core.demonstration import Demonstration
from pbd_core.errors import BagError, PbdError
from pbd_msgs_py import convert
from pbd_msgs_py.read import read_demonstration, read_plan
from pbd_msgs_py.recover import recover_bag
from pbd_msgs_py.write import write_demonstration, write_plan_arrays

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
WAM = tuple(f"wam_j{i}" for i in range(1, 8))
EXTRA = ("finger_1", "finger_2", "wam_j0", "base")
SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
huge_or_nice = st.one_of(
    st.floats(-4.0, 4.0), any_float, st.sampled_from([1e300, -1e300, 1e-320, 0.0, -0.0])
)
names_st = st.lists(st.sampled_from(WAM + EXTRA), min_size=0, max_size=11)
stamp_st = st.one_of(st.floats(0.0, 4e9), any_float, st.integers(-2**40, 2**40).map(float))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True))


# ------------------------------------------------------------------- converters


@SETTINGS
@given(names=names_st, values=st.lists(huge_or_nice, max_size=12), stamp=stamp_st,
       flavor=st.sampled_from(["rosbags", "rclpy"]))
def test_joint_state_builder_round_trips_or_refuses(
    names: list[str], values: list[float], stamp: float, flavor: str
) -> None:
    try:
        msg = convert.joint_state(names, values, stamp, flavor=flavor)  # type: ignore[arg-type]
    except PbdError:
        assert len(values) != len(names) or not math.isfinite(stamp) or stamp < 0 or stamp >= 2**31
        return
    got_names, got_q, got_t = convert.joint_state_arrays(msg)
    assert got_names == tuple(names)
    assert _same(got_q, values)
    assert abs(got_t - stamp) <= 1e-9 * max(1.0, abs(stamp))
    if flavor == "rosbags":
        store = convert.typestore()
        back = store.deserialize_cdr(store.serialize_cdr(msg, convert.JOINT_STATE),
                                     convert.JOINT_STATE)
        assert _same(convert.joint_state_arrays(back)[1], values)


@SETTINGS
@given(names=st.permutations(WAM + EXTRA).map(lambda p: list(p[: 4 + len(p) % 8])),
       values=st.lists(huge_or_nice, min_size=0, max_size=12),
       wanted=st.lists(st.sampled_from(WAM + EXTRA), max_size=8, unique=True))
def test_positions_by_name_maps_by_name_or_refuses(
    names: list[str], values: list[float], wanted: list[str]
) -> None:
    store = convert.typestore()
    msg = store.types[convert.JOINT_STATE](
        header=store.types["std_msgs/msg/Header"](
            stamp=store.types["builtin_interfaces/msg/Time"](sec=1, nanosec=2), frame_id=""),
        name=names, position=np.asarray(values, dtype=np.float64),
        velocity=np.zeros(0), effort=np.zeros(0),
    )
    try:
        got = convert.positions_by_name(msg, wanted)
    except PbdError:
        assert len(values) != len(names) or not set(wanted) <= set(names)
        return
    expected = [values[names.index(w)] for w in wanted]
    assert _same(got, expected)


@SETTINGS
@given(m=st.integers(0, 6), j=st.integers(0, 8), extra_t=st.integers(-1, 1),
       fill=huge_or_nice, times=st.lists(stamp_st, max_size=8),
       flavor=st.sampled_from(["rosbags", "rclpy"]))
@pytest.mark.slow
def test_joint_trajectory_round_trips_or_refuses(
    m: int, j: int, extra_t: int, fill: float, times: list[float], flavor: str
) -> None:
    names = [f"j{i}" for i in range(j)]
    Q = np.full((m, j), fill)
    T = (np.asarray(times, dtype=float)[: max(0, m + extra_t)] if times
         else np.linspace(0.0, 1.0, max(0, m + extra_t)))
    try:
        msg = convert.joint_trajectory(names, Q, T, flavor=flavor)  # type: ignore[arg-type]
    except PbdError:
        timed = not T.size or bool(np.all(np.isfinite(T)) and np.all(np.diff(T) >= 0)
                                   and T[0] >= 0 and T[-1] < 2**31)
        assert len(T) != m or not timed  # a well-formed trajectory is never refused
        return
    got_names, got_Q, got_T = convert.joint_trajectory_arrays(msg)
    assert got_names == tuple(names)
    assert _same(got_Q, Q)
    assert np.allclose(got_T, T, rtol=1e-12, atol=1e-9)


@SETTINGS
@given(m=st.integers(0, 5), fill=huge_or_nice, rot=st.booleans(),
       shape=st.sampled_from([(4, 4), (3,), (3, 3), (4,), (0,)]),
       flavor=st.sampled_from(["rosbags", "rclpy"]))
def test_path_round_trips_or_refuses(
    m: int, fill: float, rot: bool, shape: tuple[int, ...], flavor: str
) -> None:
    if shape == (4, 4):
        H = np.broadcast_to(np.eye(4), (m, 4, 4)).copy()
        H[:, :3, 3] = fill
        if not rot:
            H[:, :3, :3] = fill
        poses = H
    else:
        poses = np.full((m, *shape), fill)
    try:
        msg = convert.path(poses, flavor=flavor)  # type: ignore[arg-type]
    except PbdError:
        # refused only for a shape that is no pose, a value that is not finite, or (with
        # the rotation kept) a rotation part that is not a rotation
        assert shape not in ((4, 4), (3,)) or not math.isfinite(fill) or (
            shape == (4, 4) and not rot and m > 0)
        return
    got = convert.path_arrays(msg)
    assert got.shape == (m, 4, 4)
    want = poses if poses.ndim == 3 else np.asarray(poses)
    assert _same(got[:, :3, 3], want[:, :3, 3] if want.ndim == 3 else want)
    assert np.all(np.isfinite(got[:, :3, :3]))


@SETTINGS
@given(t=stamp_st)
def test_stamp_conversions(t: float) -> None:
    try:
        sec, nanosec = convert.sec_to_stamp(t)
    except PbdError:
        assert not math.isfinite(t) or t < 0 or t >= 2**31
        return
    assert 0 <= nanosec < 1_000_000_000 and 0 <= sec < 2**31
    assert abs(sec + nanosec * 1e-9 - t) <= 1e-9 * max(1.0, t)


@SETTINGS
@given(q=st.lists(st.lists(huge_or_nice, min_size=3, max_size=3), min_size=0, max_size=5),
       extra_t=st.integers(-1, 1), dt=st.sampled_from([0.1, 0.0, -0.1]))
@pytest.mark.slow
def test_plan_bag_round_trips_or_refuses(
    tmp_path_factory: pytest.TempPathFactory, q: list[list[float]], extra_t: int, dt: float
) -> None:
    Q = np.asarray(q, dtype=float).reshape(-1, 3)
    T = np.arange(max(0, len(Q) + extra_t)) * dt
    out = tmp_path_factory.mktemp("plan") / "plan"
    try:
        write_plan_arrays(out, ["a", "b", "c"], Q, T, np.nan_to_num(Q))
    except PbdError:
        assert not out.exists()
        assert len(T) != len(Q) or not np.all(np.isfinite(Q)) or (dt < 0 and len(T) > 1)
        return
    got = read_plan(out)
    assert _same(got.configurations, Q) and np.allclose(got.time_from_start, T)


# ------------------------------------------------------------------- bag loading


def _write_rows(path: Path, rows: Sequence[tuple[Sequence[str], Sequence[float], int, int]],
                receive: Sequence[int]) -> Path:
    store = convert.typestore()
    js = store.types[convert.JOINT_STATE]
    hdr = store.types["std_msgs/msg/Header"]
    tm = store.types["builtin_interfaces/msg/Time"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/joint_states", convert.JOINT_STATE, typestore=store)
        for (names, q, sec, nsec), rt in zip(rows, receive, strict=True):
            msg = js(header=hdr(stamp=tm(sec=sec, nanosec=nsec), frame_id=""), name=list(names),
                     position=np.asarray(q, dtype=np.float64), velocity=np.zeros(0),
                     effort=np.zeros(0))
            writer.write(conn, rt, store.serialize_cdr(msg, convert.JOINT_STATE))
    return path


@st.composite
def joint_state_bags(draw: st.DrawFn) -> tuple[list[tuple[list[str], list[float], int, int]],
                                               list[int], dict[int, dict[str, float]]]:
    """Rows of a /joint_states bag with realistic and hostile variations; ``truth`` maps
    each well-formed row to its positions by joint name so a correct reading can be
    checked."""
    n = draw(st.integers(0, 30))
    base = draw(st.permutations(WAM + EXTRA[: draw(st.integers(0, 4))]))
    rows, truth, receive = [], {}, []
    t = draw(st.integers(0, 2**31 - 100))
    for k in range(n):
        names = list(base)
        if draw(st.integers(0, 9)) == 0:
            names = list(draw(st.permutations(names)))
        if draw(st.integers(0, 14)) == 0 and names:
            names = names[1:]  # a joint goes missing
        q = [draw(st.floats(-3, 3)) for _ in names]
        kind = draw(st.integers(0, 24))
        if kind == 0 and q:
            q[draw(st.integers(0, len(q) - 1))] = draw(st.sampled_from([math.nan, math.inf,
                                                                        -math.inf]))
        elif kind == 1:
            q = q[:-1]  # fewer positions than names
        elif kind == 2:
            q = [*q, 0.5]
        elif kind == 3 and q:
            q[0] = draw(st.sampled_from([1e300, -1e300, 5e-324]))
        step = draw(st.sampled_from([2_000_000] * 6 + [0, -2_000_000, 1_000_000_000]))
        t = max(0, t + step)
        rows.append((names, q, t // 1_000_000_000, t % 1_000_000_000))
        receive.append(k * 2_000_000 + 1)
        if len(q) == len(names):
            truth[k] = dict(zip(names, q, strict=True))
    return rows, receive, truth


@SETTINGS
@given(bag=joint_state_bags(), select=st.booleans(), reorder=st.booleans())
@pytest.mark.slow
def test_bag_loading_correct_or_pbd_error(
    tmp_path_factory: pytest.TempPathFactory,
    bag: tuple[list[tuple[list[str], list[float], int, int]], list[int],
               dict[int, dict[str, float]]],
    select: bool, reorder: bool,
) -> None:
    rows, receive, truth = bag
    path = _write_rows(tmp_path_factory.mktemp("b") / "demo_000", rows, receive)
    try:
        demo = read_demonstration(path, joint_names=WAM if select else None, reorder=reorder)
    except PbdError as err:
        assert str(err)
        stamps = [sec * 1_000_000_000 + nsec for _, _, sec, nsec in rows]
        clean = (len(rows) >= 2 and len(truth) == len(rows)
                 and all(names == rows[0][0] for names, _, _, _ in rows)
                 and all(abs(v) <= 3.0 for _, q, _, _ in rows for v in q)
                 and all(0 < b - a <= 2_000_000 for a, b in itertools.pairwise(stamps)))
        assert not clean, f"a clean bag was refused: {err}"
        return
    assert isinstance(demo, Demonstration)
    assert np.all(np.isfinite(demo.positions)) and np.all(np.diff(demo.stamps) > 0)
    if select:
        assert demo.joint_names == WAM
    by_stamp: dict[float, list[dict[str, float]]] = {}
    # a bag whose usable header stamps are all zero is timed by the receive times
    unstamped = all(rows[k][2] == 0 and rows[k][3] == 0 for k in truth)
    for k, (_names, _q, sec, nsec) in enumerate(rows):
        if k in truth:
            t = (receive[k] // 1_000_000_000 + (receive[k] % 1_000_000_000) * 1e-9
                 if unstamped else sec + nsec * 1e-9)
            by_stamp.setdefault(t, []).append(truth[k])
    for t, q in zip(demo.stamps, demo.positions, strict=True):
        candidates = [[c.get(nm, math.nan) for nm in demo.joint_names]
                      for c in by_stamp.get(float(t), [])]
        assert any(np.array_equal(q, c) for c in candidates), (t, q)


# ------------------------------------------------------------------- corrupted MCAP


@pytest.fixture(scope="module")
def chunked_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Demonstration,
                                                                    list[tuple[int, int, int]]]:
    """A 3000-message demo bag written the recorder's way (a chunk every 200 messages);
    ``(path, demo, [(chunk_start, chunk_end, messages before its end)])``."""
    from fuzz import recorder_style_bag
    from mcap.reader import make_reader

    rng = np.random.default_rng(7)
    t = 1_700_000_000.0 + np.arange(3000) * 0.002
    Q = np.cumsum(rng.normal(0, 1e-3, (3000, 7)), axis=0)
    demo = Demonstration.from_samples("demo_000", WAM, t, Q)
    path = recorder_style_bag(tmp_path_factory.mktemp("fuzz") / "demo_000", demo, every=200,
                              schema_chunk=True)
    with (path / "demo_000.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    demo = read_demonstration(path)  # the reference: stamps as stored (ns)
    spans = sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length)
                   for c in summary.chunk_indexes)
    # chunk 0 holds the schema and the channel; chunk k >= 1 messages 200 (k-1) .. 200 k - 1
    return path, demo, [(a, b, 200 * k) for k, (a, b) in enumerate(spans)]


def _copy(src: Path, dst: Path, data: bytes, metadata: bool) -> Path:
    dst.mkdir()
    (dst / "demo_000.mcap").write_bytes(data)
    if metadata:
        (dst / "metadata.yaml").write_text((src / "metadata.yaml").read_text())
    return dst


FUZZ_COUNTS: dict[str, int] = {}


@pytest.mark.slow
def test_truncation_at_every_chunk_boundary(
    chunked_bag: tuple[Path, Demonstration, list[tuple[int, int, int]]], tmp_path: Path
) -> None:
    src, demo, chunks = chunked_bag
    data = (src / "demo_000.mcap").read_bytes()
    assert len(chunks) == 16
    tried = 0
    for k, (_start, end, complete) in enumerate(chunks):
        for delta in (-1, 0, 1):
            cut = end + delta
            bag = _copy(src, tmp_path / f"c{k}_{delta + 1}", data[:cut], metadata=k % 2 == 0)
            tried += 1
            if k == 0:
                with pytest.raises(BagError, match=r"demo_000.*no .*message could be recovered"):
                    read_demonstration(bag)
                continue
            got = read_demonstration(bag)
            n = len(got)
            # every message of every chunk that ends before the cut is back (a cut inside
            # a chunk keeps at least the chunks before it)
            assert n == complete if delta >= 0 else complete - 200 <= n <= complete
            assert np.array_equal(got.positions, demo.positions[:n])
            assert np.array_equal(got.stamps, demo.stamps[:n])
            assert any("recovered" in note for note in got.notes)
            report = recover_bag(bag)
            assert report.rewritten and report.total == n
            with Reader(bag) as reader:  # a complete bag again: index, footer, metadata
                assert reader.message_count == n
            again = read_demonstration(bag)
            assert np.array_equal(again.positions, got.positions) and not again.notes
            assert (bag / "demo_000.mcap.damaged").read_bytes() == data[:cut]
    FUZZ_COUNTS["truncations"] = tried


@pytest.mark.slow
def test_flipped_bytes_recover_what_is_readable(
    chunked_bag: tuple[Path, Demonstration, list[tuple[int, int, int]]], tmp_path: Path
) -> None:
    src, demo, chunks = chunked_bag
    data = (src / "demo_000.mcap").read_bytes()
    rng = np.random.default_rng(11)
    truth = dict(zip(demo.stamps.tolist(), demo.positions, strict=True))
    positions = [int(x) for x in rng.integers(0, len(data), 120)]
    positions += [int(rng.integers(a + 9, b)) for a, b, _ in chunks[1:]]
    outcomes = {"read": 0, "refused": 0, "partial": 0}
    for i, pos in enumerate(positions):
        bad = bytearray(data)
        bad[pos] ^= int(rng.integers(1, 256))
        bag = _copy(src, tmp_path / f"f{i}", bytes(bad), metadata=i % 3 != 0)
        try:
            got = read_demonstration(bag)
        except PbdError as err:
            assert "demo_000" in str(err)
            outcomes["refused"] += 1
        else:
            outcomes["read"] += 1
            outcomes["partial"] += len(got) < len(demo)
            for t, q in zip(got.stamps.tolist(), got.positions, strict=True):
                assert t in truth and np.array_equal(q, truth[t]), (pos, t)
            if len(got) < len(demo):
                assert got.notes, pos
        if i % 5 == 0:
            try:
                report = recover_bag(bag)
            except PbdError:
                continue
            assert report.total <= len(demo)
    # a flip inside one chunk costs that chunk only: the other 14 chunks still read
    FUZZ_COUNTS["flips"] = len(positions)
    assert outcomes["read"] > 0.8 * len(positions), outcomes


@pytest.mark.slow
def test_damaged_chunk_in_the_middle_keeps_what_decodes_before_the_damage(
    chunked_bag: tuple[Path, Demonstration, list[tuple[int, int, int]]], tmp_path: Path
) -> None:
    """A chunk written the recorder's way (zstd blocks every 8 KiB, no segment CRCs): a
    flipped byte that zstd's decoder trips over keeps the messages of the blocks before
    it; one only the frame checksum notices costs the chunk (it cannot be located)."""
    src, demo, chunks = chunked_bag
    a, b, _ = chunks[5]  # messages 800..999
    kinds = {"prefix": 0, "lost": 0}
    for k, pos in enumerate(range(a + 200, b - 100, (b - a - 300) // 12)):
        data = bytearray((src / "demo_000.mcap").read_bytes())
        data[pos] ^= 0xFF
        bag = _copy(src, tmp_path / f"demo_{k:03d}", bytes(data), metadata=True)
        got = read_demonstration(bag)
        kept = len(got) - (len(demo) - 200)
        assert 0 <= kept < 200, (pos, kept)
        expect = np.concatenate([demo.stamps[: 800 + kept], demo.stamps[1000:]])
        assert np.array_equal(got.stamps, expect), pos
        note = next(n for n in got.notes if "damaged" in n)
        if kept:
            kinds["prefix"] += 1
            assert f"kept {kept} of 200 message(s)" in note and "before the damage" in note
        else:
            kinds["lost"] += 1
            assert "of 200 message(s) lost" in note, note
        if k == 0:
            report = recover_bag(bag)
            assert report.total == len(got) and any("damaged" in p for p in report.problems)
    assert kinds["prefix"] >= 1, kinds


def test_garbage_and_empty_files_are_bag_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    tried = 0
    for i, blob in enumerate([b"", b"\x89MCAP0\r\n", b"\x89MCAP0\r\n" + bytes(100),
                              b"\x89MCAP0\r\n" + rng.bytes(5000), rng.bytes(64)]):
        d = tmp_path / f"demo_{i:03d}"
        d.mkdir()
        (d / f"{d.name}.mcap").write_bytes(blob)
        for fn in (read_demonstration, recover_bag):
            tried += 1
            with pytest.raises(BagError, match=d.name):
                fn(d)
    src = write_demonstration(Demonstration.from_samples(
        "x", WAM, [0.0, 0.1], np.array([[0.0] * 7, [0.1] * 7])), tmp_path / "demo_ok")
    assert not recover_bag(src).rewritten


# ------------------------------------------------------------------- raw decoders


@SETTINGS
@given(data=st.one_of(st.binary(max_size=40),
                      st.tuples(st.sampled_from([b"\0\0", b"\0\1"]), st.binary(min_size=10,
                                max_size=30)).map(lambda p: p[0] + p[1])))
def test_header_stamp_ns_of_arbitrary_bytes(data: bytes) -> None:
    try:
        got = convert.header_stamp_ns(data)
    except PbdError:
        return
    if got is None:
        return
    assert isinstance(got, int) and 0 < got < 2**31 * 1_000_000_000
    fmt = "<iI" if data[1] == 1 else ">iI"
    sec, nanosec = struct.unpack_from(fmt, data, 4)
    assert got == sec * 1_000_000_000 + nanosec and nanosec < 1_000_000_000


hostile = st.one_of(st.floats(-2.0, 2.0), st.sampled_from([math.nan, math.inf, -math.inf,
                                                           0.0, 1e300, -1e300, 1e-310]))


def _pose(store: object, p: Sequence[float], q: Sequence[float], frame: str = "") -> object:
    types = store.types  # type: ignore[attr-defined]
    return types["geometry_msgs/msg/PoseStamped"](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=5, nanosec=0), frame_id=frame),
        pose=types["geometry_msgs/msg/Pose"](
            position=types["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
            orientation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))


def _proper(H: np.ndarray) -> bool:
    R = H[..., :3, :3]
    return bool(np.all(np.isfinite(H)) and np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3),
                                                       atol=1e-9)
                and np.all(np.linalg.det(R) > 0))


@SETTINGS
@given(poses=st.lists(st.tuples(st.lists(hostile, min_size=3, max_size=3),
                                st.lists(hostile, min_size=4, max_size=4)),
                      min_size=1, max_size=6))
@pytest.mark.slow
def test_read_task_frame_of_hostile_poses(
    tmp_path_factory: pytest.TempPathFactory,
    poses: list[tuple[list[float], list[float]]],
) -> None:
    from pbd_msgs_py.read import read_task_frame

    store = convert.typestore()
    path = tmp_path_factory.mktemp("tf") / "demo_000"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conn = writer.add_connection("/pbd/task_frame", "geometry_msgs/msg/PoseStamped",
                                     typestore=store)
        for k, (p, q) in enumerate(poses):
            msg = _pose(store, p, q, "wam_base" if k % 2 else "")
            writer.write(conn, k + 1, store.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))
    try:
        T, notes = read_task_frame(path)
    except BagError as err:
        assert "demo_000" in str(err)
        return
    assert T is not None and _proper(T) and notes
    # only unit quaternions and finite positions are taken
    good = [(p, q) for p, q in poses if np.all(np.isfinite(p + q))
            and abs(np.linalg.norm(q) - 1.0) < 1e-3]
    assert good


@SETTINGS
@given(poses=st.lists(st.tuples(st.lists(hostile, min_size=3, max_size=3),
                                st.lists(hostile, min_size=4, max_size=4)), max_size=6))
def test_path_arrays_of_hostile_messages(poses: list[tuple[list[float], list[float]]]) -> None:
    store = convert.typestore()
    types = store.types
    msg = types[convert.PATH](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="wam_base"),
        poses=[_pose(store, p, q) for p, q in poses])
    try:
        H = convert.path_arrays(msg)
    except PbdError:
        assert not all(np.all(np.isfinite(p + q)) for p, q in poses)
        return
    assert H.shape == (len(poses), 4, 4) and _proper(H)
    assert np.array_equal(H[:, :3, 3], np.array([p for p, _ in poses]).reshape(-1, 3))


@SETTINGS
@given(names=st.lists(st.sampled_from(WAM + EXTRA), max_size=8),
       points=st.lists(st.tuples(st.lists(hostile, max_size=9), st.integers(-2**31, 2**31 - 1),
                                 st.integers(0, 2**32 - 1)), max_size=5))
def test_joint_trajectory_arrays_of_hostile_messages(
    names: list[str], points: list[tuple[list[float], int, int]]
) -> None:
    types = convert.typestore().types
    empty = np.zeros(0)
    msg = types[convert.JOINT_TRAJECTORY](
        header=types["std_msgs/msg/Header"](
            stamp=types["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="wam_base"),
        joint_names=names,
        points=[types["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.asarray(q, dtype=np.float64), velocities=empty, accelerations=empty,
            effort=empty, time_from_start=types["builtin_interfaces/msg/Duration"](
                sec=sec, nanosec=ns)) for q, sec, ns in points])
    try:
        got_names, Q, T = convert.joint_trajectory_arrays(msg)
    except PbdError:
        assert any(len(q) != len(names) for q, _, _ in points)
        return
    assert got_names == tuple(names)
    assert Q.shape == (len(points), len(names)) and T.shape == (len(points),)
    assert _same(Q, np.array([q for q, _, _ in points]).reshape(len(points), len(names)))
    assert np.all(np.isfinite(T))


@st.composite
def good_bag_with_strays(draw: st.DrawFn) -> tuple[list[tuple[list[str], list[float], int, int]],
                                                   list[int], dict[str, int]]:
    """300..500 good 500 Hz rows with a few (<= 1 %) hostile ones in between; returns the
    rows, the index of each good row's sample, and the hostile kinds used."""
    n = draw(st.integers(300, 500))
    t0 = draw(st.integers(0, 2**30)) * 1_000_000
    rows: list[tuple[list[str], list[float], int, int]] = []
    good: list[int] = []
    slots = sorted(draw(st.sets(st.integers(1, n // 10 - 2), min_size=1, max_size=n // 100)))
    strays = {10 * s + draw(st.integers(0, 5)) for s in slots}
    kinds: dict[str, int] = {}
    names = list(draw(st.permutations(WAM + EXTRA[2:])))  # arm driver: no finger joints
    for k in range(n):
        t = t0 + 2_000_000 * k
        q = [0.001 * k + 0.1 * i for i in range(len(names))]
        row = (names, q, t // 1_000_000_000, t % 1_000_000_000)
        if k in strays:
            kind = draw(st.sampled_from(["length", "nonfinite", "missing", "stamp"]))
            kinds[kind] = kinds.get(kind, 0) + 1
            if kind == "length":
                row = (names, q[:-1], *row[2:])
            elif kind == "nonfinite":
                bad = list(q)
                bad[names.index(draw(st.sampled_from(WAM)))] = draw(
                    st.sampled_from([math.nan, math.inf, -math.inf]))
                row = (names, bad, *row[2:])
            elif kind == "missing":
                gone = draw(st.sampled_from(WAM))
                keep = [i for i, nm in enumerate(names) if nm != gone]
                row = ([names[i] for i in keep], [q[i] for i in keep], *row[2:])
            else:
                shift = draw(st.sampled_from([-1, 1])) * draw(st.integers(5, 2000)) * 1_000_000
                s = t + shift
                row = (names, q, s // 1_000_000_000, s % 1_000_000_000)
        else:
            good.append(k)
        rows.append(row)
        if draw(st.integers(0, 20)) == 0:  # a hand driver publishing on the same topic
            rows.append((["finger_1", "finger_2"], [0.5, 0.6], *row[2:]))
    return rows, good, kinds


@settings(max_examples=15, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                 HealthCheck.data_too_large])
@given(bag=good_bag_with_strays())
def test_a_few_hostile_rows_among_good_ones_are_skipped(
    tmp_path_factory: pytest.TempPathFactory,
    bag: tuple[list[tuple[list[str], list[float], int, int]], list[int], dict[str, int]],
) -> None:
    rows, good, kinds = bag
    path = _write_rows(tmp_path_factory.mktemp("s") / "demo_000", rows,
                       [k * 1_000_000 + 1 for k in range(len(rows))])
    demo = read_demonstration(path)
    assert len(demo) == len(good)
    cols = [demo.joint_names.index(w) for w in WAM]
    want = np.array([[0.001 * k + 0.1 * i for i in range(9)] for k in good])
    names = list(rows[0][0])
    assert np.allclose(demo.positions[:, cols], want[:, [names.index(w) for w in WAM]],
                       rtol=0, atol=1e-12)
    words = {"length": "differ in length", "nonfinite": "NaN", "missing": "lacking",
             "stamp": "out of order"}
    for kind, count in kinds.items():
        assert any(f"skipped {count} " in n and words[kind] in n for n in demo.notes), demo.notes
