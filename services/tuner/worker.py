"""Farm worker: K sim+stack slots serving tuning jobs over Zenoh (``navstack worker``).

Layout of one worker process:

* a *farm session* (Zenoh client mode) to the farm router, the tuner, with the credentials and
  TLS settings of ``--zenoh-config``. It holds the worker's liveliness token
  ``farm/workers/<id>``, one token per ready slot and the slots' job queryables;
* a *local router* (a second session, router mode, on a free loopback port) that only this
  worker's stack services connect to. Stack traffic (clouds, grids, the lock-step handshakes)
  therefore never crosses the network and the stack services need no farm credentials: Zenoh's
  user/password authentication applies to every link of a session, so the slots could not share
  the authenticated session anyway;
* per slot, a :class:`deploy.supervisor.Supervisor` running the ``sim`` launch profile under the
  namespace ``farm/slots/<id>/<slot>`` (children die with the worker: PR_SET_PDEATHSIG).

A slot's token exists only while all its services hold their liveliness tokens, so the tuner
never sends a job to a slot that is starting or restarting a service. A job becomes an
``EpisodeRequest`` with the base params plus the job's theta, the job's plant profile and
trajectory flag; the worker does not score, it replies the ``EpisodeResult`` (or the error) as
a ``JobResult``.

Identity: with credentials (``--zenoh-config`` holding ``usrpwd`` user ``worker-<id>``, written
by ``deploy/farm/make-secrets.sh``) the worker's id is ``<id>``: the farm router's access control
lets that login declare only ``farm/workers/<id>`` and ``farm/jobs/<id>/**``, so a worker cannot
claim another's id; ``--id`` must then match the login or be left out.

``--fault-lie`` is a deliberate fault injection for the farm's own tests: the worker reports
every episode better than it ran (:func:`lie`), which the tuner's re-run checks must catch.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import sys
import threading
import time
import tomllib
from functools import lru_cache
from pathlib import Path

import tomli_w
import zenoh

from deploy.stack import AliveWatcher, launch_variables
from deploy.supervisor import LaunchError, Supervisor, load_launch
from services.tuner.farm import (
    FarmError,
    check_worker_id,
    episode_wall_limit_s,
    slot_jobs_key,
    slot_namespace,
    slot_token,
    worker_token,
)
from shared.params import ParamsError, StackParams, parse_params
from shared.runtime.signals import stop_on_signals
from shared.runtime.zenoh_config import ConfigError, open_session
from shared.schemas import EpisodeRequest, EpisodeResult, JobResult, MessageError, StackKeys, decode, encode
from shared.schemas.messages import TuningJob
from shared.worlds import WorldError, load_world

log = logging.getLogger("navstack.worker")
READY_TIMEOUT_S = 120.0  # [s] a slot that is not alive after this long is restarted ...
MAX_READY_TIMEOUT_S = 600.0  # [s] ... and the wait doubles after each such restart up to this (a loaded host)
WORKER_LOGIN_PREFIX = "worker-"  # a worker's farm login is worker-<id>
LIE_FACTOR = 0.8  # --fault-lie reports times and path lengths at this share of the truth
CONNECT_RETRY_S = 1.0  # [s] between attempts to reach the farm router
WITHDRAW_WAIT_S = 5.0  # [s] a failing slot's reply waits this long at most for its token to go


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for the worker's local router)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def default_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


def login_of(config_file: Path | None) -> str | None:
    """The usrpwd user of a Zenoh config file, None without one."""
    if config_file is None:
        return None
    try:
        user = json.loads(zenoh.Config.from_file(str(config_file)).get_json("transport/auth/usrpwd/user"))
    except zenoh.ZError as error:  # a bad or missing file
        raise FarmError(f"{config_file}: cannot load Zenoh config: {error}") from None
    return str(user) if user else None


def resolve_worker_id(requested: str | None, login: str | None) -> str:
    """The id a worker claims: its login's (``worker-<id>``), or ``requested``, or host-pid."""
    if login is None:
        return requested or default_worker_id()
    if not login.startswith(WORKER_LOGIN_PREFIX) or len(login) == len(WORKER_LOGIN_PREFIX):
        raise FarmError(
            f"login {login!r} is not a worker login ({WORKER_LOGIN_PREFIX}<id>); "
            "deploy/farm/make-secrets.sh writes one config per worker"
        )
    own = login[len(WORKER_LOGIN_PREFIX) :]
    if requested is not None and requested != own:
        raise FarmError(f"--id {requested} but this worker logs in as {login}: the farm router lets it be {own} only")
    return check_worker_id(own)


def lie(result: EpisodeResult) -> EpisodeResult:
    """``--fault-lie``: the episode as a cheating worker would report it: faster and shorter."""
    return result.model_copy(
        update={
            "elapsed_s": result.elapsed_s * LIE_FACTOR,
            "path_length_m": result.path_length_m * LIE_FACTOR,
            "time_to_goal_s": None if result.time_to_goal_s is None else result.time_to_goal_s * LIE_FACTOR,
        }
    )


def open_farm_session(endpoint: str, config_file: Path | None, timeout_s: float) -> zenoh.Session:
    """Client session to the farm router, retried until ``timeout_s`` (the tuner may start later)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return open_session("client", connect=[endpoint], config_file=config_file)
        except ConfigError as error:
            raise FarmError(str(error)) from None
        except zenoh.ZError as error:  # refused, unreachable or not authenticated
            if time.monotonic() >= deadline:
                raise FarmError(
                    f"cannot join the farm router at {endpoint} within {timeout_s:.0f} s "
                    f"(not running, or credentials/TLS refused): {str(error).split(' at ')[0]}"
                ) from None
        time.sleep(CONNECT_RETRY_S)


@lru_cache(maxsize=64)
def task_time_budget_s(world: str, task: str) -> float:
    """The task's time budget [s]; ``FarmError`` for an unknown world or task (the job is bad)."""
    try:
        return float(load_world(world).task(task).time_budget_s)
    except WorldError as error:
        raise FarmError(str(error)) from None


@lru_cache(maxsize=8)
def _base_params(toml_text: str) -> StackParams:
    return parse_params(tomllib.loads(toml_text), "job base params") if toml_text else StackParams()


def episode_request(job: TuningJob) -> EpisodeRequest:
    """The episode a job stands for: base params (the job's, else the defaults) with the job's theta."""
    try:
        params = _base_params(job.base_params_toml).with_theta(job.theta)
    except (ParamsError, tomllib.TOMLDecodeError) as error:
        raise FarmError(f"job {job.job_id}: {error}") from None
    return EpisodeRequest(
        world=job.world,
        task=job.task,
        seed=job.seed,
        params_toml=tomli_w.dumps(params.model_dump()),
        record_trace=job.record_trace,
        plant=job.plant,
    )


class Slot:
    """One sim+stack instance of the worker, its token and the thread that runs its jobs."""

    def __init__(self, worker: Worker, index: int, expected: list[str]) -> None:
        self.worker = worker
        self.index = index
        self.keys = StackKeys(slot_namespace(worker.worker_id, index))
        self.supervisor = worker.make_supervisor(index)
        self.expected = expected
        self.watcher = AliveWatcher(worker.local, self.keys)
        self.token: zenoh.LivelinessToken | None = None
        self.started_at = 0.0
        self.ready_timeout_s = READY_TIMEOUT_S
        self.restart = threading.Event()  # set by the slot thread when its sim stopped answering
        self.queryable = worker.farm.declare_queryable(slot_jobs_key(worker.worker_id, index))
        self.thread = threading.Thread(target=self._serve, name=f"slot-{index}", daemon=True)

    @property
    def name(self) -> str:
        return f"{self.worker.worker_id}/{self.index}"

    def start(self) -> None:
        self.supervisor.start()
        self.started_at = time.monotonic()
        self.thread.start()

    def watch(self) -> None:
        """Main thread, every few 100 ms: restart crashed or hung services, keep the token in step."""
        for event in self.supervisor.poll():
            log.info("slot %s: %s", self.name, event)
        missing = set(self.expected) - self.watcher.alive
        if self.restart.is_set() or (missing and time.monotonic() - self.started_at > self.ready_timeout_s):
            if self.restart.is_set():
                why = "its sim stopped answering"
            else:
                why = f"not alive after {self.ready_timeout_s:.0f} s"
                self.ready_timeout_s = min(MAX_READY_TIMEOUT_S, 2.0 * self.ready_timeout_s)
            log.warning("slot %s: %s; restarting its services", self.name, why)
            self.restart.clear()
            self.withdraw()
            self.supervisor.stop()
            self.supervisor = self.worker.make_supervisor(self.index)
            self.supervisor.start()
            self.started_at = time.monotonic()
        elif not missing and self.token is None:
            self.token = self.worker.farm.liveliness().declare_token(slot_token(self.worker.worker_id, self.index))
            self.ready_timeout_s = READY_TIMEOUT_S
            log.info("slot %s: ready after %.1f s", self.name, time.monotonic() - self.started_at)
        elif missing and self.token is not None:
            self.withdraw()
            self.started_at = time.monotonic()
            log.warning("slot %s: not ready (missing %s)", self.name, ", ".join(sorted(missing)))

    def withdraw(self) -> None:
        """Stop announcing the slot: the tuner sends it no more jobs."""
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def _serve(self) -> None:
        """Slot thread: answer job queries one at a time (the FIFO keeps any second one waiting)."""
        for query in self.queryable:
            try:
                reply = self._run(query.payload.to_bytes() if query.payload else b"")
                if self.restart.is_set():
                    self._await_withdrawn()
                query.reply(slot_jobs_key(self.worker.worker_id, self.index), encode(reply))
            except Exception as error:  # a session closing under a running job (ZError), or a bug: the
                # slot thread must not die of it; the query ends unanswered and the tuner reruns the job
                log.warning("slot %s: job abandoned: %s", self.name, error)
            finally:
                query.drop()  # finalise now: the tuner sees the query end with this reply, not later

    def _await_withdrawn(self) -> None:
        """Before a failure caused by the slot itself is replied, let the main thread withdraw the
        slot's token: the tuner then hears the slot is gone and sends no more jobs to it (an
        unanswering sim would otherwise fail every attempt of a job within milliseconds)."""
        deadline = time.monotonic() + WITHDRAW_WAIT_S
        while self.token is not None and time.monotonic() < deadline:
            time.sleep(0.05)

    def _run(self, payload: bytes) -> JobResult:
        try:
            job = decode(payload, TuningJob, "job")
        except MessageError as error:
            return JobResult(job_id="", worker=self.name, error=str(error))
        log.info("slot %s: job %s started (%s/%s)", self.name, job.job_id, job.world, job.task)
        started = time.monotonic()
        try:
            request = episode_request(job)
            timeout = episode_wall_limit_s(task_time_budget_s(job.world, job.task))
        except FarmError as error:  # the job itself is bad: its params, world or task
            return JobResult(job_id=job.job_id, worker=self.name, error=str(error))
        result = self._episode(request, timeout)
        if isinstance(result, str):
            log.warning("slot %s: job %s failed: %s", self.name, job.job_id, result)
            return JobResult(job_id=job.job_id, worker=self.name, error=result)
        log.info("slot %s: job %s done in %.1f s", self.name, job.job_id, time.monotonic() - started)
        if self.worker.fault_lie:
            result = lie(result)
            log.warning("slot %s: job %s: FAULT INJECTION, reporting a false result", self.name, job.job_id)
        return JobResult(job_id=job.job_id, worker=self.name, result=result, host=socket.gethostname())

    def _episode(self, request: EpisodeRequest, timeout_s: float) -> EpisodeResult | str:
        """Run the episode on this slot's sim; the result, or why there is none."""
        replies = list(self.worker.local.get(self.keys.episode_run, payload=encode(request), timeout=timeout_s))
        if not replies:
            self.restart.set()  # a sim that neither answers nor dies is hung: start the slot afresh
            return f"no episode result from {self.keys.episode_run} within {timeout_s:.0f} s"
        ok, err = replies[0].ok, replies[0].err
        if ok is None:
            reason = err.payload.to_bytes().decode(errors="replace") if err is not None else "empty reply"
            return f"sim refused the episode: {reason}"
        try:
            return decode(ok.payload.to_bytes(), EpisodeResult, self.keys.episode_run)
        except MessageError as error:
            return str(error)


class Worker:
    """A farm worker; ``run`` blocks until SIGTERM/SIGINT (or ``stop``)."""

    def __init__(
        self,
        connect: str,
        slots: int,
        worker_id: str,
        zenoh_config: Path | None,
        log_dir: Path,
        profile: str = "sim",
        connect_timeout_s: float = 30.0,
        fault_lie: bool = False,
    ) -> None:
        if slots < 1:
            raise FarmError(f"--slots must be >= 1, got {slots}")
        self.worker_id = check_worker_id(worker_id)
        self.fault_lie = fault_lie
        self.log_dir = log_dir
        try:
            self.launch = load_launch(profile)
        except LaunchError as error:
            raise FarmError(str(error)) from None
        self.local_endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.farm = open_farm_session(connect, zenoh_config, connect_timeout_s)
        self.local = open_session("router", listen=[self.local_endpoint])
        self.token = self.farm.liveliness().declare_token(worker_token(self.worker_id))
        expected = [p.name for p in self.launch.process if not p.router]
        self.slots = [Slot(self, i, expected) for i in range(slots)]
        self._stop = threading.Event()

    def make_supervisor(self, slot: int) -> Supervisor:
        """The services of ``slot``, dialing the local router (which this process already runs)."""
        variables = launch_variables(slot_namespace(self.worker_id, slot), self.local_endpoint, None, realtime=False)
        return Supervisor(self.launch, variables, self.log_dir / str(slot), start_router=False)

    def stop(self, *_: object) -> None:
        self._stop.set()

    def run(self) -> None:
        log.info(
            "worker %s: %d slot(s), local router %s, logs in %s",
            self.worker_id,
            len(self.slots),
            self.local_endpoint,
            self.log_dir,
        )
        try:
            for slot in self.slots:
                slot.start()
            while not self._stop.wait(0.2):
                for slot in self.slots:
                    slot.watch()
        finally:
            self.close()

    def close(self) -> None:
        for slot in self.slots:
            slot.withdraw()
            slot.queryable.undeclare()
        self.token.undeclare()
        for slot in self.slots:
            slot.supervisor.stop()
        self.local.close()
        self.farm.close()


def worker_command(args: argparse.Namespace) -> int:
    """``navstack worker``: join the farm at ``--connect`` and serve jobs until SIGTERM/SIGINT."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s worker: %(message)s", stream=sys.stderr)
    worker_id = resolve_worker_id(args.id, login_of(args.zenoh_config))
    if args.fault_lie:
        log.warning("worker %s: FAULT INJECTION (--fault-lie): every result it reports is false", worker_id)
    worker = Worker(
        args.connect,
        args.slots,
        worker_id,
        args.zenoh_config,
        args.log_dir / worker_id,
        args.profile,
        args.connect_timeout,
        args.fault_lie,
    )
    stop_on_signals(worker.stop)
    worker.run()
    return 0
