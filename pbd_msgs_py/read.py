"""Reading rosbag2 bags (MCAP, and sqlite3 through rosbags) into pbd's types: a bag
directory scanned from its own MCAP records (`pbd_msgs_py.scan`) with ``metadata.yaml``
checked against them (`pbd_msgs_py.bag_metadata`), demonstrations (stray messages skipped
by `pbd_core.samples.select_samples`), task frames, plans, and the demo bags of a
directory."""

from __future__ import annotations

import errno
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pbd_core.demonstration import Demonstration
from pbd_core.errors import BagError, PbdError
from pbd_core.files import kind_of, stat_regular
from pbd_core.samples import select_samples
from pbd_msgs_py import convert
from pbd_msgs_py.bag_metadata import MCAP_SUFFIXES, METADATA, compare, mcap_entries, read_metadata
from pbd_msgs_py.convert import (
    JOINT_STATES_TOPIC,
    PLAN_PATH_TOPIC,
    PLAN_TRAJECTORY_TOPIC,
    POSE_STAMPED,
    TASK_FRAME_TOPIC,
)
from pbd_msgs_py.scan import Scan, bag_problem, scan_file

DEMO_PREFIX = "demo_"


@dataclass
class ScannedBag:
    """One bag read: its MCAP files' scans and the notes on ``metadata.yaml``."""

    path: Path
    scans: list[tuple[Path, Scan]]
    notes: list[str]

    def counts(self) -> dict[str, int]:
        """Messages read per topic."""
        out: dict[str, int] = {}
        for _, scan in self.scans:
            by_cid: dict[int, int] = {}
            for cid, _t, _raw in scan.messages:
                by_cid[cid] = by_cid.get(cid, 0) + 1
            for cid, (topic, _sid) in scan.channels.items():
                out[topic] = out.get(topic, 0) + by_cid.get(cid, 0)
        return out

    def types(self) -> dict[str, set[str]]:
        """Schema names per topic (the MCAP's own)."""
        out: dict[str, set[str]] = {}
        for _, scan in self.scans:
            for topic, sid in scan.channels.values():
                name = scan.schemas.get(sid, ("",))[0]
                out.setdefault(topic, set()).update({name} if name else set())
        return out


def _kind(path: Path) -> str:
    """What ``path`` is, in words ("a FIFO (named pipe)", "a symbolic link loop", ...)."""
    try:
        return kind_of(os.stat(path).st_mode)
    except FileNotFoundError:
        return "a link to nothing" if os.path.islink(path) else "missing"
    except OSError as exc:
        return "a symbolic link loop" if exc.errno == errno.ELOOP else f"unreadable ({exc})"


def scan_bag(path: Path) -> ScannedBag:
    """Scan a bag (rosbag2 directory or .mcap file; see `bag_metadata`): every MCAP file
    is read from its own records, ``metadata.yaml`` is checked against them."""
    if not os.path.lexists(path):
        raise BagError(path, "does not exist")
    if path.is_dir():
        meta = read_metadata(path)
        scans = ([(path, _sqlite_scan(path, meta.files))] if meta.storage == "sqlite3"
                 else [(f, scan_file(f)) for f in meta.files])
        bag = ScannedBag(path, scans, list(meta.notes))
        bag.notes.extend(compare(meta, bag.counts(), bag.types()))
        return bag
    if path.is_file():
        if not path.name.endswith(MCAP_SUFFIXES):
            raise BagError(path, "is neither a rosbag2 directory nor an .mcap file")
        return ScannedBag(path, [(path, scan_file(path))], ["read the .mcap file directly"])
    raise BagError(path, f"is {_kind(path)}, neither a rosbag2 directory nor an .mcap file")


def _sqlite_scan(path: Path, files: Sequence[Path]) -> Scan:
    """The messages of a sqlite3 rosbag2 bag (``.db3`` files, read with rosbags, regular
    files only) as a `Scan`."""
    from rosbags.rosbag2 import Reader

    for f in files:
        stat_regular(f, BagError)
    scan = Scan(complete=True)
    try:
        with Reader(path) as reader:
            for c in reader.connections:
                scan.schemas[c.id] = (c.msgtype, "", b"")
                scan.channels[c.id] = (c.topic, c.id)
                scan.channel_meta[c.id] = ("cdr", b"")
            scan.messages = [(c.id, int(ts), bytes(raw)) for c, ts, raw in reader.messages()]
    except Exception as err:  # rosbags and sqlite3 errors on a damaged database
        raise BagError(path, f"cannot read the sqlite3 bag: {bag_problem(err)}") from None
    return scan


def _msg_class(store: Any, name: str, encoding: str, data: bytes) -> str:
    if name not in store.types and encoding == "ros2msg" and data:
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg(data.decode("utf-8", errors="replace"), name))
    return name


def _topic(bag: ScannedBag, topic: str, *, damage_notes: bool = True
           ) -> tuple[str, list[tuple[int, Any]], list[str]]:
    """``(msgtype, [(log_time_ns, msg)], notes)`` of every message on ``topic``, sorted by
    receive time (the MCAP schema gives the type); ``damage_notes``: say what damage cost
    this topic."""
    store = convert.typestore()
    out: list[tuple[int, Any]] = []
    topics: set[str] = set()
    msgtype = ""
    notes: list[str] = []
    for f, scan in bag.scans:
        problem = scan.summary
        if not scan.messages and not scan.channels and problem:
            detail = ("" if scan.problem.startswith(("not an", "empty"))
                      else "; no message could be recovered")
            raise BagError(f, problem + detail)
        wanted: dict[int, str] = {}
        for cid, (t, sid) in scan.channels.items():
            topics.add(t)
            if t == topic:
                name, encoding, data = scan.schemas.get(sid, ("", "", b""))
                if not name:
                    raise BagError(f, f"channel {topic} has no schema")
                try:
                    wanted[cid] = _msg_class(store, name, encoding, data)
                except Exception as err:  # a damaged schema text
                    raise BagError(f, f"schema {name!r} of {topic} is unreadable: "
                                   f"{bag_problem(err)}") from None
                msgtype = msgtype or name
        decoded = bad = 0
        for cid, ts, raw in scan.messages:
            mtype = wanted.get(cid)
            if mtype is None:
                continue
            try:
                out.append((int(ts), store.deserialize_cdr(raw, mtype)))
                decoded += 1
            except Exception:  # a damaged message cannot be decoded
                bad += 1
        if bad:
            problem = (f"{problem}; " if problem else "") + f"{bad} undecodable message(s) skipped"
        if problem and wanted and not decoded:
            raise BagError(f, f"{problem}; no {topic} message could be recovered")
        if problem and damage_notes and wanted:
            claimed = sum(scan.counts.get(cid, 0) for cid in wanted)
            of = f" of {claimed}" if claimed >= decoded and scan.counts else ""
            notes.append(f"{f.name}: {problem}; recovered {decoded}{of} {topic} message(s) "
                         "readable around the damage")
    if not msgtype:
        raise BagError(
            bag.path,
            f"no {topic} topic (topics: {', '.join(sorted(topics)) if topics else 'none'})",
        )
    notes.extend(_order_note([ts for ts, _ in out], topic))
    out.sort(key=lambda x: x[0])
    return msgtype, out, notes


def _read_topic(path: Path, topic: str) -> tuple[str, list[tuple[int, Any]], list[str]]:
    """`_topic` of the bag at ``path``, with the bag's own notes first."""
    bag = scan_bag(Path(path))
    msgtype, msgs, notes = _topic(bag, topic)
    return msgtype, msgs, [*bag.notes, *notes]


def _order_note(log_times: Sequence[int], topic: str) -> list[str]:
    """A note when messages are stored out of receive-time order (they are read sorted)."""
    t = np.asarray(log_times, dtype=np.int64)
    back = int(np.count_nonzero(np.diff(t) < 0)) if t.size > 1 else 0
    if not back:
        return []
    return [f"{topic} messages are stored out of receive-time order ({back} backward step(s) "
            "in the MCAP); read sorted by receive time"]


def read_demonstration(
    path: str | Path,
    *,
    topic: str = JOINT_STATES_TOPIC,
    joint_names: Sequence[str] | None = None,
    reorder: bool = False,
) -> Demonstration:
    """Read a demonstration bag (rosbag2 directory, or an .mcap file) into a Demonstration.

    The name is the bag directory's name. Stamps come from ``header.stamp``, or from the
    receive time when every header stamp is zero. Joints are mapped by name in each
    message; ``joint_names`` selects and orders them (default: the joints of the most
    frequent joint-name set, extra ones such as fingers included, see
    `pbd_core.samples.default_joints`).

    A recording survives stray messages: which messages are skipped, and which are too
    many to skip (a :class:`BagError` naming the first bad one), is the policy of
    `pbd_core.samples.select_samples`. The rest is validated and repaired by
    :meth:`Demonstration.from_samples` (``reorder`` is passed on).
    """
    p = Path(path)
    bag = scan_bag(p)
    msgtype, msgs, topic_notes = _topic(bag, topic)
    if msgtype != convert.JOINT_STATE:
        raise BagError(p, f"{topic} holds {msgtype}, expected {convert.JOINT_STATE}")
    try:
        samples = select_samples(
            [tuple(m.name) for _, m in msgs], [m.position for _, m in msgs],
            np.array([convert.stamp_to_ns(m.header.stamp) for _, m in msgs], dtype=np.int64),
            np.array([ts for ts, _ in msgs], dtype=np.int64),
            topic=topic, joint_names=joint_names, reorder=reorder)
    except PbdError as err:
        raise BagError(p, str(err)) from None
    notes = [*bag.notes, *topic_notes, *samples.notes]
    task_frame, frame_id = None, ""
    if topic == JOINT_STATES_TOPIC:
        task_frame, frame_notes, frame_id = _task_frame(bag)
        notes = [*notes, *frame_notes]
    return Demonstration.from_samples(
        p.stem if p.is_file() else p.name,
        samples.joint_names,
        samples.stamps,
        samples.positions,
        source=str(p),
        reorder=reorder,
        notes=notes,
        task_frame=task_frame,
        task_frame_id=frame_id,
    )


def read_task_frame(path: str | Path, base_frame: str | None = None,
                    ) -> tuple[np.ndarray | None, list[str]]:
    """The task frame of a demo bag: ``(base_T_task 4x4 or None, notes)``.

    The robust mean (`pbd_core.task_frame.robust_mean_pose`: median translation,
    mean rotation, outliers rejected) of every ``/pbd/task_frame`` PoseStamped; None
    when the bag has no such topic (the demo is taken in the base frame). Every pose must
    be given in one frame, the robot's base frame (an empty ``frame_id`` is taken as it;
    ``base_frame``, when given, is the only other name accepted); poses in several
    frames, or in another than ``base_frame``, are a :class:`BagError`.
    """
    bag = scan_bag(Path(path))
    T, notes, frame_id = _task_frame(bag)
    if base_frame is not None and frame_id not in ("", base_frame):
        raise BagError(bag.path, f"{TASK_FRAME_TOPIC} poses are in frame {frame_id}; expected "
                       f"the robot base frame {base_frame} (transform the detections into "
                       "it before recording)")
    return T, [*bag.notes, *notes]


def _task_frame(bag: ScannedBag) -> tuple[np.ndarray | None, list[str], str]:
    """`read_task_frame` of a bag already read (damage is noted by the joint states), and
    the frame its poses are given in ("" when unnamed)."""
    from pbd_core.errors import PbdError
    from pbd_core.task_frame import pose_to_matrix, robust_mean_pose

    p = bag.path
    try:
        msgtype, msgs, notes = _topic(bag, TASK_FRAME_TOPIC, damage_notes=False)
    except BagError as err:
        if err.problem.startswith(f"no {TASK_FRAME_TOPIC} topic"):
            return None, [], ""
        raise
    if msgtype != POSE_STAMPED:
        raise BagError(p, f"{TASK_FRAME_TOPIC} holds {msgtype}, expected {POSE_STAMPED}")
    if not msgs:
        raise BagError(p, f"{TASK_FRAME_TOPIC} has no message; the task frame is unknown")
    frames = sorted({str(m.header.frame_id) for _, m in msgs} - {""})
    if len(frames) > 1:
        raise BagError(p, f"{TASK_FRAME_TOPIC} poses are in {len(frames)} frames "
                       f"({', '.join(frames)}); give them all in the robot base frame "
                       "(transform the detections into it before recording)")
    try:
        poses = np.stack([
            pose_to_matrix([m.pose.position.x, m.pose.position.y, m.pose.position.z,
                            m.pose.orientation.x, m.pose.orientation.y,
                            m.pose.orientation.z, m.pose.orientation.w])
            for _, m in msgs
        ])
        T, rejected = robust_mean_pose(poses)
    except PbdError as err:
        raise BagError(p, f"{TASK_FRAME_TOPIC}: {err}") from None
    note = f"task frame: robust mean of {len(poses)} {TASK_FRAME_TOPIC} pose(s)"
    if rejected:
        note += f", {rejected} outlier(s) rejected"
    return T, [*notes, note], frames[0] if frames else ""


def expand_bags(args: Sequence[str | Path]) -> list[Path]:
    """The bags the arguments name: each a rosbag2 directory, or a directory holding
    ``demo_*`` bags (`iter_demo_dirs`); anything else is a `PbdError` naming it."""
    paths: list[Path] = []
    for arg in args:
        path = Path(arg)
        if not path.exists():
            if os.path.islink(path):
                stat_regular(path)  # says: a link loop, or a link to nothing
            raise PbdError(f"{path}: no such file or directory")
        if is_bag_dir(path):
            paths.append(path)
            continue
        found = list(iter_demo_dirs(path))
        if not found:
            raise PbdError(f"{path}: neither a rosbag2 directory nor a directory of demo_* bags")
        paths.extend(found)
    return paths


def read_demonstrations(paths: Iterable[str | Path], **kwargs: Any) -> list[Demonstration]:
    """:func:`read_demonstration` for each path, in the order given."""
    return [read_demonstration(p, **kwargs) for p in paths]


def is_bag_dir(path: str | Path) -> bool:
    """Whether ``path`` is a rosbag2 directory (a metadata.yaml or an .mcap entry in it,
    whatever kind of file: reading refuses what is not a regular file)."""
    p = Path(path)
    return p.is_dir() and (os.path.lexists(p / METADATA) or bool(mcap_entries(p)))


def iter_demo_dirs(bag_dir: str | Path) -> list[Path]:
    """The ``demo_*`` rosbag2 directories in ``bag_dir`` (metadata.yaml or .mcap), by name.

    A ``demo_*`` entry that is a link resolving outside ``bag_dir``, a link loop or a
    link to nothing is a :class:`BagError` (demos never come from elsewhere by a link).
    """
    root = Path(bag_dir)
    if not root.is_dir():
        raise BagError(root, "bag directory does not exist" if not os.path.lexists(root)
                       else f"is {_kind(root)}, not a bag directory")
    real = root.resolve()
    out = []
    for d in sorted(root.iterdir()):
        if not d.name.startswith(DEMO_PREFIX):
            continue
        if d.is_symlink():
            try:
                target = d.resolve(strict=True)
            except (OSError, RuntimeError):  # RuntimeError: a link loop (Python < 3.13)
                raise BagError(d, f"is {_kind(d)}; remove it or point it at a bag") from None
            if target.parent != real:
                raise BagError(d, f"is a link to {target}, outside {root}; copy the bag "
                               "into the bag directory instead")
        if is_bag_dir(d):
            out.append(d)
    return out


@dataclass(frozen=True)
class PlanBag:
    """What :func:`read_plan` returns."""

    joint_names: tuple[str, ...]
    configurations: np.ndarray
    time_from_start: np.ndarray
    tool_poses: np.ndarray
    frame_id: str


def read_plan(path: str | Path) -> PlanBag:
    """Read the first ``/plan/joint_trajectory`` and ``/plan/path`` messages of a plan bag."""
    p = Path(path)
    _, trajs, _ = _read_topic(p, PLAN_TRAJECTORY_TOPIC)
    _, paths, _ = _read_topic(p, PLAN_PATH_TOPIC)
    if not trajs or not paths:
        raise BagError(p, "plan bag holds no plan message")
    names, Q, T = convert.joint_trajectory_arrays(trajs[0][1])
    poses = convert.path_arrays(paths[0][1])
    return PlanBag(names, Q, T, poses, str(paths[0][1].header.frame_id))
