"""Navigation graph: Dijkstra against networkx, edge upkeep, and escaping a U-shaped dead end.

Scans come from a 2-D ray cast against wall segments written here, so the grid sees what a
LiDAR would: the near faces of walls, with the space behind them unobserved.
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np
import pytest

from services.mapper.grid import build_grid
from services.mapper.navgraph import NavGraph, dijkstra
from services.planner.rolling import plan_step
from shared.grid import OccupancyGrid, filter_cloud
from shared.params import GraphParams, GridParams, PlannerParams

GRID = GridParams(inflation_m=0.2)  # the synthetic worlds' gaps are laid out for a 0.2 m contact radius
GRAPH = GraphParams()
# A U open towards -x, 8 m deep and 8 m wide: larger than the 10 m grid seen from inside it.
U_WALLS = np.array([[8.0, -4.0, 8.0, 4.0], [0.0, -4.0, 8.0, -4.0], [0.0, 4.0, 8.0, 4.0]])


def ray_cast(robot: np.ndarray, walls: np.ndarray, rays: int = 2880, max_range: float = 15.0) -> np.ndarray:
    """LiDAR returns (N, 3) at z = 0.5 m: the first wall hit along each of ``rays`` directions."""
    angles = np.arange(rays) * 2 * np.pi / rays
    d = np.column_stack([np.cos(angles), np.sin(angles)])
    q, e = walls[:, :2], walls[:, 2:] - walls[:, :2]
    w = q[None] - robot[None, None]
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * e[None, :, 1] - w[..., 1] * e[None, :, 0]) / den
        u = (w[..., 0] * d[:, None, 1] - w[..., 1] * d[:, None, 0]) / den
    hit = (den != 0) & (t > 0) & (u >= 0) & (u <= 1) & (t <= max_range)
    t = np.where(hit, t, np.inf).min(axis=1)
    points = robot + t[np.isfinite(t), None] * d[np.isfinite(t)]
    return np.column_stack([points, np.full(len(points), 0.5)])


def scan_grid(robot: np.ndarray, walls: np.ndarray) -> OccupancyGrid:
    cloud = ray_cast(robot, walls) if len(walls) else np.zeros((0, 3))
    return build_grid(filter_cloud(cloud, robot, GRID), robot, GRID)


def crosses(a: np.ndarray, b: np.ndarray, walls: np.ndarray) -> bool:
    def orient(p, q, r):
        return np.sign(
            (q[..., 0] - p[..., 0]) * (r[..., 1] - p[..., 1]) - (q[..., 1] - p[..., 1]) * (r[..., 0] - p[..., 0])
        )

    p, q = walls[:, :2], walls[:, 2:]
    return bool(np.any((orient(a, b, p) != orient(a, b, q)) & (orient(p, q, a) != orient(p, q, b))))


def walk(robot: np.ndarray, waypoints: list[tuple[float, float]], step: float) -> np.ndarray:
    """Move ``step`` metres along the polyline robot -> waypoints."""
    position = robot.copy()
    for waypoint in waypoints:
        target = np.asarray(waypoint)
        gap = float(np.linalg.norm(target - position))
        if gap >= step:
            return position + (target - position) * step / gap
        step -= gap
        position = target
    return position


def as_networkx(graph: NavGraph) -> nx.Graph:
    snapshot = graph.snapshot()
    g = nx.Graph()
    g.add_nodes_from(node for node, *_ in snapshot.nodes)
    g.add_weighted_edges_from(snapshot.edges)
    return g


def test_dijkstra_equals_networkx_on_random_graphs() -> None:
    rng = np.random.default_rng(21)
    for _ in range(40):
        g = nx.gnm_random_graph(int(rng.integers(5, 40)), int(rng.integers(5, 120)), seed=int(rng.integers(1e9)))
        for u, v in g.edges:
            g[u][v]["weight"] = float(rng.uniform(0.1, 5.0))
        adjacency = {n: {m: g[n][m]["weight"] for m in g[n]} for n in g.nodes}
        sources = {int(n): float(rng.uniform(0, 2)) for n in rng.choice(g.number_of_nodes(), 2, replace=False)}
        dist, prev = dijkstra(adjacency, sources)
        reference = g.copy()  # a super source joined to the sources by their initial costs
        reference.add_weighted_edges_from((-1, n, c) for n, c in sources.items())
        expected = nx.single_source_dijkstra_path_length(reference, -1)
        expected.pop(-1)
        assert dist.keys() == expected.keys()
        for node, cost in expected.items():
            assert dist[node] == pytest.approx(cost, rel=1e-12)
            if node in prev:  # the predecessor lies on a shortest path
                assert dist[prev[node]] + adjacency[prev[node]][node] == pytest.approx(cost, rel=1e-12)


def test_graph_leads_the_robot_out_of_a_u_shaped_dead_end() -> None:
    graph = NavGraph(GRAPH)
    robot, goal = np.array([6.0, 0.0]), (16.0, 0.0)
    escaped = False  # once out beside the U, the robot must never go back inside
    for _ in range(150):
        grid = scan_grid(robot, U_WALLS)
        graph.update(robot, grid)
        plan = graph.plan(robot, goal, grid)
        assert plan is not None, f"no route from {robot}"
        # The chosen route is a shortest path of the published graph (networkx on the snapshot).
        if len(plan.node_ids) >= 2:
            g = as_networkx(graph)
            along = sum(g[u][v]["weight"] for u, v in zip(plan.node_ids, plan.node_ids[1:], strict=False))
            assert along == pytest.approx(nx.dijkstra_path_length(g, plan.node_ids[0], plan.node_ids[-1]))
        if math.dist(robot, goal) < 0.2:
            break
        escaped = escaped or abs(robot[1]) > 4.1  # beside the U, outside its walls at |y| = 4
        new = walk(robot, plan.waypoints, 0.5)
        assert not crosses(robot, new, U_WALLS), f"walked through a wall from {robot} to {new}"
        robot = new
        if escaped:
            assert not (0.0 < robot[0] < 8.0 and abs(robot[1]) < 4.0), f"back in the dead end at {robot}"
    assert math.dist(robot, goal) < 0.2, f"stopped at {robot}"
    assert escaped
    assert all(u < v and c > 0 for u, v, c in graph.snapshot().edges)


def random_boxes(seed: int, count: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    segments = []
    for _ in range(count):
        (cx, cy), (hx, hy) = rng.uniform([3.0, -6.0], [22.0, 8.0]), rng.uniform(0.3, 1.5, 2)
        corners = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
        segments += [(*corners[i], *corners[(i + 1) % 4]) for i in range(4)]
    return np.array(segments)


@pytest.mark.parametrize(
    ("walls", "start", "goal"),
    [
        (U_WALLS, (6.0, 0.0), (16.0, 0.0)),  # eq. 7 alone oscillates inside this U for ever
        (random_boxes(4, 14), (0.0, 0.0), (25.0, 2.0)),  # aiming at graph nodes on the grid flip-flopped here
        (random_boxes(22, 22), (0.0, 0.0), (25.0, 2.0)),
    ],
)
def test_graph_and_rolling_planner_reach_the_goal(walls: np.ndarray, start, goal) -> None:
    """The whole chain: scan -> grid -> graph update and route -> plan_step -> walk along the path."""
    graph, planner = NavGraph(GRAPH), PlannerParams()
    robot = np.array(start)
    for _ in range(200):
        grid = scan_grid(robot, walls)
        graph.update(robot, grid)
        result = plan_step(grid, robot, goal, graph.route(robot, goal, grid), planner, GRID.p_thresh)
        if math.dist(robot, goal) < 0.3:
            break
        assert result.path is not None, f"{result.reason} at {robot}"
        new = walk(robot, [tuple(p) for p in result.path[1:]], 0.5)
        assert not crosses(robot, new, walls), f"walked through a wall from {robot} to {new}"
        robot = new
    assert math.dist(robot, goal) < 0.3, f"stopped at {robot}"


def test_goal_near_the_robot_gives_the_goal_not_a_deadlock() -> None:
    graph = NavGraph(GRAPH)
    robot = np.array([0.0, 0.0])
    grid = scan_grid(robot, np.zeros((0, 4)))
    node = graph.update(robot, grid)
    assert graph.snapshot().nodes[0][:3] == (node, 0.0, 0.0)
    assert graph.route(robot, (0.6, 0.2), grid) == [(0.6, 0.2)]  # the goal shares the robot's node
    assert graph.route(robot, (0.0, 0.0), grid) == [(0.0, 0.0)]


def test_routes_back_to_a_visited_place_off_the_grid_and_follows_the_goal() -> None:
    graph = NavGraph(GRAPH)
    empty = np.zeros((0, 4))
    for x in np.arange(0.0, 8.5, 0.5):
        robot = np.array([x, 0.0])
        grid = scan_grid(robot, empty)
        graph.update(robot, grid)
    plan = graph.plan(robot, (0.3, 0.4), grid)  # 8 m behind: off the grid, near the first node
    assert plan is not None and plan.reaches_goal and plan.waypoints[-1] == (0.3, 0.4)
    assert plan.waypoints[-2] == (0.0, 0.0)
    ahead = graph.plan(robot, (30.0, 0.0), grid)  # a new goal: no waypoint of the old one remains
    assert ahead is not None and not ahead.reaches_goal and ahead.waypoints[-1][0] > robot[0] + 4.0


def test_edges_seen_blocked_are_removed() -> None:
    graph = NavGraph(GRAPH)
    empty = np.zeros((0, 4))
    a = graph.update(np.array([0.0, 0.0]), scan_grid(np.array([0.0, 0.0]), empty))
    b = graph.update(np.array([2.0, 0.0]), scan_grid(np.array([2.0, 0.0]), empty))
    assert a != b and as_networkx(graph).has_edge(a, b)
    assert as_networkx(graph)[a][b]["weight"] == pytest.approx(2.0)  # free space: cost = length
    wall = np.array([[1.0, -3.0, 1.0, 3.0]])
    assert graph.update(np.array([2.0, 0.0]), scan_grid(np.array([2.0, 0.0]), wall)) == b
    assert not as_networkx(graph).has_edge(a, b)


def test_enclosed_robot_has_no_frontier_and_no_route() -> None:
    box = np.array([[-1.5, -1.5, 1.5, -1.5], [1.5, -1.5, 1.5, 1.5], [1.5, 1.5, -1.5, 1.5], [-1.5, 1.5, -1.5, -1.5]])
    graph = NavGraph(GRAPH)
    robot = np.array([0.0, 0.0])
    grid = scan_grid(robot, box)
    graph.update(robot, grid)
    assert not any(frontier for *_, frontier in graph.snapshot().nodes)
    assert graph.route(robot, (10.0, 0.0), grid) is None
    assert graph.route(robot, (0.5, 0.5), grid) == [(0.5, 0.5)]


def test_bad_input() -> None:
    graph = NavGraph(GRAPH)
    grid = scan_grid(np.array([0.0, 0.0]), np.zeros((0, 4)))
    with pytest.raises(ValueError, match="outside the grid"):
        graph.update((20.0, 0.0), grid)
    with pytest.raises(ValueError, match="finite"):
        graph.route((0.0, 0.0), (math.nan, 0.0), grid)
