"""Sim-time ticks: the lock-step clock's arithmetic, in one place.

The sim advances in ticks of ``TICK_S`` (20 Hz, the fastest loop); every other loop's period is
a whole number of ticks.
"""

from __future__ import annotations

TICK_S = 0.05


def ticks(period_s: float) -> int:
    """A loop period in whole ticks (at least one)."""
    return max(1, round(period_s / TICK_S))


def tick_time(tick: int) -> float:
    return tick * TICK_S
