"""``planner``: ``/planner/plan`` plans from the latest ``/joint_states`` (joints mapped
by name) with the model in ``model_dir`` (thesis Alg 6.1 through ``TaskModel.plan``),
publishes ``/plan/path`` (nav_msgs/Path of tool poses, frame ``wam_base``) and
``/plan/joint_trajectory`` (both latched) and, with ``execute``, runs the plan on the
arm through ``command_topic`` (a trajectory controller's JointTrajectory topic, default
the simulated arm's ``/wam/command``), answering once ``/joint_states`` show the arm at
the plan's end. A new model
(after ``/learner/learn`` or an answer) is picked up on the next call.

A model learned in the task frame (``space="task"``) plans where the rig is now: the
task frame is the robust mean (`pbd_core.task_frame.robust_mean_pose`) of the
``/pbd/task_frame`` poses of the last ``task_frame_window`` s (default 3 s); the plan is
made in that frame, tracked by the IK and published in ``wam_base``. With ``start=current``
(the default) any pose whose tool point is in the demonstrated start region, relative to
where the rig is now, will do: a wrist roll or null-space posture other than the
demonstrated one is undone by a first segment that turns the arm in place, tool point
held still (`TaskModel.plan`). With ``start=demonstrated`` it starts at the demonstrated
start relative to the rig (`TaskModel.start_for`) instead of the arm's current pose (the
arm approaches it when the plan is executed)."""

from __future__ import annotations

from typing import Any

from nav_msgs.msg import Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from pbd_core.errors import PbdError, StartRegionError
from pbd_nodes import names
from pbd_nodes.arm import Arm, ArmState, LatestJointState, with_approach
from pbd_nodes.clients import ModelCache, RecentTaskFrames, StaticTransforms
from pbd_nodes.lifecycle import run_node
from pbd_nodes.params import (
    BAG_DIR,
    COMMAND_TOPIC,
    GOAL_TOLERANCE,
    JOINT_STATE_MAX_AGE,
    MODEL_DIR,
    ROOT_DIR,
    SEED,
    TASK_FRAME_MAX_AGE,
    TASK_FRAME_WINDOW,
    ParamSpec,
    PathEscapeError,
    PbdNode,
    one_of,
    positive,
    trigger_reply,
)
from pbd_nodes.qos import LATCHED_QOS
from pbd_nodes.ros_convert import plan_messages
from pbd_nodes.service import alignment_text, plan_refusal, plan_summary


class PlannerNode(PbdNode):
    """Plans from the arm's current pose with the learned model; optionally executes."""

    NODE_NAME = "planner"
    PARAMS = (
        BAG_DIR,
        MODEL_DIR,
        ParamSpec("execute", False, "send each plan to command_topic and wait until the "
                  "arm is at its end (judged from /joint_states)"),
        COMMAND_TOPIC,
        GOAL_TOLERANCE,
        ParamSpec("execution_timeout", 120.0, "longest wait for the arm (s) beyond the "
                  "plan's duration", positive),
        ParamSpec("start", "current", "where plans start: current (the arm's pose on "
                  "/joint_states) or demonstrated (task-frame models: the demonstrated start "
                  "relative to where the rig is now)", one_of("current", "demonstrated")),
        TASK_FRAME_WINDOW,
        TASK_FRAME_MAX_AGE,
        JOINT_STATE_MAX_AGE,
        SEED,
        ROOT_DIR,
    )

    def __init__(self) -> None:
        super().__init__(self.NODE_NAME)
        self.models = ModelCache()
        self.joints = LatestJointState(self)
        self.state = ArmState(self, self.joints)
        self.arm = Arm(self, self.joints)
        self.task_frames = RecentTaskFrames(self)
        self.tf_static = StaticTransforms(self)
        self.path_pub = self.create_publisher(PathMsg, names.PLAN_PATH, LATCHED_QOS)
        self.traj_pub = self.create_publisher(JointTrajectory, names.PLAN_TRAJECTORY,
                                              LATCHED_QOS)
        self.create_subscription(String, names.MODEL_UPDATED, lambda _m: self.models.invalidate(),
                                 LATCHED_QOS, callback_group=ReentrantCallbackGroup())
        self.create_service(Trigger, "~/plan", self.on_plan,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.get_logger().info(f"ready: plans with the model in {self.model_dir()}")

    def on_plan(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        try:
            model = self.models.get(self.model_dir())
        except (PbdError, PathEscapeError) as exc:
            return trigger_reply(response, False, str(exc))
        names = model.robot.joint_names
        task_frame, frame_text = self.task_frames.for_model(self, model, self.tf_static)
        if model.in_task_frame and task_frame is None:
            return trigger_reply(response, False, f"cannot plan: {frame_text}")
        from_demo = task_frame is not None and self.param("start") == "demonstrated"
        execute = bool(self.param("execute"))
        q0 = None
        if not from_demo or execute:
            q0, why = self.state.current(model)
            if q0 is None:
                return trigger_reply(response, False, f"cannot plan: {why}")
        where = "the demonstrated start" if from_demo else "the current pose"
        try:
            result = model.plan(None if from_demo else q0, seed=int(self.param("seed")),
                                task_frame=task_frame)
        except StartRegionError as exc:
            return trigger_reply(response, False, self._start_region_refusal(
                model, exc, where, task_frame is not None and not from_demo))
        except PbdError as exc:
            frame = f" with the {frame_text}" if frame_text else ""
            return trigger_reply(response, False, f"cannot plan from {where}{frame}: {exc}")
        # the CLI's rule: a plan short of the goal, or leaving the demonstrated free space,
        # is neither published as a trajectory nor executed
        refusal = plan_refusal(plan_summary(model, result, task_frame), result)
        if refusal:
            return trigger_reply(response, False, f"cannot plan from {where}: {refusal}; "
                                 "nothing published or executed")
        Q, T = result.configurations, result.time_from_start
        if from_demo:
            T = with_approach(Q, T, q0)
        stamp = self.get_clock().now().nanoseconds * 1e-9
        traj, path = plan_messages(names, Q, T, model.robot.tool_poses(Q), stamp,
                                   model.robot.base_link)
        self.path_pub.publish(path)
        self.traj_pub.publish(traj)
        text = (f"planned {len(Q)} poses, {result.duration:.2f} s, tool path "
                f"{result.tool_path_length:.3f} m, "
                "reached the goal"
                + (f"; {alignment_text(result.aligned_start)}" if result.aligned_start
                   else "")
                + (f"; in the {frame_text}" if frame_text else ""))
        if not execute:
            return trigger_reply(response, True, text + "; published on /plan/joint_trajectory")
        moved = self.state.moved_since(model, q0)
        if moved:
            return trigger_reply(response, False, f"{text}; not executed: {moved}")
        ok, why = self.arm.execute(
            traj, timeout=result.duration + float(self.param("execution_timeout")))
        if not ok:
            return trigger_reply(response, False, f"{text}; execution failed: {why}")
        return trigger_reply(response, True, text + "; executed on the arm")

    @staticmethod
    def _start_region_refusal(model: Any, exc: StartRegionError, where: str,
                              suggest_demonstrated: bool) -> str:
        """The refusal of a start outside the demonstrated start region (thesis 6.1): how
        far outside and where, and what a user of this node can do about it (planning
        from the demonstrated start relative to the rig only when that is not what was
        asked)."""
        units = model.context.units
        hint = ("move the arm to where the demonstrations began (by hand in gravity "
                "compensation, a /wam/command, or /sim_wam/go_to_start on the simulated arm)")
        if suggest_demonstrated:
            hint += ("; or plan from the demonstrated start relative to the rig with the "
                     "parameter start:=demonstrated")
        return (f"cannot plan from {where}: it is {exc.distance:.4g} {units} outside the "
                f"demonstrated start region (tolerance {exc.tolerance:.4g} {units}"
                + (f"; {exc.where}" if exc.where else "") + f"); {hint}")

    def close(self) -> None:
        self.joints.close()
        self.task_frames.close()


def main(argv: list[str] | None = None) -> int:
    return run_node(PlannerNode, argv, multithreaded=True)


if __name__ == "__main__":
    raise SystemExit(main())
