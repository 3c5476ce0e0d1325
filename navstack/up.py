"""``navstack up``: run a launch profile in the foreground until Ctrl-C (or ``--duration``).

The supervisor restarts services that die and, through their heartbeats, kills and restarts
services that hang (:class:`deploy.stack.HealthWatch`).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from deploy.stack import (
    AliveWatcher,
    HealthWatch,
    SupervisorAnnouncer,
    check_endpoint_free,
    connect_endpoint,
    launch_variables,
    make_supervisor,
    run_log_dir,
)
from deploy.supervisor import LaunchError, load_launch
from navstack.errors import NoStackError, UsageError
from navstack.stack import monitor_session
from shared.params import ParamsError, load_params
from shared.runtime.signals import stop_on_signals
from shared.schemas import StackKeys
from shared.worlds import WorldError, load_world

STATUS_PERIOD_S = 5.0


def up(args: argparse.Namespace) -> int:
    try:
        launch = load_launch(args.profile)
        live_start = None if args.profile != "sim" or args.episodes else (",".join(map(str, args.start or ())))
        check_endpoint_free(args.zenoh_listen)
        variables = launch_variables(
            args.namespace, args.zenoh_listen, args.params, args.realtime, args.world, live_start, secrets=args.secrets
        )
        if args.world:
            try:
                load_world(args.world)
            except WorldError as error:
                raise UsageError(str(error)) from None
        params = launch.with_default_params(variables).get("params")  # what the services read
        footprint = load_params(Path(params) if params else None).robot.footprint()
        log_dir = run_log_dir(args.log_dir, args.namespace)
        supervisor = make_supervisor(args.profile, variables, log_dir, echo=True)
    except (LaunchError, ParamsError) as error:
        raise UsageError(str(error)) from None
    expected = [p.name for p in launch.process if not p.router]
    stop = threading.Event()
    stop_on_signals(stop.set)
    supervisor.start()
    try:
        session = monitor_session(args.zenoh_listen, args.secrets)
    except NoStackError as error:
        supervisor.stop()
        raise NoStackError(f"{error} (logs in {log_dir})") from None
    try:
        keys = StackKeys(args.namespace)
        bridge = None
        if args.foxglove is not None:
            from navstack.foxglove_bridge import open_bridge  # the Foxglove SDK, only with --foxglove

            bridge = open_bridge(args, keys, footprint, connect_endpoint(args.zenoh_listen))
        guard = HealthWatch(session, keys, supervisor)
        announcer = SupervisorAnnouncer(session, keys, args.profile, supervisor, guard)  # noqa: F841 - serves until closed
        watcher = AliveWatcher(session, keys)
        missing = watcher.wait_for(expected, 20.0, supervisor)
        if missing:
            print(
                f"navstack up: waited 20 s for the liveliness of {', '.join(expected)}; "
                f"not alive: {', '.join(sorted(missing))} (logs in {log_dir})",
                file=sys.stderr,
            )
        else:
            print(
                f"navstack up: {', '.join(expected)} alive under {args.namespace}/ on {args.zenoh_listen}",
                file=sys.stderr,
                flush=True,
            )
        deadline = time.monotonic() + args.duration if args.duration else float("inf")
        next_status = time.monotonic() + STATUS_PERIOD_S
        while not stop.is_set() and time.monotonic() < deadline:
            guard.check()
            if time.monotonic() >= next_status:
                next_status += STATUS_PERIOD_S
                alive = watcher.alive
                restarts = sum(c.restarts for c in supervisor.children)
                line = " ".join(
                    f"{n}:{'HUNG' if n in guard.flagged else 'up' if n in alive else 'DOWN'}" for n in expected
                )
                print(f"navstack up: {line} restarts={restarts}", file=sys.stderr, flush=True)
            stop.wait(0.1)
    finally:
        if bridge is not None:
            bridge.close()
        supervisor.stop()
        session.close()
    print("navstack up: stopped", file=sys.stderr)
    return 0
