#!/usr/bin/env python3
"""How much of each scenario's noise-free path lies in the known-safe space its demos swept.

For every committed scenario of both teacher profiles (``bags/<name>``, ``bags/novice/<name>``):
learn the model, then test each demo's noise-free tool path (`pbd_core.scenarios.nominal_paths`,
the scripted teacher's task before its imperfections) point by point against the occupancy
grid with the tool's capsule radius (`OccupancyGrid.points_safe`). A point outside is one no
plan could pass through with the tool, whatever the planner: the share says how far the grid
itself stands between a plan and the noise-free path (a necessary condition only: the final
link must fit as well). Prints JSON with the machine.

Run: ``.venv/bin/python bench/bench_noise_free_grid.py [NAME ...]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from machine import machine_info  # noqa: E402

from pbd_core.model import Learner  # noqa: E402
from pbd_core.scenarios import SCENARIOS, nominal_paths  # noqa: E402
from pbd_eval.evaluate import load_scenario  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", default=list(SCENARIOS))
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    rows = []
    for teacher, bags in (("expert", ROOT / "bags"), ("novice", ROOT / "bags" / "novice")):
        for name in args.names:
            if not (bags / name).is_dir():
                continue
            data = load_scenario(name, bags)
            model = Learner(seed=0).fit(data.demos)
            grid = model.grid
            radius = float(grid.radius[-1])  # the tool's capsule
            outside = [1.0 - float(grid.points_safe(P[:, None, :], radius).all(axis=1).mean())
                       for P in nominal_paths(name, seed=data.seed, teacher=data.teacher)]
            rows.append({"teacher": teacher, "scenario": name,
                         "outside_pct_mean": round(100.0 * float(np.mean(outside)), 2),
                         "outside_pct_max": round(100.0 * float(np.max(outside)), 2)})
    print(json.dumps({"benchmark": "noise-free paths against the demonstrated grid",
                      "tool_radius_m": radius if rows else None, "rows": rows,
                      "seconds": round(time.perf_counter() - t0, 1),
                      "machine": machine_info()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
