"""MPC inputs from the planner's path and the LiDAR cloud (paper section III.D, eq. 15).

``reference_trajectory`` advances along the A* path at the cruise speed ``v_ref`` from the
arc length ``s0`` of the point of the path closest to the robot: s_k = min(s0 + v_ref*k*dt, L).
Advancing matters: the sigmoid barrier still costs about 28 at 1 m with the baseline weights.
Measured here: with s0 re-anchored to the closest point every tick, a robot on a straight path
with three LiDAR points 0.3-0.5 m beside it planned "wait, then dash past" on every tick and
stood still 1.5 m short of them forever (the barrier is summed over time, and re-anchoring
forgives the wait). ``advancing_start`` therefore lets s0 keep advancing at v_ref from the
previous tick, at most ``ref_max_lead_m`` ahead of the closest point; the same robot then
passes with 0.9 m clearance.

``horizon_obstacles`` gives every predicted state its own barrier: up to M half-planes around
the state's warm-start position, found greedily from the nearest LiDAR returns (each plane faces
the position and covers the returns behind it); unused slots hold far sentinels, so the NLP keeps
one fixed parameter layout. The barrier of eq. 14 is applied to the signed distance to each
half-plane. Deliberate change from the paper, which applies it to the distances to the M returns
nearest to the robot's current position, for every state. Measured here: (1) those returns cluster
where the robot is now, so the barrier summed over the horizon rewards leaving the current
position as fast as possible (the first control saturated every tick); (2) in a corridor the M
nearest lie on the nearer wall and the set jumps across as the robot drifts past the centre
line, flipping the command between saturated extremes; (3) any sparse set of points makes a
bumpy barrier along a wall, and 2 mm of range noise moved the optimum by the full vy bound.
Half-planes follow the prediction, see both walls at once, and are flat along a wall.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from shared.cells import first_per_cell
from shared.geometry import finite_rows, wrap_angle
from shared.moving import Movers

FloatArray = NDArray[np.float64]

# Sentinel offset of unused obstacle slots [m]: the barrier is exactly 0 there (tanh saturates).
FAR_SENTINEL_M = 1.0e3


def as_pose(x0: object) -> FloatArray:
    """``x0`` as a (3,) pose (x, y, psi); ValueError unless it is 3 finite numbers."""
    pose = np.asarray(x0, dtype=np.float64).reshape(-1)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"x0 must be 3 finite numbers (x, y, psi), got {np.asarray(x0).tolist()!r}")
    return pose


def _as_path(path: object) -> FloatArray:
    points = np.asarray(path, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2 or points.shape[0] == 0:
        raise ValueError(f"path must have shape (K, 2) with K >= 1, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("path contains non-finite coordinates")
    # Repeated waypoints have no tangent: drop zero-length segments.
    keep = np.ones(len(points), dtype=bool)
    keep[1:] = np.any(np.diff(points, axis=0) != 0.0, axis=1)
    return points[keep]


def closest_arc_length(path: FloatArray, position: FloatArray) -> float:
    """Arc length [m] of the point of the polyline ``path`` (K >= 2) closest to ``position``."""
    starts, seg = path[:-1], np.diff(path, axis=0)
    seg_len2 = np.einsum("ij,ij->i", seg, seg)
    t = np.clip(np.einsum("ij,ij->i", position - starts, seg) / seg_len2, 0.0, 1.0)
    dist2 = np.sum((starts + t[:, None] * seg - position) ** 2, axis=1)
    i = int(np.argmin(dist2))
    cumulative = np.concatenate(([0.0], np.cumsum(np.sqrt(seg_len2))))
    return float(cumulative[i] + t[i] * math.sqrt(seg_len2[i]))


def advancing_start(path: object, position: object, expected: object, max_lead_m: float) -> float:
    """Arc length [m] where this tick's reference starts, given where the last one expected to be.

    ``expected`` is the previous reference one step on (its state 1, world frame). Its
    projection on ``path`` is clipped to [s_c, s_c + max_lead_m], s_c the arc length closest to
    the robot's ``position``: the reference keeps advancing at v_ref while the robot is held
    back, by at most ``max_lead_m``, and never falls behind the robot.
    """
    points = _as_path(path)
    if len(points) == 1:
        return 0.0
    here = np.asarray(position, dtype=np.float64).reshape(-1)[:2]
    ahead = np.asarray(expected, dtype=np.float64).reshape(-1)[:2]
    if not (np.all(np.isfinite(here)) and np.all(np.isfinite(ahead)) and max_lead_m >= 0.0):
        raise ValueError("position and expected must be finite points and max_lead_m >= 0")
    s_closest = closest_arc_length(points, here)
    return min(max(closest_arc_length(points, ahead), s_closest), s_closest + max_lead_m)


def reference_trajectory(
    path: object, x0: object, v_ref: float, N: int, dt: float, s0: float | None = None, reverse: bool = False
) -> FloatArray:
    """Reference states (N+1, 3) [m, m, rad] along ``path`` (K, 2) from the robot pose ``x0``.

    ``s0`` [m] is the arc length where the reference starts; ``None`` takes the point of the path
    closest to the robot (eq. 15 as written; see ``MpcController`` for why it passes its own).
    Positions are linearly interpolated at s_k (eq. 15); yaw is the tangent of the segment that
    holds s_k, unwrapped so that psi_ref,0 lies within pi of the robot's yaw (a small wrapped
    error, no 2*pi jump); with ``reverse`` the yaw is the tangent turned by pi (backing along the
    path, facing away from it). A one-point path gives a constant reference at that point with the
    robot's own yaw (a point has no tangent).
    """
    pose = as_pose(x0)
    points = _as_path(path)
    if N < 1 or not (math.isfinite(v_ref) and v_ref >= 0.0) or not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"need N >= 1, v_ref >= 0 and dt > 0, got N={N}, v_ref={v_ref}, dt={dt}")
    ref = np.empty((N + 1, 3))
    if len(points) == 1:
        ref[:, :2] = points[0]
        ref[:, 2] = pose[2]
        return ref
    seg = np.diff(points, axis=0)
    cumulative = np.concatenate(([0.0], np.cumsum(np.hypot(seg[:, 0], seg[:, 1]))))
    length = float(cumulative[-1])
    if s0 is None:
        s0 = closest_arc_length(points, pose[:2])
    elif not math.isfinite(s0):
        raise ValueError(f"s0 must be finite, got {s0}")
    s = np.minimum(max(s0, 0.0) + v_ref * dt * np.arange(N + 1), length)
    ref[:, 0] = np.interp(s, cumulative, points[:, 0])
    ref[:, 1] = np.interp(s, cumulative, points[:, 1])
    segment = np.clip(np.searchsorted(cumulative, s, side="right") - 1, 0, len(seg) - 1)
    yaw = np.unwrap(np.arctan2(seg[segment, 1], seg[segment, 0]) + (math.pi if reverse else 0.0))
    ref[:, 2] = yaw + (pose[2] + wrap_angle(yaw[0] - pose[2]) - yaw[0])
    return ref


def horizon_obstacles(
    points: object,
    positions: object,
    M: int,
    radius: float,
    candidates: int = 128,
    voxel_m: float = 0.1,
    movers: Movers | None = None,
    times: object = None,
) -> FloatArray:
    """Barrier half-planes (K, M, 4) = (px, py, nx, ny) of each position (K, 2) [m].

    ``movers`` (not among ``points``) are moving returns: position k sees them where they will
    be at ``times[k]`` [s] (``Movers.at``, constant velocity), beside the static ``points``. With
    none (or no movers) the planes are exactly those of the static points.

    For each position, greedily (as in safe-flight-corridor decompositions): take the nearest
    return p within ``radius``, add the half-plane through p with the unit normal n from p towards
    the position, drop every return that half-plane already covers (n'(q - p) <= ``voxel_m``: within
    a cell of the plane or behind it, so range noise does not split a wall into many planes), repeat with
    the nearest return left, at most M times. A straight wall thus gives one plane whose normal is
    the wall's, a corridor two, a pole one. Returns are thinned to one per ``voxel_m`` cell and the
    search looks at the ``candidates`` nearest static ones (and every mover within ``radius``).
    Unused slots hold far sentinels.
    """
    where = np.ascontiguousarray(positions, dtype=np.float64)
    if where.ndim != 2 or where.shape[1] != 2 or not np.all(np.isfinite(where)):
        raise ValueError(f"positions must be finite (K, 2), got shape {where.shape}")
    if M < 1 or candidates < 1 or not (radius > 0.0 and voxel_m > 0.0):
        raise ValueError(
            f"need M >= 1, candidates >= 1, radius > 0 and voxel_m > 0, got M={M}, candidates={candidates}, "
            f"radius={radius}, voxel_m={voxel_m}"
        )
    cloud = np.asarray(points, dtype=np.float64)
    if cloud.size == 0:
        cloud = np.empty((0, 2))
    if cloud.ndim != 2 or cloud.shape[1] not in (2, 3):
        raise ValueError(f"obstacle points must have shape (P, 2) or (P, 3), got {cloud.shape}")
    xy = finite_rows(cloud[:, :2])
    xy = np.ascontiguousarray(xy[first_per_cell(xy, voxel_m)]) if len(xy) else np.empty((0, 2))
    out = np.zeros((len(where), M, 4))
    out[:, :, :2] = (where - FAR_SENTINEL_M)[:, None, :]
    out[:, :, 2:] = math.sqrt(0.5)  # sentinel: a plane ~1.4 km away, facing the position
    shifted = np.empty((len(where), 0, 2))
    if movers is not None and not movers.empty:
        shifted = _movers_at(where, movers, times, voxel_m)
    elif len(xy) == 0:
        return out
    _greedy_planes(xy, where, shifted, candidates, radius, voxel_m, out)
    return out


def _movers_at(where: FloatArray, movers: Movers, times: object, voxel_m: float) -> FloatArray:
    """The movers, thinned to one per ``voxel_m`` cell, where they will be at each position's time
    (K, Q, 2)."""
    at = np.asarray(times, dtype=np.float64).reshape(-1)
    if at.shape != (len(where),) or not np.all(np.isfinite(at)):
        raise ValueError(f"times must be {len(where)} finite numbers (one per position), got shape {at.shape}")
    keep = first_per_cell(movers.points, voxel_m)
    thinned = Movers(movers.points[keep], movers.velocities[keep], movers.predict_max_s)
    return np.ascontiguousarray(thinned.at(at), dtype=np.float64)


@numba.njit(
    "void(float64[:, ::1], float64[:, ::1], float64[:, :, ::1], int64, float64, float64, float64[:, :, ::1])",
    cache=True,
    nogil=True,
)
def _greedy_planes(
    xy: FloatArray,
    where: FloatArray,
    shifted: FloatArray,
    candidates: int,
    radius: float,
    voxel_m: float,
    out: FloatArray,
) -> None:
    """The search of ``horizon_obstacles``, position by position, writing ``out``'s slots in order
    (compiled, numba: when the module is imported, once per machine, then from its cache).

    Candidates: the static returns within ``radius`` (exclusive), at most ``candidates`` of them,
    the nearest (at equal distances the first in the returns' order), then the position's movers
    within ``radius``. Each slot takes the nearest candidate left (at equal distances the first
    in that order: the result of a stable sort by distance) and drops those its plane covers.
    Distances are sqrt(dx^2 + dy^2) for the returns and hypot for the movers, the normals'
    lengths hypot: the arithmetic of the numpy version this replaced, so the same planes bit for bit.
    """
    n_static, n_movers = xy.shape[0], shifted.shape[1]
    dist, cx, cy = np.empty(n_static + n_movers), np.empty(n_static + n_movers), np.empty(n_static + n_movers)
    alive = np.empty(n_static + n_movers, dtype=np.bool_)
    for k in range(where.shape[0]):
        wx, wy = where[k, 0], where[k, 1]
        total = 0
        for j in range(n_static):
            dx, dy = wx - xy[j, 0], wy - xy[j, 1]
            d = math.sqrt(dx * dx + dy * dy)
            if d < radius:
                dist[total], cx[total], cy[total] = d, xy[j, 0], xy[j, 1]
                total += 1
        if total > candidates:  # keep the nearest: below the candidates-th distance, then ties in order
            cut = np.partition(dist[:total], candidates - 1)[candidates - 1]
            ties = candidates - int(np.sum(dist[:total] < cut))
            kept = 0
            for c in range(total):
                if dist[c] < cut or (dist[c] == cut and ties > 0):
                    ties -= dist[c] == cut
                    dist[kept], cx[kept], cy[kept] = dist[c], cx[c], cy[c]
                    kept += 1
            total = kept
        for q in range(n_movers):
            d = math.hypot(shifted[k, q, 0] - wx, shifted[k, q, 1] - wy)
            if d < radius:
                dist[total], cx[total], cy[total] = d, shifted[k, q, 0], shifted[k, q, 1]
                total += 1
        alive[:total] = True
        for slot in range(out.shape[1]):
            best, best_d = -1, math.inf
            for c in range(total):
                if alive[c] and dist[c] < best_d:
                    best, best_d = c, dist[c]
            if best < 0:
                break
            px, py = cx[best], cy[best]
            nx, ny = wx - px, wy - py
            length = max(math.hypot(nx, ny), 1e-9)
            nx, ny = nx / length, ny / length
            out[k, slot, 0], out[k, slot, 1], out[k, slot, 2], out[k, slot, 3] = px, py, nx, ny
            alive[best] = False
            for c in range(total):
                if alive[c] and not (cx[c] - px) * nx + (cy[c] - py) * ny > voxel_m:
                    alive[c] = False
