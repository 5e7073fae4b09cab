"""Which messages of a joint-state topic make a demonstration, and which are skipped: the
skip-and-repair policy of the bag reader (`pbd_msgs_py.read`), one pure function
(`select_samples`) from the messages' names, positions and stamps to the samples kept
and a note on each kind of message left out (SPEC 6: nothing recorded is dropped
silently)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pbd_core.demonstration import SKIP_RUN, SKIP_SHARE, longest_run
from pbd_core.errors import DemonstrationError

SKIP_KINDS = {
    "length": "whose names and positions differ in length",
    "missing": "lacking some of the demo's joints",
    "nonfinite": "with NaN or infinite positions",
    "stamp": "whose stamp is out of order with both neighbours",
}
"""The kinds of unusable message `select_samples` skips, in words."""
MAIN_SET_SHARE = 0.1
"""Share of a topic's messages a joint-name set needs to be taken as the demo's joints."""


def default_joints(msg_names: Sequence[tuple[str, ...]]) -> tuple[str, ...]:
    """The demo's joints when none are asked for: of the joint-name sets in at least
    `MAIN_SET_SHARE` of the messages, the largest (ties: the more frequent, then the
    earlier), in the order of its first message. A gripper publishing its own joints on
    the topic, even faster than the arm, does not become the demo; a few stray messages
    with other names cannot either."""
    by_tuple: dict[tuple[str, ...], list[int]] = {}
    for k, names in enumerate(msg_names):
        by_tuple.setdefault(names, [k, 0])[1] += 1
    count: dict[frozenset[str], int] = {}
    first: dict[frozenset[str], int] = {}
    for names, (k, c) in by_tuple.items():
        key = frozenset(names)
        count[key] = count.get(key, 0) + c
        first[key] = min(first.get(key, k), k)
    total = len(msg_names)
    main = [key for key in count if count[key] >= MAIN_SET_SHARE * total] or list(count)
    best = max(main, key=lambda key: (len(key), count[key], -first[key]))
    return tuple(str(x) for x in msg_names[first[best]])


def stray_stamps(t: np.ndarray) -> np.ndarray:
    """Indices of lone stamps out of order: dropping each one alone makes its neighbourhood
    increasing again (a sample stamped too early or too late). Larger disorder is left to
    :meth:`Demonstration.from_samples` (an error, or a sort with ``reorder``)."""
    out: list[int] = []
    n = t.size

    def fits(k: int) -> bool:  # dropping sample k alone leaves its neighbours in order
        return k - 1 < 0 or k + 1 >= n or t[k - 1] <= t[k + 1]

    def off(k: int) -> float:  # how far sample k lies from its neighbours' midpoint
        lo, hi = t[max(k - 1, 0)], t[min(k + 1, n - 1)]
        return float(abs(t[k] - 0.5 * (lo + hi)))

    for i in np.flatnonzero(np.diff(t) < 0) + 1:
        i = int(i)
        if out and i - 1 <= out[-1] + 1:
            continue  # next to a sample already dropped: not a lone one
        options = [k for k in (i, i - 1) if fits(k)]
        if options:
            out.append(max(options, key=off))
    return np.asarray(out, dtype=np.intp)


def ns_to_seconds(ns: np.ndarray) -> np.ndarray:
    """Integer nanoseconds as float seconds (the split keeps the sub-microsecond part)."""
    sec, rest = np.divmod(np.asarray(ns, dtype=np.int64), 1_000_000_000)
    return sec.astype(np.float64) + rest.astype(np.float64) * 1e-9


@dataclass(frozen=True)
class Samples:
    """What `select_samples` keeps of a topic's messages."""

    joint_names: tuple[str, ...]
    stamps: np.ndarray
    """(N,) s: the header stamps, or the receive times when every header stamp is zero."""
    positions: np.ndarray
    """(N, J) rad, columns follow ``joint_names``."""
    notes: tuple[str, ...]
    """What was skipped or used instead, in words."""


def select_samples(
    msg_names: Sequence[tuple[str, ...]],
    positions: Sequence[np.ndarray],
    header_ns: np.ndarray,
    received_ns: np.ndarray,
    *,
    topic: str,
    joint_names: Sequence[str] | None = None,
    reorder: bool = False,
) -> Samples:
    """The skip-and-repair policy of a recorded joint-state topic: which messages make the
    demonstration (pure; `pbd_msgs_py.read.read_demonstration` decodes the bag for it).

    Message ``k`` has joint names ``msg_names[k]``, positions ``positions[k]``, header
    stamp ``header_ns[k]`` and receive time ``received_ns[k]``. Joints are mapped by name;
    ``joint_names`` selects and orders them (default: `default_joints`). Messages carrying
    none of these joints (another publisher on the topic) are ignored; isolated unusable
    ones (names and positions of different lengths, joints missing, NaN/inf, a lone stamp
    out of order; the last only without ``reorder``) are skipped, each kind noted with
    its count and first message index. More than `SKIP_SHARE` of them, a run longer than
    `SKIP_RUN`, or fewer than 2 usable messages is a `DemonstrationError` naming the first
    bad message.
    """
    n = len(msg_names)
    if not n:
        raise DemonstrationError(f"empty bag: 0 messages on {topic}")
    names = (tuple(str(x) for x in joint_names) if joint_names is not None
             else default_joints(msg_names))
    if not names:
        raise DemonstrationError(f"the {topic} messages list no joints")
    wanted = set(names)
    Q = np.full((n, len(names)), np.nan)
    header = np.asarray(header_ns, dtype=np.int64).copy()
    received = np.asarray(received_ns, dtype=np.int64)
    bad: dict[str, list[int]] = {}
    first_problem: dict[str, str] = {}
    foreign: list[int] = []
    cache: dict[tuple[str, ...], np.ndarray | list[str]] = {}
    notes: list[str] = []

    def flag(kind: str, k: int, problem: str) -> None:
        bad.setdefault(kind, []).append(k)
        first_problem.setdefault(kind, problem)

    for k, mn in enumerate(msg_names):
        cols = cache.get(mn)
        if cols is None:
            index = {name: i for i, name in enumerate(mn)}
            missing = [name for name in names if name not in index]
            cols = missing or np.array([index[name] for name in names], dtype=np.intp)
            cache[mn] = cols
        if isinstance(cols, list):
            if wanted.isdisjoint(mn):
                foreign.append(k)  # another publisher on the topic (fingers, a tool)
                continue
            which = "required" if joint_names is not None else "demo"
            flag("missing", k, f"{which} joint(s) missing from {topic} message {k}: "
                 f"{', '.join(cols)} (message has {', '.join(mn) or 'none'})")
            continue
        position = np.asarray(positions[k], dtype=np.float64).reshape(-1)
        if position.size != len(mn):
            flag("length", k, f"{topic} message {k} has {len(mn)} joint name(s) but "
                 f"{position.size} position(s)")
            continue
        Q[k] = position[cols]
    usable = np.ones(n, dtype=bool)
    usable[foreign] = False
    for ks in bad.values():
        usable[ks] = False
    nonfinite = usable & ~np.isfinite(Q).all(axis=1)
    if nonfinite.any():
        ks = np.flatnonzero(nonfinite)
        k = int(ks[0])
        j = int(np.flatnonzero(~np.isfinite(Q[k]))[0])
        bad["nonfinite"] = [int(i) for i in ks]
        first_problem["nonfinite"] = f"joint {names[j]} is {Q[k, j]} in {topic} message {k}"
        usable &= ~nonfinite
    total = n - len(foreign)
    if foreign:
        notes.append(f"ignored {len(foreign)} {topic} message(s) carrying none of the demo's "
                     f"joints (another publisher; first: message {foreign[0]})")
    if not total:
        raise DemonstrationError(f"no {topic} message carries the joints {', '.join(names)}")
    n_bad = sum(len(ks) for ks in bad.values())
    allowed = max(1, int(SKIP_SHARE * total))
    own = np.ones(n, dtype=bool)
    own[foreign] = False
    run = longest_run(~usable[own], received[own] * 1e-9)
    if n_bad and (n_bad > allowed or run > SKIP_RUN or int(usable.sum()) < 2):
        kind = min(bad, key=lambda kd: bad[kd][0])
        why = f"{n_bad} of {total} {topic} message(s) unusable"
        limit = (f"more than the {SKIP_SHARE:.0%} (at least 1) of isolated bad messages that "
                 "are skipped" if n_bad > allowed else
                 f"a run of them lasts {run:.3f} s > {SKIP_RUN:g} s" if run > SKIP_RUN else
                 f"{int(usable.sum())} usable message(s) left; a demonstration needs at least 2")
        raise DemonstrationError(f"{first_problem[kind]} ({why}: {limit})")
    if not reorder:
        stray = stray_stamps(np.where(np.all(header[usable] == 0), received[usable],
                                      header[usable]))
        if stray.size and n_bad + stray.size <= allowed:
            ks = np.flatnonzero(usable)[stray]
            bad["stamp"] = [int(k) for k in ks]
            usable[ks] = False
    for kind, ks in bad.items():
        notes.append(f"skipped {len(ks)} {topic} message(s) {SKIP_KINDS[kind]} "
                     f"(first: message {ks[0]})")
    Q, header, received = Q[usable], header[usable], received[usable]
    if np.all(header == 0):
        stamps = ns_to_seconds(received)
        notes.append("header stamps are all zero; used the receive timestamps")
    else:
        stamps = ns_to_seconds(header)
    return Samples(names, stamps, Q, tuple(notes))
