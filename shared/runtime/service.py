"""The service shell: one Zenoh session, liveliness, health, inputs, loops and clean shutdown.

A service is a core (pure algorithm) plus a few ``Loop``s declared on this shell. The shell owns
everything that is not the algorithm:

- Zenoh callbacks never block or decode: they hand raw payloads to one FIFO that the main thread
  drains, so handlers and loops run on a single thread and need no locks.
- Bad input has one way through, ``bad_message(key, reason)``: counted in health (``bad_messages``),
  kept as ``last_error`` and logged at most once per ``REPORT_EVERY_S`` and key (the next line says
  how many went unlogged). Payloads that fail to decode take it by themselves; handlers that decode
  their own (CDR) call it. Every handler is guarded: an exception in a subscriber's, queryable's
  or input's handler is counted (``handler_errors``; a queryable is answered with the error) and
  the service goes on, as it does when a loop step fails (``error_<loop>``).
- Loops run either on the wall clock (``period_s``) with the newest inputs, or in lock-step: a loop
  with period p ticks runs for tick k (k % p == 0) once every input it needs is there for that tick
  (the producer's message stamped ``k - k % producer_period``), so its output depends only on the
  inputs of that tick, never on timing.
- ``EpisodeStart`` from the sim resets loops and inputs, applies the episode's params, and is
  answered with ``Ready`` so the sim starts tick 0 only when every service has dropped its state.
  Params that do not load, or an episode handler that raises (an MPC that cannot be rebuilt), are
  answered with ``Ready(error=...)`` (counted as ``episode_errors``), which fails that episode
  in the sim; the service keeps serving and takes the next EpisodeStart afresh.
  On a robot (``--robot``, set by the launch profile) there is no sim: an ``EpisodeStart`` from the
  bus is refused and counted, so no message can switch on lock-step or replace the params read
  from the ``--params`` file at start.
- The session is a Zenoh client of the stack's router: it listens on nothing and reaches no other
  process directly, so the router's access control sees every message. With ``--secrets DIR`` it
  logs in as the service's own identity (``DIR/stack/<name>.json5``, ``deploy/farm/make-secrets.sh``).
- A ``latched`` input (the goal) survives restarts: each holder answers a query for its newest
  message, and a (re)started service asks for it once, so it need not wait for the next change.
- Liveliness is declared last, in ``run``, when every subscriber and queryable is: a token means
  the service is reachable.
- SIGINT/SIGTERM stop the loop; the session closes within the 2 s budget. A close that hangs
  (zenoh's teardown has, now and then, past a test's 10 s) is cut off after ``CLOSE_LIMIT_S``:
  faulthandler's watchdog, a C thread that needs no GIL, prints every thread's stack and exits 1.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import faulthandler
import logging
import math
import os
import queue
import sys
import threading
import time
import tomllib
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from shared.params import ParamsError, StackParams, load_params, parse_params
from shared.runtime.access import LATCH_HOLDERS
from shared.runtime.signals import stop_on_signals
from shared.runtime.zenoh_config import CONNECT_TIMEOUT_S, DEFAULT_ENDPOINT, ConfigError, open_session
from shared.schemas import (
    EpisodeStart,
    Health,
    Message,
    MessageError,
    Ready,
    StackKeys,
    decode,
    encode,
)
from shared.schemas.keys import DEFAULT_NAMESPACE

M = TypeVar("M", bound=Message)
HEALTH_PERIOD_S = 1.0
REPORT_EVERY_S = 10.0  # a recurring report (bad input on one key, a failing handler) is logged this often at most
TICK_HISTORY = 64  # ticks of each input kept for lock-step lookups
CLOSE_LIMIT_S = 5.0  # [s] a stop that has not closed the session by then is cut off (exit 1, stacks on stderr)


@dataclass(frozen=True)
class ServiceOptions:
    """Command-line options every service shares."""

    namespace: str = DEFAULT_NAMESPACE
    connect: tuple[str, ...] = (DEFAULT_ENDPOINT,)
    zenoh_config: Path | None = None
    params: Path | None = None
    lockstep: bool = True
    robot: bool = False
    secrets: Path | None = None
    log_level: str = "INFO"
    extra: dict[str, Any] = field(default_factory=dict)


def service_parser(name: str, description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=f"python -m services.{name}", description=description)
    parser.add_argument("--namespace", default=DEFAULT_NAMESPACE, help="key prefix of this stack instance")
    parser.add_argument("--connect", action="append", help=f"Zenoh endpoint (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 config file")
    parser.add_argument("--params", type=Path, help="stack params TOML (default: built-in baseline)")
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", dest="lockstep", action="store_true", default=True, help="sim-time lock-step")
    clock.add_argument("--realtime", dest="lockstep", action="store_false", help="wall-clock loops")
    parser.add_argument(
        "--robot",
        action="store_true",
        help="on a robot: real time, EpisodeStart (episodes, lock-step, params) from the bus refused and counted",
    )
    parser.add_argument(
        "--secrets",
        type=Path,
        help="log in to the router as this service (DIR/stack/<name>.json5, deploy/farm/make-secrets.sh)",
    )
    parser.add_argument("--log-level", default="INFO")
    return parser


def parse_service_args(parser: argparse.ArgumentParser, argv: Sequence[str] | None = None) -> ServiceOptions:
    args = parser.parse_args(argv)
    common = {"namespace", "connect", "zenoh_config", "params", "lockstep", "robot", "secrets", "log_level"}
    return ServiceOptions(
        namespace=args.namespace,
        connect=tuple(args.connect or (DEFAULT_ENDPOINT,)),
        zenoh_config=args.zenoh_config,
        params=args.params,
        lockstep=args.lockstep and not args.robot,
        robot=args.robot,
        secrets=args.secrets,
        log_level=args.log_level,
        extra={k: v for k, v in vars(args).items() if k not in common},
    )


@dataclass
class Loop:
    """A periodic computation of a service.

    ``needs`` maps input names to their producer's period in ticks; in lock-step the loop runs for
    tick k only when each of them has arrived for tick ``k - k % period``. ``step`` gets the tick
    (-1 on the wall clock) and the inputs (in real time: whatever has arrived so far).
    A ``wall_only`` loop (a watchdog) runs on the wall clock in both modes and is never part of
    the tick schedule; in lock-step it must not change what the service computes.
    A ``tick_only`` loop runs in lock-step only: work that a later loop of the same tick would do
    anyway, started as soon as its own inputs are in, so that it runs while the service still
    waits for the rest (another process's output) and leaves the critical path. In real time it
    does not run, and the later loop does the work itself.
    """

    name: str
    period_ticks: int
    period_s: float
    needs: dict[str, int]
    step: Callable[[int, dict[str, Any]], None]
    wall_only: bool = False
    tick_only: bool = False
    next_tick: int = 0
    next_wall: float = 0.0


class RateMeter:
    """Runs per second over a sliding window, for health reports."""

    def __init__(self, window_s: float = 5.0) -> None:
        self._times: deque[float] = deque()
        self._window = window_s

    def mark(self) -> None:
        now = time.monotonic()
        self._times.append(now)
        while self._times and now - self._times[0] > self._window:
            self._times.popleft()

    def rate(self) -> float:
        now = time.monotonic()
        while self._times and now - self._times[0] > self._window:
            self._times.popleft()
        return len(self._times) / self._window


class ServiceShell:
    """Zenoh wiring, health and scheduling around one service's core."""

    def __init__(self, name: str, options: ServiceOptions, session: zenoh.Session | None = None) -> None:
        self.name = name
        self.options = options
        self.keys = StackKeys(options.namespace)
        self.log = logging.getLogger(name)
        self.params: StackParams = load_params(options.params)
        self.lockstep = options.lockstep
        self.episode = 0
        self.counts: Counter[str] = Counter()
        self.bad_messages = 0
        self.last_error = ""
        self.heartbeat = 0
        self._loop_counts: Counter[str] = Counter()
        self._started = time.monotonic()
        self._work_started = self._started  # when the running loop step or inbox handler began
        self._reported: dict[str, tuple[float, int]] = {}  # what -> (last logged, reports not logged since)
        self._rates: dict[str, RateMeter] = {}
        self._inbox: queue.SimpleQueue[tuple[str, bytes, Callable[[bytes, str], None]]] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._loops: list[Loop] = []
        self._latest: dict[str, Any] = {}
        self._arrival: dict[str, float] = {}
        self._by_tick: dict[str, dict[int, Any]] = {}
        self._episode_handlers: list[Callable[[EpisodeStart], None]] = []
        self._close_handlers: list[Callable[[], None]] = []
        self._latched: dict[str, Callable[[bytes, str], None]] = {}
        self._subscribers: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        config_file = options.zenoh_config or (options.secrets / "stack" / f"{name}.json5" if options.secrets else None)
        self.session = session or open_session(
            "client", options.connect, config_file=config_file, connect_timeout_s=CONNECT_TIMEOUT_S
        )
        self._token: Any = None  # declared in run(), once every endpoint of the service is
        self._health_pub = self.session.declare_publisher(self.keys.health(name))
        self.subscribe(self.keys.episode_start, EpisodeStart, self._on_episode_start)

    # --- wiring -------------------------------------------------------------------------------------

    def subscribe(self, key: str, model: type[M], handler: Callable[[M], None]) -> None:
        """Call ``handler`` on the main thread with each valid message on ``key``."""

        def dispatch(payload: bytes, key_expr: str) -> None:
            handler(decode(payload, model, key_expr))

        def callback(sample: zenoh.Sample) -> None:
            self._inbox.put((str(sample.key_expr), sample.payload.to_bytes(), dispatch))

        self._subscribers.append(self.session.declare_subscriber(key, callback))

    def subscribe_raw(self, key: str, handler: Callable[[bytes, str], None]) -> None:
        """Call ``handler(payload, key)`` on the main thread for non-msgpack payloads (CDR)."""

        def callback(sample: zenoh.Sample) -> None:
            self._inbox.put((str(sample.key_expr), sample.payload.to_bytes(), handler))

        self._subscribers.append(self.session.declare_subscriber(key, callback))

    def watch_alive(self, handler: Callable[[str, bool], None]) -> None:
        """Call ``handler(service, alive)`` on the main thread as this namespace's liveliness tokens
        come and go (those already held are reported at once)."""

        def callback(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._inbox.put((str(sample.key_expr), b"", lambda _payload, key: handler(key.rsplit("/", 1)[-1], alive)))

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(self.keys.alive_all, callback, history=True)
        )

    def queryable(self, key: str, handler: Callable[[zenoh.Query], None]) -> None:
        """Call ``handler(query)`` on the main thread; it may reply whenever it is done."""

        def callback(query: zenoh.Query) -> None:
            def dispatch(_payload: bytes, _key: str) -> None:
                try:
                    handler(query)
                except Exception as error:  # answer the query with it; process_one counts and logs it
                    with contextlib.suppress(zenoh.ZError):
                        query.reply_err(f"{type(error).__name__}: {error}".encode())
                    raise

            self._inbox.put((str(query.key_expr), b"", dispatch))

        self._subscribers.append(self.session.declare_queryable(key, callback))

    def input(
        self,
        name: str,
        key: str,
        model: type[M],
        on_message: Callable[[M], object] | None = None,
        latched: bool = False,
    ) -> None:
        """Declare a named loop input fed from ``key`` (kept by tick in lock-step).

        ``latched``: serve the newest message on ``keys.latched(name, service)`` and, on start, take
        the newest that any other holder serves (unless a live one has arrived first).
        """

        def store(message: M) -> None:
            header = getattr(message, "header", None)
            if self.lockstep and header is not None:
                if header.episode != self.episode:
                    self.count("stale_episode")
                    return
                ticks = self._by_tick.setdefault(name, {})
                ticks[header.tick] = message
                if len(ticks) > TICK_HISTORY:
                    del ticks[min(ticks)]
            held = self._latest.get(name)
            if held is None or _stamp(message) > _stamp(held):
                self._arrival[name] = time.monotonic()  # a new measurement
            elif _stamp(message) < _stamp(held):
                self.count(f"unordered_{name}")  # a replayed or older message: no fresh input
                self._arrival[name] = -math.inf
            # an equal stamp (a repeat) leaves the age growing from the first arrival
            self._latest[name] = message
            self.count(f"in_{name}")
            if on_message is not None:
                on_message(message)
            if self.lockstep:
                self._run_ready_loops()

        self.subscribe(key, model, store)
        if latched:
            own = self.keys.latched(name, self.name)

            def answer(query: zenoh.Query) -> None:
                if name in self._latest:
                    query.reply(own, encode(self._latest[name]))

            holders = {self.keys.latched(name, who) for who in LATCH_HOLDERS}

            def restore(payload: bytes, key_expr: str) -> None:
                if key_expr not in holders:  # the router refuses other servers; this holds without auth too
                    raise MessageError(key_expr, f"a latched {name} comes only from {', '.join(LATCH_HOLDERS)}")
                message = decode(payload, model, key_expr)
                held = self._latest.get(name)
                if held is None or _stamp(held) < _stamp(message):
                    self.count(f"latched_{name}")
                    store(message)

            self.queryable(own, answer)
            self._latched[name] = restore

    def publish(self, key: str, message: Message, started: float | None = None) -> float:
        """Publish ``message`` on ``key``, its header stamped with when it was sent and how long it
        took (since ``started``, a ``time.monotonic()``; default: since the running loop step or
        handler began). Returns the time it was sent (``time.monotonic()``)."""
        publisher = self._publishers.get(key)
        if publisher is None:
            publisher = self._publishers[key] = self.session.declare_publisher(key)
        now = time.monotonic()
        begun = self._work_started if started is None else started
        publisher.put(encode(message, (now, max(0.0, (now - begun) * 1e3))))
        return now

    def add_loop(self, loop: Loop) -> None:
        self._loops.append(loop)

    def on_episode(self, handler: Callable[[EpisodeStart], None]) -> None:
        """Register a reset hook called (after the shell's own reset) on every EpisodeStart."""
        self._episode_handlers.append(handler)

    def on_close(self, handler: Callable[[], None]) -> None:
        """Register a last word (e.g. a zero velocity) sent while the session is still open."""
        self._close_handlers.append(handler)

    def latest(self, name: str) -> Any:
        return self._latest.get(name)

    def age_s(self, name: str) -> float:
        """Wall-clock seconds since input ``name`` last brought a new stamp (inf if never).

        Freshness follows the producer's stamps, whichever clock they are on: a message that
        repeats the stamp before it (a frozen sensor, a republished frame) does not renew the
        age, and one stamped earlier than the message before it (a replay, a clock stepped back)
        is no fresh input at all (inf) until a message with a later stamp arrives."""
        arrived = self._arrival.get(name)
        return float("inf") if arrived is None else time.monotonic() - arrived

    # --- bookkeeping --------------------------------------------------------------------------------

    def count(self, what: str, amount: int = 1) -> None:
        self.counts[what] += amount

    def mark(self, loop_name: str) -> None:
        self._rates.setdefault(loop_name, RateMeter()).mark()
        self._loop_counts[loop_name] += 1

    def beat(self) -> None:
        """One more turn of work: a handler that runs long (the sim's episode) calls it per step."""
        self.heartbeat += 1

    def report_error(self, what: str) -> None:
        self.last_error = what
        self.log.warning(what)

    def bad_message(self, key: str, reason: object) -> None:
        """One payload on ``key`` that cannot be used (it does not decode, or holds nonsense):
        counted in health (``bad_messages``), kept as ``last_error``, logged at most once per
        ``REPORT_EVERY_S`` for this key. The caller drops the payload and goes on."""
        self.bad_messages += 1
        self.count("bad_messages")
        self._report_throttled(f"bad:{key}", f"{key}: {reason}")

    def _report_throttled(self, what: str, text: str, exc_info: bool = False) -> None:
        """``report_error`` for reports that recur: ``last_error`` always, the log only if ``what``
        was not logged in the last ``REPORT_EVERY_S`` (then with how many were not logged since)."""
        self.last_error = text
        now = time.monotonic()
        logged_at, unlogged = self._reported.get(what, (-math.inf, 0))
        if now - logged_at < REPORT_EVERY_S:
            self._reported[what] = (logged_at, unlogged + 1)
            return
        self._reported[what] = (now, 0)
        more = f" (and {unlogged} more in the {now - logged_at:.0f} s since the last report)" if unlogged else ""
        self.log.warning("%s%s", text, more, exc_info=exc_info)

    def health(self) -> Health:
        return Health(
            service=self.name,
            pid=os.getpid(),
            stamp=time.time(),
            uptime_s=time.monotonic() - self._started,
            loop_hz={name: meter.rate() for name, meter in self._rates.items()},
            counts=dict(self.counts),
            bad_messages=self.bad_messages,
            last_error=self.last_error,
            heartbeat=self.heartbeat,
            loop_counts=dict(self._loop_counts),
        )

    # --- episodes and lock-step ---------------------------------------------------------------------

    def _on_episode_start(self, start: EpisodeStart) -> None:
        if self.options.robot:
            self.count("refused_episode_start")
            self._report_throttled(
                "refused_episode_start",
                f"refused EpisodeStart (episode {start.episode}) on {self.keys.episode_start}: "
                f"a robot takes no episodes, lock-step or params from the bus "
                f"({self.counts['refused_episode_start']} so far)",
            )
            return
        error = ""
        if start.params_toml:
            try:
                self.params = parse_params(tomllib.loads(start.params_toml), f"episode {start.episode} params")
            except (ParamsError, tomllib.TOMLDecodeError) as exc:
                error = str(exc)
                self.count("episode_errors")
                self.report_error(error)
        self.episode = start.episode
        self.lockstep = start.lockstep
        self._latest.clear()
        self._arrival.clear()
        self._by_tick.clear()
        for loop in self._loops:
            loop.next_tick = 0
            loop.next_wall = 0.0
        if not error:
            for handler in self._episode_handlers:
                try:
                    handler(start)
                except Exception as exc:  # e.g. an MPC that cannot be rebuilt: refuse the episode, keep serving
                    error = f"episode {start.episode}: {type(exc).__name__}: {exc}"
                    self.count("episode_errors")
                    self.report_error(error)
                    self.log.exception("episode handler failed")
                    break
        self.publish(self.keys.ready(self.name), Ready(service=self.name, episode=start.episode, error=error))

    def _inputs_for(self, loop: Loop, tick: int) -> dict[str, Any] | None:
        inputs: dict[str, Any] = {}
        for name, period in loop.needs.items():
            message = self._by_tick.get(name, {}).get(tick - tick % period)
            if message is None:
                return None
            inputs[name] = message
        return inputs

    def _run_ready_loops(self) -> None:
        progressed = True
        while progressed:
            progressed = False
            for loop in self._loops:
                if loop.wall_only:
                    continue
                inputs = self._inputs_for(loop, loop.next_tick)
                if inputs is None:
                    continue
                tick = loop.next_tick
                loop.next_tick += loop.period_ticks
                self._step(loop, tick, inputs)
                progressed = True

    def _step(self, loop: Loop, tick: int, inputs: dict[str, Any]) -> None:
        self._work_started = time.monotonic()
        try:
            loop.step(tick, inputs)
        except Exception as error:  # a failing step must not take the service down
            self.count(f"error_{loop.name}")
            self._report_throttled(f"loop:{loop.name}", f"{loop.name}: {type(error).__name__}: {error}", exc_info=True)
        self.mark(loop.name)

    def _run_due_wall_loops(self) -> float:
        """Run wall-clock loops that are due; return seconds until the next one."""
        now = time.monotonic()
        wait = 0.1
        for loop in self._loops:
            on_ticks = self.lockstep and not loop.wall_only  # _run_ready_loops runs it
            if on_ticks or (loop.tick_only and not self.lockstep):
                continue
            if now >= loop.next_wall:
                loop.next_wall = max(loop.next_wall + loop.period_s, now)
                self._step(loop, -1, dict(self._latest))
            wait = min(wait, max(0.0, loop.next_wall - time.monotonic()))
        return wait

    # --- main loop ----------------------------------------------------------------------------------

    def _health_thread(self) -> None:
        while not self._stop.wait(HEALTH_PERIOD_S):
            try:
                self._health_pub.put(encode(self.health()))
            except Exception as error:  # the session may be closing
                self.log.debug("health publish failed: %s", error)

    def process_one(self, timeout_s: float) -> bool:
        """Handle one inbox item (if any arrives within ``timeout_s``); False on timeout."""
        self.beat()
        try:
            key, payload, dispatch = self._inbox.get(timeout=timeout_s)
        except queue.Empty:
            return False
        self._work_started = time.monotonic()
        try:
            dispatch(payload, key)
        except MessageError as error:
            self.bad_message(error.key, error.reason)
        except Exception as error:  # a failing handler must not take the service down
            self.count("handler_errors")
            text = f"{key}: handler failed: {type(error).__name__}: {error}"
            self._report_throttled(f"handler:{key}", text, exc_info=True)
        return True

    def _queue_replies(self, handler: Callable[[bytes, str], None]) -> Callable[[zenoh.Reply], None]:
        def callback(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                self._inbox.put((str(reply.ok.key_expr), reply.ok.payload.to_bytes(), handler))

        return callback

    def request_stop(self, *_: object) -> None:
        if not self._stop.is_set():
            faulthandler.dump_traceback_later(CLOSE_LIMIT_S, exit=True)  # cancelled once closed
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def run(self) -> None:
        """Serve until SIGINT/SIGTERM."""
        stop_on_signals(self.request_stop)
        for name, restore in self._latched.items():
            self.session.get(self.keys.latched_all(name), self._queue_replies(restore), timeout=2.0)
        # Liveliness last: whoever takes the token for "ready" finds every subscriber and
        # queryable of this service declared (in order, on the same session).
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))
        threading.Thread(target=self._health_thread, name="health", daemon=True).start()
        self.log.info(
            "%s up under %s/ (%s)", self.name, self.keys.namespace, "lock-step" if self.lockstep else "real time"
        )
        try:
            while not self._stop.is_set():
                self.process_one(self._run_due_wall_loops())
        finally:
            self.close()

    def close(self) -> None:
        self.request_stop()
        for handler in self._close_handlers:
            try:
                handler()
            except Exception as error:  # a failing last word must not keep the session open
                self.log.warning("close handler failed: %s", error)
        self._close_handlers.clear()
        try:
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        except Exception as error:  # closing twice or after a router loss is harmless
            self.log.debug("close: %s", error)
        faulthandler.cancel_dump_traceback_later()


def _stamp(message: Any) -> float:
    header = getattr(message, "header", None)
    return float(header.stamp) if header is not None else -float("inf")


def main_for(
    name: str,
    description: str,
    build: Callable[[ServiceShell], object],
    argv: Sequence[str] | None = None,
    add_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> int:
    """Entry point of a service process: parse flags, build the shell, wire the core, serve."""
    parser = service_parser(name, description)
    if add_arguments is not None:
        add_arguments(parser)
    options = parse_service_args(parser, argv)
    logging.basicConfig(
        level=options.log_level, stream=sys.stderr, format=f"%(asctime)s {name} %(levelname)s %(message)s"
    )
    try:
        shell = ServiceShell(name, options)
    except (ParamsError, ConfigError, ValueError) as error:
        print(f"{name}: {error}", file=sys.stderr)
        return 2
    except zenoh.ZError as error:  # no router within CONNECT_TIMEOUT_S, or credentials refused
        print(f"{name}: cannot reach the router at {', '.join(options.connect)}: {error}", file=sys.stderr)
        return 1
    build(shell)
    profile_dir = os.environ.get("NAVSTACK_PROFILE_DIR")
    if profile_dir:  # development: a cProfile of the whole service, PROFILE_DIR/<name>-<pid>.pstats
        profiler = cProfile.Profile(time.process_time)  # CPU time, not wall
        profiler.runcall(shell.run)
        Path(profile_dir).mkdir(parents=True, exist_ok=True)
        profiler.dump_stats(str(Path(profile_dir) / f"{name}-{os.getpid()}.pstats"))
    else:
        shell.run()
    # The session is closed and the last words sent: skip the interpreter's teardown, where dropping
    # zenoh's objects takes about 2 s more (past the supervisor's grace on a loaded machine).
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)
