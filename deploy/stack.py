"""Starting one stack instance (router + services) and watching it over Zenoh.

Shared by ``navstack up``, ``navstack run`` and the farm worker's slots: each builds the launch
variables the same way and waits for the same liveliness tokens. The command line's own sessions
on a running stack are in ``navstack.stack``.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterable
from pathlib import Path
from typing import Any, cast

import zenoh

from deploy.supervisor import HeartbeatWatch, LaunchError, Supervisor, load_launch
from shared.runtime.zenoh_config import ConfigError, check_endpoint
from shared.schemas import Health, MessageError, ProcessStatus, StackKeys, SupervisorStatus, decode, encode
from shared.schemas.keys import check_namespace

SUPERVISOR = "supervisor"  # the name the supervisor reports its own Health under
REPORT_PERIOD_S = 1.0


def connect_endpoint(listen: str) -> str:
    """The endpoint a local process dials to reach a router listening on ``listen``."""
    proto, _, address = listen.partition("/")
    host, _, port = address.rpartition(":")
    if host in {"0.0.0.0", "[::]", ""}:
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


def launch_variables(
    namespace: str,
    zenoh_listen: str,
    params: Path | None,
    realtime: bool,
    world: str | None = None,
    live_start: str | None = None,
    secrets: Path | None = None,
) -> dict[str, str]:
    """The launch profile's variables; ``live_start`` (``"x,y[,yaw]"``, or ``""`` for the world's
    spawn) makes the sim one live real-time world instead of lock-step episodes on request. With
    ``secrets`` every process logs in as itself and the router applies the stack's access control
    (``deploy/farm/make-secrets.sh``)."""
    live = live_start is not None
    try:
        check_endpoint(zenoh_listen)
        check_namespace(namespace)
    except (ConfigError, ValueError) as error:
        raise LaunchError(str(error)) from None
    return {
        "namespace": namespace,
        "zenoh_listen": zenoh_listen,
        "zenoh_connect": connect_endpoint(zenoh_listen),
        "params": str(params.resolve()) if params else "",
        "clock": "--realtime" if realtime or live else "--lockstep",
        "world": world or "",
        "sim_mode": "live" if live else "",
        "start": live_start or "",
        "secrets": str(secrets.resolve()) if secrets else "",
    }


def free_loopback_endpoint() -> str:
    """A TCP endpoint on 127.0.0.1 whose port is free now, for a router of our own."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


def check_endpoint_free(listen: str) -> None:
    """``LaunchError`` when something already listens on ``listen``: our router could not bind it,
    and our services would join the stack that holds it."""
    proto, _, address = listen.partition("/")
    host, _, port_text = address.rpartition(":")
    if proto not in {"tcp", "tls", "ws", "udp", "quic"} or not port_text.isdigit() or int(port_text) == 0:
        return
    host = host.strip("[]") or "0.0.0.0"
    kind = socket.SOCK_DGRAM if proto in {"udp", "quic"} else socket.SOCK_STREAM
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, kind) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a closed port in TIME_WAIT is free
        try:
            sock.bind((host, int(port_text)))
        except OSError as error:
            raise LaunchError(
                f"{listen} is busy ({error.strerror}): another stack or router holds it; pick another --zenoh-listen"
            ) from None


def run_log_dir(log_dir: Path, namespace: str) -> Path:
    """This run's own log folder: ``LOG_DIR/<namespace>/<UTC date-time>-<pid>``."""
    return log_dir / namespace / f"{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-{os.getpid()}"


def make_supervisor(
    profile: str, variables: dict[str, str], log_dir: Path, start_router: bool = True, echo: bool = False
) -> Supervisor:
    return Supervisor(load_launch(profile), variables, log_dir, start_router=start_router, echo=echo)


class AliveWatcher:
    """Tracks which services of a namespace hold their liveliness token."""

    def __init__(self, session: zenoh.Session, keys: StackKeys) -> None:
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._prefix = keys.alive("")
        self._subscriber = session.liveliness().declare_subscriber(keys.alive_all, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self._prefix) :]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._alive.add(name)
            else:
                self._alive.discard(name)

    @property
    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def close(self) -> None:
        """Undeclare the subscriber before its session closes: a session closed with Python
        callbacks still declared can hang at exit (zenoh-python issue 434)."""
        self._subscriber.undeclare()

    def wait_for(self, services: Iterable[str], timeout_s: float, supervisor: Supervisor | None = None) -> set[str]:
        """Wait until every service is alive; return those still missing at the timeout."""
        wanted = set(services)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if supervisor is not None:
                supervisor.poll()
            missing = wanted - self.alive
            if not missing:
                return set()
            time.sleep(0.05)
        return wanted - self.alive


def wait_for_queryable(session: zenoh.Session, key: str, timeout_s: float) -> bool:
    """Wait until a queryable on ``key`` is routable from ``session``: a service's liveliness token
    comes before its queryables, and a query sent in between gets no reply at all."""
    querier = session.declare_querier(key)
    try:
        deadline = time.monotonic() + timeout_s
        while not cast(Any, querier.matching_status).matching:  # a MatchingStatus (the stubs say bool)
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.05)
        return True
    finally:
        querier.undeclare()


class SupervisorAnnouncer:
    """Answers ``<ns>/supervisor`` with what the supervisor runs, so ``navstack status`` can list
    a service that died (its liveliness token and health are gone with it) and its restarts."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: StackKeys,
        profile: str,
        supervisor: Supervisor,
        guard: HealthWatch | None = None,
    ) -> None:
        self._profile = profile
        self._supervisor = supervisor
        self._guard = guard
        self._key = keys.supervisor
        self._queryable = session.declare_queryable(keys.supervisor, self._on_query)

    def _on_query(self, query: zenoh.Query) -> None:
        processes = [
            ProcessStatus(
                name=c.spec.name,
                pid=c.pid,
                restarts=c.restarts,
                hung=self._guard is not None and c.spec.name in self._guard.flagged,
            )
            for c in self._supervisor.children
            if not c.spec.router
        ]
        query.reply(self._key, encode(SupervisorStatus(profile=self._profile, processes=processes)))


class HealthWatch:
    """The supervisor's eyes on the bus: restarts crashed services and kills hung ones.

    Feeds each service's ``Health.heartbeat`` to a :class:`HeartbeatWatch`; ``check`` (call it
    often, from the thread that owns the supervisor) polls the supervisor, kills what is hung, and
    publishes the supervisor's own Health on ``<ns>/health/supervisor``: ``hung`` lists services
    flagged and not yet back, ``counts`` their hung kills and restarts.
    """

    def __init__(self, session: zenoh.Session, keys: StackKeys, supervisor: Supervisor) -> None:
        self.supervisor = supervisor
        self.watch = HeartbeatWatch()
        self.flagged: set[str] = set()
        self.hung_kills: Counter[str] = Counter()
        self._beats: dict[str, tuple[int, int]] = {}
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._turns = 0
        self._next_report = 0.0
        self._publisher = session.declare_publisher(keys.health(SUPERVISOR))
        self._subscriber = session.declare_subscriber(keys.health_all, self._on_health)

    def _on_health(self, sample: zenoh.Sample) -> None:
        try:
            health = decode(sample.payload.to_bytes(), Health)
        except MessageError:
            return
        if health.service != SUPERVISOR:
            with self._lock:
                self._beats[health.service] = (health.pid, health.heartbeat)

    def check(self) -> list[str]:
        """Restart the dead, kill the hung; one event line per change."""
        events = self.supervisor.poll()
        now = time.monotonic()
        self._turns += 1
        with self._lock:
            beats = dict(self._beats)
        pids = {child.spec.name: child.pid for child in self.supervisor.children}
        for name, (pid, heartbeat) in beats.items():
            self.watch.beat(name, pid, heartbeat, now)
            if name in self.flagged and pid == pids.get(name):
                self.flagged.discard(name)  # its new process beats
        for name in self.watch.hung(pids, now):
            events.append(self.supervisor.kill(name, f"hung: no heartbeat for {self.watch.hung_after_s:.0f} s"))
            self.watch.forget(name)
            self.flagged.add(name)
            self.hung_kills[name] += 1
        if now >= self._next_report:
            self._next_report = now + REPORT_PERIOD_S
            self._publisher.put(encode(self.report(now)))
        return events

    def report(self, now: float) -> Health:
        counts = {f"hung_{name}": n for name, n in self.hung_kills.items()}
        counts.update({f"restarts_{c.spec.name}": c.restarts for c in self.supervisor.children if c.restarts})
        return Health(
            service=SUPERVISOR,
            pid=os.getpid(),
            stamp=time.time(),
            uptime_s=now - self._started,
            counts=counts,
            heartbeat=self._turns,
            hung=sorted(self.flagged),
        )
