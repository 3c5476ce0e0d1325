"""Reference route of a task on the known world: A* over the ground-truth clearance map.

The stack is map-free and plans only on what its LiDAR has seen; the reference route is what the
same A* (``services.planner.astar``, eqs. 8-10) finds with the whole world known. It is the
"A* reference" of the trajectory figure of ``navstack eval`` and tells the perturbed plant where
the robot will really pass (:mod:`services.sim.plant` puts its pedestrian across it).

Grid: the clearance map of :func:`services.sim.tools.clearance_map` (exact distance from each
cell centre to the nearest blocking footprint). A cell closer than ``ROBOT_RADIUS_M`` to a
footprint is a hard obstacle; farther cells carry a soft occupancy that decays with clearance,
so the route keeps to the middle of passages as the stack's own soft A* cost does. Each leg
(start to goal 1, goal 1 to goal 2, ...) is searched separately; start or goal cells that are
blocked move to the nearest free cell; the polyline is resampled and smoothed like the planner's.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from services.mapper.grid import OccupancyGrid
from services.planner.astar import astar, nearest_free, resample_and_smooth
from services.sim.tools import ROBOT_RADIUS_M, ClearanceMap, clearance_map
from services.sim.world import Task, World

RESOLUTION_M = 0.1  # [m] grid cell of the reference search
P_THRESH = 0.5  # hard obstacle at P >= this (only the cells closer than ROBOT_RADIUS_M)
P_SOFT = 0.4  # soft occupancy right at ROBOT_RADIUS_M, decaying outwards
DECAY_M = 0.4  # [m] e-folding distance of the soft occupancy
W_OBS = 3.0  # soft obstacle weight of the step cost (eq. 8)


class RouteError(ValueError):
    """No route: a goal that cannot be reached on the known map."""


@dataclass(frozen=True)
class Route:
    """A reference route (K, 2) [m] and the clearance map it was found on."""

    points: np.ndarray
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


def occupancy(cmap: ClearanceMap) -> OccupancyGrid:
    """Hard obstacles within ROBOT_RADIUS_M of a footprint, a decaying soft occupancy beyond."""
    c = cmap.distance
    prob = np.where(c < ROBOT_RADIUS_M, 1.0, P_SOFT * np.exp(-(c - ROBOT_RADIUS_M) / DECAY_M))
    return OccupancyGrid(cmap.origin, cmap.resolution, prob.astype(np.float32), P_THRESH)


def reference_route(world: World, task: Task) -> Route:
    """The A* route through the task's goals on the known world (static solids only)."""
    cmap = clearance_map(world, resolution=RESOLUTION_M)
    grid = occupancy(cmap)
    stops = [task.start[:2], *task.goals]
    points: list[tuple[float, float]] = [(float(task.start[0]), float(task.start[1]))]
    for a, b in zip(stops[:-1], stops[1:], strict=True):
        cells = []
        for xy in (a, b):
            cell = grid.world_to_cell(xy)
            free = nearest_free(grid, cell, P_THRESH) if grid.in_bounds(cell) else None
            if free is None:
                raise RouteError(f"task {task.name}: ({xy[0]:.2f}, {xy[1]:.2f}) is off the known map")
            cells.append(free)
        path = astar(grid, cells[0], cells[1], W_OBS, P_THRESH)
        if path is None:
            raise RouteError(f"task {task.name}: no route from ({a[0]:.2f}, {a[1]:.2f}) to ({b[0]:.2f}, {b[1]:.2f})")
        points += [grid.cell_to_world(cell) for cell in path[1:-1]]
        points.append((float(b[0]), float(b[1])))
    return Route(resample_and_smooth(np.asarray(points), 0.2, 5), cmap)
