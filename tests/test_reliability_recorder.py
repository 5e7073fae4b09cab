"""Nothing recorded is lost: a recorder SIGKILLed mid-demonstration leaves a bag that is
recovered up to its last flushed chunk; disk full and the size / duration limits end a
recording with a reason and keep what was written; directories cannot escape root_dir."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import recorded_so_far, wait_until
from rosbags.rosbag2 import Reader

from pbd_core.errors import BagError
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from pbd_msgs_py.recover import recover_bag
from pbd_nodes import service
from pbd_nodes.bag_player import raw_messages
from pbd_nodes.clients import SpinningNode
from pbd_nodes.launcher import Launched, Launcher, domain_id_for
from pbd_nodes.params import PathEscapeError, confined
from pbd_nodes.qos import JOINT_STATES_QOS

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[1]
LOSS_LIMIT_S = 1.0


class Stream:
    """Header stamps (ns) of every /joint_states message the test itself received."""

    def __init__(self, client: SpinningNode) -> None:
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState

        self._decode = lambda raw: deserialize_message(raw, JointState)
        self._raw: list[bytes] = []
        self._lock = threading.Lock()
        client.node.create_subscription(JointState, "/joint_states", self._cb,
                                        JOINT_STATES_QOS, raw=True)

    def _cb(self, raw: bytes) -> None:
        with self._lock:
            self._raw.append(raw)

    def count(self) -> int:
        with self._lock:
            return len(self._raw)

    def stamps(self, upto: int | None = None) -> np.ndarray:
        with self._lock:
            raws = self._raw[:upto]
        return np.array([m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
                         for m in map(self._decode, raws)], dtype=np.int64)


def stored(bag: Path) -> tuple[np.ndarray, list[str]]:
    """Header stamps (s) of every /joint_states message readable in ``bag``, and the
    reader's notes (the arm may hold still, so no Demonstration is built)."""
    from pbd_msgs_py.read import _read_topic

    _, msgs, notes = _read_topic(bag, "/joint_states")
    return np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for _, m in msgs]), notes


def flushed(bag: Path) -> int:
    """Messages readable in ``bag`` while the recorder writes it (0 before its first chunk
    reaches the disk)."""
    try:
        return len(stored(bag)[0])
    except (BagError, OSError):
        return 0


def wait_ready(node: Launched, timeout: float = 60.0) -> None:
    """Wait for the node's "ready" log line."""
    deadline = time.monotonic() + timeout
    while "ready:" not in node.log_path.read_text(errors="replace"):
        assert node.process.poll() is None, node.log_path.read_text()
        assert time.monotonic() < deadline, f"{node.name} not ready"
        time.sleep(0.1)


class Rig:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.bag_dir = tmp / "bags"
        self.launcher = Launcher(tmp / "logs", domain_id=1 + (domain_id_for() + 41) % 100)
        self.sim = self.launcher.start("sim_wam", {"scenario": "artist", "rate": 500.0})
        self.recorder = self.start_recorder()
        self.client = SpinningNode("reliability_driver", self.launcher.domain_id, threads=1)
        self.stream = Stream(self.client)
        self.caller = SpinningNode("reliability_caller", self.launcher.domain_id)
        for name in ("/recorder/start", "/sim_wam/prepare"):
            assert self.caller.triggers.wait_for(name, 60.0), name

    def start_recorder(self, **params: Any) -> Launched:
        return self.launcher.start("recorder", {"bag_dir": str(self.bag_dir), **params},
                                   name=f"recorder{len(self.launcher.nodes)}")

    def call(self, service: str, timeout: float = 60.0) -> tuple[bool, str]:
        return self.caller.call(service, timeout)

    def restart_recorder(self) -> None:
        """Start a new recorder and wait until it serves."""
        self.recorder = self.start_recorder()
        wait_ready(self.recorder)
        self.caller.close()  # a fresh client matches the new server at once
        self.caller = SpinningNode(f"reliability_caller{len(self.launcher.nodes)}",
                                   self.launcher.domain_id)
        assert self.caller.triggers.wait_for("/recorder/start", 30.0), \
            "the restarted recorder does not serve /recorder/start"

    def recorded(self) -> int:
        """Messages in the running recording so far (-1 when none runs; a start call
        during a recording changes nothing)."""
        return recorded_so_far(self.call("/recorder/start")[1])

    def wait_ended(self, timeout: float = 15.0) -> None:
        """Wait until the recorder says the running recording has ended."""
        def ended() -> bool:
            ok, msg = self.call("/recorder/start")
            return not ok and "ended" in msg

        wait_until(ended, timeout, "the recording did not end", period=0.1)

    def set_params(self, node: str, **values: Any) -> None:
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        cli = self.caller.node.create_client(SetParameters, f"/{node}/set_parameters")
        assert cli.wait_for_service(timeout_sec=30.0)
        req = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg()
                                                for k, v in values.items()])
        done = threading.Event()
        fut = cli.call_async(req)
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(10.0)
        assert all(r.successful for r in fut.result().results), fut.result().results
        self.caller.node.destroy_client(cli)

    def alive(self) -> None:
        for node in (self.sim, self.recorder):
            assert node.process.poll() is None, f"{node.name} died; see {node.log_path}"


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Rig]:
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    r = Rig(tmp_path_factory.mktemp("rel_rec"))
    try:
        yield r
    finally:
        r.caller.close()
        r.client.close()
        r.launcher.shutdown()


def test_sigkill_mid_demonstration_loses_at_most_the_last_flush(rig: Rig) -> None:
    ok, msg = rig.call("/sim_wam/prepare")
    assert ok, msg
    ok, msg = rig.call("/recorder/start")
    assert ok, msg
    t_start = time.time()
    demo_done: list[tuple[bool, str]] = []
    worker = threading.Thread(target=lambda: demo_done.append(rig.call("/sim_wam/demonstrate")))
    worker.start()
    time.sleep(4.0)  # about half of the 7.7 s demonstration, at 500 Hz
    t_kill = time.time()  # sim_wam stamps its messages with this clock
    rig.recorder.process.kill()
    rig.recorder.process.wait(10)
    bag = rig.bag_dir / "demo_000"
    assert not (bag / "metadata.yaml").exists()  # the writer died before finishing it
    worker.join(30)
    assert demo_done and demo_done[0][0], demo_done

    report = recover_bag(bag)
    assert report.rewritten and (bag / "demo_000.mcap.damaged").is_file()
    with Reader(bag) as reader:
        assert reader.message_count == report.total
    demo = read_demonstration(bag)
    got = demo.stamps
    seen = rig.stream.stamps() * 1e-9
    # every message the test saw between the first and the last recovered one is in the bag
    window = seen[(seen >= got[0]) & (seen <= got[-1])]
    k = np.clip(np.searchsorted(got, window), 1, len(got) - 1)
    nearest = np.minimum(np.abs(got[k] - window), np.abs(got[k - 1] - window))
    assert window.size > 100 and np.all(nearest < 1e-6)
    assert got[0] - t_start < 0.05  # nothing lost at the start
    after = seen[(seen > got[-1]) & (seen <= t_kill)]
    lost = int(after.size)
    lost_s = float(after[-1] - got[-1]) if lost else 0.0  # span of the lost messages
    assert lost_s <= LOSS_LIMIT_S, f"lost {lost} messages ({lost_s:.3f} s)"
    assert t_kill - got[-1] <= LOSS_LIMIT_S + 0.5  # the recorder kept up until the kill
    assert len(demo) > 1000
    (rig.tmp / "loss.txt").write_text(f"{len(demo)} recovered, {lost} lost ({lost_s:.3f} s)\n")
    print(f"SIGKILL: {len(demo)} messages recovered, {lost} lost ({lost_s:.3f} s)")

    # the learner accepts the recovered demonstration with the committed ones
    others = iter_demo_dirs(ROOT / "bags" / "artist")[1:]
    model = service.learn([*others, bag], rig.tmp / "model_after_crash")
    assert "demo_000" in model.demo_names and len(model.demo_names) == len(others) + 1

    # a restarted recorder never overwrites it and records the next demo complete
    kept, _ = stored(bag)
    rig.restart_recorder()
    ok, msg = rig.call("/recorder/start")
    assert ok and "demo_001" in msg, msg
    # the new recorder may discover the arm's publisher a moment after start
    wait_until(lambda: rig.recorded() > 100, 30.0,
               "the restarted recorder did not record 100 messages", period=0.1)
    ok, msg = rig.call("/recorder/stop")
    assert ok, msg
    assert (rig.bag_dir / "demo_001" / "metadata.yaml").is_file()
    again, _ = stored(rig.bag_dir / "demo_001")
    assert len(again) > 100 and np.all(np.diff(again) > 0)
    assert np.array_equal(stored(bag)[0], kept)  # the recovered bag is as it was
    rig.alive()


def test_restarted_recorder_recovers_unfinished_bags(rig: Rig, tmp_path: Path) -> None:
    src = rig.bag_dir / "demo_001"
    data = (src / "demo_001.mcap").read_bytes()
    bag_dir = tmp_path / "crashed"
    (bag_dir / "demo_000").mkdir(parents=True)
    (bag_dir / "demo_000" / "demo_000.mcap").write_bytes(data[: len(data) - 200])
    rig.recorder.process.kill()
    rig.recorder.process.wait(10)
    rig.bag_dir = bag_dir
    rig.restart_recorder()
    deadline = time.monotonic() + 10
    while not (bag_dir / "demo_000" / "metadata.yaml").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert (bag_dir / "demo_000" / "metadata.yaml").is_file()
    got = raw_messages(bag_dir / "demo_000", "/joint_states")
    assert got == raw_messages(src, "/joint_states")[: len(got)] and len(got) > 100
    assert "recovered an unfinished bag" in rig.recorder.log_path.read_text()
    rig.alive()


def test_duration_and_size_limits_end_the_recording_and_keep_it(rig: Rig) -> None:
    try:
        rig.set_params("recorder", max_duration=1.0)
        ok, msg = rig.call("/recorder/start")
        assert ok, msg
        deadline = time.monotonic() + 15.0
        while True:  # a start call during a recording changes nothing
            time.sleep(0.5)
            ok, msg = rig.call("/recorder/start")
            if "already recording" not in msg or time.monotonic() > deadline:
                break
        assert not ok and "ended" in msg and "/recorder/stop" in msg, msg
        ok, msg = rig.call("/recorder/stop")
        assert not ok and "duration limit max_duration=1 s" in msg, msg
        bag = iter_demo_dirs(rig.bag_dir)[-1]
        stamps, notes = stored(bag)
        assert not notes and (bag / "metadata.yaml").is_file()  # closed complete
        assert f"kept {len(stamps)} message(s)" in msg
        # the limit is on the data: at most 1 s of header stamps, whatever the load (a
        # publisher starved for a moment leaves a gap before the sample that ends it)
        assert 0.5 <= stamps[-1] - stamps[0] <= 1.0 + 1e-6
        assert 250 <= len(stamps) <= 502

        rig.set_params("recorder", max_duration=0.0, max_bag_size=0.02)
        ok, msg = rig.call("/recorder/start")
        assert ok, msg
        rig.wait_ended()
        ok, msg = rig.call("/recorder/stop")
        assert not ok and "size limit max_bag_size=0.02 MB" in msg, msg
        bag = iter_demo_dirs(rig.bag_dir)[-1]
        assert (bag / f"{bag.name}.mcap").stat().st_size <= 20_000 + 2_000  # + footer, index
        assert f"kept {len(stored(bag)[0])} message(s)" in msg
    finally:  # whatever failed above, the next test finds an idle recorder
        rig.call("/recorder/stop")
        rig.set_params("recorder", max_duration=0.0, max_bag_size=0.0)
    rig.alive()


def test_disk_full_reports_failure_and_keeps_what_was_written(rig: Rig) -> None:
    mnt = rig.tmp / "tiny"
    mnt.mkdir()
    run = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=200k", "tmpfs", str(mnt)],
                         capture_output=True, text=True)
    if run.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs to fill: {run.stderr.strip() or run.returncode}")
    try:
        rig.set_params("recorder", bag_dir=str(mnt / "bags"))
        ok, msg = rig.call("/recorder/start")
        assert ok, msg
        wait_until(lambda: flushed(mnt / "bags" / "demo_000") > 0, 15.0,
                   "no chunk of the recording reached the disk", period=0.1)
        fh = (mnt / "filler").open("wb", buffering=0)
        with pytest.raises(OSError), contextlib.closing(fh):
            while True:
                fh.write(b"\0" * 4096)
        rig.wait_ended()  # the next chunk flush meets the full disk
        ok, msg = rig.call("/recorder/stop")
        assert not ok and "No space left on device" in msg, msg
        kept = int(msg.split("kept the ")[1].split()[0])
        assert kept > 0
        got, notes = stored(mnt / "bags" / "demo_000")  # readable as it is
        assert len(got) >= kept and notes
        assert np.all(np.diff(got) > 0)
        rig.alive()
        ok, msg = rig.call("/recorder/start")  # full disk: refused with the reason
        assert not ok and "No space left" in msg, msg
        (mnt / "filler").unlink()
        report = recover_bag(mnt / "bags" / "demo_000")
        assert report.total == len(got)
        ok, msg = rig.call("/recorder/start")
        assert ok and "demo_001" in msg, msg
        wait_until(lambda: rig.recorded() > 0, 15.0, "nothing was recorded into demo_001",
                   period=0.1)
        ok, msg = rig.call("/recorder/stop")
        assert ok, msg
        (rig.tmp / "diskfull.txt").write_text(f"kept {kept}, read {len(got)}\n")
    finally:
        rig.call("/recorder/stop")
        rig.set_params("recorder", bag_dir=str(rig.bag_dir))
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
    rig.alive()


def test_directories_cannot_escape_root_dir(rig: Rig, tmp_path: Path) -> None:
    root = tmp_path / "root"
    (root / "bags").mkdir(parents=True)
    outside = tmp_path / "outside"
    outside.mkdir()
    (root / "link").symlink_to(outside)
    assert confined("bags", str(root), "bag_dir") == root / "bags"
    assert confined(str(root / "bags"), str(root), "bag_dir") == root / "bags"
    for bad, why in (("../outside", "'..'"), (str(outside), "outside root_dir"),
                     ("link", "link leading outside")):
        with pytest.raises(PathEscapeError, match=why):
            confined(bad, str(root), "bag_dir")
    proc = subprocess.run(
        [sys.executable, "-m", "pbd_nodes.learner", "--ros-args",
         "-p", f"root_dir:={root}", "-p", "bag_dir:=../outside"],
        env=rig.launcher.env, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "'..'" in proc.stderr, proc.stderr
    # a demo that is a link out of the bag directory is refused by name
    shutil.copytree(ROOT / "bags" / "artist" / "demo_000", outside / "demo_000")
    (root / "bags" / "demo_000").symlink_to(outside / "demo_000")
    with pytest.raises(BagError, match="demo_000: is a link"):
        iter_demo_dirs(root / "bags")
    with pytest.raises(PathEscapeError):
        confined("bags/../../outside", str(root), "bag_dir")
    # root_dir is read-only; a bag_dir set later on a running node that leads out is
    # refused by the next call, with the reason, and the node keeps serving
    learner = rig.launcher.start("learner", {"root_dir": str(root), "bag_dir": "bags",
                                             "model_dir": "model"})
    assert rig.caller.triggers.wait_for("/learner/learn", 60.0)
    rig.set_params("learner", bag_dir="link")
    ok, msg = rig.call("/learner/learn")
    assert not ok and "refusing to learn" in msg and "link leading outside" in msg, msg
    assert sorted(p.name for p in outside.iterdir()) == ["demo_000"]
    assert learner.process.poll() is None, f"learner died; see {learner.log_path}"
