"""shared.cells: first_per_cell picks what np.unique over the cell rows picks."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.cells import first_per_cell


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 3000), spread=st.floats(0.01, 50.0), step=st.floats(0.01, 1.0))
def test_first_per_cell_equals_unique_rows(seed: int, n: int, spread: float, step: float) -> None:
    points = np.random.default_rng(seed).normal(0.0, spread, (n, 2))
    points[: n // 3] = points[n // 3 : 2 * (n // 3)]  # repeats: the first of them must win
    cells = np.floor(points / step).astype(np.int64)
    _, first = np.unique(cells.reshape(-1, 2), axis=0, return_index=True)
    assert np.array_equal(first_per_cell(points, step), np.sort(first))


def test_first_per_cell_of_cells_beyond_int32_and_of_no_points() -> None:
    points = np.array([[3.0e9, 1.0], [3.0e9, 1.01], [-2.0, 5.0]])
    assert first_per_cell(points, 0.5).tolist() == [0, 2]
    assert first_per_cell(np.zeros((0, 2)), 0.1).tolist() == []
