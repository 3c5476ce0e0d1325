"""Re-run verdicts, the tuner's re-run checks and the storage outbox, without worker processes.

``tests/test_farm_run.py`` catches a liar with real worker processes; here the same
:class:`FarmTuner` (real Optuna study, real Zenoh session without peers) gets its results
straight from :func:`_episode`, an honest pure function of (theta, scenario), or from the liar's
:func:`services.tuner.worker.lie` of it, so that the rarer paths run deterministically: trials
told with a liar's unchecked score before it was caught, a resumed tuner, a farm of one worker.
The outbox runs against a real SQLite study whose file another connection holds locked (a real
``OperationalError`` through Optuna, as a restarting server gives), with a hand-driven clock.
"""

from __future__ import annotations

import io
import sqlite3
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import TrialState

from services.tuner.farm import FarmError, JobKey
from services.tuner.farm_client import Progress
from services.tuner.outbox import FIRST_BACKOFF_S, Outbox, is_storage_error
from services.tuner.score import scenario_score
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
from services.tuner.verify import chosen_for_check, disagreement, fingerprint, judge
from services.tuner.worker import lie, resolve_worker_id
from shared.digest import series_digest
from shared.params import StackParams
from shared.runtime.zenoh_config import open_session
from shared.schemas.messages import EpisodeResult
from tests.conftest import successful_result

optuna.logging.set_verbosity(optuna.logging.WARNING)
SCENARIOS = [Scenario("E1", "a", 1.0, 20.0), Scenario("E2", "b", 1.0, 20.0)]


def _result(**update: Any) -> EpisodeResult:
    commands = [(0.1, 0.0, 0.0), (0.2, 0.0, 0.1), (0.3, 0.0, 0.0)]
    base = successful_result(
        "t",
        episode=3,
        time_to_goal_s=7.5,
        path_length_m=4.0,
        elapsed_s=7.6,
        d0=3.5,
        d_remaining=0.2,
        commands=commands,
        scan_min_distances=[1.0, 0.5, float("inf")],
        mpc_solve_ms=[4.0, 5.0],
        wall_s=1.0,
        trajectory_digest=series_digest([(0.0, 0.0, 0.0, 0.0), (0.1, 0.5, 0.0, 0.0)]),
        command_digest=series_digest(commands),
    )
    return base.model_copy(update=update)


def _record(result: EpisodeResult, host: str = "h1", worker: str = "w/0") -> dict[str, Any]:
    from services.tuner.score import episode_metrics

    return {
        "score": scenario_score(episode_metrics(result)).score,
        "worker": worker,
        "host": host,
        "fingerprint": fingerprint(result),
    }


def test_a_rerun_on_the_same_host_must_repeat_to_1e9_but_not_its_wall_clock() -> None:
    honest = _record(_result())
    again = _record(_result(episode=9, wall_s=3.0, mpc_solve_ms=[9.0]))  # another slot, slower
    assert disagreement(honest, again, 0.02) is None
    last_bits = _record(_result(path_length_m=4.0 + 4e-14))  # seen between two slots of one host
    assert disagreement(honest, last_bits, 0.02) is None
    nudged = _record(_result(path_length_m=4.0 + 1e-8))
    assert "path_length_m" in str(disagreement(honest, nudged, 0.02))
    other_command = _record(_result(commands=[(0.1, 0.0, 0.0), (0.2, 0.0, 0.1), (0.3, 0.0, 1e-6)]))
    assert "command_digest" in str(disagreement(honest, other_command, 0.02))
    other_scans = _record(_result(scan_min_distances=[1.0, 0.5, 2.0]))
    assert "scan_digest" in str(disagreement(honest, other_scans, 0.02))
    other_path = _record(_result(trajectory_digest=series_digest([(0.0, 0.0, 0.0, 0.0)])))
    assert "trajectory_digest" in str(disagreement(honest, other_path, 0.02))
    assert fingerprint(_result())["command_digest"] == _result().command_digest  # the sim's definition


def test_across_hosts_the_outcome_must_match_and_the_score_within_tolerance() -> None:
    honest = _record(_result(), host="h1")
    rounded = _record(_result(path_length_m=4.01, elapsed_s=7.65, time_to_goal_s=7.55), host="h2")
    assert disagreement(honest, rounded, 0.02) is None
    assert "score" in str(disagreement(honest, rounded, 1e-9))
    crashed = _record(_result(collision=True), host="h2")
    assert "collision" in str(disagreement(honest, crashed, 1.0))


def test_the_fault_injected_liar_differs_from_the_truth() -> None:
    truth = _record(_result())
    told = _record(lie(_result()))
    assert told["score"] > truth["score"]  # it pretends to be better
    assert disagreement(truth, told, 0.02) is not None


def test_judge_finds_the_worker_the_other_two_contradict() -> None:
    truth, lie_record = _record(_result()), _record(lie(_result()))
    assert judge([truth, truth], 0.02).agreed
    undecided = judge([truth, lie_record], 0.02)
    assert not undecided.agreed and undecided.liar is None and not undecided.conflict and undecided.reason
    assert judge([truth, lie_record, truth], 0.02).liar == 1
    assert judge([lie_record, truth, truth], 0.02).liar == 0
    third = _record(_result(path_length_m=5.0))
    assert "three workers disagree" in judge([truth, lie_record, third], 0.02).conflict
    with pytest.raises(ValueError):
        judge([truth], 0.02)


def test_checked_jobs_are_a_fixed_draw_of_the_asked_share() -> None:
    draws = [chosen_for_check(0, trial, "E1/t", 0.25) for trial in range(2000)]
    assert 0.2 < sum(draws) / len(draws) < 0.3
    assert draws == [chosen_for_check(0, trial, "E1/t", 0.25) for trial in range(2000)]
    assert not any(chosen_for_check(0, trial, "E1/t", 0.0) for trial in range(100))
    assert all(chosen_for_check(0, trial, "E1/t", 1.0) for trial in range(100))


def test_worker_id_is_its_login() -> None:
    from services.tuner.farm import FarmError as Error

    assert resolve_worker_id(None, "worker-w2") == "w2"
    assert resolve_worker_id("w2", "worker-w2") == "w2"
    with pytest.raises(Error, match="logs in as worker-w2"):
        resolve_worker_id("w3", "worker-w2")
    with pytest.raises(Error, match="not a worker login"):
        resolve_worker_id(None, "tuner")
    assert resolve_worker_id("mine", None) == "mine"


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def locked_study(tmp_path: Path) -> tuple[optuna.Study, sqlite3.Connection]:
    path = tmp_path / "study.db"
    storage = optuna.storages.RDBStorage(f"sqlite:///{path}", engine_kwargs={"connect_args": {"timeout": 0.05}})
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    locker = sqlite3.connect(path, isolation_level=None, timeout=0.05)
    return study, locker


def test_outbox_keeps_writes_through_an_outage_and_flushes_them_in_order(
    locked_study: tuple[optuna.Study, sqlite3.Connection],
) -> None:
    study, locker = locked_study
    trial = study.ask()
    clock, said = Clock(), []
    outbox = Outbox(retry_s=60.0, say=said.append, clock=clock)
    locker.execute("BEGIN EXCLUSIVE")  # the storage is unreachable from here on
    outbox.put("record", lambda: trial.set_user_attr("job:E1/t", {"score": 0.5}))
    outbox.put("tell", lambda: study.tell(trial, 0.5, skip_if_finished=True))
    outbox.flush()
    assert len(outbox) == 2 and not outbox.reachable
    assert said[-1].startswith("storage unreachable, retrying (record: StorageInternalError")
    assert "storage unreachable, retrying" in outbox.status()
    clock.now += FIRST_BACKOFF_S / 2
    outbox.flush()  # the backoff has not run out: nothing tried
    assert outbox.outage is not None and outbox.outage.backoff_s == FIRST_BACKOFF_S
    clock.now += FIRST_BACKOFF_S
    outbox.flush()  # tried and failed again: the backoff doubles
    assert outbox.outage is not None and outbox.outage.backoff_s == 2 * FIRST_BACKOFF_S
    locker.execute("ROLLBACK")  # the server is back
    clock.now += 2 * FIRST_BACKOFF_S
    outbox.flush()
    assert len(outbox) == 0 and outbox.reachable and outbox.status() == ""
    assert said[-1].startswith("storage reachable again after 4 s")
    (told,) = study.get_trials()
    assert told.state == TrialState.COMPLETE and told.value == 0.5 and told.user_attrs["job:E1/t"] == {"score": 0.5}


def test_outbox_gives_up_after_its_retry_time_and_raises_other_errors(
    locked_study: tuple[optuna.Study, sqlite3.Connection],
) -> None:
    study, locker = locked_study
    clock = Clock()
    outbox = Outbox(retry_s=10.0, clock=clock)
    locker.execute("BEGIN EXCLUSIVE")
    outbox.put("attr", lambda: study.set_user_attr("k", 1))
    outbox.flush()
    clock.now += 11.0
    with pytest.raises(FarmError, match="storage unreachable for 11 s"):
        outbox.flush()
    locker.execute("ROLLBACK")
    assert not is_storage_error(ValueError("a bug"))
    bad = Outbox(clock=clock)
    bad.put("bug", lambda: study.tell(12345, 1.0))  # no such trial: a bug, not an outage
    with pytest.raises(ValueError):
        bad.flush()


# --- the tuner's checks ---------------------------------------------------------------------------


def _episode(theta: dict[str, float], key: JobKey) -> EpisodeResult:
    """What an honest worker reports: a reached goal whose path depends on theta and the task."""
    spread = (sum(theta.values()) * (3.0 if key.task == "a" else 7.0)) % 1.0
    path = 3.5 * (1.0 + spread)
    commands = [(0.4, 0.0, 0.1 * spread), (0.4, 0.0, 0.0), (0.3, 0.0, 0.0)]
    return _result(
        world=key.world,
        task=key.task,
        time_to_goal_s=path / 0.4,
        path_length_m=path,
        elapsed_s=path / 0.4,
        commands=commands,
        scan_min_distances=[1.5, 0.8 + spread],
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
