"""Who may publish what on a stack's router: the Zenoh access control of one stack instance.

Every process logs in to the router with its own identity (a Zenoh user/password made by
``deploy/farm/make-secrets.sh``), and the router admits a publication only from the identities that
produce that key: only the collision monitor commands the robot (the tracker feeds it), the planner and the
mpc publish the path and the plan, only the sim or the bridge's identity publishes sensor data,
only the named clients (the goal tool, Foxglove) and the sources of goals publish goals. Queries
are limited the same way (``servers``, ``askers``): only the sim answers ``sim/run`` and only
``navstack`` asks it (an episode carries its params: a goal tool that could ask for one raised the
limits to 6 m/s), and only a service that holds a latched input answers for it on its own key
(any login could serve a forged goal that a restarting planner took). Anyone may subscribe; a
process may put its own health and hold its own liveliness token. Everything else is refused
(``default_permission: "deny"``), and a client without valid credentials cannot connect at all.

On a robot (``robot=True``) there is no sim: the ``sim`` identity gets no publishing role, so no
login can publish an ``EpisodeStart``, odometry or clouds in its place.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from shared.schemas.keys import check_namespace

# One identity per process: the stack's services (their process names), then its outside clients.
SERVICE_IDENTITIES = ("sim", "odom_bridge", "mapper", "planner", "mpc", "tracker", "monitor", "ros2_adapter")
CLIENT_IDENTITIES = (
    "bridge",  # zenoh-bridge-ros2dds on the robot (or the sim with --bridge playing it)
    "navstack",  # navstack run / up: watches liveliness, asks the sim for episodes
    "goal",  # navstack goal
    "foxglove",  # the Foxglove bridge
)
IDENTITIES = SERVICE_IDENTITIES + CLIENT_IDENTITIES
GOAL_SOURCES = ("sim", "ros2_adapter", "goal", "foxglove")
LATCH_HOLDERS = ("mapper", "planner")  # the services with a latched input (ServiceShell.input(latched=True))
_OWN_KEYS = ("health/{who}", "sim/ready/{who}")
_EVERYONE = (  # messages anyone logged in may send or receive, on any key
    "declare_subscriber",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
_ANSWER = ("declare_queryable", "reply")  # what a server sends


def _ros_key(ros_namespace: str, name: str) -> str:
    prefix = ros_namespace.strip("/")
    return f"{prefix}/{name}" if prefix else name


def _without_sim(table: dict[str, tuple[str, ...]]) -> dict[str, tuple[str, ...]]:
    """``table`` on a robot: no identity acts as the sim there, and keys left to nobody go."""
    less = {key: tuple(who for who in allowed if who != "sim") for key, allowed in table.items()}
    return {key: allowed for key, allowed in less.items() if allowed}


def _by_identity(table: dict[str, tuple[str, ...]]) -> dict[str, list[str]]:
    """Identity -> its key expressions, from key expression -> identities."""
    keys: dict[str, list[str]] = {who: [] for who in IDENTITIES}
    for key, allowed in table.items():
        for who in allowed:
            keys[who].append(key)
    return keys


def _ingress(rule_id: str, messages: Sequence[str], key_exprs: list[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": ["ingress"],
        "messages": list(messages),
        "key_exprs": key_exprs,
    }


def publishers(namespace: str, ros_namespace: str = "", robot: bool = False) -> dict[str, tuple[str, ...]]:
    """Key expression -> the identities that may put on it (``ros_namespace``: the bridge's)."""
    check_namespace(namespace)

    def ns(key: str) -> str:
        return f"{namespace}/{key}"

    def ros(key: str) -> str:
        return _ros_key(ros_namespace, key)

    table = {
        ns("odom/raw"): ("sim",),
        ns("sensors/cloud"): ("sim", "ros2_adapter"),
        ns("odom/pose"): ("odom_bridge",),
        ns("map/grid"): ("mapper",),
        ns("map/graph"): ("mapper",),
        ns("plan/path"): ("planner",),
        ns("plan/recovery"): ("planner", "mpc"),
        ns("control/plan"): ("mpc",),
        ns("control/cmd_raw"): ("tracker",),
        ns("control/cmd_vel"): ("monitor",),  # only the collision monitor: nothing bypasses it
        ns("goal"): GOAL_SOURCES,
        ns("goal/**"): GOAL_SOURCES,
        ns("sim/clock"): ("sim",),
        ns("sim/episode"): ("sim",),
        ns("sim/result"): ("sim",),
        ns("health/supervisor"): ("navstack",),  # navstack up/run report their supervisor
        ros("utlidar/**"): ("bridge",),
        ros("goal_pose"): ("bridge",),
        ros("cmd_vel"): ("ros2_adapter",),
        ros("api/sport/request"): ("ros2_adapter",),
    }
    return _without_sim(table) if robot else table


def servers(namespace: str, robot: bool = False) -> dict[str, tuple[str, ...]]:
    """Key expression -> the identities that may answer queries on it (declare a queryable, reply).
    ``@/**`` is the admin space, whose answers never reach a stack key."""
    check_namespace(namespace)
    table = {
        f"{namespace}/sim/run": ("sim", "bridge"),  # the bridge's: the sim playing a robot behind it (tests)
        f"{namespace}/supervisor": ("navstack",),
        **{f"{namespace}/latched/*/{who}": (who,) for who in LATCH_HOLDERS},
        "@/**": IDENTITIES,
    }
    return _without_sim(table) if robot else table


def askers(namespace: str) -> dict[str, tuple[str, ...]]:
    """Key expression -> the identities that may query it."""
    check_namespace(namespace)
    return {
        f"{namespace}/sim/run": ("navstack",),
        f"{namespace}/supervisor": IDENTITIES,
        f"{namespace}/latched/**": LATCH_HOLDERS,
        "@/**": IDENTITIES,
    }


def access_control(namespace: str, ros_namespace: str = "", robot: bool = False) -> dict[str, Any]:
    """The router's ``access_control`` config section for one stack instance."""
    rules: list[dict[str, Any]] = [
        {
            "id": "everyone",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": list(_EVERYONE),
            "key_exprs": ["**"],
        },
        {
            "id": "deliver",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put", "delete", "liveliness_token", "declare_queryable", "query", "reply"],
            "key_exprs": ["**"],
        },
    ]
    subjects: list[dict[str, Any]] = [{"id": "anyone", "usernames": list(IDENTITIES)}]
    policies: list[dict[str, Any]] = [{"rules": ["everyone", "deliver"], "subjects": ["anyone"]}]
    roles = _by_identity(publishers(namespace, ros_namespace, robot))
    answers, asks = _by_identity(servers(namespace, robot)), _by_identity(askers(namespace))
    for who, keys in roles.items():
        own = [f"{namespace}/{pattern.format(who=who)}" for pattern in _OWN_KEYS]
        rules.append(_ingress(f"put-{who}", ("put",), own + keys))
        rules.append(_ingress(f"alive-{who}", ("liveliness_token",), [f"{namespace}/alive/{who}"]))
        own_rules = [f"put-{who}", f"alive-{who}"]
        for rule_id, messages, key_exprs in (
            (f"answer-{who}", _ANSWER, answers[who]),
            (f"ask-{who}", ("query",), asks[who]),
        ):
            if key_exprs:
                rules.append(_ingress(rule_id, messages, key_exprs))
                own_rules.append(rule_id)
        subjects.append({"id": who, "usernames": [who]})
        policies.append({"rules": own_rules, "subjects": [who]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def main() -> None:
    """``python -m shared.runtime.access``: the identities, one a line (for make-secrets.sh)."""
    print("\n".join(IDENTITIES))


if __name__ == "__main__":
    main()
