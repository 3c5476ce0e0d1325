"""Study writes that survive a storage outage: a queue of writes flushed in order, with backoff.

The tuner decides in memory (a job's score, a finished trial) and puts the matching storage
writes here. :meth:`Outbox.flush` performs them in order; when the storage fails with an error
that a restarted or unreachable server gives (:func:`is_storage_error`), the failed write and
all after it stay queued and the next flush waits 1, 2, 4 ... up to ``MAX_BACKOFF_S`` seconds.
Jobs keep running meanwhile and their results join the queue, so nothing is lost; only after
``retry_s`` seconds without one successful write does :meth:`flush` raise :class:`FarmError`
(the study then holds what was written, and a resumed tuner re-runs the rest).

A retried write may have reached the server before its connection broke, so every write must be
safe to repeat: user attributes are overwritten, a tell skips a finished trial.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import optuna
import sqlalchemy.exc

from services.tuner.farm import FarmError

DEFAULT_STORAGE_RETRY_S = 300.0  # [s] how long the tuner keeps retrying an unreachable storage
FIRST_BACKOFF_S = 1.0  # [s]
MAX_BACKOFF_S = 30.0  # [s]
STORAGE_ERRORS: tuple[type[Exception], ...] = (
    optuna.exceptions.StorageInternalError,  # Optuna's wrapper of a failed commit or query
    sqlalchemy.exc.OperationalError,  # server gone, restarting, refusing connections; SQLite locked
    sqlalchemy.exc.InterfaceError,
    sqlalchemy.exc.DisconnectionError,
)


def is_storage_error(error: BaseException) -> bool:
    """An error a storage outage gives (worth retrying), not a bug or a bad value."""
    return isinstance(error, STORAGE_ERRORS)


def error_line(error: BaseException) -> str:
    """The error's class and the first line of its cause (psycopg2's message is the useful one)."""
    cause = error.__cause__ or error
    text = str(getattr(cause, "orig", None) or cause).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else type(cause).__name__}"


@dataclass
class Outage:
    since: float  # [s] monotonic time of the first failure
    retry_at: float  # [s] monotonic time of the next attempt
    backoff_s: float
    error: str


class Outbox:
    """Writes to the study, in order; see the module docstring."""

    def __init__(
        self,
        retry_s: float = DEFAULT_STORAGE_RETRY_S,
        say: Callable[[str], None] = lambda _: None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.retry_s = retry_s
        self.say = say
        self.clock = clock
        self.outage: Outage | None = None
        self._writes: deque[tuple[str, Callable[[], object]]] = deque()

    def put(self, what: str, write: Callable[[], object]) -> None:
        """Queue a write (``what`` names it in messages); it runs at the next :meth:`flush`."""
        self._writes.append((what, write))

    def __len__(self) -> int:
        return len(self._writes)

    @property
    def reachable(self) -> bool:
        """False while an outage lasts (writes wait, nothing new should be asked of the storage)."""
        return self.outage is None

    def flush(self, force: bool = False) -> None:
        """Perform the queued writes in order, unless an outage's backoff has not run out yet
        (``force``: try now anyway)."""
        if self.outage is not None and not force and self.clock() < self.outage.retry_at:
            return
        while self._writes:
            what, write = self._writes[0]
            if not self.attempt(what, write):
                return
            self._writes.popleft()

    def attempt(self, what: str, call: Callable[[], object]) -> bool:
        """Run one storage call; False (and the outage noted) when the storage failed."""
        try:
            call()
        except Exception as error:
            if not is_storage_error(error):
                raise
            self._failed(what, error)
            return False
        if self.outage is not None:
            down = self.clock() - self.outage.since
            self.say(f"storage reachable again after {down:.0f} s; {len(self._writes)} queued write(s) go through")
            self.outage = None
        return True

    def _failed(self, what: str, error: BaseException) -> None:
        now = self.clock()
        line = error_line(error)
        if self.outage is None:
            self.outage = Outage(now, now + FIRST_BACKOFF_S, FIRST_BACKOFF_S, line)
            self.say(f"storage unreachable, retrying ({what}: {line})")
            return
        down = now - self.outage.since
        if down >= self.retry_s:
            raise FarmError(
                f"storage unreachable for {down:.0f} s (limit {self.retry_s:.0f} s), last: {line}; "
                "run the same command again to resume"
            )
        backoff = min(MAX_BACKOFF_S, self.outage.backoff_s * 2.0)
        self.outage = Outage(self.outage.since, now + backoff, backoff, line)

    def status(self) -> str:
        """The status line's note during an outage ('' otherwise)."""
        if self.outage is None:
            return ""
        down = self.clock() - self.outage.since
        return f"storage unreachable, retrying ({down:.0f} s, {len(self._writes)} writes queued)"
