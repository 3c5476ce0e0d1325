"""Mission pictures: a legend entry for every mark, a colour bar for the grid, neither over the map."""

from __future__ import annotations

from typing import Any

import numpy as np

from navstack.pictures import task_figure
from services.mapper.service import grid_message
from shared.grid import OccupancyGrid
from shared.schemas import Header, MpcPlan, NavGraphMsg, PathMsg, PointCloud
from shared.schemas.messages import GraphEdge, GraphNode
from shared.worlds import load_world
from tests.conftest import successful_result


class Fixed:
    def __init__(self, **messages: Any) -> None:
        self.messages = messages

    def get(self, name: str) -> Any:
        return self.messages.get(name)


def test_every_mark_has_a_legend_entry_outside_the_map() -> None:
    world = load_world("E1")
    task = world.task("e1_straight")
    (sx, sy, _), (gx, gy) = task.start, task.goals[0]
    header = Header(stamp=1.0)
    prob = np.zeros((40, 40), dtype=np.float32)
    prob[20, 25] = 0.9
    grid = grid_message(OccupancyGrid(origin_xy=(sx - 5, sy - 5), resolution=0.25, prob=prob, p_thresh=0.45), header)
    graph = NavGraphMsg(
        header=header,
        nodes=[GraphNode(id=0, x=sx, y=sy), GraphNode(id=1, x=sx + 2, y=sy, frontier=True)],
        edges=[GraphEdge(u=0, v=1, cost=2.0)],
    )
    path = PathMsg(header=header, points=[(sx, sy), (gx, gy)])
    plan = MpcPlan(
        header=header,
        dt=0.1,
        states=[(sx, sy, 0.0), (sx + 1, sy, 0.0)],
        controls=[(0.5, 0.0, 0.0)] * 2,
        solve_ms=1.0,
        iterations=3,
        status="ok",
        cost=1.0,
        success=True,
    )
    cloud = PointCloud.from_points(header, np.array([[sx + 3, sy + 1, 0.5], [sx + 3, sy - 1, 0.5]]))
    result = successful_result(task.name, trajectory=[(0.0, sx, sy, 0.0), (9.0, gx, gy, 0.0)])
    figure = task_figure(world, task, result, Fixed(grid=grid, graph=graph, path=path, plan=plan, cloud=cloud))
    ax, colorbar = figure.axes
    assert "occupancy" in colorbar.get_ylabel()
    labels = set(ax.get_legend_handles_labels()[1])
    assert {
        "obstacle",
        "start",
        "goals",
        "graph edge",
        "graph node",
        "frontier node",
        "executed",
        "robot",
        "MPC prediction",
        "LiDAR returns (last scan)",
        "A* path (goal)",
    } <= labels
    renderer = figure.canvas.get_renderer()  # type: ignore[attr-defined]
    legend = ax.get_legend().get_window_extent(renderer)
    for x, y in ((gx, gy), (sx, sy), tuple(result.trajectory[-1][1:3])):  # goal, start, robot
        px, py = ax.transData.transform((x, y))
        assert not legend.contains(px, py)
    assert legend.y1 <= ax.get_window_extent(renderer).y0  # below the map, never over it
