"""Collision monitor core: stops at posts from any heading, slows beside them, never adds speed.

Closed-loop checks drive a plant of their own (one tick of delay and a first-order velocity lag,
as the sim's nominal plant) with the monitor's output and measure the footprint's clearance with
the rectangle distance evaluated independently here (shapely-free, from the body-frame box).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.monitor.core import (
    BLIND_RECOVERY_SCANS,
    BLIND_SECTORS,
    SWEEP_DT_S,
    BlindCheck,
    check_command,
    height_band,
    near_sweep,
    obstacle_points,
    sector_returns,
    sectors_ahead,
    stoppable_speed,
    within_reach,
)
from shared.footprint import Footprint, sweep_poses
from shared.moving import Movers
from shared.params import MonitorParams

FOOTPRINT = Footprint()
PARAMS = MonitorParams()
TICK = 0.05
TAU = 0.12  # the sim's nominal velocity lag [s]


def post(x: float, y: float, radius: float = 0.03, count: int = 12) -> np.ndarray:
    angles = np.linspace(0.0, 2.0 * math.pi, count, endpoint=False)
    return np.column_stack([x + radius * np.cos(angles), y + radius * np.sin(angles)])


def box_distance(pose: np.ndarray, points: np.ndarray) -> float:
    """Least distance from the bare rectangle at ``pose`` to the points (0 when one is inside)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rel = points - pose[:2]
    bx = np.abs(c * rel[:, 0] + s * rel[:, 1]) - FOOTPRINT.half_length_m
    by = np.abs(-s * rel[:, 0] + c * rel[:, 1]) - FOOTPRINT.half_width_m
    return float(np.min(np.hypot(np.maximum(bx, 0.0), np.maximum(by, 0.0))))


def drive(pose: np.ndarray, command: tuple[float, float, float], points: np.ndarray, seconds: float):
    """Run the monitor in the loop; return (least clearance, final velocity, actions taken)."""
    velocity = np.zeros(3)
    delayed = np.zeros(3)
    least = box_distance(pose, points)
    actions = []
    for _ in range(round(seconds / TICK)):
        decision = check_command(command, pose, points, FOOTPRINT, PARAMS)
        actions.append(decision.action)
        # One tick of delay, then a first-order lag; substeps keep the integration honest.
        target, delayed = delayed, np.array(decision.command)
        for _ in range(5):
            velocity = velocity + (target - velocity) * (TICK / 5) / TAU
            pose = sweep_poses(pose, velocity, TICK / 5, TICK / 5)[-1]
            least = min(least, box_distance(pose, points))
    return least, velocity, actions


@settings(max_examples=60, deadline=None)
@given(
    yaw=st.floats(-math.pi, math.pi),
    heading=st.floats(-math.pi, math.pi),
    speed=st.floats(0.2, 1.0),
    distance=st.floats(0.8, 3.0),
)
def test_a_command_aimed_at_a_post_is_stopped_before_contact_from_any_heading(
    yaw: float, heading: float, speed: float, distance: float
) -> None:
    # Body-frame direction of travel within the Go2's box (vy up to 0.5 m/s, reverse up to 0.5 m/s).
    vx, vy = speed * math.cos(heading), 0.5 * speed * math.sin(heading)
    vx = max(vx, -0.5)
    pose = np.array([0.0, 0.0, yaw])
    world = np.array([math.cos(yaw) * vx - math.sin(yaw) * vy, math.sin(yaw) * vx + math.cos(yaw) * vy])
    along = world / np.linalg.norm(world)
    reach = FOOTPRINT.half_length_m if abs(vx) >= abs(vy) else FOOTPRINT.half_width_m
    points = post(*(along * (distance + reach)))
    least, velocity, actions = drive(pose, (vx, vy, 0.0), points, distance / math.hypot(vx, vy) + 4.0)
    assert least > 0.0  # never touches the post
    assert "stop" in actions and actions[-1] == "stop"
    assert np.abs(velocity).max() < 0.02  # and has come to rest


def test_a_turning_command_into_a_post_is_stopped_before_a_corner_touches() -> None:
    # Turning in place: the front-left corner swings into a post beside it.
    corner = np.array([FOOTPRINT.half_length_m, FOOTPRINT.half_width_m])
    points = post(*(corner + [0.0, 0.12]))
    least, velocity, actions = drive(np.zeros(3), (0.0, 0.0, 1.2), points, 5.0)
    assert least > 0.0 and actions[-1] == "stop" and abs(velocity[2]) < 0.02


def test_a_command_passing_close_beside_a_post_is_slowed_not_turned() -> None:
    # The side passes 3 cm from the post, inside the 5 cm margin: slowed, same direction.
    y = FOOTPRINT.half_width_m + 0.03 + 0.03
    decision = check_command((0.8, 0.0, 0.0), (0.0, 0.0, 0.0), post(0.6, y), FOOTPRINT, PARAMS)
    assert decision.action == "slow" and 0.0 < decision.scale < 1.0
    assert decision.command[1:] == (0.0, 0.0) and 0.0 < decision.command[0] < 0.8
    # With 10 cm to spare it passes untouched.
    y = FOOTPRINT.half_width_m + 0.10 + 0.03
    least, _, actions = drive(np.zeros(3), (0.8, 0.0, 0.0), post(1.5, y), 4.0)
    assert set(actions) == {""} and least > 0.09


def test_time_to_contact_of_a_straight_approach_matches_the_geometry() -> None:
    for gap in (0.2, 0.42, 0.6):
        points = post(FOOTPRINT.half_length_m + FOOTPRINT.margin_m + gap + 0.03, 0.0)
        decision = check_command((0.5, 0.0, 0.0), (0.0, 0.0, 0.0), points, FOOTPRINT, PARAMS)
        expected = gap / 0.5  # the margin reaches the post's face
        assert expected - SWEEP_DT_S - 1e-9 <= decision.time_to_contact_s <= expected + 1e-9
        allowed = stoppable_speed(0.5 * decision.time_to_contact_s, PARAMS.decel_mps2, PARAMS.latency_s)
        assert math.isclose(decision.command[0], min(0.5, allowed))


def test_an_isolated_return_is_no_obstacle_but_a_few_are() -> None:
    ahead = np.array([[0.6, 0.0]])
    assert check_command((0.5, 0.0, 0.0), (0.0, 0.0, 0.0), ahead, FOOTPRINT, PARAMS).action == ""
    cluster = np.repeat(ahead, PARAMS.min_points, axis=0)
    assert check_command((0.5, 0.0, 0.0), (0.0, 0.0, 0.0), cluster, FOOTPRINT, PARAMS).action != ""


def test_moving_away_from_or_along_something_already_close_is_never_held() -> None:
    wall = np.column_stack([np.linspace(-2.0, 2.0, 200), np.full(200, FOOTPRINT.half_width_m + 0.02)])
    for command in ((0.8, 0.0, 0.0), (-0.4, 0.0, 0.0), (0.0, -0.3, 0.0)):
        assert check_command(command, (0.0, 0.0, 0.0), wall, FOOTPRINT, PARAMS).action == ""
    assert check_command((0.0, 0.3, 0.0), (0.0, 0.0, 0.0), wall, FOOTPRINT, PARAMS).action == "stop"


command_axis = st.floats(-2.0, 2.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(
    command=st.tuples(command_axis, command_axis, st.floats(-3.0, 3.0)),
    pose=st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi)),
    points=st.lists(st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)), max_size=40),
    repeat=st.integers(1, 4),
)
def test_the_monitor_never_raises_a_speed_or_flips_a_sign(command, pose, points, repeat) -> None:
    xy = np.repeat(np.array(points, dtype=float).reshape(-1, 2), repeat, axis=0)
    decision = check_command(command, pose, xy, FOOTPRINT, PARAMS)
    for before, after in zip(command, decision.command, strict=True):
        assert abs(after) <= abs(before)
        assert after * before >= 0.0
    assert 0.0 <= decision.scale <= 1.0


def test_obstacle_points_drop_ground_overhead_far_and_non_finite_returns() -> None:
    cloud = np.array(
        [[1.0, 0.0, 0.5], [1.0, 0.0, 0.01], [1.0, 0.0, 2.0], [9.0, 0.0, 0.5], [np.nan, 0.0, 0.5], [0.0, 1.0, 1.0]]
    )
    kept = obstacle_points(cloud, (0.0, 0.0, 0.0), 3.0, 0.05, 1.5)
    assert kept.tolist() == [[1.0, 0.0], [0.0, 1.0]]


def test_blindness_is_an_empty_scan_or_far_fewer_returns_than_usual() -> None:
    check = BlindCheck(0.25)
    assert check.blind(0)
    trusted = [not check.blind(count) for count in (1000, 1100, 900, 1000, 1050)]
    assert trusted == [False] * (BLIND_RECOVERY_SCANS - 1) + [True] * (6 - BLIND_RECOVERY_SCANS)
    assert check.blind(200)  # under a quarter of the usual 1000
    # Good scans again: trusted from the BLIND_RECOVERY_SCANS-th in a row on, not at once.
    assert [check.blind(700) for _ in range(BLIND_RECOVERY_SCANS)] == [True] * (BLIND_RECOVERY_SCANS - 1) + [False]
    assert check.blind(0) and check.blind(900) and not check.reset() and not check.blind(900)
    all_nan = np.full((500, 3), np.nan)
    assert sector_returns(all_nan, (0.0, 0.0, 0.0), FOOTPRINT, 15.0).sum() == 0
    # Beyond or at the maximum range, or at the sensor (inside the body): no-returns, not returns.
    # A wall beside the body, nearer than its corners' radius, is a return all the same.
    junk = np.array([[20.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.28, 0.0, 0.3], [1.0, 0.0, 0.0], [0.0, 0.2, 0.5]])
    assert sector_returns(junk, (0.0, 0.0, 0.0), FOOTPRINT, 15.0).tolist() == [1, 0, 1] + [0] * (BLIND_SECTORS - 3)


def test_sectors_are_in_the_body_frame_and_a_masked_one_is_blind_where_the_body_moves() -> None:
    angles = np.linspace(-math.pi, math.pi, 720, endpoint=False)
    ring = np.column_stack([3.0 * np.cos(angles), 3.0 * np.sin(angles), np.zeros_like(angles)])
    counts = sector_returns(ring + [1.0, 2.0, 0.0], (1.0, 2.0, math.pi / 2), FOOTPRINT, 15.0)
    assert counts.tolist() == [90] * BLIND_SECTORS
    left_of_world_x = ring[ring[:, 1] > 0.0] + [1.0, 2.0, 0.0]  # facing +y: the left half is world x < 1
    assert sector_returns(left_of_world_x, (1.0, 2.0, math.pi / 2), FOOTPRINT, 15.0)[[0, 1, 7]].tolist() == [90, 90, 90]
    check = BlindCheck(0.25)
    assert not check.blind_sectors(counts).any()
    half = counts.copy()
    half[2:6] = 0  # the left and back-left masked (sectors 90..225 deg)
    assert check.blind_sectors(half).tolist() == [False, False, True, True, True, True, False, False]
    rear = counts.copy()
    rear[3:6] = 0  # the back masked (135..225 deg)
    blind = check.blind_sectors(rear)
    assert (sectors_ahead((-0.3, 0.0, 0.0), FOOTPRINT) & blind).any()  # backing into it
    assert (sectors_ahead((0.0, -0.3, 0.0), FOOTPRINT) & blind).any()  # sideways: its edge is ahead too
    assert not (sectors_ahead((0.5, 0.0, 0.0), FOOTPRINT) & blind).any()  # forward: away from it
    assert (sectors_ahead((0.5, 0.0, 0.0), FOOTPRINT) & check.blind_sectors(half)).any()  # into the left
    assert sectors_ahead((0.0, 0.0, 0.5), FOOTPRINT).all()  # turning in place sweeps all round
    assert not sectors_ahead((0.0, 0.0, 0.0), FOOTPRINT).any()


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    vx=st.floats(-0.5, 1.0),
    vy=st.floats(-0.5, 0.5),
    omega=st.floats(-1.5, 1.5),
    spread=st.floats(0.3, 3.0),
)
def test_returns_far_from_the_sweep_change_no_decision(
    seed: int, vx: float, vy: float, omega: float, spread: float
) -> None:
    """check_command measures only the returns near the swept poses (near_sweep); with every return
    measured the decision is the same, field for field."""
    import services.monitor.core as core

    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, spread, (400, 2)) + rng.uniform(-0.5, 1.5, 2)
    pose = (0.1, -0.2, 0.3)
    fast = check_command((vx, vy, omega), pose, points, FOOTPRINT, PARAMS)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(core, "near_sweep", lambda poses, pts, footprint: np.ones(len(pts), bool))
        full = check_command((vx, vy, omega), pose, points, FOOTPRINT, PARAMS)
    assert fast == full


class _RectangleEverywhere(Footprint):
    """The same rectangle, with no radius beyond which a return is known to lie outside it."""

    @property
    def circumscribed_radius_m(self) -> float:
        return math.inf


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), yaw=st.floats(-math.pi, math.pi))
def test_sector_returns_measures_the_rectangle_only_near_the_body(seed: int, yaw: float) -> None:
    """Returns beyond the circumscribed radius are outside the rectangle: the counts equal those
    of the rectangle test on every return."""
    rng = np.random.default_rng(seed)
    cloud = np.column_stack([rng.normal(0.0, 0.6, (800, 2)) + (0.2, -0.1), rng.uniform(0.0, 1.0, 800)])
    pose = (0.2, -0.1, yaw)
    everywhere = _RectangleEverywhere(FOOTPRINT.length_m, FOOTPRINT.width_m, FOOTPRINT.margin_m)
    counts = sector_returns(cloud, pose, FOOTPRINT, 2.0)
    assert counts.tolist() == sector_returns(cloud, pose, everywhere, 2.0).tolist()
    assert counts.sum() < 800  # some returns fell inside the body or out of range


# --- moving returns (shared.moving): the sweep through space-time ------------------------------


def pedestrian(centre: np.ndarray, velocity: np.ndarray) -> Movers:
    points = post(float(centre[0]), float(centre[1]), radius=0.25, count=16)
    return Movers(points, np.repeat(velocity[None, :], len(points), axis=0))


def drive_among(
    pose: np.ndarray,
    command: tuple[float, float, float],
    centre: np.ndarray,
    velocity: np.ndarray,
    seconds: float,
    predict: bool,
) -> tuple[float, list[str], list[bool]]:
    """``drive`` with a pedestrian walking at ``velocity``: the scan holds it where it is now, and
    with ``predict`` the monitor also knows its velocity. Returns the least clearance to it and
    the actions and moving flags."""
    robot_velocity = np.zeros(3)
    delayed = np.zeros(3)
    least = math.inf
    actions: list[str] = []
    moving: list[bool] = []
    for _ in range(round(seconds / TICK)):
        walker = pedestrian(centre, velocity)
        decision = check_command(command, pose, walker.points, FOOTPRINT, PARAMS, walker if predict else None)
        actions.append(decision.action)
        moving.append(decision.moving)
        target, delayed = delayed, np.array(decision.command)
        for _ in range(5):
            robot_velocity = robot_velocity + (target - robot_velocity) * (TICK / 5) / TAU
            pose = sweep_poses(pose, robot_velocity, TICK / 5, TICK / 5)[-1]
            centre = centre + velocity * TICK / 5
            least = min(least, box_distance(pose, pedestrian(centre, velocity).points))
    return least, actions, moving


def test_a_pedestrian_crossing_ahead_is_met_only_without_prediction() -> None:
    # The robot drives +x at 1 m/s; a pedestrian at 1.2 m/s crosses its line at x = 1.8 m, timed to meet it.
    start, velocity = np.array([1.8, -2.1]), np.array([0.0, 1.2])
    blind_least, _, _ = drive_among(np.zeros(3), (1.0, 0.0, 0.0), start, velocity, 4.0, predict=False)
    least, actions, moving = drive_among(np.zeros(3), (1.0, 0.0, 0.0), start, velocity, 4.0, predict=True)
    assert blind_least <= 0.0, "the scan alone lets the robot into the pedestrian's way"
    assert least >= 0.5 * FOOTPRINT.margin_m, f"with prediction it waits for the pedestrian: {least:.3f} m"
    assert any(m and a for m, a in zip(moving, actions, strict=True)), "the moving check acted"


def test_a_command_fleeing_a_pedestrian_who_walks_into_the_robot_is_not_held() -> None:
    # The pedestrian comes from behind faster than the robot can leave: every fraction of the
    # command meets it, standing still too, so the prediction does not slow the escape.
    walker = pedestrian(np.array([-1.2, 0.0]), np.array([1.2, 0.0]))
    decision = check_command((0.5, 0.0, 0.0), np.zeros(3), walker.points, FOOTPRINT, PARAMS, walker)
    assert decision.action == "" and not decision.moving
    # Nor is any other: it meets the robot whatever it does, so the scan alone decides.
    for command in ((-0.5, 0.0, 0.0), (0.0, 0.3, 0.0)):
        plain = check_command(command, np.zeros(3), walker.points, FOOTPRINT, PARAMS)
        assert check_command(command, np.zeros(3), walker.points, FOOTPRINT, PARAMS, walker) == plain


def test_a_pedestrian_about_to_cross_slows_the_robot_to_the_fastest_clear_fraction() -> None:
    # It crosses 1.5 m ahead in about a second: full speed meets it, standing still does not.
    walker = pedestrian(np.array([1.3, -1.4]), np.array([0.0, 1.2]))
    decision = check_command((1.0, 0.0, 0.0), np.zeros(3), walker.points, FOOTPRINT, PARAMS, walker)
    assert decision.moving and decision.action in ("slow", "stop") and decision.scale < 1.0
    assert check_command((1.0, 0.0, 0.0), np.zeros(3), walker.points, FOOTPRINT, PARAMS).scale == 1.0


def test_a_mover_that_stays_clear_changes_nothing_and_none_is_the_old_check() -> None:
    points = np.vstack([post(2.0, 0.4), post(3.0, -0.5)])
    for command in ((1.0, 0.0, 0.0), (0.5, 0.2, 0.5), (0.0, 0.0, 1.0)):
        plain = check_command(command, np.zeros(3), points, FOOTPRINT, PARAMS)
        assert check_command(command, np.zeros(3), points, FOOTPRINT, PARAMS, Movers.none()) == plain
        away = pedestrian(np.array([0.0, 3.0]), np.array([0.0, 1.0]))
        decision = check_command(command, np.zeros(3), np.vstack([points, away.points]), FOOTPRINT, PARAMS, away)
        assert decision == check_command(command, np.zeros(3), np.vstack([points, away.points]), FOOTPRINT, PARAMS)


@settings(max_examples=150, deadline=None)
@given(
    command=st.tuples(command_axis, command_axis, st.floats(-3.0, 3.0)),
    centre=st.tuples(st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)),
    velocity=st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5)),
)
def test_prediction_never_raises_a_speed_and_is_never_laxer_than_the_scan(command, centre, velocity) -> None:
    walker = pedestrian(np.array(centre), np.array(velocity))
    plain = check_command(command, np.zeros(3), walker.points, FOOTPRINT, PARAMS)
    decision = check_command(command, np.zeros(3), walker.points, FOOTPRINT, PARAMS, walker)
    for before, after in zip(command, decision.command, strict=True):
        assert abs(after) <= abs(before)
        assert after * before >= 0.0
    assert decision.scale <= plain.scale


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(0, 4000))
def test_cloud_passes_equal_numpy_masks(seed: int, n: int) -> None:
    """The compiled passes over a cloud keep what numpy's masks keep, in order, to the last bit:
    the height band, the returns within reach, the returns near a sweep (squared distances to
    every pose) and the per-sector counts (np.hypot ranges, the footprint's own test near the
    body, numpy's arctan2 and np.bincount)."""
    rng = np.random.default_rng(seed)
    cloud = rng.normal(0.0, rng.uniform(0.3, 6.0), (n, 3))
    cloud[rng.integers(0, n, n // 10) if n else []] = rng.choice([np.nan, np.inf])
    pose = (*rng.normal(0.0, 0.5, 2), rng.uniform(-math.pi, math.pi))
    footprint = Footprint()
    finite = cloud[np.isfinite(cloud).all(axis=1)]
    band = finite[(finite[:, 2] >= 0.05) & (finite[:, 2] <= 1.0), :2]
    assert height_band(cloud, 0.05, 1.0).tobytes() == band.tobytes()
    near = band[np.hypot(band[:, 0] - pose[0], band[:, 1] - pose[1]) <= 1.5]
    assert within_reach(band, pose, 1.5).tobytes() == near.tobytes()
    poses = sweep_poses(pose, (0.6, 0.2, 0.4), 1.0, 0.05)
    dx, dy = band[None, :, 0] - poses[:, None, 0], band[None, :, 1] - poses[:, None, 1]
    reach = footprint.circumscribed_radius_m + footprint.margin_m + 2e-3
    assert np.array_equal(near_sweep(poses, band, footprint), ((dx * dx + dy * dy) <= reach * reach).any(axis=0))
    dx, dy = finite[:, 0] - pose[0], finite[:, 1] - pose[1]
    distance = np.hypot(dx, dy)
    keep = distance < 6.0
    inside = keep & (distance <= footprint.circumscribed_radius_m)
    keep[inside] = footprint.distance(pose, finite[inside, :2]) > 0.0
    bearing = np.arctan2(dy[keep], dx[keep]) - pose[2] + math.pi / BLIND_SECTORS
    sector = np.floor(np.mod(bearing, 2.0 * math.pi) / (2.0 * math.pi / BLIND_SECTORS)).astype(np.int64)
    counts = np.bincount(np.minimum(sector, BLIND_SECTORS - 1), minlength=BLIND_SECTORS)
    assert sector_returns(cloud, pose, footprint, 6.0).tolist() == counts.tolist()
