"""Where our planner wins and where it is beaten, in plain statements computed from
the results of ``pbd evaluate`` (the "where we lose" part of ``RESULTS.md``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

THESIS_T61 = {
    "All Demonstrations": (3.86, 3.03, 3.77, 4.63, 5.54),
    "Learned (2)": (3.86, 2.94, 3.80, 4.71, 5.66),
    "Learned (3)": (3.76, 2.98, 3.67, 4.44, 5.45),
    "Learned (4)": (3.52, 2.78, 3.41, 4.17, 4.97),
    "Learned (5)": (3.33, 2.62, 3.28, 4.00, 4.74),
    "Learned (6)": (3.20, 2.55, 3.16, 3.83, 4.41),
}
"""Thesis table 6.1 (maze, plans from the first N demonstrations): curvature statistics
per row, in the table's column order."""

CURVATURE_CAUSES = {
    "splits": "where a chosen branch leaves the others, the walk jumps across to it while the "
              "swept tubes of the branches still overlap, and the occupancy-grid check "
              "forbids smoothing that jump away",
    "teacher9": "as in splits: the walk jumps to the chosen branch where it leaves the others "
                "and the grid check forbids smoothing the jump",
    "maze": "its 5 mm corridors leave almost no room inside the demonstrated space to cut "
            "or round a corner",
    "bumper": "at each touch point the tool approaches and retreats along its axis; the "
              "noise-free path turns back exactly on itself, which Menger curvature scores "
              "0; our plans come back out of most touches the way they went in and score "
              "close to 0 there too, but where the way out cannot follow the way in inside "
              "the grid and the demos' spread, a turn with a millimetre of sideways offset "
              "scores 300-400 1/m at the turn, as in the demos",
}


def wins_and_losses(scen: Mapping[str, Any],
            res: Mapping[str, Any] | None = None) -> tuple[list[str], list[str]]:
    """Plain statements of where our planner is beaten and where it wins.

    Computed from the results: failures, unsafe or mixing plans, plans more
    curved or longer than the demos (length differences under 1 mm ignored),
    per-strategy rows and curvature percentiles above the demos', peers that
    beat ours (safe ones outright, unsafe ones on smoothness), graph-quality
    rows where ours is worse, and, with the whole ``res``, the maze growth
    trend against table 6.1 and speed against every peer.
    """
    lose: list[str] = []
    win: list[str] = []
    for name, r in scen.items():
        ours = r["methods"].get("ours", {})
        if "curvature" not in ours:
            lose.append(f"**{name}**: our planner produced no plan "
                        f"({ours.get('failed', 0)} of {ours.get('plans', 0)} failed).")
            continue
        if ours.get("failed"):
            lose.append(f"**{name}**: {ours['failed']} of {ours['plans']} of our plans failed.")
        if ours.get("short_of_goal"):
            lose.append(f"**{name}**: {ours['short_of_goal']} of {ours['plans']} of our plans "
                        "end more than 2 cm from the demonstrated goal (they stop early), "
                        "which also shortens their mean length.")
        if ours["unsafe_poses"]:
            lose.append(f"**{name}**: {ours['unsafe_poses']} of our plan poses leave the "
                        "demonstrated occupancy grid (SPEC 7 requires 0).")
        if ours.get("mixing_plans"):
            lose.append(f"**{name}**: {ours['mixing_plans']} of our plans pass between "
                        "strategies.")
        red = r["reduction"]
        if red.get("mean_curvature_pct") is not None and red["mean_curvature_pct"] < 0:
            lose.append(f"**{name}**: our plans are {-red['mean_curvature_pct']:.1f} % *more* "
                        "curved than the demonstrations on average.")
        d_len = ours["length"] - r["demonstrations"]["length"]
        if d_len >= MM:
            lose.append(f"**{name}**: our plans are {1000 * d_len:.0f} mm "
                        f"({-red['length_pct']:.1f} %) *longer* than the demonstrations.")
        lose += _curvature_losses(name, r)
        safe_peers = {k: m for k, m in r["methods"].items()
                      if k != "ours" and "curvature" in m and m["unsafe_poses"] == 0
                      and not m.get("mixing_plans") and not m.get("failed")}
        for k, m in safe_peers.items():
            better = []
            if m["curvature"]["mean"] < ours["curvature"]["mean"]:
                better.append(f"smoother (mean curvature {m['curvature']['mean']:.2f} vs "
                              f"{ours['curvature']['mean']:.2f} 1/m)")
            if m["length"] < ours["length"] - MM:
                better.append(f"shorter ({m['length']:.3f} vs {ours['length']:.3f} m)")
            if better:
                lose.append(f"**{name}**: {k} is also safe and unmixed and is "
                            + " and ".join(better) + ".")
        unsafe_peers = [k for k, m in r["methods"].items()
                        if k != "ours" and "curvature" in m and m["unsafe_poses"] > 0]
        smoother_unsafe = [
            f"{k} ({m['curvature']['mean']:.2f} 1/m; {m['unsafe_poses']}/{m['poses']} poses "
            f"unsafe in {m['unsafe_plans']}/{m['plans']} plans"
            + (f", {m['mixing_plans']} mixing" if m.get("mixing_plans") else "") + ")"
            for k, m in r["methods"].items() if k in unsafe_peers
            and m["curvature"]["mean"] < ours["curvature"]["mean"]]
        if smoother_unsafe:
            lose.append(f"**{name}**: smoother than ours ({ours['curvature']['mean']:.2f} 1/m) "
                        "but leaving the demonstrated space: " + "; ".join(smoother_unsafe)
                        + ".")
        lose += _quality_losses(name, r)
        if ours["unsafe_poses"] == 0 and unsafe_peers:
            win.append(f"**{name}**: ours has 0 unsafe poses; {', '.join(unsafe_peers)} "
                       "leave the demonstrated space.")
        smoother = [k for k, m in r["methods"].items()
                    if k != "ours" and "curvature" in m
                    and m["curvature"]["mean"] > ours["curvature"]["mean"]]
        if smoother:
            win.append(f"**{name}**: ours is smoother than {', '.join(smoother)}.")
    if res is not None:
        lose += _growth_losses(res)
        lose += _speed_losses(res)
    return lose, win


MM = 1e-3
"""Length differences below this (m) are not reported as losses."""
QUALITY_MARGIN = 0.005
"""Residual variance by which another graph must beat ours to count as a loss."""


def _curvature_losses(name: str, r: Mapping[str, Any]) -> list[str]:
    """Strategies where our plans are more curved, and percentiles above the demos'."""
    out = []
    worse = [f"{row['group']} {row['plan_mean']:.2f} vs {row['demo_mean']:.2f}"
             for row in r["rows"] if row.get("plan_mean") is not None
             and len(r["rows"]) > 1 and row["plan_mean"] > row["demo_mean"]]
    if worse:
        out.append(f"**{name}**: in some strategies our plans are more curved than their "
                   f"demonstrations (mean κ, plan vs demos, 1/m): {'; '.join(worse)}.")
    ours, demo = r["methods"]["ours"]["curvature"], r["demonstrations"]["curvature"]
    above = [f"{lab} {ours[k]:.2f} vs {demo[k]:.2f}"
             for k, lab in (("median", "median"), ("p75", "75 %"), ("p90", "90 %"))
             if ours.get(k) is not None and demo.get(k) is not None and ours[k] > demo[k]]
    if above:
        out.append(f"**{name}**: our curvature percentiles above the demonstrations' "
                   f"(1/m, ours vs demos): {'; '.join(above)}.")
    med = [f"{row['group']} {row['plan_median']:.2f} vs {row['demo_median']:.2f}"
           for row in r["rows"] if row.get("plan_median") is not None and len(r["rows"]) > 1
           and row["plan_median"] > row["demo_median"]]
    if med:
        out.append(f"**{name}**: median κ of our plans above the demonstrations' per strategy "
                   f"(1/m): {'; '.join(med)}.")
    return out


def _quality_losses(name: str, r: Mapping[str, Any]) -> list[str]:
    """Embedding dimensions where k-Isomap or ST-Isomap has lower residual variance."""
    gq = r.get("graph_quality", {})
    if "ours" not in gq:
        return []
    out = []
    for kind, q in gq.items():
        if kind in ("ours", "SVD"):
            continue
        ours_rv = {d: residual_variance(gq["ours"], d) for d in range(1, 7)}
        peer_rv = {d: residual_variance(q, d) for d in range(1, 7)}
        dims = [d for d in range(1, 7) if peer_rv[d] is not None and ours_rv[d] is not None
                and peer_rv[d] < ours_rv[d] - QUALITY_MARGIN]
        if dims:
            cells = ", ".join(f"{d}-D {ours_rv[d]:.3f} vs {peer_rv[d]:.3f}"
                              for d in dims)
            out.append(f"**{name}**: {kind} embeds better than our graph (residual variance, "
                       f"ours vs {kind}): {cells}.")
    return out


def residual_variance(q: Mapping[str, Any], d: int) -> float | None:
    """The residual variance of a graph-quality row at embedding dimension ``d``."""
    res = q["residual"]
    v = res.get(str(d), res.get(d))
    return None if v is None else float(v)


def _growth_losses(res: Mapping[str, Any]) -> list[str]:
    """Table 6.1: does our maze plan get smoother with more demos, as the thesis' does?"""
    mg = res.get("maze_growth")
    if not mg:
        return []
    learned = [(k, v) for k, v in mg.items() if k.startswith("Learned") and "mean" in v]
    if len(learned) < 2:
        return []
    (k0, v0), (k1, v1) = learned[0], learned[-1]
    t0, t1 = THESIS_T61.get(k0), THESIS_T61.get(k1)
    out = []
    if v1["mean"] > 0.9 * v0["mean"]:
        out.append(
            f"**maze (table 6.1)**: more demonstrations do not make our plan smoother: mean κ "
            f"{v0['mean']:.2f} with {k0[9:-1]} demos, {v1['mean']:.2f} with {k1[9:-1]}"
            + (f", where the thesis' falls {t0[0]:.2f} → {t1[0]:.2f} "
               f"({100 * (t0[0] - t1[0]) / t0[0]:.0f} % lower)" if t0 and t1 else "") + ".")
    demo = mg.get("All Demonstrations", {})
    if demo.get("p90") is not None and v1["p90"] > demo["p90"]:
        out.append(f"**maze (table 6.1)**: the 90th percentile of {k1} is {v1['p90']:.2f} "
                   f"against {demo['p90']:.2f} for all demonstrations (the thesis': "
                   + (f"{t1[4]:.2f} vs {THESIS_T61['All Demonstrations'][4]:.2f}" if t1 else "–")
                   + "): our plan's corners are sharper than the demos'.")
    return out


MEASURABLE_S = 1e-4
"""Times below this (s) are not used as the denominator of a speed ratio."""


def _times(v: float) -> str:
    return f"{v:.0f}×" if v >= 10 else (f"{v:.1f}×" if v >= 1 else f"{v:.2g}×")


def _speed_losses(res: Mapping[str, Any]) -> list[str]:
    """Our fit and generate times against every peer's, and the stages' growth."""
    out = []
    ratios: dict[str, dict[str, list[float]]] = {}
    for r in res["scenarios"].values():
        ours = r["timing"].get("ours")
        if not ours:
            continue
        for k, t in r["timing"].items():
            # Replay learns nothing and GMR's generate is a stored mean: their times
            # are too small to time, so only the ratios of measurable times count.
            if k == "ours" or "fit" not in t:
                continue
            d = ratios.setdefault(k, {"fit": [], "generate": []})
            for w in ("fit", "generate"):
                if t[w] >= MEASURABLE_S:
                    d[w].append(ours[w] / t[w])
    faster = []
    for k, d in ratios.items():
        parts = []
        for w in ("fit", "generate"):
            if any(x > 1.0 for x in d[w]):
                lo, hi = min(d[w]), max(d[w])
                parts.append(f"{w} {_times(lo)}" if _times(lo) == _times(hi)
                             else f"{w} {_times(lo)}–{_times(hi)}")
        if parts:
            faster.append(f"{k} ({', '.join(parts)})")
    if faster:
        out.append("**speed**: ours is slower than these peers in the same runs (our time / "
                   "theirs, range over scenarios; replay and GMR's generate take under "
                   f"{1000 * MEASURABLE_S:.1f} ms and are left out): "
                   + "; ".join(faster) + ".")
    sp = res.get("speed")
    if sp and len(sp["growth"]) > 1:
        a, b = sp["growth"][0], sp["growth"][-1]
        pts = b["points"] / max(a["points"], 1.0)
        grow = []
        for s in ("graph", "bifurcations", "fit_total"):
            if a[s] > 0 and b[s] > 0:
                e = math.log(b[s] / a[s]) / math.log(pts)
                grow.append(f"{s} {b[s] / a[s]:.0f}× (∝ points^{e:.1f})")
        out.append(f"**speed**: from {a['demos']} to {b['demos']} demos ({pts:.0f}× the "
                   f"points) our stages grow faster than linearly: {', '.join(grow)}; "
                   f"a {b['demos']}-demo fit takes {b['fit_total']:.1f} s.")
    return out


def curvature_gap(th: Mapping[str, Any], scen: Mapping[str, Any]) -> list[str]:
    """Per scenario: how far our curvature reduction is from the noise-free headroom."""
    fc, oc = th.get("noise_free_mean_curvature_pct"), th.get("ours_mean_curvature_pct")
    if fc is None or oc is None:
        return []
    if fc > oc:
        head = (f"The curvature shortfall is mostly ours, not the task's: the noise-free paths "
                f"are {fc:.1f} % less curved than the demonstrations on average and our plans "
                f"{oc:.1f} %, so a plan reproducing the intended task would gain "
                f"{fc - oc:.1f} points more")
    else:
        head = (f"The curvature shortfall is the task's, not ours: the noise-free paths are "
                f"{fc:.1f} % less curved than the demonstrations on average and our plans "
                f"{oc:.1f} %, already more")
    L = [f"{head} (length: the noise-free paths are only "
         f"{th.get('noise_free_mean_length_pct') or 0.0:.1f} % shorter, so little length "
         "can be gained at all). Per scenario (ours / noise-free, points short), with the "
         "reason where it is known:", ""]
    for r in th["rows"]:
        o, f = r["ours_curvature_pct"], r.get("noise_free_curvature_pct")
        if o is None or f is None:
            continue
        why = CURVATURE_CAUSES.get(r["scenario"])
        note = ("close to the headroom" if f - o <= 2.0
                else why or "cause not established")
        L.append(f"- **{r['scenario']}**: {o:.1f} / {f:.1f} % ({f - o:.1f}): {note}.")
    return [*L, ""]
