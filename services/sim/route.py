"""Ground-truth route of a task on the known world: the shortest collision-free route of the footprint.

The stack is map-free and plans only on what its LiDAR has seen; the reference route is what a
robot that knew the whole world could drive. It is the sim's yardstick (the route of
``navstack eval``'s trajectory figures; where the perturbed plant's pedestrian crosses, in
:mod:`services.sim.plant`), so it shares no code with the planner it judges: a plain grid
search over the configuration space of the true rectangle footprint (x, y and yaw,
:mod:`shared.worlds.cspace`, scipy's Dijkstra) on a raster of the true solids.

Raster: cells of RESOLUTION_M over the world bounds; a cell is solid when a blocking footprint
(:func:`services.sim.tools.blocking_footprints`, the solids below the robot's height) comes
within half a cell diagonal of its centre, so every solid point lies in a solid cell. The route
is collision-free all along its motion (the proof of :mod:`shared.worlds.cspace` with zero
clearance). Each leg (start to goal 1, goal 1 to goal 2, ...) is searched separately, from the
pose the previous one ended at (the goal's cell centre); a start or goal whose pose is blocked
moves to the nearest free pose within SNAP_M. The polyline runs from the exact start to the
exact last goal, straight runs merged, with points every RESOLUTION_M.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from services.sim.tools import ClearanceMap, blocking_footprints, clearance_map, polygon_distance
from shared.footprint import Footprint
from shared.worlds import Task, World
from shared.worlds.cspace import Cspace, Lattice, cell_solids

RESOLUTION_M = 0.1  # [m] raster and lattice of the search
HEADINGS = 9  # yaws over a half turn (20 degrees apart)
SNAP_M = 0.5  # [m] a blocked start or goal moves at most this far


class RouteError(ValueError):
    """No route: a goal that cannot be reached on the known map."""


@dataclass(frozen=True)
class Route:
    """A reference route (K, 2) [m], the lattice poses it drives (P, 3) [m, m, rad] and the world's
    clearance map (distance from a point to the solids)."""

    points: np.ndarray
    poses: np.ndarray
    clearance: ClearanceMap

    @cached_property
    def arc(self) -> np.ndarray:
        """Cumulative arc length at each point [m]."""
        steps = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    @property
    def length(self) -> float:
        return float(self.arc[-1])

    def at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        """Point and unit tangent at arc length ``s`` [m] (clamped to the route)."""
        s = min(max(s, 0.0), self.length)
        i = int(np.clip(np.searchsorted(self.arc, s, side="right") - 1, 0, len(self.points) - 2))
        a, b = self.points[i], self.points[i + 1]
        seg = float(np.linalg.norm(b - a))
        tangent = (b - a) / seg if seg > 0 else np.array([1.0, 0.0])
        frac = (s - self.arc[i]) / seg if seg > 0 else 0.0
        return a + frac * (b - a), tangent

    def clearance_at(self, points: np.ndarray) -> np.ndarray:
        """Clearance [m] of the map cell under each point (P, 2); 0 outside the map."""
        cmap = self.clearance
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        j = np.floor((pts[:, 0] - cmap.origin[0]) / cmap.resolution).astype(int)
        i = np.floor((pts[:, 1] - cmap.origin[1]) / cmap.resolution).astype(int)
        h, w = cmap.distance.shape
        inside = (i >= 0) & (i < h) & (j >= 0) & (j < w)
        out = np.zeros(len(pts))
        out[inside] = cmap.distance[i[inside], j[inside]]
        return out


def solid_raster(world: World, lattice: Lattice) -> np.ndarray:
    """Cells of ``lattice`` within half a cell diagonal of a blocking footprint (all solid material)."""
    xs, ys = lattice.centres()
    reach = lattice.res / math.sqrt(2.0)
    solid = np.zeros(lattice.shape, dtype=bool)
    for polygon in blocking_footprints(world):
        lo, hi = polygon.min(axis=0) - reach, polygon.max(axis=0) + reach
        cols = np.flatnonzero((xs >= lo[0]) & (xs <= hi[0]))
        rows = np.flatnonzero((ys >= lo[1]) & (ys <= hi[1]))
        if cols.size and rows.size:
            gx, gy = np.meshgrid(xs[cols], ys[rows])
            near = polygon_distance(np.c_[gx.ravel(), gy.ravel()], polygon).reshape(gx.shape) <= reach
            solid[np.ix_(rows, cols)] |= near
    return solid


def reference_route(world: World, task: Task, footprint: Footprint | None = None) -> Route:
    """The shortest footprint route through the task's goals on the known world (static solids only)."""
    assert world.bounds is not None
    lattice = Lattice.over(world.bounds, RESOLUTION_M)
    space = Cspace(
        lattice, [cell_solids(solid_raster(world, lattice), RESOLUTION_M)], footprint or Footprint(), 0.0, HEADINGS
    )
    x0, y0, yaw = (float(v) for v in task.start)
    points: list[tuple[float, float]] = [(x0, y0)]
    poses = []
    here = (x0, y0, yaw)
    for goal in task.goals:
        leg = space.route(here, (float(goal[0]), float(goal[1])), snap_m=SNAP_M)
        if leg is None:
            raise RouteError(
                f"task {task.name}: no route for the footprint from ({here[0]:.2f}, {here[1]:.2f}) "
                f"to ({goal[0]:.2f}, {goal[1]:.2f})"
            )
        points += [(float(x), float(y)) for x, y in leg.poses[:, :2]]
        poses.append(leg.poses)
        here = (float(leg.poses[-1, 0]), float(leg.poses[-1, 1]), float(leg.poses[-1, 2]))
    points.append((float(task.goals[-1][0]), float(task.goals[-1][1])))
    line = _resampled(_simplified(np.asarray(points)), RESOLUTION_M)
    return Route(line, np.vstack(poses), clearance_map(world, resolution=RESOLUTION_M))


def _resampled(points: np.ndarray, step: float) -> np.ndarray:
    """The polyline with points at most ``step`` apart, its corners kept."""
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:], strict=True):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / step))
        out.append(a + np.linspace(0.0, 1.0, n + 1)[1:, None] * (b - a))
    return np.vstack(out)


def _simplified(points: np.ndarray) -> np.ndarray:
    """The same polyline without repeated points and without the inner points of straight runs."""
    keep = [points[0]]
    for p in points[1:]:
        if np.linalg.norm(p - keep[-1]) > 1e-9:
            keep.append(p)
    out = [keep[0]]
    for k in range(1, len(keep) - 1):
        a, b, c = out[-1], keep[k], keep[k + 1]
        straight = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) <= 1e-9
        if not (straight and float(np.dot(b - a, c - b)) > 0.0):  # keep turns and reversals
            out.append(b)
    if len(keep) > 1:
        out.append(keep[-1])
    return np.asarray(out)
