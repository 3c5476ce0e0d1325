"""The command watchdog every hop to the robot keeps: zero within ``STOP_WITHIN_S`` of silence.

The monitor, the sim (real time) and the robot adapter each hold one, so that the robot stops by
itself whichever process upstream dies or freezes. A hop checks it every ``WATCHDOG_PERIOD_S``
(the sim: every tick), so a command older than ``COMMAND_TIMEOUT_S`` is replaced by zero at most
``STOP_WITHIN_S`` after it arrived. After the one zero the hop stays silent until commands return:
a robot bridge sees an explicit stop, not a flood of them.
"""

from __future__ import annotations

import math

WATCHDOG_PERIOD_S = 0.05  # how often a hop checks [s]
STOP_WITHIN_S = 0.25  # the promise: zero at most this long after the last command [s]
COMMAND_TIMEOUT_S = STOP_WITHIN_S - WATCHDOG_PERIOD_S  # a command older than this is no command [s]
COMMAND_FUTURE_SLACK_S = 0.05  # a command stamped further ahead of this host's clock is no command [s]


def stamp_fresh(age_s: float, stale_after_s: float) -> bool:
    """Whether a command ``age_s`` old by its stamp (on this host's clock: the tracker stamps it)
    may move the robot: not older than ``stale_after_s`` (a replay, a delay) nor from the future."""
    return -COMMAND_FUTURE_SLACK_S <= age_s <= stale_after_s


class CommandWatchdog:
    """Wall-clock freshness of one command stream; times come from ``time.monotonic()``."""

    def __init__(self, timeout_s: float = COMMAND_TIMEOUT_S) -> None:
        self.timeout_s = timeout_s
        self._last = -math.inf
        self._tripped = True  # nothing to stop before the first command

    def feed(self, now: float) -> None:
        """A fresh command arrived."""
        self._last = now
        self._tripped = False

    def fresh(self, now: float) -> bool:
        return now - self._last <= self.timeout_s

    def expired(self, now: float) -> bool:
        """True once when the last command has grown too old (time to send the one zero)."""
        if self._tripped or self.fresh(now):
            return False
        self._tripped = True
        return True
