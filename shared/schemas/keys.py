"""Key-expression layout of the bus: every key of a stack instance lives under ``<namespace>/``.

Many sim+stack instances (tuning-farm slots) share one Zenoh network; their namespaces keep
them apart. Farm keys live under ``farm/`` (shared by all instances). A robot's own ROS 2 topics
arrive through zenoh-bridge-ros2dds on keys of their own (``ros_key``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

DEFAULT_NAMESPACE = "nav"
SERVICES = ("sim", "odom_bridge", "mapper", "planner", "mpc", "tracker", "monitor")
STACK_SERVICES = SERVICES[1:]  # the services a lock-step sim waits for
_SEGMENT = re.compile(r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")


def check_namespace(namespace: str) -> str:
    """A namespace is one or more plain key segments (no wildcards, no leading slash)."""
    if not _SEGMENT.match(namespace):
        raise ValueError(f"bad namespace {namespace!r}: use letters, digits, '_', '-' and '/' between segments")
    return namespace


@dataclass(frozen=True)
class StackKeys:
    """Every key one stack instance uses."""

    namespace: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        check_namespace(self.namespace)

    def _key(self, suffix: str) -> str:
        return f"{self.namespace}/{suffix}"

    @property
    def cloud(self) -> str:
        return self._key("sensors/cloud")

    @property
    def odom_raw(self) -> str:
        return self._key("odom/raw")

    @property
    def pose(self) -> str:
        return self._key("odom/pose")

    @property
    def grid(self) -> str:
        return self._key("map/grid")

    @property
    def graph(self) -> str:
        return self._key("map/graph")

    @property
    def goal(self) -> str:
        return self._key("goal")

    @property
    def path(self) -> str:
        return self._key("plan/path")

    @property
    def recovery(self) -> str:
        """RecoveryEvent: a recovery behaviour started (counted in the episode's result)."""
        return self._key("plan/recovery")

    @property
    def plan(self) -> str:
        return self._key("control/plan")

    @property
    def cmd_raw(self) -> str:
        """The tracker's command, before the collision monitor has checked it."""
        return self._key("control/cmd_raw")

    @property
    def cmd_vel(self) -> str:
        return self._key("control/cmd_vel")

    @property
    def clock(self) -> str:
        return self._key("sim/clock")

    @property
    def episode_start(self) -> str:
        return self._key("sim/episode")

    def ready(self, service: str) -> str:
        return self._key(f"sim/ready/{service}")

    @property
    def ready_all(self) -> str:
        return self._key("sim/ready/*")

    @property
    def episode_run(self) -> str:
        """Queryable of the sim: an EpisodeRequest in, an EpisodeResult out."""
        return self._key("sim/run")

    @property
    def episode_result(self) -> str:
        return self._key("sim/result")

    def latched(self, name: str, service: str) -> str:
        """Queryable of ``service`` answering with the newest message of its input ``name``."""
        return self._key(f"latched/{name}/{service}")

    def latched_all(self, name: str) -> str:
        return self._key(f"latched/{name}/*")

    def alive(self, service: str) -> str:
        return self._key(f"alive/{service}")

    @property
    def alive_all(self) -> str:
        return self._key("alive/*")

    @property
    def supervisor(self) -> str:
        """Queryable of ``navstack up``/``run``: the SupervisorStatus of the instance's processes."""
        return self._key("supervisor")

    def health(self, service: str) -> str:
        return self._key(f"health/{service}")

    @property
    def health_all(self) -> str:
        return self._key("health/*")


FARM_WORKERS = "farm/workers"


def farm_slot_jobs(worker_id: str, slot: int) -> str:
    """Queryable of one worker slot: a TuningJob in, a JobResult out."""
    return f"farm/jobs/{check_namespace(worker_id)}/{slot}"


# ROS 2 names as zenoh-bridge-ros2dds carries them for a Go2 (deploy/go2/): Zenoh keys are the
# ROS 2 names without the leading "/", under the bridge's own namespace (see ``ros_key``).
CLOUD_KEY = "utlidar/cloud"
ODOM_KEY = "utlidar/robot_odom"
GOAL_KEY = "goal_pose"
CMD_VEL_KEY = "cmd_vel"
SPORT_KEY = "api/sport/request"


def ros_key(ros_namespace: str, name: str) -> str:
    """Zenoh key of a ROS 2 name as zenoh-bridge-ros2dds maps it (``/bot1`` + ``cmd_vel`` -> ``bot1/cmd_vel``)."""
    prefix = ros_namespace.strip("/")
    key = f"{prefix}/{name.strip('/')}" if prefix else name.strip("/")
    try:
        return check_namespace(key)
    except ValueError:
        raise ValueError(f"bad ROS key {key!r} (namespace {ros_namespace!r}, name {name!r})") from None
