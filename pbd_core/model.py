"""Learning from demonstrations and the learned task model.

``Learner`` holds the configuration (scikit-learn style); ``Learner.fit`` takes
demonstrations and returns a ``TaskModel``: the resampled trajectories, the
occupancy grid (thesis 5.3), the neighbor graph (Alg 5.1), the bifurcations
(Alg 7.2) and the teacher's answers. The model plans (Alg 6.1), saves itself
to a directory and loads back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from pbd_core.bifurcation import Bifurcation, detect_bifurcations
from pbd_core.demonstration import (
    LIMIT_TOLERANCE,
    Demonstration,
    Trajectory,
    beyond_limits,
    comparable_joint_d_u,
    limit_text,
    resample,
    within_limits,
)
from pbd_core.errors import (
    IKError,
    LearningError,
    ModelError,
    PbdError,
    PlanningError,
    QuestionError,
)
from pbd_core.learner_config import (
    LEARN_SPACES,
    LearnerConfig,
    learner_settings,
    trajectory_space,
)
from pbd_core.model_storage import ModelStorage
from pbd_core.neighbor_graph import NeighborGraph
from pbd_core.occupancy import NearestSafeVoxelField, OccupancyGrid
from pbd_core.plan import Plan
from pbd_core.planner import check_start_region, plan
from pbd_core.planner_context import PlannerContext
from pbd_core.protocols import Robot
from pbd_core.question_plans import QuestionPlans
from pbd_core.questions import AnswerBook, Question, carry_over, forbidden_mask, rank_questions
from pbd_core.robot import RobotModel
from pbd_core.smoothing import smooth
from pbd_core.start_alignment import turn_in_place, with_start_alignment
from pbd_core.task_checks import JOINT_JUMP_FACTOR, TaskFrameChecks
from pbd_core.task_frame import (
    FramedRobot,
    capsule_links_safe,
    capsules_in_frames,
    check_transform,
    framed_robots,
    matrix_to_pose,
)
from pbd_core.tool_symmetry import (
    SymmetryEvidence,
    check_symmetry,
    describe_deviation,
    infer_tool_symmetry,
    orientation_error,
    with_symmetry,
)

WORKSPACE_D_U = 0.005
"""SPEC 4: uniform resampling step in workspace (m)."""
START_IK_TOL = 2e-6
"""Tool-point tolerance (m) of the IK that finds the start for a new task frame."""
ORIENTATION_LIMIT_DEG = 5.0
"""Default of ``orientation_limit`` in `TaskModel.plan`: a task-frame plan whose tool
orientation (the whole rotation, after smoothing) leaves the mean orientation of each
pose's neighbours (task frame) by more than this (deg) is refused as out of reach: the
IK kept the tool point only by turning the tool (the plans that reach keep within
1-3 deg)."""
PLACEMENT_MARGIN_M = 0.10
"""Default of ``placement_margin`` in `TaskModel.plan`: how far (m) beyond the demonstrated
placements (`TaskModel.placement_offset`) a task-frame plan is made. Between the
demonstrated placements a plan interpolates what was taught; beyond them the arm carries
the tool into base-frame space no demonstration came near, checked only against the free
space relative to the rig (the table, walls and fixtures that stay put are not in it).
10 cm and `PLACEMENT_MARGIN_DEG` cover a rig clamped again by hand and the farthest
extrapolation measured to plan safely (the held-out maze placement, 6.5 cm and 13 deg
outside the committed rig demos: 5 mm corridors kept); farther, demonstrate there."""
PLACEMENT_MARGIN_DEG = 15.0
"""... and how far (deg) in rotation (`PLACEMENT_MARGIN_M`)."""
START_SEGMENTS = 5
"""Resampled segments at the start of each demonstration over which `TaskModel.start_speed`
measures how fast the demonstrations left the start region."""


class Learner:
    """Configuration for learning a ``TaskModel`` from demonstrations.

    ``d_u`` defaults to 5 mm in workspace (SPEC 4); in joint space to the step
    that gives the same number of points per demonstration as 5 mm of tool
    travel (``comparable_joint_d_u``).

    ``space="task"`` learns relative to a localised work piece (thesis ch. 1): every
    demonstration must carry its ``task_frame``; tool positions and orientations,
    the occupancy grid and the neighbor graph are expressed in the task frame of each
    demo (5 mm default ``d_u``), and `TaskModel.plan` takes the current task frame.
    A set in which some demonstrations have a task frame and others do not is
    refused in every space.

    ``robot``: a named robot (`pbd_core.robot.ROBOTS`) or a `RobotModel` (any arm from
    its URDF, `RobotModel.from_urdf`). Demonstrations map onto its joints by name; one
    recorded on another robot is refused naming both.

    ``tool_symmetry`` (workspace and task spaces): ``axial`` for a tool that is the same
    whatever its roll about its own axis (a wand, brush or nozzle: plans then hold only
    the tool axis), ``none`` to hold the whole tool orientation; not given, it is
    inferred from the demonstrations (`pbd_core.tool_symmetry.infer_tool_symmetry`).
    """

    def __init__(
        self,
        *,
        robot: str | RobotModel = "wam",
        tool_offset: float | None = None,
        buffer: float | None = None,
        **settings: Any,
    ) -> None:
        """``settings``: the learning settings of `LearnerConfig` (`learner_settings`:
        ``space``, ``d_u``, ``resolution``, ``links``, ``seed``, ``tool_symmetry``), each
        its default when not given."""
        names = {s.name for s in learner_settings()}
        unknown = sorted(set(settings) - names)
        if unknown:
            raise LearningError(f"unknown learning setting(s) {', '.join(unknown)}; the "
                                f"settings are {', '.join(sorted(names))}")
        given = LearnerConfig(**settings)
        space, d_u, resolution, links = given.space, given.d_u, given.resolution, given.links
        seed, tool_symmetry = given.seed, given.tool_symmetry
        if space not in LEARN_SPACES:
            raise LearningError(
                f"space must be 'joint', 'workspace' or 'task', not {space!r}"
            )
        if links not in ("final", "all"):
            raise LearningError(f"links must be 'final' or 'all', not {links!r}")
        if d_u is not None and not (np.isfinite(d_u) and d_u > 0):
            raise LearningError(f"d_u must be a positive number, not {d_u!r}")
        if not (np.isfinite(resolution) and 1e-5 <= resolution <= 1.0):
            raise LearningError(f"resolution (the occupancy voxel edge) must be between 1e-05 "
                                f"and 1 m, not {resolution!r}")
        try:
            check_symmetry(tool_symmetry)
        except ValueError as exc:
            raise LearningError(str(exc)) from None
        if tool_symmetry == "axial" and space == "joint":
            raise LearningError(
                "tool_symmetry 'axial' needs space 'workspace' or 'task': in joint space a "
                "plan follows the demonstrated joints, so the tool's roll is never free")
        self._robot = robot if isinstance(robot, RobotModel) else None
        if self._robot is not None:
            robot, tool_offset = self._robot.name, self._robot.tool_offset
        self.config = LearnerConfig(str(robot), tool_offset, space, d_u, resolution, links,
                                    seed, buffer, tool_symmetry)

    def robot(self) -> RobotModel:
        """The robot the demonstrations are mapped onto."""
        if self._robot is None:
            self._robot = RobotModel.from_name(self.config.robot,
                                               tool_offset=self.config.tool_offset)
        return self._robot

    def fit(
        self, demos: Sequence[Demonstration], *, answers: AnswerBook | None = None
    ) -> TaskModel:
        """Learn the neighbor graph, occupancy grid and questions (thesis ch. 5, 7).

        ``answers`` from an earlier model carry over where their partitions still
        exist, so re-learning after a new demonstration keeps them (thesis 7.2).
        """
        cfg = self.config
        if len(demos) < 2:
            raise LearningError(
                f"{len(demos)} demonstration(s) given: the neighbor graph relates demonstrations "
                "to each other, so record at least 2 (3 or more per strategy is better)"
            )
        names = [d.name for d in demos]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise LearningError(f"demonstration names repeat: {', '.join(dupes)}")
        _check_task_frames(demos, cfg.space)
        robot = self.robot()
        demos = [within_limits(d, robot) for d in demos]
        task = cfg.space == "task"
        frames = [d.task_frame for d in demos] if task else None
        robots = framed_robots(robot, frames) if frames is not None else [robot] * len(demos)
        d_u = cfg.d_u
        if d_u is None:
            d_u = (
                WORKSPACE_D_U
                if cfg.space in ("workspace", "task")
                else comparable_joint_d_u(demos, robot, workspace_d_u=WORKSPACE_D_U)
            )
        cfg = replace(cfg, d_u=float(d_u))
        space = trajectory_space(cfg.space)
        trajectories = [
            resample(d, r, space=space, d_u=cfg.d_u) for d, r in zip(demos, robots, strict=True)
        ]
        for traj in trajectories:
            if len(traj.points) < 3:
                raise LearningError(
                    f"{traj.name}: only {len(traj.points)} points at d_u={cfg.d_u:.4g}; "
                    "the demonstration is too short for this step size"
                )
        grid = OccupancyGrid.build(
            robots if task else robot,
            [d.positions for d in demos],
            links=cfg.links,
            resolution=cfg.resolution,
            buffer=cfg.buffer,
        )
        return TaskModel.assemble(
            cfg, robot, trajectories, grid, answers or AnswerBook(), task_frames=frames
        )


@dataclass
class TaskModel(ModelStorage, TaskFrameChecks, QuestionPlans):
    """What ``Learner.fit`` returns: plans, asks questions, saves and loads."""

    config: LearnerConfig
    robot: RobotModel
    trajectories: list[Trajectory]
    grid: OccupancyGrid
    sdf: NearestSafeVoxelField
    graph: NeighborGraph
    bifurcations: list[Bifurcation]
    questions: list[Question]
    answers: AnswerBook
    _context: PlannerContext | None = field(default=None, repr=False)
    task_frames: list[np.ndarray] | None = None
    """Per demonstration, the task frame (4x4 ``base_T_task``) it was recorded in
    (``space="task"`` models only)."""
    _symmetry: SymmetryEvidence | None = field(default=None, repr=False)

    @classmethod
    def assemble(
        cls,
        config: LearnerConfig,
        robot: RobotModel,
        trajectories: list[Trajectory],
        grid: OccupancyGrid,
        answers: AnswerBook,
        graph: NeighborGraph | None = None,
        *,
        task_frames: Sequence[np.ndarray] | None = None,
    ) -> TaskModel:
        """Build the derived parts (SDF, graph, bifurcations, questions) of a model.

        ``task_frames`` (one 4x4 per trajectory) for ``space="task"``: links between
        demonstrations are then checked in the task frame (`capsule_links_safe`)."""
        sdf = grid.nearest_safe_voxel_field()
        frames = None if task_frames is None else [check_transform(T) for T in task_frames]
        if (config.space == "task") != (frames is not None) or (
            frames is not None and len(frames) != len(trajectories)
        ):
            raise ModelError(
                "a task-space model needs one task frame per demonstration (and only it)"
            )
        if graph is None and frames is not None:
            C0, C1 = capsules_in_frames(
                framed_robots(robot, frames), [t.configurations for t in trajectories],
                config.links,
            )

            def link_safe(ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
                return capsule_links_safe(grid, C0, C1, ia, ib)

            graph = NeighborGraph.build(
                [t.points for t in trajectories], d_u=config.d_u, link_safe=link_safe
            )
        if graph is None:
            configs = np.concatenate([t.configurations for t in trajectories])

            def link_safe(ia: np.ndarray, ib: np.ndarray) -> np.ndarray:
                return grid.segment_safe(robot, configs[ia], configs[ib])

            graph = NeighborGraph.build(
                [t.points for t in trajectories], d_u=config.d_u, link_safe=link_safe
            )
        bifurcations = detect_bifurcations(graph)
        questions = rank_questions(bifurcations, graph)
        names = [t.name for t in trajectories]
        answers = carry_over(answers, questions, names)
        return cls(config, robot, trajectories, grid, sdf, graph, bifurcations, questions, answers,
                   task_frames=frames)

    # ------------------------------------------------------------------ queries
    @property
    def demo_names(self) -> list[str]:
        return [t.name for t in self.trajectories]

    def demo_index(self, name: str) -> int:
        try:
            return self.demo_names.index(name)
        except ValueError:
            raise ModelError(
                f"no demonstration named {name!r} in the model; it has {', '.join(self.demo_names)}"
            ) from None

    def question(self, qid: str) -> Question:
        for q in self.questions:
            if q.id == qid:
                return q
        known = ", ".join(q.id for q in self.questions) or "none"
        raise QuestionError(f"no question {qid!r} in this model (questions: {known})")

    def open_questions(self) -> list[Question]:
        return [q for q in self.questions if not self.answers.is_answered(q, self.demo_names)]

    def summary(self) -> dict[str, Any]:
        lengths = [len(t.points) for t in self.trajectories]
        return {
            "robot": self.config.robot,
            "space": self.config.space,
            "d_u": self.config.d_u,
            "demos": self.demo_names,
            "points": int(sum(lengths)),
            "points_per_demo": lengths,
            "inter_links": len(self.graph.inter_links),
            "grid": self.grid.summary(),
            "questions": [q.to_dict(self.demo_names) for q in self.questions],
            "open_questions": [q.id for q in self.open_questions()],
            "tool_symmetry": None if self.config.space == "joint" else {
                "setting": self.tool_symmetry,
                "inferred": self.config.tool_symmetry is None,
                **{k: v for k, v in self.symmetry_evidence.to_dict().items()
                   if k != "symmetry"},
            },
            "task_frames": None
            if self.task_frames is None
            else {n: matrix_to_pose(T).round(6).tolist()
                  for n, T in zip(self.demo_names, self.task_frames, strict=True)},
        }

    # ------------------------------------------------------------------ planning
    @property
    def context(self) -> PlannerContext:
        if self._context is None:
            # the IK targets of workspace plans: the demonstrated tool rotations, each
            # demo's in its own task frame for a task-space model
            robots = (framed_robots(self.robot, self.task_frames)
                      if self.task_frames is not None else [self.robot] * len(self.trajectories))
            rotations = None if self.config.space == "joint" else np.concatenate([
                r.tool_rotations(t.configurations)
                for r, t in zip(robots, self.trajectories, strict=True)])
            self._context = PlannerContext(self.graph, self.trajectories, rotations=rotations)
        return self._context

    # ------------------------------------------------------------------ tool symmetry
    @property
    def symmetry_evidence(self) -> SymmetryEvidence:
        """The demonstrations' tool orientations compared at the neighbor graph's links
        (`infer_tool_symmetry`; planning frame)."""
        if self._symmetry is None:
            if self.config.space == "joint":
                self._symmetry = SymmetryEvidence("none", 0, float("nan"), float("nan"))
            else:
                rotations = self.context.rotations_for(self.robot)
                self._symmetry = infer_tool_symmetry(rotations, self.graph.inter_links)
        return self._symmetry

    @property
    def tool_symmetry(self) -> str:
        """``none`` or ``axial``: as learned with (``config.tool_symmetry``), else inferred
        from the demonstrations (`symmetry_evidence`); ``none`` in joint space."""
        if self.config.space == "joint":
            return "none"
        return self.config.tool_symmetry or self.symmetry_evidence.symmetry

    # ------------------------------------------------------------------ task frame
    @property
    def in_task_frame(self) -> bool:
        """Whether the model was learned relative to a task frame (``space="task"``)."""
        return self.task_frames is not None

    def task_frame_for(
        self, task_frame: np.ndarray | None = None, start: np.ndarray | None = None
    ) -> np.ndarray | None:
        """The task frame a plan runs in: ``task_frame`` if given, else the recorded frame
        of the demo whose start configuration is nearest ``start`` (so that a plan from
        a demo's start replays it at its own placement). None for base-frame models."""
        if self.task_frames is None:
            if task_frame is not None:
                raise PlanningError(
                    "this model was learned in the base frame (space "
                    f"{self.config.space!r}); a task frame needs a model learned with "
                    "space='task' from demonstrations recorded with /pbd/task_frame"
                )
            return None
        if task_frame is not None:
            try:
                return check_transform(task_frame, "task frame")
            except PbdError as exc:
                raise PlanningError(str(exc)) from None
        if start is None:
            raise PlanningError("this model plans in a task frame: give task_frame (4x4)")
        q = np.asarray(start, dtype=float).reshape(-1)
        firsts = np.array([t.configurations[0] for t in self.trajectories])
        if q.shape != firsts.shape[1:]:
            return self.task_frames[0].copy()
        k = int(np.argmin(np.linalg.norm(firsts - q, axis=1)))
        return self.task_frames[k].copy()

    def planning_robot(
        self, task_frame: np.ndarray | None = None, start: np.ndarray | None = None
    ) -> Any:
        """The robot plans and safety checks use: the model's robot, or for a task-frame
        model the robot seen from the task frame (`task_frame_for`); for a tool symmetric
        about its axis (`tool_symmetry` ``axial``) its IK holds only the tool axis
        (`pbd_core.tool_symmetry.AxialTool`)."""
        T = self.task_frame_for(task_frame, start)
        robot = with_symmetry(self.robot, self.tool_symmetry)
        return robot if T is None else FramedRobot(robot, T)

    def start_for(self, task_frame: np.ndarray, *, seed: int | None = None) -> np.ndarray:
        """Start configuration for the rig at ``task_frame`` (task-frame models).

        IK to the mean of the demos' first tool points with their mean orientation, in
        the task frame, the null-space posture the mean of the demos' first
        configurations. Raises `PlanningError` when the rig's start is out of reach.
        """
        robot = self.planning_robot(task_frame)
        if robot.task_frame is None:
            raise PlanningError("start_for needs a model learned with space='task'")
        x, R, posture = self.demonstrated_start(robot)
        try:
            return np.asarray(
                robot.ik(x, posture, target_rotation=R, posture=posture, restarts=8,
                         seed=self.config.seed if seed is None else seed, tol=START_IK_TOL,
                         rot_tol=1e-3, settle=100),
                dtype=float,
            )
        except IKError as exc:
            pose = np.round(matrix_to_pose(robot.base_T_task), 4).tolist()
            raise PlanningError(
                f"the rig's start region is unreachable with the task frame at {pose} "
                f"(x,y,z,qx,qy,qz,qw): {exc}; {self._rig_advice(robot.base_T_task)}"
            ) from None

    def demonstrated_start(self, robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The demonstrated start in the planning frame of ``robot``: the mean of the demos'
        first tool points (planning-space points), the mean of their tool orientations
        (chordal) and the mean of their first configurations (the null-space posture)."""
        from pbd_core.planner import _project_rotation

        ctx = self.context
        first = ctx.first
        rotations = ctx.rotations_for(robot)[first]
        return (ctx.points[first].mean(axis=0), _project_rotation(rotations.mean(axis=0)),
                ctx.configurations[first].mean(axis=0))

    def start_of(self, name: str, task_frame: np.ndarray | None = None, *,
                 seed: int | None = None) -> np.ndarray:
        """The start configuration of demonstration ``name``.

        With ``task_frame`` (task-frame models: where the rig is now), that demo's start
        relative to the rig it was recorded with (its tool pose in its own task frame) is
        put where the rig is now: the IK to that pose in ``task_frame``, its null-space
        posture the demo's own start. Raises `PlanningError` when the arm cannot reach it.
        """
        k = self.demo_index(name)
        q = self.trajectories[k].configurations[0].copy()
        if task_frame is None or self.task_frames is None:
            return q
        T = self.task_frame_for(task_frame)
        if np.allclose(T, self.task_frames[k], atol=1e-12):
            return q
        pose = FramedRobot(self.robot, self.task_frames[k]).tool_pose(q)
        robot = self.planning_robot(T)
        try:
            return np.asarray(robot.ik(
                pose[:3, 3], q, target_rotation=pose[:3, :3], posture=q, restarts=8,
                seed=self.config.seed if seed is None else seed, tol=START_IK_TOL,
                rot_tol=1e-3, settle=100), dtype=float)
        except IKError as exc:
            frame = np.round(matrix_to_pose(T), 4).tolist()
            raise PlanningError(
                f"the start of {name} (tool at {np.round(pose[:3, 3], 4).tolist()} m in the "
                f"task frame) is out of reach with the task frame at {frame} "
                f"(x,y,z,qx,qy,qz,qw): {exc}; {self._rig_advice(T)}") from None

    def start_speed(self) -> float:
        """The demonstrated start speed (planning-space units/s): the fastest any
        demonstration moved over its first `START_SEGMENTS` resampled segments, as it left
        the start region. An arm moving faster than this is not resting at a start."""
        best = 0.0
        for t in self.trajectories:
            P = np.asarray(t.points, dtype=float)[: START_SEGMENTS + 1]
            dt = np.diff(np.asarray(t.times, dtype=float)[: START_SEGMENTS + 1])
            seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
            ok = dt > 0
            if ok.any():
                best = max(best, float(np.max(seg[ok] / dt[ok])))
        return best

    def planning_speed(self, q: np.ndarray, velocity: np.ndarray) -> float:
        """How fast an arm at ``q`` with joint velocity ``velocity`` (rad/s) moves in the
        planning space: ``|q'|`` in joint space, else the tool point's speed ``|J_v q'|``
        (m/s; the same in every rigid frame, so also for task-frame models)."""
        v = np.asarray(velocity, dtype=float).reshape(-1)
        if self.config.space == "joint":
            return float(np.linalg.norm(v))
        J = self.robot.tool_jacobian(np.asarray(q, dtype=float))
        return float(np.linalg.norm(J[:3] @ v))

    def planning_distance(self, q0: np.ndarray, q1: np.ndarray) -> float:
        """Distance between two configurations in the planning space: joint space (rad)
        or the tool point's displacement (m; frame independent)."""
        a = np.asarray(q0, dtype=float).reshape(-1)
        b = np.asarray(q1, dtype=float).reshape(-1)
        if self.config.space == "joint":
            return float(np.linalg.norm(b - a))
        return float(np.linalg.norm(self.robot.tool_position(b) - self.robot.tool_position(a)))

    def choices(
        self, branches: Mapping[str, str] | None = None, *, seed: int | None = None
    ) -> dict[str, str]:
        """The branch ("a"/"b") to follow at each question: ``branches`` overrides answers."""
        branches = dict(branches or {})
        for qid in branches:
            self.question(qid)
        chosen: dict[str, str] = {}
        for q in self.questions:
            if q.id in branches:
                chosen[q.id] = branches[q.id]
                continue
            choice = self.answers.choice(q, self.demo_names)
            if choice is None:
                choice = self.answers.default_choice(
                    q, seed=self.config.seed if seed is None else seed
                )
            chosen[q.id] = choice
        return chosen

    def plan(
        self,
        start: np.ndarray | Sequence[float] | None = None,
        *,
        branches: Mapping[str, str] | None = None,
        seed: int | None = None,
        stop: Any = None,
        smooth_result: bool = True,
        task_frame: np.ndarray | None = None,
        orientation_limit: float = ORIENTATION_LIMIT_DEG,
        placement_margin: tuple[float, float] = (PLACEMENT_MARGIN_M, PLACEMENT_MARGIN_DEG),
    ) -> Plan:
        """Plan from a start configuration (Alg 6.1), following the chosen branches.

        A plan that reaches the goal is then smoothed inside the safe space
        (`pbd_core.smoothing.smooth`); ``smooth_result=False`` returns the raw walk.

        Task-frame models (``space="task"``) plan in the task frame ``task_frame``
        (4x4 ``base_T_task``, where the rig is now; default `task_frame_for`): the plan
        points and ``tool_positions`` are in that frame, the configurations track them
        with the IK (position and the demonstrated tool orientation, joint limits,
        null-space posture from the nearest demos) and the safety check runs in the
        task frame. ``start=None`` starts at `start_for` (the demonstrated start, where
        the rig is now). A rig farther outside the demonstrated placements than
        ``placement_margin`` (m, deg; `placement_offset`) is refused before planning,
        saying by how much.

        In the workspace and task spaces any start whose tool point lies in the start
        region will do: when its tool orientation (as `tool_symmetry` counts it) is more
        than ``orientation_limit`` deg from the demonstrated start's, or its null-space
        posture more than a joint jump (`JOINT_JUMP_FACTOR`) from it, the plan begins with
        the start alignment (``Plan.aligned_start`` poses, `_start_alignment`): the arm
        turns in place, tool point held still, onto the demonstrated start orientation
        and posture, no joint faster than the demonstrations moved one, and is checked
        like every other segment.

        A placement out of reach raises `PlanningError` naming where and why
        (`_check_reach`: the plan stops short of the goal, the tool orientation leaves the
        demonstrated one by more than ``orientation_limit`` deg, a pose or segment leaves
        the demonstrated free space, or a joint jumps), and how far the rig is outside the
        demonstrated placements (`placement_offset`); it is checked on the plan as
        returned, after smoothing.
        """
        robot = self.planning_robot(task_frame, start)
        if robot.task_frame is not None:
            self._check_placement(robot.task_frame, placement_margin)
        if start is None:
            if robot.task_frame is None:
                raise PlanningError("give a start configuration")
            start = self.start_for(robot.base_T_task, seed=seed)
        q0 = np.asarray(start, dtype=float).reshape(-1)
        if q0.shape != (len(self.robot.joint_names),):
            raise PlanningError(
                f"start has {q0.size} values; {self.robot.name} has "
                f"{len(self.robot.joint_names)} joints ({', '.join(self.robot.joint_names)})"
            )
        if not np.all(np.isfinite(q0)):
            raise PlanningError("start configuration contains NaN or inf")
        lo, hi = self.robot.lower, self.robot.upper
        beyond = beyond_limits(q0, lo, hi)
        if beyond.max() > LIMIT_TOLERANCE:  # measured here: the planner clips the start
            j = int(np.argmax(beyond))
            where = limit_text(self.robot.joint_names[j], float(q0[j]), float(beyond[j]),
                               lo[j], hi[j])
            raise PlanningError(f"start {where}; the arm cannot be there (check the joint "
                                "order and the units)")
        choices = self.choices(branches, seed=seed)
        # past each answered split the demos of the other branch are never neighbours
        forbidden = forbidden_mask(self.graph, [q.bifurcation for q in self.questions],
                                   [choices[q.id] for q in self.questions], beyond=True)
        seed = self.config.seed if seed is None else seed
        space = trajectory_space(self.config.space)
        align = None
        if space != "joint":
            align = self._start_alignment(robot, np.clip(q0, lo, hi), orientation_limit)
        result = plan(
            self.context,
            q0 if align is None else align[-1],
            robot=robot,
            grid=self.grid,
            sdf=self.sdf,
            space=space,
            d_u=self.config.d_u,
            forbidden=forbidden,
            stop=stop,
            seed=seed,
        )
        if smooth_result and result.reached_goal:
            result = smooth(result, robot, self.grid,
                            [t.tool_positions for t in self.trajectories])
        if align is not None:
            result = with_start_alignment(result, robot, align, self.joint_speed())
        if robot.task_frame is not None:
            self._check_reach(robot, result, orientation_limit)
        return result

    def largest_step(self) -> float:
        """The largest step (rad) of any joint between consecutive demonstrated points."""
        return max(float(np.max(np.abs(np.diff(t.configurations, axis=0))))
                   for t in self.trajectories)

    def joint_speed(self) -> float:
        """The fastest any joint moved in the demonstrations (rad/s, resampled points)."""
        best = 0.0
        for t in self.trajectories:
            dt = np.diff(np.asarray(t.times, dtype=float))
            dq = np.abs(np.diff(np.asarray(t.configurations, dtype=float), axis=0)).max(axis=1)
            ok = dt > 0
            if ok.any():
                best = max(best, float(np.max(dq[ok] / dt[ok])))
        return best if best > 0 else float(np.min(self.robot.velocity_limits))

    def _start_alignment(self, robot: Robot, q0: np.ndarray,
                         orientation_limit: float) -> np.ndarray | None:
        """The start alignment from ``q0`` (`pbd_core.start_alignment.turn_in_place`): the arm
        turned in place onto the demonstrated start orientation and null-space posture
        (`demonstrated_start`), in steps no larger than the demonstrated ones; None when
        ``q0`` needs none (orientation within ``orientation_limit`` deg, as
        `tool_symmetry` counts it, and posture within a joint jump). The tool point must
        lie in the start region first (`StartRegionError` else)."""
        ctx = self.context
        check_start_region(ctx, np.asarray(robot.tool_position(q0), dtype=float))
        _, R, posture = self.demonstrated_start(robot)
        R0 = robot.tool_rotations(q0[None])[0]
        err = math.degrees(float(orientation_error(R0, R, self.tool_symmetry)))
        step = self.largest_step()
        try:
            Q = turn_in_place(robot, q0, R, posture, step, symmetry=self.tool_symmetry)
        except IKError as exc:
            rig = ("" if robot.task_frame is None
                   else f"; {self._rig_advice(robot.task_frame)}")
            raise PlanningError(
                f"the arm cannot turn the tool in place at the start onto the demonstrated "
                f"start orientation ({describe_deviation(R0, R)}): {exc}; move the arm to "
                f"the demonstrated start orientation{rig}") from None
        if err <= orientation_limit and float(np.max(np.abs(Q[-1] - q0))) <= (
                JOINT_JUMP_FACTOR * step):
            return None
        return Q


def _check_task_frames(demos: Sequence[Demonstration], space: str) -> None:
    """Refuse a mixed set (some demos with a task frame, some without), and a task-space
    learn from demos without one."""
    have = [d.name for d in demos if d.task_frame is not None]
    lack = [d.name for d in demos if d.task_frame is None]
    if have and lack:
        raise LearningError(
            f"mixed demonstrations: {', '.join(have)} were recorded with a task frame "
            f"(/pbd/task_frame) and {', '.join(lack)} without one; record them all with "
            "the task frame localised, or all without, and learn again"
        )
    if space == "task" and lack:
        raise LearningError(
            f"space 'task' needs the task frame of every demonstration, and "
            f"{', '.join(lack)} {'has' if len(lack) == 1 else 'have'} none (no /pbd/task_frame "
            "in the bag); learn with space 'joint' or 'workspace', or record the task frame"
        )


