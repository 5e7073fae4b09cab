"""Bifurcation questions on the committed scenario bags (thesis ch. 7, SPEC 4 "Questions").

Each scenario is learned once per planning space with the default ``Learner``;
the questions found are compared with the ground-truth strategy labels in
``bags/<name>/ground_truth.json``, and branch plans are checked against the
demonstrations of the chosen branch and the occupancy grid.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pbd_core.model import Learner, TaskModel
from pbd_core.questions import Question
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from tests.generated import novice_set

BAGS = Path(__file__).resolve().parents[1] / "bags"
SPACES = ["joint", "workspace"]
ONE_SPLIT = ["perturbation", "loop", "artist", "gap"]
NO_SPLIT = ["maze", "bumper"]
PLAN_WINDOW = 0.10  # m past the split (SPEC 4 question window)

Learned = tuple[TaskModel, dict[str, str], list]


@pytest.fixture(scope="module")
def learned() -> Callable[[str, str], Learned]:
    """``learned(name, space)``: (model, label per demo name, ground-truth splits),
    fitted at most once per scenario and space in this module."""
    models: dict[tuple[str, str], Learned] = {}

    def get(name: str, space: str, teacher: str = "expert") -> Learned:
        if (name, space, teacher) not in models:
            root = BAGS / name if teacher == "expert" else BAGS / teacher / name
            gt = json.loads((root / "ground_truth.json").read_text())
            demos = [read_demonstration(p) for p in iter_demo_dirs(root)]
            models[name, space, teacher] = (Learner(space=space).fit(demos), gt["labels"],
                                            gt["splits"])
        return models[name, space, teacher]

    return get


def branch_labels(q: Question, model: TaskModel, labels: dict[str, str]) -> frozenset:
    a = frozenset(labels[n] for n in q.names_a(model.demo_names))
    b = frozenset(labels[n] for n in q.names_b(model.demo_names))
    return frozenset({a, b})


def truth(split: list) -> frozenset:
    return frozenset({frozenset(split[0]), frozenset(split[1])})


def assert_pure(q: Question, model: TaskModel, labels: dict[str, str]) -> None:
    """Every demo of a strategy named in the question is on one side, with its peers."""
    a = [labels[n] for n in q.names_a(model.demo_names)]
    b = [labels[n] for n in q.names_b(model.demo_names)]
    assert not set(a) & set(b), f"{q.id} mixes strategies: {a} | {b}"
    for lab in set(a) | set(b):
        members = {n for n, v in labels.items() if v == lab}
        assert members <= set(q.names_a(model.demo_names)) | set(q.names_b(model.demo_names))


# --------------------------------------------------------------------------- detection
@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("name", ONE_SPLIT)
@pytest.mark.slow
def test_one_question_with_the_strategy_split(learned, name: str, space: str) -> None:
    model, labels, splits = learned(name, space)
    assert len(model.questions) == 1, [q.to_dict(model.demo_names) for q in model.questions]
    q = model.questions[0]
    assert branch_labels(q, model, labels) == truth(splits[0])
    assert_pure(q, model, labels)
    # the whole task is involved and the split is inside the task, not at its ends
    assert q.share == 1.0
    assert 0.05 < q.earliness < 0.8


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.slow
def test_splits_one_question_per_true_split_first_split_first(learned, space: str) -> None:
    model, labels, splits = learned("splits", space)
    found = [branch_labels(q, model, labels) for q in model.questions]
    assert sorted(map(sorted, map(lambda s: map(sorted, s), found))) == sorted(
        map(sorted, map(lambda s: map(sorted, s), map(truth, splits)))
    )
    assert len(found) == len(splits) == 3
    assert found[0] == truth(splits[0])  # A|B before A1|A2 and B1|B2
    assert model.questions[0].share == 1.0
    for q in model.questions:
        assert_pure(q, model, labels)
    # the nested splits come later along the task than the first one
    assert all(q.earliness > model.questions[0].earliness for q in model.questions[1:])


@pytest.mark.parametrize("name", [*ONE_SPLIT, "splits", "teacher9", *NO_SPLIT])
@pytest.mark.slow
def test_novice_questions_are_the_ground_truth_splits(learned, name: str) -> None:
    """On the novice's demonstrations (drift, detours, backtracks, restarts, overshoot
    past the goal) the questions are still exactly the strategies' splits, each on the
    demos of its strategies."""
    model, labels, splits = learned(name, "joint", "novice")
    found = [branch_labels(q, model, labels) for q in model.questions]
    # as multisets: equal frozensets may print in different orders (string hashing)
    assert Counter(found) == Counter(truth(s) for s in splits)
    for q in model.questions:
        assert_pure(q, model, labels)


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.parametrize("name", NO_SPLIT)
@pytest.mark.slow
def test_single_strategy_raises_no_question(learned, name: str, space: str) -> None:
    model, _, _ = learned(name, space)
    assert model.questions == [], [q.to_dict(model.demo_names) for q in model.questions]


@pytest.mark.parametrize("space", SPACES)
@pytest.mark.slow
def test_teacher9_finds_all_strategies_including_the_singleton(learned, space: str) -> None:
    """Thesis fig. 7.7: 9 demos in 4 strategies; the thesis missed the lone B1 demo."""
    model, labels, splits = learned("teacher9", space)
    found = [branch_labels(q, model, labels) for q in model.questions]
    assert set(found) == {truth(s) for s in splits}
    assert found[0] == truth(splits[0])
    for q in model.questions:
        assert_pure(q, model, labels)
    lone = [q for q in model.questions if q.bifurcation.kind == "singleton"]
    assert len(lone) == 1
    assert [labels[n] for n in lone[0].names_b(model.demo_names)] == ["B1"]


# --------------------------------------------------------------------------- planning
def _parents(model: TaskModel, q: Question) -> dict[str, str]:
    """Choices at the questions whose branch holds all of ``q``'s demos (so a plan reaches q)."""
    demos = set(q.demos_a + q.demos_b)
    out = {}
    for p in model.questions:
        if p.id != q.id and demos <= set(p.demos_a):
            out[p.id] = "a"
        elif p.id != q.id and demos <= set(p.demos_b):
            out[p.id] = "b"
    return out


def _distances_past_split(model: TaskModel, q: Question, tool: np.ndarray) -> tuple[float, float]:
    """Mean distance (m) of the plan's first ``PLAN_WINDOW`` past the split to the demos
    of branch a and of branch b after their split points."""
    k = int(np.argmin(np.linalg.norm(tool - model.split_point(q.id), axis=1)))
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(tool, axis=0), axis=1))]
    seg = tool[(arc >= arc[k]) & (arc <= arc[k] + PLAN_WINDOW)]

    def after(demos: tuple[int, ...]) -> np.ndarray:
        return np.concatenate(
            [model.trajectories[d].tool_positions[q.split[d][0] :] for d in demos]
        )

    da = float(cKDTree(after(q.demos_a)).query(seg)[0].mean())
    db = float(cKDTree(after(q.demos_b)).query(seg)[0].mean())
    return da, db


def _plan_cases() -> list:
    cases = []
    for name, qi in [(n, 0) for n in ONE_SPLIT] + [("splits", i) for i in range(3)]:
        for answer in ("a", "b"):
            for start in ("a", "b"):
                cases.append(pytest.param(name, qi, answer, start,
                                          id=f"{name}-q{qi + 1}={answer}-from-{start}"))
    return cases


@pytest.mark.parametrize(("name", "qi", "answer", "start"), _plan_cases())
@pytest.mark.slow
def test_answered_plan_stays_in_the_chosen_branch(learned, name: str, qi: int, answer: str,
                                                  start: str) -> None:
    """Answer a/b, plan from a demo start of either branch: the plan goes through the
    split in the chosen branch (closer to its demos than to the other's), safely."""
    model, _, _ = learned(name, "joint")
    q = model.questions[qi]
    branches = {**_parents(model, q), q.id: answer}
    start_demo = (q.demos_a if start == "a" else q.demos_b)[0]
    plan = model.plan(model.start_of(model.demo_names[start_demo]), branches=branches)
    where = f"{name} {q.id}={answer} from {model.demo_names[start_demo]}"
    unsafe = int((~model.grid.poses_safe(model.robot, plan.configurations)).sum())
    assert unsafe == 0, f"{where}: {unsafe} unsafe poses"
    assert plan.reached_goal, f"{where}: {plan.stop_reason}"
    da, db = _distances_past_split(model, q, plan.tool_positions)
    chosen, other = (da, db) if answer == "a" else (db, da)
    assert chosen < other, f"{where}: {chosen:.4f} m to its branch, {other:.4f} m to the other"


@pytest.mark.parametrize("name", ["artist", "maze"])
@pytest.mark.slow
def test_unanswered_plans_are_seeded_and_safe(learned, name: str) -> None:
    model, _, _ = learned(name, "joint")
    start = model.start_of(model.demo_names[0])
    p1 = model.plan(start, seed=5)
    p2 = model.plan(start, seed=5)
    assert p1.reached_goal, p1.stop_reason
    assert np.array_equal(p1.configurations, p2.configurations)
    assert int((~model.grid.poses_safe(model.robot, p1.configurations)).sum()) == 0
    if model.questions:
        # without an answer the plan follows one whole branch, never the gap between them
        q = model.questions[0]
        da, db = _distances_past_split(model, q, p1.tool_positions)
        assert min(da, db) < 0.25 * max(da, db)


@pytest.mark.slow
def test_a_demo_that_strays_where_the_strategies_part_is_asked_about_with_its_own() -> None:
    """A novice teacher9 set of seed 11: demo_002 (A1) makes a detour right where A1 and
    A2 part, so it is linked to its peers over too few points before the split for the
    cut to hold it; it goes on linked to A1's demo_000 only. The A1|A2 question now puts
    it with A1 (it was in neither branch, and a plan from it took the default one), and
    the questions are the ground truth's three splits."""
    scenario, model = novice_set("teacher9", 11)
    labels = dict(zip(scenario.names, scenario.labels, strict=True))
    splits = scenario.to_json()["splits"]
    found = [branch_labels(q, model, labels) for q in model.questions]
    assert Counter(found) == Counter(truth(s) for s in splits)
    for q in model.questions:
        assert_pure(q, model, labels)
