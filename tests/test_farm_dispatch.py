"""Farm protocol without processes: dispatcher rules, token keys, weights, resume bookkeeping, progress."""

from __future__ import annotations

import math
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from services.tuner.farm import (
    Dispatcher,
    FarmError,
    Job,
    JobKey,
    check_worker_id,
    parse_farm_token,
    slot_jobs_key,
    slot_namespace,
    slot_token,
    suite_weights,
    worker_token,
)
from services.tuner.score import episode_metrics
from services.tuner.space import BASELINE_ATTR, suggest_theta
from services.tuner.tuner import (
    JOB_ATTR_PREFIX,
    RERUN_OF_ATTR,
    Scenario,
    format_duration,
    open_storage,
    prepare_study,
    progress_line,
    recover_running_trials,
    storage_url,
)
from services.tuner.worker import episode_request, login_of, task_time_budget_s
from shared.digest import series_digest
from shared.params import StackParams
from shared.schemas.messages import TuningJob
from tests.conftest import successful_result

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _job(trial: int, task: str) -> Job:
    return Job(JobKey(trial, "E1", task))


def test_assign_pairs_oldest_jobs_with_idle_slots_once() -> None:
    d = Dispatcher(max_attempts=2)
    for task in ("a", "b", "c"):
        d.submit(_job(0, task))
    d.add_slot(("w2", 0))
    d.add_slot(("w1", 0))
    first = d.assign()
    assert [(a.slot, a.job.key.task) for a in first] == [(("w1", 0), "a"), (("w2", 0), "b")]
    assert d.assign() == []  # both slots busy
    assert (d.in_flight, d.queued, d.idle_slots) == (2, 1, 0)
    assert d.complete(first[0].attempt) is first[0].job
    assert d.complete(first[0].attempt) is None  # a second answer of the same attempt is stale
    (third,) = d.assign()
    assert (third.slot, third.job.key.task) == (("w1", 0), "c")


def test_vanished_slot_requeues_its_job_first_and_its_late_answer_is_stale() -> None:
    d = Dispatcher()
    d.submit(_job(0, "a"))
    d.submit(_job(0, "b"))
    d.add_slot(("w", 0))
    (lost,) = d.assign()
    assert d.remove_slot(("w", 0)) == [lost.attempt]
    assert d.remove_slot(("w", 0)) == []
    assert d.complete(lost.attempt) is None and d.fail(lost.attempt, "late") is None
    d.add_slot(("v", 3))
    (again,) = d.assign()
    assert again.job is lost.job and again.job.attempts == 2 and again.attempt != lost.attempt
    assert "vanished" in again.job.errors[0]


def test_failed_attempts_retry_until_the_limit() -> None:
    d = Dispatcher(max_attempts=3)
    d.submit(_job(5, "a"))
    d.add_slot(("w", 0))
    outcomes = []
    for _ in range(3):
        (assignment,) = d.assign()
        outcomes.append(d.fail(assignment.attempt, "boom"))
    assert [o.retried for o in outcomes if o is not None] == [True, True, False]
    assert d.queued == 0 and d.idle_slots == 1 and outcomes[-1] is not None
    assert outcomes[-1].job.errors == ["boom"] * 3
    with pytest.raises(ValueError, match="max_attempts"):
        Dispatcher(max_attempts=0)


def test_a_failed_job_is_retried_on_another_slot_while_one_is_present() -> None:
    # a SIGKILLed worker's dropped query fails its attempt while its token still shows its slot idle
    d = Dispatcher()
    d.add_slot(("doomed", 0))
    d.add_slot(("survivor", 0))
    d.submit(_job(0, "a"))
    d.submit(_job(0, "b"))
    lost, busy = d.assign()
    assert lost.slot == ("doomed", 0)
    assert d.fail(lost.attempt, "query dropped") is not None
    assert d.assign() == [] and d.runnable_now == 0  # it waits for the busy survivor
    d.submit(_job(1, "a"))
    (other,) = d.assign()  # the idle slot takes work the failed job does not want
    assert other.slot == ("doomed", 0) and other.job.key.trial == 1
    d.complete(busy.attempt)
    (retry,) = d.assign()
    assert retry.job is lost.job and retry.slot == ("survivor", 0) and retry.job.attempts == 2
    # where every present slot has failed it, the job runs again where it can
    d.fail(retry.attempt, "boom")
    d.complete(other.attempt)
    (third,) = d.assign()
    assert third.job is lost.job and third.job.attempts == 3 and third.slot == ("doomed", 0)


def test_drop_trial_removes_queued_and_running_jobs_of_that_trial_only() -> None:
    d = Dispatcher()
    for trial, task in ((1, "a"), (2, "a"), (1, "b"), (1, "c")):
        d.submit(_job(trial, task))
    d.add_slot(("w", 0))
    d.add_slot(("w", 1))
    running = d.assign()  # trial 1 "a" and trial 2 "a"
    dropped = d.drop_trial(1)
    assert dropped == [running[0].attempt]
    assert d.queued == 0 and d.in_flight == 1 and d.idle_slots == 1
    assert d.complete(running[1].attempt) is running[1].job


def test_keys_and_tokens_parse_back() -> None:
    assert worker_token("w-1") == "farm/workers/w-1"
    assert slot_token("w-1", 2) == "farm/workers/w-1/2"
    assert slot_jobs_key("w-1", 2) == "farm/jobs/w-1/2"
    assert slot_namespace("w-1", 2) == "farm/slots/w-1/2"
    assert parse_farm_token(slot_token("w-1", 2)) == ("w-1", 2)
    assert parse_farm_token(worker_token("w-1")) == ("w-1", None)
    for key in ("farm/workers", "farm/workers/w/x", "farm/jobs/w/0", "farm/workers/w/0/extra"):
        assert parse_farm_token(key) is None
    with pytest.raises(FarmError, match="bad worker id"):
        check_worker_id("a/b")


def test_suite_weights_and_metrics_conversion() -> None:
    assert suite_weights([0.06, 0.09]) == [0.06, 0.09]
    assert suite_weights([0.0, 0.0]) == [1.0, 1.0]  # smoke tasks carry no weight: weigh equally
    result = successful_result(
        "t",
        time_to_goal_s=7.5,
        path_length_m=4.0,
        d0=3.5,
        d_remaining=0.2,
        commands=[(0.1, 0.0, 0.0)] * 4,
        scan_min_distances=[1.0, 0.5],
        wall_s=1.0,
        trajectory_digest=series_digest([(0.0, 0.0, 0.0, 0.0)]),
        command_digest=series_digest([(0.1, 0.0, 0.0)] * 4),
    )
    metrics = episode_metrics(result)
    assert (metrics.reached, metrics.elapsed_s, metrics.d_final, metrics.path_length) == (True, 7.5, 0.2, 4.0)
    assert metrics.commands.shape == (4, 3) and metrics.scan_min_distances.tolist() == [1.0, 0.5]
    failed = episode_metrics(result.model_copy(update={"success": False, "time_to_goal_s": None}))
    assert failed.elapsed_s == 9.0


def test_storage_url_uses_psycopg2_for_plain_postgresql() -> None:
    import importlib.util

    url = storage_url("postgresql://u:p@h/db")
    if importlib.util.find_spec("psycopg") is None:
        assert url == "postgresql+psycopg2://u:p@h/db"
    assert storage_url("sqlite:///x.db") == "sqlite:///x.db"
    assert storage_url("postgresql+psycopg2://u@h/db") == "postgresql+psycopg2://u@h/db"


def _study() -> tuple[optuna.storages.InMemoryStorage, optuna.Study]:
    storage = optuna.storages.InMemoryStorage()
    scenarios = [Scenario("E1", "a", 1.0, 20.0), Scenario("E2", "b", 1.0, 20.0)]
    study = prepare_study(storage, "s", 3, "smoke", None, scenarios, StackParams().mpc.theta())
    return storage, study


def test_prepare_study_records_its_settings_and_refuses_others() -> None:
    storage, study = _study()
    assert {k: study.user_attrs[k] for k in ("seed", "suite", "world")} == {
        "seed": 3,
        "suite": "smoke",
        "world": "tuning",
    }
    assert study.user_attrs["scenarios"] == ["E1/a", "E2/b"]
    (baseline,) = study.get_trials(states=(TrialState.WAITING,))  # theta_0 queued as trial 0
    assert baseline.number == 0
    again = prepare_study(storage, "s", 3, "smoke", None, [], StackParams().mpc.theta())
    assert len(again.get_trials()) == 1  # no second baseline
    with pytest.raises(FarmError, match="was made with"):
        prepare_study(storage, "s", 4, "smoke", None, [], StackParams().mpc.theta())


def test_recover_requeues_running_trials_with_their_params_and_scores_once() -> None:
    _, study = _study()
    trial = study.ask()
    theta = suggest_theta(trial)
    honest = {"score": 0.5, "worker": "w/0", "fingerprint": {"success": True}}
    trial.set_user_attr(JOB_ATTR_PREFIX + "E1/a", honest)
    trial.set_user_attr(JOB_ATTR_PREFIX + "E2/b", {**honest, "worker": "liar/0"})  # a flagged worker's
    half_done = trial.number
    other = study.ask()  # a trial whose rerun was already queued by an earlier, interrupted recovery
    suggest_theta(other)
    study.enqueue_trial(dict(study.trials[other.number].params), user_attrs={RERUN_OF_ATTR: other.number})

    assert recover_running_trials(study, flagged={"liar"}) == [half_done, other.number]
    states = {t.number: t.state for t in study.get_trials()}
    assert states[half_done] == states[other.number] == TrialState.FAIL
    reruns = {
        t.user_attrs[RERUN_OF_ATTR]: t
        for t in study.get_trials(states=(TrialState.WAITING,))
        if RERUN_OF_ATTR in t.user_attrs
    }
    assert sorted(reruns) == [half_done, other.number]  # one rerun each, none twice
    assert reruns[half_done].user_attrs[JOB_ATTR_PREFIX + "E1/a"] == honest
    assert JOB_ATTR_PREFIX + "E2/b" not in reruns[half_done].user_attrs  # the liar's score is not carried
    assert recover_running_trials(study) == []
    rerun = study.ask()  # waiting trials come back in queue order
    while rerun.user_attrs.get(RERUN_OF_ATTR) != half_done:
        study.tell(rerun, 0.0)
        rerun = study.ask()
    assert suggest_theta(rerun) == pytest.approx(theta)


def test_progress_line_and_durations() -> None:
    line = progress_line(3, 120, 0.8123, 2, 4, 3, 5, 41.2, 3723.0)
    for part in (
        "trials 3/120",
        "best 0.8123",
        "workers 2 (4 slots)",
        "jobs 3 running, 5 queued",
        "41.2 trials/h",
        "ETA 1:02:03",
    ):
        assert part in line
    assert "best -" in progress_line(0, 5, None, 0, 0, 0, 0, 0.0, math.inf)
    noted = progress_line(0, 5, None, 0, 0, 0, 0, 0.0, math.inf, ["storage unreachable, retrying (3 s)"])
    assert noted.endswith("| storage unreachable, retrying (3 s)")
    assert format_duration(59.6) == "01:00" and format_duration(math.inf) == "--:--"


def test_recover_requeues_an_enqueued_trial_asked_without_its_params_and_spares_kept_ones() -> None:
    _, study = _study()
    baseline = study.ask()  # the queued theta_0, asked, then the storage failed before suggest_theta
    running = study.ask()
    suggest_theta(running)
    assert recover_running_trials(study, keep={running.number}) == [baseline.number]
    assert study.trials[running.number].state == TrialState.RUNNING
    (again,) = study.get_trials(states=(TrialState.WAITING,))
    assert again.user_attrs[RERUN_OF_ATTR] == baseline.number and again.user_attrs[BASELINE_ATTR] is True
    assert again.system_attrs["fixed_params"] == pytest.approx(StackParams().mpc.theta())


def test_checks_go_to_other_workers_and_a_banned_worker_gets_nothing() -> None:
    d = Dispatcher()
    for slot in (("a", 0), ("b", 0), ("c", 0)):
        d.add_slot(slot)
    check = Job(JobKey(0, "E1", "t"), exclude=frozenset({"a"}))
    d.submit(check)
    (assignment,) = d.assign()
    assert assignment.slot == ("b", 0) and d.slot_of(assignment.attempt) == ("b", 0)
    assert d.ban("b") == [assignment.attempt]  # its job goes back to the queue
    assert d.slots == 2 and d.queued == 1
    d.add_slot(("b", 1))  # a banned worker's tokens are ignored
    assert d.slots == 2
    (again,) = d.assign()
    assert again.slot == ("c", 0) and again.job is check
    assert d.complete(again.attempt) is check


def test_a_job_no_present_worker_may_run_is_homeless_and_can_be_withdrawn() -> None:
    d = Dispatcher()
    d.add_slot(("a", 0))
    check = Job(JobKey(0, "E1", "t"), exclude=frozenset({"a"}))
    first = Job(JobKey(1, "E1", "t"))
    d.submit(check)
    d.submit(first)
    assert d.runnable_now == 1 and d.homeless() == [check]
    (assignment,) = d.assign()
    assert assignment.job is first  # the check waits, the younger job runs
    assert d.runnable_now == 0 and d.idle_slots == 0
    d.withdraw(check)
    assert d.queued == 0 and d.homeless() == []


def test_what_makes_a_job_or_a_setting_bad_is_a_farm_error(tmp_path: Path) -> None:
    """The errors the farm means (a bad world or task, params, Zenoh file or storage URL) are one-line
    FarmErrors; nothing broader is caught on their way."""
    with pytest.raises(FarmError, match="no task 'no_such_task'"):
        task_time_budget_s("E1", "no_such_task")
    with pytest.raises(FarmError, match="no_such_world"):
        task_time_budget_s("no_such_world", "e1_smoke")
    assert task_time_budget_s("E1", "e1_smoke") > 0.0
    job = TuningJob(job_id="j", study="s", trial=0, world="E1", task="e1_smoke", seed=0, theta={"Q_x": 1e6})
    with pytest.raises(FarmError, match="job j: .*Q_x"):
        episode_request(job)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ not json5 ::: ")
    for config in (bad, tmp_path / "missing.json5"):
        with pytest.raises(FarmError, match="cannot load Zenoh config"):
            login_of(config)
    for url in ("not a url", "nosuchdialect://x", f"sqlite:///{tmp_path}/no/such/dir/x.db"):
        with pytest.raises(FarmError, match="cannot open storage"):
            open_storage(url)
