"""sim service: the pybullet world, its LiDAR and odometry, and the episode protocol.

Episodes are requested on the queryable ``<ns>/sim/run`` (an EpisodeRequest in, the
EpisodeResult back, also published on ``<ns>/sim/result``). The request's plant profile
(:mod:`services.sim.plant`: ``nominal`` or ``perturbed``) picks the robot response, odometry
errors, LiDAR and extra traffic; an unknown name is refused with an error reply. Per episode:

1. publish ``EpisodeStart`` (with the request's params) and wait until every stack service has
   answered ``Ready``: nothing of the previous episode survives in any process;
2. per tick k (t = k * 0.05 s): publish the goal (lock-step: every tick; real time: when it
   changes), raw odometry, the cloud on every second tick (10 Hz) and the clock;
3. lock-step: wait for ``cmd_vel`` stamped k, then step the body; a stack that does not answer
   within ``--stall-timeout`` seconds of wall clock ends the episode as a stack failure.
   Real time: pace ticks to the wall clock and apply the newest command (zero once it is older
   than ``COMMAND_TIMEOUT_S``: zero within 0.25 s of the last one).

``cmd_vel`` comes from the collision monitor; the commands it slowed or stopped are counted per
episode (``EpisodeResult.monitor_interventions``).

With ``--mode live`` (``navstack up --profile sim``) there are no episodes: the robot stands at
``--start`` (default: the world's first spawn or task start) and the world runs in real time until
shutdown, on a wall-clock loop of the shell. Goals come from the bus (``navstack goal``, Foxglove,
``goal_pose``) straight to the stack, as on a robot; collisions are counted and reported in health.

With ``--bridge`` (real time only) the sim speaks as a Go2 behind zenoh-bridge-ros2dds instead:
raw CDR odometry, clouds and goals on the bridge's keys, Twist commands from ``cmd_vel``, and no
EpisodeStart, Ready or clock (``services.sim.bridge_io``).

The robot's body is the footprint of the episode's params (``[robot]``), so the stack keeps clear
exactly what collides. Besides the tuner's metrics, the result reports ``min_clearance_m`` (the
body's least distance to any solid, true geometry), ``clutter_metric`` on worlds whose task
carries a proven route (``reference_route_m``; v_max is the params' ``limits.vx_max``),
``recoveries`` (the stack's RecoveryEvents on ``<ns>/plan/recovery`` during the episode) and
``route_m``, the length of the task's ground-truth route (the proven one, or that of
:mod:`services.sim.route`; the tuner's ``[score] t_ref = "route"`` divides it by v_max).

The queues for commands, readiness, plans and recoveries are fed straight from Zenoh callbacks,
because an episode runs on the main thread from start to end.
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import time
import tomllib
from collections.abc import Callable

import numpy as np
import zenoh

from services.sim.bridge_io import BridgeIO
from services.sim.episode import EpisodeTracker, clutter_metric, scan_min_distance
from services.sim.physics import RobotState, Simulator
from services.sim.plant import PlantError, PlantProfile, plant_profile, plant_task
from services.sim.route import RouteError, reference_route
from shared.digest import series_digest
from shared.footprint import Footprint
from shared.geometry import parse_pose
from shared.params import ParamsError, StackParams, parse_params
from shared.runtime.clock import TICK_S, tick_time, ticks
from shared.runtime.service import Loop, ServiceShell, main_for
from shared.runtime.watchdog import CommandWatchdog, stamp_fresh
from shared.schemas import (
    Clock,
    EpisodeRequest,
    EpisodeResult,
    EpisodeStart,
    Goal,
    Header,
    MessageError,
    MpcPlan,
    PointCloud,
    Pose2D,
    Ready,
    RecoveryEvent,
    VelocityCommand,
    decode,
    encode,
)
from shared.schemas.keys import STACK_SERVICES
from shared.worlds import Task, World, WorldError, load_world

READY_TIMEOUT_S = 20.0
LIVE_WORLD = "E2"  # the live world when none is named


class StackFailure(Exception):
    """The stack did not answer in time or refused the episode."""


def seen_from_odometry(points: np.ndarray, truth: RobotState, odom: RobotState) -> np.ndarray:
    """World-frame LiDAR returns (M, 3) as a robot that believes its odometry places them.

    The sensor measures relative to the true pose; the stack places the returns with its pose
    estimate. With exact odometry that is the identity; with drifting odometry (the perturbed
    plant) obstacles stay consistent with the robot's belief, as on a real robot, instead of
    sitting where the robot's wrong pose would collide with them.
    """
    if truth.x == odom.x and truth.y == odom.y and truth.yaw == odom.yaw:
        return points
    dyaw = odom.yaw - truth.yaw
    c, s = math.cos(dyaw), math.sin(dyaw)
    rel = points[:, :2] - (truth.x, truth.y)
    out = points.copy()
    out[:, 0] = odom.x + c * rel[:, 0] - s * rel[:, 1]
    out[:, 1] = odom.y + s * rel[:, 0] + c * rel[:, 1]
    return out


class SimNode:
    def __init__(self, shell: ServiceShell) -> None:
        self.shell = shell
        self.stall_timeout_s: float = shell.options.extra.get("stall_timeout") or 5.0
        # The MPC's loop period, from the params file the stack was launched with, as the MPC's own.
        self.mpc_period_ticks = ticks(shell.params.mpc.dt)
        self._plan_tick = -1
        self.episode = 0
        self.interventions = 0  # of the running episode
        self._watchdog = CommandWatchdog()
        self._worlds: dict[str, World] = {}
        self._sim: Simulator | None = None
        self._sim_key: tuple[str, str, Footprint] | None = None
        self._plant_tasks: dict[tuple[str, str, str], Task] = {}
        self._routes: dict[tuple[str, str], float | None] = {}
        self._commands: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._ready: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._plans: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._recoveries: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        session = shell.session
        keys = shell.keys
        self._bridge = BridgeIO(session) if shell.options.extra.get("bridge") else None
        if self._bridge is not None:
            shell.lockstep = False  # a robot has no lock-step
        command_key = self._bridge.cmd_vel_key if self._bridge is not None else keys.cmd_vel
        self._subs = [
            session.declare_subscriber(command_key, self._feeder(self._commands)),
            session.declare_subscriber(keys.ready_all, self._feeder(self._ready)),
            session.declare_subscriber(keys.plan, self._feeder(self._plans)),
            session.declare_subscriber(keys.recovery, self._feeder(self._recoveries)),
        ]
        shell.queryable(keys.episode_run, self.on_request)
        self.live = shell.options.extra.get("mode") == "live"
        default_world = shell.options.extra.get("world")
        if self.live:
            self._start_live(default_world or LIVE_WORLD, shell.options.extra.get("start"))
        elif default_world:
            self._world(default_world)

    @staticmethod
    def _feeder(target: queue.SimpleQueue[bytes]) -> Callable[[zenoh.Sample], None]:
        return lambda sample: target.put(sample.payload.to_bytes())

    def _world(self, ref: str) -> World:
        if ref not in self._worlds:
            self._worlds[ref] = load_world(ref)
        return self._worlds[ref]

    def _simulator(self, world: World, plant: PlantProfile, footprint: Footprint) -> Simulator:
        key = (world.source or world.name, plant.name, footprint)
        if self._sim is None or self._sim_key != key:
            if self._sim is not None:
                self._sim.close()
            self._sim = Simulator(world, plant.robot, plant.lidar, footprint=footprint)
            self._sim_key = key
        return self._sim

    def _episode_params(self, request: EpisodeRequest) -> StackParams:
        """The params the stack runs the episode with: its body is the sim's body (``[robot]``)."""
        if not request.params_toml:
            return self.shell.params
        try:
            return parse_params(tomllib.loads(request.params_toml), "episode params")
        except tomllib.TOMLDecodeError as error:
            raise ParamsError(f"episode params: not TOML: {error}") from None

    def _count_recoveries(self, episode: int) -> int:
        """RecoveryEvents of ``episode`` received so far (drained)."""
        count = 0
        while True:
            try:
                event = decode(self._recoveries.get_nowait(), RecoveryEvent, self.shell.keys.recovery)
            except queue.Empty:
                return count
            except MessageError as error:
                self.shell.bad_message(error.key, error.reason)
                continue
            count += event.header.episode == episode

    def _plant_task(self, world: World, task: Task, plant: PlantProfile, adhoc: bool) -> Task:
        """The task with the plant's extra traffic; cached, since placing a pedestrian searches a route."""
        if adhoc:
            return plant_task(world, task, plant)
        key = (world.source or world.name, task.name, plant.name)
        if key not in self._plant_tasks:
            self._plant_tasks[key] = plant_task(world, task, plant)
        return self._plant_tasks[key]

    def _route_m(self, world: World, task: Task, adhoc: bool) -> float | None:
        """Length of the task's ground-truth route [m]: its proven route on a generated world
        (``reference_route_m``), else the footprint route of :mod:`services.sim.route` on the known
        world (cached per task; None when there is none, or the world has no bounds)."""
        if task.reference_route_m is not None:
            return task.reference_route_m
        key = (world.source or world.name, task.name)
        if adhoc or key not in self._routes:
            try:
                length = reference_route(world, task).length if world.bounds is not None else None
            except RouteError:
                length = None
            if adhoc:
                return length
            self._routes[key] = length
        return self._routes[key]

    # --- protocol ---------------------------------------------------------------------------------

    def on_request(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        if self.live:
            self.shell.report_error(f"{key}: episode request refused, this sim runs live")
            query.reply_err(b"this sim runs live (navstack up): run episodes with navstack run")
            return
        try:
            request = decode(query.payload.to_bytes() if query.payload else b"", EpisodeRequest, key)
            result = self.run_episode(request)
        except MessageError as error:
            self.shell.bad_message(error.key, error.reason)
            query.reply_err(str(error).encode())
            return
        except (WorldError, PlantError, ParamsError) as error:
            self.shell.report_error(str(error))
            query.reply_err(str(error).encode())
            return
        payload = encode(result)
        self.shell.publish(self.shell.keys.episode_result, result)
        query.reply(self.shell.keys.episode_run, payload)

    def _drain(self, target: queue.SimpleQueue[bytes]) -> None:
        while True:
            try:
                target.get_nowait()
            except queue.Empty:
                return

    def _await_ready(self, episode: int) -> None:
        waiting = set(STACK_SERVICES)
        deadline = time.monotonic() + READY_TIMEOUT_S
        while waiting:
            self.shell.beat()
            try:
                payload = self._ready.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise StackFailure(
                    f"no Ready from {', '.join(sorted(waiting))} within {READY_TIMEOUT_S:.0f} s"
                ) from None
            try:
                ready = decode(payload, Ready, self.shell.keys.ready_all)
            except MessageError as error:
                self.shell.bad_message(error.key, error.reason)
                continue
            if ready.episode != episode:
                continue
            if ready.error:
                raise StackFailure(f"{ready.service} refused the episode: {ready.error}")
            waiting.discard(ready.service)

    def _await_command(self, tick: int, episode: int) -> VelocityCommand:
        deadline = time.monotonic() + self.stall_timeout_s
        while not self.shell.stopping:
            self.shell.beat()
            try:
                payload = self._commands.get(timeout=min(0.2, max(0.0, deadline - time.monotonic())))
            except queue.Empty:
                if time.monotonic() >= deadline:
                    raise StackFailure(f"no cmd_vel for tick {tick} within {self.stall_timeout_s:.1f} s") from None
                continue
            try:
                command = decode(payload, VelocityCommand, self.shell.keys.cmd_vel)
            except MessageError as error:
                self.shell.bad_message(error.key, error.reason)
                continue
            if command.header.episode == episode and command.header.tick == tick:
                return command
        raise StackFailure("sim shutting down")

    def _newest_command(self, current: VelocityCommand | None) -> VelocityCommand | None:
        while True:
            try:
                payload = self._commands.get_nowait()
            except queue.Empty:
                return current
            try:
                if self._bridge is not None:
                    current = self._bridge.command(payload)
                else:
                    current = decode(payload, VelocityCommand, self.shell.keys.cmd_vel)
                    self.interventions += bool(current.intervention)
                    if not stamp_fresh(time.time() - current.header.stamp, self.shell.params.tracker.stale_after_s):
                        self.shell.count("stale_commands")  # delayed on its way, like the robot's adapter
                        current = None
                self._watchdog.feed(time.monotonic())
            except MessageError as error:
                self.shell.bad_message(error.key, error.reason)

    def _collect_plans(
        self, episode: int, solve_ms: list[float], costs: list[tuple[float, float]], last_tick: int | None = None
    ) -> int:
        """Solve time and (t, objective) of every accepted plan of ``episode`` received so far (up
        to ``last_tick`` if given); returns the newest plan tick of the episode seen so far, in this
        call or an earlier one (-1: none)."""
        while True:
            try:
                payload = self._plans.get_nowait()
            except queue.Empty:
                return self._plan_tick
            try:
                plan = decode(payload, MpcPlan, self.shell.keys.plan)
            except MessageError as error:
                self.shell.bad_message(error.key, error.reason)
                continue
            if plan.header.episode != episode or (last_tick is not None and plan.header.tick > last_tick):
                continue
            self._plan_tick = max(self._plan_tick, plan.header.tick)
            if plan.success and not plan.held:
                solve_ms.append(plan.solve_ms)
                costs.append((plan.header.stamp, plan.cost))

    def _collect_last_plans(
        self, episode: int, solve_ms: list[float], costs: list[tuple[float, float]], last_tick: int
    ) -> None:
        """The plans still on their way after the last tick. In lock-step, the plan of the last MPC
        tick left before the last command, but on another key: it may arrive after it. Waiting
        for it makes the plan count and the cost series the same run after run; one that does
        not come within the stall timeout fails the episode (it must never shorten the series)."""
        if last_tick < 0:
            return
        due = last_tick - last_tick % self.mpc_period_ticks
        deadline = time.monotonic() + self.stall_timeout_s
        while self._collect_plans(episode, solve_ms, costs, last_tick) < due:
            if time.monotonic() >= deadline:
                raise StackFailure(f"no MPC plan for tick {due} within {self.stall_timeout_s:.1f} s")
            time.sleep(0.002)

    def run_episode(self, request: EpisodeRequest) -> EpisodeResult:
        plant = plant_profile(request.plant)
        params = self._episode_params(request)
        world = self._world(request.world)
        if request.goals:
            start = request.start or (0.0, 0.0, 0.0)
            task = world.adhoc_task(start, request.goals)
        else:
            task = world.task(request.task)
        task = self._plant_task(world, task, plant, adhoc=bool(request.goals))
        route_m = self._route_m(world, task, adhoc=bool(request.goals))
        self.episode += 1
        self.interventions = 0
        episode = self.episode
        lockstep = self.shell.lockstep
        wall_start = time.monotonic()
        sim = self._simulator(world, plant, params.robot.footprint())
        sim.reset(task, seed=request.seed)
        tracker = EpisodeTracker(task)
        self._plan_tick = -1  # the newest plan tick of this episode received so far
        for target in (self._commands, self._ready, self._plans, self._recoveries):
            self._drain(target)
        keys = self.shell.keys
        if self._bridge is None:  # a robot behind the bridge gets no EpisodeStart
            self.shell.publish(
                keys.episode_start,
                EpisodeStart(
                    episode=episode,
                    world=request.world,
                    task=task.name,
                    seed=request.seed,
                    lockstep=lockstep,
                    dt=TICK_S,
                    start=task.start,
                    goals=list(task.goals),
                    params_toml=request.params_toml,
                ),
            )
        failure = ""
        solve_ms: list[float] = []
        costs: list[tuple[float, float]] = []
        try:
            if self._bridge is None:
                self._await_ready(episode)
            last_tick = self._run_ticks(
                sim, tracker, episode, lockstep, lambda: self._collect_plans(episode, solve_ms, costs)
            )
            if lockstep:
                self._collect_last_plans(episode, solve_ms, costs, last_tick)
        except StackFailure as error:
            failure = str(error)
            self.shell.report_error(f"episode {episode}: {failure}")
        self._collect_plans(episode, solve_ms, costs)
        outcome = tracker.outcome()
        success = outcome.success and not failure
        time_to_goal = outcome.time_to_goal_s if not failure else None
        route = task.reference_route_m
        self.shell.count("episodes")
        return EpisodeResult(
            episode=episode,
            world=request.world,
            task=task.name,
            seed=request.seed,
            success=success,
            collision=outcome.collision,
            timed_out=outcome.timed_out,
            stack_failure=failure,
            goals_reached=outcome.goals_reached,
            goal_count=len(task.goals),
            time_to_goal_s=time_to_goal,
            path_length_m=outcome.path_length_m,
            elapsed_s=outcome.elapsed_s,
            d0=outcome.d0,
            d_remaining=outcome.d_remaining,
            commands=[tuple(c) for c in np.asarray(outcome.commands).tolist()],
            scan_min_distances=[min(float(d), 1e6) for d in outcome.scan_min_distances],
            mpc_solve_ms=solve_ms,
            mpc_cost=costs,
            wall_s=time.monotonic() - wall_start,
            monitor_interventions=self.interventions,
            trajectory=[tuple(p) for p in np.asarray(outcome.trajectory).tolist()] if request.record_trace else [],
            trajectory_digest=series_digest(outcome.trajectory),
            command_digest=series_digest(outcome.commands),
            min_clearance_m=sim.min_clearance,
            clutter_metric=None
            if route is None
            else clutter_metric(success, time_to_goal, route, params.limits.vx_max),
            recoveries=self._count_recoveries(episode),
            route_m=route_m,
        )

    # --- live ---------------------------------------------------------------------------------------

    def _start_live(self, world_ref: str, start: tuple[float, ...] | None) -> None:
        world = self._world(world_ref)
        if start is None:
            start = world.spawns[0].pose if world.spawns else (world.tasks[0].start if world.tasks else (0.0, 0.0))
        self.shell.lockstep = False
        self._live = self._simulator(world, plant_profile("nominal"), self.shell.params.robot.footprint())
        self._live.reset(world.adhoc_task(start, [start[:2]], name="live"), seed=0)
        self._live_tick = 0
        self._live_command: VelocityCommand | None = None
        self._live_contact = False
        self._watchdog = CommandWatchdog()
        self.shell.add_loop(Loop("live", 1, TICK_S, {}, self._live_step))

    def _live_step(self, _tick: int, _inputs: dict[str, object]) -> None:
        """One real-time tick of the live world: odometry, a cloud every 0.1 s, the newest command."""
        sim, tick, keys = self._live, self._live_tick, self.shell.keys
        header = Header(stamp=time.time(), tick=-1, episode=0, frame_id="odom")
        odom = sim.odometry()
        self.shell.publish(
            keys.odom_raw,
            Pose2D(header=header, x=odom.x, y=odom.y, psi=odom.yaw, vx=odom.vx, vy=odom.vy, omega=odom.omega),
        )
        if tick % ticks(0.1) == 0:
            self.shell.publish(
                keys.cloud, PointCloud.from_points(header.model_copy(update={"frame_id": "map"}), sim.scan())
            )
        self.shell.publish(keys.clock, Clock(tick=tick, t=tick_time(tick), episode=0))
        self._live_command = self._newest_command(self._live_command)
        if not self._watchdog.fresh(time.monotonic()):
            self._live_command = None
        command = self._live_command
        contact = sim.step((command.vx, command.vy, command.omega) if command else (0.0, 0.0, 0.0), TICK_S)
        if contact and not self._live_contact:
            self.shell.count("collisions")
            self.shell.report_error(f"collision at x={sim.state.x:.2f} y={sim.state.y:.2f}")
        self._live_contact = contact
        for target in (self._ready, self._plans, self._recoveries):  # nobody reads these in live mode
            self._drain(target)
        self._live_tick += 1

    def _run_ticks(
        self, sim: Simulator, tracker: EpisodeTracker, episode: int, lockstep: bool, collect_plans: Callable[[], int]
    ) -> int:
        """Step the episode to its end; returns the last tick stepped (-1: none)."""
        keys = self.shell.keys
        cloud_every = ticks(0.1)
        goal_sent = -1
        command: VelocityCommand | None = None
        self._watchdog = CommandWatchdog()
        wall0 = time.monotonic()
        bridge = self._bridge
        if bridge is not None:
            bridge.start(wall0)
        tick = 0
        started = time.monotonic()  # this tick's work began (the previous tick's command arrived)
        step_ms = 0.0
        while not tracker.done:
            if self.shell.stopping:
                raise StackFailure("sim shutting down")
            t = tick_time(tick)
            stamp = t if lockstep else time.time()
            header = Header(stamp=stamp, tick=tick if lockstep else -1, episode=episode, frame_id="odom")
            # Lock-step: the goal on every tick, so that loops use the goal of their tick, not the
            # newest to have arrived. Real time: when it changes.
            if tracker.current_goal is not None and (lockstep or tracker.goal_index != goal_sent):
                goal_sent = tracker.goal_index
                gx, gy = tracker.current_goal
                if bridge is not None:
                    bridge.publish_goal(gx, gy, t)
                else:
                    self.shell.publish(
                        keys.goal,
                        Goal(
                            header=header.model_copy(update={"frame_id": "map"}),
                            goal_id=goal_sent,
                            x=gx,
                            y=gy,
                            tolerance_m=tracker.task.tolerance_m,
                        ),
                        started,
                    )
            odom = sim.odometry()
            odom_sent = cloud_sent = scan_ms = 0.0
            if bridge is not None:
                bridge.publish_odometry(odom, t)
            else:
                odom_sent = self.shell.publish(
                    keys.odom_raw,
                    Pose2D(header=header, x=odom.x, y=odom.y, psi=odom.yaw, vx=odom.vx, vy=odom.vy, omega=odom.omega),
                    started,
                )
            scan_min: float | None = None
            if tick % cloud_every == 0:
                scan_started = time.monotonic()
                points = sim.scan()
                scan_ms = (time.monotonic() - scan_started) * 1e3
                if bridge is not None:
                    bridge.publish_cloud(points, sim.state, t)
                else:
                    cloud_sent = self.shell.publish(
                        keys.cloud,
                        PointCloud.from_points(
                            header.model_copy(update={"frame_id": "map"}), seen_from_odometry(points, sim.state, odom)
                        ),
                        started,
                    )
                scan_min = scan_min_distance(points, sim.state, sim.footprint)  # after: the stack has the scan
            if bridge is None:
                clock = Clock(
                    tick=tick,
                    t=t,
                    episode=episode,
                    started_s=started,
                    step_ms=step_ms,
                    scan_ms=scan_ms,
                    odom_sent_s=odom_sent,
                    cloud_sent_s=cloud_sent,
                    sent_s=time.monotonic(),
                )
                self.shell.publish(keys.clock, clock)
            self.shell.beat()
            if lockstep:
                command = self._await_command(tick, episode)
                self.interventions += bool(command.intervention)
            else:
                if bridge is not None:
                    bridge.wait(odom, t, t + TICK_S)  # 50 Hz odometry meanwhile
                else:
                    time.sleep(max(0.0, wall0 + t + TICK_S - time.monotonic()))
                command = self._newest_command(command)
                if not self._watchdog.fresh(time.monotonic()):
                    command = None
            started = time.monotonic()
            cmd = (command.vx, command.vy, command.omega) if command is not None else (0.0, 0.0, 0.0)
            collided = sim.step(cmd, TICK_S)
            step_ms = (time.monotonic() - started) * 1e3
            tracker.update(t + TICK_S, sim.state, cmd, collided, scan_min)
            if tick % 40 == 0:
                collect_plans()
            tick += 1
        return tick - 1


def _start_pose(text: str) -> tuple[float, ...]:
    try:
        return parse_pose(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--world", help="world to preload (name or file)")
    parser.add_argument(
        "--mode",
        choices=("episodes", "live"),
        default="episodes",
        help="episodes: lock-step episodes on request (default); live: one real-time world, goals from the bus",
    )
    parser.add_argument("--start", type=_start_pose, help="live: robot start x,y[,yaw] (default: world spawn)")
    parser.add_argument("--bridge", action="store_true", help="speak as a Go2 behind zenoh-bridge-ros2dds (real time)")
    parser.add_argument(
        "--stall-timeout", type=float, default=5.0, help="lock-step: seconds of wall clock to wait for a tick's cmd_vel"
    )


def main() -> int:
    return main_for("sim", __doc__ or "", SimNode, add_arguments=add_arguments)


if __name__ == "__main__":
    sys.exit(main())
