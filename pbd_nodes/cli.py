"""The ``pbd`` command line (SPEC 6).

Every sub-command is a thin shell over ``pbd_core`` and ``pbd_msgs_py``. Bad
input ends with exit status 2 and one line on stderr naming the file and the
problem; nothing already written is touched before the new result is complete.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NoReturn

from pbd_core.errors import PbdError

EXIT_BAD_INPUT = 2
VECTOR_OPTIONS = ("--start", "--task-frame")
"""Options whose value is a comma-separated list of numbers, often starting with a minus."""


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit status 2)."""

    def error(self, message: str) -> NoReturn:
        # "pbd: <where>: ..." lines are notes; a refusal names its command, or "arguments"
        who = self.prog if " " in self.prog else f"{self.prog} arguments"
        self.exit(EXIT_BAD_INPUT, f"{who}: {message} (see {self.prog} --help)\n")


def _is_number_list(text: str) -> bool:
    """Whether ``text`` is meant as a list of numbers: it is one (``-inf,0``), or it starts
    as a negative number does (``-0.1,...``, ``-.5``), whatever follows: that the rest are
    numbers is the option's to say, so ``-0.1,abc`` is refused for what it is and not as
    a missing value."""
    if len(text) > 1 and text[0] == "-" and (text[1].isdigit() or text[1] == "."):
        return True
    parts = [v for v in text.split(",") if v.strip()]
    try:
        [float(v) for v in parts]
    except ValueError:
        return False
    return bool(parts)


def join_vector_values(argv: Sequence[str], options: Sequence[str] = VECTOR_OPTIONS
                       ) -> list[str]:
    """``--start -0.12,0.3`` as ``--start=-0.12,0.3``: argparse takes a value that starts
    with a minus for an option unless it is attached with ``=``. ``options``: every long
    option of the command line, so that the prefix argparse accepts for a vector option
    (``--task`` for ``--task-frame``) is joined too."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--":
            return out + list(argv[i:])
        if _vector_option(arg, options) and i + 1 < len(argv) and argv[i + 1].startswith("-") \
                and _is_number_list(argv[i + 1]):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def _vector_option(arg: str, options: Sequence[str]) -> bool:
    """Whether ``arg`` names a vector option, whole or as a prefix of only vector options
    (the abbreviation argparse accepts)."""
    if arg in VECTOR_OPTIONS:
        return True
    if not arg.startswith("--") or len(arg) < 3:
        return False
    hits = {o for o in options if o.startswith(arg)}
    return bool(hits) and hits <= set(VECTOR_OPTIONS)


def long_options(parser: argparse.ArgumentParser) -> list[str]:
    """Every ``--option`` of ``parser`` and its subcommands."""
    out: list[str] = []
    for action in parser._actions:
        out.extend(o for o in action.option_strings if o.startswith("--"))
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out.extend(long_options(sub))
    return sorted(set(out))


def _parse_vector(text: str, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise PbdError(f"{what}: expected comma-separated numbers, got {text!r}") from exc
    return values


def add_robot_options(p: argparse.ArgumentParser, *, urdf: bool = True) -> None:
    """``--robot NAME`` or ``--urdf FILE --base-link L --tip-link L`` (+ ``--tool-offset M``)."""
    from pbd_core.robot import ROBOTS

    g = p.add_argument_group("robot")
    g.add_argument("--robot", default=None, choices=list(ROBOTS),
                   help="a named robot (default: the one whose joints the bags hold, else wam)"
                   if urdf else "a named robot (default wam)")
    if urdf:
        g.add_argument("--urdf", metavar="FILE", help="any serial arm: its URDF, with "
                       "--base-link and --tip-link")
        g.add_argument("--base-link", metavar="LINK", help="first link of the arm (--urdf)")
        g.add_argument("--tip-link", metavar="LINK", help="last link of the arm (--urdf)")
    g.add_argument("--tool-offset", type=float, default=None, metavar="M",
                   help="tool point, m along the tip link's z (default: the named robot's; "
                   "0 for --urdf)")


def robot_from_args(args: argparse.Namespace, joint_names: Sequence[str] | None = None) -> Any:
    """The `RobotModel` the robot options name: ``--urdf`` (with its links), ``--robot``, or
    when neither is given the named robot whose joints ``joint_names`` holds (else the
    WAM)."""
    from pbd_core.robot import RobotModel, identify_robot

    urdf = getattr(args, "urdf", None)
    base, tip = getattr(args, "base_link", None), getattr(args, "tip_link", None)
    if urdf:
        if args.robot:
            raise PbdError(f"{urdf}: give --robot or --urdf, not both")
        if not base or not tip:
            raise PbdError(f"{urdf}: --urdf needs --base-link and --tip-link (the links the "
                           "arm's chain runs between)")
        return RobotModel.from_urdf(urdf, base, tip,
                                    tool_offset=0.0 if args.tool_offset is None
                                    else args.tool_offset)
    if base or tip:
        raise PbdError("--base-link and --tip-link go with --urdf FILE")
    name = args.robot or (identify_robot(joint_names) if joint_names else None) or "wam"
    return RobotModel.from_name(name, tool_offset=args.tool_offset)


def cmd_scenario(args: argparse.Namespace) -> int:
    from pbd_core.scenarios import generate
    from pbd_msgs_py.scenario_bags import write_scenario

    scenario = generate(args.name, seed=args.seed, placements=args.placements,
                        max_demos=args.max_demos, robot=robot_from_args(args),
                        teacher=args.teacher, tool_roll=args.tool_roll,
                        workers=os.cpu_count() or 1)
    paths = write_scenario(scenario, Path(args.output), start=time.time())
    print(f"{scenario.name}: {len(paths)} demonstrations written to {args.output}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from pbd_nodes import service

    summary = service.report(args.inputs, Path(args.output), reorder=args.reorder,
                             robot=lambda names: robot_from_args(args, names))
    print(json.dumps(summary, indent=2) if args.json else format_report(summary))
    return 0


def cmd_learn(args: argparse.Namespace) -> int:
    from pbd_core.learner_config import learner_settings
    from pbd_msgs_py.read import expand_bags
    from pbd_nodes import service

    model = service.learn(
        expand_bags(args.bags),
        Path(args.output),
        robot=lambda names: robot_from_args(args, names),
        reorder=args.reorder,
        keep_previous=True,
        **{s.name: getattr(args, s.name) for s in learner_settings()},
    )
    print(format_summary(model.summary()))
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from pbd_nodes import service

    start = _parse_vector(args.start, "--start") if args.start else None
    branches = dict(_parse_branch(b) for b in args.branch or [])
    task_frame = None
    if args.task_frame:
        import numpy as np

        from pbd_core.task_frame import parse_pose

        with np.errstate(over="ignore", invalid="ignore"):  # huge values: refused below
            task_frame = parse_pose(args.task_frame)
    result = service.plan(
        Path(args.model),
        Path(args.output),
        start=start,
        start_from_demo=args.start_from_demo,
        branches=branches,
        seed=args.seed,
        task_frame=task_frame,
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_plan(result))
    return 0


def _parse_branch(text: str) -> tuple[str, str]:
    qid, sep, choice = text.partition("=")
    if not sep or choice not in ("a", "b"):
        raise PbdError(f"--branch {text!r}: expected QID=a or QID=b")
    return qid, choice


def cmd_questions(args: argparse.Namespace) -> int:
    from pbd_nodes import service

    questions = service.questions(Path(args.model))
    if args.json:
        print(json.dumps(questions, indent=2))
    else:
        print(format_questions(questions))
    return 0


def cmd_answer(args: argparse.Namespace) -> int:
    from pbd_nodes import service

    result = service.answer(Path(args.model), args.qid, args.answer, seed=args.seed,
                            replace=args.replace)
    print(result["message"])
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from pbd_msgs_py.recover import recover_bag

    for path in args.bags:
        print(recover_bag(Path(path)))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from pbd_core.scenarios import SCENARIOS
    from pbd_nodes import demo
    from pbd_nodes.launcher import check_domain_id

    if args.scenario not in SCENARIOS:
        raise PbdError(f"--scenario {args.scenario!r}: not one of {', '.join(SCENARIOS)}")
    if args.domain_id is not None:
        try:
            check_domain_id(args.domain_id, "--domain-id")
        except ValueError as exc:
            raise PbdError(str(exc)) from None

    return demo.run(
        Path(args.output), interactive=args.interactive, seed=args.seed, scenario=args.scenario,
        domain_id=args.domain_id, robot=args.robot or "wam", tool_offset=args.tool_offset,
    )


# ---------------------------------------------------------------------- output


def format_summary(summary: Mapping[str, Any]) -> str:
    from pbd_nodes.service import symmetry_text

    lines = [
        f"robot {summary['robot']}, space {summary['space']}, d_u {summary['d_u']:.4g}",
        f"{len(summary['demos'])} demonstrations, {summary['points']} points, "
        f"{summary['inter_links']} inter-trajectory links",
        f"occupancy grid: {summary['grid']}",
    ]
    sym = summary.get("tool_symmetry")
    if sym:
        lines.append(symmetry_text(sym))
    qs = summary["questions"]
    if qs:
        lines.append(f"{len(qs)} question(s):")
        lines.extend(
            f"  {q['id']}: {' '.join(q['branch_a'])} | {' '.join(q['branch_b'])} "
            f"(score {q['score']:.3g})"
            for q in qs
        )
    else:
        lines.append("no questions: the demonstrations follow one strategy")
    return "\n".join(lines)


def _num(v: Any, fmt: str = ".2f") -> str:
    return "n/a" if v is None else format(v, fmt)


def format_plan(result: Mapping[str, Any]) -> str:
    from pbd_nodes.service import alignment_text

    p = result["plan"]
    d = result["demo_mean"]
    return (
        f"plan: {p['points']} poses, {p['duration']:.2f} s, length {p['length']:.3f} m "
        f"(demos {d['length']:.3f}), mean curvature {_num(p['curvature']['mean'])} 1/m "
        f"(demos {_num(d['curvature_mean'])}), unsafe poses {p['unsafe_poses']}, "
        f"{'reached the goal' if p['reached_goal'] else 'stopped: ' + p['stop_reason']}"
        + (f"; {alignment_text(p['aligned_start'])}" if p.get("aligned_start") else "")
        + "\n"
        f"written to {result['plan_bag']}"
    )


def format_questions(qs: Sequence[Mapping[str, Any]]) -> str:
    if not qs:
        return "no questions"
    return "\n".join(
        f"{q['id']} (rank {q['rank']}): a = {' '.join(q['branch_a'])} | "
        f"b = {' '.join(q['branch_b'])}, score {q['score']:.3g}, answer: {q['answer'] or 'open'}"
        for q in qs
    )


def format_report(summary: Mapping[str, Any]) -> str:
    return json.dumps({k: v for k, v in summary.items() if k != "model"}, indent=2, default=float)


def build_parser() -> argparse.ArgumentParser:
    from pbd_core.learner_config import learner_settings

    parser = _Parser(
        prog="pbd", description="Graph-based programming by demonstration for robot arms."
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("scenario", help="write a scripted teacher's demonstrations as bags")
    p.add_argument("name", help="maze, perturbation, loop, splits, artist, gap, bumper, teacher9")
    p.add_argument("-o", "--output", required=True, help="directory for demo_NNN bags")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--placements", type=int, default=None, metavar="N",
                   help="record demo i with the rig at placement i %% N (of the first N rig "
                   "placements) with task-frame detections, as in bags/NAME_rig")
    p.add_argument("--max-demos", type=int, default=None, metavar="N",
                   help="only the first N demos (the same as in the full scenario)")
    add_robot_options(p, urdf=False)
    p.add_argument("--teacher", choices=("expert", "novice"), default="expert",
                   help="teacher profile: steady (expert) or as imperfect as a person (novice)")
    p.add_argument("--tool-roll", choices=("posture", "base", "rig"), default="posture",
                   help="the wand's roll about its axis: left to the arm's posture (as in "
                   "bags/), held in the base frame (not rolled with the rig), or rolled "
                   "with the rig")
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("report", help="plots + JSON metrics of demo bags or of a learned model")
    p.add_argument("inputs", nargs="+", help="demo bags, directories of demo bags, or one MODEL")
    p.add_argument("-o", "--output", required=True, help="output directory")
    p.add_argument("--json", action="store_true", help="print the JSON summary")
    p.add_argument("--reorder", action="store_true",
                   help="sort samples whose stamps go backwards by stamp instead of refusing")
    add_robot_options(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("learn", help="learn a model (neighbor graph, grid, questions) from bags")
    p.add_argument("bags", nargs="+", help="demo bags or directories of demo bags")
    p.add_argument("-o", "--output", required=True, help="model directory to write")
    add_robot_options(p)
    for s in learner_settings():
        p.add_argument(f"--{s.name.replace('_', '-')}", type=s.kind, default=s.default,
                       choices=s.choices, help=s.help)
    p.add_argument("--reorder", action="store_true",
                   help="sort samples whose stamps go backwards by stamp instead of refusing")
    p.set_defaults(func=cmd_learn)

    p = sub.add_parser("plan", help="plan a trajectory with a learned model")
    p.add_argument("model")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--start-from-demo", metavar="NAME",
                       help="start at this demo's start (with --task-frame: that start "
                       "relative to the rig, where the rig is now)")
    start.add_argument("--start", metavar="q1,...,qN",
                       help="start configuration (rad, one value per joint of the robot)")
    p.add_argument("-o", "--output", required=True, help="plan bag directory to write")
    p.add_argument("--branch", action="append", metavar="QID=a|b", help="branch for one plan")
    p.add_argument("--task-frame", metavar="x,y,z,qx,qy,qz,qw",
                   help="where the task frame is now (base frame, m + unit quaternion); "
                   "for models learned with --space task")
    p.add_argument("--json", action="store_true", help="print SPEC 7 metrics as JSON")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("questions", help="list the model's bifurcation questions")
    p.add_argument("model")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_questions)

    p = sub.add_parser("answer", help="answer a bifurcation question")
    p.add_argument("model")
    p.add_argument("qid")
    p.add_argument("answer", choices=["a", "b", "none", "same"])
    p.add_argument("--replace", action="store_true",
                   help="change the answer of a question already answered")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_answer)

    p = sub.add_parser(
        "recover", help="rebuild bags whose recorder died (like ros2 bag reindex)"
    )
    p.add_argument("bags", nargs="+", help="rosbag2 directories")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser(
        "evaluate",
        help="tables and plots against the thesis and baselines (pip install .[bench])",
        add_help=False,
    )
    p.add_argument("rest", nargs=argparse.REMAINDER, help="--all | --scenario NAME, -o DIR")

    p = sub.add_parser("demo", help="the whole teaching loop on the simulated arm")
    p.add_argument("-o", "--output", default="pbd_demo_out", help="output directory")
    p.add_argument("--scenario", default="artist")
    p.add_argument("--interactive", action="store_true", help="answer the question yourself")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--domain-id", type=int, default=None,
                   help="ROS_DOMAIN_ID of the suite (default: $ROS_DOMAIN_ID, so you can watch "
                        "it from your shell; else $PBD_DOMAIN_ID, else one derived from the "
                        "process id)")
    add_robot_options(p, urdf=False)
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["evaluate"]:
        # the evaluation has its own argument parser (and its own --help)
        from pbd_eval.evaluate import main as evaluate_main

        return int(evaluate_main(argv[1:]))
    parser = build_parser()
    args = parser.parse_args(join_vector_values(argv, long_options(parser)))
    try:
        return int(args.func(args))
    except (PbdError, OSError) as exc:
        text = " ".join(str(exc).splitlines())  # one line, whatever a file name holds
        print(f"pbd {args.command}: {text}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
