"""Models edited on disk for the tests: a learned model directory copied with some of
its arrays changed, e.g. its known-safe space cut in half."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from pbd_core.model import TaskModel


def edited_model(model: Path, dst: Path, edit: dict[str, object]) -> Path:
    """A copy of ``model`` at ``dst`` with arrays of ``arrays.npz`` replaced (a value) or
    transformed (a callable taking the stored array)."""
    shutil.copytree(model, dst)
    with np.load(dst / "arrays.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    for key, value in edit.items():
        arrays[key] = value(arrays[key]) if callable(value) else value
    np.savez_compressed(dst / "arrays.npz", **arrays)
    return dst


def half_swept(model: Path, dst: Path) -> Path:
    """A copy of ``model`` whose occupancy grid ends half way along the first demo's main
    direction: a walk from its start stops short of the goal."""
    m = TaskModel.load(model)
    tool = m.trajectories[0].tool_positions
    axis = int(np.argmax(np.abs(tool[-1] - tool[0])))
    shape = tuple(int(s) for s in m.grid.shape)
    marked = m.grid.marked.copy()
    cut = int((0.5 * (tool[0, axis] + tool[-1, axis]) - m.grid.origin[axis])
              / m.grid.resolution)
    index: list[slice] = [slice(None)] * 3
    index[axis] = slice(cut, None) if tool[-1, axis] > tool[0, axis] else slice(0, cut)
    marked[tuple(index)] = False
    return edited_model(model, dst, {
        "grid_marked_bits": np.packbits(marked.reshape(-1)),
        "grid_level": np.zeros(int(np.prod(shape)), dtype=np.uint8)})
