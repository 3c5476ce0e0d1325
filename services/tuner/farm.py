"""The tuning farm's protocol: key layout, job bookkeeping and the dispatcher state machine.

A *job* is one trial on one scenario (a world and a task). The tuner puts jobs in a queue and
hands each to an idle *slot* (one sim+stack instance of a worker). Slots announce themselves
with liveliness tokens ``farm/workers/<id>/<slot>``; a worker's own token is
``farm/workers/<id>``. A slot's queryable ``farm/jobs/<id>/<slot>`` takes a ``TuningJob`` and
replies a ``JobResult``.

:class:`Dispatcher` is the scheduling core of the tuner, free of Zenoh and Optuna so that its
rules can be tested directly:

* a job goes to at most one slot at a time; every hand-over is an *attempt* with its own id;
* a slot whose token disappears (its worker was killed) gives its job back to the front of the
  queue, and a late answer of that attempt is ignored (the attempt is stale);
* a failed attempt (error reply, stack failure, timeout) requeues the job until it has had
  ``max_attempts`` attempts; then the job, and so its trial, has failed. The retry goes to a slot
  it has not failed on while one is present, busy or idle: a SIGKILLed worker's dropped query
  fails the attempt before its token vanishes, and its idle-looking slot must not take the job back;
* a job may name workers that must not run it (``Job.exclude``: a re-run that checks a result
  goes to a different worker), and a *banned* worker (caught lying) gets no job at all: its
  slots are dropped, their jobs requeued, and its tokens ignored from then on.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

from shared.schemas.keys import FARM_WORKERS, farm_slot_jobs

DEFAULT_FARM_ENDPOINT = "tcp/127.0.0.1:7450"  # the farm router (the tuner), beside the stack's 7447
FARM_WORKERS_ALL = f"{FARM_WORKERS}/**"  # liveliness of every worker and slot
MAX_ATTEMPTS = 4  # hand-overs of one job before its trial counts as failed
EPISODE_GRACE_S = 60.0  # [s] a worker waits this long beyond its wall limit for the task's time budget
DISPATCH_GRACE_S = 90.0  # [s] the tuner waits longer than the worker, so the worker's error comes first
# [s of wall clock per s of sim time] a lock-step episode runs 2-3x faster than real time on an idle
# host, but 2-3x slower beside other work (load 15-25 on 2 cores: a 44 s clutter crossing took 100-120 s)
WALL_PER_SIM_S = 4.0
_WORKER_ID = re.compile(r"^[A-Za-z0-9_\-]+$")


def episode_wall_limit_s(time_budget_s: float) -> float:
    """How long a worker waits for its sim's episode of sim-time budget ``time_budget_s`` [s].

    Only a sim that neither answers nor dies meets this limit (a stalled stack ends its episode
    itself after the sim's ``--stall-timeout``), so it can be generous: a loaded host is slow, not
    hung, and an episode cut short there would fail its trial for nothing.
    """
    return WALL_PER_SIM_S * time_budget_s + EPISODE_GRACE_S


class FarmError(ValueError):
    """A farm that cannot run as asked (bad id, unreachable router, mismatched study); one line."""


def check_worker_id(worker_id: str) -> str:
    """Worker ids are one key segment, so ``farm/workers/<id>/<slot>`` parses back unambiguously."""
    if not _WORKER_ID.match(worker_id):
        raise FarmError(f"bad worker id {worker_id!r}: use letters, digits, '_' and '-'")
    return worker_id


def worker_token(worker_id: str) -> str:
    return f"{FARM_WORKERS}/{check_worker_id(worker_id)}"


def slot_token(worker_id: str, slot: int) -> str:
    return f"{worker_token(worker_id)}/{slot}"


def slot_jobs_key(worker_id: str, slot: int) -> str:
    return farm_slot_jobs(check_worker_id(worker_id), slot)


def slot_namespace(worker_id: str, slot: int) -> str:
    """Namespace of a slot's stack instance; under ``farm/slots/`` so it never meets farm keys."""
    return f"farm/slots/{check_worker_id(worker_id)}/{slot}"


SlotId = tuple[str, int]  # (worker id, slot index)


def parse_farm_token(key: str) -> tuple[str, int | None] | None:
    """``(worker, slot)`` of a slot token, ``(worker, None)`` of a worker token, else None."""
    parts = key.split("/")
    if parts[:2] != FARM_WORKERS.split("/") or len(parts) not in (3, 4) or not _WORKER_ID.match(parts[2]):
        return None
    if len(parts) == 3:
        return parts[2], None
    return (parts[2], int(parts[3])) if parts[3].isdigit() else None


def suite_weights(weights: Sequence[float]) -> list[float]:
    """Scenario weights w_s of eq. 16; a suite whose weights are all zero (``smoke``) weighs equally."""
    values = [float(w) for w in weights]
    if values and sum(values) <= 0.0:
        return [1.0] * len(values)
    return values


@dataclass(frozen=True)
class JobKey:
    """Which trial on which scenario."""

    trial: int
    world: str
    task: str

    @property
    def scenario(self) -> str:
        return f"{self.world}/{self.task}"


@dataclass(eq=False)  # a job is itself: two re-runs of one scenario are two jobs
class Job:
    key: JobKey
    attempts: int = 0  # hand-overs so far
    errors: list[str] = field(default_factory=list)
    exclude: frozenset[str] = frozenset()  # worker ids that must not run it (a check runs elsewhere)
    failed_on: set[SlotId] = field(default_factory=set)  # slots it failed on; a retry prefers others


@dataclass(frozen=True)
class Assignment:
    """One hand-over of ``job`` to ``slot``; answers carry ``attempt`` back."""

    attempt: str
    slot: SlotId
    job: Job


@dataclass(frozen=True)
class Failure:
    """A failed attempt: the job went back to the queue (``retried``) or has given up."""

    job: Job
    retried: bool


class Dispatcher:
    """Queue of jobs, idle and busy slots, and the attempts in flight (single-threaded)."""

    def __init__(self, max_attempts: int = MAX_ATTEMPTS) -> None:
        if max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {max_attempts}")
        self.max_attempts = max_attempts
        self._queue: deque[Job] = deque()
        self._slots: dict[SlotId, str | None] = {}  # slot -> attempt running there, None when idle
        self._flight: dict[str, Assignment] = {}
        self._counter = 0
        self.banned: set[str] = set()  # worker ids that get no job again

    # --- slots -------------------------------------------------------------------------------------

    def add_slot(self, slot: SlotId) -> None:
        if slot[0] not in self.banned:
            self._slots.setdefault(slot, None)

    def remove_slot(self, slot: SlotId) -> list[str]:
        """Forget a slot; its attempt (if any) is abandoned and its job goes to the queue's front."""
        attempt = self._slots.pop(slot, None)
        if attempt is None:
            return []
        assignment = self._flight.pop(attempt)
        assignment.job.errors.append(f"worker slot {slot[0]}/{slot[1]} vanished")
        self._queue.appendleft(assignment.job)
        return [attempt]

    def ban(self, worker: str) -> list[str]:
        """No more jobs for ``worker``: its slots go, their attempts are abandoned (jobs requeued)."""
        self.banned.add(worker)
        abandoned = []
        for slot in [s for s in self._slots if s[0] == worker]:
            abandoned += self.remove_slot(slot)
        return abandoned

    # --- jobs --------------------------------------------------------------------------------------

    def submit(self, job: Job) -> None:
        self._queue.append(job)

    def _runnable(self, slot: SlotId) -> Job | None:
        """The oldest queued job that ``slot`` may run."""
        return next((job for job in self._queue if self._may_run(slot, job)), None)

    def _may_run(self, slot: SlotId, job: Job) -> bool:
        """``slot``'s worker is not excluded, and ``job`` has not failed there while another slot is
        present (busy or idle) that the job has not failed on."""
        if slot[0] in job.exclude:
            return False
        return slot not in job.failed_on or all(s in job.failed_on or s[0] in job.exclude for s in self._slots)

    def assign(self) -> list[Assignment]:
        """Pair idle slots with queued jobs, oldest job first; slots in sorted order (deterministic)."""
        out = []
        for slot in sorted(s for s, attempt in self._slots.items() if attempt is None):
            job = self._runnable(slot)
            if job is None:
                continue
            self._queue.remove(job)
            job.attempts += 1
            self._counter += 1
            assignment = Assignment(f"{job.key.trial}:{job.key.scenario}#{self._counter}", slot, job)
            self._slots[slot] = assignment.attempt
            self._flight[assignment.attempt] = assignment
            out.append(assignment)
        return out

    def _release(self, attempt: str) -> Assignment | None:
        assignment = self._flight.pop(attempt, None)
        if assignment is not None and self._slots.get(assignment.slot) == attempt:
            self._slots[assignment.slot] = None
        return assignment

    def slot_of(self, attempt: str) -> SlotId | None:
        """The slot an attempt in flight was sent to (who runs it, as its token said)."""
        assignment = self._flight.get(attempt)
        return assignment.slot if assignment is not None else None

    def complete(self, attempt: str) -> Job | None:
        """The attempt answered; its job is done. None for a stale attempt (already given up on)."""
        assignment = self._release(attempt)
        return assignment.job if assignment is not None else None

    def fail(self, attempt: str, error: str) -> Failure | None:
        """The attempt failed: requeue its job, or give up after ``max_attempts``. None when stale."""
        assignment = self._release(attempt)
        if assignment is None:
            return None
        job = assignment.job
        job.errors.append(error)
        job.failed_on.add(assignment.slot)
        if job.attempts >= self.max_attempts:
            return Failure(job, retried=False)
        self._queue.appendleft(job)
        return Failure(job, retried=True)

    def drop_trial(self, trial: int) -> list[str]:
        """Remove every queued job of ``trial`` and abandon its attempts; returns those attempt ids."""
        self._queue = deque(job for job in self._queue if job.key.trial != trial)
        dropped = [a for a, assignment in self._flight.items() if assignment.job.key.trial == trial]
        for attempt in dropped:
            self._release(attempt)
        return dropped

    # --- counts ------------------------------------------------------------------------------------

    @property
    def slots(self) -> int:
        return len(self._slots)

    @property
    def idle_slots(self) -> int:
        return sum(attempt is None for attempt in self._slots.values())

    @property
    def in_flight(self) -> int:
        return len(self._flight)

    @property
    def queued(self) -> int:
        return len(self._queue)

    @property
    def runnable_now(self) -> int:
        """Queued jobs that an idle slot could take (0 right after :meth:`assign`)."""
        idle = [s for s, attempt in self._slots.items() if attempt is None]
        return sum(any(self._may_run(s, job) for s in idle) for job in self._queue)

    def withdraw(self, job: Job) -> None:
        """Take a queued job out of the queue (it will not run)."""
        self._queue.remove(job)

    def homeless(self) -> list[Job]:
        """Queued jobs that no slot present may run (they wait for another worker to join)."""
        workers = {s[0] for s in self._slots}
        return [job for job in self._queue if not workers - job.exclude]
