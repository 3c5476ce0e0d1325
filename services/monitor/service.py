"""monitor service: ``<ns>/control/cmd_raw`` + raw cloud + pose in, ``<ns>/control/cmd_vel`` out.

The collision monitor is the only publisher of ``cmd_vel``: the tracker's command reaches the
robot only through it, so when this process is not running the robot gets no command at all (the
sim and the robot adapter then zero it within ``STOP_WITHIN_S``), never an unchecked one.
Each command is checked against the newest raw scan (``services.monitor.core``), not the grid or
the MPC's model, and marked with what was done to it (``VelocityCommand.intervention``), which
the sim counts per episode.

A command is first clipped to the robot's box (``limits``; marked "slow" when that changed it).
It is zeroed when its stamp is older than ``tracker.stale_after_s``, ahead of the clock
(``shared.runtime.watchdog.stamp_fresh``) or older than the command before it (a replay); when
the scan is blind (no usable returns, or far fewer than usual: logged once per stretch of
blindness, at most every ``BLIND_LOG_EVERY_S``), or blind in a sector the command moves the body
into; or when the pose or scan is older than ``tracker.stale_after_s`` (in real time: since its
stamp last advanced, so a frozen sensor goes stale). In real time it also commands zero while
any service of the chain that produced the command (``CHAIN``) has lost its liveliness token, at
once when one goes: a dead mapper or planner leaves the tracker following an old plan, which
must not move the robot.
Every scan also updates the tracker of moving returns (``shared.moving``: counted in health as
``mover_scans``, scans with any, and ``movers_seen``, moving clusters summed over scans), and the
sweep checks the body against them in space-time (``moving_interventions``: a command slowed or
stopped for a predicted contact that the scan alone did not give so soon).
In lock-step the monitor runs on every tick (it needs the command, pose and cloud of that tick), and
the work it does once per scan (blindness, tracking, height band) runs as soon as the scan and pose
are in (loop ``scan``), while the rest of the stack works on the command; in
real time it checks each command as it arrives, and a
watchdog sends one zero when commands stop for ``COMMAND_TIMEOUT_S``, then stays silent.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np

from services.monitor.core import (
    BLIND_SECTORS,
    BlindCheck,
    Decision,
    check_command,
    height_band,
    reach_m,
    sector_returns,
    sectors_ahead,
    within_reach,
)
from shared.moving import ScanTracker
from shared.runtime.clock import TICK_S, tick_time, ticks
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.runtime.tracking import track_scan
from shared.runtime.watchdog import COMMAND_TIMEOUT_S, WATCHDOG_PERIOD_S, CommandWatchdog, stamp_fresh
from shared.schemas import EpisodeStart, Header, PointCloud, Pose2D, VelocityCommand
from shared.schemas.keys import STACK_SERVICES

BLIND_LOG_EVERY_S = 10.0  # wall clock between two "blind" log lines [s]; only the log is limited
CHAIN = tuple(s for s in STACK_SERVICES if s != "monitor")  # the services a command is computed from


class MonitorNode:
    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self.blind_check = BlindCheck(shell.params.monitor.blind_fraction)
        self.judged_cloud: PointCloud | None = None
        self.banded_cloud: PointCloud | None = None
        self.band = np.zeros((0, 2))
        self.scans = ScanTracker()
        self.cloud_blind = False
        self.blind_sectors = np.ones(BLIND_SECTORS, bool)
        self.blind_logged_at = -math.inf
        self.watchdog = CommandWatchdog(COMMAND_TIMEOUT_S)
        self.alive: set[str] = set()
        if not shell.lockstep:  # in lock-step a missing service stalls the sim, which stops the robot
            shell.watch_alive(self.on_alive)
        shell.input("pose", shell.keys.pose, Pose2D)
        shell.input("cloud", shell.keys.cloud, PointCloud)
        shell.input("cmd_raw", shell.keys.cmd_raw, VelocityCommand, on_message=self.on_command)
        shell.on_episode(self.on_episode)
        shell.on_close(self.stop_robot)
        scan_ticks = ticks(0.1)
        # Before "monitor": its inputs are a subset of that loop's, so it runs first on a scan's tick.
        shell.add_loop(Loop("scan", scan_ticks, 0.1, {"pose": 1, "cloud": scan_ticks}, self.judge_scan, tick_only=True))
        shell.add_loop(Loop("monitor", 1, TICK_S, {"cmd_raw": 1, "pose": 1, "cloud": scan_ticks}, self.step))
        shell.add_loop(Loop("watchdog", 1, WATCHDOG_PERIOD_S, {}, self.watch, wall_only=True))

    def on_episode(self, _: EpisodeStart) -> None:
        self.blind_check = BlindCheck(self.shell.params.monitor.blind_fraction)
        self.judged_cloud = None
        self.banded_cloud = None
        self.scans.reset()
        self.cloud_blind = False
        self.blind_sectors = np.ones(BLIND_SECTORS, bool)

    def _judge(self, cloud: PointCloud, pose: Pose2D) -> bool:
        """The work done once per cloud, in order of use (so lock-step stays a function of the
        inputs): whether it is blind and, when not, its moving returns (``shared.moving``) and its
        returns between ground and overhead (``band``). True when blind."""
        if self._blind(cloud, pose):
            return True
        track_scan(self.shell, self.scans, cloud, pose, self.shell.params)
        if cloud is not self.banded_cloud:
            params = self.shell.params
            self.banded_cloud = cloud
            self.band = height_band(cloud.points, params.grid.ground_z_m, params.grid.max_z_m)
        return False

    # --- checking ---------------------------------------------------------------------------

    def _blind(self, cloud: PointCloud, pose: Pose2D) -> bool:
        """Judge each cloud once (in order of use), so lock-step stays a function of the inputs."""
        if cloud is not self.judged_cloud:
            self.judged_cloud = cloud
            params = self.shell.params
            counts = sector_returns(
                cloud.points,
                (pose.x, pose.y, pose.psi),
                params.robot.footprint(),
                params.grid.max_range_m,
            )
            count = int(counts.sum())
            blind = self.blind_check.blind(count)
            self.blind_sectors = np.ones(BLIND_SECTORS, bool) if blind else self.blind_check.blind_sectors(counts)
            if self.blind_sectors.any() and not blind:
                self.shell.count("blind_sector_scans")
            if blind:
                self.shell.count("blind_scans")
                if not self.cloud_blind:
                    self.shell.count("blind_episodes")
                    if time.monotonic() - self.blind_logged_at >= BLIND_LOG_EVERY_S:
                        self.blind_logged_at = time.monotonic()
                        self.shell.report_error(
                            f"blind: scan of {cloud.count} points has {count} usable returns "
                            f"(usual {self.blind_check.usual:.0f}): commanding zero"
                        )
            elif self.cloud_blind:
                self.shell.log.info("scan usable again (%d returns): commands pass the monitor", count)
            self.cloud_blind = blind
        return self.cloud_blind

    def decide(
        self, tick: int, raw: VelocityCommand, pose: Pose2D | None, cloud: PointCloud | None
    ) -> tuple[Decision, str]:
        """The decision on one command and, for a stop, why."""
        params = self.shell.params
        # Within the robot's box first: the sweep samples a faster command too coarsely to see
        # what lies between its poses (1e6 m/s leapt over every wall), and the robot clips anyway.
        command = params.limits.clip(raw.vx, raw.vy, raw.omega)
        moving = command != (0.0, 0.0, 0.0)
        stop = Decision((0.0, 0.0, 0.0), "stop" if moving else "", 0.0, 0.0)
        if pose is None or cloud is None:
            return stop, "monitor: no pose or scan"
        if tick >= 0:
            now = tick_time(tick)
            pose_age, cloud_age = now - pose.header.stamp, now - cloud.header.stamp
            command_age, order_age = now - raw.header.stamp, 0.0
        else:  # the tracker stamps on this host's clock; pose and scan come on the robot's
            pose_age, cloud_age = self.shell.age_s("pose"), self.shell.age_s("cloud")
            command_age, order_age = time.time() - raw.header.stamp, self.shell.age_s("cmd_raw")
        if self._judge(cloud, pose):
            return stop, "monitor: blind scan"
        movers = self.scans.latest.movers
        if not self.shell.lockstep and (missing := self.chain_missing()):
            self.shell.count("chain_stops")
            return stop, f"monitor: {', '.join(missing)} not alive"
        if max(pose_age, cloud_age) > params.tracker.stale_after_s:
            self.shell.count("stale_stops")
            return stop, "monitor: stale pose or scan"
        stale = params.tracker.stale_after_s
        if moving and not (stamp_fresh(command_age, stale) and order_age <= stale):
            self.shell.count("stale_commands")  # a replayed, delayed or future-stamped command
            return stop, "monitor: stale command"
        if not moving:
            return stop, raw.reason
        footprint = params.robot.footprint()
        if (self.blind_sectors & sectors_ahead(command, footprint)).any():
            self.shell.count("blind_sector_stops")  # no returns is no free space
            return stop, "monitor: blind sector ahead"
        xy = within_reach(self.band, (pose.x, pose.y, pose.psi), reach_m(command, footprint, params.monitor))
        decision = check_command(command, (pose.x, pose.y, pose.psi), xy, footprint, params.monitor, movers)
        if decision.moving:  # the space-time check slowed or stopped it
            self.shell.count("moving_interventions")
        if decision.action == "" and command != (raw.vx, raw.vy, raw.omega):
            decision = Decision(decision.command, "slow", decision.time_to_contact_s, decision.scale)  # clipped
        if decision.action == "stop":
            return decision, "monitor: moving contact ahead" if decision.moving else "monitor: contact ahead"
        return decision, raw.reason

    def forward(self, tick: int, raw: VelocityCommand, pose: Pose2D | None, cloud: PointCloud | None) -> None:
        decision, reason = self.decide(tick, raw, pose, cloud)
        if tick < 0 and decision.command != (0.0, 0.0, 0.0):
            stale = self.shell.params.tracker.stale_after_s
            if not stamp_fresh(time.time() - raw.header.stamp, stale):  # it aged while judged (a frozen monitor)
                self.shell.count("stale_commands")
                decision, reason = Decision((0.0, 0.0, 0.0), "stop", 0.0, 0.0), "monitor: stale command"
        if decision.action:
            self.shell.count("interventions")
            self.shell.count("slowed" if decision.action == "slow" else "stopped")
        else:
            self.shell.count("passed")
        vx, vy, omega = decision.command
        self.shell.publish(
            self.shell.keys.cmd_vel,
            VelocityCommand(
                header=raw.header,
                vx=vx,
                vy=vy,
                omega=omega,
                reason=reason,
                intervention=decision.action,
            ),
        )

    # --- scheduling -------------------------------------------------------------------------

    def judge_scan(self, _tick: int, inputs: dict[str, Any]) -> None:
        """Lock-step: ``_judge`` as soon as the scan and pose of its tick are in, so that it runs
        while the rest of the stack works on the tick's command, not after it. ``decide`` on the
        same tick finds it done; on the wall clock ``decide`` does it itself."""
        self._judge(inputs["cloud"], inputs["pose"])

    def step(self, tick: int, inputs: dict[str, Any]) -> None:
        """Lock-step: the command of this tick, checked on the pose and cloud of this tick."""
        if tick >= 0:
            self.forward(tick, inputs["cmd_raw"], inputs["pose"], inputs["cloud"])

    def on_command(self, raw: VelocityCommand) -> None:
        """Real time: each command is checked as it arrives, on the newest pose and cloud."""
        if self.shell.lockstep:
            return
        self.watchdog.feed(time.monotonic())
        self.forward(-1, raw, self.shell.latest("pose"), self.shell.latest("cloud"))

    def chain_missing(self) -> list[str]:
        return [service for service in CHAIN if service not in self.alive]

    def on_alive(self, service: str, alive: bool) -> None:
        """Real time: a chain service that goes away stops the robot now, not at the next command."""
        if alive:
            self.alive.add(service)
        elif service in self.alive:
            self.alive.discard(service)
            if service in CHAIN:
                self.shell.count("chain_stops")
                self._zero(f"monitor: {service} not alive")

    def watch(self, _tick: int, _inputs: dict[str, Any]) -> None:
        """Real time: one zero when the tracker falls silent, then silence until it returns."""
        if not self.shell.lockstep and self.watchdog.expired(time.monotonic()):
            self.shell.count("watchdog_stops")
            self._zero("monitor: no command from the tracker")

    def stop_robot(self) -> None:
        if not self.shell.lockstep:
            self._zero("monitor shutting down")

    def _zero(self, reason: str) -> None:
        header = Header(stamp=time.time(), episode=self.shell.episode, frame_id="base_link")
        self.shell.publish(
            self.shell.keys.cmd_vel, VelocityCommand(header=header, vx=0.0, vy=0.0, omega=0.0, reason=reason)
        )


def main() -> int:
    return main_for("monitor", __doc__ or "", MonitorNode)


if __name__ == "__main__":
    sys.exit(main())
