"""``RESULTS.md`` of ``pbd evaluate``: thesis tables 6.1-6.3 beside the peers."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from pbd_eval.findings import THESIS_T61, curvature_gap, residual_variance, wins_and_losses
from pbd_eval.tables import num, ratio, table

RECOVERY_PEERS = ("ProMP", "GMR", "DMP")
THESIS_FIVE = ("maze", "perturbation", "loop", "splits", "artist")


def method_rows(r: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    d = r["demonstrations"]
    rows.append(["demonstrations", num(d["curvature"]["mean"], 2), num(d["curvature"]["median"], 2),
                 num(d["curvature"]["p90"], 2), num(d["length"]), "0", "0", "–", "–", "–"])
    for k, m in r["methods"].items():
        if "curvature" not in m:
            rows.append([k, "failed", "", "", "", "", "", "", "", ""])
            continue
        mix = "–" if "mixing_plans" not in m else f"{m['mixing_plans']}/{m['plans']}"
        fail = f" ({m['failed']} failed)" if m["failed"] else ""
        rows.append([
            f"**{k}**" if k == "ours" else k + fail,
            num(m["curvature"]["mean"], 2), num(m["curvature"]["median"], 2),
            num(m["curvature"]["p90"], 2), num(m["length"]),
            f"{m['unsafe_poses']}/{m['poses']}", f"{m['unsafe_plans']}/{m['plans']}",
            num(m["fidelity_max"] * 1000, 1), mix, f"{m.get('short_of_goal', 0)}/{m['plans']}",
        ])
    return rows


def thesis_rows(th: Mapping[str, Any]) -> list[list[str]]:
    """Rows of the thesis comparison table: per scenario, the like-for-like average over
    the thesis' scenarios, and the average over every scenario."""
    rows = [[r["scenario"], num(r["ours_curvature_pct"], 1), num(r["thesis_curvature_pct"], 1),
             num(r.get("noise_free_curvature_pct"), 1), num(r["ours_length_pct"], 1),
             num(r["thesis_length_pct"], 1), num(r.get("noise_free_length_pct"), 1)]
            for r in th["rows"]]
    both = th.get("thesis_scenarios") or []
    if both and len(both) < len(th["rows"]):
        rows.append([f"**average, the thesis' {len(both)} scenarios**",
                     num(th["ours_thesis_scenarios_curvature_pct"], 1),
                     num(th["thesis_thesis_scenarios_curvature_pct"], 1),
                     num(th["noise_free_thesis_scenarios_curvature_pct"], 1),
                     num(th["ours_thesis_scenarios_length_pct"], 1),
                     num(th["thesis_thesis_scenarios_length_pct"], 1),
                     num(th["noise_free_thesis_scenarios_length_pct"], 1)])
    rows.append([f"**average, all {len(th['rows'])} scenarios** (thesis: stated)",
                 num(th["ours_mean_curvature_pct"], 1), num(th["thesis_mean_curvature_pct"], 1),
                 num(th.get("noise_free_mean_curvature_pct"), 1),
                 num(th["ours_mean_length_pct"], 1), num(th["thesis_mean_length_pct"], 1),
                 num(th.get("noise_free_mean_length_pct"), 1)])
    return rows


"""Known reasons why our plan keeps curvature the noise-free path does not have."""


def _peer_key(r: Mapping[str, Any], peer: str) -> str:
    """The per-strategy row of a peer where the scenario has one, else its plain row."""
    k = f"{peer} (per strategy)"
    return k if k in r.get("methods", {}) else peer


def _recovery_rows(scen: Mapping[str, Any]) -> list[list[str]]:
    rows = []
    for name, r in scen.items():
        rec = r.get("recovery", {})
        ours = rec.get("ours", {})
        task = r.get("ours_task", {})
        m = r["methods"].get("ours", {})
        red = r.get("reduction", {}).get("length_pct")
        free = (r.get("noise_free") or {}).get("length_pct")
        peers = []
        for peer in RECOVERY_PEERS:
            k = _peer_key(r, peer)
            pr = rec.get(k, {})
            pm = r["methods"].get(k, {})
            peers.append(f"{num(pr.get('mean_curvature'), 2)} "
                         f"({num(pm.get('curvature', {}).get('mean'), 2)}; "
                         f"{num(pm.get('fidelity_max') and 1000 * pm['fidelity_max'], 1)} mm)")
        rows.append([name, num(ours.get("mean_curvature"), 2), num(ours.get("median_curvature"), 2),
                     num(ours.get("length"), 2), num(red, 1), num(free, 1),
                     num(task.get("over_noise_free_max_pct"), 1),
                     f"{m.get('unsafe_poses', '–')} / {task.get('unsafe_segments', '–')}",
                     f"{task.get('reached_goal', '–')}/{m.get('plans', '–')}",
                     num(task.get("spread_excess_max_mm"), 2),
                     f"{num(m.get('curvature', {}).get('mean'), 2)}; "
                     f"{num(m.get('fidelity_max') and 1000 * m['fidelity_max'], 1)} mm",
                     *peers])
    return rows


def _mean_of(scen: Mapping[str, Any], get: Any, only: Sequence[str] | None = None) -> float | None:
    vals = [get(r) for n, r in scen.items() if only is None or n in only]
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals else None


def _recovery_section(res: Mapping[str, Any]) -> list[str]:
    """SPEC 7 task recovery per scenario and teacher profile, beside ProMP, GMR and DMP."""
    profiles = [("expert", res["scenarios"])]
    if res.get("novice"):
        profiles.append(("novice", res["novice"]["scenarios"]))
    L = ["## Task recovery (SPEC 7)", "",
         "Per scenario, (demos − plan) / (demos − noise-free path) for mean curvature, "
         "median curvature and length: 1 is as smooth and as short as the task the scripted "
         "teacher performed before its imperfections (`pbd_core.scenarios.nominal_paths`), "
         "0 no better than the demos. Also: how much shorter than the demos our plans are "
         "and how much shorter the noise-free paths are (%), the most any plan is longer than "
         "its own demonstration's noise-free path (%), unsafe poses / segments against the "
         "occupancy grid, plans reaching the goal, the most a plan point lies outside the "
         "local spread of its branch's demos (`pbd_core.metrics.spread_excess`, mm; at most "
         "0: inside), our mean curvature and fidelity, and for ProMP, GMR and DMP (their "
         "per-strategy rows where the scenario has strategies) the mean-curvature recovery "
         "(mean curvature; fidelity). The *expert* sets are `bags/<scenario>`, the *novice* "
         "sets `bags/novice/<scenario>` (`pbd_core.scenarios.novice`).", ""]
    header = ["scenario", "κ mean rec.", "κ median rec.", "length rec.", "shorter %",
              "noise-free shorter %", "max over noise-free %", "unsafe poses / segments",
              "goal", "outside spread mm", "ours κ; fidelity",
              *[f"{p} κ rec. (κ; fidelity)" for p in RECOVERY_PEERS]]
    for teacher, scen in profiles:
        L += [f"### {teacher} teacher", ""]
        L.append(table(header, _recovery_rows(scen)))
        L.append("")
        mk = _mean_of(scen, lambda r: r.get("recovery", {}).get("ours", {}).get(
            "mean_curvature"))
        worst = min(((n, r.get("recovery", {}).get("ours", {}).get("mean_curvature"))
                     for n, r in scen.items()), key=lambda x: -1e9 if x[1] is None else x[1])
        sh = _mean_of(scen, lambda r: r.get("reduction", {}).get("length_pct"), THESIS_FIVE)
        fsh = _mean_of(scen, lambda r: (r.get("noise_free") or {}).get("length_pct"),
                       THESIS_FIVE)
        L.append(f"Mean-curvature recovery averaged over the {len(scen)} scenarios: "
                 f"{num(mk, 2)} (lowest: {worst[0]}, {num(worst[1], 2)}). Over the thesis' five "
                 f"scenarios our plans are {num(sh, 1)} % shorter than the demos on average "
                 f"(the noise-free paths {num(fsh, 1)} %; the thesis' plans 10.5 %).")
        one = [n for n, r in scen.items() if not r.get("bifurcating")]
        beat = []
        for n in one:
            r = scen[n]
            ours = r["methods"]["ours"]
            for peer in ("ProMP", "GMR"):
                pm = r["methods"].get(peer)
                if pm and "curvature" in pm:
                    ok = (ours["curvature"]["mean"] < pm["curvature"]["mean"]
                          and ours["fidelity_max"] <= pm["fidelity_max"])
                    beat.append(f"{n} vs {peer}: {'lower' if ok else 'not lower'} mean "
                                f"curvature ({ours['curvature']['mean']:.2f} vs "
                                f"{pm['curvature']['mean']:.2f} 1/m) at fidelity "
                                f"{1000 * ours['fidelity_max']:.1f} vs "
                                f"{1000 * pm['fidelity_max']:.1f} mm")
        if beat:
            L.append("One-strategy scenarios: " + "; ".join(beat) + ".")
        L.append("")
        L.append(" ".join(f"![{n} {teacher}](eval/noise_free_{teacher}_{n}.png)"
                          for n in scen))
        L.append("")
    if "bumper" in res["scenarios"]:
        L += ["*bumper*: at each touch point the noise-free path goes down along the tool axis and "
              "comes back up exactly along itself, which Menger curvature scores 0 at the turn (the"
              " three points are collinear). The demonstrations approach and leave a touch point "
              "along slightly different lines, so each touch is a turn of nearly 180 degrees that "
              "the metric does count: the demos make it sharply (several hundred 1/m at one or two "
              "points, the spikes in the bumper figures' curvature panels). Our plans keep the "
              "corners into and out of each touch as sharp as the demos make them and come back out"
              " of most touches exactly the way they went in "
              "(`pbd_core.smoothing.smooth_across_scales`), so those touches score close to 0 as in"
              " the noise-free path; where the way out cannot follow the way in inside the "
              "occupancy grid and the demos' spread, the touch keeps a spike as in the demos. The "
              "median (its column) ignores the few spike points.", ""]
    return L


def _novice_methods(res: Mapping[str, Any]) -> list[str]:
    """Every method on the novice teacher's sets, as for the expert's."""
    if not res.get("novice"):
        return []
    L = ["## Every method, every scenario: novice teacher", "",
         "As above, on `bags/novice/<scenario>`.", ""]
    for name, r in res["novice"]["scenarios"].items():
        L += [f"### {name}, novice ({r['demos']} demos, strategies: "
              f"{', '.join(r['strategies'])}; questions: {', '.join(r['questions']) or 'none'})",
              ""]
        L.append(table(["method", "mean κ", "median κ", "90 % κ", "length", "unsafe poses",
                         "unsafe plans", "fidelity", "mixes", "short of goal"],
                        method_rows(r)))
        L += ["", f"![{name} novice plans](eval/plans_novice_{name}.png)", ""]
    return L


def results_markdown(res: Mapping[str, Any]) -> str:
    """``docs/RESULTS.md`` from the cleaned results dict of ``evaluate.run``."""
    scen = res["scenarios"]
    th = res["thesis"]
    L: list[str] = ["# Results", ""]
    src = sorted({r["source"] for r in scen.values()})
    L += [
        "Generated by `pbd evaluate --all -o docs/` (do not edit by hand; numbers are also in "
        "`docs/results.json`). Demonstrations: " + ", ".join(src) + ". Every method gets the "
        "same resampled demonstrations (joint space, `d_u` of SPEC 4) and plans one path from "
        "each demonstration's start, following that demonstration's strategy where there is "
        "a bifurcation. Metrics follow SPEC 7 on the tool-point path: curvature in 1/m "
        "(Menger, 5 mm resampling), length in m, unsafe poses against the demonstrated "
        "occupancy grid, fidelity = largest distance (mm) to the demos of the intended "
        f"strategy. A plan *mixes* strategies when it passes between them (more than "
        f"{1000 * 0.01:.0f} mm from every strategy, between the two nearest) or switches from "
        "one to another.",
        f"Total run time: {res.get('total_seconds', 0):.0f} s on this machine.",
        "",
        "Baselines: **replay** (the demonstration with the nearest start), **ProMP** "
        "(conditioned on the start), **DMP** (start, mean goal), **GMR** (time-driven GMM on "
        "(t, q)), all from `movement-primitives`/`gmr` on time-normalised demos; "
        "**ST-Isomap latent**: the thesis' chapter 3 planner (2-D ST-Isomap embedding, line "
        "segments through the latent course, Delaunay/barycentric lift). *(per strategy)* rows "
        "give a baseline the ground-truth strategy labels and fit it on that strategy's "
        "demos only. Our planner is given the same information in its own form: each of its "
        "plans is told the side its demonstration took at every detected bifurcation "
        "(the answers a teacher would give), so neither has to choose a strategy.",
        "",
        "The same scenarios taught on the UR5 and the Panda beside the WAM: "
        "`docs/RESULTS_ROBOTS.md` (`python -m pbd_eval.robots -o docs`).",
        "",
    ]
    if res.get("peers_available") is False:
        L += ["**Warning**: the `bench` extra (movement-primitives, gmr) was not installed for "
              "this run, so the ProMP, DMP and GMR rows are missing (`pip install .[bench]`).",
              ""]
    L += _recovery_section(res)
    L += ["## Thesis figures beside ours", ""]
    L.append(table(
        ["scenario", "ours: mean curvature reduction %", "thesis %", "noise-free path %",
         "ours: length reduction %", "thesis %", "noise-free path %"], thesis_rows(th)))
    L.append("")
    if th.get("thesis_tables_scenario_mean_curvature_pct") is not None:
        L.append(
            f"The thesis states averages of {th['thesis_mean_curvature_pct']:.1f} % (curvature) "
            f"and {th['thesis_mean_length_pct']:.1f} % (length) in sec. 6.5 (the paragraphs "
            "after tables 6.2 and 6.3, repeated in sec. 6.6 and the conclusions); its own "
            "table rows average "
            f"{th['thesis_tables_scenario_mean_curvature_pct']:.1f} % and "
            f"{th['thesis_tables_scenario_mean_length_pct']:.1f} % per scenario "
            f"({th['thesis_tables_row_mean_curvature_pct']:.1f} % and "
            f"{th['thesis_tables_row_mean_length_pct']:.1f} % over its "
            f"{th['thesis_table_rows']} rows), which the text does not explain. We compare "
            "with the stated figures, the harder target; the like-for-like row averages "
            "only the scenarios of its tables.")
        L.append("")
    L.append(
        "*Noise-free path*: the reduction the scripted teacher's intended paths themselves "
        "would score (`pbd_core.scenarios.nominal_paths`: the task before tremor, noise, "
        "pauses, backtracks and detours), i.e. what a plan that reproduced the task exactly "
        "would get. A plan that stays in the demonstrated space cannot be much shorter than "
        "that path, so the length column bounds what any such planner can show on these "
        "demonstrations.")
    L.append("")
    oc, ol = th["ours_mean_curvature_pct"], th["ours_mean_length_pct"]
    if oc is not None and ol is not None:
        verdict = []
        for what, ours_v, thesis_v in (("mean-curvature", oc, th["thesis_mean_curvature_pct"]),
                                       ("length", ol, th["thesis_mean_length_pct"])):
            if ours_v >= thesis_v:
                verdict.append(f"our average {what} reduction ({ours_v:.1f} %) beats the "
                               f"thesis' {thesis_v:.1f} %")
            else:
                verdict.append(f"our average {what} reduction ({ours_v:.1f} %) falls short of "
                               f"the thesis' {thesis_v:.1f} % by {thesis_v - ours_v:.1f} points")
        L.append("Averaged over scenarios, " + "; ".join(verdict) + ".")
        fc, fl = th.get("noise_free_mean_curvature_pct"), th.get("noise_free_mean_length_pct")
        if fc is not None and fl is not None:
            L.append(
                f"The noise-free paths themselves average {fc:.1f} % lower mean curvature and "
                f"{fl:.1f} % shorter than the demonstrations"
                + (": a plan reproducing the intended task exactly would not reach the "
                   "thesis' figures on these demonstrations either."
                   if fc < th["thesis_mean_curvature_pct"] or fl < th["thesis_mean_length_pct"]
                   else "."))
        short = sum(r["methods"].get("ours", {}).get("short_of_goal", 0) for r in scen.values())
        if short:
            L.append(f"{short} of our plans stop more than 2 cm short of the goal; their "
                     "lengths count in the length reduction, which is therefore flattered.")
        L.append("")
        L.append(
            "Why the numbers differ: the thesis' demonstrations were human kinesthetic "
            "recordings; ours come from the scripted teacher (tremor, encoder quantisation, "
            "pauses, a backtrack or detour), whose jitter level sets how much curvature there "
            "is to remove. The thesis' curvature unit is not stated; its absolute values are "
            "not comparable with ours, only the reductions are.")
        L.append("")
        L += curvature_gap(th, scen)
    L += ["## Tables 6.2 and 6.3: curvature and length per strategy", ""]
    rows = []
    for name, r in scen.items():
        for row in r["rows"]:
            rows.append([name, row["group"], row["n"], num(row["demo_mean"], 3),
                         num(row["demo_median"], 3), num(row.get("plan_mean"), 3),
                         num(row.get("plan_median"), 3),
                         f"({num(row['demo_len'][0], 4)}, {num(row['demo_len'][1], 4)})",
                         f"({num(row.get('plan_len', (None, None))[0], 4)}, "
                         f"{num(row.get('plan_len', (None, None))[1], 4)})"])
    L.append(table(["scenario", "strategy", "N", "demo mean κ", "demo median κ",
                     "learned mean κ", "learned median κ", "demo length (mean, sd)",
                     "learned length (mean, sd)"], rows))
    L.append("")
    if "maze_growth" in res:
        L += ["## Table 6.1: maze curvature as demonstrations are added", "",
              "Learned (n): the plan from the first demonstration's start with the first n "
              "demonstrations. Thesis values (its units) in the last column.", ""]
        rows = []
        for label, s in res["maze_growth"].items():
            if "error" in s:
                rows.append([label, "failed: " + s["error"], "", "", "", "", ""])
                continue
            t = THESIS_T61.get(label)
            rows.append([label, num(s["mean"], 2), num(s["p25"], 2), num(s["median"], 2),
                         num(s["p75"], 2), num(s["p90"], 2),
                         "–" if t is None else " / ".join(f"{v:.2f}" for v in t)])
        L.append(table(["label", "mean", "25 %", "50 %", "75 %", "90 %",
                         "thesis mean/25/50/75/90"], rows))
        L += ["", "![maze growth](eval/maze_growth.png)", ""]
    L += ["## Every method, every scenario", "",
          "κ in 1/m; unsafe = poses outside the demonstrated occupancy grid / all poses, and "
          "plans with any; fidelity = worst distance to the intended strategy's demos (mm); "
          "mixes = plans that pass between or switch strategies; short of goal = plans ending "
          "more than 2 cm from their strategy's mean demonstrated goal.", ""]
    for name, r in scen.items():
        L += [f"### {name} ({r['demos']} demos, strategies: {', '.join(r['strategies'])}; "
              f"questions: {', '.join(r['questions']) or 'none'})", ""]
        L.append(table(["method", "mean κ", "median κ", "90 % κ", "length", "unsafe poses",
                         "unsafe plans", "fidelity", "mixes", "short of goal"],
                        method_rows(r)))
        L += ["", f"![{name} plans](eval/plans_{name}.png) "
              f"![{name} curvature](eval/curvature_{name}.png)", ""]
    L += _novice_methods(res)
    lose, win = wins_and_losses(scen, res)
    L += ["## Where we lose", ""]
    L += [f"- {x}" for x in lose] or ["- Nowhere in these runs."]
    L += ["", "## Where we win", ""]
    L += [f"- {x}" for x in win] or ["- Nowhere in these runs."]
    L.append("")
    if any("graph_quality" in r for r in scen.values()):
        L += ["## Neighbor-graph quality (fig. 5.9)", "",
              "Residual variance 1 − R² between geodesic distances through each graph and "
              "Euclidean distances of its Isomap embedding (SVD: original vs projected "
              "distances), joint space, points subsampled evenly to at most 1200. "
              "*coverage*: share of points in the graph's largest connected component (the "
              "part embedded). Lower is better.", ""]
        rows = []
        for name, r in scen.items():
            for kind, q in r.get("graph_quality", {}).items():
                rv = q["residual"]
                rows.append([name, kind] + [num(rv.get(str(d), rv.get(d)), 3) for d in range(1, 7)]
                            + [num(q["coverage"], 2)])
        L.append(table(["scenario", "graph", "1-D", "2-D", "3-D", "4-D", "5-D", "6-D",
                         "coverage"], rows))
        L += [""]
        svd2 = [residual_variance(r["graph_quality"]["SVD"], 2) for r in scen.values()
                if "SVD" in r.get("graph_quality", {})]
        svd2 = [v for v in svd2 if v is not None]
        if svd2:
            L += [f"SVD scores at most {max(svd2):.2g} at 2-D in every scenario. That is not "
                  "a better graph: SVD involves no graph. Its score compares the points' "
                  "straight-line distances with those of their projection onto the top "
                  "principal components, so it only says that the demonstrated "
                  "configurations lie close to a 2-D plane of joint space (the tool moves "
                  "over a board, and over that small range the joint angles are nearly a "
                  "linear function of the tool position). The graphs' rows must reproduce "
                  "geodesic distances along the demonstrations, which bend around the "
                  "obstacles and jump between branches, and no plane holds those; the "
                  "rows compare graphs with each other, not with SVD.", ""]
        L += ["![residual variance](eval/residual_variance.png)", ""]
        if "maze" in scen:
            L += ["![maze embeddings](eval/maze_embedding.png)", ""]
    L += ["## Speed", ""]
    trows = []
    for name, r in scen.items():
        ours_t = r["timing"].get("ours", {})
        for k, t in r["timing"].items():
            trows.append([name, k, num(t["fit"], 3), num(t["generate"], 4),
                          ratio(t["fit"], ours_t.get("fit")),
                          ratio(t["generate"], ours_t.get("generate"))])
    L += ["Fit and generate (per plan) seconds per method, and as a ratio to ours in the same "
          "run (below 1: faster than ours). Ours: fit = `Learner.fit`, generate = "
          "`TaskModel.plan`; every method is timed without scoring, after the peer "
          "libraries have been imported and run once.", ""]
    L.append(table(["scenario", "method", "fit s", "generate s", "fit / ours",
                     "generate / ours"], trows))
    L.append("")
    if "speed" in res:
        sp = res["speed"]
        g = sp["growth"]
        base = g[0]
        L += [f"Stage times on the `{sp['scenario']}` scenario with n demonstrations "
              "performed by the scripted teacher; ratio = time / time at "
              f"{base['demos']} demos, measured in the same run.", ""]
        rows = []
        for row in g:
            rows.append([row["demos"], int(row["points"])]
                        + [f"{row[s]:.3f} ({row[s] / max(base[s], 1e-9):.1f}×)"
                           for s in ("resample", "grid+SDF", "graph", "bifurcations", "plan")]
                        + [f"{row['fit_total']:.2f}"])
        L.append(table(["demos", "points", "resample", "grid+SDF", "graph", "bifurcations",
                         "plan", "fit total"], rows))
        L.append("")
        if sp.get("stopped"):
            L += [f"Growth {sp['stopped']}.", ""]
        if any("methods" in row for row in g):
            names = list(dict.fromkeys(k for row in g for k in row.get("methods", {})))
            L += ["Every method on the same n demonstrations: fit seconds / generate seconds "
                  "(mean of the first three starts), and each as a ratio to ours at that n "
                  "(ours: fit total / plan); timed up to "
                  f"{sp.get('method_growth_max', '–')} demos, beyond which ProMP's EM fit "
                  "alone takes over a minute.", ""]
            rows = []
            for row in g:
                cells = [row["demos"], f"{row['fit_total']:.2f} / {row['plan']:.3f}"]
                for k in names:
                    t = row.get("methods", {}).get(k, {})
                    if "fit" not in t:
                        cells.append("failed" if t else "–")
                        continue
                    cells.append(f"{t['fit']:.3f} ({ratio(t['fit'], row['fit_total'])}) / "
                                 f"{t['generate']:.4f} "
                                 f"({ratio(t['generate'], row['plan'])})")
                rows.append(cells)
            L.append(table(["demos", "ours", *names], rows))
            L.append("")
        L += [f"Peak traced memory of one fit on {sp['peak_traced_demos']} demos: "
              f"{sp['peak_traced_mib']:.0f} MiB; peak resident set of the whole evaluation: "
              f"{sp['max_rss_mib']:.0f} MiB.", "", "![speed](eval/speed_growth.png)", ""]
    return "\n".join(L) + "\n"
