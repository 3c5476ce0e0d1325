"""The Go2 deployment configs: valid Zenoh JSON5, matching endpoints, exact allow lists.

No JSON5 package is installed; ``zenoh.Config.from_file`` is a real JSON5 reader and also
validates the Zenoh part of each file against eclipse-zenoh's own schema (unknown keys
are errors); the free-form ``plugins`` section is read back as JSON.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import zenoh

from shared.runtime.zenoh_config import session_config

GO2 = Path(__file__).resolve().parents[1] / "deploy" / "go2"
BRIDGE = GO2 / "zenoh-bridge-ros2dds.json5"
ROUTER = GO2 / "stack-router.json5"


def load(path: Path) -> zenoh.Config:
    return zenoh.Config.from_file(str(path))


def get(conf: zenoh.Config, key: str):
    return json.loads(conf.get_json(key))


@pytest.fixture(scope="module")
def ros2dds() -> dict:
    return get(load(BRIDGE), "plugins/ros2dds")


def admitted(regexes: list[str], name: str) -> bool:
    """The bridge's rule: a name is routed if it fully matches one regex of its kind.

    The regexes carry their own anchors, so a plain search must agree with a full match.
    """
    full = any(re.fullmatch(r, name) for r in regexes)
    assert full == any(re.search(r, name) for r in regexes), name
    return full


INTENDED = {
    "publishers": {"/utlidar/cloud", "/utlidar/robot_odom", "/goal_pose"},
    "subscribers": {"/cmd_vel", "/api/sport/request"},
}
OTHERS = [
    "/sportmodestate",
    "/lf/sportmodestate",
    "/utlidar/imu",
    "/rosout",
    "/tf",
    "/tf_static",
    "/lowstate",
    "/utlidar/cloud_deskewed",
    "/utlidar/cloud/raw",
    "/bot1/utlidar/cloud",
    "utlidar/cloud",
    "/utlidar/robot_odom_extra",
    "/cmd_vel_nav",
    "/bot1/cmd_vel",
    "/goal_pose/feedback",
    "/api/sport/response",
    "/api/sport/request2",
    "/parameter_events",
    "",
]


@pytest.mark.parametrize("kind", ["publishers", "subscribers"])
def test_allow_lists_admit_exactly_the_intended_topics(ros2dds: dict, kind: str) -> None:
    regexes = ros2dds["allow"][kind]
    for name in INTENDED[kind]:
        assert admitted(regexes, name), name
    other_kind = set().union(*INTENDED.values()) - INTENDED[kind]
    for name in [*OTHERS, *other_kind]:
        assert not admitted(regexes, name), name


def test_no_services_actions_or_deny_list(ros2dds: dict) -> None:
    allow = ros2dds["allow"]
    assert set(allow) == {
        "publishers",
        "subscribers",
        "service_servers",
        "service_clients",
        "action_servers",
        "action_clients",
    }
    assert all(allow[k] == [] for k in allow if k not in INTENDED)
    assert "deny" not in ros2dds


def test_cloud_rate_cap_and_priorities(ros2dds: dict) -> None:
    (entry,) = ros2dds["pub_max_frequencies"]
    regex, hz = entry.rsplit("=", 1)
    assert admitted([regex], "/utlidar/cloud") and float(hz) == 10.0
    priorities = {}
    for entry in ros2dds["pub_priorities"]:
        match = re.fullmatch(r"(.+)=([1-7])(:express)?", entry)
        assert match, entry
        priorities[match[1]] = int(match[2])
    odom = next(p for r, p in priorities.items() if admitted([r], "/utlidar/robot_odom"))
    cloud = next(p for r, p in priorities.items() if admitted([r], "/utlidar/cloud"))
    assert odom < cloud  # 1 is the highest priority


def test_bridge_connects_to_the_stack_router() -> None:
    bridge, router = load(BRIDGE), load(ROUTER)
    assert get(bridge, "mode") == "client" and get(router, "mode") == "router"
    for conf in (bridge, router):
        assert get(conf, "scouting/multicast/enabled") is False
    (router_listen,) = get(router, "listen/endpoints")
    assert router_listen == "tcp/0.0.0.0:7447"
    (connect,) = get(bridge, "connect/endpoints")
    assert re.fullmatch(r"tls/\d+\.\d+\.\d+\.\d+:7447", connect)
    # a client listens on nothing: no Zenoh program on the robot network reaches the robot through it
    assert get(bridge, "listen/endpoints") == []
    assert get(bridge, "transport/auth/usrpwd/user") == "bridge"
    assert get(router, "plugins") == {}


def test_bridge_queues_are_the_stack_sessions_queues() -> None:
    key = "transport/link/tx/queue/size"
    assert get(load(BRIDGE), key) == get(session_config("client"), key)
