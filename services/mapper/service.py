"""mapper service: cloud + pose in; the local occupancy grid (10 Hz) and the navigation graph out.

The grid is rebuilt from each scan (``build_grid``) plus the returns of the last second that no
newer ray has seen through (``RecentReturns``); the graph persists for the episode, is
updated every ``graph.period_s`` and publishes the Dijkstra route towards the current goal,
which the planner uses when the grid alone cannot reach the goal.
"""

from __future__ import annotations

import sys
import time
from typing import Any

from services.mapper.grid import RecentReturns, build_grid
from services.mapper.navgraph import NavGraph
from shared.grid import OccupancyGrid, filter_cloud
from shared.runtime.clock import ticks
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.schemas import EpisodeStart, Goal, Header, NavGraphMsg, OccupancyGridMsg, PointCloud, Pose2D
from shared.schemas.messages import GraphEdge, GraphNode, array_to_bytes


def grid_message(grid: OccupancyGrid, header: Header) -> OccupancyGridMsg:
    height, width = grid.prob.shape
    return OccupancyGridMsg(
        header=header,
        origin_x=grid.origin_xy[0],
        origin_y=grid.origin_xy[1],
        resolution=grid.resolution,
        width=width,
        height=height,
        data=array_to_bytes(grid.prob),
    )


class MapperNode:
    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self.graph = NavGraph(shell.params.graph)
        self.memory = RecentReturns.from_params(shell.params.grid)
        self.last_cloud: PointCloud | None = None
        self.next_graph_wall = 0.0
        shell.input("cloud", shell.keys.cloud, PointCloud)
        shell.input("pose", shell.keys.pose, Pose2D)
        shell.input("goal", shell.keys.goal, Goal, latched=True)
        shell.on_episode(self.on_episode)
        self.cloud_ticks = ticks(0.1)
        shell.add_loop(
            Loop("grid", self.cloud_ticks, 0.1, {"cloud": self.cloud_ticks, "pose": 1, "goal": 1}, self.step)
        )

    def on_episode(self, _: EpisodeStart) -> None:
        self.graph = NavGraph(self.shell.params.graph)
        self.memory = RecentReturns.from_params(self.shell.params.grid)
        self.last_cloud = None

    def step(self, tick: int, inputs: dict[str, Any]) -> None:
        cloud: PointCloud | None = inputs.get("cloud")
        pose: Pose2D | None = inputs.get("pose")
        if cloud is None or pose is None or (tick < 0 and cloud is self.last_cloud):
            return  # real time: nothing new to map
        self.last_cloud = cloud
        params = self.shell.params
        robot = (pose.x, pose.y)
        returns = self.memory.update(cloud.header.stamp, filter_cloud(cloud.points, robot, params.grid), robot)
        grid = build_grid(returns, robot, params.grid)
        header = Header(stamp=cloud.header.stamp, tick=tick, episode=self.shell.episode, frame_id="map")
        self.shell.publish(self.shell.keys.grid, grid_message(grid, header))
        if tick >= 0:
            due = tick % ticks(params.graph.period_s) == 0
        else:
            due = header.stamp >= self.next_graph_wall
            if due:
                self.next_graph_wall = header.stamp + params.graph.period_s
        if due:
            self.publish_graph(robot, grid, header, inputs.get("goal"))

    def publish_graph(self, robot: tuple[float, float], grid: OccupancyGrid, header: Header, goal: Goal | None) -> None:
        started = time.monotonic()  # the graph's own work, apart from the grid's
        self.graph.update(robot, grid)
        route = self.graph.route(robot, (goal.x, goal.y), grid) if goal is not None and not goal.cancel else None
        snapshot = self.graph.snapshot()
        self.shell.publish(
            self.shell.keys.graph,
            NavGraphMsg(
                header=header,
                nodes=[GraphNode(id=i, x=x, y=y, frontier=f) for i, x, y, f in snapshot.nodes],
                edges=[GraphEdge(u=u, v=v, cost=c) for u, v, c in snapshot.edges],
                route=route or [],
            ),
            started,
        )


def main() -> int:
    return main_for("mapper", __doc__ or "", MapperNode)


if __name__ == "__main__":
    sys.exit(main())
