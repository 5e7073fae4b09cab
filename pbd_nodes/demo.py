"""``pbd demo``: the whole teaching loop on the simulated arm over ROS 2 (SPEC 8): the
WAM, or with ``robot`` the Panda or the UR5 (sim_wam and the learner take the robot).

Starts sim_wam, recorder, learner, planner and teacher_query as separate processes
(``pbd_nodes.launcher``: own ROS domain, localhost discovery, logs in ``out/logs``),
teaches the scenario through the recorder services with the scripted teacher
(``/sim_wam/prepare``, ``/recorder/start``, ``/sim_wam/demonstrate``,
``/recorder/stop``), learns (``/learner/learn``), shows and asks the top question
(``/teacher_query/ask``; answered by the scripted teacher, or by the person at the
terminal with ``--interactive``), plans from the arm's pose and executes
(``/planner/plan`` with ``execute``), shuts the nodes down and writes the bags, the
model, the executed plan (``plan/``), the report, ``metrics.json`` and ``demo.log``.

The executed plan is the one the planner published on ``/plan/joint_trajectory``; its
checks (``final_plan`` in ``metrics.json``) are made against the learned model: unsafe
poses and segments in its occupancy grid (the SafetyCheck of thesis Alg 5.1), the
demonstrated goal, and the branch it follows at each question (thesis 7.2). The run
fails (non-zero exit) when the plan is unsafe, misses the goal or leaves the chosen
branch, when a scripted answer does not arrive, or when a node exits badly.
"""

from __future__ import annotations

import json
import re
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from pbd_core.errors import PbdError

SPEED = 4.0
"""Playback speed of the scripted demonstrations (keeps the demo well under 5 min)."""
DEFAULT_OUTPUT = Path("pbd_demo_out")
"""Output directory when none is given; a used one is kept and the next free
``pbd_demo_out-2``, ``-3``, ... is taken."""
ANSWER_TIMEOUT = 10.0
"""Seconds to wait for the scripted teacher's answer to a question."""


def free_output(out: Path | str | None = None) -> Path:
    """Create and return the output directory: ``out`` (default `DEFAULT_OUTPUT`) if it
    is new or empty, else the first of ``out-2``, ``out-3``, ... that does not exist, so
    an earlier run's recordings are never touched."""
    base = Path(DEFAULT_OUTPUT if out is None else out)
    if base.is_dir() and not any(base.iterdir()):
        return base
    k = 1
    while True:
        candidate = base if k == 1 else base.with_name(f"{base.name}-{k}")
        try:
            candidate.mkdir(parents=True)
        except FileExistsError:
            k += 1
            continue
        return candidate


def final_plan_problems(final: dict[str, Any]) -> list[str]:
    """Why an executed plan (`service.executed_plan_metrics`) is not acceptable; empty
    when it is."""
    from pbd_nodes.service import GOAL_TOLERANCE

    problems = []
    if final["unsafe_poses"] or final["unsafe_segments"]:
        problems.append(f"the executed plan has {final['unsafe_poses']} unsafe pose(s) and "
                        f"{final['unsafe_segments']} unsafe segment(s) in the occupancy grid")
    if not final["reached_goal"]:
        problems.append(
            "the executed plan does not reach the goal ("
            + ("the planner stopped early" if not final["planner_reached_goal"] else
               f"it ends {final['goal_distance']:.3f} m from the nearest demonstrated end, "
               f"more than {GOAL_TOLERANCE:g} m")
            + ")")
    for b in final["branches"]:
        if not b["follows_chosen"]:
            problems.append(
                f"at {b['question']} the executed plan follows branch {b['followed_branch']} "
                f"({', '.join(b['followed_demos'])}), not the chosen branch "
                f"{b['chosen_branch']} (fidelity a {b['fidelity_a']:.3f} m, b "
                f"{b['fidelity_b']:.3f} m)")
    return problems


class Progress:
    """Progress lines on stdout and in ``demo.log``."""

    def __init__(self, log_path: Path, stream: TextIO = sys.stdout) -> None:
        self.t0 = time.monotonic()
        self.stream = stream
        self.log = log_path.open("a", encoding="utf-8")

    def __call__(self, message: str) -> None:
        line = f"[{time.monotonic() - self.t0:6.1f} s] {message}"
        print(line, file=self.stream, flush=True)
        self.log.write(line + "\n")
        self.log.flush()

    def close(self) -> None:
        self.log.close()


def _ask_person(question: dict[str, Any], stream_in: TextIO = sys.stdin) -> str:
    print(
        f"\nQuestion {question['id']}: the demonstrations split into two strategies; "
        "the arm showed branch a, went back, then showed branch b.\n"
        f"  a: {', '.join(question['branch_a'])}\n"
        f"  b: {', '.join(question['branch_b'])}\n"
        "Which should the robot use? [a] prefer a, [b] prefer b, [n] no preference, "
        "[s] no difference",
        flush=True,
    )
    mapping = {"a": "a", "b": "b", "n": "none", "s": "same"}
    while True:
        print("answer (a/b/n/s): ", end="", flush=True)
        line = stream_in.readline()
        if not line:
            raise PbdError(
                "no answer on standard input; run without --interactive for a scripted one"
            )
        choice = mapping.get(line.strip().lower()[:1])
        if choice:
            return choice


ANSWER_SERVICE = {
    "a": "prefer_a",
    "b": "prefer_b",
    "none": "no_preference",
    "same": "no_difference",
}


class _Teaching:
    """The driver's view of the running suite: a client node plus the launcher."""

    def __init__(self, client: Any, launcher: Any, progress: Progress) -> None:
        self.client = client
        self.launcher = launcher
        self.progress = progress

    def dead(self) -> str | None:
        gone = self.launcher.check()
        return f"node(s) exited: {', '.join(gone)}; see {self.launcher.log_dir}" if gone else None

    def call(self, service: str, timeout: float = 180.0) -> str:
        ok, message = self.client.call(service, timeout, self.dead)
        if not ok:
            raise PbdError(f"{service}: {message}")
        return message


def _teach(s: _Teaching) -> int:
    count = 0
    while True:
        ok, message = s.client.call("/sim_wam/prepare", 180.0, s.dead)
        if not ok:
            if message.startswith("no more demonstrations"):
                return count
            raise PbdError(f"/sim_wam/prepare: {message}")
        m = re.search(r"(\d+)/(\d+)", message)
        which = f"{m.group(1)}/{m.group(2)}" if m else str(count + 1)
        s.call("/recorder/start")
        played = s.call("/sim_wam/demonstrate")
        stopped = s.call("/recorder/stop")
        count += 1
        s.progress(
            f"demonstration {which}: {played.split('(', 1)[-1].rstrip(')')}; "
            f"{stopped.replace('wrote ', 'recorded ')}"
        )


def _report_synthesis(msg: Any, progress: Any) -> None:
    """Say each demonstration the simulated arm's scripted teacher has synthesised (it
    does so on the first ``/sim_wam/prepare``: inverse kinematics along each path)."""
    try:
        status = json.loads(msg.data)
    except ValueError:
        return
    if isinstance(status, dict) and status.get("event") == "synthesised":
        progress(f"scripted teacher: {status.get('message', '')}")


def _scripted_answer(inbox: Any, qid: str) -> str:
    reply = inbox.wait(lambda m: json.loads(m.data).get("id") == qid, timeout=ANSWER_TIMEOUT)
    if reply is None:
        raise PbdError(
            f"/sim_wam/scripted_answer: no answer to question {qid} within "
            f"{ANSWER_TIMEOUT:g} s (sim_wam needs a scenario with a scripted teacher; "
            "or answer yourself with --interactive)"
        )
    choice = json.loads(reply.data).get("answer")
    if choice not in ANSWER_SERVICE:
        raise PbdError(f"/sim_wam/scripted_answer: {choice!r} for {qid} is not one of "
                       f"{', '.join(ANSWER_SERVICE)}")
    return str(choice)


def run(out: Path | str | None = None, *, interactive: bool = False, seed: int = 0,
        scenario: str = "artist", domain_id: int | None = None, robot: str = "wam",
        tool_offset: float | None = None) -> int:
    """The whole loop; ``out`` as in `free_output`, ``domain_id`` as in `Launcher`,
    ``robot`` a named robot (its default tool offset unless ``tool_offset``).
    Raises `PbdError` (after writing what it has) when a check of the run fails."""
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from pbd_core.model import TaskModel
    from pbd_core.scenarios import SCENARIOS
    from pbd_msgs_py import convert
    from pbd_msgs_py.write import write_plan
    from pbd_nodes import names, service
    from pbd_nodes.clients import SpinningNode
    from pbd_nodes.launcher import Launcher, check_domain_id, user_domain_id, view_files
    from pbd_nodes.qos import COMMAND_QOS

    # every argument is checked before anything is created
    if scenario not in SCENARIOS:
        raise PbdError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    if not isinstance(seed, int) or seed < 0:
        raise PbdError(f"--seed must be a non-negative integer, got {seed!r}")
    try:
        domain = user_domain_id() if domain_id is None else check_domain_id(domain_id,
                                                                            "--domain-id")
    except ValueError as exc:
        raise PbdError(str(exc)) from None
    try:
        out = free_output(out).resolve()  # the nodes run in another working directory
    except OSError as exc:
        raise PbdError(f"cannot create the output directory: {exc}") from None
    bag_dir, model_dir, plan_dir = out / "bags", out / "model", out / "plan"
    progress = Progress(out / "demo.log")
    answered: dict[str, str] = {}
    asked: list[dict[str, Any]] = []
    executed: tuple[np.ndarray, np.ndarray, str, float] | None = None
    try:
        progress(f"writing to {out}")
        with Launcher(out / "logs", domain_id=domain) as launcher:
            progress(
                f"starting the nodes on ROS_DOMAIN_ID={launcher.domain_id} (logs in {out / 'logs'})"
            )
            views = view_files()
            progress(
                f"to watch: export ROS_DOMAIN_ID={launcher.domain_id} "
                "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, then "
                + (f"rviz2 -d {views['rviz']}" if "rviz" in views else "rviz2")
                + (f" or Foxglove with {views['foxglove']}" if "foxglove" in views else "")
                + "; topics /joint_states, /tf, /robot_description, /plan/path, "
                "/pbd/neighbor_graph, /pbd/question")
            common = {"bag_dir": str(bag_dir), "model_dir": str(model_dir), "seed": seed}
            arm = {"robot": robot, "tool_offset": -1.0 if tool_offset is None
                   else float(tool_offset)}
            launcher.start("sim_wam", {"scenario": scenario, "seed": seed, "speed": SPEED,
                                       **arm})
            launcher.start("recorder", {"bag_dir": str(bag_dir)})
            launcher.start("learner", {**common, **arm})
            launcher.start("planner", {**common, "execute": True})
            launcher.start("teacher_query", common)
            with SpinningNode("pbd_demo", launcher.domain_id) as client:
                s = _Teaching(client, launcher, progress)
                for name in (
                    "/sim_wam/prepare",
                    "/recorder/start",
                    "/learner/learn",
                    "/planner/plan",
                    "/teacher_query/ask",
                ):
                    if not client.triggers.wait_for(name, 60.0):
                        raise PbdError(f"{name} did not come up; see {out / 'logs'}")
                questions = client.inbox(String, f"/{names.QUESTION}")
                scripted = client.inbox(String, "/sim_wam/scripted_answer")
                client.inbox(String, f"/{names.STATUS}", COMMAND_QOS,
                             on_message=lambda m: _report_synthesis(m, progress))
                trajectories = client.inbox(JointTrajectory, convert.PLAN_TRAJECTORY_TOPIC)
                progress(
                    f"teaching the {scenario!r} scenario with the scripted teacher on the "
                    f"{robot} (seed {seed}; demonstrations played at x{SPEED:g} speed)"
                )
                n = _teach(s)
                progress(f"recorded {n} demonstrations in {bag_dir}")
                progress("learning (neighbor graph, occupancy grid, bifurcations) ...")
                progress(s.call("/learner/learn", 600.0))
                while True:
                    seen = len(questions)
                    ok, message = client.call("/teacher_query/ask", 300.0, s.dead)
                    if not ok:
                        if message.startswith("no open question"):
                            progress(message)
                            break
                        raise PbdError(f"/teacher_query/ask: {message}")
                    msg = questions.wait(timeout=10.0, start=seen)
                    if msg is None:
                        raise PbdError("/pbd/question: the question was not published")
                    qd = json.loads(msg.data)
                    asked.append(qd)
                    progress(
                        f"showed question {qd['id']} on the arm: branch a "
                        f"{' '.join(qd['branch_a'])} | branch b {' '.join(qd['branch_b'])}"
                    )
                    choice = _ask_person(qd) if interactive else _scripted_answer(
                        scripted, qd["id"])
                    progress(f"answer to {qd['id']}: {choice}")
                    progress(s.call(f"/teacher_query/{ANSWER_SERVICE[choice]}", 300.0))
                    answered[qd["id"]] = choice
                    if choice == "same":
                        progress(s.call("/sim_wam/continue", 300.0))
                        progress(s.call("/recorder/stop"))
                        progress(s.call("/learner/learn", 600.0))
                progress("the teacher moves the arm back to the start")
                s.call("/sim_wam/go_to_start")
                seen = len(trajectories)
                reply = s.call("/planner/plan", 600.0)
                progress(reply)
                traj = trajectories.wait(timeout=10.0, start=seen)
                if traj is None:
                    raise PbdError("/plan/joint_trajectory: the executed plan was not published")
                _names, Q, T = convert.joint_trajectory_arrays(traj)
                executed = (Q, T, reply, convert.stamp_to_sec(traj.header.stamp))
            codes = launcher.shutdown()
            bad = {k: v for k, v in codes.items() if v != 0}
            progress("nodes shut down cleanly" if not bad else f"nodes exited with {bad}")
        if executed is None:
            raise PbdError("no plan was executed")
        model = TaskModel.load(model_dir)
        Q, T, reply, stamp = executed
        write_plan(plan_dir, stamp=stamp, frame_id=model.robot.base_link,
                   joint_names=model.robot.joint_names, configurations=Q,
                   time_from_start=T, tool_poses=model.robot.tool_poses(Q))
        final = service.executed_plan_metrics(model, Q, T, reply)
        progress(
            f"executed plan ({plan_dir}): {final['poses']} poses, length {final['length']:.3f} "
            f"m, mean curvature {final['curvature_mean']:.2f} 1/m, unsafe poses "
            f"{final['unsafe_poses']}, unsafe segments {final['unsafe_segments']}, "
            f"{'reached' if final['reached_goal'] else 'missed'} the goal "
            f"({final['goal_distance'] * 1000:.1f} mm from a demonstrated end)"
            + "".join(f"; at {b['question']} it follows branch {b['followed_branch']} "
                      f"({', '.join(b['followed_demos'])})" for b in final["branches"])
        )
        progress("writing the report ...")
        report = service.report([str(model_dir)], out / "report")
        (out / "metrics.json").write_text(json.dumps({
            "output": str(out), "domain_id": launcher.domain_id, "scenario": scenario,
            "robot": robot, "seed": seed, "questions": asked, "answers": answered,
            "exit_codes": codes, "final_plan": final, "report": report,
        }, indent=2, default=float))
        progress(
            f"bags in {bag_dir}, model in {model_dir}, report in {out / 'report'}, "
            f"metrics in {out / 'metrics.json'}"
        )
        problems = final_plan_problems(final)
        if bad:
            problems.insert(0, "node(s) exited with a bad status at shutdown: " + ", ".join(
                f"{k} ({v})" for k, v in bad.items()) + f"; see {out / 'logs'}")
        if problems:
            for why in problems:
                progress(f"FAILED: {why}")
            raise PbdError("; ".join(problems))
        progress("the executed plan is safe, reaches the goal and follows the answers")
        return 0
    finally:
        progress.close()
