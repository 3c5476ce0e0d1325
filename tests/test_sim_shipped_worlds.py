"""Every shipped task is feasible: start pose clear, goals in free space and connected.

Feasibility is checked independently of the planner: the start footprint's ground-truth clearance
comes from pybullet (Simulator.clearance), and connectivity from a breadth-first search over the
clearance map thresholded at 0.3 m (the robot as a disc, its half width plus 0.15 m margin).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from services.sim.physics import Simulator
from services.sim.tools import ClearanceMap, clearance_map
from shared.worlds import SHIPPED_WORLDS, Task, World, load_world

INFLATION_M = 0.30  # [m]
START_CLEARANCE_M = 0.25  # [m]


def _bfs_reaches(free: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    seen = np.zeros_like(free, dtype=bool)
    seen[a] = True
    queue = deque([a])
    h, w = free.shape
    while queue:
        i, j = queue.popleft()
        if (i, j) == b:
            return True
        for ni, nj in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= ni < h and 0 <= nj < w and free[ni, nj] and not seen[ni, nj]:
                seen[ni, nj] = True
                queue.append((ni, nj))
    return False


def _check_task(world: World, task: Task, cmap: ClearanceMap, sim: Simulator) -> None:
    sim.reset(task)
    assert sim.clearance() >= START_CLEARANCE_M, f"{task.name}: start footprint too close to an obstacle"
    free = cmap.distance >= INFLATION_M
    points = [tuple(task.start[:2]), *[tuple(g) for g in task.goals]]
    cells = []
    for x, y in points:
        cell = cmap.cell(x, y)
        assert cell is not None and free[cell], f"{task.name}: ({x}, {y}) is outside free space"
        cells.append(cell)
    for k, (a, b) in enumerate(zip(cells[:-1], cells[1:], strict=True)):
        assert _bfs_reaches(free, a, b), f"{task.name}: leg {k} has no route with {INFLATION_M} m clearance"


@pytest.mark.parametrize("name", SHIPPED_WORLDS)
def test_every_task_is_feasible(name: str) -> None:
    world = load_world(name)
    static_map = clearance_map(world)
    with Simulator(world, seed=0) as sim:
        for task in world.tasks:
            # obstacles that appear and then stand still must leave a route too
            cmap = clearance_map(world, task) if any(d.is_static for d in task.dynamic) else static_map
            _check_task(world, task, cmap, sim)


def test_narrow_passages_meet_the_paper_widths() -> None:
    """E2 doorways >= 0.9 m and E3 aisles >= 1.0 m clear, measured on the solids themselves."""
    e2, e3 = load_world("E2"), load_world("E3")
    walls = {b.name: b for b in e2.boxes}
    door = walls["corridor_n_2"].aabb()[0] - walls["corridor_n_1"].aabb()[3]
    assert door >= 0.9
    racks = sorted((b for b in e3.boxes if b.name.startswith("rack_e_s")), key=lambda b: b.center[0])
    gaps = [b.aabb()[0] - a.aabb()[3] for a, b in zip(racks[:-2], racks[1:-1], strict=True)]
    assert min(gaps) >= 1.0 - 1e-9 and min(gaps) < 1.05  # one aisle is exactly 1.0 m
    low = [s for s in load_world("E1").solids() if s.aabb()[5] < 0.3]
    assert len(low) >= 3
