"""Hostile files and arguments: bags, metadata, model files, the command line (issue 12).

Real MCAP bags are written and read back, real model directories are damaged, and the
command line runs as a subprocess where its exit status and stderr are the point
(status 2 and one line naming the file, never a traceback). Every refusal is checked
beside a clean input that is accepted.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from pbd_core.demonstration import Demonstration
from pbd_core.errors import BagError, DemonstrationError, ModelError, PbdError, PlanningError
from pbd_core.model import TaskModel
from pbd_core.robot import RobotModel
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from pbd_msgs_py.recover import recover_bag
from pbd_msgs_py.write import write_demonstration, write_plan_arrays

ROOT = Path(__file__).resolve().parents[1]
BAGS = ROOT / "bags"
sys.path.insert(0, str(ROOT / "bench"))
from fuzz import synthetic_demo  # noqa: E402
from model_edits import edited_model, half_swept  # noqa: E402

WAM = tuple(f"wam_j{i}" for i in range(1, 8))
T0 = 1_700_000_000.0


def pbd(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pbd_nodes.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout)


def refused(r: subprocess.CompletedProcess[str], *needles: str) -> str:
    """The one error line of a refused command (status 2; notes ``pbd: ...`` aside)."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("pbd: ")]
    assert len(lines) == 1, r.stderr
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@contextlib.contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """Fail instead of hanging (a FIFO opened for reading blocks until a writer comes)."""
    def alarm(*_: object) -> None:
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def demo(seconds: float = 4.0, seed: int = 0, name: str = "demo_000") -> Demonstration:
    """A 500 Hz WAM demonstration near the artist start, inside the joint limits."""
    return synthetic_demo(seconds, seed, name)


@pytest.fixture(scope="module")
def clean_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demonstration(demo(), tmp_path_factory.mktemp("clean") / "demo_000")


def copy_bag(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


# --------------------------------------------------------------------------- chunks


def chunk_table(mcap_file: Path) -> list[tuple[int, int, int, int]]:
    """``(start offset, log-time span ns, uncompressed bytes, record length)`` per chunk,
    from the MCAP summary (read with the ``mcap`` library), CRCs validated."""
    from mcap.reader import make_reader

    with mcap_file.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        n = sum(1 for _ in reader.iter_messages())
    rows = [(c.chunk_start_offset, c.message_end_time - c.message_start_time,
             c.uncompressed_size, c.chunk_length) for c in summary.chunk_indexes]
    assert n == summary.statistics.message_count
    return sorted(rows)


def test_the_committed_bags_have_chunks_of_at_most_half_a_second_or_256_kib() -> None:
    from pbd_msgs_py.scan import CHUNK_BYTES

    files = sorted(BAGS.rglob("*.mcap"))
    assert len(files) >= 150
    for f in files:
        for _, span, size, _ in chunk_table(f):
            assert span <= 500_000_000 and size <= CHUNK_BYTES, (f, span, size)


def test_rechunking_an_old_bag_keeps_every_message(tmp_path: Path) -> None:
    from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

    from pbd_msgs_py import convert
    from pbd_msgs_py.recover import rechunk_bag
    from pbd_msgs_py.write import JointStateCdr

    d = demo(seconds=6.0)
    old = tmp_path / "demo_000"  # as pbd wrote bags before: rosbags' own 1 MiB chunks
    store = convert.typestore()
    writer = Writer(old, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    with writer:
        conn = writer.add_connection("/joint_states", convert.JOINT_STATE, typestore=store)
        cdr = JointStateCdr(d.joint_names, store)
        for t, q in zip(d.stamps.tolist(), d.positions, strict=True):
            writer.write(conn, round(t * 1e9), cdr.serialize(t, q))
    assert max(span for _, span, _, _ in chunk_table(old / "demo_000.mcap")) > 5e8
    before = read_demonstration(old)
    counts = rechunk_bag(old)
    assert counts == {"/joint_states": len(d.stamps)}
    assert max(span for _, span, _, _ in chunk_table(old / "demo_000.mcap")) <= 5e8
    after = read_demonstration(old)
    np.testing.assert_array_equal(after.positions, before.positions)
    np.testing.assert_array_equal(after.stamps, before.stamps)
    assert sorted(p.name for p in old.iterdir()) == ["demo_000.mcap", "metadata.yaml"]
    # a damaged bag is not rechunked: it is recovered (its originals kept)
    data = bytearray((old / "demo_000.mcap").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (old / "demo_000.mcap").write_bytes(bytes(data))
    with pytest.raises(BagError, match="recover it first"):
        rechunk_bag(old)
    assert (old / "demo_000.mcap").read_bytes() == bytes(data)


@pytest.mark.slow
def test_every_bag_pbd_writes_has_chunks_of_at_most_half_a_second_or_256_kib(
        tmp_path: Path) -> None:
    from pbd_core.scenarios import generate
    from pbd_msgs_py.scan import CHUNK_BYTES
    from pbd_msgs_py.scenario_bags import write_scenario

    d = demo(seconds=10.0)
    frames = [(float(t), np.eye(4)) for t in d.stamps[::250]]
    bags = {"demo": write_demonstration(d, tmp_path / "demo_000", task_frame_poses=frames)}
    M = 3000  # a plan whose Path message alone is larger than 256 KiB
    Q = np.tile(d.positions[:1], (M, 1))
    bags["plan"] = write_plan_arrays(tmp_path / "plan", WAM, Q, np.linspace(0, 30, M),
                                     np.tile(np.eye(4), (M, 1, 1)))
    bags["scenario"] = write_scenario(generate("perturbation", seed=0, max_demos=1),
                                      tmp_path / "scenario")[0]
    cut = copy_bag(bags["demo"], tmp_path / "cut")
    data = (cut / "demo_000.mcap").read_bytes()
    (cut / "demo_000.mcap").write_bytes(data[: len(data) // 2])
    (cut / "metadata.yaml").unlink()
    assert recover_bag(cut).rewritten
    bags["recovered"] = cut
    for what, bag in bags.items():
        (mcap_file,) = bag.glob("*.mcap")
        rows = chunk_table(mcap_file)
        spans = [span for _, span, _, _ in rows]
        assert max(spans) <= 0.5e9, (what, max(spans))
        small = [size for _, _, size, _ in rows if size <= CHUNK_BYTES]
        assert len(small) >= len(rows) - (1 if what == "plan" else 0), (what, rows)
        if what in ("demo", "scenario", "recovered"):
            assert len(rows) >= 8, (what, len(rows))  # seconds of data: many chunks
    assert len(chunk_table(bags["plan"] / "plan.mcap")) == 2  # one message per chunk
    back = read_demonstration(bags["demo"])
    assert back.notes == ("task frame: robust mean of 20 /pbd/task_frame pose(s)",)


# --------------------------------------------------------------------------- D1, D2


@pytest.mark.slow
def test_d1_a_flipped_byte_inside_a_chunk_costs_only_its_damaged_segments(
        clean_bag: Path, tmp_path: Path) -> None:
    full = read_demonstration(clean_bag)
    truth = {t: q.tobytes() for t, q in zip(full.stamps.tolist(), full.positions, strict=True)}
    data = (clean_bag / "demo_000.mcap").read_bytes()
    rows = chunk_table(clean_bag / "demo_000.mcap")
    per_chunk = len(full) / len(rows)
    rng = np.random.default_rng(5)
    lost = []
    for i, (start, _, _, length) in enumerate(rows[1:-1]):
        bad = bytearray(data)
        pos = int(rng.integers(start + 80, start + length - 8))  # inside the chunk's data
        bad[pos] ^= 0x5A
        bag = tmp_path / f"demo_{i:03d}"
        bag.mkdir()
        (bag / "demo_000.mcap").write_bytes(bytes(bad))
        shutil.copy(clean_bag / "metadata.yaml", bag)
        got = read_demonstration(bag)
        for t, q in zip(got.stamps.tolist(), got.positions, strict=True):
            assert truth[t] == q.tobytes()  # nothing returned that was not recorded
        lost.append(len(full) - len(got))
        assert lost[-1] <= per_chunk + 1
        if lost[-1]:
            assert any("damaged" in n and "kept" in n and "segment CRCs" in n
                       for n in got.notes), got.notes
    # a chunk holds 0.5 s; the CRC of every 8 KiB of it keeps the undamaged segments
    assert np.median(lost) < 0.5 * per_chunk, lost
    bag = tmp_path / "demo_000"
    report = recover_bag(bag)
    assert report.rewritten and any("segment CRCs" in p for p in report.problems)
    again = read_demonstration(bag)
    assert len(again) == len(full) - lost[0] and not again.notes
    r = pbd("recover", str(tmp_path / "demo_001"))
    assert r.returncode == 0 and "kept" in r.stdout, r.stdout + r.stderr


def test_d2_a_damaged_file_magic_does_not_cost_an_intact_demo(
        clean_bag: Path, tmp_path: Path) -> None:
    full = read_demonstration(clean_bag)
    bag = copy_bag(clean_bag, tmp_path / "demo_000")
    data = bytearray((bag / "demo_000.mcap").read_bytes())
    data[2] ^= 0x04
    (bag / "demo_000.mcap").write_bytes(bytes(data))
    got = read_demonstration(bag)
    assert np.array_equal(got.positions, full.positions)
    assert any("magic is damaged" in n and "read the records after it" in n for n in got.notes)
    assert recover_bag(bag).rewritten and not read_demonstration(bag).notes
    garbage = tmp_path / "demo_001"
    garbage.mkdir()
    (garbage / "demo_001.mcap").write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(BagError, match="not an MCAP file"):
        read_demonstration(garbage)


# --------------------------------------------------------------------------- metadata


def _edit(text: str, case: str) -> str:
    if case == "invalid yaml":
        return "rosbag2_bagfile_information: [\n  version: 9\n"
    if case == "wrong counts":
        return text.replace("message_count: 2000", "message_count: 17")
    if case == "../ path":
        return text.replace("- demo_000.mcap", "- ../elsewhere/demo_000.mcap").replace(
            "path: demo_000.mcap", "path: ../elsewhere/demo_000.mcap")
    if case == "absolute path":
        return text.replace("- demo_000.mcap", "- /etc/demo_000.mcap")
    if case == "version 999":
        return text.replace("version: 9", "version: 999")
    if case == "missing keys":
        return "rosbag2_bagfile_information:\n  version: 9\n"
    if case == "files: []":
        lines, out, skip = text.splitlines(), [], False
        for line in lines:
            if line.startswith(("  files:", "  relative_file_paths:")):
                out.append(line.split(":")[0] + ": []")
                skip = True
                continue
            if skip and line.startswith(("  -", "    ")):
                continue
            skip = False
            out.append(line)
        return "\n".join(out) + "\n"
    if case == "wrong topic type":
        return text.replace("type: sensor_msgs/msg/JointState", "type: std_msgs/msg/String")
    raise AssertionError(case)


METADATA_CASES = {
    "invalid yaml": "not valid YAML",
    "wrong counts": "counts 17 /joint_states message(s), the MCAP holds 2000",
    "../ path": "outside the bag directory; not read",
    "absolute path": "outside the bag directory; not read",
    "version 999": "version 999",
    "missing keys": "lacks storage_identifier, message_count",
    "files: []": "lists no files; read demo_000.mcap",
    "wrong topic type": "the type std_msgs/msg/String, the MCAP's schema "
                        "sensor_msgs/msg/JointState",
}


@pytest.mark.slow
def test_metadata_problems_are_noted_and_the_mcap_content_is_used(
        clean_bag: Path, tmp_path: Path) -> None:
    full = read_demonstration(clean_bag)
    assert full.notes == ()  # a clean bag: no note at all
    text = (clean_bag / "metadata.yaml").read_text()
    for k, (case, expected) in enumerate(METADATA_CASES.items()):
        bag = copy_bag(clean_bag, tmp_path / f"demo_{k:03d}")
        (bag / "metadata.yaml").write_text(_edit(text, case))
        got = read_demonstration(bag)
        assert np.array_equal(got.positions, full.positions), case
        assert any(expected in n for n in got.notes), (case, got.notes)
        assert all("metadata.yaml" in n for n in got.notes), (case, got.notes)
        report = recover_bag(bag)  # metadata rebuilt from the MCAP, the old one kept
        assert report.rewritten and (bag / "metadata.yaml.damaged").read_text() == _edit(
            text, case)
        assert read_demonstration(bag).notes == ()


def test_a_listed_file_outside_the_bag_is_never_read(clean_bag: Path, tmp_path: Path) -> None:
    (tmp_path / "elsewhere").mkdir()
    copy_bag(clean_bag, tmp_path / "elsewhere" / "x")
    bag = tmp_path / "demo_000"
    bag.mkdir()
    text = (clean_bag / "metadata.yaml").read_text()
    (bag / "metadata.yaml").write_text(text.replace("- demo_000.mcap",
                                                    "- ../elsewhere/x/demo_000.mcap"))
    with pytest.raises(BagError, match=r"demo_000: holds no .mcap file to read"):
        read_demonstration(bag)
    assert len(read_demonstration(tmp_path / "elsewhere" / "x")) == 2000


def test_empty_bag_is_said_only_when_the_mcap_is_empty(clean_bag: Path, tmp_path: Path) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer

    from pbd_msgs_py import convert

    empty = tmp_path / "demo_000"
    with Writer(empty, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        writer.add_connection("/joint_states", convert.JOINT_STATE,
                              typestore=convert.typestore())
    with pytest.raises(BagError, match="empty bag: 0 messages"):
        read_demonstration(empty)
    claims_none = copy_bag(clean_bag, tmp_path / "demo_001")
    (claims_none / "metadata.yaml").write_text(_edit(
        (clean_bag / "metadata.yaml").read_text(), "files: []"))
    assert len(read_demonstration(claims_none)) == 2000


# --------------------------------------------------------------------------- not files


@pytest.mark.slow
def test_non_regular_files_are_refused_before_opening(clean_bag: Path, tmp_path: Path) -> None:
    with deadline(30):
        fifo = copy_bag(clean_bag, tmp_path / "fifo" / "demo_000")
        (fifo / "demo_000.mcap").unlink()
        os.mkfifo(fifo / "demo_000.mcap")
        with pytest.raises(BagError, match=r"demo_000.mcap: is a FIFO \(named pipe\), not a "
                                           "regular file; not opened"):
            read_demonstration(fifo)
        dev = copy_bag(clean_bag, tmp_path / "dev" / "demo_000")
        (dev / "demo_000.mcap").unlink()
        (dev / "demo_000.mcap").symlink_to("/dev/zero")
        with pytest.raises(BagError, match="is a character device"):
            read_demonstration(dev)
        sock = copy_bag(clean_bag, tmp_path / "sock" / "demo_000")
        (sock / "demo_000.mcap").unlink()
        with socket.socket(socket.AF_UNIX) as s:
            s.bind(str(sock / "demo_000.mcap"))
            with pytest.raises(BagError, match="is a socket"):
                read_demonstration(sock)
        meta = copy_bag(clean_bag, tmp_path / "meta" / "demo_000")
        (meta / "metadata.yaml").unlink()
        os.mkfifo(meta / "metadata.yaml")
        got = read_demonstration(meta)
        assert len(got) == 2000 and any("metadata.yaml is a FIFO" in n for n in got.notes)
    # the command line: a FIFO bag does not hang pbd learn (the learner node calls the
    # same service.learn), a clean set is learned
    bags = tmp_path / "set"
    bags.mkdir()
    write_demonstration(demo(seed=1, name="demo_000"), bags / "demo_000")
    write_demonstration(demo(seed=2, name="demo_001"), bags / "demo_001")
    r = pbd("learn", str(bags), "-o", str(tmp_path / "m"), timeout=120)
    assert r.returncode == 0, r.stderr
    (bags / "demo_002").mkdir()
    shutil.copy(clean_bag / "metadata.yaml", bags / "demo_002")
    os.mkfifo(bags / "demo_002" / "demo_000.mcap")
    r = pbd("learn", str(bags), "-o", str(tmp_path / "m2"), timeout=60)
    refused(r, "demo_002/demo_000.mcap", "FIFO")


@pytest.mark.slow
def test_a_symbolic_link_loop_in_a_bag_directory_is_one_line(tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    bags.mkdir()
    for k in range(2):
        write_demonstration(demo(seed=k, name=f"demo_{k:03d}"), bags / f"demo_{k:03d}")
    assert len(iter_demo_dirs(bags)) == 2
    r = pbd("report", str(bags), "-o", str(tmp_path / "r0"))
    assert r.returncode == 0, r.stderr
    (bags / "demo_loop").symlink_to("demo_loop")
    with pytest.raises(BagError, match="demo_loop: is a symbolic link loop"):
        iter_demo_dirs(bags)
    refused(pbd("learn", str(bags), "-o", str(tmp_path / "m")), "demo_loop", "link loop")
    refused(pbd("report", str(bags), "-o", str(tmp_path / "r")), "demo_loop", "link loop")


# --------------------------------------------------------------------------- joint limits


def test_demos_beyond_the_joint_limits_are_refused_or_repaired_saying_where() -> None:
    from pbd_core.demonstration import within_limits

    wam = RobotModel.wam()
    clean = demo()
    assert within_limits(clean, wam) is clean  # inside the limits: untouched
    Q = clean.positions.copy()
    Q[:, 3] = 20.0
    far = Demonstration.from_samples("demo_003", WAM, clean.stamps, Q, source="bags/demo_003")
    with pytest.raises(DemonstrationError) as err:
        within_limits(far, wam)
    text = str(err.value)
    for needle in ("demo_003", "bags/demo_003", "wam_j4 is 20 rad", "16.9 rad beyond its upper "
                   "limit 3.1 rad", "at sample 0 (t = 0.000 s)", "2000 of 2000 samples"):
        assert needle in text, (needle, text)
    Q = clean.positions.copy()
    Q[1234, 3] = 10.0  # one spike
    Q[1500:1510, 0] = 2.61  # 0.01 rad past the stop
    got = within_limits(Demonstration.from_samples("demo_004", WAM, clean.stamps, Q), wam)
    assert len(got) == len(clean) - 1
    assert any("dropped 1 sample(s) beyond the wam's joint limits" in n and "wam_j4 is 10 rad, "
               "6.9 rad beyond" in n and "sample 1234 (t = 2.468 s)" in n for n in got.notes)
    assert any("clipped joint wam_j1 into its limits at 10 sample(s), at most 0.01 rad" in n
               for n in got.notes), got.notes
    assert got.positions[:, 0].max() == pytest.approx(2.6)
    Q = clean.positions.copy()
    Q[700, 2] = 1e308  # one absurd sample: dropped, not turned into an infinite d_u
    assert len(within_limits(Demonstration.from_samples("d", WAM, clean.stamps, Q), wam)) \
        == len(clean) - 1


@pytest.mark.slow
def test_limits_on_the_command_line(tmp_path: Path) -> None:
    bags = tmp_path / "bags"
    bags.mkdir()
    clean = [demo(seed=k, name=f"demo_{k:03d}") for k in range(2)]
    for d in clean:
        write_demonstration(d, bags / d.name)
    r = pbd("learn", str(bags), "-o", str(tmp_path / "m"))
    assert r.returncode == 0, r.stderr
    Q = clean[1].positions.copy()
    Q[100:200, 4] = 1e308  # 5 % of the samples
    write_demonstration(Demonstration.from_samples("demo_002", WAM, clean[1].stamps, Q),
                        bags / "demo_002", resolution=None)
    refused(pbd("learn", str(bags), "-o", str(tmp_path / "m2")), str(bags / "demo_002"),
            "wam_j5 is 1e+308 rad", "100 of 2000 samples")
    shutil.rmtree(bags / "demo_002")
    panda = tmp_path / "as_panda"
    panda.mkdir()
    for d in clean:  # WAM data relabelled with the Panda's joint names
        names = [f"panda_joint{i}" for i in range(1, 8)]
        write_demonstration(Demonstration.from_samples(d.name, names, d.stamps, d.positions),
                            panda / d.name)
    refused(pbd("learn", str(panda), "-o", str(tmp_path / "p"), "--robot", "panda"),
            "panda_joint4 is", "beyond its upper limit -0.0698 rad", "the panda's joint limits")


# --------------------------------------------------------------------------- models


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("model") / "artist"
    r = pbd("learn", str(BAGS / "artist"), "-o", str(out))
    assert r.returncode == 0, r.stderr
    return out


@pytest.mark.slow
def test_every_model_file_is_checked_and_named(model: Path, tmp_path: Path) -> None:
    assert TaskModel.load(model).demo_names  # the clean model loads
    cases: dict[str, tuple[Path, str]] = {}
    bad = shutil.copytree(model, tmp_path / "utf8")
    (bad / "model.json").write_bytes(b'{"format": "pbd-model", "x": "\xff\xfe"}')
    cases["non-UTF-8 model.json"] = (bad / "model.json", "is not UTF-8 text (byte")

    def nan_at(a: np.ndarray) -> np.ndarray:
        a = a.copy()
        a[3, 1] = np.nan
        return a

    cases["NaN points"] = (edited_model(model, tmp_path / "nan", {"traj2_points": nan_at})
                           / "arrays.npz", "traj2_points (demo demo_002) holds NaN or inf "
                           "(first at index [3, 1])")
    cases["6 joints"] = (edited_model(model, tmp_path / "shape", {
        "traj0_configurations": lambda a: a[:, :6]}) / "arrays.npz",
        "traj0_configurations (demo demo_000) has shape")
    cases["inf grid"] = (edited_model(model, tmp_path / "inf", {"grid_origin": np.array(
        [np.inf, 0, 0])}) / "arrays.npz", "grid_origin")
    cases["huge grid"] = (edited_model(model, tmp_path / "huge", {"grid_origin": np.array(
        [1e308, 0, 0])}) / "arrays.npz", "grid_origin (model array) holds 1e+308")
    trunc = shutil.copytree(model, tmp_path / "trunc")
    data = (trunc / "arrays.npz").read_bytes()
    (trunc / "arrays.npz").write_bytes(data[: len(data) // 2])
    cases["truncated npz"] = (trunc / "arrays.npz", "is not a readable array file")
    junk = shutil.copytree(model, tmp_path / "junk")
    (junk / "arrays.npz").write_bytes(b"PK\x03\x04" + bytes(200))
    cases["garbage npz"] = (junk / "arrays.npz", "is not a readable array file")
    answers = shutil.copytree(model, tmp_path / "answers")
    (answers / "answers.json").write_text('{"answers": [1, 2]}')
    cases["answers"] = (answers / "answers.json", "unreadable answers")
    fifo = shutil.copytree(model, tmp_path / "fifo")
    (fifo / "arrays.npz").unlink()
    os.mkfifo(fifo / "arrays.npz")
    cases["FIFO npz"] = (fifo / "arrays.npz", "is a FIFO")
    conf = shutil.copytree(model, tmp_path / "conf")
    meta = json.loads((conf / "model.json").read_text())
    meta["config"]["d_u"] = -1
    (conf / "model.json").write_text(json.dumps(meta))
    cases["config"] = (conf / "model.json", "d_u -1 is not a positive number")
    with deadline(60):
        for case, (path, expected) in cases.items():
            with pytest.raises(ModelError) as err:
                TaskModel.load(path.parent)
            assert str(err.value).startswith(f"{path}: "), (case, str(err.value))
            assert expected in str(err.value), (case, str(err.value))


@pytest.mark.slow
def test_damaged_model_on_the_command_line(model: Path, tmp_path: Path) -> None:
    r = pbd("questions", str(model), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)[0]["id"] == "q1", r.stderr
    bad = shutil.copytree(model, tmp_path / "m")
    data = (bad / "arrays.npz").read_bytes()
    (bad / "arrays.npz").write_bytes(data[: len(data) // 3])
    npz = str(bad / "arrays.npz")
    refused(pbd("plan", str(bad), "-o", str(tmp_path / "p")), npz)
    refused(pbd("questions", str(bad)), npz)
    refused(pbd("answer", str(bad), "q1", "a"), npz)
    refused(pbd("report", str(bad), "-o", str(tmp_path / "r")), npz)
    assert not (tmp_path / "p").exists()
    six = edited_model(model, tmp_path / "six", {f"traj{i}_configurations": lambda a: a[:, :6]
                                             for i in range(6)})
    line = refused(pbd("plan", str(six), "-o", str(tmp_path / "p")), "arrays.npz",
                   "traj0_configurations")
    assert "start" not in line  # no start was given: it is not blamed


@pytest.mark.slow
def test_a_plan_that_does_not_reach_the_goal_is_refused_and_not_written(
        model: Path, tmp_path: Path) -> None:
    from pbd_core.plan import Plan
    from pbd_nodes import service
    from pbd_nodes.cli import format_plan

    r = pbd("plan", str(model), "-o", str(tmp_path / "ok"), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["plan"]["reached_goal"], r.stderr
    # the known-safe space ends half way: the walk stops short of the goal
    half = half_swept(model, tmp_path / "half")
    m = TaskModel.load(model)
    for extra in ((), ("--json",)):
        line = refused(pbd("plan", str(half), "-o", str(tmp_path / "p"), *extra),
                       str(half), "stops short of the goal", "no plan bag written")
        assert not (tmp_path / "p").exists(), line
    with pytest.raises(PlanningError, match="stops short of the goal"):
        service.plan(half, tmp_path / "p")
    one = Plan.from_configurations(m.robot, m.trajectories[0].configurations[:1],
                                   space="joint", d_u=m.config.d_u, reached_goal=False,
                                   stop_reason="unsafe")
    summary = service.plan_metrics(m, one)
    summary["plan_bag"] = "-"
    assert "n/a" in format_plan(summary)  # a one-pose plan formats
    assert "after 1 pose(s)" in service.plan_refusal(summary["plan"], one)


def test_a_start_beyond_the_joint_limits_is_measured_before_clipping(model: Path) -> None:
    m = TaskModel.load(model)
    assert m.plan(m.start_of("demo_000")).reached_goal
    start = m.start_of("demo_000")
    start[0] = 1e308
    with pytest.raises(PlanningError, match=r"start joint wam_j1 is 1e\+308 rad, 1e\+308 rad "
                                            "beyond its upper limit 2.6 rad"):
        m.plan(start)


# --------------------------------------------------------------------------- command line


@pytest.mark.slow
def test_negative_first_values_and_one_line_argument_errors(model: Path, tmp_path: Path) -> None:
    start = ",".join(f"{v:.6f}" for v in TaskModel.load(model).start_of("demo_000"))
    assert start.startswith("-")
    r = pbd("plan", str(model), "--start", start, "-o", str(tmp_path / "p"))
    assert r.returncode == 0, r.stderr
    refused(pbd("plan", str(model), "--task-frame", "-0.1,0,0,0,0,0,1", "-o",
                str(tmp_path / "q")), "learned in the base frame")
    refused(pbd("plan", str(model)), "pbd plan", "-o/--output", "--help")
    refused(pbd("learn", "x", "-o", "y", "--robot", "kuka"), "invalid choice: 'kuka'")
    refused(pbd("plan", str(model), "--start", "-0.1,abc", "-o", str(tmp_path / "q")),
            "--start: expected comma-separated numbers, got '-0.1,abc'")
    # the abbreviation argparse accepts takes a negative first value as well
    refused(pbd("plan", str(model), "--task", "-0.1,0,0,0,0,0,1", "-o", str(tmp_path / "q")),
            "learned in the base frame")


@pytest.mark.slow
def test_answer_again_names_the_option_that_replaces_it(model: Path, tmp_path: Path) -> None:
    m = shutil.copytree(model, tmp_path / "m")
    assert pbd("answer", str(m), "q1", "b").returncode == 0
    line = refused(pbd("answer", str(m), "q1", "a"), str(m), "already answered ('b')",
                   f"pbd answer {m} q1 a --replace")
    assert "replace=True" not in line
    r = pbd("answer", str(m), "q1", "a", "--replace")
    assert r.returncode == 0, r.stderr
    assert json.loads(pbd("questions", str(m), "--json").stdout)[0]["answer"] == "a"


@pytest.mark.slow
def test_learn_over_a_model_keeps_it_aside_with_its_answers(tmp_path: Path) -> None:
    m = tmp_path / "model"
    assert pbd("learn", str(BAGS / "artist"), "-o", str(m)).returncode == 0
    assert not (tmp_path / "model.1").exists()
    assert pbd("answer", str(m), "q1", "b").returncode == 0
    answers = (m / "answers.json").read_text()
    r = pbd("learn", str(BAGS / "artist"), "-o", str(m))
    assert r.returncode == 0, r.stderr
    assert f"pbd: {m}: previous model kept as {m}.1" in r.stderr
    assert "answers carried over: q1 (b) as q1" in r.stderr
    assert (tmp_path / "model.1" / "answers.json").read_text() == answers
    assert json.loads(pbd("questions", str(m), "--json").stdout)[0]["answer"] == "b"
    one_branch = tmp_path / "one_branch"
    one_branch.mkdir()
    for name in ("demo_000", "demo_002", "demo_004"):
        shutil.copytree(BAGS / "artist" / name, one_branch / name)
    r = pbd("learn", str(one_branch), "-o", str(m))
    assert r.returncode == 0, r.stderr
    assert f"previous model kept as {m}.2" in r.stderr
    assert "answers dropped (their question no longer exists): q1 (b:" in r.stderr
    meta = json.loads((m / "model.json").read_text())
    assert meta["previous_model"]["kept_as"] == f"{m}.2"
    assert (tmp_path / "model.1" / "answers.json").read_text() == answers  # never replaced


@pytest.mark.slow
def test_report_never_replaces_files_it_did_not_write(tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "demos.png").write_text("my own picture")
    r = pbd("report", str(BAGS / "perturbation"), "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert (out / "demos.png").read_text() == "my own picture"
    assert f"the report goes to {out}-2 instead" in r.stderr
    assert (tmp_path / "out-2" / "demos.json").is_file()
    again = pbd("report", str(BAGS / "perturbation"), "-o", str(tmp_path / "out-2"))
    assert again.returncode == 0 and "instead" not in again.stderr  # its own files: replaced
    assert not (tmp_path / "out-3").exists()


@pytest.mark.slow
def test_ground_truth_that_is_not_a_file_is_noted(tmp_path: Path) -> None:
    bags = shutil.copytree(BAGS / "perturbation", tmp_path / "perturbation")
    (bags / "ground_truth.json").unlink()
    os.mkfifo(bags / "ground_truth.json")
    r = pbd("report", str(bags), "-o", str(tmp_path / "out"), timeout=120)
    assert r.returncode == 0, r.stderr
    assert "ground_truth.json: is a FIFO (named pipe), not a regular file" in r.stderr


def test_model_errors_name_the_model(model: Path) -> None:
    from pbd_nodes import service

    with pytest.raises(PbdError) as err:
        service.plan(model, model.parent / "p", start_from_demo="demo_999")
    assert str(err.value).startswith(f"{model}: no demonstration named 'demo_999'")
    with pytest.raises(PbdError) as err:
        service.answer(model, "q7", "a")
    assert str(err.value).startswith(f"{model}: no question 'q7'")


def test_what_the_fuzz_harness_found_stays_fixed(tmp_path: Path) -> None:
    from pbd_core.errors import LearningError
    from pbd_core.model import Learner
    from pbd_core.model_storage import recover_interrupted_save
    from pbd_nodes import service

    Learner(resolution=0.004)
    with pytest.raises(LearningError, match="between 1e-05 and 1 m, not 1e"):
        Learner(resolution=1e308)  # made the occupancy grid's shape negative
    assert recover_interrupted_save(Path("/")) is False  # "/" and "." have no name
    with pytest.raises(PbdError, match="not a directory a report can be written to"):
        service.report_dir(Path("/"))
    assert service.report_dir(tmp_path / "r") == tmp_path / "r"
