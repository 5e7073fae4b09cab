"""Rebuilding a rosbag2 MCAP bag whose recorder died or whose files are damaged (like
``ros2 bag reindex`` plus ``mcap recover``): what the scan (`pbd_msgs_py.scan`) still reads
is written anew (`pbd_msgs_py.write`), the originals are kept."""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pbd_core.errors import BagError
from pbd_msgs_py import convert
from pbd_msgs_py.bag_metadata import METADATA
from pbd_msgs_py.read import ScannedBag, _msg_class, scan_bag
from pbd_msgs_py.scan import bag_problem
from pbd_msgs_py.write import close_chunk, open_writer, use_checked_zstd, write_message


@dataclass(frozen=True)
class RecoveryReport:
    """What :func:`recover_bag` found and did."""

    path: Path
    messages: dict[str, int]
    """Recovered message count per topic."""
    problems: tuple[str, ...]
    """What was damaged, per MCAP file (empty when the bag was intact)."""
    rewritten: bool
    """Whether a new MCAP file and metadata.yaml were written."""
    kept: tuple[Path, ...] = ()
    """The original MCAP files, kept next to the new one as ``*.mcap.damaged``."""

    @property
    def total(self) -> int:
        return sum(self.messages.values())

    def __str__(self) -> str:
        counts = ", ".join(f"{n} on {t}" for t, n in sorted(self.messages.items())) or "none"
        if not self.rewritten:
            return f"{self.path}: intact ({counts}); nothing to recover"
        return (f"{self.path}: recovered {self.total} message(s) ({counts}); "
                f"{'; '.join(self.problems) or 'metadata.yaml rebuilt'}; originals kept as "
                f"{', '.join(k.name for k in self.kept) or 'none'}")


def _aside(f: Path) -> Path:
    """``f`` renamed to the first free ``<name>.damaged``, ``<name>.damaged1``, ..."""
    dst = f.with_name(f.name + ".damaged")
    k = 1
    while os.path.lexists(dst):
        dst, k = f.with_name(f"{f.name}.damaged{k}"), k + 1
    os.replace(f, dst)
    return dst


def _write_scans(bag: ScannedBag, out: Path, problems: list[str]) -> dict[str, int]:
    """Write every readable schema, channel (with its offered QoS) and message of the
    scanned ``bag`` into the new bag directory ``out`` (chunks of at most 0.5 s or
    256 KiB, with CRCs: `write_message`); what cannot be used goes to ``problems``.
    Returns the message count per topic."""
    from rosbags.rosbag2.storage_mcap import get_qos

    store = convert.typestore()
    counts: dict[str, int] = {}
    writer = open_writer(out)
    with writer:
        use_checked_zstd(writer)
        conns: dict[tuple[str, str], Any] = {}
        for f, scan in bag.scans:
            by_cid: dict[int, Any] = {}
            for cid, (topic, sid) in scan.channels.items():
                name, encoding, data = scan.schemas.get(sid, ("", "", b""))
                if not name:
                    problems.append(f"{f.name}: channel {topic} has no schema; skipped")
                    continue
                try:
                    msgtype = _msg_class(store, name, encoding, data)
                    enc, meta = scan.channel_meta.get(cid, ("cdr", b""))
                    key = (topic, msgtype)
                    if key not in conns:
                        conns[key] = writer.add_connection(
                            topic, msgtype, typestore=store, serialization_format=enc or "cdr",
                            offered_qos_profiles=get_qos(meta) if meta else [],
                        )
                except Exception as err:  # a damaged schema or channel
                    problems.append(f"{f.name}: channel {topic} unusable "
                                    f"({bag_problem(err)}); skipped")
                    continue
                by_cid[cid] = conns[key]
            for cid, ts, raw in sorted(scan.messages, key=lambda m: m[1]):
                conn = by_cid.get(cid)
                if conn is None:
                    continue
                write_message(writer, conn, ts, raw)
                counts[conn.topic] = counts.get(conn.topic, 0) + 1
        close_chunk(writer)
    return counts


def _rewrite(p: Path, bag: ScannedBag, problems: list[str],
             before_replace: Callable[[ScannedBag], None]) -> dict[str, int]:
    """Rewrite the bag directory ``p`` from its scan: the new bag is assembled in a
    temporary directory next to it and scanned, ``before_replace(new_scan)`` runs (it may
    raise `BagError` to keep the bag as it is), then the new MCAP file and metadata.yaml
    are moved in. A failure (disk full, ...) leaves the bag as it was and raises
    `BagError`."""
    import tempfile

    tmp_root = Path(tempfile.mkdtemp(prefix=f".{p.name}.rewrite.", dir=p.parent))
    out = tmp_root / p.name
    try:
        counts = _write_scans(bag, out, problems)
        check = scan_bag(out)
        if check.counts() != counts:
            raise BagError(p, f"the rewritten bag reads back as {check.counts()}, "
                           f"not {counts}; the bag is unchanged")
        before_replace(check)
        os.replace(out / f"{p.name}.mcap", p / f"{p.name}.mcap")
        os.replace(out / METADATA, p / METADATA)
    except BagError:
        raise
    except Exception as err:
        raise BagError(p, f"cannot rewrite the bag: {bag_problem(err)}; the bag is "
                       "unchanged") from None
    finally:
        shutil.rmtree(tmp_root, ignore_errors=True)
    return counts


def _scan_dir(path: str | Path) -> tuple[Path, ScannedBag, list[str]]:
    """The bag directory ``path``, its scan and the damage found per MCAP file."""
    p = Path(path)
    if not p.is_dir():
        raise BagError(p, "not a rosbag2 directory" if os.path.lexists(p)
                       else "does not exist")
    bag = scan_bag(p)
    return p, bag, [f"{f.name}: {scan.summary}" for f, scan in bag.scans if scan.summary]


def _messages(bag: ScannedBag) -> list[tuple[str, int, bytes]]:
    """Every message of a scanned bag as ``(topic, log time, raw bytes)``, sorted."""
    return sorted((scan.channels[c][0], ts, bytes(raw))
                  for _, scan in bag.scans for c, ts, raw in scan.messages)


def rechunk_bag(path: str | Path) -> dict[str, int]:
    """Rewrite an intact rosbag2 MCAP directory with the chunks pbd writes today (at most
    0.5 s or 256 KiB of records, each with its CRCs), so that one damaged byte costs at
    most one short chunk: a bag written before that rule, made as robust as a new one.
    Every message is written back byte for byte, in log-time order, on its own channel and
    QoS; the result is checked to read back the same before it replaces the original.
    Returns the message count per topic. A damaged bag is refused (`recover_bag` it)."""
    p, bag, problems = _scan_dir(path)
    if problems or bag.notes:
        raise BagError(p, f"{'; '.join(problems + bag.notes)}; recover it first (pbd recover)")
    if len(bag.scans) != 1 or bag.scans[0][0] == p:
        raise BagError(p, "rechunking takes a bag of one MCAP file")
    before = _messages(bag)

    def same_messages(new: ScannedBag) -> None:
        if _messages(new) != before:
            raise BagError(p, "the rechunked bag would hold other messages than the "
                           "original; the bag is unchanged")

    return _rewrite(p, bag, problems, same_messages)


def recover_bag(path: str | Path) -> RecoveryReport:
    """Rebuild a rosbag2 MCAP directory whose writer died or whose files are damaged
    (like ``ros2 bag reindex`` plus ``mcap recover``).

    A bag whose MCAP files scan intact and whose metadata.yaml agrees with them is left as
    it is. Otherwise every readable schema, channel (with its ``offered_qos_profiles``)
    and message (those of a cut-off last chunk, and the verifiable part of a damaged
    chunk, included: `pbd_msgs_py.scan`) is written into a new complete MCAP file ``<name>.mcap``
    with summary, index and ``metadata.yaml``; what was damaged is reported. The original
    MCAP files are kept as ``<name>.mcap.damaged`` and a metadata.yaml that disagreed as
    ``metadata.yaml.damaged`` (nothing recorded is deleted). The new bag is assembled in a
    temporary directory and moved in only when complete, so a failure (disk full, ...)
    leaves the bag as it was and raises :class:`BagError`.
    """
    p, bag, problems = _scan_dir(path)
    if not problems and not bag.notes:
        return RecoveryReport(p, bag.counts(), (), False)
    if any(f == p for f, _ in bag.scans):
        raise BagError(p, "is a sqlite3 bag; pbd recover rebuilds MCAP bags (convert it with "
                       f"ros2 bag convert): {'; '.join(problems + bag.notes)}")
    problems.extend(bag.notes)
    if not any(scan.messages or scan.channels for _, scan in bag.scans):
        raise BagError(p, "; ".join(problems) + "; no message could be recovered")
    kept: list[Path] = []

    def keep_originals(_new: ScannedBag) -> None:
        kept.extend(_aside(f) for f, _ in bag.scans)
        meta_file = p / METADATA
        if os.path.lexists(meta_file) and any(n.startswith(METADATA) for n in bag.notes):
            kept.append(_aside(meta_file))

    counts = _rewrite(p, bag, problems, keep_originals)
    return RecoveryReport(p, counts, tuple(problems), True, tuple(kept))
