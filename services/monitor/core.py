"""Collision monitor core: slow or stop a velocity command so that the footprint stays clear.

In the spirit of Nav2's collision_monitor (its "approach" behaviour), and independent of the MPC:
the robot's footprint is swept along the command, held constant for ``horizon_s`` (the exact arc
of ``shared.footprint.sweep_poses``), through the newest raw scan. A swept pose is a contact when
at least ``min_points`` returns lie within the stop distance (the footprint's margin) of the body,
or nearer than the body's clearance now when it is already inside the margin: a single stray
return is no obstacle, and a command that keeps its distance or moves away from something
already close (sliding along it, backing off) is never held.

The command is then scaled down, never up or round: the same arc at a fraction k of the speed,
chosen so that the fastest point of the body (speed |v| + |omega| R, R the circumscribed radius)
can stop, after ``latency_s`` and at ``decel_mps2``, within the path it has left before the
contact. A contact on the very next swept pose stops the robot. k is in [0, 1], so no component
grows and none changes sign.

Moving returns (``shared.moving``): the command is also swept through space-time, each swept
pose at time t against the moving returns shifted by v * t, at the fractions ``MOVING_SCALES``
of its speed (no more than the scan allows), and the fastest fraction whose sweep is clear wins
(``moving_scale``). When none is, standing still included (the mover walks into the robot
whatever it does), the decision stays what the scan alone gives: slowing down would not avoid
the contact, and a command that gets the robot out of the way is not held. The moving returns'
present positions are in the scan too, so the check is never weaker than without them.

Blindness: a scan with no finite returns in range, or with far fewer than the sensor usually
gives (``BlindCheck``), is no scan at all; the service then commands zero. So is a scan with a
blind sector (``sector_returns``: no usable returns in a 45-degree sector) for any
command that moves a corner of the body into that sector (``sectors_ahead``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.footprint import Footprint, sweep_poses
from shared.moving import Movers
from shared.params import MonitorParams

FloatArray = NDArray[np.float64]
Command = tuple[float, float, float]
Action = Literal["", "slow", "stop"]
SWEEP_DT_S = 0.05  # step of the swept poses [s]: a body point at 1.5 m/s moves 7.5 cm, well under the body
APPROACH_EPS_M = 1e-3  # a return counts only when the sweep brings the body nearer than this [m]
SWEEP_COARSE = 4  # near_sweep's first pass takes every this many swept poses
BLIND_HISTORY = 20  # scans that make up the sensor's usual count
BLIND_MIN_HISTORY = 5  # before this many good scans, only an empty scan is blind
BLIND_SECTORS = 8  # body-frame azimuth sectors judged each on its own (45 deg each)
_SECTOR_ANGLES = np.arange(BLIND_SECTORS) * (2.0 * math.pi / BLIND_SECTORS)
_SECTOR_DIRECTIONS = np.column_stack([np.cos(_SECTOR_ANGLES), np.sin(_SECTOR_ANGLES)])  # (S, 2) sector centres
BLIND_RECOVERY_SCANS = 3  # after a blind scan, this many good ones in a row before the sensor is trusted


@dataclass(frozen=True)
class Decision:
    """What the monitor makes of one command."""

    command: Command
    action: Action  # "" passed unchanged, "slow" scaled down, "stop" zeroed
    time_to_contact_s: float  # along the command as given; inf when none within the horizon
    scale: float  # the factor applied, in [0, 1]
    moving: bool = False  # the space-time check against moving returns set it (stricter than the scan's)


def obstacle_points(
    points: ArrayLike, pose: ArrayLike, reach_m: float, ground_z_m: float, max_z_m: float
) -> FloatArray:
    """The (M, 2) world-frame returns that can touch the body: finite, between the ground and
    overhead heights, within ``reach_m`` [m] of the robot horizontally."""
    return within_reach(height_band(points, ground_z_m, max_z_m), pose, reach_m)


def height_band(points: ArrayLike, ground_z_m: float, max_z_m: float) -> FloatArray:
    """The (M, 2) world-frame xy of the finite returns between the ground and overhead heights, in
    cloud order (once per cloud; ``within_reach`` then picks those near a pose)."""
    cloud = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    return np.compress(_in_band(cloud, ground_z_m, max_z_m), cloud[:, :2], axis=0)


@numba.njit("bool_[::1](float64[:, ::1], float64, float64)", cache=True, nogil=True)
def _in_band(cloud: FloatArray, ground: float, top: float) -> NDArray[np.bool_]:
    """The test of ``height_band``, compiled (one pass, where numpy took five masks)."""
    keep = np.zeros(cloud.shape[0], dtype=np.bool_)
    for i in range(cloud.shape[0]):
        x, y, z = cloud[i, 0], cloud[i, 1], cloud[i, 2]
        keep[i] = math.isfinite(x) and math.isfinite(y) and ground <= z <= top  # NaN fails the band too
    return keep


def within_reach(xy: FloatArray, pose: ArrayLike, reach_m: float) -> FloatArray:
    """The points of ``xy`` (M, 2) within ``reach_m`` [m] of the pose's position, in order."""
    x, y = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3)[:2])
    points = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    return np.compress(_within_reach(points, x, y, reach_m), points, axis=0)


@numba.njit("bool_[::1](float64[:, ::1], float64, float64, float64)", cache=True, nogil=True)
def _within_reach(xy: FloatArray, x: float, y: float, reach: float) -> NDArray[np.bool_]:
    """The test of ``within_reach``: libm's hypot, as numpy's."""
    keep = np.zeros(xy.shape[0], dtype=np.bool_)
    for i in range(xy.shape[0]):
        keep[i] = math.hypot(xy[i, 0] - x, xy[i, 1] - y) <= reach
    return keep


def reach_m(command: Command, footprint: Footprint, params: MonitorParams) -> float:
    """How far from the robot's centre the swept body can get within the horizon [m]."""
    return footprint.circumscribed_radius_m + footprint.margin_m + math.hypot(command[0], command[1]) * params.horizon_s


def stoppable_speed(path_m: float, decel_mps2: float, latency_s: float) -> float:
    """Highest speed [m/s] that stops within ``path_m``: v * latency + v^2 / (2 decel) <= path."""
    if path_m <= 0.0:
        return 0.0
    at = decel_mps2 * latency_s
    return -at + math.sqrt(at * at + 2.0 * decel_mps2 * path_m)


def check_command(
    command: Command,
    pose: ArrayLike,
    points_xy: ArrayLike,
    footprint: Footprint,
    params: MonitorParams,
    movers: Movers | None = None,
) -> Decision:
    """The command the robot may have at ``pose`` (world x, y, yaw) among world returns (n, 2),
    some of them ``movers`` (their positions at the scan's time are among ``points_xy``)."""
    vx, vy, omega = (float(c) for c in command)
    if not all(math.isfinite(c) for c in (vx, vy, omega)):
        return Decision((0.0, 0.0, 0.0), "stop", 0.0, 0.0)
    if vx == 0.0 and vy == 0.0 and omega == 0.0:
        return Decision((0.0, 0.0, 0.0), "", math.inf, 1.0)
    points = np.asarray(points_xy, dtype=np.float64).reshape(-1, 2)
    poses = sweep_poses(pose, (vx, vy, omega), params.horizon_s, SWEEP_DT_S)
    distances = footprint.clearance_matrix(poses, points[near_sweep(poses, points, footprint)])  # (m, n) [m]
    distances = distances[:, distances[0] >= 0.0]  # returns inside the body now are its own
    time_to_contact = first_contact_s(distances, footprint, params)
    if not math.isfinite(time_to_contact):
        decision = Decision((vx, vy, omega), "", math.inf, 1.0)
    else:
        decision = _scaled((vx, vy, omega), time_to_contact, footprint, params)
    if movers is None or movers.empty or decision.scale <= 0.0:
        return decision
    k = moving_scale((vx, vy, omega), pose, movers, footprint, params, decision.scale)
    if k >= decision.scale:
        return decision
    action: Action = "stop" if k <= 0.0 else "slow"
    return Decision((vx * k, vy * k, omega * k), action, decision.time_to_contact_s, k, True)


def first_contact_s(distances: FloatArray, footprint: Footprint, params: MonitorParams) -> float:
    """Time of the last swept pose still clear before the first contact [s] (inf: none), from the
    clearances (m, n) of the swept poses. A contact is ``min_points`` returns nearer than the stop
    distance, or than the body is now when it is already nearer: moving along or away from
    something close is never held."""
    limit = min(footprint.margin_m, clearance_of(distances[0], params.min_points) - APPROACH_EPS_M)
    contacts = np.nonzero((distances[1:] < limit).sum(axis=1) >= params.min_points)[0]
    return float(contacts[0]) * SWEEP_DT_S if contacts.size else math.inf


def _scaled(command: Command, time_to_contact: float, footprint: Footprint, params: MonitorParams) -> Decision:
    """The command slowed so that its fastest body point can stop within the path it has left
    before a contact ``time_to_contact`` [s] ahead."""
    vx, vy, omega = command
    fastest = math.hypot(vx, vy) + abs(omega) * footprint.circumscribed_radius_m  # [m/s]
    allowed = stoppable_speed(fastest * time_to_contact, params.decel_mps2, params.latency_s)
    scale = min(1.0, allowed / fastest)
    if scale >= 1.0:
        return Decision((vx, vy, omega), "", time_to_contact, 1.0)
    if scale <= 0.0:
        return Decision((0.0, 0.0, 0.0), "stop", time_to_contact, 0.0)
    return Decision((vx * scale, vy * scale, omega * scale), "slow", time_to_contact, scale)


MOVING_SCALES = (1.0, 0.75, 0.5, 0.25, 0.0)  # the speed fractions the space-time check tries, fastest first


def moving_scale(
    command: Command, pose: ArrayLike, movers: Movers, footprint: Footprint, params: MonitorParams, scale: float
) -> float:
    """The largest fraction (of ``MOVING_SCALES``, at most ``scale``) of the command whose sweep
    stays clear of the moving returns in space-time: each swept pose at t against the movers
    shifted by v * t. A contact is ``min_points`` shifted returns within the stop distance (the
    margin), or nearer than they are now when they are already inside it, as for the scan.
    ``scale`` itself when none is clear, standing still included: the mover walks into the
    robot whatever it does, and slowing down would not avoid it."""
    for k in (c for c in MOVING_SCALES if c <= scale):
        poses = sweep_poses(pose, (k * command[0], k * command[1], k * command[2]), params.horizon_s, SWEEP_DT_S)
        distances = footprint.paired_clearance_matrix(poses, movers.at(np.arange(len(poses)) * SWEEP_DT_S))
        if not math.isfinite(first_contact_s(distances, footprint, params)):
            return k
    return scale


def near_sweep(poses: FloatArray, points: FloatArray, footprint: Footprint) -> NDArray[np.bool_]:
    """The returns that can matter to ``check_command``: within the circumscribed radius plus the
    margin (and twice the approach epsilon) of some swept pose's centre. Every other return lies
    farther than the margin from the body at every pose, so it is never a contact, and the
    clearance now only counts when it is within the margin plus the epsilon: leaving them out
    changes no decision, and saves the full (poses x returns) distance matrix.

    Found in two passes: every fourth pose with the reach grown by the farthest any pose lies from
    its nearest such pose (a superset), then every pose on that superset (the exact set)."""
    reach = footprint.circumscribed_radius_m + footprint.margin_m + 2.0 * APPROACH_EPS_M
    coarse = poses[::SWEEP_COARSE]
    gap = np.sqrt(((poses[:, None, :2] - coarse[None, :, :2]) ** 2).sum(axis=2).min(axis=1).max())
    points = np.ascontiguousarray(points, dtype=np.float64)
    candidates = np.nonzero(_within(np.ascontiguousarray(coarse), points, reach + gap + 1e-9))[0]
    mask = np.zeros(len(points), dtype=bool)
    mask[candidates[_within(np.ascontiguousarray(poses), np.ascontiguousarray(points[candidates]), reach)]] = True
    return mask


@numba.njit("bool_[::1](float64[:, ::1], float64[:, ::1], float64)", cache=True, nogil=True)
def _within(poses: FloatArray, points: FloatArray, reach: float) -> NDArray[np.bool_]:
    """Whether each point lies within ``reach`` of some pose's position (squared, inclusive)."""
    near = np.zeros(points.shape[0], dtype=np.bool_)
    reach_sq = reach * reach
    for j in range(points.shape[0]):
        for i in range(poses.shape[0]):
            dx, dy = points[j, 0] - poses[i, 0], points[j, 1] - poses[i, 1]
            if dx * dx + dy * dy <= reach_sq:
                near[j] = True
                break
    return near


def clearance_of(distances: FloatArray, min_points: int) -> float:
    """The body's clearance as the monitor counts it: the ``min_points``-th nearest return [m]."""
    if len(distances) < min_points:
        return math.inf
    return float(np.partition(distances, min_points - 1)[min_points - 1])


def sector_returns(points: ArrayLike, pose: ArrayLike, footprint: Footprint, max_range_m: float) -> NDArray[np.int64]:
    """Usable returns per body-frame azimuth sector (``BLIND_SECTORS``, sector 0 centred ahead,
    counter-clockwise): finite, outside the body's rectangle (inside it a "return" is the sensor's
    own, or a no-return reported as zero range) and nearer than ``max_range_m`` [m] (a no-return
    reported as the maximum range is no return) horizontally, the ground included."""
    cloud = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
    x, y, yaw = (float(v) for v in np.asarray(pose, dtype=np.float64).reshape(3))
    distance = _horizontal_distances(cloud, x, y)
    keep = distance < max_range_m
    xy = np.compress(keep, cloud[:, :2], axis=0)
    dx, dy = xy[:, 0] - x, xy[:, 1] - y
    near = distance[keep] <= footprint.circumscribed_radius_m  # farther out is outside the rectangle
    inside = np.ones(len(xy), dtype=bool)
    inside[near] = footprint.distance((x, y, yaw), xy[near]) > 0.0
    # numpy's arctan2 on contiguous arrays (its SIMD loop; libm's differs in the last bit now and then)
    return _sector_counts(np.arctan2(dy[inside], dx[inside]) - yaw + math.pi / BLIND_SECTORS)


@numba.njit("float64[::1](float64[:, ::1], float64, float64)", cache=True, nogil=True)
def _horizontal_distances(cloud: FloatArray, x: float, y: float) -> FloatArray:
    """Each return's horizontal distance from (x, y), inf for a non-finite one (libm's hypot, as
    numpy's)."""
    distance = np.full(cloud.shape[0], np.inf)
    for i in range(cloud.shape[0]):
        if math.isfinite(cloud[i, 0]) and math.isfinite(cloud[i, 1]) and math.isfinite(cloud[i, 2]):
            distance[i] = math.hypot(cloud[i, 0] - x, cloud[i, 1] - y)
    return distance


@numba.njit("int64[::1](float64[::1])", cache=True, nogil=True)
def _sector_counts(bearing: FloatArray) -> NDArray[np.int64]:
    """Returns per sector of the bearings [rad] (sector 0 from 0 to 2 pi / ``BLIND_SECTORS``)."""
    counts = np.zeros(BLIND_SECTORS, dtype=np.int64)
    for b in bearing:
        counts[min(int(math.floor((b % (2.0 * math.pi)) / (2.0 * math.pi / BLIND_SECTORS))), BLIND_SECTORS - 1)] += 1
    return counts


def sectors_ahead(command: Command, footprint: Footprint) -> NDArray[np.bool_]:
    """The sectors some corner of the body moves towards under ``command`` (body frame): where a
    blind sector stops it. Translation: the half-plane ahead; any turn: more, all in place."""
    vx, vy, omega = command
    half_l, half_w = footprint.half_length_m, footprint.half_width_m
    corners = np.array([[half_l, half_w], [half_l, -half_w], [-half_l, half_w], [-half_l, -half_w]])
    velocities = np.column_stack([vx - omega * corners[:, 1], vy + omega * corners[:, 0]])  # (4, 2)
    speeds = np.linalg.norm(velocities, axis=1)[:, None]
    # a corner moving at a sector's edge still enters it
    reach = (velocities @ _SECTOR_DIRECTIONS.T) > -speeds * math.sin(math.pi / BLIND_SECTORS)
    return np.asarray(np.any(reach & (speeds > 0.0), axis=0))


class BlindCheck:
    """Whether a scan is too sparse to trust: none in range, or under ``fraction`` of the usual count.

    The usual count is the median of the last good scans of the episode, so it follows the sensor
    and the place (a scan in the open has fewer returns than one among shelves). A sensor that has
    just been blind stays distrusted until ``BLIND_RECOVERY_SCANS`` good scans in a row: one that
    flickers (or good scans mixed with forged empty ones) is no sensor to drive on.
    """

    def __init__(self, fraction: float) -> None:
        self.fraction = fraction
        self._counts: deque[int] = deque(maxlen=BLIND_HISTORY)
        self._good_in_row = BLIND_RECOVERY_SCANS

    def reset(self) -> None:
        self._counts.clear()
        self._good_in_row = BLIND_RECOVERY_SCANS

    @property
    def usual(self) -> float:
        return float(np.median(self._counts)) if self._counts else math.nan

    @staticmethod
    def blind_sectors(counts: NDArray[np.int64]) -> NDArray[np.bool_]:
        """The sectors of a scan with no usable returns: a 3D LiDAR sees the ground all round, so a
        masked part of the field of view (which leaves the rest of the scan looking normal) is
        blind there. A sector with fewer returns than usual is not judged: the count of one
        sector swings with the walls that face it (against its median, a dead end read blind)."""
        return np.asarray(counts <= 0)

    def blind(self, count: int) -> bool:
        """Judge one scan's usable return count; good scans update the usual count."""
        if count <= 0 or (len(self._counts) >= BLIND_MIN_HISTORY and count < self.fraction * self.usual):
            self._good_in_row = 0
            return True
        self._counts.append(count)
        self._good_in_row += 1
        return self._good_in_row < BLIND_RECOVERY_SCANS
