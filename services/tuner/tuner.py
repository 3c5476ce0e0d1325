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

Storage is any Optuna RDB URL (``sqlite:///study.db``, ``postgresql://user:pw@host/db``); the
study is an ordinary Optuna study that optuna-dashboard reads. ``user_attrs`` hold the seed, the
suite and the scenarios.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
import tomli_w
import zenoh
from optuna.trial import TrialState

from deploy.supervisor import LaunchFile, ProcessSpec, Supervisor
from navstack.stack import connect_endpoint
from services.tuner.farm import (
    MAX_ATTEMPTS,
    Assignment,
    Dispatcher,
    FarmError,
    Job,
    JobKey,
    suite_weights,
)
from services.tuner.farm_client import FarmClient, Progress
from services.tuner.report import ReportError, write_study_report
from services.tuner.score import ScoreInputError, aggregate, episode_metrics, scenario_score
from services.tuner.space import (
    BASELINE_ATTR,
    STUDY_DIRECTION,
    build_sampler,
    enqueue_baseline,
    suggest_theta,
)
from shared.params import TUNABLE_NAMES, ParamsError, StackParams, load_params
from shared.runtime.zenoh_config import ConfigError, open_session
from shared.schemas import EpisodeResult
from shared.schemas.messages import TuningJob

JOB_ATTR_PREFIX = "job:"  # user attribute of one scored scenario: "job:<world>/<task>"
RERUN_OF_ATTR = "rerun_of"  # user attribute of a trial re-queued from one left RUNNING
FAIL_REASON_ATTR = "fail_reason"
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
    """The scenarios of ``suite`` (``world`` None: the tuning worlds E1 and E2)."""
    from services.sim.clutter import is_evaluation_world
    from services.sim.world import WorldError, select_tasks

    try:
        pairs = select_tasks(world, suite)
    except WorldError as error:
        raise FarmError(str(error)) from None
    if not pairs:
        raise FarmError(f"suite '{suite}' has no tasks")
    held_out = [w.name for w, _ in pairs if is_evaluation_world(w.name)]
    if held_out:
        raise FarmError(f"{held_out[0]}: the clutter evaluation seeds are never tuned on (use clutter-train)")
    weights = suite_weights([task.weight for _, task in pairs])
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
    kwargs: dict[str, Any] = {"connect_args": {"timeout": 30}} if url.startswith("sqlite") else {}
    try:
        return optuna.storages.RDBStorage(storage_url(url), engine_kwargs=kwargs)
    except Exception as error:  # sqlalchemy's ArgumentError / OperationalError, ImportError
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise FarmError(f"cannot open storage {url!r}: {first}") from None


def recover_running_trials(study: optuna.Study) -> list[int]:
    """Re-queue the trials a killed tuner left RUNNING (same params, scores so far), then FAIL them.

    Idempotent: a trial already re-queued (a WAITING trial with ``rerun_of`` naming it) is not
    queued twice when the tuner dies again between the two steps.
    """
    queued = {t.user_attrs.get(RERUN_OF_ATTR) for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING,))}
    recovered = []
    for trial in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if trial.number not in queued and set(TUNABLE_NAMES) <= set(trial.params):
            carried = {k: v for k, v in trial.user_attrs.items() if k.startswith(JOB_ATTR_PREFIX) or k == BASELINE_ATTR}
            study.enqueue_trial(dict(trial.params), user_attrs={**carried, RERUN_OF_ATTR: trial.number})
        study.tell(trial.number, state=TrialState.FAIL, skip_if_finished=True)
        recovered.append(trial.number)
    return recovered


def prepare_study(
    storage: optuna.storages.BaseStorage,
    name: str,
    seed: int,
    suite: str,
    world: str | None,
    scenarios: list[Scenario],
    baseline: dict[str, float],
) -> optuna.Study:
    """Create or load the study; check it was made for this suite and seed; recover running trials."""
    study = optuna.create_study(
        study_name=name, storage=storage, sampler=build_sampler(seed), direction=STUDY_DIRECTION, load_if_exists=True
    )
    n_trials = len(study.get_trials(deepcopy=False))
    if n_trials:
        study.sampler = build_sampler(seed + n_trials)  # a fresh seed: do not replay the start-up points
    if study.direction != optuna.study.StudyDirection.MAXIMIZE:
        raise FarmError(f"study {name!r} minimises; the farm maximises the composite score")
    wanted = {"seed": seed, "suite": suite, "world": world or "tuning"}
    held = {k: study.user_attrs[k] for k in wanted if k in study.user_attrs}
    if held and held != wanted:
        raise FarmError(f"study {name!r} was made with {held}, not {wanted}; use those or another --study")
    if not held:
        for key, value in wanted.items():
            study.set_user_attr(key, value)
        study.set_user_attr("scenarios", [s.name for s in scenarios])
    if n_trials == 0:
        enqueue_baseline(study, baseline)
    return study


def _study_names(storage: optuna.storages.BaseStorage) -> set[str]:
    return {s.study_name for s in storage.get_all_studies()}


# --- local workers -------------------------------------------------------------------------------


def local_workers(count: int, endpoint: str, slots: int, worker_config: Path | None, log_dir: Path) -> Supervisor:
    """K ``navstack worker`` processes under a supervisor (restarted on a crash, killed with us)."""
    extra = ["--zenoh-config", str(worker_config.resolve())] if worker_config else []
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
                "--id",
                f"local-{os.getpid()}-{i}",
                "--log-dir",
                str(log_dir.resolve()),
                *extra,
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
) -> str:
    """The live status: trials done of N, best score, workers alive, jobs in flight, rate and ETA."""
    best_text = f"{best:.4f}" if best is not None else "-"
    rate_text = f"{rate_per_h:.1f}" if math.isfinite(rate_per_h) and rate_per_h > 0 else "-"
    return (
        f"trials {done}/{total} | best {best_text} | workers {workers} ({slots} slots) | "
        f"jobs {in_flight} running, {queued} queued | {rate_text} trials/h | ETA {format_duration(eta_s)}"
    )


# --- the tuner -----------------------------------------------------------------------------------


@dataclass
class OpenTrial:
    trial: optuna.Trial
    theta: dict[str, float]
    pending: set[str]  # scenario names still to run
    scores: dict[str, float] = field(default_factory=dict)  # scenario name -> J_s


@dataclass(frozen=True)
class TuneConfig:
    n_trials: int
    seed: int
    scenarios: list[Scenario]
    base_params_toml: str
    max_attempts: int = MAX_ATTEMPTS


class FarmTuner(FarmClient):
    """Runs a study to ``n_trials`` COMPLETE trials over the workers reachable on ``session``.

    All state lives on the thread that calls :meth:`run` (see :class:`FarmClient`).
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
        self.n_complete = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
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

    def on_result(self, job: Job, result: EpisodeResult, worker: str) -> None:
        try:
            breakdown = scenario_score(episode_metrics(result))
        except ScoreInputError as bad:
            self._give_up(job, f"{job.key.scenario}: cannot score the episode: {bad}")
            return
        record = {
            "score": breakdown.score,
            "branch": breakdown.branch,
            "phi": breakdown.phi,
            "eta": breakdown.eta,
            "smoothness": breakdown.smoothness,
            "obstacle": breakdown.obstacle,
            "tau": breakdown.tau,
            "elapsed_s": result.elapsed_s,
            "wall_s": result.wall_s,
            "attempts": job.attempts,
            "worker": worker,
        }
        open_trial = self.open[job.key.trial]
        open_trial.trial.set_user_attr(JOB_ATTR_PREFIX + job.key.scenario, record)
        self._scored(open_trial, job.key.scenario, breakdown.score)

    def on_given_up(self, job: Job, reason: str, worker: str) -> None:
        self._give_up(job, f"{job.key.scenario} failed {job.attempts} times, last: {reason}")

    def _give_up(self, job: Job, reason: str) -> None:
        trial_number = job.key.trial
        open_trial = self.open.pop(trial_number)
        for attempt in self.dispatcher.drop_trial(trial_number):
            self.forget(attempt)
        open_trial.trial.set_user_attr(FAIL_REASON_ATTR, reason)
        self.study.tell(open_trial.trial, state=TrialState.FAIL)
        self._failed_in_row += 1
        self.progress.say(f"trial {trial_number} FAILED: {reason}")
        if self._failed_in_row >= MAX_FAILED_IN_ROW:
            raise FarmError(f"{self._failed_in_row} trials failed in a row; last: {reason}")

    def _scored(self, open_trial: OpenTrial, scenario: str, score: float) -> None:
        open_trial.scores[scenario] = score
        open_trial.pending.discard(scenario)
        if open_trial.pending:
            return
        names = list(self.scenarios)
        value = aggregate([open_trial.scores[n] for n in names], [self.scenarios[n].weight for n in names])
        number = open_trial.trial.number
        del self.open[number]
        self.study.tell(open_trial.trial, value)
        self.n_complete += 1
        self._completed_here += 1
        self._failed_in_row = 0
        best = self.study.best_value
        self.progress.say(
            f"trial {number}: J = {value:.4f} (best {best:.4f}), {self.n_complete}/{self.config.n_trials}"
        )

    # asking
    def _ask(self) -> None:
        trial = self.study.ask()
        theta = suggest_theta(trial)
        done = {k[len(JOB_ATTR_PREFIX) :]: v for k, v in trial.user_attrs.items() if k.startswith(JOB_ATTR_PREFIX)}
        open_trial = OpenTrial(trial, theta, pending=set(self.scenarios) - set(done))
        self.open[trial.number] = open_trial
        for name, scenario in self.scenarios.items():
            if name in done:
                self._scored(open_trial, name, float(done[name]["score"]))
            else:
                self.dispatcher.submit(Job(JobKey(trial.number, scenario.world, scenario.task)))

    def _wants_trial(self) -> bool:
        return (
            self.dispatcher.idle_slots > 0
            and self.dispatcher.queued == 0
            and self.n_complete + len(self.open) < self.config.n_trials
        )

    def _status(self, force: bool = False) -> None:
        elapsed_h = (time.monotonic() - self._started) / 3600.0
        rate = self._completed_here / elapsed_h if elapsed_h > 0 else 0.0
        remaining = max(0, self.config.n_trials - self.n_complete)
        eta = remaining / rate * 3600.0 if rate > 0 else math.inf
        best = self.study.best_value if self.n_complete else None
        self.progress.show(
            progress_line(
                self.n_complete,
                self.config.n_trials,
                best,
                len(self.workers),
                self.dispatcher.slots,
                self.dispatcher.in_flight,
                self.dispatcher.queued,
                rate,
                eta,
            ),
            force,
        )

    def run(self) -> bool:
        """Until the study holds ``n_trials`` COMPLETE trials (True) or :attr:`stop` is set (False)."""
        self._started = time.monotonic()
        try:
            while self.n_complete < self.config.n_trials and not self.stop.is_set():
                self.pump()
                while self._wants_trial():
                    self._ask()
                self.dispatch()
                self._status()
            self._status(force=True)
        finally:
            self.close()
        return self.n_complete >= self.config.n_trials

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
    except Exception as error:  # ZError: port taken, router unreachable or refused
        raise FarmError(f"cannot open the farm session on {endpoint}: {str(error).split(' at ')[0]}") from None


def tune_command(args: argparse.Namespace) -> int:
    """``navstack tune``: run (or resume) a study; ``navstack tune report``: write its report."""
    if args.tune_command == "report":
        return report_command(args)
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
    study = prepare_study(storage, args.study, args.seed, args.suite, args.world, scenarios, base.mpc.theta())
    progress = Progress()
    n_complete = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    if n_complete >= args.trials:
        progress.say(f"study {args.study!r} already holds {n_complete} complete trials (>= {args.trials})")
        return 0
    recovered = recover_running_trials(study)
    if recovered:
        progress.say(f"resuming: trial(s) {', '.join(map(str, recovered))} left running, queued again")
    endpoint = args.connect or args.listen
    session = open_farm_session_at(endpoint, serve=not args.connect, config_file=args.zenoh_config)
    workers = None
    if args.workers:
        dial = endpoint if args.connect else connect_endpoint(endpoint)
        workers = local_workers(args.workers, dial, args.slots, args.worker_config, args.log_dir)
        workers.start()
    config = TuneConfig(args.trials, args.seed, scenarios, tomli_w.dumps(base.model_dump()))
    tuner = FarmTuner(study, session, config, progress, poll=workers.poll if workers else lambda: None)
    signal.signal(signal.SIGTERM, lambda *_: tuner.stop.set())
    signal.signal(signal.SIGINT, lambda *_: tuner.stop.set())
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
        f"{study.best_value:.4f} (trial {study.best_trial.number}); {tuner.trials_per_hour:.1f} trials/h "
        f"this run",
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
