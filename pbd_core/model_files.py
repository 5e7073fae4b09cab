"""The files of a saved model directory, read and checked before anything is built.

`TaskModel.save` writes ``model.json`` (format, version, learner configuration, demo
names), ``arrays.npz`` (per demonstration its resampled points, configurations, tool
positions and times; the occupancy grid; the neighbor graph; the task frames) and
``answers.json`` (the teacher's answers). `read_model` opens only regular files, and
checks that ``model.json`` is UTF-8 JSON of this format with a valid configuration, that
``arrays.npz`` is a zip of plain numpy arrays whose shapes fit the robot, the space and
each other and whose values are finite, and that ``answers.json`` is a pbd answer book.
Every problem is a :class:`ModelError` naming the file and what to do.
"""

from __future__ import annotations

import io
import math
import os
import zipfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pbd_core.errors import ModelError, PbdError
from pbd_core.files import read_bytes, read_json
from pbd_core.occupancy import DEFAULT_MAX_VOXELS
from pbd_core.protocols import Robot
from pbd_core.questions import AnswerBook
from pbd_core.tool_symmetry import TOOL_SYMMETRIES

FORMAT = "pbd-model"
"""``model.json``'s ``format``: what marks a directory as a pbd model."""
FORMAT_VERSION = 1
"""``model.json``'s ``version``: the layout of the files this code reads and writes."""

MAX_ARRAY_BYTES = 4 << 30
"""Largest uncompressed size of ``arrays.npz`` read (a damaged or hostile file cannot make
the load allocate more)."""
SPACES = ("joint", "workspace", "task")
CONFIG_KEYS = ("robot", "tool_offset", "space", "d_u", "resolution", "links", "seed", "buffer",
               "tool_symmetry")


@dataclass(frozen=True)
class ModelFiles:
    """What a model directory holds, checked."""

    config: dict[str, Any]
    """`LearnerConfig` fields."""
    robot: Robot
    """The `RobotModel` it was learned on."""
    names: list[str]
    arrays: dict[str, np.ndarray]
    answers: AnswerBook


def _fail(path: Path, problem: str, fix: str = "run pbd learn again") -> ModelError:
    return ModelError(f"{path}: {problem}; {fix}")


def _relearn(p: Path, m: str) -> ModelError:
    return _fail(p, m)


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def check_config(path: Path, config: Any) -> dict[str, Any]:
    """The learner configuration stored in ``model.json`` (``path``), checked."""
    if not isinstance(config, Mapping):
        raise _fail(path, "has no config object")
    unknown = sorted(set(config) - set(CONFIG_KEYS))
    missing = [k for k in ("robot", "space", "d_u", "resolution", "links", "seed")
               if k not in config]
    if unknown or missing:
        raise _fail(path, "config " + "; ".join(
            ([f"has unknown field(s) {', '.join(map(str, unknown))}"] if unknown else [])
            + ([f"lacks {', '.join(missing)}"] if missing else [])))
    c = dict(config)
    problems = []
    if not isinstance(c["robot"], str):
        problems.append(f"robot {c['robot']!r} is not a robot name")
    if c["space"] not in SPACES:
        problems.append(f"space {c['space']!r} is not one of {', '.join(SPACES)}")
    if c["links"] not in ("final", "all"):
        problems.append(f"links {c['links']!r} is not 'final' or 'all'")
    for key in ("d_u", "resolution"):
        if not (_number(c[key]) and c[key] > 0):
            problems.append(f"{key} {c[key]!r} is not a positive number")
    for key in ("tool_offset", "buffer"):
        if c.get(key) is not None and not _number(c[key]):
            problems.append(f"{key} {c[key]!r} is not a number")
    if c.get("tool_symmetry") is not None and c["tool_symmetry"] not in TOOL_SYMMETRIES:
        problems.append(f"tool_symmetry {c['tool_symmetry']!r} is not one of "
                        f"{', '.join(TOOL_SYMMETRIES)}")
    if not (isinstance(c["seed"], int) and not isinstance(c["seed"], bool)):
        problems.append(f"seed {c['seed']!r} is not an integer")
    if problems:
        raise _fail(path, "config: " + "; ".join(problems))
    return c


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """The arrays of ``arrays.npz`` (plain numeric arrays only, sizes checked against the
    zip before anything is allocated)."""
    data = read_bytes(path, _relearn, limit=MAX_ARRAY_BYTES)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            infos = zf.infolist()
            total = sum(i.file_size for i in infos)
            if total > MAX_ARRAY_BYTES:
                raise _fail(path, f"unpacks to {total} bytes, more than {MAX_ARRAY_BYTES}")
            for info in infos:
                if not info.filename.endswith(".npy"):
                    raise _fail(path, f"holds {info.filename!r}, not a numpy array")
                with zf.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                              else np.lib.format.read_array_header_2_0)
                    shape, _fortran, dtype = header(fh)
                    if dtype.hasobject or dtype.kind not in "biufU":
                        raise _fail(path, f"{info.filename} holds {dtype}, not numbers or text")
                    need = math.prod(shape) * dtype.itemsize
                    if need > info.file_size:
                        raise _fail(path, f"{info.filename} claims {need} bytes of data, the "
                                    f"zip holds {info.file_size}")
                with zf.open(info) as fh:
                    out[info.filename[:-4]] = np.lib.format.read_array(fh, allow_pickle=False)
    except ModelError:
        raise
    except Exception as exc:  # zipfile / zlib / numpy.lib.format on a damaged file
        raise _fail(path, f"is not a readable array file ({type(exc).__name__}: "
                    f"{str(exc) or 'damaged'})") from None
    return out


MAX_MAGNITUDE = 1e6
"""Largest magnitude of a stored float (rad, m, s): anything beyond is damage."""


def _array(path: Path, arrays: Mapping[str, np.ndarray], key: str, what: str) -> np.ndarray:
    if key not in arrays:
        raise _fail(path, f"lacks {key} ({what})")
    a = arrays[key]
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0].tolist()
        raise _fail(path, f"{key} ({what}) holds NaN or inf (first at index {bad})")
    if a.dtype.kind == "f" and a.size and np.abs(a).max() > MAX_MAGNITUDE:
        bad = np.argwhere(np.abs(a) > MAX_MAGNITUDE)[0].tolist()
        raise _fail(path, f"{key} ({what}) holds {a[tuple(bad)]:.4g} (index {bad}), beyond "
                    f"any plausible value")
    return a


def check_arrays(path: Path, arrays: Mapping[str, np.ndarray], config: Mapping[str, Any],
                 names: Sequence[str], joints: int) -> None:
    """Shapes and values of ``arrays.npz`` (``path``) for a model of ``names`` learned on a
    robot with ``joints`` joints in ``config['space']``."""
    dims = joints if config["space"] == "joint" else 3
    lengths = []
    for i, name in enumerate(names):
        what = f"demo {name}"
        P = _array(path, arrays, f"traj{i}_points", what)
        C = _array(path, arrays, f"traj{i}_configurations", what)
        X = _array(path, arrays, f"traj{i}_tool_positions", what)
        T = _array(path, arrays, f"traj{i}_times", what)
        m = P.shape[0] if P.ndim == 2 else -1
        expected = {"points": (m, dims), "configurations": (m, joints),
                    "tool_positions": (m, 3), "times": (m,)}
        for key, a in (("points", P), ("configurations", C), ("tool_positions", X),
                       ("times", T)):
            if a.shape != expected[key] or a.dtype.kind != "f":
                raise _fail(path, f"traj{i}_{key} ({what}) has shape {a.shape} {a.dtype}, "
                            f"expected {expected[key]} floats ({config['robot']}: {joints} "
                            f"joints, {config['space']} space)")
        if m < 2:
            raise _fail(path, f"traj{i} ({what}) has {m} point(s); a trajectory needs 2")
        if np.any(np.diff(T) < 0):
            raise _fail(path, f"traj{i}_times ({what}) go backwards")
        lengths.append(m)
    known = tuple(f"traj{i}_" for i in range(len(names)))
    extra = sorted(k for k in arrays if k.startswith("traj") and not k.startswith(known))
    if extra:
        raise _fail(path, f"holds {extra[0]} beyond the {len(names)} demos model.json names")
    for key in arrays:
        _array(path, arrays, key, "model array")  # finite, everywhere
    offsets = _array(path, arrays, "graph_offsets", "neighbor graph")
    points = _array(path, arrays, "graph_points", "neighbor graph")
    if offsets.reshape(-1).tolist() != [0, *np.cumsum(lengths).tolist()] or points.shape != (
            sum(lengths), dims):
        raise _fail(path, "neighbor graph does not match the trajectories (offsets "
                    f"{offsets.reshape(-1).tolist()[:6]}, points {points.shape})")
    if not np.array_equal(points, np.concatenate([arrays[f"traj{i}_points"]
                                                  for i in range(len(names))])):
        raise _fail(path, "neighbor graph points differ from the trajectories' points")
    shape = _array(path, arrays, "grid_shape", "occupancy grid").reshape(-1)
    if shape.size != 3 or shape.dtype.kind not in "iu" or np.any(shape <= 0) or \
            math.prod(int(s) for s in shape) > DEFAULT_MAX_VOXELS:
        raise _fail(path, f"occupancy grid shape {shape.tolist()} is not 3 positive sizes "
                    f"of at most {DEFAULT_MAX_VOXELS} voxels in all")
    for key, size in (("grid_origin", 3), ("grid_resolution", 1)):
        if _array(path, arrays, key, "occupancy grid").size != size:
            raise _fail(path, f"{key} has {arrays[key].size} values, expected {size}")
    if not 1e-5 <= float(arrays["grid_resolution"].reshape(-1)[0]) <= 1.0:
        raise _fail(path, "grid_resolution is not between 1e-5 and 1 m")
    bits = _array(path, arrays, "grid_marked_bits", "occupancy grid")
    if not bits.any():
        raise _fail(path, "occupancy grid marks no voxel: no space is known to be safe")
    if config["space"] == "task":
        frames = _array(path, arrays, "task_frames", "task frames")
        if frames.shape != (len(names), 4, 4):
            raise _fail(path, f"task_frames has shape {frames.shape}, expected "
                        f"({len(names)}, 4, 4)")


def read_model(path: Path, make_robot: Callable[[str, float | None], Robot]) -> ModelFiles:
    """Read and check the model directory ``path``; ``make_robot(name, tool_offset)``
    builds the robot the model was learned on (`RobotModel.from_name`)."""
    meta_path = path / "model.json"
    if not os.path.lexists(meta_path):
        raise ModelError(f"{path}: no model here (no model.json); learn one first: pbd learn, "
                         "or the learner node's learn service")
    meta = read_json(meta_path, _relearn)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise _fail(meta_path, "not a pbd model file")
    if meta.get("version") != FORMAT_VERSION:
        raise _fail(meta_path, f"model format version {meta.get('version')!r}, this pbd reads "
                    f"{FORMAT_VERSION}")
    config = check_config(meta_path, meta.get("config"))
    try:
        robot = make_robot(config["robot"], config.get("tool_offset"))
    except PbdError as exc:
        raise _fail(meta_path, f"config: {exc}") from None
    names = meta.get("demos")
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)
            and len(set(names)) == len(names)):
        raise _fail(meta_path, "demos is not a list of distinct demo names")
    npz = path / "arrays.npz"
    if not os.path.lexists(npz):
        raise _fail(npz, "is missing")
    arrays = read_npz(npz)
    check_arrays(npz, arrays, config, names, len(robot.joint_names))
    answers = AnswerBook()
    answers_path = path / "answers.json"
    if os.path.lexists(answers_path):
        def unreadable(p: Path, m: str) -> ModelError:
            return _fail(p, m, "fix or remove it (the model itself is intact)")

        doc = read_json(answers_path, unreadable)
        try:
            answers = AnswerBook.from_dict(doc)
        except (KeyError, TypeError, ValueError, AttributeError, PbdError) as exc:
            raise unreadable(answers_path, f"unreadable answers ({type(exc).__name__}: "
                             f"{exc})") from None
    return ModelFiles(config, robot, list(names), arrays, answers)
