"""Planar geometry shared by every service."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray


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


def finite_mask(points: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether each row of (N, D) ``points`` is finite in every coordinate. Column by column: numpy
    reduces a short axis slowly, so ``np.all(np.isfinite(points), axis=1)`` took about ten times
    as long on a 5,760-return scan (0.16-0.2 ms against 0.02 ms)."""
    keep = np.ones(len(points), dtype=bool)
    for column in range(points.shape[1]):
        keep &= np.isfinite(points[:, column])
    return keep


def finite_rows(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rows of (N, D) ``points`` finite in every coordinate, in order (a new C-contiguous
    array). ``np.compress`` picks rows about four times as fast as boolean indexing does."""
    return np.compress(finite_mask(points), points, axis=0)
