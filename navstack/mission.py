"""``navstack run``: missions through the real service processes.

Starts the router, the sim and the stack services through the supervisor, asks the sim for one
episode per task over Zenoh (``<ns>/sim/run``), shows a progress line per task, prints a results
table and writes JSON, pictures and an MCAP recording (Foxglove schemas, sim time) when asked;
``--foxglove`` serves the same channels live.

The supervisor watches for the whole mission: a service that dies or hangs is restarted (in real
time the mission goes on; a lock-step episode cannot, its stack stalls). A death that loses a task
(or the sim itself) makes ``run`` exit 1 naming the service and its log.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import tomli_w
import zenoh

from deploy.stack import (
    AliveWatcher,
    HealthWatch,
    check_endpoint_free,
    connect_endpoint,
    free_loopback_endpoint,
    launch_variables,
    make_supervisor,
    run_log_dir,
    wait_for_queryable,
)
from deploy.supervisor import LaunchError, Supervisor
from navstack.errors import NoStackError, UsageError
from navstack.stack import monitor_session
from services.tuner.score import episode_metrics, scenario_score
from shared.params import ParamsError, StackParams, load_params
from shared.schemas import Clock, EpisodeRequest, EpisodeResult, MessageError, StackKeys, decode, encode
from shared.schemas.keys import SERVICES
from shared.worlds import Task, World, WorldError, family_worlds, load_world

STARTUP_TIMEOUT_S = 180.0  # a generous bound: on a loaded host the sim takes over a minute to load its world
QUERY_LOST_AFTER_S = 2.0  # a query that ends unanswered later than this had a sim: wait for its result


@dataclass
class TaskRun:
    world: World
    task: Task
    result: EpisodeResult
    score: float


class Progress:
    """One status line per task, refreshed from the sim's clock."""

    def __init__(self, session: zenoh.Session, keys: StackKeys, interactive: bool) -> None:
        self.sim_time = 0.0
        self.interactive = interactive
        self._subscriber = session.declare_subscriber(keys.clock, self._on_clock)

    def _on_clock(self, sample: zenoh.Sample) -> None:
        with contextlib.suppress(MessageError):
            self.sim_time = decode(sample.payload.to_bytes(), Clock).t

    def show(self, text: str, final: bool = False) -> None:
        if self.interactive:
            print(f"\r\033[K{text}", end="\n" if final else "", file=sys.stderr, flush=True)
        elif final:
            print(text, file=sys.stderr, flush=True)


def request_episode(
    session: zenoh.Session,
    keys: StackKeys,
    request: EpisodeRequest,
    timeout_s: float,
    progress: Progress | None = None,
    label: str = "",
    on_wait: Callable[[], None] | None = None,
) -> EpisodeResult:
    """Run one episode on the sim of ``keys`` and wait for its result.

    ``on_wait`` runs every 0.25 s while waiting (supervision); an exception from it ends the wait.
    The sim also publishes each result on ``keys.episode_result``: when the query ends without a
    reply after the episode had started (a link dropped and took the pending query with it, as a
    starved process's lease can), that announcement still delivers it.
    """
    published: list[EpisodeResult] = []

    def on_result(sample: zenoh.Sample) -> None:
        with contextlib.suppress(MessageError):
            result = decode(sample.payload.to_bytes(), EpisodeResult, keys.episode_result)
            ours = result.world == request.world and result.seed == request.seed
            if ours and (not request.task or result.task == request.task):
                published.append(result)

    announcements = session.declare_subscriber(keys.episode_result, on_result)
    replies = session.get(keys.episode_run, payload=encode(request), timeout=timeout_s)
    done = threading.Event()
    outcome: list[EpisodeResult | str] = []

    def collect() -> None:
        for reply in replies:
            if reply.ok is not None:
                try:
                    outcome.append(decode(reply.ok.payload.to_bytes(), EpisodeResult, keys.episode_run))
                except MessageError as error:
                    outcome.append(str(error))
            elif reply.err is not None:
                outcome.append(reply.err.payload.to_bytes().decode(errors="replace"))
        done.set()

    threading.Thread(target=collect, daemon=True).start()
    started = time.monotonic()
    try:
        while True:
            finished = done.wait(0.25)
            elapsed = time.monotonic() - started
            if (finished and (outcome or elapsed < QUERY_LOST_AFTER_S)) or published or elapsed > timeout_s:
                break
            if finished:
                time.sleep(0.25)  # the query is gone; the sim's announcement may still come
            if on_wait is not None:
                on_wait()
            if progress is not None:
                progress.show(f"{label}  sim {progress.sim_time:6.1f} s  wall {time.monotonic() - started:6.1f} s")
    finally:
        announcements.undeclare()
    if not outcome and published:
        return published[0]
    if not outcome:
        waited = time.monotonic() - started
        why = "timed out" if waited >= timeout_s - 0.5 else "no sim serves it, or it went away"
        raise RuntimeError(f"no answer from {keys.episode_run} after {waited:.1f} s ({why}; limit {timeout_s:.0f} s)")
    first = outcome[0]
    if isinstance(first, str):
        raise RuntimeError(f"sim refused the episode: {first}")
    return first


def episode_timeout_s(task: Task, realtime: bool) -> float:
    """Wall-clock limit of one episode: the budget in real time, generously more in lock-step."""
    return task.time_budget_s + 60.0 if realtime else 10.0 * task.time_budget_s + 120.0


def _tasks(args: argparse.Namespace, world: World) -> list[Task]:
    if args.goal:
        start = args.start or (0.0, 0.0, 0.0)
        return [world.adhoc_task(start, [g[:2] for g in args.goal])]
    if args.start:
        raise UsageError("--start needs at least one --goal")
    tasks = world.suite(args.suite)
    if not tasks:
        raise UsageError(f"world {world.name} has no tasks in suite {args.suite!r}; give --start and --goal")
    return tasks


def planned_runs(args: argparse.Namespace) -> list[tuple[str, World | None, Task | None]]:
    """(world reference for the sim, world, task) per episode. A family's worlds (``clutter``) are
    generated one at a time as they run: None here."""
    members = family_worlds(args.world, args.suite)
    if members is None:
        world = load_world(args.world)
        return [(args.world, world, task) for task in _tasks(args, world)]
    if args.goal or args.start:
        raise UsageError(f"--start/--goal need one world, not the family {args.world!r}")
    return [(ref, None, None) for ref in members]


def summarize(runs: list[TaskRun]) -> dict[str, Any]:
    def mean(values: list[float]) -> float | None:
        finite = [v for v in values if v is not None and math.isfinite(v)]
        return float(np.mean(finite)) if finite else None

    return {
        "tasks": len(runs),
        "success_rate": mean([float(r.result.success) for r in runs]),
        "collisions": sum(r.result.collision for r in runs),
        "path_length_m": mean([r.result.path_length_m for r in runs]),
        "time_to_goal_s": mean([r.result.time_to_goal_s for r in runs if r.result.time_to_goal_s is not None]),
        "mpc_solve_ms_mean": mean([r.result.solve_ms_mean for r in runs]),
        "score": mean([r.score for r in runs]),
        **safety_summary([r.result for r in runs]),
    }


def safety_summary(results: list[EpisodeResult]) -> dict[str, Any]:
    """Clearance, recoveries and the clutter metric over episodes (run JSON summary, eval worlds).

    ``clutter_metric``: mean over the episodes on worlds with a proven route (None without one);
    ``min_clearance_m``: the least over all episodes; ``min_clearance_m_p5_successes``: its 5th
    percentile over the successful episodes (the clutter target: >= 0.03 m in 95% of successes);
    ``recoveries`` and ``monitor_interventions``: summed.
    """
    metrics = [r.clutter_metric for r in results if r.clutter_metric is not None]
    clearances = [r.min_clearance_m for r in results if r.min_clearance_m is not None]
    ok = [r.min_clearance_m for r in results if r.success and r.min_clearance_m is not None]
    return {
        "clutter_metric": float(np.mean(metrics)) if metrics else None,
        "min_clearance_m": min(clearances, default=None),
        "min_clearance_m_p5_successes": float(np.percentile(ok, 5)) if ok else None,
        "recoveries": sum(r.recoveries for r in results),
        "monitor_interventions": sum(r.monitor_interventions for r in results),
    }


def result_figures(result: EpisodeResult) -> dict[str, Any]:
    """The per-episode figures every report shares (run JSON, eval results)."""
    solve = np.asarray(result.mpc_solve_ms)
    return {
        "success": result.success,
        "collision": result.collision,
        "timed_out": result.timed_out,
        "time_to_goal_s": result.time_to_goal_s,
        "path_length_m": result.path_length_m,
        "elapsed_s": result.elapsed_s,
        "mpc_solve_ms_mean": float(solve.mean()) if solve.size else None,
        "mpc_solve_ms_p95": float(np.percentile(solve, 95)) if solve.size else None,
        "monitor_interventions": result.monitor_interventions,
        "wall_s": result.wall_s,
        "trajectory_digest": result.trajectory_digest,
        "command_digest": result.command_digest,
        "min_clearance_m": result.min_clearance_m,
        "clutter_metric": result.clutter_metric,
        "recoveries": result.recoveries,
    }


def task_record(run: TaskRun) -> dict[str, Any]:
    return {
        "world": run.world.name,
        "task": run.task.name,
        **result_figures(run.result),
        "score": run.score,
        "stack_failure": run.result.stack_failure,
    }


def print_table(runs: list[TaskRun]) -> None:
    header = (
        f"{'world':<11} {'task':<24} {'ok':<4} {'coll':<5} {'TTG s':>7} {'PL m':>7} {'TSM ms':>7} {'score':>6} "
        f"{'clear m':>7}"
    )
    print(header)
    print("-" * len(header))
    for run in runs:
        r = task_record(run)
        ttg = f"{r['time_to_goal_s']:.1f}" if r["time_to_goal_s"] is not None else "-"
        tsm = f"{r['mpc_solve_ms_mean']:.2f}" if r["mpc_solve_ms_mean"] is not None else "-"
        clear = f"{r['min_clearance_m']:.3f}" if r["min_clearance_m"] is not None else "-"
        print(
            f"{r['world']:<11} {r['task']:<24} {'yes' if r['success'] else 'NO':<4} "
            f"{'yes' if r['collision'] else 'no':<5} {ttg:>7} {r['path_length_m']:>7.2f} {tsm:>7} {r['score']:>6.3f} "
            f"{clear:>7}"
        )
    s = summarize(runs)
    metric = f", mean clutter metric {s['clutter_metric']:.3f}" if s["clutter_metric"] is not None else ""
    print(
        f"success {s['success_rate'] * 100:.0f}% of {s['tasks']}, collisions {s['collisions']}, "
        f"mean score {s['score']:.3f}{metric}"
    )


class StackDied(RuntimeError):
    """A supervised service died in a way that loses the mission."""


def deaths_since(supervisor: Supervisor, marks: dict[str, int]) -> list[str]:
    """``name (exit code), log PATH`` for each child that exited since ``marks`` (exit counts)."""
    return [
        f"{c.spec.name} (exit {', '.join(map(str, c.exit_codes[marks.get(c.spec.name, 0) :]))}), log {c.log_path}"
        for c in supervisor.children
        if len(c.exit_codes) > marks.get(c.spec.name, 0)
    ]


def exit_marks(supervisor: Supervisor) -> dict[str, int]:
    return {c.spec.name: len(c.exit_codes) for c in supervisor.children}


def params_toml(params: StackParams) -> str:
    return tomli_w.dumps(params.model_dump())


def run(args: argparse.Namespace) -> int:
    try:
        planned = planned_runs(args)
        params = load_params(args.params)
        first = planned[0][0] if planned else args.world  # the sim preloads it
        zenoh_listen = args.zenoh_listen or free_loopback_endpoint()
        check_endpoint_free(zenoh_listen)
        variables = launch_variables(
            args.namespace, zenoh_listen, args.params, args.realtime, first, secrets=args.secrets
        )
        log_dir = run_log_dir(args.log_dir, args.namespace)
        supervisor = make_supervisor("sim", variables, log_dir)
    except (WorldError, ParamsError, LaunchError) as error:
        raise UsageError(str(error)) from None
    print(f"navstack run: router on {zenoh_listen}, logs in {log_dir}", file=sys.stderr, flush=True)
    keys = StackKeys(args.namespace)
    recorder = None
    supervisor.start()
    try:
        session = monitor_session(zenoh_listen, args.secrets)
    except NoStackError as error:
        supervisor.stop()
        raise NoStackError(f"{error} (logs in {log_dir})") from None
    runs: list[TaskRun] = []
    lost: list[str] = []
    try:
        watcher = AliveWatcher(session, keys)
        missing = watcher.wait_for(SERVICES, STARTUP_TIMEOUT_S, supervisor)
        if not missing and not wait_for_queryable(session, keys.episode_run, STARTUP_TIMEOUT_S):
            missing = {"sim (its episode queryable)"}
        if missing:
            print(
                f"navstack run: waited {STARTUP_TIMEOUT_S:.0f} s for the liveliness of {', '.join(SERVICES)}; "
                f"not alive: {', '.join(sorted(missing))}; logs in {log_dir}",
                file=sys.stderr,
            )
            return 1
        if args.record or args.foxglove is not None:
            from navstack.foxglove_bridge import open_bridge  # the Foxglove SDK, only with --record/--foxglove

            recorder = open_bridge(args, keys, params.robot.footprint(), connect_endpoint(zenoh_listen))
        snapshots = None
        if args.png:
            from navstack.pictures import Snapshots  # matplotlib, only with --png

            snapshots = Snapshots(session, keys)
        progress = Progress(session, keys, sys.stderr.isatty())
        guard = HealthWatch(session, keys, supervisor)
        sim = next(c for c in supervisor.children if c.spec.name == "sim")

        def supervise() -> None:
            for event in guard.check():
                progress.show(f"navstack run: {event}", final=True)
            if len(sim.exit_codes) > marks.get("sim", 0):
                raise StackDied(f"sim died during {label}: {', '.join(deaths_since(supervisor, marks))}")

        for index, (ref, loaded, chosen) in enumerate(planned, 1):
            try:
                world = loaded or load_world(ref)
            except WorldError as error:
                raise UsageError(str(error)) from None
            task = chosen or world.tasks[0]
            label = f"[{index}/{len(planned)}] {world.name}/{task.name}"
            request = EpisodeRequest(
                world=ref,
                task=task.name,
                seed=args.seed,
                plant=args.plant,
                params_toml=params_toml(params),
                start=task.start if args.goal else None,
                goals=list(task.goals) if args.goal else None,
            )
            if snapshots is not None:
                snapshots.clear()
            marks = exit_marks(supervisor)
            timeout_s = episode_timeout_s(task, args.realtime)
            result = request_episode(session, keys, request, timeout_s, progress, label, supervise)
            died = deaths_since(supervisor, marks)
            if died and not result.success:
                lost.append(f"{label} lost: {'; '.join(died)}")
            elif died:
                progress.show(f"{label}: restarted during the task: {'; '.join(died)}", final=True)
            score = scenario_score(episode_metrics(result)).score
            runs.append(TaskRun(world, task, result, score))
            verdict = (
                "success"
                if result.success
                else (
                    "COLLISION"
                    if result.collision
                    else result.stack_failure or ("TIMEOUT" if result.timed_out else "FAILED")
                )
            )
            progress.show(
                f"{label}  {verdict}  sim {result.elapsed_s:.1f} s  wall {result.wall_s:.1f} s  "
                f"PL {result.path_length_m:.2f} m  score {score:.3f}",
                final=True,
            )
            if snapshots is not None:
                from navstack.pictures import draw_task  # matplotlib, only with --png

                args.png.mkdir(parents=True, exist_ok=True)
                draw_task(world, task, result, snapshots, args.png / f"{world.name}_{task.name}.png")
    except RuntimeError as error:  # no answer, a refused episode, the sim's death: one line, exit 1
        lost.append(str(error))
    finally:
        if recorder is not None:
            recorder.close()
        session.close()
        supervisor.stop()
    for line in lost:
        print(f"navstack run: {line}", file=sys.stderr)
    if runs:
        print_table(runs)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(
            json.dumps({"tasks": [task_record(r) for r in runs], "summary": summarize(runs)}, indent=2)
        )
    return 1 if lost or any(r.result.stack_failure for r in runs) else 0
