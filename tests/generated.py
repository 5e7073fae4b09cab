"""Scenario sets the committed bags do not hold, made by the scripted teacher for a test."""

from __future__ import annotations

from pbd_core.model import Learner, TaskModel
from pbd_core.scenarios import Scenario, generate


def novice_set(name: str, seed: int) -> tuple[Scenario, TaskModel]:
    """The scripted novice's demonstrations of ``name`` with ``seed`` (their inverse
    kinematics solved in two processes) and the model learned from them."""
    scenario = generate(name, seed=seed, teacher="novice", workers=2)
    return scenario, Learner(seed=0).fit(list(scenario.demos))
