"""The farm tuner (``navstack tune``): Optuna ask-and-tell over jobs dispatched to worker slots.

One trial is the paper's theta evaluated on every scenario of the suite (eq. 16). The tuner asks
Optuna for a theta (the paper's TPE, :func:`services.tuner.space.build_sampler`), splits the
trial into one job per scenario, and hands the jobs to idle worker slots over Zenoh
(:class:`services.tuner.farm.Dispatcher`, through the :class:`services.tuner.farm_client.FarmClient`
that ``navstack eval`` drives too); a trial therefore spreads over many workers, and with
the constant liar several trials run at once when there are more slots than scenarios. Each
finished job is scored at once (eq. 19) and stored in the trial's user attributes
(``job:<world>/<task>``); when all jobs of a trial are in, the weighted score is told to Optuna.

Fault tolerance:

* a worker that dies (its liveliness token vanishes) or a job whose answer does not come in
  time gives its job back to the queue; the job runs again on another slot (at most
  ``MAX_ATTEMPTS`` hand-overs, then the trial fails and another one is asked for);
* resume: a tuner killed and started again with the same command finds the trials it left
  RUNNING. Each is re-queued with the same params (``enqueue_trial``, user attribute
  ``rerun_of``, together with the job scores it already had, so only its missing scenarios run
  again) and then marked FAIL. FAIL trials do not count, so no trial is lost or counted twice.
  The study stops at ``--trials`` COMPLETE trials. The sampler of a resumed run is seeded with
  ``seed + number of trials so far``, so that it does not repeat the random start-up points.
  One tuner per study at a time: a second one would take the first one's running trials.
* storage outages (a PostgreSQL restart): every write to the study goes through an
  :class:`~services.tuner.outbox.Outbox` that retries with backoff for up to ``--storage-retry``
  seconds (default 300) while the jobs in flight keep running and their results wait in memory;
  the status line says "storage unreachable, retrying", and no trial is asked meanwhile.

Catching a lying worker (:mod:`services.tuner.verify`): the job record says which worker ran
it (``worker``: the slot the job was sent to, which only that worker's login may serve), and a
share ``--verify-fraction`` of the jobs, and every job of a trial before it is told as the best
so far, runs again on a different worker (``verified_by`` in the record when it agreed). Two
runs that disagree go to a third worker; the worker the other two contradict is *flagged*:
study attribute ``flagged_workers`` (id -> reason), no more jobs for it, and its results are
discarded: the open trials' jobs it ran run again elsewhere, and a trial already told with an
unchecked score of it is listed in ``tainted_trials``, no longer counted, and re-queued with its
params (``rerun_of``) and its other workers' scores.

Storage is any Optuna RDB URL (``sqlite:///study.db``, ``postgresql://user:pw@host/db``); the
study is an ordinary Optuna study that optuna-dashboard reads. ``user_attrs`` hold the seed, the
suite and the scenarios.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import sys
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
import sqlalchemy.exc
import tomli_w
import zenoh
from optuna.trial import TrialState

from deploy.stack import connect_endpoint
from deploy.supervisor import LaunchFile, ProcessSpec, Supervisor
from services.tuner.attrs import JOB_ATTR_PREFIX, T_REF_ATTR, WEIGHTS_ATTR
from services.tuner.farm import (
    MAX_ATTEMPTS,
    Assignment,
    Dispatcher,
    FarmError,
    Job,
    JobKey,
)
from services.tuner.farm_client import FarmClient, Progress
from services.tuner.outbox import DEFAULT_STORAGE_RETRY_S, STORAGE_ERRORS, Outbox, error_line
from services.tuner.report import ReportError, write_study_report
from services.tuner.score import ScoreInputError, aggregate, episode_metrics, scenario_score, time_reference
from services.tuner.space import (
    BASELINE_ATTR,
    STUDY_DIRECTION,
    build_sampler,
    enqueue_baseline,
    suggest_theta,
)
from services.tuner.trainset import training_pairs
from services.tuner.verify import (
    DEFAULT_SCORE_TOLERANCE,
    DEFAULT_VERIFY_FRACTION,
    chosen_for_check,
    fingerprint,
    judge,
)
from shared.params import TUNABLE_NAMES, ParamsError, StackParams, TimeReference, load_params
from shared.runtime.signals import stop_on_signals
from shared.runtime.zenoh_config import ConfigError, open_session
from shared.schemas import EpisodeResult
from shared.schemas.messages import TuningJob

RERUN_OF_ATTR = "rerun_of"  # user attribute of a trial re-queued from one left RUNNING
FAIL_REASON_ATTR = "fail_reason"
FLAGGED_ATTR = "flagged_workers"  # study attribute: {worker id: why it was caught}
TAINTED_ATTR = "tainted_trials"  # study attribute: COMPLETE trials told with a flagged worker's score
MAX_FAILED_IN_ROW = 3  # trials failing back to back: something is wrong with the farm, stop


@dataclass(frozen=True)
class Scenario:
    world: str
    task: str
    weight: float  # w_s of eq. 16, already made usable by suite_weights
    time_budget_s: float  # [s] sim time the task may take

    @property
    def name(self) -> str:
        return f"{self.world}/{self.task}"


def suite_scenarios(world: str | None, suite: str) -> list[Scenario]:
    """The scenarios of ``suite`` or train set (``world`` None: the tuning worlds E1 and E2), with
    their eq. 16 weights; the held-out worlds and seeds refused (:mod:`services.tuner.trainset`)."""
    pairs, weights = training_pairs(world, suite)
    return [
        Scenario(w.name, t.name, weight, float(t.time_budget_s)) for (w, t), weight in zip(pairs, weights, strict=True)
    ]


# --- storage and study ---------------------------------------------------------------------------


def storage_url(url: str) -> str:
    """``postgresql://`` means psycopg2 when psycopg 3 is not installed (SQLAlchemy 2.1 assumes 3)."""
    scheme, sep, rest = url.partition("://")
    if sep and scheme in {"postgresql", "postgres"} and importlib.util.find_spec("psycopg") is None:
        return f"postgresql+psycopg2://{rest}"
    return url


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """An Optuna RDB storage for ``url``; a bad URL or unreachable server is a :class:`FarmError`."""
    # a server that restarted leaves dead pooled connections: test each one before use
    kwargs: dict[str, Any] = {"connect_args": {"timeout": 30}} if url.startswith("sqlite") else {"pool_pre_ping": True}
    try:
        return optuna.storages.RDBStorage(storage_url(url), engine_kwargs=kwargs)
    except (sqlalchemy.exc.SQLAlchemyError, ImportError) as error:  # a bad URL, no server, no driver
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise FarmError(f"cannot open storage {url!r}: {first}") from None


def worker_of(record: dict[str, Any]) -> str:
    """The worker id of a job record (its ``worker`` is ``<id>/<slot>``)."""
    return str(record.get("worker", "")).split("/")[0]


def job_records(user_attrs: dict[str, Any], flagged: Collection[str] = ()) -> dict[str, dict[str, Any]]:
    """A trial's usable job records by scenario: scored, fingerprinted, and not by a flagged worker."""
    return {
        key[len(JOB_ATTR_PREFIX) :]: value
        for key, value in user_attrs.items()
        if key.startswith(JOB_ATTR_PREFIX)
        and isinstance(value, dict)
        and {"score", "fingerprint"} <= set(value)
        and worker_of(value) not in flagged
    }


def carried_attrs(user_attrs: dict[str, Any], flagged: Collection[str]) -> dict[str, Any]:
    """What a re-queued trial takes along: its usable job records and the baseline mark."""
    carried: dict[str, Any] = {JOB_ATTR_PREFIX + k: v for k, v in job_records(user_attrs, flagged).items()}
    if BASELINE_ATTR in user_attrs:
        carried[BASELINE_ATTR] = user_attrs[BASELINE_ATTR]
    return carried


def recover_running_trials(study: optuna.Study, flagged: Collection[str] = (), keep: Collection[int] = ()) -> list[int]:
    """Re-queue the trials a killed tuner left RUNNING (same params, scores so far), then FAIL them.

    ``keep``: trials this tuner is still running. A trial asked but not yet given all its params
    (an outage in the middle of asking) is re-queued with the params it was enqueued with, if
    any. Idempotent: a trial already re-queued (a WAITING trial with ``rerun_of`` naming it) is
    not queued twice when the tuner dies again between the two steps.
    """
    queued = {t.user_attrs.get(RERUN_OF_ATTR) for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,))}
    recovered = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if trial.number in keep:
            continue
        complete = set(TUNABLE_NAMES) <= set(trial.params)
        params = dict(trial.params) if complete else trial.system_attrs.get("fixed_params")
        if trial.number not in queued and params:
            carried = carried_attrs(trial.user_attrs, flagged)
            study.enqueue_trial(params, user_attrs={**carried, RERUN_OF_ATTR: trial.number})
        study.tell(trial.number, state=TrialState.FAIL, skip_if_finished=True)
        recovered.append(trial.number)
    return recovered


def counted_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """The COMPLETE trials that count towards ``--trials`` (not told with a liar's score)."""
    tainted = set(study.user_attrs.get(TAINTED_ATTR, []))
    return [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if t.number not in tainted]


def prepare_study(
    storage: optuna.storages.BaseStorage,
    name: str,
    seed: int,
    suite: str,
    world: str | None,
    scenarios: list[Scenario],
    baseline: dict[str, float],
    t_ref: TimeReference = "paper",
) -> optuna.Study:
    """Create or load the study; check it was made for this suite, seed and time reference (a
    study older than the choice used the paper's); store the scenarios and their reference times."""
    study = optuna.create_study(
        study_name=name, storage=storage, sampler=build_sampler(seed), direction=STUDY_DIRECTION, load_if_exists=True
    )
    n_trials = len(study.get_trials(deepcopy=False))
    if n_trials:
        study.sampler = build_sampler(seed + n_trials)  # a fresh seed: do not replay the start-up points
    if study.direction != optuna.study.StudyDirection.MAXIMIZE:
        raise FarmError(f"study {name!r} minimises; the farm maximises the composite score")
    wanted = {"seed": seed, "suite": suite, "world": world or "tuning", T_REF_ATTR: t_ref}
    held = {k: study.user_attrs[k] for k in wanted if k in study.user_attrs}
    if held:
        held.setdefault(T_REF_ATTR, "paper")
    if held and held != wanted:
        raise FarmError(f"study {name!r} was made with {held}, not {wanted}; use those or another --study")
    if not held:
        for key, value in wanted.items():
            study.set_user_attr(key, value)
        study.set_user_attr("scenarios", [s.name for s in scenarios])
        study.set_user_attr(WEIGHTS_ATTR, {s.name: s.weight for s in scenarios})
    if n_trials == 0:
        enqueue_baseline(study, baseline)
    return study


def _study_names(storage: optuna.storages.BaseStorage) -> set[str]:
    return {s.study_name for s in storage.get_all_studies()}


# --- local workers -------------------------------------------------------------------------------


def local_workers(
    count: int, endpoint: str, slots: int, worker_configs: Sequence[Path] | None, log_dir: Path
) -> Supervisor:
    """K ``navstack worker`` processes under a supervisor (restarted on a crash, killed with us).

    With credentials, each worker has its own config (``--worker-config`` once per worker) and
    takes its id from its login; without, the ids are ``local-<pid>-<i>``.
    """
    if worker_configs and len(worker_configs) != count:
        raise FarmError(
            f"--workers {count} with {len(worker_configs)} --worker-config: give one per worker "
            "(each worker logs in as itself; make-secrets.sh writes one config per worker)"
        )

    def identity(i: int) -> list[str]:
        if worker_configs:
            return ["--zenoh-config", str(worker_configs[i].resolve())]
        return ["--id", f"local-{os.getpid()}-{i}"]

    specs = [
        ProcessSpec(
            name=f"worker{i}",
            module="navstack.cli",
            args=[
                "worker",
                "--connect",
                endpoint,
                "--slots",
                str(slots),
                "--log-dir",
                str(log_dir.resolve()),
                *identity(i),
            ],
        )
        for i in range(count)
    ]
    return Supervisor(LaunchFile(description="local farm workers", process=specs), {}, log_dir)


# --- progress ------------------------------------------------------------------------------------


def format_duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60:02d}:{rest % 60:02d}"


def progress_line(
    done: int,
    total: int,
    best: float | None,
    workers: int,
    slots: int,
    in_flight: int,
    queued: int,
    rate_per_h: float,
    eta_s: float,
    notes: Sequence[str] = (),
) -> str:
    """The live status: trials done of N, best score, workers alive, jobs in flight, rate and ETA,
    then what is wrong (storage unreachable, flagged workers)."""
    best_text = f"{best:.4f}" if best is not None else "-"
    rate_text = f"{rate_per_h:.1f}" if math.isfinite(rate_per_h) and rate_per_h > 0 else "-"
    return " | ".join(
        [
            f"trials {done}/{total}",
            f"best {best_text}",
            f"workers {workers} ({slots} slots)",
            f"jobs {in_flight} running, {queued} queued",
            f"{rate_text} trials/h",
            f"ETA {format_duration(eta_s)}",
            *notes,
        ]
    )


# --- the tuner -----------------------------------------------------------------------------------


@dataclass
class OpenTrial:
    """A trial being run: per scenario the job records so far (the first is the one scored)."""

    trial: optuna.Trial
    theta: dict[str, float]
    carried: dict[str, Any]  # user attributes a re-queue takes along besides the job records
    runs: dict[str, list[dict[str, Any]]] = field(default_factory=dict)  # scenario -> honest records
    out: dict[str, int] = field(default_factory=dict)  # scenario -> its jobs queued or running
    verified: set[str] = field(default_factory=set)  # scenarios a second worker reproduced
    uncheckable: set[str] = field(default_factory=set)  # no other worker was there to check them

    def accepted(self, scenario: str) -> dict[str, Any]:
        """The record a scenario is scored with, naming its checker once one agreed."""
        runs = self.runs[scenario]
        if scenario in self.verified and len(runs) > 1:
            return {**runs[0], "verified_by": runs[1]["worker"]}
        return runs[0]


@dataclass(frozen=True)
class ToldTrial:
    """A COMPLETE trial: enough to re-queue it if one of its unchecked scores turns out a lie."""

    params: dict[str, Any]
    records: dict[str, dict[str, Any]]
    carried: dict[str, Any]


@dataclass(frozen=True)
class TuneConfig:
    n_trials: int
    seed: int
    scenarios: list[Scenario]
    base_params_toml: str
    max_attempts: int = MAX_ATTEMPTS
    verify_fraction: float = DEFAULT_VERIFY_FRACTION
    score_tolerance: float = DEFAULT_SCORE_TOLERANCE
    storage_retry_s: float = DEFAULT_STORAGE_RETRY_S
    t_ref: TimeReference = "paper"  # [score] t_ref of the base params: tau's reference time
    v_max: float = 1.0  # [m/s] limits.vx_max of the base params (T_ref = route / v_max)


class FarmTuner(FarmClient):
    """Runs a study to ``n_trials`` counted COMPLETE trials over the workers reachable on ``session``.

    All state lives on the thread that calls :meth:`run` (see :class:`FarmClient`); every write
    to the study goes through :attr:`outbox`.
    """

    def __init__(
        self,
        study: optuna.Study,
        session: zenoh.Session,
        config: TuneConfig,
        progress: Progress,
        poll: Callable[[], object] = lambda: None,
    ) -> None:
        super().__init__(session, Dispatcher(config.max_attempts), progress, poll)
        self.study = study
        self.config = config
        self.scenarios = {s.name: s for s in config.scenarios}
        self.open: dict[int, OpenTrial] = {}
        self.outbox = Outbox(config.storage_retry_s, progress.say)
        self.flagged: dict[str, str] = dict(study.user_attrs.get(FLAGGED_ATTR, {}))
        self.tainted: set[int] = set(study.user_attrs.get(TAINTED_ATTR, []))
        self.dispatcher.banned.update(self.flagged)
        self.told: dict[int, ToldTrial] = {}
        self.best: float | None = None
        self.best_number: int | None = None
        for trial in counted_trials(study):
            carried = {k: v for k, v in trial.user_attrs.items() if k == BASELINE_ATTR}
            records = job_records(trial.user_attrs)
            self._remember_told(trial.number, trial.params, records, carried, float(trial.value or 0.0))
        self.n_complete = len(self.told)
        self._orphans = False  # an outage interrupted an ask: recover its trial before the next
        self._failed_in_row = 0
        self._started = time.monotonic()
        self._completed_here = 0

    def job_for(self, assignment: Assignment) -> tuple[TuningJob, float]:
        key = assignment.job.key
        job = TuningJob(
            job_id=assignment.attempt,
            study=self.study.study_name,
            trial=key.trial,
            world=key.world,
            task=key.task,
            seed=self.config.seed,
            theta=self.open[key.trial].theta,
            base_params_toml=self.config.base_params_toml,
        )
        return job, self.scenarios[key.scenario].time_budget_s

    # results
    def on_result(self, job: Job, result: EpisodeResult, worker: str) -> None:
        open_trial = self.open.get(job.key.trial)
        if open_trial is None:
            return
        scenario = job.key.scenario
        open_trial.out[scenario] -= 1
        try:
            t_ref_s = time_reference(result, self.config.t_ref, self.config.v_max)
            breakdown = scenario_score(episode_metrics(result, t_ref_s))
            tau_paper = breakdown.tau if t_ref_s is None else scenario_score(episode_metrics(result)).tau
        except ScoreInputError as bad:
            self._fail_trial(open_trial, f"{scenario}: cannot score the episode: {bad}")
            return
        record = {
            "score": breakdown.score,
            "branch": breakdown.branch,
            "phi": breakdown.phi,
            "eta": breakdown.eta,
            "smoothness": breakdown.smoothness,
            "obstacle": breakdown.obstacle,
            "tau": breakdown.tau,
            "tau_paper": tau_paper,  # tau with the paper's T_ref, whatever the study scores with
            "t_ref_s": t_ref_s,  # tau's T_ref [s]; None: the paper's d0 / 0.5 m/s
            "elapsed_s": result.elapsed_s,
            "wall_s": result.wall_s,
            "attempts": job.attempts,
            "worker": worker,
            "host": self.hosts.get(worker, ""),
            "fingerprint": fingerprint(result),
        }
        open_trial.runs.setdefault(scenario, []).append(record)
        self._settle(open_trial, scenario)

    def on_given_up(self, job: Job, reason: str, worker: str) -> None:
        open_trial = self.open.get(job.key.trial)
        if open_trial is not None:
            self._fail_trial(open_trial, f"{job.key.scenario} failed {job.attempts} times, last: {reason}")

    def _settle(self, open_trial: OpenTrial, scenario: str) -> None:
        """Decide what a scenario's records mean: scored, checked again, agreed, or a liar caught."""
        runs = open_trial.runs.get(scenario, [])
        number = open_trial.trial.number
        if len(runs) == 1:
            self._store(open_trial, scenario, runs[0])
            settled = scenario in open_trial.verified | open_trial.uncheckable or open_trial.out.get(scenario)
            if not settled and chosen_for_check(self.config.seed, number, scenario, self.config.verify_fraction):
                self._check(open_trial, scenario)
        elif len(runs) >= 2:
            verdict = judge(runs[:3], self.config.score_tolerance)
            if verdict.agreed:
                open_trial.verified.add(scenario)
                open_trial.runs[scenario] = runs[:2]
                self._store(open_trial, scenario, open_trial.accepted(scenario))
            elif verdict.liar is not None:
                liar = runs[verdict.liar]
                self._flag(worker_of(liar), f"trial {number} {scenario}: {verdict.reason} (two other workers agree)")
                return
            elif verdict.conflict:
                self._fail_trial(open_trial, f"{scenario}: {verdict.conflict}")
                return
            elif not open_trial.out.get(scenario):
                self.progress.say(f"trial {number} {scenario}: workers disagree ({verdict.reason}); a third decides")
                self._check(open_trial, scenario)
        self._maybe_tell(open_trial)

    def _check(self, open_trial: OpenTrial, scenario: str) -> None:
        """Run a scenario again on a worker that has not run it yet."""
        others = frozenset(worker_of(r) for r in open_trial.runs.get(scenario, []))
        job = Job(JobKey(open_trial.trial.number, *scenario.split("/", 1)), exclude=others)
        open_trial.out[scenario] = open_trial.out.get(scenario, 0) + 1
        self.dispatcher.submit(job)

    def _store(self, open_trial: OpenTrial, scenario: str, record: dict[str, Any]) -> None:
        trial = open_trial.trial
        self.outbox.put(
            f"trial {trial.number} {scenario}",
            lambda: trial.set_user_attr(JOB_ATTR_PREFIX + scenario, record),
        )

    def _maybe_tell(self, open_trial: OpenTrial) -> None:
        """Tell the trial once every scenario is scored; a new best only with every job checked."""
        names = list(self.scenarios)
        if any(open_trial.out.get(n) for n in names) or not all(open_trial.runs.get(n) for n in names):
            return
        value = aggregate([open_trial.runs[n][0]["score"] for n in names], [self.scenarios[n].weight for n in names])
        number = open_trial.trial.number
        unchecked = [n for n in names if n not in open_trial.verified | open_trial.uncheckable]
        if unchecked and (self.best is None or value > self.best):
            self.progress.say(f"trial {number}: J = {value:.4f} would be the best; its jobs run again elsewhere first")
            for name in unchecked:
                self._check(open_trial, name)
            return
        del self.open[number]
        trial = open_trial.trial
        self.outbox.put(f"telling trial {number}", lambda: self.study.tell(trial, value, skip_if_finished=True))
        records = {n: open_trial.accepted(n) for n in names}
        self._remember_told(number, open_trial.theta, records, open_trial.carried, value)
        self.n_complete += 1
        self._completed_here += 1
        self._failed_in_row = 0
        self.progress.say(
            f"trial {number}: J = {value:.4f} (best {self.best:.4f}), {self.n_complete}/{self.config.n_trials}"
        )

    def _remember_told(
        self,
        number: int,
        params: dict[str, Any],
        records: dict[str, dict[str, Any]],
        carried: dict[str, Any],
        value: float,
    ) -> None:
        self.told[number] = ToldTrial(dict(params), records, carried)
        if self.best is None or value > self.best:
            self.best, self.best_number = value, number

    def _fail_trial(self, open_trial: OpenTrial, reason: str) -> None:
        number = open_trial.trial.number
        self.open.pop(number, None)
        for attempt in self.dispatcher.drop_trial(number):
            self.forget(attempt)
        trial = open_trial.trial
        self.outbox.put(f"trial {number} fail reason", lambda: trial.set_user_attr(FAIL_REASON_ATTR, reason))
        self.outbox.put(
            f"failing trial {number}", lambda: self.study.tell(trial, state=TrialState.FAIL, skip_if_finished=True)
        )
        self._failed_in_row += 1
        self.progress.say(f"trial {number} FAILED: {reason}")
        if self._failed_in_row >= MAX_FAILED_IN_ROW:
            raise FarmError(f"{self._failed_in_row} trials failed in a row; last: {reason}")

    # a liar
    def _flag(self, worker: str, reason: str) -> None:
        """No more jobs for ``worker``; every result of it not confirmed by another is discarded."""
        if worker in self.flagged:
            return
        self.flagged[worker] = reason
        for attempt in self.dispatcher.ban(worker):
            self.forget(attempt)
        flagged = dict(self.flagged)
        self.outbox.put(f"flagging {worker}", lambda: self.study.set_user_attr(FLAGGED_ATTR, flagged))
        self.progress.say(f"worker {worker} FLAGGED: {reason}; its results are discarded")
        for open_trial in list(self.open.values()):
            for scenario in self.scenarios:
                if open_trial.trial.number not in self.open:
                    break  # failed while settling an earlier scenario
                runs = open_trial.runs.get(scenario, [])
                kept = [r for r in runs if worker_of(r) != worker]
                if len(kept) == len(runs):
                    continue
                open_trial.runs[scenario] = kept
                open_trial.verified.discard(scenario)
                if kept:
                    self._settle(open_trial, scenario)
                    continue
                self._store(open_trial, scenario, {"discarded": reason, "worker": runs[0]["worker"]})
                if not open_trial.out.get(scenario):
                    self._check(open_trial, scenario)
        for number, told in list(self.told.items()):
            if number not in self.tainted and any(
                worker_of(r) == worker and "verified_by" not in r for r in told.records.values()
            ):
                self._taint(number, told, worker)

    def _taint(self, number: int, told: ToldTrial, worker: str) -> None:
        """A COMPLETE trial told with an unchecked score of a liar: uncount it and run its params again."""
        self.tainted.add(number)
        del self.told[number]
        self.n_complete -= 1
        tainted = sorted(self.tainted)
        self.outbox.put(f"tainting trial {number}", lambda: self.study.set_user_attr(TAINTED_ATTR, tainted))
        records = {JOB_ATTR_PREFIX + n: r for n, r in told.records.items() if worker_of(r) != worker}
        attrs = {**told.carried, **records, RERUN_OF_ATTR: number}
        self.outbox.put(f"re-queuing trial {number}", lambda: self.study.enqueue_trial(told.params, user_attrs=attrs))
        self.progress.say(f"trial {number} held a score of {worker}: no longer counted, its params run again")

    def _drop_uncheckable(self) -> None:
        """Checks that no worker present may run (a farm of one worker, the others gone) are
        dropped: the first run stands unchecked, and two runs that disagree fail their trial."""
        for job in self.dispatcher.homeless():
            open_trial = self.open.get(job.key.trial)
            scenario = job.key.scenario
            if open_trial is None or not open_trial.runs.get(scenario):
                continue  # a first run: it waits for any worker
            self.dispatcher.withdraw(job)
            open_trial.out[scenario] -= 1
            if len(open_trial.runs[scenario]) >= 2:
                self._fail_trial(open_trial, f"{scenario}: two workers disagree and no third one is there to decide")
            else:
                self.progress.say(f"trial {job.key.trial} {scenario}: no other worker to check it; it stands unchecked")
                open_trial.uncheckable.add(scenario)
                self._maybe_tell(open_trial)

    # asking
    def _ask(self) -> bool:
        """Ask Optuna for a trial and queue its jobs; False when the storage failed meanwhile."""
        if self._orphans:
            keep = set(self.open)
            if not self.outbox.attempt(
                "recovering an interrupted ask", lambda: recover_running_trials(self.study, self.flagged, keep)
            ):
                return False
            self._orphans = False
        asked: dict[str, Any] = {}

        def ask() -> None:
            trial = self.study.ask()
            asked["theta"] = suggest_theta(trial)
            asked["attrs"] = dict(trial.user_attrs)
            asked["trial"] = trial

        if not self.outbox.attempt("asking for a trial", ask):
            self._orphans = True  # the trial may exist, RUNNING, with only some params
            return False
        attrs = asked["attrs"]
        done = job_records(attrs, self.flagged)
        carried = {k: v for k, v in attrs.items() if k == BASELINE_ATTR}
        open_trial = OpenTrial(asked["trial"], asked["theta"], carried)
        self.open[open_trial.trial.number] = open_trial
        for name, scenario in self.scenarios.items():
            if name in done:
                open_trial.runs[name] = [done[name]]
                if "verified_by" in done[name]:
                    open_trial.verified.add(name)
            else:
                open_trial.out[name] = 1
                self.dispatcher.submit(Job(JobKey(open_trial.trial.number, scenario.world, scenario.task)))
        self._maybe_tell(open_trial)
        return True

    def _wants_trial(self) -> bool:
        return (
            self.outbox.reachable
            and not len(self.outbox)
            and self.dispatcher.idle_slots > 0
            and self.dispatcher.runnable_now == 0
            and self.n_complete + len(self.open) < self.config.n_trials
        )

    def _notes(self) -> list[str]:
        notes = [self.outbox.status()]
        if self.flagged:
            notes.append(f"flagged: {', '.join(sorted(self.flagged))}")
        return [n for n in notes if n]

    def _status(self, force: bool = False) -> None:
        elapsed_h = (time.monotonic() - self._started) / 3600.0
        rate = self._completed_here / elapsed_h if elapsed_h > 0 else 0.0
        remaining = max(0, self.config.n_trials - self.n_complete)
        eta = remaining / rate * 3600.0 if rate > 0 else math.inf
        self.progress.show(
            progress_line(
                self.n_complete,
                self.config.n_trials,
                self.best,
                len(self.workers),
                self.dispatcher.slots,
                self.dispatcher.in_flight,
                self.dispatcher.queued,
                rate,
                eta,
                self._notes(),
            ),
            force,
        )

    def run(self) -> bool:
        """Until the study holds ``n_trials`` counted trials, all written (True), or :attr:`stop` (False)."""
        self._started = time.monotonic()
        try:
            while (self.n_complete < self.config.n_trials or len(self.outbox)) and not self.stop.is_set():
                self.pump()
                self._drop_uncheckable()
                self.outbox.flush()
                while self._wants_trial() and self._ask():
                    pass
                self.dispatch()
                self._status()
            self._status(force=True)
            if len(self.outbox):  # stopped during an outage: one last try, then say what is lost
                self.outbox.flush(force=True)
                if len(self.outbox):
                    self.progress.say(f"{len(self.outbox)} write(s) not stored; their jobs run again on resume")
        finally:
            self.close()
        return self.n_complete >= self.config.n_trials and not len(self.outbox)

    @property
    def trials_per_hour(self) -> float:
        hours = (time.monotonic() - self._started) / 3600.0
        return self._completed_here / hours if hours > 0 else 0.0


# --- command line --------------------------------------------------------------------------------


def open_farm_session_at(endpoint: str, serve: bool, config_file: Path | None) -> zenoh.Session:
    """The tuner's (or evaluator's) farm session: the farm router listening on ``endpoint`` when
    ``serve``, else a client of the router there; ``FarmError`` with one line when it cannot open."""
    try:
        return open_session(
            "router" if serve else "client",
            connect=[] if serve else [endpoint],
            listen=[endpoint] if serve else [],
            config_file=config_file,
        )
    except ConfigError as error:
        raise FarmError(str(error)) from None
    except zenoh.ZError as error:  # port taken, router unreachable or refused
        raise FarmError(f"cannot open the farm session on {endpoint}: {str(error).split(' at ')[0]}") from None


def tune_command(args: argparse.Namespace) -> int:
    """``navstack tune``: run (or resume) a study; ``navstack tune report``: write its report."""
    if args.tune_command == "report":
        return report_command(args)
    try:
        return _run_study(args)
    except STORAGE_ERRORS as error:  # reading the study before the outbox takes over: one line
        raise FarmError(f"storage {args.storage} failed while opening the study: {error_line(error)}") from None


def _run_study(args: argparse.Namespace) -> int:
    if args.study is None:
        raise FarmError("--study NAME is required")
    if args.trials is None:
        raise FarmError("--trials N is required (or use 'navstack tune report')")
    if args.trials < 1:
        raise FarmError(f"--trials must be >= 1, got {args.trials}")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    base = _base_params(args.base_params)
    scenarios = suite_scenarios(args.world, args.suite)
    storage = open_storage(args.storage)
    study = prepare_study(
        storage, args.study, args.seed, args.suite, args.world, scenarios, base.mpc.theta(), base.score.t_ref
    )
    progress = Progress()
    n_complete = len(counted_trials(study))
    if n_complete >= args.trials:
        progress.say(f"study {args.study!r} already holds {n_complete} complete trials (>= {args.trials})")
        return 0
    recovered = recover_running_trials(study, study.user_attrs.get(FLAGGED_ATTR, {}))
    if recovered:
        progress.say(f"resuming: trial(s) {', '.join(map(str, recovered))} left running, queued again")
    endpoint = args.connect or args.listen
    session = open_farm_session_at(endpoint, serve=not args.connect, config_file=args.zenoh_config)
    workers = None
    if args.workers:
        dial = endpoint if args.connect else connect_endpoint(endpoint)
        workers = local_workers(args.workers, dial, args.slots, args.worker_config, args.log_dir)
        workers.start()
    config = TuneConfig(
        args.trials,
        args.seed,
        scenarios,
        tomli_w.dumps(base.model_dump()),
        verify_fraction=args.verify_fraction,
        score_tolerance=args.verify_tolerance,
        storage_retry_s=args.storage_retry,
        t_ref=base.score.t_ref,
        v_max=base.limits.vx_max,
    )
    tuner = FarmTuner(study, session, config, progress, poll=workers.poll if workers else lambda: None)
    stop_on_signals(tuner.stop.set)
    try:
        finished = tuner.run()
    finally:
        if workers is not None:
            workers.stop()
        session.close()
    if not finished:
        print(f"navstack tune: stopped; run the same command again to resume study {args.study!r}", file=sys.stderr)
        return 130
    print(
        f"navstack tune: study {args.study!r} holds {tuner.n_complete} complete trials; best "
        f"{tuner.best:.4f} (trial {tuner.best_number}); {tuner.trials_per_hour:.1f} trials/h this run",
        file=sys.stderr,
    )
    return 0


def _base_params(path: Path | None) -> StackParams:
    try:
        return load_params(path)
    except ParamsError as error:
        raise FarmError(str(error)) from None


def report_command(args: argparse.Namespace) -> int:
    storage = open_storage(args.storage)
    if args.study not in _study_names(storage):
        raise FarmError(f"no study {args.study!r} in {args.storage}")
    study = optuna.load_study(study_name=args.study, storage=storage)
    try:
        summary = write_study_report(study, args.out, _base_params(args.base_params))
    except ReportError as error:
        raise FarmError(str(error)) from None
    print(
        f"navstack tune report: {summary['n_complete']} complete trials, best {summary['best_score']:.4f} "
        f"(trial {summary['best_trial']}); report in {args.out}",
        file=sys.stderr,
    )
    return 0
