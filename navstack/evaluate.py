"""``navstack eval``: params sets compared on worlds, the paper's Table I (section V, phases 0-3).

Every task of the suite of each world runs for each params set with R seeds (seed, seed+1, ...),
under the nominal plant; with ``--perturbed`` the tasks of one more world (E2 by default) run
again under the perturbed plant (:mod:`services.sim.plant`), the proxy for the paper's E4 real
room. An episode is a farm job (``TuningJob`` with the set's own theta and params file, its plant
and seed), so the episodes go to the slots of farm workers (``navstack worker``) exactly as the
tuner's jobs do, through :class:`services.tuner.farm.Dispatcher`: with ``--connect`` to the
workers of an existing farm router, otherwise to ``--workers K`` local workers this command
starts behind a router of its own on a free loopback port.

Outputs in ``--out``: ``results.json`` (per world and overall metrics per params set, the
perturbed column, every episode's record, the command and configuration), ``report.md`` and
its figures (:mod:`navstack.eval_report`), and with ``--study`` the study's convergence and
sensitivity plots (:func:`services.tuner.report.write_study_report`) under ``study/``.

Metric definitions (per world, over all its episodes of one params set):

* ``success_rate``: fraction of episodes that reached every goal without collision in budget
  (an episode the farm could not run counts as a failure and is listed in the report);
* ``path_length_m``: mean executed path length; ``time_to_goal_s``: mean over the successful
  episodes (None without one); ``mpc_solve_ms_mean``: mean of the episodes' mean solve time
  of the accepted MPC plans; ``collisions``: number of episodes that ended in a collision.
* ``overall``: the mean over the single worlds of each world's value (the paper's E_avg(1,2,3);
  a family such as ``clutter`` is a column of its own, outside the mean, unless only families
  were evaluated), collisions summed.
* ``safety`` (per set and world, nominal plant): mean ``clutter_metric`` (worlds with a proven
  route), least ``min_clearance_m`` and its 5th percentile over the successes, ``recoveries``.

``--worlds clutter`` is the family of generated clutter worlds: one column, one episode per seed
of the suite (``--suite clutter``, its default ``all``, or ``clutter:K`` for the first K), each
named by its world (``clutter-N``) in the results; it draws no trajectory figures.

``statistics`` (:mod:`navstack.eval_stats`): success counts with Wilson intervals per set and
column, and the second set's paired differences against the first (per column and over the
single worlds) with bootstrap intervals from a fixed seed, and the paper's claims judged on them.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from deploy.stack import free_loopback_endpoint
from navstack.errors import UsageError
from navstack.eval_journal import JOURNAL_NAME, Journal, code_fingerprint, episode_keys
from navstack.eval_plan import (
    NOMINAL,
    PERTURBED,
    Episode,
    Outcome,
    ParamsSet,
    load_worlds,
    parse_params_sets,
    plan_episodes,
)
from navstack.eval_report import write_report
from navstack.eval_stats import statistics
from navstack.mission import result_figures, safety_summary
from services.tuner.api import study_names
from services.tuner.farm import Assignment, Dispatcher, FarmError, Job, JobKey
from services.tuner.farm_client import FarmClient, Progress
from services.tuner.score import ScoreInputError, episode_metrics, scenario_score
from services.tuner.tuner import format_duration, local_workers, open_farm_session_at
from shared.runtime.signals import stop_on_signals
from shared.schemas import EpisodeResult
from shared.schemas.messages import TuningJob

METRICS = ("success_rate", "path_length_m", "mpc_solve_ms_mean", "time_to_goal_s", "collisions")
NO_SLOT_TIMEOUT_S = 180.0  # [s] give up when no worker slot has appeared for this long


# --- running through the farm --------------------------------------------------------------------


class FarmRun(FarmClient):
    """Hands episodes to farm slots and gathers their results (see :class:`FarmClient`).

    The scheduling rules are the tuner's (:class:`services.tuner.farm.Dispatcher`): a slot whose
    liveliness token vanishes gives its episode back to the queue's front; an error reply, a
    stack failure or a timeout re-queues it until it has had ``MAX_ATTEMPTS`` attempts, then the
    episode is recorded as not run.
    """

    def __init__(
        self,
        session: zenoh.Session,
        episodes: Sequence[Episode],
        sets: Sequence[ParamsSet],
        study: str,
        journal: Journal,
        poll: Callable[[], object] = lambda: None,
        stream: Any = None,
        done: dict[int, Outcome] | None = None,
    ) -> None:
        super().__init__(session, Dispatcher(), Progress(stream), poll)
        self.episodes = {e.index: e for e in episodes}
        self.sets = {s.name: (s.params.mpc.theta(), s.toml) for s in sets}
        self.study = study
        self.journal = journal
        self.outcomes: dict[int, Outcome] = dict(done or {})  # journaled ones are not run again

    def job_for(self, assignment: Assignment) -> tuple[TuningJob, float]:
        episode = self.episodes[assignment.job.key.trial]
        theta, base_toml = self.sets[episode.params_set]
        job = TuningJob(
            job_id=assignment.attempt,
            study=self.study,
            trial=episode.index,
            world=episode.world_ref,
            task=episode.task,
            seed=episode.seed,
            theta=theta,
            base_params_toml=base_toml,
            plant=episode.plant,
            record_trace=episode.record_trace,
        )
        return job, episode.time_budget_s

    def on_result(self, job: Job, result: EpisodeResult, worker: str) -> None:
        self._done(Outcome(self.episodes[job.key.trial], result, worker=worker, attempts=job.attempts))

    def on_given_up(self, job: Job, reason: str, worker: str) -> None:
        episode = self.episodes[job.key.trial]
        self._done(Outcome(episode, None, f"{job.attempts} attempts, last: {reason}", worker, job.attempts))

    def _done(self, outcome: Outcome) -> None:
        self.outcomes[outcome.episode.index] = outcome
        self.journal.add(outcome)
        e, r = outcome.episode, outcome.result
        if r is None:
            verdict = f"NOT RUN ({outcome.error})"
        else:
            verdict = (
                "success" if r.success else ("COLLISION" if r.collision else "TIMEOUT" if r.timed_out else "FAILED")
            )
            verdict += f"  PL {r.path_length_m:.2f} m  sim {r.elapsed_s:.1f} s  wall {r.wall_s:.1f} s"
        self.progress.say(
            f"[{len(self.outcomes)}/{len(self.episodes)}] {e.params_set} {e.world}/{e.task_label} seed {e.seed}"
            f"{' perturbed' if e.plant == PERTURBED else ''}: {verdict}"
        )

    def _status(self, started: float) -> str:
        done, total = len(self.outcomes), len(self.episodes)
        elapsed = time.monotonic() - started
        eta = elapsed / done * (total - done) if done else math.inf
        return (
            f"eval {done}/{total} episodes | {self.dispatcher.slots} slots | {self.dispatcher.in_flight} running, "
            f"{self.dispatcher.queued} queued | elapsed {format_duration(elapsed)} | ETA {format_duration(eta)}"
        )

    def run(self) -> list[Outcome]:
        """Until every episode has an outcome; a :class:`UsageError` when no slot shows up."""
        for index, episode in self.episodes.items():
            if index not in self.outcomes:
                self.dispatcher.submit(Job(JobKey(index, episode.world_ref, episode.task)))
        started = last_slot = time.monotonic()
        try:
            while len(self.outcomes) < len(self.episodes):
                if self.stop.is_set():
                    raise KeyboardInterrupt
                self.pump()
                self.dispatch()
                if self.dispatcher.slots:
                    last_slot = time.monotonic()
                elif time.monotonic() - last_slot > NO_SLOT_TIMEOUT_S:
                    raise UsageError(f"no farm worker slot appeared within {NO_SLOT_TIMEOUT_S:.0f} s")
                self.progress.show(self._status(started))
            self.progress.show(self._status(started), force=True)
        finally:
            self.close()
        return [self.outcomes[i] for i in sorted(self.outcomes)]


# --- results -------------------------------------------------------------------------------------


def episode_record(outcome: Outcome) -> dict[str, Any]:
    """The JSON record of one episode (metrics None when the farm could not run it)."""
    e, r = outcome.episode, outcome.result
    record: dict[str, Any] = {
        "params_set": e.params_set,
        "world": e.world,
        "task": e.task_label,
        "seed": e.seed,
        "plant": e.plant,
        "ran": r is not None,
        "error": outcome.error,
        "worker": outcome.worker,
        "attempts": outcome.attempts,
    }
    if r is None:
        return record | {"success": False, "collision": False, "timed_out": False}
    solve = np.asarray(r.mpc_solve_ms)
    cost = np.asarray(r.mpc_cost, dtype=float).reshape(-1, 2)[:, 1]
    try:
        score: float | None = scenario_score(episode_metrics(r)).score
    except ScoreInputError:
        score = None
    return (
        record
        | result_figures(r)
        | {
            "goals_reached": r.goals_reached,
            "goal_count": r.goal_count,
            "mpc_plans": int(solve.size),
            "mpc_cost_median": float(np.median(cost)) if cost.size else None,
            "score": score,
        }
    )


def _mean(values: Sequence[float | None]) -> float | None:
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def world_metrics(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The five Table I metrics of one world's episodes (module docstring)."""
    ran = [r for r in records if r["ran"]]
    return {
        "success_rate": sum(r["success"] for r in records) / len(records) if records else None,
        "path_length_m": _mean([r["path_length_m"] for r in ran]),
        "mpc_solve_ms_mean": _mean([r["mpc_solve_ms_mean"] for r in ran]),
        "time_to_goal_s": _mean([r["time_to_goal_s"] for r in ran if r["success"]]),
        "collisions": sum(r["collision"] for r in records),
    }


def overall_metrics(per_world: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean over worlds of each world's value (the paper's E_avg), collisions summed."""
    out: dict[str, Any] = {m: _mean([w[m] for w in per_world]) for m in METRICS if m != "collisions"}
    out["collisions"] = sum(w["collisions"] for w in per_world)
    return {m: out[m] for m in METRICS}


def build_results(
    sets: Sequence[ParamsSet],
    worlds: Sequence[str],
    outcomes: Sequence[Outcome],
    perturbed_world: str | None,
    config: dict[str, Any],
) -> dict[str, Any]:
    """``results.json``: ``params_sets`` -> set -> world/overall -> metrics, plus perturbed, episodes, config."""
    records = [episode_record(o) for o in outcomes]
    families = set(config.get("families", []))
    averaged = [w for w in worlds if w not in families] or list(worlds)  # E_avg: the single worlds
    table: dict[str, dict[str, Any]] = {}
    for params_set in sets:
        mine = [r for r in records if r["params_set"] == params_set.name]
        per_world = {w: world_metrics([r for r in mine if r["world"] == w and r["plant"] == NOMINAL]) for w in worlds}
        table[params_set.name] = {**per_world, "overall": overall_metrics([per_world[w] for w in averaged])}
    results: dict[str, Any] = {"params_sets": table}
    results["safety"] = {
        params_set.name: {
            w: safety_summary(
                [
                    o.result
                    for o in outcomes
                    if o.result is not None
                    and (o.episode.params_set, o.episode.world, o.episode.plant) == (params_set.name, w, NOMINAL)
                ]
            )
            for w in worlds
        }
        for params_set in sets
    }
    if perturbed_world is not None:
        column = {}
        for params_set in sets:
            mine = [r for r in records if r["params_set"] == params_set.name and r["plant"] == PERTURBED]
            column[params_set.name] = {
                **world_metrics(mine),
                "successes": sum(r["success"] for r in mine),
                "episodes": len(mine),
            }
        results["perturbed"] = {"world": perturbed_world, "plant": PERTURBED, "params_sets": column}
    results["episodes"] = records
    results["config"] = config
    results["statistics"] = statistics(results)
    return results


# --- the command ---------------------------------------------------------------------------------


def _check_study(study: str, storage: str) -> None:
    try:
        names = study_names(storage)
    except FarmError as error:
        raise UsageError(str(error)) from None
    if study not in names:
        raise UsageError(f"no study {study!r} in {storage}")


def _run_on_farm(
    args: argparse.Namespace,
    episodes: Sequence[Episode],
    sets: Sequence[ParamsSet],
    study: str,
    journal: Journal,
    done: dict[int, Outcome],
) -> list[Outcome]:
    """The episodes not ``done`` through the farm (``--connect``'s, or local workers'), journaled."""
    endpoint = args.connect or free_loopback_endpoint()
    try:
        session = open_farm_session_at(endpoint, serve=not args.connect, config_file=args.zenoh_config)
    except FarmError as error:
        raise UsageError(str(error)) from None
    workers = None
    if not args.connect:
        workers = local_workers(args.workers, endpoint, 1, None, args.log_dir)
        workers.start()
    poll = workers.poll if workers else lambda: None
    run = FarmRun(session, episodes, sets, study, journal, poll=poll, done=done)
    restore_signals = stop_on_signals(run.stop.set, (signal.SIGTERM,))
    try:
        return run.run()
    finally:
        restore_signals()
        if workers is not None:
            workers.stop()
        session.close()


def eval_command(args: argparse.Namespace) -> int:
    """``navstack eval``: run the episodes, write results.json, report.md and the figures."""
    sets = parse_params_sets(args.params)
    worlds = load_worlds(args.worlds, args.suite)
    perturbed = load_worlds(args.perturbed, args.suite)[0] if args.perturbed else None
    if perturbed is not None and perturbed.family:
        raise UsageError(f"--perturbed takes one world, not the family {perturbed.name!r}")
    if args.study:
        _check_study(args.study, args.storage)
    seeds = [args.seed + k for k in range(args.repeats)]
    family_seeds = seeds if args.family_repeats is None else [args.seed + k for k in range(args.family_repeats)]
    singles = [c.name for c in worlds if not c.family]
    trace_world = "E3" if "E3" in singles else (singles[-1] if singles else None)  # families: no figures
    episodes = plan_episodes(sets, worlds, seeds, perturbed, trace_world, family_seeds)
    command = shlex.join(["navstack", *args.argv])
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    journal = Journal(out / JOURNAL_NAME, code_fingerprint(), episode_keys(episodes, sets))
    if args.fresh:
        journal.start_afresh()
        done = {}
    else:
        done = journal.load(episodes)
    if done:
        print(f"resuming: {len(done)} of {len(episodes)} episodes from {journal.path}", file=sys.stderr)
    started = time.monotonic()
    if len(done) == len(episodes):
        outcomes = [done[i] for i in sorted(done)]
    else:
        outcomes = _run_on_farm(args, episodes, sets, f"eval:{out.name}", journal, done)
    config = {
        "command": command,
        "worlds": [c.name for c in worlds],
        "families": [c.name for c in worlds if c.family],
        "suite": args.suite,
        "seeds": seeds,
        "family_seeds": family_seeds,
        "params_files": {s.name: str(s.path) for s in sets},
        "perturbed_world": perturbed.name if perturbed else None,
        "trajectory_world": trace_world,
        "farm": args.connect or f"{args.workers} local worker(s)",
        "study": args.study,
        "storage": args.storage if args.study else None,
        "wall_s": time.monotonic() - started,  # of this run: journaled episodes took theirs before
        "journaled": len(done),
    }
    results = build_results(sets, [c.name for c in worlds], outcomes, perturbed.name if perturbed else None, config)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    singles_by_name = {c.name: c.world for c in worlds if not c.family}
    report = write_report(out, results, outcomes, sets, singles_by_name, perturbed.world if perturbed else None, args)
    not_run = sum(o.result is None for o in outcomes)
    print(f"navstack eval: {len(outcomes)} episodes ({not_run} not run); report in {report}", file=sys.stderr)
    return 1 if not_run else 0
