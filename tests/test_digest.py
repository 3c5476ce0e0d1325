"""series_digest against hashlib over struct-packed doubles, and what it must and must not tell apart."""

from __future__ import annotations

import hashlib
import struct

import numpy as np

from shared.digest import series_digest


def _reference(rows: list[list[float]]) -> str:
    """sha256 of the rows' doubles, each rounded to 9 decimals by Python's own round."""
    values = [round(v, 9) + 0.0 for row in rows for v in row]
    return hashlib.sha256(struct.pack(f"<{len(values)}d", *values)).hexdigest()


def test_digest_is_sha256_of_the_rounded_float64_bytes() -> None:
    rng = np.random.default_rng(7)
    rows = (rng.normal(size=(40, 4)) * 10.0).tolist()
    assert series_digest(rows) == _reference(rows)
    assert series_digest(np.asarray(rows, dtype=np.float32).astype(np.float64)) != series_digest(rows)


def test_digest_ignores_what_rounding_removes_and_nothing_else() -> None:
    base = np.array([[0.0, 1.25, -3.5], [2.0, 0.1, 7.0]])
    assert series_digest(base) == series_digest(base + 1e-12)
    assert series_digest([[-0.0, 1e-12, -1e-12]]) == series_digest([[0.0, 0.0, 0.0]])
    moved = base.copy()
    moved[1, 2] += 2e-9
    assert series_digest(moved) != series_digest(base)
    assert series_digest(base[:1]) != series_digest(base)
    assert len(series_digest(np.empty((0, 3)))) == 64
