"""The Zenoh side of a farm client: worker slots from liveliness, jobs out as queries, answers back.

The tuner (``FarmTuner``: trials x scenarios) and the evaluator (``FarmRun``: params sets x
episodes) drive the same workers the same way and differ only in what they ask and what a
result means. ``FarmClient`` holds the common part: the :class:`~services.tuner.farm.Dispatcher`
fed by the slots' liveliness tokens, one query per attempt with a cancellation token, and the
decoding of answers, all on the thread that calls :meth:`FarmClient.pump` (Zenoh callbacks only
put events on a queue). A subclass says which job an assignment is (:meth:`job_for`) and what to
do with a result (:meth:`on_result`) or with a job that has used up its attempts
(:meth:`on_given_up`).
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from services.tuner.farm import (
    DISPATCH_GRACE_S,
    FARM_WORKERS_ALL,
    Assignment,
    Dispatcher,
    Job,
    episode_wall_limit_s,
    parse_farm_token,
    slot_jobs_key,
)
from shared.schemas import EpisodeResult, JobResult, MessageError, TuningJob, decode, encode

PROGRESS_PERIOD_S = 0.5  # [s] refresh of the live status line on a terminal
LOG_PERIOD_S = 15.0  # [s] status line period when stderr is not a terminal


class Progress:
    """One live line on a terminal (redrawn with ``\\r``), a periodic line in a log file."""

    def __init__(self, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0
        self._shown = False

    def show(self, line: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < (PROGRESS_PERIOD_S if self.tty else LOG_PERIOD_S):
            return
        self._last = now
        if self.tty:
            self.stream.write(f"\r{line}\x1b[K")
            self._shown = True
        else:
            self.stream.write(f"{line}\n")
        self.stream.flush()

    def say(self, text: str) -> None:
        """A permanent line (a finished trial) above the live one."""
        self.stream.write(f"\r\x1b[K{text}\n" if self.tty and self._shown else f"{text}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self._shown:
            self.stream.write("\n")
            self.stream.flush()


class FarmClient:
    """Jobs to farm worker slots and their answers back; see the module docstring."""

    def __init__(
        self,
        session: zenoh.Session,
        dispatcher: Dispatcher,
        progress: Progress,
        poll: Callable[[], object] = lambda: None,
    ) -> None:
        self.session = session
        self.dispatcher = dispatcher
        self.progress = progress
        self.poll = poll
        self.workers: set[str] = set()
        self.hosts: dict[str, str] = {}  # worker slot -> the host it says it runs on (last answer)
        self.stop = threading.Event()
        self.events: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self._flight: dict[str, zenoh.CancellationToken] = {}
        self._subscriber = session.liveliness().declare_subscriber(FARM_WORKERS_ALL, self._on_token, history=True)

    # what a subclass decides
    def job_for(self, assignment: Assignment) -> tuple[TuningJob, float]:
        """The job of an assignment and the task's time budget [s]."""
        raise NotImplementedError

    def on_result(self, job: Job, result: EpisodeResult, worker: str) -> None:
        """A job's episode ran on ``worker`` (``<id>/<slot>`` of the slot the job was sent to; the
        router lets only the login ``worker-<id>`` serve it) with no stack failure."""
        raise NotImplementedError

    def on_given_up(self, job: Job, reason: str, worker: str) -> None:
        """A job failed on its last attempt."""
        raise NotImplementedError

    # Zenoh callbacks: hand over, never block
    def _on_token(self, sample: zenoh.Sample) -> None:
        self.events.put(("token", sample.kind == zenoh.SampleKind.PUT, str(sample.key_expr)))

    def _send(self, assignment: Assignment) -> None:
        job, time_budget_s = self.job_for(assignment)
        attempt = assignment.attempt
        token = zenoh.CancellationToken()
        self._flight[attempt] = token

        def on_reply(reply: zenoh.Reply) -> None:
            ok, err = reply.ok, reply.err
            if ok is not None:
                self.events.put(("reply", attempt, ok.payload.to_bytes(), ""))
            else:
                reason = err.payload.to_bytes().decode(errors="replace") if err is not None else "empty reply"
                self.events.put(("reply", attempt, None, reason))

        self.session.get(
            slot_jobs_key(*assignment.slot),
            zenoh.handlers.Callback(on_reply, lambda: self.events.put(("end", attempt, None, ""))),
            payload=encode(job),
            consolidation=zenoh.ConsolidationMode.NONE,  # hand the reply over at once
            timeout=episode_wall_limit_s(time_budget_s) + DISPATCH_GRACE_S,
            cancellation_token=token,
        )

    def forget(self, attempt: str) -> None:
        """Stop waiting for an attempt (cancels its query if still open)."""
        token = self._flight.pop(attempt, None)
        if token is not None and not token.is_cancelled:
            token.cancel()

    # the loop's steps
    def pump(self) -> None:
        """Handle the events of up to 0.2 s (at least one if any comes), then poll."""
        try:
            self._handle(self.events.get(timeout=0.2))
            while True:
                self._handle(self.events.get_nowait())
        except queue.Empty:
            pass
        self.poll()

    def dispatch(self) -> None:
        """Send every job the dispatcher can place on an idle slot."""
        for assignment in self.dispatcher.assign():
            self._send(assignment)

    def close(self) -> None:
        for attempt in list(self._flight):
            self.forget(attempt)
        self._subscriber.undeclare()
        self.progress.close()

    # event handling
    def _handle(self, event: tuple[Any, ...]) -> None:
        kind, *rest = event
        if kind == "token":
            present, key = rest
            parsed = parse_farm_token(key)
            if parsed is None:
                return
            worker, slot = parsed
            if slot is None:
                (self.workers.add if present else self.workers.discard)(worker)
            elif present:
                self.dispatcher.add_slot((worker, slot))
            else:
                for attempt in self.dispatcher.remove_slot((worker, slot)):
                    self.forget(attempt)
                    self.progress.say(f"worker slot {worker}/{slot} vanished: job {attempt} runs again")
            return
        attempt, payload, error = rest
        if attempt not in self._flight:
            return  # already answered, or abandoned
        self.forget(attempt)
        if kind == "end":  # finished without an answer: timed out or the worker died
            self._failed(attempt, "no answer from the worker slot (timeout or worker gone)", "")
        elif payload is None:
            self._failed(attempt, f"worker replied an error: {error}", "")
        else:
            self._answer(attempt, payload)

    def _answer(self, attempt: str, payload: bytes) -> None:
        slot = self.dispatcher.slot_of(attempt)
        worker = f"{slot[0]}/{slot[1]}" if slot is not None else ""  # who was asked, not who says so
        try:
            answer = decode(payload, JobResult, "job result")
        except MessageError as bad:
            self._failed(attempt, str(bad), worker)
            return
        result = answer.result
        if answer.host and worker:
            self.hosts[worker] = answer.host
        if answer.error or result is None:
            self._failed(attempt, answer.error or "no result", worker)
        elif result.stack_failure:
            self._failed(attempt, f"stack failure: {result.stack_failure}", worker)
        else:
            job = self.dispatcher.complete(attempt)
            if job is not None:
                self.on_result(job, result, worker)

    def _failed(self, attempt: str, reason: str, worker: str) -> None:
        failure = self.dispatcher.fail(attempt, reason)
        if failure is None:
            return
        said = f"{worker}: {reason}" if worker else reason
        if failure.retried:
            self.progress.say(f"job {attempt} failed ({said}); it runs again")
        else:
            self.on_given_up(failure.job, said, worker)
