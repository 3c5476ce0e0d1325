"""The footprint's signed distance, compiled: ``shared.footprint.Footprint.paired_clearance_matrix``'s loop.

A module of its own because every process imports ``shared.footprint`` (the params name a
footprint), and numba's import costs about 0.5 s of CPU at each start: the tracker, the odometry
bridge, the tuner and the CLI never measure a distance, so they never import this.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@numba.njit(
    "float64[:, ::1](float64[:, ::1], float64[::1], float64[::1], float64[:, :, ::1], float64, float64)",
    cache=True,
    nogil=True,
)
def rectangle_distances(
    xy: FloatArray, cos: FloatArray, sin: FloatArray, points: FloatArray, half_length: float, half_width: float
) -> FloatArray:
    """Signed distance (m, n) of points (k, n, 2) to the rectangle at poses (x, y) (j, 2) with
    yaws given by their cosines and sines (j,), pose i against points i; a single pose or a
    single row of points stands for all (numpy's broadcasting). The operations are numpy's, in
    its order (``np.maximum`` and ``np.minimum`` with their NaN and signed-zero rules, libm's
    hypot), so the distances are the same to the last bit; the numpy version spent its time in
    the dozen temporary (m, n) arrays."""
    m, n = max(xy.shape[0], points.shape[0]), points.shape[1]
    out = np.empty((m, n))
    for i in range(m):
        pose = i if xy.shape[0] > 1 else 0
        row = i if points.shape[0] > 1 else 0
        x, y, c, s = xy[pose, 0], xy[pose, 1], cos[pose], sin[pose]
        for j in range(n):
            dx, dy = points[row, j, 0] - x, points[row, j, 1] - y
            qx = abs(c * dx + s * dy) - half_length  # into the body frame, folded into the first quadrant
            qy = abs((-s) * dx + c * dy) - half_width
            out_x = qx if qx >= 0.0 or qx != qx else 0.0  # np.maximum(q, 0.0)
            out_y = qy if qy >= 0.0 or qy != qy else 0.0
            larger = qx if qx >= qy or qx != qx else qy  # np.maximum(qx, qy)
            inside = larger if larger <= 0.0 or larger != larger else 0.0  # np.minimum(larger, 0.0)
            if out_y == 0.0:  # hypot(a, +-0) is fabs(a) (C99 F.9.4.3), and libm's hypot is slow
                outside = abs(out_x)
            elif out_x == 0.0:
                outside = abs(out_y)
            else:
                outside = math.hypot(out_x, out_y)
            out[i, j] = outside + inside
    return out
