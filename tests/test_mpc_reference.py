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
    horizon_obstacles,
    reference_trajectory,
    wrap_angle,
)
from shared.moving import Movers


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


def brute_force_half_planes(
    cloud: np.ndarray, position: np.ndarray, M: int, radius: float, candidates: int, voxel_m: float
) -> list[tuple[float, float, float, float]]:
    """The documented greedy selection, by plain loops: thin to the first return per voxel, keep the
    ``candidates`` nearest within ``radius``, then repeatedly take the nearest uncovered return."""
    cells: dict[tuple[int, int], tuple[float, float]] = {}
    for x, y in cloud[:, :2]:
        if math.isfinite(x) and math.isfinite(y):
            cells.setdefault((math.floor(x / voxel_m), math.floor(y / voxel_m)), (x, y))

    def distance(p: tuple[float, float]) -> float:
        return math.sqrt((position[0] - p[0]) ** 2 + (position[1] - p[1]) ** 2)

    ranked = sorted(cells.values(), key=distance)  # a stable sort: equal distances in input order
    alive = [p for p in ranked if distance(p) < radius][:candidates]
    planes: list[tuple[float, float, float, float]] = []
    while alive and len(planes) < M:
        px, py = alive.pop(0)  # the nearest one left
        length = math.dist((px, py), position)
        nx, ny = (position[0] - px) / length, (position[1] - py) / length
        planes.append((px, py, nx, ny))
        alive = [(qx, qy) for qx, qy in alive if nx * (qx - px) + ny * (qy - py) > voxel_m]
    return planes


def is_sentinel(plane: np.ndarray, position: np.ndarray) -> bool:
    """A unit-normal plane facing ``position`` from at least FAR_SENTINEL_M away."""
    return bool(np.isclose(np.hypot(*plane[2:]), 1.0) and plane[2:] @ (position - plane[:2]) >= FAR_SENTINEL_M)


@pytest.mark.parametrize(
    ("candidates", "voxel_m", "decimals"), [(128, 0.1, None), (30, 0.1, None), (10_000, 0.02, None), (30, 0.02, 1)]
)
def test_horizon_obstacles_match_a_brute_force_greedy_search_per_position(
    candidates: int, voxel_m: float, decimals: int | None
) -> None:
    """Also on a 0.1 m lattice (``decimals``=1, positions on it too), where many returns lie at
    equal distances: the nearest at a tie is the first in the returns' order, and the
    ``candidates`` cut keeps the first ones."""
    rng = np.random.default_rng(3)
    cloud = np.vstack((rng.uniform(-4, 4, size=(300, 3)), rng.normal(0.0, 0.4, size=(200, 3))))
    cloud[[5, 17]] = np.nan  # invalid returns are ignored
    positions = rng.uniform(-1.5, 1.5, size=(8, 2))
    if decimals is not None:
        cloud, positions = cloud.round(decimals), positions.round(decimals)
    got = horizon_obstacles(cloud, positions, M=4, radius=3.0, candidates=candidates, voxel_m=voxel_m)
    assert got.shape == (8, 4, 4)
    used = []
    for k, position in enumerate(positions):
        want = brute_force_half_planes(cloud, position, 4, 3.0, candidates, voxel_m)
        used.append(len(want))
        np.testing.assert_allclose(got[k, : len(want)], np.reshape(want, (-1, 4)), atol=1e-12)
        assert all(is_sentinel(got[k, j], position) for j in range(len(want), 4))
    assert max(used) == 4 and min(used) >= 2  # full and partly filled slot sets: not vacuous


def test_horizon_obstacles_fill_unused_slots_with_far_sentinels() -> None:
    cloud = np.array([[1.0, 0.0], [0.0, 2.0], [9.0, 9.0], [np.nan, 0.0]])
    positions = np.array([[0.0, 0.0], [0.0, 4.9]])
    got = horizon_obstacles(cloud, positions, M=4, radius=3.0)
    # From the origin: the plane x <= 1 does not cover (0, 2), which gets its own, y <= 2.
    np.testing.assert_allclose(got[0, :2], [[1.0, 0.0, -1.0, 0.0], [0.0, 2.0, 0.0, -1.0]])
    # From (0, 4.9) only (0, 2) is within 3 m.
    np.testing.assert_allclose(got[1, 0], [0.0, 2.0, 0.0, 1.0])
    assert all(is_sentinel(got[k, j], positions[k]) for k, j in [(0, 2), (0, 3), (1, 1), (1, 2), (1, 3)])
    empty = horizon_obstacles(np.empty((0, 3)), positions, M=3, radius=3.0)
    assert all(is_sentinel(empty[k, j], positions[k]) for k in range(2) for j in range(3))


def test_horizon_obstacles_keep_both_corridor_walls_for_every_state() -> None:
    # Walls y = 0.6 and y = -0.9 sampled every 3 cm at 8 heights (a LiDAR's rings), 2 mm range noise.
    rng = np.random.default_rng(5)
    xs = np.linspace(-3.0, 8.0, 367)
    wall = [np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, z)]) for y in (0.6, -0.9) for z in range(8)]
    cloud = np.vstack(wall) + rng.normal(0.0, 0.002, size=(16 * 367, 3))
    # A predicted trajectory down the corridor drifting across its centre line (y = -0.15).
    positions = np.column_stack([np.linspace(0.0, 5.0, 51), np.linspace(-0.5, 0.3, 51)])
    got = horizon_obstacles(cloud, positions, M=12, radius=3.0)
    for k, (x, y) in enumerate(positions):
        real = ~np.array([is_sentinel(plane, positions[k]) for plane in got[k]])
        d = np.einsum("ij,ij->i", got[k, :, 2:], (x, y) - got[k, :, :2])  # signed distance per slot
        upper, lower = real & (got[k, :, 1] > 0.5), real & (got[k, :, 1] < -0.8)
        assert upper.any() and lower.any() and np.all(upper | lower | ~real)
        # The nearest plane of each wall is the wall itself, to within the thinning and the noise.
        assert np.min(d[upper]) == pytest.approx(0.6 - y, abs=0.01)
        assert np.min(d[lower]) == pytest.approx(y + 0.9, abs=0.01)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: reference_trajectory(np.zeros((3, 3)), (0, 0, 0), 0.6, 10, 0.1), "shape"),
        (lambda: reference_trajectory(np.zeros((0, 2)), (0, 0, 0), 0.6, 10, 0.1), "shape"),
        (lambda: reference_trajectory(np.zeros((2, 2)), (0, 0), 0.6, 10, 0.1), "x0"),
        (lambda: reference_trajectory(np.array([[0, 0], [np.inf, 0]]), (0, 0, 0), 0.6, 10, 0.1), "non-finite"),
        (lambda: horizon_obstacles(np.zeros((4, 4)), np.zeros((2, 2)), 3, 3.0), "shape"),
        (lambda: horizon_obstacles(np.zeros((4, 2)), np.zeros((2, 2)), 0, 3.0), "M >= 1"),
        (lambda: horizon_obstacles(np.zeros((4, 2)), np.zeros((2, 2)), 3, 3.0, candidates=0), "candidates"),
        (lambda: horizon_obstacles(np.zeros((4, 2)), np.zeros((2, 2)), 3, 3.0, voxel_m=0.0), "voxel_m"),
        (lambda: horizon_obstacles(np.zeros((4, 2)), np.zeros(2), 3, 3.0), "positions"),
        (lambda: horizon_obstacles(np.zeros((4, 2)), np.array([[0.0, np.nan]]), 3, 3.0), "positions"),
    ],
)
def test_bad_input_raises_value_error(call: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        call()  # type: ignore[operator]


def test_horizon_obstacles_see_movers_where_they_will_be_at_each_position_s_time() -> None:
    # Position k at time t_k sees the static returns and the movers shifted by v * t_k: the same
    # planes as the brute-force greedy search on that union, position by position.
    rng = np.random.default_rng(8)
    static = rng.uniform(-4, 4, size=(150, 2))
    walker = rng.normal(0.0, 0.15, size=(12, 2)) + np.array([1.0, -1.5])
    movers = Movers(walker, np.repeat([[0.2, 1.2]], len(walker), axis=0))
    positions = np.column_stack([np.linspace(-1.0, 2.0, 9), np.zeros(9)])
    times = np.arange(9) * 0.3
    got = horizon_obstacles(
        static, positions, M=4, radius=3.0, candidates=10_000, voxel_m=1e-6, movers=movers, times=times
    )
    for k, position in enumerate(positions):
        union = np.vstack([static, movers.at(times[k])])
        want = brute_force_half_planes(union, position, 4, 3.0, 10_000, 1e-6)
        np.testing.assert_allclose(got[k, : len(want)], np.reshape(want, (-1, 4)), atol=1e-12)
    assert np.any(np.isin(got[..., 0], movers.at(times)[..., 0])), "some planes stand on a mover"
    # none, or no movers, is the static search exactly
    plain = horizon_obstacles(static, positions, M=4, radius=3.0)
    assert np.array_equal(
        horizon_obstacles(static, positions, M=4, radius=3.0, movers=Movers.none(), times=times), plain
    )
    with pytest.raises(ValueError, match="times"):
        horizon_obstacles(static, positions, M=4, radius=3.0, movers=movers, times=times[:3])
