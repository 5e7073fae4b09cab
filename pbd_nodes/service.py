"""The service layer of the shell: what the ``pbd`` command and the nodes do with files.

Bags in, models, reports and plan bags out, answers recorded: each function reads its
inputs, makes one call into ``pbd_core`` and writes the result. The CLI (its output
formatting is in `pbd_nodes.cli`) and the learner, planner and teacher_query nodes share
them.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pbd_core import metrics
from pbd_core.errors import (
    BagError,
    FileError,
    LearningError,
    ModelError,
    PbdError,
    PlanningError,
    QuestionError,
    StartRegionError,
    TaskFrameError,
)
from pbd_core.model import Learner, TaskModel
from pbd_core.model_storage import recover_interrupted_save
from pbd_core.plan import Plan, StopReason
from pbd_core.questions import AnswerBook
from pbd_core.robot import RobotModel

RobotChoice = str | RobotModel | Callable[[Sequence[str]], RobotModel]
"""A named robot, a `RobotModel`, or a function giving the robot from the joint names of
the first demonstration (the CLI's default: the named robot whose joints they are)."""


def choose_robot(robot: RobotChoice, demos: Sequence[Any]) -> str | RobotModel:
    """The robot of `RobotChoice` ``robot`` for ``demos``."""
    if callable(robot) and not isinstance(robot, RobotModel):
        return robot(list(demos[0].joint_names) if demos else [])
    return robot


_MESSAGE_ERRORS = (ModelError, QuestionError, PlanningError, TaskFrameError, LearningError)


@contextlib.contextmanager
def naming(path: Path) -> Iterator[None]:
    """Errors raised inside name the model ``path`` (prefixed unless they already do)."""
    try:
        yield
    except PbdError as exc:
        if str(path) in str(exc) or type(exc) not in _MESSAGE_ERRORS:
            raise
        raise type(exc)(f"{path}: {exc}") from None


def note(where: object, text: str) -> None:
    """Print what a command repaired or decided as ``pbd: <where>: <text>`` on stderr."""
    print(f"pbd: {where}: {text}", file=sys.stderr, flush=True)


def load_demos(
    paths: Sequence[Path],
    *,
    reorder: bool = False,
    notes: dict[str, list[str]] | None = None,
    robot: RobotChoice | None = None,
) -> list[Any]:
    """Read demo bags; print what loading repaired or skipped (``Demonstration.notes``:
    duplicated stamps dropped, damaged MCAP recovered, stray messages skipped, samples
    beyond ``robot``'s joint limits clipped or dropped (`within_limits`), ...) to stderr as
    ``pbd: <bag>: <note>`` and add it to ``notes`` (bag path -> its notes)."""
    from pbd_core.demonstration import within_limits
    from pbd_msgs_py.read import read_demonstration

    demos = [read_demonstration(p, reorder=reorder) for p in paths]
    if robot is not None:
        arm = robot_model(choose_robot(robot, demos))
        for p, d in zip(paths, demos, strict=True):
            if d.task_frame is not None and d.task_frame_id not in ("", arm.base_link):
                raise BagError(p, f"/pbd/task_frame poses are in frame {d.task_frame_id}; "
                               f"the {arm.name}'s base frame is {arm.base_link} (transform the "
                               "detections into it before recording, or choose the robot "
                               "they were recorded on)")
        demos = [within_limits(d, arm) for d in demos]
    for p, demo in zip(paths, demos, strict=True):
        for line in demo.notes:
            note(p, line)
        if notes is not None and demo.notes:
            notes.setdefault(str(p), []).extend(demo.notes)
    return demos


def robot_model(robot: str | RobotModel) -> RobotModel:
    """``robot`` as a `RobotModel` (a name is built with `RobotModel.from_name`)."""
    return robot if isinstance(robot, RobotModel) else RobotModel.from_name(robot)


def _add_to_json(path: Path, key: str, value: Any) -> None:
    """Set ``key`` in the JSON object file ``path`` (atomic replace)."""
    data = json.loads(path.read_text())
    data[key] = value
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    os.replace(tmp, path)


def learn(
    bag_paths: Sequence[Path],
    out: Path,
    *,
    robot: RobotChoice = "wam",
    previous: TaskModel | None = None,
    reorder: bool = False,
    notes: dict[str, list[str]] | None = None,
    keep_previous: bool | str = False,
    **settings: Any,
) -> TaskModel:
    """Learn from bags and save the model; answers of ``previous`` (or of ``out``) carry over.

    What loading repaired (see :func:`load_demos`) goes to stderr, into ``notes`` and into
    ``model.json`` as ``load_notes`` (bag path -> notes). ``keep_previous``: a model
    already in ``out`` is moved to the first free ``out.1``, ``out.2``, ... (never
    overwritten); which of its answers were carried over and which dropped (their
    question no longer exists) is printed and kept as ``previous_model`` in
    ``model.json``. ``keep_previous="answers"`` keeps it aside only when an answer would
    be dropped or it cannot be read (the learner node's choice: a learn after every new
    demonstration then replaces a model only when nothing a person gave is lost).
    ``settings``: the learning settings (`pbd_core.model.learner_settings`), passed to
    `Learner`."""
    found: dict[str, list[str]] = {} if notes is None else notes
    demos = load_demos(bag_paths, reorder=reorder, notes=found, robot=robot)
    learner = Learner(robot=choose_robot(robot, demos), **settings)
    recover_interrupted_save(out)
    had_model = os.path.lexists(out / "model.json")
    unreadable = ""
    if previous is None and had_model:
        try:
            previous = TaskModel.load(out)
        except PbdError as exc:
            previous, unreadable = None, str(exc)
    model = learner.fit(demos, answers=previous.answers if previous else None)
    carried = _carried(previous.answers if previous else None, model.answers)
    keep = bool(keep_previous) if keep_previous != "answers" else bool(
        unreadable or carried["answers_dropped"])
    kept_as = _free_sibling(out, ".") if keep and had_model else None
    model.save(out, keep_previous=kept_as)
    _add_to_json(out / "model.json", "load_notes", found)
    if kept_as is not None:
        record = {"kept_as": str(kept_as), **carried}
        lines = [f"previous model kept as {kept_as}"
                 + (f" (unreadable: {unreadable}; its answers could not be carried over)"
                    if unreadable else "")]
        if record["answers_kept"]:
            lines.append("answers carried over: " + "; ".join(record["answers_kept"]))
        if record["answers_dropped"]:
            lines.append("answers dropped (their question no longer exists): "
                         + "; ".join(record["answers_dropped"]))
        for line in lines:
            note(out, line)
        _add_to_json(out / "model.json", "previous_model", record)
    return model


def _free_sibling(path: Path, sep: str) -> Path:
    """The first of ``path<sep>1``, ``path<sep>2``, ... that does not exist."""
    k = 1
    while os.path.lexists(path.with_name(f"{path.name}{sep}{k}")):
        k += 1
    return path.with_name(f"{path.name}{sep}{k}")


def _carried(old: AnswerBook | None, new: AnswerBook) -> dict[str, list[str]]:
    """Which answers of ``old`` are in ``new`` (as which question) and which were dropped."""
    def key(r: Any) -> frozenset[frozenset[str]]:
        return frozenset({frozenset(r.branch_a), frozenset(r.branch_b)})

    now = {key(r): r for r in new.records}
    kept, dropped = [], []
    for r in old.records if old is not None else ():
        if key(r) in now:
            kept.append(f"{r.question or '?'} ({r.answer.value}) as {now[key(r)].question}")
        else:
            dropped.append(f"{r.question or '?'} ({r.answer.value}: {' '.join(r.branch_a)} | "
                           f"{' '.join(r.branch_b)})")
    return {"answers_kept": kept, "answers_dropped": dropped}


def plan_summary(
    model: TaskModel, result: Plan, task_frame: np.ndarray | None = None
) -> dict[str, Any]:
    """SPEC 7 metrics of a plan against the demos it followed, its safety in the
    occupancy grid and whether it reached the goal (in the task frame for a task-frame
    model): what `plan_refusal` judges."""
    robot = model.planning_robot(task_frame, result.configurations[0])
    tool = result.tool_positions
    followed = (
        sorted({int(d) for d in result.followed_demos()})
        if hasattr(result, "followed_demos")
        else []
    ) or list(range(len(model.trajectories)))
    poses_ok, segments_ok = model.grid.path_safe(robot, result.configurations)
    return {
        **metrics.path_metrics(tool),
        "unsafe_poses": int(np.count_nonzero(~poses_ok)),
        "unsafe_segments": int(np.count_nonzero(~segments_ok)),
        "fidelity": float(metrics.fidelity(
            tool, [np.asarray(model.trajectories[i].tool_positions) for i in followed])),
        "points": len(tool),
        "duration": float(result.time_from_start[-1]) if len(tool) else 0.0,
        "reached_goal": bool(result.reached_goal),
        "stop_reason": result.stop_reason,
        "followed_demos": [model.demo_names[i] for i in followed],
        "aligned_start": int(result.aligned_start),
    }


def plan_metrics(
    model: TaskModel, result: Plan, task_frame: np.ndarray | None = None
) -> dict[str, Any]:
    """`plan_summary`, with the metrics of every demo and their mean beside it."""
    demos = {name: metrics.path_metrics(np.asarray(t.tool_positions))
             for name, t in zip(model.demo_names, model.trajectories, strict=True)}
    return {
        "plan": plan_summary(model, result, task_frame),
        "demos": demos,
        "demo_mean": {
            "length": float(np.mean([d["length"] for d in demos.values()])),
            "curvature_mean": float(np.mean([d["curvature"]["mean"] for d in demos.values()])),
        },
    }


GOAL_TOLERANCE = 0.01
"""Largest distance (m) from the plan's last tool point to a demonstrated end point
for the plan to count as reaching the goal (the demos' ends spread about 1 mm)."""


def executed_plan_metrics(model: TaskModel, configurations: np.ndarray,
                          time_from_start: np.ndarray, planner_reply: str = "") -> dict[str, Any]:
    """Checks of an executed joint plan against the learned ``model`` (a TaskModel).

    Poses and the straight joint-space segments between them are tested in the model's
    occupancy grid; the goal is reached when the planner said so and the last tool point
    is within `GOAL_TOLERANCE` of a demonstrated end. At each question the plan follows
    the branch whose demos it stays closest to (`pbd_core.metrics.fidelity`: the largest
    distance from a plan point to the nearest point of that branch's demos); it should
    be the branch the model chose (the answer, or the seeded draw for ``none``).
    """
    from pbd_core.questions import branch_demos

    Q = np.asarray(configurations, dtype=float)
    robot = model.planning_robot(None, Q[0])
    tool = np.asarray(robot.tool_positions(Q), dtype=float)
    names = model.demo_names
    demo_paths = [np.asarray(t.tool_positions, dtype=float) for t in model.trajectories]
    ends = np.array([p[-1] for p in demo_paths])
    goal_distance = float(np.min(np.linalg.norm(ends - tool[-1], axis=1)))
    planner_goal = "reached the goal" in planner_reply
    poses_ok, segments_ok = model.grid.path_safe(robot, Q)
    chosen = model.choices()
    branches = []
    for q in model.questions:
        expected = chosen[q.id]
        other = "b" if expected == "a" else "a"
        dist = {c: float(metrics.fidelity(tool, [demo_paths[i] for i in branch_demos(q, c)]))
                for c in ("a", "b")}
        followed = expected if dist[expected] < dist[other] else other
        branches.append({
            "question": q.id,
            "answer": model.answers.answer_of(q, names),
            "chosen_branch": expected,
            "followed_branch": followed,
            "followed_demos": [names[i] for i in branch_demos(q, followed)],
            "fidelity_a": dist["a"],
            "fidelity_b": dist["b"],
            "follows_chosen": followed == expected,
        })
    path = metrics.path_metrics(tool)
    return {
        "poses": len(Q),
        "duration": float(time_from_start[-1]) if len(time_from_start) else 0.0,
        "length": path["length"],
        "curvature_mean": path["curvature"]["mean"],
        "unsafe_poses": int(np.count_nonzero(~poses_ok)),
        "unsafe_segments": int(np.count_nonzero(~segments_ok)),
        "planner_reached_goal": planner_goal,
        "goal_distance": goal_distance,
        "reached_goal": planner_goal and goal_distance <= GOAL_TOLERANCE,
        "branches": branches,
        "follows_answered_branch": all(b["follows_chosen"] for b in branches),
    }


def plan(
    model_path: Path,
    out: Path,
    *,
    start: Sequence[float] | None = None,
    start_from_demo: str | None = None,
    branches: Mapping[str, str] | None = None,
    seed: int = 0,
    task_frame: np.ndarray | None = None,
) -> dict[str, Any]:
    """Plan with the model in ``model_path`` and write the plan bag ``out``.

    The start: ``start`` (a configuration; any whose tool point is in the start region,
    `TaskModel.plan`), else the start of demonstration ``start_from_demo`` (default the
    first; with ``task_frame``, that start relative to the rig put where the rig is now,
    `TaskModel.start_of`), else with ``task_frame`` the demonstrated start there.

    A plan that stops short of the goal or has a pose or segment outside the demonstrated
    free space is refused (`PlanningError` saying why and where): no plan bag is written,
    so nothing that looks like a plan can be played to the arm."""
    from pbd_msgs_py.write import write_plan

    model = TaskModel.load(model_path)
    with naming(model_path):
        if start is not None:
            q0 = np.asarray(start, dtype=float)
        elif task_frame is not None and start_from_demo is None:
            q0 = None
        else:
            name = start_from_demo or model.demo_names[0]
            q0 = model.start_of(name, task_frame, seed=seed)
        try:
            result = model.plan(q0, branches=branches, seed=seed, task_frame=task_frame)
        except StartRegionError as exc:
            if start is None:  # a demo's start was asked for: no other start to suggest
                raise
            raise PlanningError(f"{exc}, or start from a demo with --start-from-demo NAME"
                                ) from None
        summary = plan_metrics(model, result, task_frame)
        refusal = plan_refusal(summary["plan"], result)
        if refusal:
            raise PlanningError(f"{refusal}; no plan bag written")
    poses = model.robot.tool_poses(result.configurations)
    write_plan(
        out,
        frame_id=model.robot.base_link,
        joint_names=model.robot.joint_names,
        configurations=result.configurations,
        time_from_start=result.time_from_start,
        tool_poses=poses,
    )
    summary["plan_bag"] = str(out)
    return summary


def plan_refusal(metrics_: Mapping[str, Any], result: Plan) -> str:
    """Why a plan must not be used (empty when it may): it stops short of the goal, or
    poses or segments of it leave the demonstrated free space."""
    problems = []
    if not metrics_["reached_goal"]:
        why = StopReason(result.stop_reason).words
        problems.append(f"the plan stops short of the goal after {metrics_['points']} pose(s) "
                        f"and {metrics_['length']:.3f} m ({why})")
    if metrics_["unsafe_poses"] or metrics_.get("unsafe_segments"):
        problems.append(f"{metrics_['unsafe_poses']} pose(s) and "
                        f"{metrics_.get('unsafe_segments', 0)} segment(s) of the plan leave the "
                        "demonstrated free space")
    return "; ".join(problems)


def questions(model_path: Path) -> list[dict[str, Any]]:
    model = TaskModel.load(model_path)
    with naming(model_path):
        return [
            {**q.to_dict(model.demo_names),
             "answer": model.answers.answer_of(q, model.demo_names)}
            for q in model.questions
        ]


def answer(
    model_path: Path, qid: str, choice: str, *, seed: int = 0,
    task_frame: np.ndarray | None = None, replace: bool = False,
) -> dict[str, Any]:
    """Record an answer into the model on disk (`TaskModel.answer`; ``task_frame``: where
    the rig is now, for the averaged plan of ``same``) and save the answers. A question
    already answered keeps its answer unless ``replace`` (``pbd answer ... --replace``)."""
    model = TaskModel.load(model_path)
    with naming(model_path):
        q = model.question(qid)
        if not replace and model.answers.is_answered(q, model.demo_names):
            prev = model.answers.answer_of(q, model.demo_names)
            raise QuestionError(
                f"{model_path}: question {qid} is already answered ({prev!r}); to change it: "
                f"pbd answer {model_path} {qid} {choice} --replace")
        result = model.answer(qid, choice, seed=seed, task_frame=task_frame, replace=replace)
    model.save_answers(model_path)
    return result


def report(inputs: Sequence[str], out: Path, *, reorder: bool = False,
           robot: RobotChoice = "wam") -> dict[str, Any]:
    """``pbd report``: demo bags -> paths picture + JSON (with ``load_notes``: bag path ->
    what loading repaired), the tool paths by the forward kinematics of ``robot``; a model
    (its own robot) adds graph and plans."""
    from pbd_core import report as rep

    if len(inputs) == 1 and os.path.lexists(Path(inputs[0]) / "model.json"):
        model_path = Path(inputs[0])
        model = TaskModel.load(model_path)
        with naming(model_path):
            return model_report(model, out)
    from pbd_msgs_py.read import expand_bags

    notes: dict[str, list[str]] = {}
    demos = load_demos(expand_bags(inputs), reorder=reorder, notes=notes, robot=robot)
    arm = robot_model(choose_robot(robot, demos))
    paths = {d.name: arm.tool_positions(d.for_robot(arm).positions) for d in demos}
    gt = _ground_truth(inputs)
    out = report_dir(out)
    summary = rep.demo_report(paths, out, obstacles=(gt or {}).get("obstacles"),
                              regions=rep.ground_truth_regions(gt))
    summary["load_notes"] = notes
    _add_to_json(out / "demos.json", "load_notes", notes)
    _write_manifest(out)
    summary["report_dir"] = str(out)
    return summary


def _ground_truth(inputs: Sequence[str]) -> dict[str, Any] | None:
    """The scenario's ``ground_truth.json`` next to (or above) the first input that has
    one; None when there is none, or (with a note) when it cannot be read."""
    from pbd_core.files import read_json

    for arg in inputs:
        for candidate in (Path(arg) / "ground_truth.json", Path(arg).parent / "ground_truth.json"):
            if os.path.lexists(candidate):
                try:
                    gt = read_json(candidate)
                except FileError as exc:
                    note(candidate, f"{exc.problem}; the report has no scenario obstacles")
                    return None
                return gt if isinstance(gt, dict) else None
    return None


REPORT_MANIFEST = ".pbd_report.json"
"""Written into a report directory: the files `pbd report` wrote there and their SHA-256."""


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def report_dir(out: Path) -> Path:
    """Where a report goes: ``out`` when it is new, empty, or holds only files an earlier
    ``pbd report`` wrote there and nobody changed since (its `REPORT_MANIFEST`); else the
    first free ``out-2``, ``out-3``, ... (said on stderr): files it did not write are never
    replaced."""
    def ours(d: Path) -> bool:
        if not d.is_dir() or d.is_symlink():
            return not os.path.lexists(d)
        entries = [e for e in d.iterdir() if e.name != REPORT_MANIFEST]
        if not entries:
            return True
        from pbd_core.files import read_json

        try:
            written = read_json(d / REPORT_MANIFEST).get("files", {})
        except (PbdError, AttributeError):  # no manifest, or not one pbd report wrote
            return False
        return isinstance(written, dict) and all(
            e.is_file() and not e.is_symlink() and written.get(e.name) == _sha256(e)
            for e in entries)

    out = Path(os.path.abspath(out))
    if not out.name:
        raise PbdError(f"{out}: not a directory a report can be written to")
    target, k = out, 2
    while not ours(target):
        target, k = out.with_name(f"{out.name}-{k}"), k + 1
    if target != out:
        note(out, f"holds files pbd report did not write; the report goes to {target} instead")
    target.mkdir(parents=True, exist_ok=True)
    return target


def _write_manifest(out: Path) -> None:
    files = {e.name: _sha256(e) for e in sorted(out.iterdir())
             if e.is_file() and e.name != REPORT_MANIFEST}
    (out / REPORT_MANIFEST).write_text(json.dumps({"files": files}, indent=1) + "\n")


def model_report(model: TaskModel, out: Path) -> dict[str, Any]:
    from pbd_core import report as rep

    out = report_dir(out)
    robot = model.robot
    demo_paths = {t.name: robot.tool_positions(t.configurations) for t in model.trajectories}
    summary = rep.demo_report(demo_paths, out)
    stacked = np.concatenate(list(demo_paths.values()))
    links = stacked[model.graph.inter_links]
    highlight = [stacked[b.neighborhood.points] for b in model.bifurcations]
    rep.graph_figure(
        list(demo_paths.values()), links, out / "neighbor_graph.png", highlight=highlight or None
    )
    plans: dict[str, np.ndarray] = {}
    curves: dict[str, np.ndarray] = {
        f"demo {n}": metrics.curvature(p) for n, p in demo_paths.items()
    }
    plan_stats: dict[str, Any] = {}
    for name in model.demo_names:
        try:
            result = model.plan(model.start_of(name))
        except PbdError as exc:
            plan_stats[name] = {"error": str(exc)}
            continue
        plans[f"plan from {name}"] = result.tool_positions
        curves[f"plan from {name}"] = metrics.curvature(result.tool_positions)
        plan_stats[name] = plan_metrics(model, result)["plan"]
    for q in model.questions:
        for choice in ("a", "b"):
            try:
                result = model.plan(model.start_of(model.demo_names[0]), branches={q.id: choice})
            except PbdError:
                continue
            plans[f"{q.id}={choice}"] = result.tool_positions
    rep.curvature_histogram_figure(curves, out / "curvature_histogram.png")
    rep.plans_figure(demo_paths, plans, out / "plans.png")
    summary["model"] = model.summary()
    summary["plans"] = plan_stats
    (out / "report.json").write_text(json.dumps(summary, indent=2, default=float))
    _write_manifest(out)
    summary["report_dir"] = str(out)
    return summary


def symmetry_text(sym: Mapping[str, Any], set_with: str = "--tool-symmetry") -> str:
    """The model's tool symmetry (``summary["tool_symmetry"]``) in words: the setting and,
    when inferred, why and how to set it (``set_with``)."""
    from pbd_core.tool_symmetry import SymmetryEvidence

    if not sym["inferred"]:
        return f"tool symmetry: {sym['setting']} (as given)"
    nan = float("nan")
    evidence = SymmetryEvidence(sym["setting"], int(sym["links"]),
                                nan if sym["axis_deg"] is None else float(sym["axis_deg"]),
                                nan if sym["roll_deg"] is None else float(sym["roll_deg"]))
    free = ("the roll about the tool axis is free" if sym["setting"] == "axial"
            else "the whole tool orientation is held")
    return (f"tool symmetry: {sym['setting']} (inferred: {evidence.text()}; {free}; "
            f"set it with {set_with})")


def alignment_text(poses: int) -> str:
    """The start alignment of a plan (``Plan.aligned_start`` poses) in words."""
    return (f"the first {poses} poses turn the arm in place at the start (tool point held "
            "still) onto the demonstrated start orientation and posture")
