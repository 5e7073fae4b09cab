"""Driving a launched node suite from a test: one client, torn down with the nodes."""

from __future__ import annotations

import contextlib
import json
import re
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, TypeVar

import numpy as np
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from pbd_msgs_py import convert
from pbd_nodes.arm import SPEED_BASELINE
from pbd_nodes.clients import SpinningNode

T = TypeVar("T")

PROBE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
"""A test's own look at a topic: best effort and volatile, so it matches any publisher."""


@contextlib.contextmanager
def driving(launcher: Any, name: str, services: Sequence[str], timeout: float = 60.0,
            threads: int = 4) -> Iterator[SpinningNode]:
    """A client node on ``launcher``'s domain (`SpinningNode` with ``threads``), yielded
    once every one of ``services`` answers; afterwards the client closes, the nodes shut
    down and each must exit 0."""
    client = SpinningNode(name, launcher.domain_id, threads=threads)
    try:
        for service in services:
            assert client.triggers.wait_for(service, timeout), service
        yield client
    finally:
        client.close()
        codes = launcher.shutdown()
        assert all(c == 0 for c in codes.values()), codes


def call_when_fresh(client: SpinningNode, service: str, timeout: float = 60.0,
                    within: float = 30.0) -> tuple[bool, str]:
    """Call the trigger ``service`` until its node no longer refuses for want of fresh
    ``/joint_states`` (a just-started node sees the arm's stream a moment after its
    services answer), for at most ``within`` s; the last reply."""
    deadline = time.monotonic() + within
    while True:
        ok, msg = client.call(service, timeout)
        if ok or "/joint_states" not in msg or time.monotonic() > deadline:
            return ok, msg
        time.sleep(0.2)


def move_arm(client: SpinningNode, names: Sequence[str], q: np.ndarray,
             duration: float = 1.0) -> None:
    """Move the simulated arm to ``q`` with a ``/wam/command`` (one point, ``duration``
    s away) and wait until ``/wam/status`` reports it done."""
    from std_msgs.msg import String
    from trajectory_msgs.msg import JointTrajectory

    from pbd_nodes.qos import COMMAND_QOS

    status = client.inbox(String, "/wam/status", COMMAND_QOS)
    pub = client.node.create_publisher(JointTrajectory, "/wam/command", COMMAND_QOS)
    deadline = time.monotonic() + 10
    while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert pub.get_subscription_count() > 0, "sim_wam does not subscribe to /wam/command"
    traj = convert.joint_trajectory(tuple(names), np.asarray(q, dtype=float)[None, :],
                                    [duration], stamp=time.time(), flavor="rclpy")
    ident = str(traj.header.stamp.sec * 1_000_000_000 + traj.header.stamp.nanosec)
    pub.publish(traj)
    done = status.wait(lambda m: json.loads(m.data)["id"] == ident
                       and json.loads(m.data)["event"] == "done", timeout=20 + duration)
    assert done is not None, "sim_wam did not report the move done"


def wait_until(predicate: Callable[[], T], timeout: float, what: str,
               period: float = 0.05) -> T:
    """Call ``predicate`` every ``period`` s until it returns a true value, and return that
    value; after ``timeout`` s an AssertionError saying ``what`` did not happen."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what} (waited {timeout:g} s)")
        time.sleep(period)


def _receives(offered: QoSProfile, requested: QoSProfile) -> bool:
    """Whether a reader requesting ``requested`` can match a writer offering ``offered``."""
    return not ((requested.reliability == ReliabilityPolicy.RELIABLE
                 and offered.reliability == ReliabilityPolicy.BEST_EFFORT)
                or (requested.durability == DurabilityPolicy.TRANSIENT_LOCAL
                    and offered.durability == DurabilityPolicy.VOLATILE))


def wait_matched(client: SpinningNode, pub: Any, timeout: float = 10.0,
                 ready: Callable[[list[Any]], bool] | None = None, what: str = "") -> None:
    """Wait until ``pub`` (a publisher of ``client``) has matched every subscription to its
    topic, in ``client``'s view of the ROS graph, whose QoS can receive what it offers (at
    least one), and ``ready`` (given that topic's subscription infos) holds."""
    def matched() -> bool:
        infos = client.node.get_subscriptions_info_by_topic(pub.topic_name)
        readers = [i for i in infos if _receives(pub.qos_profile, i.qos_profile)]
        return (bool(readers) and pub.get_subscription_count() >= len(readers)
                and (ready is None or ready(infos)))

    wait_until(matched, timeout, what or f"the subscriptions to {pub.topic_name} did not "
               "all match the test's publisher")


def _stamp_ns(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def wait_streaming(client: SpinningNode, pub: Any, span: float = 0.0,
                   timeout: float = 10.0) -> None:
    """Wait until the stream ``pub`` is publishing (messages with a header stamped by the
    system clock) reaches every subscription to its topic: ``pub`` has matched each one
    (`wait_matched`), and a probe subscription of ``client`` received messages stamped
    after that, spanning ``span`` s."""
    seen: list[int] = []
    probe = client.node.create_subscription(pub.msg_type, pub.topic_name,
                                            lambda m: seen.append(_stamp_ns(m)), PROBE_QOS)
    try:
        wait_matched(client, pub, timeout)
        since = time.time_ns()

        def spanned() -> bool:
            after = [s for s in list(seen) if s >= since]
            return bool(after) and after[-1] - after[0] >= span * 1e9

        wait_until(spanned, timeout, f"the test's {pub.topic_name} stream did not reach a "
                   "subscriber" + (f" for {span:g} s" if span else ""))
    finally:
        client.node.destroy_subscription(probe)


def wait_at_rest(client: SpinningNode, hold: float = SPEED_BASELINE, timeout: float = 10.0,
                 topic: str = "/joint_states") -> None:
    """Wait until ``topic`` has shown the arm at one position for ``hold`` s of header
    stamps: by default the baseline of the speed a node measures before it moves the arm
    (`pbd_nodes.arm.SPEED_BASELINE`), which then reads zero."""
    from sensor_msgs.msg import JointState

    run: list[Any] = [None, 0, 0]  # position, stamp of its first and of its newest message

    def on_state(msg: JointState) -> None:
        position, stamp = tuple(msg.position), _stamp_ns(msg)
        if position != run[0]:
            run[:] = [position, stamp, stamp]
        else:
            run[2] = stamp

    sub = client.node.create_subscription(JointState, topic, on_state, PROBE_QOS)
    try:
        wait_until(lambda: run[0] is not None and run[2] - run[1] >= hold * 1e9, timeout,
                   f"{topic} did not show the arm at rest for {hold:g} s")
    finally:
        client.node.destroy_subscription(sub)


def recorded_so_far(reply: str) -> int:
    """The messages the recorder holds, from its answer to ``/recorder/start`` while it
    records ("already recording demo_NNN (N messages so far); ..."); -1 for any other."""
    found = re.search(r"already recording \S+ \((\d+) messages so far\)", reply)
    return int(found.group(1)) if found else -1
