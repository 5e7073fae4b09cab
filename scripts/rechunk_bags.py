#!/usr/bin/env python3
"""Rewrite committed bags with the chunks pbd writes today (at most 0.5 s or 256 KiB of
records, each chunk with its CRCs): every message byte for byte, checked to read back
the same (`pbd_msgs_py.recover.rechunk_bag`).

Usage: ``.venv/bin/python scripts/rechunk_bags.py [DIR ...]`` (default: ``bags``); every
rosbag2 directory (one holding ``metadata.yaml``) under each DIR is rewritten.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pbd_msgs_py.recover import rechunk_bag  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="*", type=Path, default=[ROOT / "bags"])
    args = ap.parse_args(argv)
    t0 = time.time()
    bags = sorted({m.parent for d in args.dirs for m in d.rglob("metadata.yaml")})
    total = 0
    for bag in bags:
        counts = rechunk_bag(bag)
        total += sum(counts.values())
    print(f"rechunked {len(bags)} bags, {total} messages ({time.time() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
