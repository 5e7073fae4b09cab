"""A plan follows where the demonstrations of its strategy agree, not one demonstration's
detour (`pbd_core.detours`): on the novice artist bags, demo_000 leaves the other two
left demonstrations for a 4 cm detour and comes back; a plan from its start follows the
other two there, stays in the known-safe space and reaches the goal."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pbd_core import metrics
from pbd_core.detours import DETOUR_MIN
from pbd_core.model import Learner, TaskModel
from pbd_core.plan import Plan
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from tests.generated import novice_set

BAGS = Path(__file__).resolve().parents[1] / "bags"


@pytest.fixture(scope="module")
def artist() -> tuple[TaskModel, dict[str, str]]:
    d = BAGS / "novice" / "artist"
    labels = json.loads((d / "ground_truth.json").read_text())["labels"]
    return Learner(seed=0).fit([read_demonstration(p) for p in iter_demo_dirs(d)]), labels


def _distance_to(model: TaskModel, X: np.ndarray, demos: list[int]) -> np.ndarray:
    """Per point of ``X``, the distance (m) to the nearest tool point of ``demos``."""
    tools = np.concatenate([model.trajectories[i].tool_positions for i in demos])
    return cKDTree(tools).query(X)[0]


def _safe_plan_from(model: TaskModel, own: int) -> Plan:
    """The plan from demo ``own``'s start on its side of the first question, asserted to
    reach the goal with every pose and segment in the occupancy grid."""
    q = model.questions[0]
    branch = "a" if own in q.bifurcation.partition_a else "b"
    plan = model.plan(model.trajectories[own].configurations[0], branches={q.id: branch})
    assert plan.reached_goal
    poses, segments = model.grid.path_safe(model.robot, plan.configurations)
    assert poses.all() and segments.all()
    return plan


def test_a_plan_from_a_demo_with_a_detour_follows_the_other_demos(
        artist: tuple[TaskModel, dict[str, str]]) -> None:
    model, labels = artist
    names = model.demo_names
    left = [i for i, n in enumerate(names) if labels[n] == "left"]
    own, others = left[0], left[1:]
    assert names[own] == "demo_000" and len(others) == 2
    # the detour: demo_000 lies 3 cm and more from both other left demos for a stretch
    own_tool = model.trajectories[own].tool_positions
    assert _distance_to(model, own_tool, others).max() > 0.03
    plan = _safe_plan_from(model, own)
    X = plan.tool_positions
    assert _distance_to(model, X, others).max() < DETOUR_MIN, "the plan took the detour"
    # and it is shorter than the demonstration it started from, which took it
    assert plan.tool_path_length < 0.9 * float(np.sum(np.linalg.norm(
        np.diff(own_tool, axis=0), axis=1)))


def test_a_walk_that_follows_an_agreeing_group_is_kept() -> None:
    """Where two demonstrations do the task their own way, away from the majority (the
    teacher9 A2 pair, before a question separates them), the plan keeps to them: a walk
    that two or more demonstrations lend their neighbours to is not a detour."""
    d = BAGS / "teacher9"
    labels = json.loads((d / "ground_truth.json").read_text())["labels"]
    model = Learner(seed=0).fit([read_demonstration(p) for p in iter_demo_dirs(d)])
    names = model.demo_names
    pair = [i for i, n in enumerate(names) if labels[n] == "A2"]
    assert len(pair) == 2 and len(names) > 2 * len(pair)
    own = pair[0]
    branches = {}
    for q in model.questions:
        b = q.bifurcation
        if own in b.partition_a or own in b.partition_b:
            branches[q.id] = "a" if own in b.partition_a else "b"
    plan = model.plan(model.trajectories[own].configurations[0], branches=branches)
    assert plan.reached_goal
    X = plan.tool_positions
    assert _distance_to(model, X, pair).max() < 0.005
    # and smoother than either of them (put onto the majority's path, it would turn twice
    # more: 12.9 1/m against their 8.6 and 8.9)
    kappa = metrics.path_metrics(X)["curvature"]["mean"]
    assert all(kappa < metrics.path_metrics(model.trajectories[i].tool_positions)
               ["curvature"]["mean"] for i in pair), kappa



def test_a_detour_whose_top_no_other_demo_comes_near_is_put_back(
        artist: tuple[TaskModel, dict[str, str]], monkeypatch: pytest.MonkeyPatch) -> None:
    """Where a detour takes the walk farther from every other demonstration than
    `DETOUR_REACH` (a person's 5 cm detour), the poses at its top have no consensus to
    compare with; the walk is still put back on the other demos across them. Here the
    reach is narrowed to 2.5 cm, below demo_000's 3 cm detour: the plan from demo_000 keeps to the
    other left demos, safe, at the goal (on a novice perturbation set of another seed
    the plans followed such a detour and came out 9.5 % longer than the task)."""
    from pbd_core import detours

    model, labels = artist
    names = model.demo_names
    left = [i for i, n in enumerate(names) if labels[n] == "left"]
    own, others = left[0], left[1:]
    monkeypatch.setattr(detours, "DETOUR_REACH", 0.025)
    assert _distance_to(model, model.trajectories[own].tool_positions, others).max() > 0.025
    plan = _safe_plan_from(model, own)
    assert _distance_to(model, plan.tool_positions, others).max() < DETOUR_MIN


def test_a_demo_drifting_off_where_the_strategies_part_is_asked_about_and_put_back(
        ) -> None:
    """A novice gap set (seed 5): demo_000, a near demo,
    drifts 7-10 mm off the other near demos from where the two clusters part, so it is
    linked to no demo after the split, and then makes a 4 cm detour. The question still
    asks about it on the near side, and its plan keeps to the other near demos: no
    longer than its noise-free path plus 2 % (it was 6.5 % longer), safe, at the goal."""
    from pbd_core.scenarios import nominal_paths

    scenario, model = novice_set("gap", 5)
    names = model.demo_names
    near = sorted(i for i, n in enumerate(names) if scenario.label_of(n) == "near")
    far = sorted(i for i, n in enumerate(names) if scenario.label_of(n) == "far")
    assert names[near[0]] == "demo_000"
    (q,) = model.questions
    assert {q.bifurcation.partition_a, q.bifurcation.partition_b} == {tuple(near), tuple(far)}
    own, others = near[0], near[1:]
    assert _distance_to(model, model.trajectories[own].tool_positions, others).max() > 0.03
    plan = _safe_plan_from(model, own)
    assert _distance_to(model, plan.tool_positions, others).max() < DETOUR_MIN
    nominal = nominal_paths("gap", seed=5, teacher="novice")[own]
    assert plan.tool_path_length <= 1.02 * metrics.path_length(nominal)


def test_a_detour_is_put_back_though_the_demos_it_passes_lend_the_walk_neighbours(
        ) -> None:
    """A novice perturbation set (seed 1): demo_000, an
    upper demo, makes a 4 cm detour near the goal. Along it the graph links the walk to
    points of the other upper demos, 2-4 cm away in the tool space; those demos do not
    share the detour, so it is still put back: the plan keeps within `DETOUR_MIN` of the
    other upper demos and is no longer than its noise-free path plus 2 % (it was 5.9 %
    longer), safe, at the goal."""
    from pbd_core.scenarios import nominal_paths

    scenario, model = novice_set("perturbation", 1)
    names = model.demo_names
    upper = sorted(i for i, n in enumerate(names) if scenario.label_of(n) == "upper")
    own, others = upper[0], upper[1:]
    assert names[own] == "demo_000"
    assert _distance_to(model, model.trajectories[own].tool_positions, others).max() > 0.03
    plan = _safe_plan_from(model, own)
    assert _distance_to(model, plan.tool_positions, others).max() < DETOUR_MIN
    nominal = nominal_paths("perturbation", seed=1, teacher="novice")[own]
    assert plan.tool_path_length <= 1.02 * metrics.path_length(nominal)


def test_a_detour_is_put_back_though_every_step_has_neighbours_from_other_demos() -> None:
    """A novice loop set (seed 1): demo_003, a bypass demo, makes a 3.5 cm detour before
    the strategies part, and the graph gives every step of the walk along it neighbours
    of the loop demos, centimetres away, so the walk never follows demo_003 alone by
    its neighbours. Counting only the neighbours along the walk, the detour is found and
    put back: the plan keeps within `DETOUR_MIN` of the other bypass demos and is no
    longer than its noise-free path plus 2 % (it was 4.1 % longer), safe, at the goal."""
    from pbd_core.scenarios import nominal_paths

    scenario, model = novice_set("loop", 1)
    names = model.demo_names
    bypass = sorted(i for i, n in enumerate(names) if scenario.label_of(n) == "bypass")
    own = names.index("demo_003")
    others = [i for i in bypass if i != own]
    assert _distance_to(model, model.trajectories[own].tool_positions, others).max() > 0.03
    plan = _safe_plan_from(model, own)
    assert _distance_to(model, plan.tool_positions, others).max() < DETOUR_MIN
    nominal = nominal_paths("loop", seed=1, teacher="novice")[own]
    assert plan.tool_path_length <= 1.02 * metrics.path_length(nominal)
