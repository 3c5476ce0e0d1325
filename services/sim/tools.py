"""World inspection behind ``navstack world info|show`` (the benchmarks are in :mod:`services.sim.bench`).

Free space is summarised on a clearance map: for every cell centre of a regular grid over the
world bounds, the exact ground-plane distance to the nearest obstacle footprint (the convex hull
of each solid's projection) that reaches below the robot's height. A route's narrowest passage
is the widest-path (maximin) bottleneck of that map between two points, found by bisection on
the clearance threshold with connected-component labelling; twice that clearance is the clear
width of the narrowest opening the route must pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from shared.worlds import Task, World, load_world

ROBOT_HEIGHT_M = 0.40  # [m] solids whose bottom is above this do not block the robot
ROBOT_RADIUS_M = 0.30  # [m] disc standing in for the robot in the free-space summaries
DEFAULT_RESOLUTION_M = 0.1  # [m] clearance map cell size
DEFAULT_CUTOFF_M = 3.0  # [m] clearance map values are capped here


@dataclass(frozen=True)
class ClearanceMap:
    """Distance [m] from each cell centre to the nearest blocking footprint, capped at ``cutoff``.

    Cell (i, j) has its centre at (x0 + (j + 0.5) res, y0 + (i + 0.5) res).
    """

    origin: tuple[float, float]
    resolution: float
    cutoff: float
    distance: np.ndarray  # (H, W) float [m]

    def cell(self, x: float, y: float) -> tuple[int, int] | None:
        """(row, column) of the cell containing (x, y), None outside the map."""
        j = math.floor((x - self.origin[0]) / self.resolution)
        i = math.floor((y - self.origin[1]) / self.resolution)
        h, w = self.distance.shape
        return (i, j) if 0 <= i < h and 0 <= j < w else None

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.distance.shape
        xs = self.origin[0] + (np.arange(w) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(h) + 0.5) * self.resolution
        return xs, ys


def polygon_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Distance from (M, 2) points to a counter-clockwise convex polygon (K, 2); 0 inside."""
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    ab = b - a  # (K, 2)
    ap = points[:, None, :] - a[None, :, :]  # (M, K, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-18), 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - closest, axis=-1).min(axis=1)
    if len(polygon) < 3:
        return d
    inside = ((ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]) >= 0.0).all(axis=1)
    return np.where(inside, 0.0, d)


def blocking_footprints(
    world: World, task: Task | None = None, robot_height: float = ROBOT_HEIGHT_M
) -> list[np.ndarray]:
    """Footprints of the static solids below ``robot_height`` plus never-moving dynamic obstacles."""
    solids = [s for s in world.solids() if s.aabb()[2] < robot_height]
    standing = [d for d in (*world.dynamic, *(task.dynamic if task else ())) if d.is_static]
    solids += [d.solid_at(d.waypoints[0]) for d in standing]
    return [s.footprint for s in solids]


def clearance_map(
    world: World,
    task: Task | None = None,
    resolution: float = DEFAULT_RESOLUTION_M,
    cutoff: float = DEFAULT_CUTOFF_M,
) -> ClearanceMap:
    """Clearance of every cell of the world bounds (see :class:`ClearanceMap`)."""
    assert world.bounds is not None
    xmin, ymin, xmax, ymax = world.bounds
    w = max(1, math.ceil((xmax - xmin) / resolution))
    h = max(1, math.ceil((ymax - ymin) / resolution))
    cmap = ClearanceMap((xmin, ymin), resolution, cutoff, np.full((h, w), cutoff))
    xs, ys = cmap.centres()
    for polygon in blocking_footprints(world, task):
        lo, hi = polygon.min(axis=0) - cutoff, polygon.max(axis=0) + cutoff
        cols = np.nonzero((xs >= lo[0]) & (xs <= hi[0]))[0]
        rows = np.nonzero((ys >= lo[1]) & (ys <= hi[1]))[0]
        if len(cols) == 0 or len(rows) == 0:
            continue
        gx, gy = np.meshgrid(xs[cols], ys[rows])
        d = polygon_distance(np.c_[gx.ravel(), gy.ravel()], polygon).reshape(gx.shape)
        block = cmap.distance[np.ix_(rows, cols)]
        cmap.distance[np.ix_(rows, cols)] = np.minimum(block, d)
    return cmap


def bottleneck_clearance(cmap: ClearanceMap, a: tuple[float, float], b: tuple[float, float]) -> float:
    """Largest clearance c such that a path of cells with clearance >= c joins a and b (0 if none)."""
    ca, cb = cmap.cell(*a), cmap.cell(*b)
    if ca is None or cb is None:
        return 0.0
    top = min(cmap.distance[ca], cmap.distance[cb])
    levels = np.unique(cmap.distance)
    levels = levels[(levels > 0.0) & (levels <= top)]
    if levels.size == 0 or not _connected(cmap.distance >= levels[0], ca, cb):
        return 0.0
    lo, hi = 0, len(levels) - 1  # invariant: connected at levels[lo]
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if _connected(cmap.distance >= levels[mid], ca, cb):
            lo = mid
        else:
            hi = mid - 1
    return float(levels[lo])


def _connected(free: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    if not (free[a] and free[b]):
        return False
    labels, _ = ndimage.label(free)  # 4-connectivity
    return bool(labels[a] == labels[b])


def task_bottleneck(cmap: ClearanceMap, task: Task) -> float:
    """Smallest bottleneck clearance over the legs start -> g1 -> g2 -> ... of ``task`` [m]."""
    points: list[tuple[float, float]] = [(task.start[0], task.start[1]), *task.goals]
    return min(bottleneck_clearance(cmap, p, q) for p, q in zip(points[:-1], points[1:], strict=True))


def world_info(ref: str | Path | World) -> dict[str, Any]:
    """Summary of a world: obstacle counts and bounds, free space, narrowest passages, suites."""
    world = ref if isinstance(ref, World) else load_world(ref)
    cmap = clearance_map(world)
    bbox = world.bbox()
    cell_area = cmap.resolution**2
    tasks = []
    passages: list[float] = []
    for task in world.tasks:
        task_map = clearance_map(world, task) if task.dynamic else cmap
        passages.append(round(2.0 * task_bottleneck(task_map, task), 3))
        tasks.append(
            {
                "name": task.name,
                "kind": task.kind,
                "goals": len(task.goals),
                "d0_m": round(task.d0, 3),
                "time_budget_s": task.time_budget_s,
                "weight": task.weight,
                "dynamic_obstacles": len(task.dynamic),
                "narrowest_passage_m": passages[-1],
            }
        )
    return {
        "name": world.name,
        "description": world.description,
        "source": world.source,
        "obstacle_count": len(world.solids()),
        "boxes": len(world.boxes),
        "cylinders": len(world.cylinders),
        "dynamic_obstacles": len(world.dynamic),
        "bbox": None if bbox is None else [round(v, 6) for v in bbox],
        "bounds": list(world.bounds or ()),
        "free_space": {
            "resolution_m": cmap.resolution,
            "area_m2": round(cmap.distance.size * cell_area, 3),
            "free_area_fraction": round(float((cmap.distance > 0.0).mean()), 4),
            "robot_free_area_fraction": round(float((cmap.distance >= ROBOT_RADIUS_M).mean()), 4),
            "robot_radius_m": ROBOT_RADIUS_M,
            "narrowest_passage_m": min(passages, default=None),
        },
        "suites": {name: len(members) for name, members in world.suites.items()},
        "task_count": len(world.tasks),
        "tasks": tasks,
    }


def world_show(ref: str | Path | World, png: Path, suite: str = "all") -> Path:
    """Top-down drawing of the world: obstacles by height, dynamic paths, spawns, starts, goal order."""
    import matplotlib  # heavy, and only ``world show`` draws: ``world info`` never loads it

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    world = ref if isinstance(ref, World) else load_world(ref)
    assert world.bounds is not None
    xmin, ymin, xmax, ymax = world.bounds
    fig, ax = plt.subplots(figsize=(10, 10 * (ymax - ymin) / max(xmax - xmin, 1e-6) + 0.8))
    for solid in world.solids():
        top = solid.aabb()[5]
        color = "#d98c1f" if top < 0.3 else ("#8c8c8c" if top < 1.2 else "#404040")
        ax.add_patch(Polygon(solid.footprint, closed=True, facecolor=color, edgecolor="black", lw=0.4))
    tasks = world.suite(suite)
    colors = plt.get_cmap("tab10")
    for k, task in enumerate(tasks):
        c = colors(k % 10)
        pts = np.array([task.start[:2], *task.goals])
        ax.plot(pts[:, 0], pts[:, 1], "--", color=c, lw=1.0, label=f"{task.name} ({task.kind})")
        x, y, yaw = task.start
        ax.arrow(x, y, 0.5 * math.cos(yaw), 0.5 * math.sin(yaw), width=0.06, color=c, length_includes_head=True)
        for n, (gx, gy) in enumerate(task.goals, start=1):
            ax.add_patch(plt.Circle((gx, gy), task.tolerance_m, fill=False, color=c, lw=1.0))
            ax.annotate(str(n), (gx, gy), color=c, fontsize=8, ha="center", va="center", weight="bold")
        for d in task.dynamic:
            _draw_dynamic(ax, d, c)
    for d in world.dynamic:
        _draw_dynamic(ax, d, "tab:red")
    for spawn in world.spawns:
        x, y, yaw = spawn.pose
        ax.arrow(x, y, 0.6 * math.cos(yaw), 0.6 * math.sin(yaw), width=0.08, color="tab:green")
        ax.annotate(spawn.name, (x, y), fontsize=7, color="tab:green", xytext=(4, -10), textcoords="offset points")
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.grid(True, lw=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{world.name}: {len(world.solids())} obstacles, suite '{suite}' ({len(tasks)} tasks)")
    if tasks:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return png


def _draw_dynamic(ax: Any, d: Any, color: Any) -> None:
    from matplotlib.patches import Polygon  # loaded by world_show, the only caller (see there)

    pts = np.asarray(d.waypoints)
    solid = d.solid_at(d.waypoints[0])
    ax.add_patch(Polygon(solid.footprint, closed=True, facecolor="none", edgecolor=color, hatch="//", lw=0.8))
    if len(pts) > 1:
        ax.plot(pts[:, 0], pts[:, 1], ":", color=color, lw=1.2)
    ax.annotate(
        f"t>={d.t_appear:g}s", tuple(pts[0]), fontsize=6, color=color, xytext=(4, 4), textcoords="offset points"
    )
