"""Reference trajectory (eq. 15) and obstacle selection against brute force and analytic values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.mpc.reference import (
    FAR_SENTINEL_M,
    advancing_start,
    closest_arc_length,
    nearest_obstacles,
    reference_trajectory,
    wrap_angle,
)


def test_straight_path_advances_at_v_ref_and_stops_at_the_end() -> None:
    path = np.array([[0.0, 0.0], [2.0, 0.0]])
    ref = reference_trajectory(path, (0.5, 0.3, 0.0), v_ref=0.5, N=50, dt=0.1)
    expected_x = np.minimum(0.5 + 0.05 * np.arange(51), 2.0)
    np.testing.assert_allclose(ref[:, 0], expected_x)
    np.testing.assert_allclose(ref[:, 1], 0.0)
    np.testing.assert_allclose(ref[:, 2], 0.0)


def test_l_turn_interpolates_and_takes_the_segment_tangent() -> None:
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    ref = reference_trajectory(path, (0.0, 0.0, 0.0), v_ref=1.0, N=15, dt=0.1)
    # s = 1.5 at k = 15: half way up the second segment, heading +y.
    np.testing.assert_allclose(ref[15], [1.0, 0.5, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(ref[5], [0.5, 0.0, 0.0], atol=1e-12)


def test_one_point_path_gives_a_constant_reference_with_the_robot_yaw() -> None:
    ref = reference_trajectory(np.array([[3.0, -1.0]]), (0.0, 0.0, 0.7), v_ref=0.6, N=10, dt=0.1)
    np.testing.assert_allclose(ref, np.tile([3.0, -1.0, 0.7], (11, 1)))


def test_yaw_is_unwrapped_next_to_the_robot_yaw_near_pi() -> None:
    # Path heading -x (tangent +pi), robot yaw just below -pi + 0.1: the reference must be near -pi.
    path = np.array([[0.0, 0.0], [-3.0, 0.0]])
    ref = reference_trajectory(path, (0.0, 0.0, -math.pi + 0.05), v_ref=0.6, N=5, dt=0.1)
    assert abs(ref[0, 2] - (-math.pi)) < 1e-12
    assert abs(wrap_angle(ref[0, 2] - math.pi)) < 1e-12


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=2, max_size=6), st.floats(-6, 6), st.floats(-6, 6)
)
def test_closest_arc_length_matches_dense_sampling(points: list[tuple[float, float]], px: float, py: float) -> None:
    path = np.array(points)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    if np.any(seg < 1e-3):
        return
    cumulative = np.concatenate(([0.0], np.cumsum(seg)))
    s_dense = np.linspace(0.0, cumulative[-1], 20001)
    dense = np.stack((np.interp(s_dense, cumulative, path[:, 0]), np.interp(s_dense, cumulative, path[:, 1])), 1)
    best = np.min(np.hypot(*(dense - (px, py)).T))
    s = closest_arc_length(path, np.array([px, py]))
    at_s = np.array([np.interp(s, cumulative, path[:, 0]), np.interp(s, cumulative, path[:, 1])])
    assert math.hypot(*(at_s - (px, py))) <= best + 1e-9


def test_advancing_start_is_clipped_between_the_robot_and_the_lead() -> None:
    path = np.array([[0.0, 0.0], [10.0, 0.0]])
    assert advancing_start(path, (2.0, 0.0), (2.4, 0.5), max_lead_m=1.0) == pytest.approx(2.4)
    assert advancing_start(path, (2.0, 0.0), (5.0, 0.0), max_lead_m=1.0) == pytest.approx(3.0)
    assert advancing_start(path, (2.0, 0.0), (1.0, 0.0), max_lead_m=1.0) == pytest.approx(2.0)


def test_nearest_obstacles_matches_a_brute_force_per_sector_search() -> None:
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-4, 4, size=(300, 3))
    pose = np.array([0.5, -0.2, 1.0])
    got = nearest_obstacles(cloud, pose, M=12, radius=3.0)
    expected = []
    for point in cloud[:, :2]:
        offset = point - pose[:2]
        sector = min(int((math.atan2(offset[1], offset[0]) + math.pi) / (2 * math.pi) * 12), 11)
        expected.append((sector, float(np.hypot(*offset)), tuple(point)))
    nearest = {}
    for sector, dist, point in sorted(expected, key=lambda e: e[1]):
        if dist <= 3.0:
            nearest.setdefault(sector, (dist, point))
    want = sorted(nearest.values())
    real = got[np.hypot(*(got - pose[:2]).T) < 100]
    np.testing.assert_allclose(sorted(map(tuple, real), key=lambda p: np.hypot(*(np.array(p) - pose[:2]))),
                               [p for _, p in want])


def test_nearest_obstacles_keeps_both_walls_of_a_corridor() -> None:
    xs = np.linspace(-3, 3, 200)
    cloud = np.vstack([np.column_stack([xs, np.full_like(xs, 0.6)]), np.column_stack([xs, np.full_like(xs, -0.9)])])
    got = nearest_obstacles(cloud, (0.0, 0.0, 0.0), M=12, radius=3.0)
    real = got[np.hypot(*got.T) < 100]
    assert (real[:, 1] > 0).any() and (real[:, 1] < 0).any()


def test_nearest_obstacles_fills_missing_slots_with_far_sentinels() -> None:
    cloud = np.array([[1.0, 0.0], [0.0, 2.0], [9.0, 9.0], [np.nan, 0.0]])
    got = nearest_obstacles(cloud, (0.0, 0.0, 0.0), M=4, radius=3.0)
    np.testing.assert_allclose(got[:2], [[1.0, 0.0], [0.0, 2.0]])
    assert np.all(np.hypot(*got[2:].T) >= FAR_SENTINEL_M)
    assert np.all(np.hypot(*nearest_obstacles(np.empty((0, 2)), (0, 0, 0), 3, 3.0).T) >= FAR_SENTINEL_M)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: reference_trajectory(np.zeros((3, 3)), (0, 0, 0), 0.6, 10, 0.1), "shape"),
        (lambda: reference_trajectory(np.zeros((0, 2)), (0, 0, 0), 0.6, 10, 0.1), "shape"),
        (lambda: reference_trajectory(np.zeros((2, 2)), (0, 0), 0.6, 10, 0.1), "x0"),
        (lambda: reference_trajectory(np.array([[0, 0], [np.inf, 0]]), (0, 0, 0), 0.6, 10, 0.1), "non-finite"),
        (lambda: nearest_obstacles(np.zeros((4, 4)), (0, 0, 0), 3, 3.0), "shape"),
        (lambda: nearest_obstacles(np.zeros((4, 2)), (0, 0, 0), 0, 3.0), "M >= 1"),
    ],
)
def test_bad_input_raises_value_error(call: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()  # type: ignore[operator]
