"""``navstack status``: each service of a running stack, alive or not, with its health.

Listens for ``--window`` seconds: liveliness tokens (alive), the services' health reports (loop
rates, bad messages, last error), the supervisor's answer (pid, restarts, and the services that are
down), and the arrival of the stack's pose, scan, path, plan and command (their age).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from typing import Any

import zenoh

from deploy.stack import SUPERVISOR, AliveWatcher
from navstack.errors import NoStackError, UsageError
from navstack.stack import client_session
from shared.schemas import Health, MessageError, StackKeys, SupervisorStatus, decode

SUPERVISOR_TIMEOUT_S = 1.0


class StackView:
    """What one session sees of a stack instance; thread-safe snapshots for printing."""

    def __init__(self, session: zenoh.Session, keys: StackKeys) -> None:
        self._session = session
        self._keys = keys
        self._lock = threading.Lock()
        self._health: dict[str, tuple[Health, float]] = {}
        self._arrival: dict[str, float] = {}
        self.alive = AliveWatcher(session, keys)
        streams = {"pose": keys.pose, "scan": keys.cloud, "path": keys.path, "plan": keys.plan, "command": keys.cmd_vel}
        self._streams = list(streams)
        self._subscribers = [session.declare_subscriber(keys.health_all, self._on_health)] + [
            session.declare_subscriber(key, self._arrived(name)) for name, key in streams.items()
        ]

    def _on_health(self, sample: zenoh.Sample) -> None:
        try:
            health = decode(sample.payload.to_bytes(), Health, str(sample.key_expr))
        except MessageError:
            return
        if health.service == SUPERVISOR:
            return  # the supervisor's own report: its verdicts come with its answer (hung)
        with self._lock:
            self._health[health.service] = (health, time.monotonic())

    def _arrived(self, name: str) -> Any:
        def mark(_: zenoh.Sample) -> None:
            with self._lock:
                self._arrival[name] = time.monotonic()

        return mark

    def close(self) -> None:
        """Undeclare every subscriber before the session closes (see ``AliveWatcher.close``)."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self.alive.close()

    def supervisor(self) -> SupervisorStatus | None:
        for reply in self._session.get(self._keys.supervisor, timeout=SUPERVISOR_TIMEOUT_S):
            if reply.ok is not None:
                try:
                    return decode(reply.ok.payload.to_bytes(), SupervisorStatus, self._keys.supervisor)
                except MessageError:
                    return None
        return None

    def report(self) -> dict[str, Any]:
        """The status as JSON-ready data; ``services`` is empty when nothing runs."""
        supervisor = self.supervisor()
        now = time.monotonic()
        alive = self.alive.alive
        with self._lock:
            health = dict(self._health)
            arrival = dict(self._arrival)
        processes = {p.name: p for p in supervisor.processes} if supervisor else {}
        services: dict[str, dict[str, Any]] = {}
        for name in sorted(set(processes) | alive | set(health)):
            report, seen = health.get(name, (None, 0.0))
            process = processes.get(name)
            services[name] = {
                "alive": name in alive,
                "pid": process.pid if process else (report.pid if report else None),
                "restarts": process.restarts if process else None,
                "hung": bool(process and process.hung),
                "heartbeat": report.heartbeat if report else None,
                "loop_hz": {k: round(v, 2) for k, v in report.loop_hz.items()} if report else {},
                "bad_messages": report.bad_messages if report else None,
                "last_error": report.last_error if report else "",
                "health_age_s": round(now - seen, 2) if report else None,
            }
        return {
            "namespace": self._keys.namespace,
            "profile": supervisor.profile if supervisor else None,
            "services": services,
            "age_s": {n: round(now - arrival[n], 3) if n in arrival else None for n in self._streams},
        }


def _age(value: float | None) -> str:
    return f"{value:.2f} s" if value is not None else "none"


def print_report(report: dict[str, Any], window_s: float) -> None:
    profile = f" (profile {report['profile']})" if report["profile"] else ""
    print(f"stack {report['namespace']}/{profile}")
    header = f"{'service':<14} {'alive':<6} {'pid':>8} {'restarts':>8} {'bad':>5}  {'loops [Hz]':<28} last error"
    print(header)
    print("-" * len(header))
    for name, s in report["services"].items():
        loops = " ".join(f"{k} {v:.1f}" for k, v in s["loop_hz"].items()) or "-"
        restarts = "-" if s["restarts"] is None else str(s["restarts"])
        bad = "-" if s["bad_messages"] is None else str(s["bad_messages"])
        pid = "-" if s["pid"] is None else str(s["pid"])
        alive = "HUNG" if s["hung"] else "yes" if s["alive"] else "NO"
        print(f"{name:<14} {alive:<6} {pid:>8} {restarts:>8} {bad:>5}  {loops:<28} {s['last_error'] or '-'}")
    ages = ", ".join(f"{name} {_age(age)}" for name, age in report["age_s"].items())
    print(f"newest (heard within {window_s:.1f} s): {ages}", flush=True)


def status(args: argparse.Namespace) -> int:
    try:
        keys = StackKeys(args.namespace)
    except ValueError as error:
        raise UsageError(str(error)) from None
    if args.watch:
        # Ctrl-C is the watcher's only way out: a shell starting it in the background of a script
        # hands it SIGINT ignored, and Python then installs no KeyboardInterrupt (it ran for ever).
        signal.signal(signal.SIGINT, signal.default_int_handler)
    session = client_session(args.zenoh_connect, args.zenoh_config)
    view: StackView | None = None
    try:
        view = StackView(session, keys)
        while True:
            time.sleep(args.window)
            report = view.report()
            if not report["services"] and not args.watch:
                raise NoStackError(f"nothing running under {keys.namespace}/ on {args.zenoh_connect}")
            if args.json:
                print(json.dumps(report), flush=True)
            else:
                if args.watch and sys.stdout.isatty():
                    print("\033[2J\033[H", end="")
                print_report(report, args.window)
            if not args.watch:
                return 0
    finally:
        if view is not None:
            view.close()
        session.close()
