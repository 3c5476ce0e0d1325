"""The tuner's re-run checks, driven in-process with episode results this test computes.

``tests/test_farm_run.py`` catches a liar with real worker processes; here the same
:class:`FarmTuner` (real Optuna study, real Zenoh session without peers) gets its results
straight from :func:`_episode`, an honest pure function of (theta, scenario), or from the liar's
:func:`services.tuner.worker.lie` of it, so that the rarer paths run deterministically: trials
told with a liar's unchecked score before it was caught, a resumed tuner, a farm of one worker.
"""

from __future__ import annotations

import io
from collections.abc import Iterator, Sequence

import optuna
import pytest
from optuna.trial import TrialState

from services.tuner.farm import JobKey
from services.tuner.farm_client import Progress
from services.tuner.tuner import (
    FLAGGED_ATTR,
    JOB_ATTR_PREFIX,
    RERUN_OF_ATTR,
    TAINTED_ATTR,
    FarmTuner,
    Scenario,
    TuneConfig,
    counted_trials,
    prepare_study,
)
from services.tuner.worker import lie
from shared.digest import series_digest
from shared.params import StackParams
from shared.runtime.zenoh_config import open_session
from shared.schemas.messages import EpisodeResult

optuna.logging.set_verbosity(optuna.logging.WARNING)
SCENARIOS = [Scenario("E1", "a", 1.0, 20.0), Scenario("E2", "b", 1.0, 20.0)]


def _episode(theta: dict[str, float], key: JobKey) -> EpisodeResult:
    """What an honest worker reports: a reached goal whose path depends on theta and the task."""
    spread = (sum(theta.values()) * (3.0 if key.task == "a" else 7.0)) % 1.0
    path = 3.5 * (1.0 + spread)
    commands = [(0.4, 0.0, 0.1 * spread), (0.4, 0.0, 0.0), (0.3, 0.0, 0.0)]
    return EpisodeResult(
        episode=0,
        world=key.world,
        task=key.task,
        seed=0,
        success=True,
        collision=False,
        timed_out=False,
        goals_reached=1,
        goal_count=1,
        time_to_goal_s=path / 0.4,
        path_length_m=path,
        elapsed_s=path / 0.4,
        d0=3.5,
        d_remaining=0.1,
        commands=commands,
        scan_min_distances=[1.5, 0.8 + spread],
        mpc_solve_ms=[5.0],
        wall_s=1.0,
        trajectory_digest=series_digest([(0.0, 0.0, 0.0, 0.0), (1.0, path, 0.0, 0.0)]),
        command_digest=series_digest(commands),
    )


class Farm:
    """A tuner and slots (one per worker id) that run every assigned job at once."""

    def __init__(self, study: optuna.Study, workers: Sequence[str], liar: str, trials: int, fraction: float) -> None:
        self.session = open_session("peer")
        self.log = io.StringIO()
        config = TuneConfig(trials, 0, SCENARIOS, "", verify_fraction=fraction)
        self.tuner = FarmTuner(study, self.session, config, Progress(self.log))
        self.liar = liar
        for worker in workers:
            self.join(worker)

    def join(self, worker: str) -> None:
        """A worker's slot appears (all on one host: their results must agree exactly)."""
        self.tuner.dispatcher.add_slot((worker, 0))
        self.tuner.hosts[f"{worker}/0"] = "testhost"

    def run(self, until: int | None = None, max_steps: int = 200) -> None:
        """The tuner's loop with the farm answering in it, until ``until`` trials count (default: all)."""
        tuner = self.tuner
        for _ in range(max_steps):
            tuner._drop_uncheckable()
            tuner.outbox.flush()
            if tuner.n_complete >= (until or tuner.config.n_trials) and not len(tuner.outbox):
                return
            while tuner._wants_trial() and tuner._ask():
                pass
            for assignment in tuner.dispatcher.assign():
                theta = tuner.open[assignment.job.key.trial].theta
                job = tuner.dispatcher.complete(assignment.attempt)
                assert job is not None
                result = _episode(theta, job.key)
                worker = assignment.slot[0]
                tuner.on_result(job, lie(result) if worker == self.liar else result, f"{worker}/0")
        pytest.fail(f"the study did not finish in {max_steps} steps:\n{self.log.getvalue()}")

    def close(self) -> None:
        self.tuner.close()
        self.session.close()


@pytest.fixture
def study() -> Iterator[optuna.Study]:
    yield prepare_study(optuna.storages.InMemoryStorage(), "s", 0, "smoke", None, SCENARIOS, StackParams().mpc.theta())


def _records(trial: optuna.trial.FrozenTrial) -> list[dict[str, object]]:
    return [trial.user_attrs[JOB_ATTR_PREFIX + s.name] for s in SCENARIOS]


def test_a_liar_caught_late_taints_the_trials_told_with_its_unchecked_scores(study: optuna.Study) -> None:
    # the liar joins once a good best is known, so that its inflated trials are told unchecked; it
    # sorts first and gets the first job of every trial; a fifth of the jobs is checked
    farm = Farm(study, ["h1", "h2"], liar="a-liar", trials=10, fraction=0.2)
    try:
        farm.run(until=4)
        farm.join("a-liar")
        farm.run()
    finally:
        farm.close()
    log = farm.log.getvalue()
    assert "worker a-liar FLAGGED" in log
    assert set(study.user_attrs[FLAGGED_ATTR]) == {"a-liar"}
    tainted = study.user_attrs[TAINTED_ATTR]
    assert tainted, f"the liar should have been told unchecked before it was caught:\n{log}"
    counted = counted_trials(study)
    assert len(counted) == 10
    for trial in counted:
        assert all(str(r["worker"]).split("/")[0] in {"h1", "h2"} for r in _records(trial))
    trials = study.get_trials()
    for number in tainted:
        assert trials[number].state == TrialState.COMPLETE  # told, cannot be untold, no longer counted
        (rerun,) = [t for t in trials if t.user_attrs.get(RERUN_OF_ATTR) == number]
        assert rerun.state == TrialState.COMPLETE and rerun.params == trials[number].params
    best = max(counted, key=lambda t: t.value or 0.0)
    assert all("verified_by" in r for r in _records(best))  # the best trial's jobs were all reproduced
    assert study.best_trial.number not in tainted


def test_a_resumed_tuner_gives_a_flagged_worker_no_job(study: optuna.Study) -> None:
    first = Farm(study, ["a-liar", "h1", "h2"], liar="a-liar", trials=3, fraction=1.0)
    try:
        first.run()
    finally:
        first.close()
    assert set(study.user_attrs[FLAGGED_ATTR]) == {"a-liar"}
    second = Farm(study, ["a-liar", "h1", "h2"], liar="a-liar", trials=5, fraction=0.0)
    try:
        assert second.tuner.n_complete == 3 and second.tuner.dispatcher.slots == 2  # the liar's slot ignored
        second.run()
    finally:
        second.close()
    assert len(counted_trials(study)) == 5
    assert all(str(r["worker"]).split("/")[0] != "a-liar" for t in counted_trials(study) for r in _records(t))


def test_a_farm_of_one_worker_tells_its_trials_unchecked(study: optuna.Study) -> None:
    farm = Farm(study, ["solo"], liar="", trials=3, fraction=1.0)
    try:
        farm.run()
    finally:
        farm.close()
    assert "no other worker to check it" in farm.log.getvalue()
    for trial in counted_trials(study):
        assert all(r["worker"] == "solo/0" and "verified_by" not in r for r in _records(trial))
