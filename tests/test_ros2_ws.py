"""The colcon workspace: ``colcon build`` installs every node where ``ros2 run`` looks,
each installed executable starts (the recorder up to serving over DDS and a clean SIGINT
exit), package.xml declares what the nodes import, and the launch file names only real
executables."""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
WS = ROOT / "ros2_ws"
PKG = WS / "src" / "pbd_nodes"
NODES = ("sim_wam", "recorder", "learner", "planner", "teacher_query", "bag_player")
BIN = Path(sys.executable).parent


def test_package_xml_is_format_3_ament_python() -> None:
    catkin_pkg = pytest.importorskip("catkin_pkg.package")
    pkg = catkin_pkg.parse_package(str(PKG / "package.xml"))
    assert pkg.name == "pbd_nodes"
    assert pkg.package_format == 3
    assert pkg.get_build_type() == "ament_python"
    assert (PKG / "resource" / "pbd_nodes").is_file()
    for name in ("pbd_core", "pbd_msgs_py", "pbd_nodes", "pbd_eval"):
        assert (PKG / name).resolve() == (ROOT / name).resolve()


ROSDEP_KEYS = {"numpy": "python3-numpy", "scipy": "python3-scipy",
               "matplotlib": "python3-matplotlib", "pinocchio": "pinocchio",
               "rosbags": "python3-rosbags-pip", "mcap": "mcap-ros2-support",
               "example_robot_data": "example-robot-data", "ruamel": "python3-ruamel.yaml"}
"""rosdep keys of the third-party modules the nodes import (ROS packages: their name)."""
PIP_ONLY = ("backports", "lz4", "cmeel", "movement_primitives", "gmr")
OPTIONAL = ("ament_index_python",)
"""Imported only where present (a colcon install has it; a pip one finds its files in the
checkout)."""
"""Modules without a rosdep key: named in a package.xml comment (installed with pip; the
last two are pbd evaluate's comparison methods, the optional ``bench`` extra)."""


@pytest.mark.slow
def test_package_xml_declares_what_the_nodes_import() -> None:
    catkin_pkg = pytest.importorskip("catkin_pkg.package")
    pkg = catkin_pkg.parse_package(str(PKG / "package.xml"))
    declared = {d.name for d in pkg.exec_depends}
    imported: set[str] = set()
    for name in ("pbd_core", "pbd_msgs_py", "pbd_nodes", "pbd_eval"):
        for path in (ROOT / name).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.Import):
                    imported |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    imported.add(node.module.split(".")[0])
    third_party = {m for m in imported - set(sys.stdlib_module_names)
                   if not m.startswith("pbd_")}
    text = (PKG / "package.xml").read_text()
    for module in sorted(third_party):
        if module in OPTIONAL:
            continue
        if module in PIP_ONLY:
            assert module in text, f"{module}: say in package.xml that pip installs it"
        else:
            key = ROSDEP_KEYS.get(module, module)
            assert key in declared, f"{module} is imported; package.xml lacks {key}"


def test_launch_file_names_installed_executables() -> None:
    tree = ast.parse((PKG / "launch" / "pbd.launch.py").read_text())
    executables = [
        kw.value.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "Node"
        for kw in node.keywords
        if kw.arg == "executable"
    ]
    assert set(executables) == set(NODES) - {"bag_player"}
    setup = (PKG / "setup.py").read_text()
    assert all(f'"{n}"' in setup for n in NODES)


def test_launch_parameters_are_parameters_of_their_nodes(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Every parameter the launch file passes a node is one that node declares (a typo
    would be a start-up refusal), from a declared launch argument, and the arm's
    arguments reach sim_wam and the learner. The launch file runs against stand-ins of
    the launch packages (PyPI has none)."""
    import importlib.util
    import types

    pytest.importorskip("rclpy")
    from pbd_nodes.learner import LearnerNode
    from pbd_nodes.planner import PlannerNode
    from pbd_nodes.recorder import Recorder
    from pbd_nodes.sim_wam import SimWam
    from pbd_nodes.teacher_query import TeacherQuery

    stand_ins = {
        "launch": {"LaunchDescription": list},
        "launch.actions": {"DeclareLaunchArgument": lambda name, **_kw: ("argument", name)},
        "launch.substitutions": {"LaunchConfiguration": lambda name: ("configuration", name)},
        "launch_ros": {},
        "launch_ros.actions": {"Node": lambda **kw: ("node", kw)},
    }
    for name, attrs in stand_ins.items():
        monkeypatch.setitem(sys.modules, name, types.SimpleNamespace(**attrs))
    spec = importlib.util.spec_from_file_location("pbd_launch", PKG / "launch" / "pbd.launch.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    entries = module.generate_launch_description()
    arguments = {name for kind, name in entries if kind == "argument"}
    nodes = {kw["executable"]: kw for kind, kw in entries if kind == "node"}
    classes = {"sim_wam": SimWam, "recorder": Recorder, "learner": LearnerNode,
               "planner": PlannerNode, "teacher_query": TeacherQuery}
    assert set(nodes) == set(classes)
    for executable, kw in nodes.items():
        declared = {p.name for p in classes[executable].PARAMS}
        passed = {k: v for d in kw.get("parameters", []) for k, v in d.items()}
        assert set(passed) <= declared, (executable, set(passed) - declared)
        for value in passed.values():
            assert value[0] == "configuration" and value[1] in arguments, (executable, value)
    for executable in ("sim_wam", "learner"):
        passed = {k for d in nodes[executable]["parameters"] for k in d}
        assert {"robot", "base_link", "tip_link"} <= passed, executable


def readme_colcon_commands() -> str:
    """The shell block under README's "Build with colcon" heading."""
    text = (ROOT / "README.md").read_text()
    section = text.split("### Build with colcon", 1)[1]
    return section.split("```sh", 1)[1].split("```", 1)[0].strip()


@pytest.mark.ros
def test_readme_colcon_build_works_from_a_clean_clone(tmp_path: Path) -> None:
    """README's colcon commands, run in a fresh clone of the repository (its .venv being
    this one), install every node where ``ros2 run`` looks, with the venv's interpreter,
    and ``pbd evaluate`` from that install finds ``pbd_eval``."""
    assert (BIN / "colcon").exists(), "setup.sh installs colcon into .venv"
    clone = tmp_path / "pbd"
    subprocess.run(["git", "clone", "-q", "--no-hardlinks", str(ROOT), str(clone)],
                   check=True, timeout=120)
    (clone / ".venv").symlink_to(Path(sys.prefix))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    install = clone / "ros2_ws" / "install"
    lib = install / "pbd_nodes" / "lib" / "pbd_nodes"
    checks = "\n".join([f'"{lib / n}" --help > /dev/null' for n in NODES]
                       + [f'"{lib / "pbd"}" evaluate --help > /dev/null',
                          '(cd / && python -c "import pbd_nodes, pbd_eval; '
                          'print(pbd_nodes.__file__)")'])
    script = f"set -e\n{readme_colcon_commands()}\n{checks}\n"
    result = subprocess.run(["bash", "-c", script], cwd=clone, env=env, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    assert str(install) in result.stdout.strip().splitlines()[-1]
    share = install / "pbd_nodes" / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "pbd_nodes").is_file()
    for installed in ("launch/pbd.launch.py", "rviz/pbd.rviz", "foxglove/pbd_layout.json",
                      "urdf/wam.urdf"):
        assert (share / "pbd_nodes" / installed).is_file(), installed
    for python in (lib / n for n in NODES):  # the scripts run the .venv's interpreter
        assert python.read_text().splitlines()[0] == f"#!{sys.executable}", python
    _installed_recorder_serves_and_stops_cleanly(install, lib / "recorder", tmp_path)


def _installed_recorder_serves_and_stops_cleanly(install: Path, exe: Path, tmp: Path) -> None:
    """The installed ``recorder``, started from a shell that sourced the install's
    ``setup.bash`` (as ``ros2 run`` users do), comes up on its own ROS domain, answers
    ``/recorder/stop`` over DDS, and exits 0 on SIGINT."""
    pytest.importorskip("rclpy")
    from pbd_nodes.clients import SpinningNode
    from pbd_nodes.launcher import domain_id_for

    domain = 1 + (domain_id_for(os.getpid()) + 89) % 100
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1",
               PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    log_path = tmp / "recorder.log"
    bag_dir = tmp / "bags"
    script = (f'source "{install / "setup.bash"}" && exec "{exe}" --ros-args '
              f'-p bag_dir:="{bag_dir}"')
    with log_path.open("wb") as log:
        proc = subprocess.Popen(["bash", "-c", script], env=env, cwd=tmp, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while "ready: demos go to" not in log_path.read_text() and proc.poll() is None:
            assert time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        assert proc.poll() is None, log_path.read_text()
        with SpinningNode("ros2_ws_probe", domain) as client:
            ok, msg = client.call("/recorder/stop", 30.0)
        assert not ok and "not recording" in msg, msg
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0, log_path.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    site = next((install / "pbd_nodes" / "lib").glob("python*/site-packages"))
    probe = subprocess.run(
        ["bash", "-c", f'source "{install / "setup.bash"}" && exec "{sys.executable}" -c '
         '"import pbd_nodes.recorder as r; print(r.__file__)"'],
        env=env, cwd=tmp, capture_output=True, text=True, timeout=60)
    assert probe.stdout.startswith(str(site)), probe.stdout + probe.stderr
