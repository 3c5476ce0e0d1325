"""Footprint geometry against brute force: densely sampled rectangles and numerically integrated arcs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.footprint import Footprint, sweep_poses
from shared.params import StackParams, load_params
from tests.conftest import REPO

FOOTPRINT = Footprint(0.70, 0.31, 0.05)


def sampled_rectangle(footprint: Footprint, pose: tuple[float, float, float], step: float = 0.002) -> np.ndarray:
    """Every point of the rectangle on a fine lattice (inside and boundary), world frame."""
    xs = np.arange(-footprint.half_length_m, footprint.half_length_m + 1e-12, step)
    ys = np.arange(-footprint.half_width_m, footprint.half_width_m + 1e-12, step)
    xs = np.append(xs, footprint.half_length_m)
    ys = np.append(ys, footprint.half_width_m)
    gx, gy = np.meshgrid(xs, ys)
    body = np.column_stack([gx.ravel(), gy.ravel()])
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return body @ np.array([[c, s], [-s, c]]) + np.array(pose[:2])


def inside_rectangle(footprint: Footprint, pose: tuple[float, float, float], point: np.ndarray) -> bool:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    dx, dy = point[0] - pose[0], point[1] - pose[1]
    bx, by = c * dx + s * dy, -s * dx + c * dy
    return abs(bx) <= footprint.half_length_m and abs(by) <= footprint.half_width_m


@settings(max_examples=40, deadline=None)
@given(
    x=st.floats(-3, 3),
    y=st.floats(-3, 3),
    yaw=st.floats(-math.pi, math.pi),
    px=st.floats(-4, 4),
    py=st.floats(-4, 4),
)
def test_distance_matches_dense_sampling_outside(x: float, y: float, yaw: float, px: float, py: float) -> None:
    pose = (x, y, yaw)
    point = np.array([px, py])
    signed = FOOTPRINT.distance(pose, point[None, :])[0]
    if inside_rectangle(FOOTPRINT, pose, point):
        assert signed <= 1e-12
        # Inside: minus the distance to the nearest edge of the rectangle.
        c, s = math.cos(yaw), math.sin(yaw)
        bx, by = c * (px - x) + s * (py - y), -s * (px - x) + c * (py - y)
        to_edge = min(FOOTPRINT.half_length_m - abs(bx), FOOTPRINT.half_width_m - abs(by))
        assert signed == pytest.approx(-to_edge, abs=1e-9)
    else:
        brute = np.min(np.hypot(*(sampled_rectangle(FOOTPRINT, pose) - point).T))
        assert signed == pytest.approx(brute, abs=2e-3)
        assert signed >= brute - 2e-3


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 100_000), poses=st.integers(1, 40), points=st.integers(0, 300), paired=st.booleans())
def test_clearance_matrix_is_numpys_formula_to_the_last_bit(seed: int, poses: int, points: int, paired: bool) -> None:
    """The compiled distances are numpy's, element by element, to the bit: body-frame fold,
    np.maximum and np.minimum (NaN and signed zeros included), np.hypot; points on the edges and
    corners, at the centre, NaN and inf among them."""
    rng = np.random.default_rng(seed)
    footprint = Footprint()
    pose_array = np.column_stack([rng.normal(0.0, 2.0, (poses, 2)), rng.uniform(-7.0, 7.0, poses)])
    pose_array[0] = (0.0, 0.0, 0.0)
    hl, hw = footprint.half_length_m, footprint.half_width_m
    cloud = np.vstack([rng.normal(0.0, 2.0, (points, 2)), [[hl, hw], [-hl, 0.0], [0.0, -hw], [0.0, 0.0], [-0.0, hw]]])
    cloud[rng.integers(0, len(cloud), 2)] = rng.choice([np.nan, np.inf, -np.inf])
    pts = (
        np.repeat(cloud[None], poses, axis=0) + rng.normal(0.0, 0.01, (poses, len(cloud), 2)) if paired else cloud[None]
    )
    with np.errstate(invalid="ignore"):
        dx, dy = pts[..., 0] - pose_array[:, None, 0], pts[..., 1] - pose_array[:, None, 1]
        c, s = np.cos(pose_array[:, 2])[:, None], np.sin(pose_array[:, 2])[:, None]
        qx, qy = np.abs(c * dx + s * dy) - hl, np.abs(-s * dx + c * dy) - hw
        expected = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0)) + np.minimum(np.maximum(qx, qy), 0.0)
    assert footprint.paired_clearance_matrix(pose_array, pts).tobytes() == expected.tobytes()


def test_clearances_are_the_per_pose_minimum() -> None:
    rng = np.random.default_rng(3)
    poses = np.column_stack([rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7), rng.uniform(-3, 3, 7)])
    points = rng.uniform(-3, 3, (50, 2))
    got = FOOTPRINT.clearances(poses, points)
    for pose, value in zip(poses, got, strict=True):
        assert value == pytest.approx(FOOTPRINT.distance(pose, points).min())
        assert FOOTPRINT.clearance(pose, points) == pytest.approx(value)
    assert np.all(np.isinf(FOOTPRINT.clearances(poses, np.empty((0, 2)))))


def test_radii_and_corners() -> None:
    assert FOOTPRINT.inscribed_radius_m == pytest.approx(0.155)
    assert FOOTPRINT.circumscribed_radius_m == pytest.approx(math.hypot(0.35, 0.155))
    corners = FOOTPRINT.corners((1.0, 2.0, math.pi / 2))
    assert corners[0] == pytest.approx([1.0 - 0.155, 2.0 + 0.35])
    assert np.allclose(FOOTPRINT.distance((1.0, 2.0, math.pi / 2), corners), 0.0, atol=1e-12)
    # The circumscribed circle holds every corner; the inscribed one touches the long sides.
    assert np.allclose(np.hypot(*(corners - [1.0, 2.0]).T), FOOTPRINT.circumscribed_radius_m)


@pytest.mark.parametrize("count", [1, 2, 3, 5])
def test_covering_discs_cover_the_rectangle(count: int) -> None:
    centres, radius = FOOTPRINT.covering_discs(count)
    points = sampled_rectangle(FOOTPRINT, (0.0, 0.0, 0.0), step=0.005)
    nearest = np.min(
        np.hypot(points[:, None, 0] - centres[None, :, 0], points[:, None, 1] - centres[None, :, 1]), axis=1
    )
    assert np.all(nearest <= radius + 1e-9)
    # Tight: a slightly smaller radius leaves a corner uncovered.
    assert np.any(nearest > radius * 0.99)


@pytest.mark.parametrize("twist", [(0.8, 0.0, 0.0), (0.5, 0.3, 0.0), (0.6, -0.2, 1.2), (0.0, 0.0, -1.5)])
def test_sweep_matches_numerical_integration(twist: tuple[float, float, float]) -> None:
    pose = (0.4, -1.0, 0.7)
    got = sweep_poses(pose, twist, horizon_s=2.0, dt=0.1)
    assert got.shape == (21, 3)
    # Fine forward-Euler integration of the body twist in the world frame.
    steps = 20000
    h = 2.0 / steps
    x, y, yaw = pose
    for _ in range(steps):
        c, s = math.cos(yaw), math.sin(yaw)
        x += h * (twist[0] * c - twist[1] * s)
        y += h * (twist[0] * s + twist[1] * c)
        yaw += h * twist[2]
    assert got[-1] == pytest.approx([x, y, yaw], abs=2e-4)
    assert got[0] == pytest.approx(pose)


def test_bad_arguments_are_errors() -> None:
    with pytest.raises(ValueError, match="length_m"):
        Footprint(length_m=0.0)
    with pytest.raises(ValueError, match="margin_m"):
        Footprint(margin_m=float("nan"))
    with pytest.raises(ValueError, match="covering_discs"):
        FOOTPRINT.covering_discs(0)
    with pytest.raises(ValueError, match="sweep_poses"):
        sweep_poses((0, 0, 0), (1, 0, 0), horizon_s=1.0, dt=0.0)


def test_params_carry_the_footprint() -> None:
    assert StackParams().robot.footprint() == Footprint(0.70, 0.31, 0.05)
    assert load_params(REPO / "params" / "baseline.toml").robot == StackParams().robot
