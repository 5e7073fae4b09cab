"""Task-frame teaching online: sim_wam moves the maze rig between demonstrations
and publishes /pbd/task_frame, the recorder stores it with each demo, the learner learns
in the task frame, and the planner plans for an unseen rig placement (separate processes
over DDS)."""

from __future__ import annotations

import math
import os
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy")

from live_suite import driving, move_arm
from trajectory_msgs.msg import JointTrajectory

from pbd_core.model import JOINT_JUMP_FACTOR, TaskModel
from pbd_core.scenarios import (
    HELD_OUT_PLACEMENT,
    RIG_PLACEMENTS,
    library,
    maze_centreline,
    rig_frame,
    user_start,
)
from pbd_core.scenarios import geometry as geo
from pbd_core.task_frame import (
    FramedRobot,
    invert,
    parse_pose,
    rotation_angle,
    transform_points,
)
from pbd_core.tool_symmetry import orientation_error
from pbd_msgs_py import convert
from pbd_msgs_py.read import iter_demo_dirs, read_demonstration
from pbd_nodes.clients import SpinningNode
from pbd_nodes.launcher import Launched, Launcher, domain_id_for

pytestmark = pytest.mark.ros

DEMOS = 3
CORRIDOR_CLEARANCE = library.MAZE_HALF_WIDTH - library.WAND_RADIUS
"""Largest distance (m) of the wand's axis from the corridor centreline before the wand
touches a wall (the bound of tests/test_task_frame.py; 0.7 mm seen with the three
demonstrations recorded here live)."""


ORIENTATION_TOLERANCE_DEG = 5.0


def _orientation_error_deg(model: TaskModel, framed: FramedRobot, Q: np.ndarray) -> np.ndarray:
    """Per pose, the angle (deg) of the tool rotation (task frame) from the mean rotation
    of each demonstration's nearest point (one point per demo), as the model's tool
    symmetry counts it (the tool axis for ``axial``)."""
    from scipy.spatial import cKDTree

    from pbd_core.planner import _project_rotation

    X = framed.tool_positions(Q)
    rots = model.context.rotations_for(framed)
    nearest = []
    for d, t in enumerate(model.trajectories):
        first = int(model.context.offsets[d])
        nearest.append(first + cKDTree(t.points).query(X)[1])
    idx = np.stack(nearest, axis=1)
    mean = np.stack([_project_rotation(rots[i].sum(axis=0)) for i in idx])
    return np.degrees(orientation_error(framed.tool_rotations(Q), mean, model.tool_symmetry))



class RigSuite:
    def __init__(self, launcher: Launcher, client: SpinningNode, bag_dir: Path,
                 sim: Launched, planner: Launched) -> None:
        self.launcher, self.client, self.bag_dir = launcher, client, bag_dir
        self.sim, self.planner = sim, planner
        self.plans = client.inbox(JointTrajectory, "/plan/joint_trajectory")

    def call(self, service: str, timeout: float = 120.0) -> tuple[bool, str]:
        return self.client.call(service, timeout)

    def set_param(self, node: str, name: str, value: str) -> None:
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        cli = self.client.node.create_client(SetParameters, f"/{node}/set_parameters")
        assert cli.wait_for_service(timeout_sec=30.0)
        req = SetParameters.Request(parameters=[Parameter(name, value=value)
                                                .to_parameter_msg()])
        done = threading.Event()
        fut = cli.call_async(req)
        fut.add_done_callback(lambda _f: done.set())
        assert done.wait(10.0)
        assert fut.result().results[0].successful, fut.result().results[0].reason

    def set_rig(self, value: str) -> None:
        self.set_param("sim_wam", "rig", value)
        time.sleep(3.5)  # the planner's 3 s window then holds only the new placement

    def alive(self) -> None:
        assert self.launcher.check() == [], f"nodes died; logs in {self.launcher.log_dir}"


@pytest.fixture(scope="module")
def suite(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RigSuite]:
    tmp = tmp_path_factory.mktemp("rig")
    bag_dir = tmp / "live"
    domain = domain_id_for(os.getpid() + 37)
    launcher = Launcher(tmp / "logs", domain_id=domain)
    sim = launcher.start("sim_wam", {"scenario": "maze", "placements": 3, "max_demos": DEMOS,
                                     "speed": 10.0})
    launcher.start("recorder", {"bag_dir": str(bag_dir)})
    launcher.start("learner", {"bag_dir": str(bag_dir), "space": "task"})
    planner = launcher.start("planner", {"bag_dir": str(bag_dir), "start": "demonstrated"})
    with driving(launcher, "task_frame_driver", ("/sim_wam/prepare", "/recorder/start",
                                                 "/learner/learn", "/planner/plan")) as client:
        yield RigSuite(launcher, client, bag_dir, sim, planner)


def test_demos_at_three_placements_are_recorded_with_their_task_frame(suite: RigSuite) -> None:
    for _ in range(DEMOS):
        ok, msg = suite.call("/sim_wam/prepare", 180.0)
        assert ok, msg
        ok, msg = suite.call("/recorder/start")
        assert ok, msg
        ok, msg = suite.call("/sim_wam/demonstrate")
        assert ok, msg
        ok, msg = suite.call("/recorder/stop")
        assert ok and "task-frame pose(s) on /pbd/task_frame" in msg, msg
    bags = iter_demo_dirs(suite.bag_dir)
    assert [p.name for p in bags] == [f"demo_{i:03d}" for i in range(DEMOS)]
    for i, path in enumerate(bags):
        demo = read_demonstration(path)
        true = rig_frame(RIG_PLACEMENTS[i])
        assert demo.task_frame is not None, path
        assert np.linalg.norm(demo.task_frame[:3, 3] - true[:3, 3]) < 1e-3
        assert math.degrees(float(rotation_angle(demo.task_frame[:3, :3], true[:3, :3]))) < 0.5
        assert any("task frame: robust mean" in n for n in demo.notes)
    suite.alive()


def _used_frame(message: str) -> np.ndarray:
    m = re.search(r"task frame ([-0-9.,]+) \(x,y,z,qx,qy,qz,qw", message)
    assert m, message
    return parse_pose(m.group(1))


def test_plan_for_an_unseen_placement_stays_in_the_corridors(suite: RigSuite) -> None:
    from tf2_msgs.msg import TFMessage
    from visualization_msgs.msg import MarkerArray

    graph = suite.client.inbox(MarkerArray, "/pbd/neighbor_graph")
    tf_static = suite.client.inbox(TFMessage, "/tf_static")
    # the wand's roll about its axis was not turned with the rig: the learner infers it
    ok, msg = suite.call("/learner/learn", 180.0)
    assert ok and "tool symmetry: axial (inferred" in msg, msg
    model = TaskModel.load(suite.bag_dir / "model")
    assert model.in_task_frame and model.tool_symmetry == "axial"
    markers = graph.wait(timeout=10.0)
    assert markers is not None
    demos = [m for m in markers.markers if m.ns == "demos"]
    assert demos and {m.header.frame_id for m in demos} == {"pbd_task"}
    placement = ",".join(f"{v:g}" for v in HELD_OUT_PLACEMENT)
    suite.set_rig(placement)
    start = len(suite.plans)
    ok, msg = suite.call("/planner/plan", 180.0)
    assert ok and "reached the goal" in msg, msg
    T_used = _used_frame(msg)
    T_true = rig_frame(HELD_OUT_PLACEMENT)
    assert np.linalg.norm(T_used[:3, 3] - T_true[:3, 3]) < 1e-3
    # the task frame the plan used is a TF frame (latched), where RViz draws the graph
    tf = tf_static.wait(lambda m: any(t.child_frame_id == "pbd_task" for t in m.transforms),
                        timeout=10.0)
    assert tf is not None
    t = next(t for t in tf.transforms if t.child_frame_id == "pbd_task")
    assert t.header.frame_id == "wam_base"
    p = t.transform.translation
    np.testing.assert_allclose([p.x, p.y, p.z], T_used[:3, 3], atol=1e-5)
    traj = suite.plans.wait(start=start, timeout=30.0)
    assert traj is not None
    names, Q, T = convert.joint_trajectory_arrays(traj)
    assert names == tuple(model.robot.joint_names) and len(Q) > 20
    assert T[0] > 0 and np.all(np.diff(T) >= 0)  # approached from where the arm is
    unsafe = int(np.count_nonzero(~model.grid.poses_safe(FramedRobot(model.robot, T_used), Q)))
    assert unsafe == 0
    tool_rig = transform_points(invert(T_true), model.robot.tool_positions(Q))
    centre = maze_centreline()
    lateral = geo.distance_to_polyline(tool_rig[:, :2], centre[:, :2])
    assert lateral.max() < CORRIDOR_CLEARANCE, (lateral.max(), msg)
    assert np.linalg.norm(tool_rig[-1, :2] - centre[-1, :2]) < 0.004
    # the demonstrated tool orientation (task frame) and the joint limits
    framed = FramedRobot(model.robot, T_used)
    orientation = _orientation_error_deg(model, framed, Q)
    print(f"online plan: lateral max {lateral.max() * 1e3:.2f} mm, "
          f"orientation error max {orientation.max():.2f} deg")
    assert orientation.max() < ORIENTATION_TOLERANCE_DEG, orientation.max()
    assert np.all(model.robot.within_limits(Q))
    # the rig really moved: at the demonstrated placement the same plan misses the maze
    at_first = transform_points(invert(rig_frame(RIG_PLACEMENTS[0])),
                                model.robot.tool_positions(Q))
    assert np.median(geo.distance_to_polyline(at_first[:, :2], centre[:, :2])) > 0.01
    suite.alive()


def test_plan_from_where_the_teacher_let_go_of_the_arm(suite: RigSuite) -> None:
    """``start:=current``: sim_wam moves the rig to an unseen placement and the arm is
    where the teacher let go of it, the tool at the demonstrated start relative to the
    rig with the wrist rolled 0.3 rad; the plan starts at that pose, first turns the arm
    in place (tool point still), then stays in the corridors to the goal."""
    model = TaskModel.load(suite.bag_dir / "model")
    placement = (0.02, -0.02, 8.0)
    T_true = rig_frame(placement)
    framed = FramedRobot(model.robot, T_true)
    q_user = user_start(model, T_true, np.random.default_rng(5), roll=0.3)
    suite.set_param("planner", "start", "current")
    try:
        suite.set_rig(",".join(f"{v:g}" for v in placement))
        move_arm(suite.client, model.robot.joint_names, q_user, duration=2.0)
        start = len(suite.plans)
        ok, msg = suite.call("/planner/plan", 180.0)
    finally:
        suite.set_param("planner", "start", "demonstrated")
    assert ok and "reached the goal" in msg, msg
    traj = suite.plans.wait(start=start, timeout=30.0)
    assert traj is not None
    _, Q, T = convert.joint_trajectory_arrays(traj)
    np.testing.assert_allclose(Q[0], q_user, atol=1e-3)  # from where the arm was left
    assert T[0] == 0.0
    if "turn the arm in place" in msg:
        aligned = int(re.search(r"the first (\d+) poses turn", msg).group(1))
        held = framed.tool_positions(Q[: aligned + 1])
        assert np.linalg.norm(held - held[0], axis=1).max() < 2e-4
    else:
        # the start is within a joint jump of the live demos' start posture, as the
        # learned tool symmetry counts it: no alignment is needed, and no jump is made
        assert np.abs(Q[1] - Q[0]).max() <= JOINT_JUMP_FACTOR * model.largest_step(), msg
    poses, segments = model.grid.path_safe(FramedRobot(model.robot, _used_frame(msg)), Q)
    assert poses.all() and segments.all()
    tool_rig = transform_points(invert(T_true), model.robot.tool_positions(Q))
    centre = maze_centreline()
    lateral = geo.distance_to_polyline(tool_rig[:, :2], centre[:, :2])
    assert lateral.max() < CORRIDOR_CLEARANCE, (lateral.max(), msg)
    assert np.linalg.norm(tool_rig[-1, :2] - centre[-1, :2]) < 0.004
    suite.alive()


def test_unreachable_or_missing_task_frames_are_refused(suite: RigSuite) -> None:
    suite.set_rig("0.5,0,0")
    ok, msg = suite.call("/planner/plan", 120.0)
    far = re.search(r"is ([0-9.]+) cm and [0-9.]+ deg outside the demonstrated placements",
                    msg)
    assert not ok and far and float(far.group(1)) > 30.0, msg
    suite.launcher.stop(suite.sim)
    time.sleep(2.5)  # the last pose grows older than task_frame_max_age (2 s)
    ok, msg = suite.call("/planner/plan", 60.0)
    assert not ok and "s old" in msg and "not being detected" in msg, msg
    suite.launcher.stop(suite.planner)
    suite.launcher.nodes.remove(suite.planner)
    suite.planner = suite.launcher.start(
        "planner", {"bag_dir": str(suite.bag_dir), "start": "demonstrated"}, name="planner2")
    deadline = time.monotonic() + 60.0
    while "ready:" not in suite.planner.log_path.read_text(errors="replace"):
        assert suite.planner.process.poll() is None, suite.planner.log_path.read_text()
        assert time.monotonic() < deadline
        time.sleep(0.2)
    suite.client.triggers.forget("/planner/plan")  # a new client finds the new server
    assert suite.client.triggers.wait_for("/planner/plan", 30.0), \
        "the restarted planner does not serve /planner/plan"
    ok, msg = suite.call("/planner/plan", 60.0)
    assert not ok and "no pose received yet" in msg, msg
    suite.launcher.nodes.remove(suite.sim)
    assert suite.launcher.check() == []
