"""Sensor-to-odom transform against hand-computed rotations and scipy; pose history vs np.interp."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.ros2_adapter.frames import PoseHistory, cloud_to_odom
from shared.sensor_mount import GO2_L1_EXTRINSIC, SensorExtrinsic

HALF_PI = math.pi / 2


@pytest.mark.parametrize(
    ("extrinsic", "point", "expected"),
    [
        # yaw +90 deg: sensor x -> body y
        (SensorExtrinsic(yaw=HALF_PI), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
        # pitch +90 deg about y: x -> -z, z -> x
        (SensorExtrinsic(pitch=HALF_PI), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
        (SensorExtrinsic(pitch=HALF_PI), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)),
        # roll +90 deg about x: y -> z
        (SensorExtrinsic(roll=HALF_PI), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        # roll then yaw (fixed axes): y -roll-> z -yaw-> z
        (SensorExtrinsic(roll=HALF_PI, yaw=HALF_PI), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
        # pitch 180 deg (inverted sensor) with an offset
        (SensorExtrinsic(x=0.3, z=0.1, pitch=math.pi), (1.0, 2.0, 3.0), (0.3 - 1.0, 2.0, 0.1 - 3.0)),
    ],
)
def test_extrinsic_hand_computed(extrinsic, point, expected) -> None:
    out = cloud_to_odom(np.array([point]), extrinsic, (0.0, 0.0, 0.0))
    np.testing.assert_allclose(out[0], expected, atol=1e-12)


def test_rotation_matches_scipy_fixed_axis_xyz() -> None:
    rng = np.random.default_rng(0)
    for roll, pitch, yaw in rng.uniform(-math.pi, math.pi, size=(20, 3)):
        expected = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()
        got = SensorExtrinsic(roll=roll, pitch=pitch, yaw=yaw).rotation()
        np.testing.assert_allclose(got, expected, atol=1e-12)


def test_body_pose_applied_after_extrinsic() -> None:
    # sensor 0.3 m ahead, 0.1 m up; robot at (1, 2) facing +y: a point 1 m ahead of the
    # sensor is 1.3 m ahead of the body, i.e. at (1, 3.3) in odom, 0.1 m up.
    out = cloud_to_odom(np.array([[1.0, 0.0, 0.0]]), SensorExtrinsic(x=0.3, z=0.1), (1.0, 2.0, HALF_PI))
    np.testing.assert_allclose(out, [[1.0, 3.3, 0.1]], atol=1e-12)


def test_full_transform_matches_scipy_composition() -> None:
    rng = np.random.default_rng(1)
    ext = SensorExtrinsic(x=0.2, y=-0.05, z=0.4, roll=0.1, pitch=2.5, yaw=-0.3)
    pose = (3.0, -1.0, 2.2)
    pts = rng.normal(size=(200, 3)).astype(np.float32)
    body = Rotation.from_euler("xyz", [ext.roll, ext.pitch, ext.yaw]).apply(pts.astype(float))
    body += [ext.x, ext.y, ext.z]
    expected = Rotation.from_euler("z", pose[2]).apply(body) + [pose[0], pose[1], 0.0]
    got = cloud_to_odom(pts, ext, pose)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, expected, atol=1e-5)


def test_go2_default_dome_looks_forward_down() -> None:
    # The inverted L1: its dome axis (sensor +z) points down and a little forward in the
    # body frame, and the sensor sits ahead of the body origin.
    origin = cloud_to_odom(np.zeros((1, 3)), GO2_L1_EXTRINSIC, (0.0, 0.0, 0.0))[0]
    axis = cloud_to_odom(np.array([[0.0, 0.0, 1.0]]), GO2_L1_EXTRINSIC, (0.0, 0.0, 0.0))[0] - origin
    assert axis[2] < -0.9 and 0.1 < axis[0] < 0.4 and axis[1] == pytest.approx(0.0)
    assert origin[0] > 0.2


def test_bad_inputs_raise_value_error() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        cloud_to_odom(np.zeros((3, 2)), GO2_L1_EXTRINSIC, (0, 0, 0))
    with pytest.raises(ValueError, match="finite"):
        cloud_to_odom(np.zeros((3, 3)), GO2_L1_EXTRINSIC, (0, math.nan, 0))
    with pytest.raises(ValueError, match="finite"):
        SensorExtrinsic(x=math.inf)
    with pytest.raises(ValueError, match="capacity"):
        PoseHistory(capacity=1)


# ------------------------------------------------------------------------------ history


def test_interpolation_matches_np_interp() -> None:
    rng = np.random.default_rng(2)
    stamps = np.cumsum(rng.uniform(0.01, 0.05, size=50))
    xs, ys = rng.normal(size=50), rng.normal(size=50)
    yaws = np.clip(np.cumsum(rng.normal(scale=0.05, size=50)), -3.0, 3.0)
    hist = PoseHistory(max_gap_s=0.1)
    for t, x, y, a in zip(stamps, xs, ys, yaws, strict=True):
        assert hist.push(float(t), float(x), float(y), float(a))
    queries = rng.uniform(stamps[0], stamps[-1], size=100)
    for q in queries:
        pose = hist.pose_at(float(q))
        assert pose is not None
        np.testing.assert_allclose(pose, [np.interp(q, stamps, v) for v in (xs, ys, yaws)], atol=1e-12)


def test_yaw_interpolates_across_pi() -> None:
    hist = PoseHistory()
    hist.push(0.0, 0.0, 0.0, 3.0)
    hist.push(0.1, 0.0, 0.0, -3.0)  # 0.283 rad further, the short way through pi
    pose = hist.pose_at(0.05)
    assert pose is not None
    assert abs(pose[2]) == pytest.approx(math.pi, abs=1e-12)
    pose = hist.pose_at(0.025)
    assert pose is not None and pose[2] == pytest.approx(3.0 + 0.25 * (2 * math.pi - 6.0), abs=1e-12)


def test_clamp_and_gaps() -> None:
    hist = PoseHistory(max_gap_s=0.2)
    assert hist.pose_at(1.0) is None  # empty
    hist.push(1.0, 1.0, 0.0, 0.0)
    hist.push(1.1, 2.0, 0.0, 0.0)
    hist.push(2.0, 3.0, 0.0, 0.0)  # 0.9 s dropout before this sample
    assert hist.pose_at(0.85) == (1.0, 0.0, 0.0)  # clamped to the oldest
    assert hist.pose_at(0.7) is None  # too far before
    assert hist.pose_at(2.15) == (3.0, 0.0, 0.0)  # clamped to the newest
    assert hist.pose_at(2.3) is None  # stale
    assert hist.pose_at(1.5) is None  # inside the dropout
    assert hist.pose_at(1.1) == (2.0, 0.0, 0.0)  # exact sample


def test_out_of_order_refused_and_capacity_trims_oldest() -> None:
    hist = PoseHistory(capacity=4, max_gap_s=0.5)
    assert hist.push(1.0, 0.0, 0.0, 0.0)
    assert not hist.push(1.0, 5.0, 0.0, 0.0)  # repeated stamp
    assert not hist.push(0.5, 5.0, 0.0, 0.0)  # older
    assert not hist.push(math.nan, 5.0, 0.0, 0.0)
    for k in range(1, 30):
        assert hist.push(1.0 + 0.1 * k, float(k), 0.0, 0.0)
    assert 4 <= len(hist) <= 8
    assert hist.pose_at(1.0) is None  # trimmed away, and far from the oldest kept sample
    pose = hist.pose_at(3.85)
    assert pose is not None and pose[0] == pytest.approx(28.5)
