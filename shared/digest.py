"""Episode digests: one sha256 per series, so two runs compare at a glance.

A series (the trajectory, the command series) is rounded to ``DIGEST_DECIMALS`` decimals
(1e-9), negative zeros are made positive, and the little-endian float64 bytes of the (rows, cols)
array in row order are hashed. Equal digests mean the series agree to 1e-9 everywhere; the farm
compares a re-run job with the original this way.
"""

from __future__ import annotations

import hashlib

import numpy as np
import numpy.typing as npt

DIGEST_DECIMALS = 9


def series_digest(series: npt.ArrayLike) -> str:
    """sha256 hex of the float64 bytes of ``series`` rounded to 1e-9."""
    rounded = np.round(np.asarray(series, dtype=np.float64), DIGEST_DECIMALS) + 0.0  # -0.0 -> 0.0
    return hashlib.sha256(np.ascontiguousarray(rounded, dtype="<f8").tobytes()).hexdigest()
