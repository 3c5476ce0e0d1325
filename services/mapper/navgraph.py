"""Persistent topological navigation graph (paper section III.B), searched with Dijkstra.

The occupancy grid forgets everything outside its 10 m window; this graph remembers where the
robot has been and which openings it has seen but not yet entered, so that the planner can
leave a dead end that is larger than the grid.

* Visited nodes: one is added at the robot whenever no node within ``node_spacing_m`` is in
  line of sight (so a node behind a thin wall does not count as "here").
* Edges: a straight segment with no hard-obstacle cell on the current grid (exact cell traversal;
  the two end cells are not judged, since the robot may stand in an inflated cell), weighted by
  ``length * (1 + w_obs * mean P)``, P averaged along the segment by length. New edges are made
  only from the robot's node, whose segments the LiDAR really observes; every edge whose two
  ends are on the current grid is re-checked each update: re-weighted, or removed when blocked.
* Frontier nodes: free cells on the border ring of the grid, visible from the robot, next to a
  cell never seen in any scan, at least ``frontier_spacing_m`` from every other node, joined to
  the robot's node; when that node cannot see the frontier but the robot can (it has turned a
  corner: E3's north lane had no frontier and the route led into a shelf aisle), the edge runs
  through the robot and costs both legs. The next update's re-check finds it bent and drops
  the edge.
* A frontier that loses its edges (a re-check found them blocked, or bent) sleeps instead of
  going: it is joined again, like a new one, whenever the robot sees it. A person who crossed
  the corridor to the goal cut every edge to its frontiers for a moment; dropped, they never
  came back (the space round them had been seen) and the robot explored a side pocket for ever.
  The set of seen cells (``explored``) is kept at grid resolution for the whole run: without
  it the ring would offer the inside of a dead end again as soon as the robot had left it.
  A frontier is dropped when the robot comes within ``frontier_spacing_m``, when its
  cell turns out blocked, or when all its neighbours have been seen.
  The one the last route ended at is kept although its neighbours have been seen: dropping it
  as its surroundings came into view on the approach made the route swing back and forth.
* ``route``: Dijkstra from the robot itself (a temporary vertex joined to every node it sees), to
  the goal when the goal is attached (in line of sight of a node on the grid, or within
  ``node_spacing_m`` of a visited node), else to the frontier minimising path cost plus
  straight-line distance to the goal; the frontier of the last route is kept while no other
  scores ``frontier_switch_m`` better (in a symmetric U two frontiers swapped the lead at every
  step and the robot walked to and fro between them). The goal is an input of every query and never replaced
  by a waypoint, and a robot standing on the goal's node gets ``[goal]``, not a deadlock.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from shared.grid import OccupancyGrid
from shared.params import GraphParams
from shared.visibility import visible_cells

XY = tuple[float, float]


@dataclass(frozen=True)
class GraphRoute:
    """A route found by ``NavGraph.plan``."""

    waypoints: list[XY]  # world positions after the robot, the last one the goal or a frontier [m]
    node_ids: list[int]  # graph nodes visited, in order (the goal is not a node)
    cost: float  # Dijkstra cost from the robot, goal attachment included
    reaches_goal: bool  # False: it ends at the frontier most promising towards the goal


@dataclass(frozen=True)
class GraphSnapshot:
    """Plain data for publishing and drawing, sorted by id."""

    nodes: list[tuple[int, float, float, bool]]  # (id, x, y, is_frontier)
    edges: list[tuple[int, int, float]]  # (u, v, cost) with u < v


def dijkstra(
    adjacency: Mapping[int, Mapping[int, float]], sources: Mapping[int, float]
) -> tuple[dict[int, float], dict[int, int]]:
    """Multi-source Dijkstra with a binary heap: (cost to every reached node, predecessor).

    ``sources`` maps start nodes to their initial cost (a temporary vertex's edge costs). Ties
    are broken by node id, so the result is deterministic.
    """
    dist: dict[int, float] = {}
    prev: dict[int, int] = {}
    best = dict(sources)
    heap = [(cost, node) for node, cost in sources.items()]
    heapq.heapify(heap)
    while heap:
        cost, node = heapq.heappop(heap)
        if node in dist:
            continue
        dist[node] = cost
        for neighbour, weight in adjacency.get(node, {}).items():
            candidate = cost + weight
            if neighbour not in dist and candidate < best.get(neighbour, math.inf):
                best[neighbour] = candidate
                prev[neighbour] = node
                heapq.heappush(heap, (candidate, neighbour))
    return dist, prev


def _xy(value: ArrayLike, name: str) -> XY:
    xy = np.asarray(value, dtype=float)
    if xy.shape != (2,) or not np.all(np.isfinite(xy)):
        raise ValueError(f"{name} must be two finite numbers (x, y), got {value!r}")
    return float(xy[0]), float(xy[1])


class NavGraph:
    """Nodes, line-of-sight edges and frontiers, kept for the whole run.

    Call ``update`` with every new grid (the robot inside it), and ``route`` for a goal. Not
    thread-safe: one owner calls both.
    """

    def __init__(self, params: GraphParams) -> None:
        self._params = params
        self._nodes: dict[int, XY] = {}
        self._frontiers: set[int] = set()
        self._adjacency: dict[int, dict[int, float]] = {}
        self._explored: set[tuple[int, int]] = set()  # global cell indices ever seen
        self._target: int | None = None  # the frontier the last route ended at
        self._resolution: float | None = None
        self._next_id = 0

    # -- geometry on the current grid --------------------------------------------------------

    def _edge_cost(self, grid: OccupancyGrid, a: XY, b: XY) -> float | None:
        """Traversal cost of segment a-b on the grid, or None when it is blocked or off the grid."""
        if not (grid.contains(a) and grid.contains(b)):
            return None
        cells, lengths = grid.segment_cells(a, b)
        prob = grid.prob[cells[:, 1], cells[:, 0]].astype(float)
        ends = np.zeros(len(cells), dtype=bool)
        for point in (a, b):
            ix, iy = grid.world_to_cell(point)
            ends |= (cells[:, 0] == ix) & (cells[:, 1] == iy)
        if np.any(prob[~ends] >= grid.p_thresh):
            return None
        length = float(lengths.sum())
        mean_p = float(prob @ lengths) / length if length > 0.0 else 0.0
        return length * (1.0 + self._params.w_obs * mean_p)

    def _global_key(self, grid: OccupancyGrid, cell: tuple[int, int]) -> tuple[int, int]:
        return (
            round(grid.origin_xy[0] / grid.resolution) + cell[0],
            round(grid.origin_xy[1] / grid.resolution) + cell[1],
        )

    def _next_to_unexplored(self, key: tuple[int, int]) -> bool:
        gx, gy = key
        return any((gx + dx, gy + dy) not in self._explored for dx in (-1, 0, 1) for dy in (-1, 0, 1) if dx or dy)

    # -- graph editing ------------------------------------------------------------------------

    def _add_node(self, xy: XY, frontier: bool) -> int:
        node = self._next_id
        self._next_id += 1
        self._nodes[node] = xy
        self._adjacency[node] = {}
        if frontier:
            self._frontiers.add(node)
        return node

    def _remove_node(self, node: int) -> None:
        for neighbour in self._adjacency.pop(node):
            del self._adjacency[neighbour][node]
        del self._nodes[node]
        self._frontiers.discard(node)

    def _set_edge(self, u: int, v: int, cost: float | None) -> None:
        if cost is None:
            self._adjacency[u].pop(v, None)
            self._adjacency[v].pop(u, None)
        else:
            self._adjacency[u][v] = cost
            self._adjacency[v][u] = cost

    def _near_nodes(self, xy: XY, radius: float, frontiers: bool) -> list[tuple[float, int]]:
        """(distance, id) of nodes within radius, nearest first (frontiers included if asked)."""
        found = []
        for node, (x, y) in self._nodes.items():
            if frontiers or node not in self._frontiers:
                d = math.hypot(x - xy[0], y - xy[1])
                if d <= radius:
                    found.append((d, node))
        return sorted(found)

    # -- public API ---------------------------------------------------------------------------

    def update(self, robot_xy: ArrayLike, grid: OccupancyGrid) -> int:
        """Fold one grid into the graph; returns the id of the robot's node."""
        robot = _xy(robot_xy, "robot_xy")
        if not grid.contains(robot):
            raise ValueError(f"robot {robot} is outside the grid {grid.bounds}")
        if self._resolution is None:
            self._resolution = grid.resolution
        elif not math.isclose(grid.resolution, self._resolution):
            raise ValueError(f"grid resolution changed from {self._resolution} to {grid.resolution} m")

        visible = visible_cells(grid, robot)
        rows, cols = np.nonzero(visible)
        gx, gy = self._global_key(grid, (0, 0))
        self._explored.update(zip((cols + gx).tolist(), (rows + gy).tolist(), strict=True))

        # Re-check every edge whose two ends are in view.
        in_view = {node for node, xy in self._nodes.items() if grid.contains(xy)}
        for u in sorted(in_view):
            for v in [v for v in self._adjacency[u] if v > u and v in in_view]:
                self._set_edge(u, v, self._edge_cost(grid, self._nodes[u], self._nodes[v]))

        robot_node = self._robot_node(grid, robot)
        self._prune_frontiers(grid, robot)
        self._add_frontiers(grid, robot, robot_node, visible)
        return robot_node

    def _robot_node(self, grid: OccupancyGrid, robot: XY) -> int:
        """The nearest visited node in line of sight within node_spacing_m (a new one if none),
        its edges to the nodes on the grid within edge_radius_m made or re-judged."""
        node = next(
            (
                near
                for _, near in self._near_nodes(robot, self._params.node_spacing_m, frontiers=False)
                if self._edge_cost(grid, robot, self._nodes[near]) is not None
            ),
            None,
        )
        if node is None:
            node = self._add_node(robot, frontier=False)
        xy = self._nodes[node]
        for _, other in self._near_nodes(xy, self._params.edge_radius_m, frontiers=True):
            if other != node and grid.contains(self._nodes[other]):  # off the grid: nothing to judge by
                self._set_edge(node, other, self._edge_cost(grid, xy, self._nodes[other]))
        return node

    def _prune_frontiers(self, grid: OccupancyGrid, robot: XY) -> None:
        """Drop the frontiers the robot has reached, those with nothing unseen next to them and
        those on a blocked cell. One that only lost its edges stays, asleep (see the module
        docstring)."""
        for node in sorted(self._frontiers):
            xy = self._nodes[node]
            stale = math.hypot(xy[0] - robot[0], xy[1] - robot[1]) < self._params.frontier_spacing_m or (
                node != self._target and not self._next_to_unexplored(self._global_key(grid, grid.world_to_cell(xy)))
            )
            if grid.contains(xy):
                ix, iy = grid.world_to_cell(xy)
                stale = stale or bool(grid.blocked[iy, ix])
            if stale:
                self._remove_node(node)

    def _add_frontiers(self, grid: OccupancyGrid, robot: XY, robot_node: int, visible: np.ndarray) -> None:
        """Frontier nodes joined to the robot's node, or through the robot where only the robot
        sees them (see the module docstring); a sleeping frontier the robot sees again is joined
        the same way."""
        for node in sorted(n for n in self._frontiers if not self._adjacency[n]):
            xy = self._nodes[node]
            if grid.contains(xy) and visible[grid.world_to_cell(xy)[::-1]]:
                self._set_edge(node, robot_node, self._frontier_link(grid, robot, robot_node, xy))
        ny, nx = grid.shape
        ring = (
            [(ix, 0) for ix in range(nx)]
            + [(nx - 1, iy) for iy in range(1, ny)]
            + [(ix, ny - 1) for ix in range(nx - 2, -1, -1)]
            + [(0, iy) for iy in range(ny - 2, 0, -1)]
        )
        spacing = self._params.frontier_spacing_m
        for cell in ring:
            ix, iy = cell
            if grid.blocked[iy, ix] or not visible[iy, ix]:
                continue
            if not self._next_to_unexplored(self._global_key(grid, cell)):
                continue
            xy = grid.cell_to_world(cell)
            if self._near_nodes(xy, spacing, frontiers=True):
                continue
            cost = self._frontier_link(grid, robot, robot_node, xy)
            if cost is not None:
                self._set_edge(self._add_node(xy, frontier=True), robot_node, cost)

    def _frontier_link(self, grid: OccupancyGrid, robot: XY, robot_node: int, xy: XY) -> float | None:
        """The cost of joining a frontier at ``xy`` to the robot's node: straight, else round a
        corner through the robot, which sees both; None when neither is clear."""
        anchor = self._nodes[robot_node]
        cost = self._edge_cost(grid, anchor, xy)
        if cost is None:
            seen = self._edge_cost(grid, robot, xy)
            cost = None if seen is None else seen + (self._edge_cost(grid, robot, anchor) or 0.0)
        return cost

    def plan(self, robot_xy: ArrayLike, goal_xy: ArrayLike, grid: OccupancyGrid) -> GraphRoute | None:
        """The route towards the goal, or None when neither the goal nor a frontier is reachable."""
        robot = _xy(robot_xy, "robot_xy")
        goal = _xy(goal_xy, "goal_xy")
        if not grid.contains(robot):
            raise ValueError(f"robot {robot} is outside the grid {grid.bounds}")
        direct = self._edge_cost(grid, robot, goal)
        if direct is not None:
            return GraphRoute(waypoints=[goal], node_ids=[], cost=direct, reaches_goal=True)

        sources = self._attach(grid, robot, self._nodes)
        if not sources:  # robot sees no node: fall back on the nearest visited one
            nearest = self._near_nodes(robot, math.inf, frontiers=False)
            sources = {nearest[0][1]: nearest[0][0]} if nearest else {}
        dist, prev = dijkstra(self._adjacency, sources)

        if grid.contains(goal):
            goal_links = self._attach(grid, goal, dist)
        else:
            goal_links = {
                node: d
                for d, node in self._near_nodes(goal, self._params.node_spacing_m, frontiers=False)
                if node in dist
            }
        previous, self._target = self._target, None
        if goal_links:
            cost, end = min((dist[node] + link, node) for node, link in goal_links.items())
            return self._route(prev, end, cost, goal)
        scores = {
            node: dist[node] + math.hypot(self._nodes[node][0] - goal[0], self._nodes[node][1] - goal[1])
            for node in self._frontiers
            if node in dist
        }
        if not scores:
            return None
        best, end = min((score, node) for node, score in scores.items())
        if previous in scores and scores[previous] <= best + self._params.frontier_switch_m:
            end = previous  # hysteresis: two frontiers that score alike swapped at every step
        self._target = end
        return self._route(prev, end, dist[end], None)

    def _attach(self, grid: OccupancyGrid, xy: XY, nodes: Iterable[int]) -> dict[int, float]:
        """Nodes in line of sight of a point on the grid, with the segment costs."""
        links = {}
        for node in nodes:
            cost = self._edge_cost(grid, xy, self._nodes[node])
            if cost is not None:
                links[node] = cost
        return links

    def _route(self, prev: dict[int, int], end: int, cost: float, goal: XY | None) -> GraphRoute:
        node_ids = [end]
        while node_ids[-1] in prev:
            node_ids.append(prev[node_ids[-1]])
        node_ids.reverse()
        waypoints = [self._nodes[node] for node in node_ids]
        if goal is not None:
            waypoints.append(goal)
        return GraphRoute(waypoints=waypoints, node_ids=node_ids, cost=cost, reaches_goal=goal is not None)

    def route(self, robot_xy: ArrayLike, goal_xy: ArrayLike, grid: OccupancyGrid) -> list[XY] | None:
        """Waypoints (world frame) from the robot towards the goal; see ``plan``."""
        found = self.plan(robot_xy, goal_xy, grid)
        return None if found is None else found.waypoints

    def snapshot(self) -> GraphSnapshot:
        nodes = [(node, x, y, node in self._frontiers) for node, (x, y) in sorted(self._nodes.items())]
        edges = [
            (u, v, cost) for u in sorted(self._adjacency) for v, cost in sorted(self._adjacency[u].items()) if u < v
        ]
        return GraphSnapshot(nodes=nodes, edges=edges)
