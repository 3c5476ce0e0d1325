"""Zenoh session configuration shared by the router, every service, the tuner and the tests.

Like ROS 2's rmw_zenoh: one router per host, every process connected to it, multicast
scouting off so that instances never find each other by accident. Services are clients: they
listen on nothing and all their traffic passes the router, where authentication and access
control apply (``shared.runtime.access``). A service's client keeps dialling a router that is not
up yet for ``CONNECT_TIMEOUT_S``; every client redials a router that restarts. The lease is set
explicitly (3 s) because a frozen (not dead) peer is only noticed when it expires.

Every transmit queue holds ``TX_QUEUE_BATCHES`` batches instead of zenoh's 2: our publishers drop
a message that finds its queue full for 1 ms, and on a loaded host (the sending thread starved)
two queued batches were too few for a burst of commands; a dropped command or a lock-step message
costs a stall or a stop. The queues only fill when the link is not drained, so latency is the same.

Zenoh's receive, accept and network tasks run on its application runtime's one thread
(``RUNTIME_THREADS``, zenoh's ``ZENOH_RUNTIME`` variable; a value already in the environment wins)
instead of three runtimes of their own with four more threads: on 2 cores with the eight processes
of a stack, fewer threads to wake and switch per message. Side by side on E2 ``train``
(RTI, lock-step, 2-3 rounds): 1.81 -> 2.10 simulated s per CPU s, the router's CPU 31 -> 21 ms per
simulated s, the same digests. Sending keeps its own thread, so a callback that waits for the GIL
does not hold up what the process sends.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
LEASE_MS = 3000
CONNECT_TIMEOUT_S = 60.0  # a router starting on a loaded machine
TX_QUEUE_BATCHES = 16  # zenoh's largest queue
RUNTIME_THREADS = "(rx: (handover: app), acc: (handover: app), net: (handover: app))"  # RON, see above

Mode = Literal["router", "peer", "client"]


class ConfigError(ValueError):
    """A Zenoh config file or endpoint that cannot be used."""


def check_endpoint(endpoint: str) -> str:
    """Endpoints look like ``tcp/127.0.0.1:7447`` (also udp, tls, quic, unixsock-stream)."""
    proto, sep, address = endpoint.partition("/")
    if not sep or proto not in {"tcp", "udp", "tls", "quic", "unixsock-stream", "ws"} or not address:
        raise ConfigError(f"bad Zenoh endpoint {endpoint!r}: expected e.g. tcp/127.0.0.1:7447")
    return endpoint


def session_config(
    mode: Mode = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    connect_timeout_s: float | None = None,
) -> zenoh.Config:
    """A Zenoh config: from a JSON5 file when given, then mode, endpoints and our fixed settings.
    Also sets this process's zenoh runtime threads (``RUNTIME_THREADS``) unless the environment has."""
    os.environ.setdefault("ZENOH_RUNTIME", RUNTIME_THREADS)  # read once, when zenoh first runs a task
    if config_file is not None:
        try:
            config = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as error:  # a bad or missing file
            raise ConfigError(f"{config_file}: cannot load Zenoh config: {error}") from None
    else:
        config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("transport/link/tx/lease", str(LEASE_MS))
    for priority in json.loads(config.get_json("transport/link/tx/queue/size")):  # zenoh's priorities
        config.insert_json5(f"transport/link/tx/queue/size/{priority}", str(TX_QUEUE_BATCHES))
    config.insert_json5("mode", json.dumps(mode))
    if mode == "client" and connect_timeout_s is not None:  # else zenoh's: fail at once
        config.insert_json5("connect/timeout_ms", str(int(connect_timeout_s * 1000)))
        config.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000}))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps([check_endpoint(e) for e in connect]))
    if listen:
        config.insert_json5("listen/endpoints", json.dumps([check_endpoint(e) for e in listen]))
    return config


def open_session(
    mode: Mode = "peer",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    connect_timeout_s: float | None = None,
) -> zenoh.Session:
    return zenoh.open(session_config(mode, connect, listen, config_file, connect_timeout_s))
