"""``navstack goal X,Y[,YAW] [--wait]`` and ``navstack cancel``: goals for a running stack.

A goal is a ``Goal`` on ``<ns>/goal`` with a fresh ``goal_id`` (milliseconds since the epoch, like
the Go2 adapter's, so tools never reuse one), read by the mapper and the planner of any profile:
the live sim of ``navstack up --profile sim`` or a robot. With ``--wait`` the tool follows
``<ns>/odom/pose`` and exits 0 once the robot is within the tolerance; 1 when the stack stalls (no
pose), makes no progress, the sim reports a collision, or another goal or a cancel replaces this one.
A cancel is a ``Goal`` with ``cancel`` set: the planner drops its goal and publishes no path, so the
MPC and the tracker stop the robot; the tool waits until the robot stands still.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import TypeVar

import zenoh

from navstack.errors import NoStackError, UsageError
from navstack.stack import client_session
from shared.schemas import Goal, Header, Health, Message, MessageError, PathMsg, Pose2D, StackKeys, decode, encode

M = TypeVar("M", bound=Message)

LISTENER_TIMEOUT_S = 3.0  # wait this long for the stack's goal subscribers
PROGRESS_M = 0.1  # the distance left must shrink by this much per --progress-timeout
STOPPED_SPEED = 0.05  # [m/s, rad/s] a robot slower than this stands still
CANCEL_TIMEOUT_S = 5.0
PROGRESS_PERIOD_S = 1.0


def _keys(args: argparse.Namespace) -> StackKeys:
    try:
        return StackKeys(args.namespace)
    except ValueError as error:
        raise UsageError(str(error)) from None


def _matching(publisher: zenoh.Publisher) -> bool:
    """Whether a subscriber listens (zenoh's stubs say bool; it returns a MatchingStatus)."""
    status = publisher.matching_status
    return bool(getattr(status, "matching", status))


def publish_goal(session: zenoh.Session, keys: StackKeys, goal: Goal) -> None:
    """Put ``goal`` once the stack listens on its key (NoStackError when nothing does)."""
    publisher = session.declare_publisher(keys.goal)
    deadline = time.monotonic() + LISTENER_TIMEOUT_S
    while not _matching(publisher):
        if time.monotonic() > deadline:
            raise NoStackError(f"nothing subscribes to {keys.goal}: is the stack up under {keys.namespace}/?")
        time.sleep(0.05)
    publisher.put(encode(goal))
    publisher.undeclare()


def new_goal(x: float, y: float, tolerance_m: float, yaw: float | None = None, cancel: bool = False) -> Goal:
    return Goal(
        header=Header(stamp=time.time(), frame_id="map"),
        goal_id=time.time_ns() // 1_000_000,
        x=x,
        y=y,
        yaw=yaw,
        tolerance_m=tolerance_m,
        cancel=cancel,
    )


class Follower:
    """The newest pose, path reason, goal and sim collision count, fed by Zenoh callbacks."""

    def __init__(self, session: zenoh.Session, keys: StackKeys) -> None:
        self._lock = threading.Lock()
        self.pose: Pose2D | None = None
        self.pose_at = time.monotonic()
        self.path_reason = ""
        self.goal: Goal | None = None
        self.collisions: int | None = None
        self._subscribers = [
            session.declare_subscriber(keys.pose, self._on(Pose2D, self._pose)),
            session.declare_subscriber(keys.path, self._on(PathMsg, self._path)),
            session.declare_subscriber(keys.goal, self._on(Goal, self._goal)),
            session.declare_subscriber(keys.health("sim"), self._on(Health, self._sim)),
        ]

    def _on(self, model: type[M], apply: Callable[[M], None]) -> Callable[[zenoh.Sample], None]:
        def handle(sample: zenoh.Sample) -> None:
            try:
                message = decode(sample.payload.to_bytes(), model, str(sample.key_expr))
            except MessageError:
                return
            with self._lock:
                apply(message)

        return handle

    def _pose(self, pose: Pose2D) -> None:
        self.pose, self.pose_at = pose, time.monotonic()

    def _path(self, path: PathMsg) -> None:
        self.path_reason = path.reason if path.source == "none" else ""

    def _goal(self, goal: Goal) -> None:
        self.goal = goal

    def _sim(self, health: Health) -> None:
        self.collisions = health.counts.get("collisions", 0)

    def snapshot(self) -> tuple[Pose2D | None, float, str, Goal | None, int | None]:
        with self._lock:
            return self.pose, time.monotonic() - self.pose_at, self.path_reason, self.goal, self.collisions


def _show(text: str, interactive: bool, final: bool = False) -> None:
    if interactive:
        print(f"\r\033[K{text}", end="\n" if final else "", file=sys.stderr, flush=True)
    else:
        print(text, file=sys.stderr, flush=True)


def wait_for_goal(follower: Follower, goal: Goal, stall_s: float, progress_s: float) -> tuple[bool, str]:
    """Follow the robot until ``goal`` is reached (True) or fails (False, why)."""
    interactive = sys.stderr.isatty()
    started = time.monotonic()
    best = math.inf
    best_at = started
    collisions0: int | None = None
    next_line = started
    while True:
        time.sleep(0.05)
        pose, pose_age, reason, latest, collisions = follower.snapshot()
        now = time.monotonic()
        if latest is not None and latest.goal_id != goal.goal_id:
            return False, "goal cancelled" if latest.cancel else f"replaced by goal {latest.goal_id}"
        if pose_age > stall_s:
            return False, f"stack stalled: no pose for {pose_age:.1f} s"
        if collisions is not None:
            collisions0 = collisions if collisions0 is None else collisions0
            if collisions > collisions0:
                return False, "collision (sim)"
        if pose is None:
            continue
        distance = math.hypot(goal.x - pose.x, goal.y - pose.y)
        if distance <= goal.tolerance_m:
            return True, f"reached ({goal.x:.2f}, {goal.y:.2f}) in {now - started:.1f} s"
        if distance < best - PROGRESS_M:
            best, best_at = distance, now
        if now - best_at > progress_s:
            why = f"; planner: {reason}" if reason else ""
            return False, f"no progress for {progress_s:.0f} s, {distance:.2f} m left{why}"
        if now >= next_line:
            next_line = now + (0.2 if interactive else PROGRESS_PERIOD_S)
            speed = math.hypot(pose.vx, pose.vy)
            note = f"  planner: {reason}" if reason else ""
            _show(f"distance left {distance:6.2f} m  speed {speed:4.2f} m/s  {now - started:5.1f} s{note}", interactive)


def goal(args: argparse.Namespace) -> int:
    keys = _keys(args)
    x, y, *rest = args.pose
    message = new_goal(x, y, args.tolerance, rest[0] if rest else None)
    session = client_session(args.zenoh_connect, args.zenoh_config)
    try:
        follower = Follower(session, keys) if args.wait else None
        publish_goal(session, keys, message)
        print(f"goal {message.goal_id}: ({x:.2f}, {y:.2f}) sent to {keys.goal}", flush=True)
        if follower is None:
            return 0
        reached, why = wait_for_goal(follower, message, args.stall_timeout, args.progress_timeout)
        _show(why if reached else f"failed: {why}", sys.stderr.isatty(), final=True)
        return 0 if reached else 1
    finally:
        session.close()


def cancel(args: argparse.Namespace) -> int:
    keys = _keys(args)
    session = client_session(args.zenoh_connect, args.zenoh_config)
    try:
        follower = Follower(session, keys)
        publish_goal(session, keys, new_goal(0.0, 0.0, 0.5, cancel=True))
        deadline = time.monotonic() + CANCEL_TIMEOUT_S
        while time.monotonic() < deadline:
            time.sleep(0.1)
            pose, pose_age, *_ = follower.snapshot()
            if (
                pose is not None
                and pose_age < 1.0
                and max(math.hypot(pose.vx, pose.vy), abs(pose.omega)) < STOPPED_SPEED
            ):
                print(f"goal cancelled; robot stopped at ({pose.x:.2f}, {pose.y:.2f})", flush=True)
                return 0
        print(f"goal cancelled, but the robot did not stop within {CANCEL_TIMEOUT_S:.0f} s", file=sys.stderr)
        return 1
    finally:
        session.close()
