"""Process supervisor: starts a launch profile's services, restarts crashes, leaves no orphans.

A launch file (``deploy/launch/<profile>.toml``) lists processes, each a Python module run as its
own OS process with its own log file. Arguments may hold ``{variable}`` placeholders; an argument
of the form ``--flag={variable}`` is dropped when the variable is empty. A profile's
``default_params`` (a params file under the repository root) fills ``{params}`` when none is
given. Crashed processes are restarted with exponential backoff (0.5 s doubling to 10 s, reset
after 30 s of good running).
Children run with ``CHILD_ENV`` laid over the supervisor's environment (one BLAS thread, pinned
CPU kernels: see there). Children get PR_SET_PDEATHSIG, so even a SIGKILLed supervisor takes
its services with it; a normal stop sends SIGTERM, waits, then SIGKILLs what is left.

A frozen process keeps its pid and, for a while, its Zenoh liveliness; its heartbeat (the
``Health.heartbeat`` counter, fed to a :class:`HeartbeatWatch` by whoever holds a Zenoh session:
``deploy.stack.HealthWatch``) stands still instead. Such a service is killed (:meth:`Supervisor.kill`)
and restarted like a crashed one.
"""

from __future__ import annotations

import ctypes
import os
import platform
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from pydantic import BaseModel, ConfigDict, Field, ValidationError

LAUNCH_DIR = Path(__file__).resolve().parent / "launch"
REPO_ROOT = LAUNCH_DIR.parents[1]
BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 10.0
STABLE_AFTER_S = 30.0
STOP_GRACE_S = 3.0
HUNG_AFTER_S = 15.0  # a live process whose heartbeat stands still this long is hung [s]
# What every child gets on top of the supervisor's own environment, whatever that says: a
# lock-step episode must compute the same bits on any machine and under any caller.
# - One BLAS/OpenMP thread per service: several services share the cores anyway, and a threaded
#   BLAS splits its reductions by thread count (numpy's OpenBLAS and CasADi's bundled one alike).
# - Hash seed 0: set iteration order is the same in every process.
# - On x86-64, the kernels of an x86-64-v3 (AVX2 + FMA) CPU, whatever the CPU has beyond: numpy's
#   OpenBLAS picks its kernel by CPU (Haswell, SkylakeX, Zen, ...; dot and matmul round
#   differently), and numpy's own AVX-512 loops of exp, log, arctan2 and power differ from its
#   AVX2 ones in the last bit, which moved e2_smoke by 2 mm and 0.05 s. numpy warns at import
#   on a CPU without AVX-512 that it has nothing to disable.
CHILD_ENV = {
    "PYTHONUNBUFFERED": "1",
    "PYTHONHASHSEED": "0",
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
} | (
    {"OPENBLAS_CORETYPE": "Haswell", "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR"}
    if platform.machine().lower() in {"x86_64", "amd64"}
    else {}
)
CHILD_ENV_DROPPED = ("NPY_ENABLE_CPU_FEATURES",)  # numpy refuses to start with it beside NPY_DISABLE_...


def child_environment() -> dict[str, str]:
    """The supervisor's environment (PYTHONPATH and all) with ``CHILD_ENV`` laid over it."""
    return {k: v for k, v in os.environ.items() if k not in CHILD_ENV_DROPPED} | CHILD_ENV


class LaunchError(ValueError):
    """A launch profile that does not exist or does not validate."""


class ProcessSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(pattern=r"^[a-z0-9_\-]+$")
    module: str
    args: list[str] = []
    router: bool = Field(False, description="the Zenoh router: skipped when one is already running elsewhere")
    restart: bool = True


class LaunchFile(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    description: str = ""
    default_params: str = Field(
        "", description="params file relative to the repository root, the {params} used when none is given"
    )
    process: list[ProcessSpec]

    def with_default_params(self, variables: Mapping[str, str]) -> dict[str, str]:
        """``variables`` with ``params`` set to this profile's default when it is empty."""
        if variables.get("params") or not self.default_params:
            return dict(variables)
        return {**variables, "params": str(REPO_ROOT / self.default_params)}


def profile_path(profile: str) -> Path:
    path = Path(profile)
    if path.suffix == ".toml" and path.exists():
        return path
    candidate = LAUNCH_DIR / f"{profile}.toml"
    if not candidate.exists():
        known = ", ".join(sorted(p.stem for p in LAUNCH_DIR.glob("*.toml")))
        raise LaunchError(f"no launch profile {profile!r} (known: {known})")
    return candidate


def load_launch(profile: str) -> LaunchFile:
    path = profile_path(profile)
    try:
        launch = LaunchFile.model_validate(tomllib.loads(path.read_text()))
    except (tomllib.TOMLDecodeError, OSError) as error:
        raise LaunchError(f"{path}: {error}") from None
    except ValidationError as error:
        first = error.errors()[0]
        raise LaunchError(f"{path}: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    if launch.default_params and not (REPO_ROOT / launch.default_params).is_file():
        raise LaunchError(f"{path}: default_params {launch.default_params!r} is not a file under {REPO_ROOT}")
    return launch


def expand_args(args: list[str], variables: Mapping[str, str]) -> list[str]:
    expanded = []
    for arg in args:
        flag, eq, value = arg.partition("=")
        optional = eq and flag.startswith("--") and value.startswith("{") and value.endswith("}")
        if optional and not variables.get(value[1:-1], ""):
            continue
        try:
            expanded.append(arg.format_map(variables))
        except KeyError as error:
            raise LaunchError(f"launch argument {arg!r} uses unknown variable {error}") from None
    return expanded


class HeartbeatWatch:
    """Which services are hung: alive by pid, heartbeat unchanged for ``hung_after_s``.

    Pure bookkeeping (times are passed in). Only a heartbeat seen from the child's current pid
    counts, so a service that is still starting is never flagged, and a restart starts afresh.
    """

    def __init__(self, hung_after_s: float = HUNG_AFTER_S) -> None:
        self.hung_after_s = hung_after_s
        self._seen: dict[str, tuple[int, int, float]] = {}  # name -> (pid, heartbeat, since when)

    def beat(self, name: str, pid: int, heartbeat: int, now: float) -> None:
        seen = self._seen.get(name)
        if seen is None or seen[:2] != (pid, heartbeat):
            self._seen[name] = (pid, heartbeat, now)

    def hung(self, pids: Mapping[str, int | None], now: float) -> list[str]:
        """Services whose live process (``pids``: the supervisor's view) has not beaten lately."""
        return sorted(
            name
            for name, (pid, _, since) in self._seen.items()
            if pids.get(name) == pid and now - since > self.hung_after_s
        )

    def forget(self, name: str) -> None:
        self._seen.pop(name, None)


def _die_with_parent() -> None:
    """In the child before exec: SIGKILL me when the supervisor dies (Linux prctl)."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


@dataclass
class Child:
    spec: ProcessSpec
    argv: list[str]
    log_path: Path
    process: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None
    restarts: int = 0
    failures_in_row: int = 0
    started_at: float = 0.0
    restart_at: float | None = None
    exit_codes: list[int] = field(default_factory=list)

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None and self.process.poll() is None else None


class Supervisor:
    """Runs one launch profile; use as a context manager or call start/poll/stop."""

    def __init__(
        self,
        launch: LaunchFile,
        variables: Mapping[str, str],
        log_dir: Path,
        start_router: bool = True,
        echo: bool = False,
    ) -> None:
        self.log_dir = log_dir
        self.echo = echo
        variables = launch.with_default_params(variables)
        self.children = [
            Child(
                spec,
                [sys.executable, "-m", spec.module, *expand_args(spec.args, variables)],
                log_dir / f"{spec.name}.log",
            )
            for spec in launch.process
            if start_router or not spec.router
        ]
        self._stopping = False

    def _say(self, text: str) -> None:
        if self.echo:
            print(f"supervisor: {text}", file=sys.stderr, flush=True)

    def _spawn(self, child: Child) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        if child.log is None:
            child.log = open(child.log_path, "ab")  # noqa: SIM115 - kept open for the child's life
        child.process = subprocess.Popen(
            child.argv,
            stdout=child.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=_die_with_parent,
            env=child_environment(),
        )
        child.started_at = time.monotonic()
        child.restart_at = None
        self._say(f"started {child.spec.name} (pid {child.process.pid}), log {child.log_path}")

    def start(self) -> None:
        for child in self.children:
            self._spawn(child)
            if child.spec.router:
                time.sleep(0.3)  # let the router bind before peers dial it

    def poll(self) -> list[str]:
        """Reap and restart crashed children; return one event line per change."""
        events = []
        now = time.monotonic()
        for child in self.children:
            process = child.process
            if process is not None and process.poll() is not None:
                code = process.returncode
                child.exit_codes.append(code)
                child.process = None
                if self._stopping or not child.spec.restart:
                    continue
                stable = now - child.started_at > STABLE_AFTER_S
                child.failures_in_row = 1 if stable else child.failures_in_row + 1
                delay = min(BACKOFF_START_S * 2 ** (child.failures_in_row - 1), BACKOFF_MAX_S)
                child.restart_at = now + delay
                events.append(f"{child.spec.name} exited with {code}; restart in {delay:.1f} s")
            elif process is None and child.restart_at is not None and now >= child.restart_at:
                child.restarts += 1
                self._spawn(child)
                events.append(f"{child.spec.name} restarted (restart #{child.restarts})")
        for event in events:
            self._say(event)
        return events

    def kill(self, name: str, why: str) -> str:
        """SIGKILL one child (a hung one: SIGKILL works on a stopped process); poll restarts it."""
        for child in self.children:
            if child.spec.name == name and child.process is not None and child.process.poll() is None:
                child.process.kill()
                event = f"{name} (pid {child.process.pid}) {why}: killed"
                self._say(event)
                return event
        return f"{name}: not running"

    def status(self) -> dict[str, dict[str, object]]:
        return {c.spec.name: {"pid": c.pid, "restarts": c.restarts, "log": str(c.log_path)} for c in self.children}

    def stop(self) -> None:
        """SIGTERM everything (router last), wait, SIGKILL the rest, reap all."""
        self._stopping = True
        ordered = [c for c in self.children if not c.spec.router] + [c for c in self.children if c.spec.router]
        for group in (ordered[:-1], ordered[-1:]) if ordered and ordered[-1].spec.router else (ordered,):
            for child in group:
                if child.process is not None and child.process.poll() is None:
                    child.process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE_S
            for child in group:
                if child.process is None:
                    continue
                try:
                    child.process.wait(max(0.05, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    child.process.kill()
                    child.process.wait()
                    self._say(f"{child.spec.name} ignored SIGTERM: killed")
        for child in self.children:
            if child.log is not None:
                child.log.close()
                child.log = None

    def __enter__(self) -> Supervisor:
        self.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stop()
