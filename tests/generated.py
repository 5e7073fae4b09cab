"""Scenario sets the committed bags do not hold, made by the scripted teacher for a test."""

from __future__ import annotations

from pathlib import Path

from pbd_core.model import Learner, TaskModel
from pbd_core.scenarios import Scenario, generate
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from pbd_msgs_py.scenario_bags import write_scenario


def novice_set(name: str, seed: int) -> tuple[Scenario, TaskModel]:
    """The scripted novice's demonstrations of ``name`` with ``seed`` (their inverse
    kinematics solved in two processes) and the model learned from them."""
    scenario = generate(name, seed=seed, teacher="novice", workers=2)
    return scenario, Learner(seed=0).fit(list(scenario.demos))


def novice_bags(name: str, seed: int, directory: Path) -> tuple[Scenario, TaskModel]:
    """As `novice_set`, the model learned from the demonstrations as recorded: written
    to rosbag2 MCAP bags in ``directory`` and read back (the joint positions on the
    bags' encoder grid, as `pbd scenario` and `pbd learn` see them)."""
    scenario = generate(name, seed=seed, teacher="novice", workers=2)
    write_scenario(scenario, directory)
    demos = [read_demonstration(p) for p in iter_demo_dirs(directory)]
    return scenario, Learner(seed=0).fit(demos)
