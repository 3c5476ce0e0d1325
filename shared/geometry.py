"""Planar geometry shared by every service."""

from __future__ import annotations

import math


def wrap_angle(angle: float) -> float:
    """Angle wrapped to (-pi, pi] [rad]."""
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def parse_pose(text: str) -> tuple[float, ...]:
    """``x,y`` or ``x,y,yaw`` (as typed on a command line) as 2 or 3 floats; ValueError otherwise."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"expected numbers separated by commas, got {text!r}") from None
    if len(values) not in (2, 3) or not all(math.isfinite(v) for v in values):
        raise ValueError(f"expected finite x,y or x,y,yaw, got {text!r}")
    return values
