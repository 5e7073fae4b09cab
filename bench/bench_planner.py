"""Benchmark the planner (thesis Alg 6.1) per plan step.

Synthetic case: 12 noisy joint-space demonstrations of the WAM, about 500 points each,
planned in joint space from each demo's start, without and with the occupancy grid +
SDF safety check. When ``bags/<scenario>/demo_*`` bag directories exist, each scenario
is learned (joint space, default ``d_u``) and planned from its first demo as well.
``learn_s`` sums the graph, planner context (with its retrace marks) and grid + SDF
builds; ``smooth_s_per_plan`` is the `smooth` that `TaskModel.plan` applies to a plan that
reaches the goal (both smoothings, `follow_consensus` and `smooth_walk`, the smoother
kept, then `smooth_across_scales` and `into_spread`), so one plan costs ``s_per_plan +
smooth_s_per_plan``.

``--robot NAME`` (repeatable: wam, panda, ur5) measures those robots instead: for a
robot other than the WAM the synthetic demonstrations run in its joint space through
the IK of a 0.5 m path across its scenario board (`pbd_core.scenarios.robots`), and its
bags are ``bags/<robot>/<scenario>``; ``vs_wam`` gives the ratios to the WAM's
reference case measured in the same run. Targets (12 x 500): learn under 1 s, a plan
with the grid under 0.3 s. ``--repeat N`` keeps the fastest of N builds of the
reference case and of each of its plans (on a machine shared with other work).
Prints one JSON document. Run: ``.venv/bin/python bench/bench_planner.py [--quick]
[--robot ur5 --robot panda]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from machine import machine_info  # noqa: E402  (bench/machine.py)

from pbd_core.demonstration import Demonstration, resample  # noqa: E402
from pbd_core.neighbor_graph import NeighborGraph  # noqa: E402
from pbd_core.occupancy import OccupancyGrid  # noqa: E402
from pbd_core.planner import plan  # noqa: E402
from pbd_core.planner_context import PlannerContext  # noqa: E402
from pbd_core.robot import RobotModel  # noqa: E402
from pbd_core.smoothing import smooth  # noqa: E402

WAM_SYNTHETIC = (
    np.array([-0.3, 0.6, 0.1, 1.6, -0.2, 0.5, 0.0]),
    np.array([0.4, 0.9, -0.2, 1.2, 0.3, 0.2, 0.4]),
    np.array([0.0, 0.15, 0.2, -0.2, 0.0, 0.1, 0.0]),
)
"""Start, end and mid-course bend (rad) of the WAM's synthetic demonstrations (a tool
path of 0.50 m)."""
BOARD_PATH = ((0.0, -0.25, 0.05), (0.06, 0.0, 0.05), (0.0, 0.25, 0.05))
"""Start, middle and end (m from the board centre) of the other robots' synthetic path."""


def synthetic_course(robot: RobotModel) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(start, end, bend)`` joint configurations of the synthetic demonstrations: the
    WAM's `WAM_SYNTHETIC`; for another robot, tool-down IK of `BOARD_PATH` on its board."""
    from pbd_core.scenarios import robots

    if robots.kind(robot) == "wam":
        return WAM_SYNTHETIC
    B = robots.board_frame(robot)
    X = np.array(BOARD_PATH) + B[:3, 3]
    post = robots.posture(robot, X, np.zeros(len(X)))
    qa, qm, qb = (robot.ik(x, p, target_direction=[0.0, 0.0, -1.0], posture=p, settle=200)
                  for x, p in zip(X, post, strict=True))
    return qa, qb, qm - 0.5 * (qa + qb)


def synthetic(robot: RobotModel, n_demos: int, n_points: int, seed: int) -> list[Any]:
    """``n_demos`` jittery joint-space demos resampled to about ``n_points`` points."""
    rng = np.random.default_rng(seed)
    qa, qb, bend = synthetic_course(robot)
    J = robot.n_joints
    n = 3 * n_points
    s = np.linspace(0.0, 1.0, n)[:, None]
    demos = []
    for i in range(n_demos):
        wob = gaussian_filter1d(rng.standard_normal((n, J)), 40, axis=0, mode="nearest")
        jit = gaussian_filter1d(rng.standard_normal((n, J)), 1.5, axis=0, mode="nearest")
        Q = qa + (qb - qa) * s + bend * np.sin(np.pi * s)
        Q = Q + 0.005 * wob / wob.std(axis=0) + 0.0005 * jit / jit.std(axis=0)
        t = np.linspace(0.0, 8.0 * rng.uniform(0.8, 1.2), n)
        demos.append(Demonstration.from_samples(f"demo_{i:03d}", robot.joint_names, t, Q))
    length = np.median([np.linalg.norm(np.diff(d.positions, axis=0), axis=1).sum() for d in demos])
    d_u = float(length / (n_points - 1))
    return [resample(d, robot, space="joint", d_u=d_u) for d in demos]


def time_plans(ctx: PlannerContext, robot: RobotModel, starts: list[np.ndarray],
               repeat: int = 1, **kwargs: Any) -> dict[str, Any]:
    """Plans from ``starts`` (each timed as the fastest of ``repeat``); with a ``grid``,
    also the `smooth` that `TaskModel.plan` applies to each plan that reaches the goal
    (``smooth_s_per_plan``)."""
    plan(ctx, starts[0], robot=robot, max_steps=5, **kwargs)
    grid = kwargs.get("grid")
    steps, seconds, reached = 0, 0.0, 0
    per_plan, per_smooth = [], []
    for q in starts:
        p, dt = _timed(lambda q=q: plan(ctx, q, robot=robot, **kwargs), repeat)
        steps += len(p) - 1
        seconds += dt
        reached += int(p.reached_goal)
        per_plan.append(dt)
        if grid is not None and p.reached_goal:
            t0 = time.perf_counter()
            smooth(p, robot, grid, [t.tool_positions for t in ctx.trajectories])
            per_smooth.append(time.perf_counter() - t0)
    out = {
        "plans": len(starts),
        "reached_goal": reached,
        "steps_per_plan": round(steps / len(starts), 1),
        "ms_per_step": round(1e3 * seconds / max(steps, 1), 4),
        "s_per_plan": round(float(np.mean(per_plan)), 4),
    }
    if per_smooth:
        out["smooth_s_per_plan"] = round(float(np.mean(per_smooth)), 4)
    return out


def _timed(build: Any, repeat: int) -> tuple[Any, float]:
    """``build()`` ``repeat`` times: its last result and the fastest time (s)."""
    best, out = float("inf"), None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        out = build()
        best = min(best, time.perf_counter() - t0)
    return out, best


def synthetic_case(robot: RobotModel, n_demos: int, n_points: int,
                   repeat: int = 1) -> dict[str, Any]:
    """Learn (graph, context, grid + SDF; each the fastest of ``repeat`` builds) and plan
    the synthetic demonstrations."""
    trajs = synthetic(robot, n_demos, n_points, seed=0)
    graph, graph_s = _timed(
        lambda: NeighborGraph.build([t.points for t in trajs], d_u=trajs[0].d_u), repeat)
    ctx, ctx_s = _timed(lambda: PlannerContext(graph, trajs), repeat)

    def grid_and_sdf() -> tuple[Any, Any]:
        grid = OccupancyGrid.build(robot, trajs)
        return grid, grid.nearest_safe_voxel_field()

    (grid, sdf), grid_s = _timed(grid_and_sdf, repeat)
    starts = [t.configurations[0] for t in trajs]
    return {
        "demos": n_demos,
        "points": len(graph.points),
        "d_u_rad": round(trajs[0].d_u, 5),
        "graph_build_s": round(graph_s, 3),
        "context_build_s": round(ctx_s, 4),
        "grid_and_sdf_build_s": round(grid_s, 3),
        "learn_s": round(graph_s + ctx_s + grid_s, 3),
        "without_grid": time_plans(ctx, robot, starts, repeat),
        "with_grid_and_sdf": time_plans(ctx, robot, starts[:4], repeat, grid=grid, sdf=sdf),
    }


def bag_cases(robot: RobotModel) -> list[dict[str, Any]]:
    from pbd_core.scenarios import robots

    wam = robots.kind(robot) == "wam"
    bags = ROOT / "bags" if wam else ROOT / "bags" / robot.name
    if not bags.is_dir():
        return []
    out = []
    for scenario in sorted(p for p in bags.iterdir() if p.is_dir()):
        demos_dirs = sorted(
            p for p in scenario.iterdir() if p.is_dir() and p.name.startswith("demo_")
        )
        if not demos_dirs:
            continue
        entry: dict[str, Any] = {"scenario": scenario.name, "demos": len(demos_dirs)}
        try:
            from pbd_core.model import Learner
            from pbd_msgs_py.read import read_demonstrations

            demos = read_demonstrations(demos_dirs)
            t0 = time.perf_counter()
            model = Learner(robot=robot).fit(demos)
            entry["learn_s"] = round(time.perf_counter() - t0, 3)
            t0 = time.perf_counter()
            p = model.plan(model.start_of(demos_dirs[0].name))
            dt = time.perf_counter() - t0
            entry.update({
                "points": len(model.graph.points),
                "steps": len(p) - 1,
                "reached_goal": bool(p.reached_goal),
                "ms_per_step": round(1e3 * dt / max(len(p) - 1, 1), 4),
                "s_per_plan": round(dt, 4),
            })
        except Exception as exc:  # a scenario that cannot be learned is reported, not fatal
            entry["error"] = f"{type(exc).__name__}: {exc}"
        out.append(entry)
    return out


def robot_case(robot: RobotModel, quick: bool, repeat: int = 1) -> dict[str, Any]:
    out: dict[str, Any] = {"reference_12x500": synthetic_case(robot, 12, 500, repeat)}
    if not quick:
        out["scaling"] = [synthetic_case(robot, n, 500) for n in (3, 6, 24)]
        out["bags"] = bag_cases(robot)
    return out


def _vs(ref: dict[str, Any], base: dict[str, Any]) -> dict[str, float]:
    """Ratios of a robot's reference figures to the WAM's."""
    keys = (("learn_s", lambda c: c["learn_s"]),
            ("plan_s_with_grid", lambda c: c["with_grid_and_sdf"]["s_per_plan"]))
    return {k: round(f(ref) / f(base), 2) for k, f in keys if f(base) > 0}


def main() -> None:
    from pbd_core.robot import ROBOTS

    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="reference case only, no bags")
    ap.add_argument("--robot", action="append", choices=list(ROBOTS),
                    help="measure this robot (repeatable; default wam)")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="time each build of the 12 x 500 reference case N times and keep "
                    "the fastest (a machine shared with other work)")
    args = ap.parse_args()
    names = list(dict.fromkeys(args.robot or ["wam"]))
    result: dict[str, Any] = {
        "benchmark": "planner (Alg 6.1), joint space",
        "machine": machine_info(),
        "repeat": args.repeat,
    }
    if names == ["wam"]:
        result.update(robot_case(RobotModel.wam(), args.quick, args.repeat))
        print(json.dumps(result, indent=2))
        return
    base = synthetic_case(RobotModel.wam(), 12, 500, args.repeat)
    result["wam_reference_12x500"] = base
    result["robots"] = {}
    for name in names:
        case = base if name == "wam" else None
        entry = robot_case(RobotModel.from_name(name), args.quick,
                           args.repeat) if case is None else {
            "reference_12x500": case}
        entry["vs_wam"] = _vs(entry["reference_12x500"], base)
        result["robots"][name] = entry
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
