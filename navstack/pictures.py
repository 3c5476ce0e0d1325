"""Pictures of a mission: world, occupancy grid, navigation graph, A* path, MPC prediction,
executed path and LiDAR points on one top-down figure (matplotlib, Agg, no pyplot state)."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon

from shared.schemas import (
    EpisodeResult,
    MessageError,
    MpcPlan,
    NavGraphMsg,
    OccupancyGridMsg,
    PathMsg,
    PointCloud,
    StackKeys,
    decode,
)
from shared.worlds import Task, World

GROUND_Z_M = 0.05  # returns below this height are the floor [m]


class Snapshots:
    """The newest grid, graph, path, plan and cloud of a stack instance (decoded when drawn)."""

    MODELS: dict[str, type] = {
        "grid": OccupancyGridMsg,
        "graph": NavGraphMsg,
        "path": PathMsg,
        "plan": MpcPlan,
        "cloud": PointCloud,
    }

    def __init__(self, session: zenoh.Session, keys: StackKeys) -> None:
        self._raw: dict[str, bytes] = {}
        self._lock = threading.Lock()
        self._subscribers = [
            session.declare_subscriber(getattr(keys, name), self._keeper(name)) for name in self.MODELS
        ]

    def _keeper(self, name: str) -> Any:
        def keep(sample: zenoh.Sample) -> None:
            if name == "plan":
                payload = sample.payload.to_bytes()
                try:
                    if not decode(payload, MpcPlan).states:
                        return  # keep the last real prediction, not a stop
                except MessageError:
                    return
            with self._lock:
                self._raw[name] = sample.payload.to_bytes()

        return keep

    def clear(self) -> None:
        with self._lock:
            self._raw.clear()

    def get(self, name: str) -> Any:
        with self._lock:
            payload = self._raw.get(name)
        if payload is None:
            return None
        try:
            return decode(payload, self.MODELS[name])
        except MessageError:
            return None


def draw_world(ax: Any, world: World, task: Task | None = None) -> None:
    for i, solid in enumerate(world.solids()):
        label = "obstacle" if i == 0 else None
        ax.add_patch(Polygon(solid.footprint, closed=True, facecolor="0.55", edgecolor="0.3", lw=0.5, label=label))
    if task is not None:
        ax.plot(*task.start[:2], marker="o", color="tab:purple", ms=9, label="start")
        goals = np.asarray(task.goals)
        ax.plot(goals[:, 0], goals[:, 1], "*", color="tab:blue", ms=13, label="goals")
        for i, (gx, gy) in enumerate(task.goals, 1):
            ax.annotate(str(i), (gx, gy), textcoords="offset points", xytext=(6, 6), fontsize=8)
    if world.bounds is not None:
        xmin, ymin, xmax, ymax = world.bounds
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def task_figure(world: World, task: Task, result: EpisodeResult, snapshots: Any) -> Figure:
    """The mission picture; ``snapshots.get(name)`` gives the newest grid, graph, path, plan and cloud
    (or None). Every mark has a legend entry, the grid a colour bar; both sit outside the map, so
    neither hides the robot or a goal."""
    figure = Figure(figsize=(10, 8.5))
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    grid: OccupancyGridMsg | None = snapshots.get("grid")
    if grid is not None:
        extent = (
            grid.origin_x,
            grid.origin_x + grid.width * grid.resolution,
            grid.origin_y,
            grid.origin_y + grid.height * grid.resolution,
        )
        image = ax.imshow(grid.prob, origin="lower", extent=extent, cmap="Reds", vmin=0, vmax=1, alpha=0.6, zorder=0)
        figure.colorbar(image, ax=ax, fraction=0.04, pad=0.02, label="occupancy probability (local grid)")
    draw_world(ax, world, task)
    graph: NavGraphMsg | None = snapshots.get("graph")
    if graph is not None:
        nodes = {n.id: n for n in graph.nodes}
        edges = [(nodes[e.u], nodes[e.v]) for e in graph.edges if e.u in nodes and e.v in nodes]
        for i, (a, b) in enumerate(edges):
            ax.plot([a.x, b.x], [a.y, b.y], color="tab:cyan", lw=0.6, zorder=2, label="graph edge" if i == 0 else None)
        for frontier, marker, color, label in (
            (False, "o", "tab:cyan", "graph node"),
            (True, "s", "tab:olive", "frontier node"),
        ):
            xy = np.array([(n.x, n.y) for n in graph.nodes if n.frontier == frontier]).reshape(-1, 2)
            if len(xy):
                ax.plot(xy[:, 0], xy[:, 1], marker, color=color, ms=4, ls="none", zorder=3, label=label)
    cloud: PointCloud | None = snapshots.get("cloud")
    if cloud is not None and cloud.count:
        points = cloud.points[cloud.points[:, 2] > GROUND_Z_M]  # obstacles, not the floor rings
        points = points[:: max(1, len(points) // 3000)]
        ax.scatter(points[:, 0], points[:, 1], s=1, color="gold", zorder=4, label="LiDAR returns (last scan)")
    trajectory = np.asarray(result.trajectory)
    if trajectory.size:
        ax.plot(trajectory[:, 1], trajectory[:, 2], color="tab:red", lw=1.6, zorder=5, label="executed")
        ax.plot(trajectory[-1, 1], trajectory[-1, 2], "o", color="tab:green", ms=7, zorder=6, label="robot")
    path: PathMsg | None = snapshots.get("path")
    if path is not None and path.points:
        points = np.asarray(path.points)
        ax.plot(points[:, 0], points[:, 1], ":", color="0.2", lw=1.4, zorder=5, label=f"A* path ({path.source})")
    plan: MpcPlan | None = snapshots.get("plan")
    if plan is not None and plan.states:
        states = np.asarray(plan.states)
        ax.plot(states[:, 0], states[:, 1], color="tab:orange", lw=1.4, zorder=6, label="MPC prediction")
    verdict = "success" if result.success else ("collision" if result.collision else "failed")
    ax.set_title(f"{world.name} / {task.name}: {verdict}, PL {result.path_length_m:.1f} m, t {result.elapsed_s:.1f} s")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=4, fontsize=7, frameon=False)
    figure.tight_layout()
    return figure


def draw_task(world: World, task: Task, result: EpisodeResult, snapshots: Snapshots, png: Path) -> None:
    task_figure(world, task, result, snapshots).savefig(png, dpi=110)
