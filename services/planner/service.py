"""planner service: grid + pose + graph route + goal in, ``<ns>/plan/path`` out.

Checks every grid (10 Hz) and replans with ``plan_step`` once per ``planner.period_s`` (1 Hz),
or at once when the goal changes, there is no path, or the current path runs into a cell the new
grid shows blocked. Each replan for the same goal charges A* for leaving the corridor of the
current path (``keep_route_costs``), so the route changes only for a clearly cheaper one.
Between replans it republishes the current path, so every loop downstream always has a path of
its tick. A republished path says "still valid on this grid", so a grid or
pose older than ``tracker.stale_after_s`` (a dead or frozen mapper, in real time) gives an empty
path instead: the MPC must not drive on a map nobody is updating.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from services.planner.astar import path_blocked
from services.planner.recovery import Recovery
from services.planner.rolling import Source, cell_costs, keep_route_costs, plan_step
from shared.grid import OccupancyGrid
from shared.runtime.clock import tick_time, ticks
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.schemas import EpisodeStart, Goal, Header, NavGraphMsg, OccupancyGridMsg, PathMsg, Pose2D, RecoveryEvent


def grid_from_message(message: OccupancyGridMsg, p_thresh: float) -> OccupancyGrid:
    return OccupancyGrid(
        origin_xy=(message.origin_x, message.origin_y),
        resolution=message.resolution,
        prob=message.prob,
        p_thresh=p_thresh,
    )


class PlannerNode:
    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self.path: PathMsg | None = None
        self.planned_at = -float("inf")
        self.goal_id = -1
        self.recovery = Recovery(shell.params.planner)
        shell.input("pose", shell.keys.pose, Pose2D)
        shell.input("grid", shell.keys.grid, OccupancyGridMsg)
        shell.input("graph", shell.keys.graph, NavGraphMsg)
        shell.input("goal", shell.keys.goal, Goal, latched=True)
        shell.on_episode(self.on_episode)
        grid_ticks = ticks(0.1)
        shell.add_loop(
            Loop(
                "planner",
                grid_ticks,
                0.1,
                {"pose": 1, "grid": grid_ticks, "graph": ticks(shell.params.graph.period_s), "goal": 1},
                self.step,
            )
        )

    def on_episode(self, _: EpisodeStart) -> None:
        self.path = None
        self.planned_at = -float("inf")
        self.goal_id = -1
        self.recovery = Recovery(self.shell.params.planner)

    def ahead(self, pose: Pose2D) -> np.ndarray:
        """The part (K, 2) of the current path still ahead of the robot: from its point nearest to it."""
        assert self.path is not None
        points = np.array(self.path.points)
        nearest = int(np.argmin(np.hypot(points[:, 0] - pose.x, points[:, 1] - pose.y)))
        return points[nearest:]

    def step(self, tick: int, inputs: dict[str, Any]) -> None:
        pose: Pose2D | None = inputs.get("pose")
        grid_msg: OccupancyGridMsg | None = inputs.get("grid")
        graph: NavGraphMsg | None = inputs.get("graph")
        goal: Goal | None = inputs.get("goal")
        if pose is None or grid_msg is None:
            return
        params = self.shell.params
        now = grid_msg.header.stamp
        header = Header(stamp=now, tick=tick, episode=self.shell.episode, frame_id="map")
        if goal is None or goal.cancel:
            reason = "goal cancelled" if goal is not None else "no goal"
            self.shell.publish(self.shell.keys.path, PathMsg(header=header, points=[], source="none", reason=reason))
            return
        if tick < 0:
            ages = {"grid": self.shell.age_s("grid"), "pose": self.shell.age_s("pose")}
        else:
            ages = {"grid": tick_time(tick) - now, "pose": tick_time(tick) - pose.header.stamp}
        old = [name for name, age in ages.items() if age > params.tracker.stale_after_s]
        if old:
            self.shell.count("stale_inputs")
            reason = f"stale {' and '.join(old)}"
            self.shell.publish(self.shell.keys.path, PathMsg(header=header, points=[], source="none", reason=reason))
            return
        grid = grid_from_message(grid_msg, params.grid.p_thresh)
        if goal.goal_id != self.goal_id:
            self.recovery.reset()
        count = self.recovery.count
        action = self.recovery.update(now, (pose.x, pose.y, pose.psi), grid, (goal.x, goal.y))
        if self.recovery.count > count and action is not None:
            self.shell.count("recoveries")
            reason = f"moved less than {params.planner.recovery_progress_m} m in {params.planner.recovery_after_s} s"
            self.shell.log.info("recovery %d (%s): %s", self.recovery.count, action.phase, reason)
            self.shell.publish(
                self.shell.keys.recovery, RecoveryEvent(header=header, behaviour=action.phase, reason=reason)
            )
        if action is not None:
            self.path = None  # re-plan from scratch once the recovery is over
            self.shell.publish(
                self.shell.keys.path,
                PathMsg(
                    header=header,
                    points=[tuple(p) for p in action.path.tolist()] if action.path is not None else [],
                    source="recovery" if action.path is not None else "none",
                    reason=f"recovery: {action.phase}",
                    reverse=action.reverse,
                ),
            )
            return
        stale = now - self.planned_at >= params.planner.period_s - 1e-9
        changed = goal.goal_id != self.goal_id
        current = self.ahead(pose) if self.path is not None and self.path.points else None
        blocked = current is not None and path_blocked(current, grid, params.grid.p_thresh)
        if stale or changed or blocked or self.path is None or not self.path.points:
            self.shell.count("replans_blocked" if blocked and not stale else "replans")
            source = self.path.source if self.path is not None and self.path.points else None
            previous: Source | None = "goal" if source == "goal" else "graph" if source == "graph" else None
            costs = cell_costs(grid, (pose.x, pose.y), params.grid, params.robot.footprint(), params.planner)
            if current is not None and not changed:
                costs = costs + keep_route_costs(grid, current, params.planner)
            result = plan_step(
                grid,
                (pose.x, pose.y),
                (goal.x, goal.y),
                graph.route if graph else None,
                params.planner,
                params.grid.p_thresh,
                costs,
                previous,
            )
            if result.path is None and not (changed or blocked) and self.path is not None and self.path.points:
                # Hysteresis for "none": the current path is still clear, so keep it rather than stop.
                self.shell.count("kept_path")
                self.planned_at = now
                self.shell.publish(self.shell.keys.path, self.path.model_copy(update={"header": header}))
                return
            self.planned_at = now
            self.goal_id = goal.goal_id
            self.path = PathMsg(
                header=header,
                points=[tuple(p) for p in result.path.tolist()] if result.path is not None else [],
                target=result.target_xy,
                source=result.source,
                reason=result.reason,
            )
        self.shell.publish(self.shell.keys.path, self.path.model_copy(update={"header": header}))


def main() -> int:
    return main_for("planner", __doc__ or "", PlannerNode)


if __name__ == "__main__":
    sys.exit(main())
