"""mpc service: path + pose + cloud in, ``<ns>/control/plan`` out at 10 Hz.

Wraps ``MpcController`` (the NLP, built once) and ``MpcPolicy`` (hold a shifted plan for at most
``failure_hold_s`` after a failed solve, then publish a failed plan so the tracker stops). The
controller is rebuilt only when an episode's params change the problem's shape; new weights
alone are parameter values.

A path older than ``planner.period_s + tracker.path_margin_s`` (the planner or mapper has died
or frozen) is no path, and a pose or scan older than ``tracker.stale_after_s`` is none: the plan
is a stop. The plan carries the path's and the scan's age, so the tracker can judge them again as
the plan itself ages. Every stop drops the warm start and the reference progress, so planning
resumes from the measured pose and velocity: a plan solved from where the robot was before a gap
(an odom_bridge restart) would have the tracker drag it back there.

Each scan goes through the tracker of moving returns once (``shared.moving``; health
``mover_scans`` and ``movers_seen``): the moving returns leave the static cloud, and the NLP sees
them where they will be at each predicted state's time. With none, the NLP's inputs are exactly
the static ones.

In lock-step a tick's scan is tracked and its solve prepared (``MpcController.prepare``: the warm
start shifted to the pose, the half-planes and clearance around it) as soon as the tick's pose and
scan are in (loop ``prepare``), while the mapper and planner still work on its path; the ``mpc``
loop then only solves. The result is the same to the bit, off the critical path.
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import numpy as np

from services.mpc.nlp import MpcController, MpcInputError, MpcPolicy, Preparation
from services.mpc.tracker import sample_plan
from shared.moving import ScanTracker, TrackedScan
from shared.params import TUNABLE_NAMES, StackParams
from shared.runtime.clock import tick_time, ticks
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.runtime.tracking import track_scan
from shared.schemas import EpisodeStart, Header, MpcPlan, PathMsg, PointCloud, Pose2D


def _shape(params: StackParams) -> dict[str, Any]:
    """The settings that need a new NLP when they change (everything but the 11 weights)."""
    fixed = {k: v for k, v in params.mpc.model_dump().items() if k not in TUNABLE_NAMES}
    return {"mpc": fixed, "limits": params.limits.model_dump(), "robot": params.robot.model_dump()}


class MpcNode:
    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self._build(shell.params)
        shell.input("pose", shell.keys.pose, Pose2D)
        shell.input("cloud", shell.keys.cloud, PointCloud)
        shell.input("path", shell.keys.path, PathMsg)
        shell.on_episode(self.on_episode)
        period = ticks(shell.params.mpc.dt)
        # Before "mpc": its inputs are a subset of that loop's, so it runs first on each tick.
        shell.add_loop(
            Loop("prepare", period, shell.params.mpc.dt, {"pose": 1, "cloud": period}, self.prepare, tick_only=True)
        )
        shell.add_loop(
            Loop("mpc", period, shell.params.mpc.dt, {"pose": 1, "cloud": period, "path": period}, self.step)
        )

    def _build(self, params: StackParams) -> None:
        self.params = params
        self.controller = MpcController(params.mpc, params.limits, params.robot.footprint())
        self.policy = MpcPolicy(params.mpc.failure_hold_s, params.mpc.dt)
        self.scans = ScanTracker()
        self.built_shape = _shape(params)
        self.last_plan: MpcPlan | None = None
        self.prepared: tuple[int, Preparation] | None = None  # (tick, its preparation), lock-step

    def on_episode(self, _: EpisodeStart) -> None:
        params = self.shell.params
        if _shape(params) != self.built_shape:
            self._build(params)
        else:
            self.controller.set_weights(params.mpc.theta())
            self.controller.start_episode()  # an episode is the same whatever ran before it
            self.policy.reset()
            self.scans.reset()
            self.params = params
            self.last_plan = None
            self.prepared = None

    def _u_prev(self, pose: Pose2D, now: float) -> np.ndarray:
        """The command applied since the last tick: the last plan at this time, else the measured velocity."""
        if self.last_plan is not None and self.last_plan.success:
            _, control = sample_plan(
                np.array(self.last_plan.states),
                np.array(self.last_plan.controls),
                self.last_plan.dt,
                now - self.last_plan.header.stamp,
            )
            return control
        return np.array([pose.vx, pose.vy, pose.omega])

    def prepare(self, tick: int, inputs: dict[str, Any]) -> None:
        """Lock-step: the tick's scan tracked and its solve prepared (``MpcController.prepare``) as
        soon as the pose and scan are in, while the mapper and planner still work on the path.
        ``step`` then finds both done; a preparation that fails is left to ``step``, which makes it
        again and reports the error."""
        pose: Pose2D = inputs["pose"]
        scan = track_scan(self.shell, self.scans, inputs["cloud"], pose, self.params)
        try:
            self.prepared = (tick, self.controller.prepare((pose.x, pose.y, pose.psi), scan.static, scan.movers))
        except MpcInputError:
            self.prepared = None

    def _preparation(self, tick: int, x0: np.ndarray, scan: TrackedScan) -> Preparation:
        if self.prepared is not None and self.prepared[0] == tick:  # lock-step: "prepare" ran
            return self.prepared[1]
        return self.controller.prepare(x0, scan.static, scan.movers)

    def step(self, tick: int, inputs: dict[str, Any]) -> None:
        pose: Pose2D | None = inputs.get("pose")
        path: PathMsg | None = inputs.get("path")
        cloud: PointCloud | None = inputs.get("cloud")
        if pose is None:
            return
        now = tick_time(tick) if tick >= 0 else time.time()
        scan_age = self._age(tick, now, "cloud", cloud)
        path_age = self._age(tick, now, "path", path)
        header = Header(stamp=now, tick=tick, episode=self.shell.episode, frame_id="map")
        x0 = np.array([pose.x, pose.y, pose.psi])
        reason = ""
        if self._age(tick, now, "pose", pose) > self.params.tracker.stale_after_s:
            reason = "stale pose"
        elif path is None or not path.points:
            reason = "no path"
        elif path_age > self.params.planner.period_s + self.params.tracker.path_margin_s:
            reason = f"stale path ({path_age:.1f} s old)"
            self.shell.count("stale_paths")
        elif cloud is None or scan_age > self.params.tracker.stale_after_s:
            reason = "no fresh scan"
        if cloud is not None:  # every scan once, in order
            track_scan(self.shell, self.scans, cloud, pose, self.params)
        if reason or path is None or cloud is None:
            self.policy.reset()
            self.controller.reset()
            self._publish_stop(header, reason, scan_age, path_age)
            return
        scan = self.scans.latest  # the static returns, and the moving ones apart (shared.moving)
        solution = self.controller.solve_prepared(
            self._preparation(tick, x0, scan), np.array(path.points), self._u_prev(pose, now), path.reverse
        )
        self.shell.count("solves" if solution.success else "solve_failures")
        plan = self.policy.update(solution, now)
        if plan is None:
            self._publish_stop(header, f"solver failed: {solution.status}", scan_age, path_age, solution.solve_ms)
            return
        message = MpcPlan(
            header=header,
            dt=plan.dt,
            states=[tuple(s) for s in plan.states.tolist()],
            controls=[tuple(u) for u in plan.controls.tolist()],
            reference=[tuple(r) for r in solution.reference.tolist()],
            solve_ms=solution.solve_ms,
            iterations=solution.iterations,
            status=solution.status,
            cost=solution.cost if math.isfinite(solution.cost) else 0.0,
            success=True,
            held=not solution.success,
            scan_age_s=min(scan_age, 1e6),
            path_age_s=min(path_age, 1e6),
        )
        self.last_plan = message
        self.shell.publish(self.shell.keys.plan, message)

    def _age(self, tick: int, now: float, name: str, message: Pose2D | PathMsg | PointCloud | None) -> float:
        """Age of an input [s]: by its stamp in lock-step, by its arrival in real time."""
        if message is None:
            return math.inf
        return now - message.header.stamp if tick >= 0 else self.shell.age_s(name)

    def _publish_stop(
        self, header: Header, reason: str, scan_age: float, path_age: float, solve_ms: float = 0.0
    ) -> None:
        """A plan with success False: the tracker commands zero on it, and downstream sees why."""
        self.last_plan = None
        self.shell.publish(
            self.shell.keys.plan,
            MpcPlan(
                header=header,
                dt=self.params.mpc.dt,
                states=[],
                controls=[],
                solve_ms=solve_ms,
                iterations=0,
                status=reason,
                cost=0.0,
                success=False,
                scan_age_s=min(scan_age, 1e6),
                path_age_s=min(path_age, 1e6),
            ),
        )


def main() -> int:
    return main_for("mpc", __doc__ or "", MpcNode)


if __name__ == "__main__":
    sys.exit(main())
