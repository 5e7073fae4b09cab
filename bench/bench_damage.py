"""What one flipped byte inside a chunk costs a demonstration bag, by how it was written.

Styles (the same 20 s, 500 Hz, 7-joint demonstration):

- ``pbd``: `write_demonstration` (chunks of at most 0.5 s / 256 KiB, zstd blocks every
  8 KiB, chunk CRC and segment CRCs); the recorder node writes the same way
  (`pbd_msgs_py.write.write_message`);
- ``before``: the baseline, as pbd wrote bags before: rosbags' 1 MiB chunks, one zstd
  block per 128 KiB, frame checksum only.

For each style ``--flips`` bags get one byte flipped inside a random chunk's data; each
is read back with `read_demonstration`. Prints JSON: per style the messages lost per
flip (median, mean, 90th percentile, as a share of a chunk's messages), how often the
demo is refused, bytes per message, chunks, and that every returned sample is exactly
as recorded. Run: ``.venv/bin/python bench/bench_damage.py [--flips 200]``.
"""

from __future__ import annotations

import argparse
import functools
import json
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from backports import zstd
from fuzz import recorder_style_bag, synthetic_demo
from machine import machine_info

from pbd_core.errors import PbdError
from pbd_msgs_py.read import read_demonstration
from pbd_msgs_py.write import POSITION_RESOLUTION, ZSTD_LEVEL, write_demonstration


def _chunks(mcap: Path) -> list[tuple[int, int]]:
    from mcap.reader import make_reader

    with mcap.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def measure(style: str, bag: Path, flips: int, work: Path, seed: int) -> dict[str, object]:
    (mcap,) = bag.glob("*.mcap")
    data = mcap.read_bytes()
    full = read_demonstration(bag)
    truth = {t: q.tobytes() for t, q in zip(full.stamps.tolist(), full.positions, strict=True)}
    chunks = _chunks(mcap)
    rng = np.random.default_rng(seed)
    lost, refused, exact = [], 0, True
    for i in range(flips):
        start, length = chunks[int(rng.integers(len(chunks)))]
        bad = bytearray(data)
        bad[int(rng.integers(start + 60, start + length))] ^= int(rng.integers(1, 256))
        d = work / f"{style}_{i}"
        d.mkdir()
        (d / mcap.name).write_bytes(bytes(bad))
        shutil.copy(bag / "metadata.yaml", d)
        try:
            got = read_demonstration(d)
        except PbdError:
            refused += 1
            lost.append(len(full))
        else:
            lost.append(len(full) - len(got))
            exact &= all(truth.get(t) == q.tobytes()
                         for t, q in zip(got.stamps.tolist(), got.positions, strict=True))
        shutil.rmtree(d)
    per_chunk = len(full) / len(chunks)
    a = np.asarray(lost, dtype=float)
    return {
        "chunks": len(chunks),
        "messages": len(full),
        "messages_per_chunk": round(per_chunk, 1),
        "bytes_per_message": round(len(data) / len(full), 1),
        "flips": flips,
        "lost_median": float(np.median(a)),
        "lost_mean": round(float(a.mean()), 1),
        "lost_p90": float(np.percentile(a, 90)),
        "lost_median_share_of_chunk": round(float(np.median(a)) / per_chunk, 3),
        "demo_refused": refused,
        "returned_samples_exact": bool(exact),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--flips", type=int, default=200)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    start = time.perf_counter()
    demo = synthetic_demo(args.seconds)
    work = Path(tempfile.mkdtemp(prefix="pbd_damage."))
    try:
        stored = replace(demo, positions=np.round(demo.positions / POSITION_RESOLUTION)
                         * POSITION_RESOLUTION)  # as write_demonstration stores them
        P = zstd.CompressionParameter
        before = functools.partial(zstd.compress, options={P.compression_level: ZSTD_LEVEL,
                                                           P.checksum_flag: 1})
        bags = {
            "pbd": write_demonstration(demo, work / "pbd"),
            "before": recorder_style_bag(work / "before", stored, every=None,
                                         compressor=before),
        }
        out = {style: measure(style, bag, args.flips, work, args.seed)
               for style, bag in bags.items()}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    base = out["before"]["lost_mean"]
    result = {
        "command": " ".join(["bench/bench_damage.py", *(argv or sys.argv[1:])]),
        "styles": out,
        "lost_mean_vs_before": {s: round(o["lost_mean"] / base, 4) if base else None
                                for s, o in out.items()},
        "seconds": round(time.perf_counter() - start, 1),
        "machine": machine_info(),
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
