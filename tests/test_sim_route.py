"""The sim's ground-truth route (services.sim.route): collision-free for the true footprint all along,
checked by brute force on the true solids, and independent of the planner it judges."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from services.sim.route import RouteError, reference_route
from services.sim.tools import blocking_footprints
from shared.footprint import Footprint
from shared.worlds import Box, Task, World, load_world

REPO = Path(__file__).resolve().parents[1]
FP = Footprint()


def outline_points(world: World, step: float = 0.01) -> np.ndarray:
    """Points every ``step`` along the outline of every blocking footprint polygon."""
    out = []
    for polygon in blocking_footprints(world):
        for a, b in zip(polygon, np.roll(polygon, -1, axis=0), strict=True):
            n = max(2, math.ceil(np.linalg.norm(b - a) / step) + 1)
            out.append(a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    return np.vstack(out)


def dense(poses: np.ndarray, step: float = 0.01) -> np.ndarray:
    """The poses interpolated every ``step`` [m] and ``step`` [rad]."""
    parts = []
    for a, b in zip(poses[:-1], poses[1:], strict=True):
        n = max(1, math.ceil(max(np.linalg.norm(b[:2] - a[:2]), abs(b[2] - a[2])) / step))
        parts.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    parts.append(poses[-1:])
    return np.vstack(parts)


def brute_clearance(world: World, poses: np.ndarray) -> float:
    points = outline_points(world)
    best = math.inf
    for start in range(0, len(poses), 200):
        chunk = poses[start : start + 200]
        lo, hi = chunk[:, :2].min(axis=0) - 1.0, chunk[:, :2].max(axis=0) + 1.0
        near = points[np.all((points >= lo) & (points <= hi), axis=1)]
        if len(near):
            best = min(best, float(FP.clearances(chunk, near).min()))
    return best


@pytest.mark.parametrize(
    ("world_name", "task_name"), [("E2", "e2_zigzag"), ("E3", "e3_serpentine"), ("E2", "e2_tight_turn")]
)
def test_route_is_collision_free_for_the_footprint_all_along(world_name: str, task_name: str) -> None:
    world = load_world(world_name)
    task = world.task(task_name)
    route = reference_route(world, task)
    assert brute_clearance(world, dense(route.poses)) > 0.0
    assert np.allclose(route.points[0], task.start[:2]) and np.allclose(route.points[-1], task.goals[-1])
    for goal in task.goals:  # every goal is passed within half a cell diagonal
        assert np.linalg.norm(route.poses[:, :2] - goal, axis=1).min() <= 0.1 / math.sqrt(2) + 1e-9
    assert route.length >= task.d0 - 0.15  # only the half-cell snaps at the goals can cut the polyline


def test_route_goes_round_a_wall_and_fails_through_a_closed_one() -> None:
    """A wall across the way with one 1.0 m opening: the route takes it; closed, there is none."""
    left = Box(center=(3.0, -2.5), size=(0.2, 4.0, 1.0))  # y from -4.5 to -0.5
    right = Box(center=(3.0, 2.5), size=(0.2, 4.0, 1.0))  # y from 0.5 to 4.5
    task = Task(name="t", kind="adhoc", start=(0.0, 3.0, 0.0), goals=[(6.0, 3.0)])
    world = World(name="gap", bounds=(-1.0, -4.5, 7.0, 4.5), boxes=(left, right), tasks=(task,))
    route = reference_route(world, task)
    crossing = route.poses[np.argmin(np.abs(route.poses[:, 0] - 3.0))]
    assert abs(crossing[1]) < 0.5 - FP.half_width_m  # through the opening
    # it detours down to the gap and back: at least the straight lines start -> gap edge -> goal
    edge = np.array([3.0, 0.5])
    assert route.length >= np.linalg.norm(edge - (0.0, 3.0)) + np.linalg.norm((6.0, 3.0) - edge) - 0.2
    assert brute_clearance(world, dense(route.poses)) > 0.0
    closed = World(
        name="closed",
        bounds=world.bounds,
        boxes=(left, right, Box(center=(3.0, 0.0), size=(0.2, 1.2, 1.0))),
        tasks=(task,),
    )
    with pytest.raises(RouteError, match="no route for the footprint"):
        reference_route(closed, task)


def _imports(module: str) -> set[str]:
    tree = ast.parse((REPO / (module.replace(".", "/") + ".py")).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m.split(".")[0] in {"services", "shared", "navstack", "deploy"}}


def test_the_route_shares_no_code_with_the_planner() -> None:
    seen: set[str] = set()
    todo = ["services.sim.route"]
    while todo:
        module = todo.pop()
        if module in seen or not (REPO / (module.replace(".", "/") + ".py")).is_file():
            continue
        seen.add(module)
        todo.extend(_imports(module))
    assert "shared.worlds.cspace" in seen
    assert not [m for m in seen if m.startswith(("services.planner", "services.mapper", "services.mpc"))]
