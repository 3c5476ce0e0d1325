"""tracker service: MPC plan + pose in, body-frame ``<ns>/control/cmd_raw`` out at 20 Hz.

The collision monitor (``services.monitor``) checks each command and passes it on to
``<ns>/control/cmd_vel``; nothing here reaches the robot directly.

Its own process so that an MPC solve never delays a command in real time. Zero is commanded
whenever the plan, the pose or the scan behind the plan is older than ``stale_after_s``, or the
path behind the plan older than ``planner.period_s + path_margin_s`` (in lock-step measured in
sim time, in real time by arrival on this host's clock), or the MPC published a stop. After
inputs stop, one zero command is sent and then the tracker stays silent (real time) until they
return, so a robot bridge sees an explicit stop, not a flood.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

from services.mpc.tracker import ZERO_COMMAND, command_or_stop, plan_offset_m
from shared.runtime.clock import tick_time, ticks
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.schemas import Header, MpcPlan, Pose2D, VelocityCommand


class TrackerNode:
    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self.stopped = False
        shell.input("pose", shell.keys.pose, Pose2D)
        shell.input("plan", shell.keys.plan, MpcPlan)
        shell.on_close(self.stop_robot)
        params = shell.params
        shell.add_loop(
            Loop(
                "tracker",
                ticks(params.tracker.period_s),
                params.tracker.period_s,
                {"pose": 1, "plan": ticks(params.mpc.dt)},
                self.step,
            )
        )

    def _ages(self, tick: int, pose: Pose2D | None, plan: MpcPlan | None) -> tuple[float, float, float]:
        """(plan age, pose age, scan age) [s]."""
        if plan is None or pose is None:
            return math.inf, math.inf, math.inf
        if tick >= 0:
            now = tick_time(tick)
            plan_age = now - plan.header.stamp
            return plan_age, now - pose.header.stamp, plan.scan_age_s + plan_age
        plan_age = self.shell.age_s("plan")
        return plan_age, self.shell.age_s("pose"), plan.scan_age_s + plan_age

    def stop_robot(self) -> None:
        """On shutdown in real time: one zero command, so the robot does not coast on the last one."""
        if not self.shell.lockstep:
            self._publish(time.time(), -1, ZERO_COMMAND, "tracker shutting down")

    def _publish(self, stamp: float, tick: int, command: tuple[float, float, float], reason: str) -> None:
        self.shell.publish(
            self.shell.keys.cmd_raw,
            VelocityCommand(
                header=Header(stamp=stamp, tick=tick, episode=self.shell.episode, frame_id="base_link"),
                vx=command[0],
                vy=command[1],
                omega=command[2],
                reason=reason,
            ),
        )

    def step(self, tick: int, inputs: dict[str, Any]) -> None:
        pose: Pose2D | None = inputs.get("pose")
        plan: MpcPlan | None = inputs.get("plan")
        params = self.shell.params
        plan_age, pose_age, scan_age = self._ages(tick, pose, plan)
        path_stale = (
            plan is not None and plan.path_age_s + plan_age > params.planner.period_s + params.tracker.path_margin_s
        )
        usable = plan is not None and plan.success and pose is not None and not path_stale
        command = command_or_stop(
            plan.states if usable and plan else None,
            plan.controls if usable and plan else None,
            plan.dt if plan else params.mpc.dt,
            plan_age,
            (pose.x, pose.y, pose.psi) if pose else None,
            pose_age,
            scan_age,
            params.limits,
            params.tracker,
        )
        reason = ""
        if command == ZERO_COMMAND:
            if plan is None or pose is None:
                reason = "no plan or pose"
            elif not plan.success:
                reason = f"mpc: {plan.status}"
            elif path_stale:
                reason = "stale path"
            elif (
                max(plan_age, pose_age, scan_age) <= params.tracker.stale_after_s
                and plan_offset_m(plan.states, plan.controls, plan.dt, plan_age, (pose.x, pose.y, pose.psi))
                > params.tracker.max_offset_m
            ):
                reason = "plan is not for this pose"
                self.shell.count("plan_offset_stops")
            else:
                reason = "stale input"
        if tick < 0 and reason and self.stopped:
            return  # real time: one zero after inputs stop, then silence until they return
        self.stopped = bool(reason)
        stamp = tick_time(tick) if tick >= 0 else time.time()
        self.shell.count("stops" if reason else "commands")
        self._publish(stamp, tick, command, reason)


def main() -> int:
    return main_for("tracker", __doc__ or "", TrackerNode)


if __name__ == "__main__":
    sys.exit(main())
