"""Search space and the paper's TPE sampler settings."""

from __future__ import annotations

import math
import warnings

import optuna
import pytest

from services.tuner.space import (
    BASELINE_ATTR,
    N_EI_CANDIDATES_PAPER,
    N_STARTUP_TRIALS_PAPER,
    N_TRIALS_PAPER,
    STUDY_DIRECTION,
    build_sampler,
    enqueue_baseline,
    paper_gamma,
    suggest_theta,
)
from shared.params import TUNABLE_BOUNDS, TUNABLE_NAMES, StackParams

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _objective(trial: optuna.Trial) -> float:
    theta = suggest_theta(trial)
    return -((theta["Q_x"] - 300.0) ** 2) / 1e4 - math.log(theta["R_jerk"]) ** 2


def _run(seed: int, n_trials: int) -> optuna.Study:
    study = optuna.create_study(direction=STUDY_DIRECTION, sampler=build_sampler(seed))
    study.optimize(_objective, n_trials=n_trials)
    return study


def test_paper_constants_and_gamma() -> None:
    assert (N_TRIALS_PAPER, N_STARTUP_TRIALS_PAPER, N_EI_CANDIDATES_PAPER) == (120, 20, 20)
    # the 0.15 quantile, rounded up, capped at 25
    assert [paper_gamma(n) for n in (1, 7, 20, 21, 100, 120, 166, 167, 1000)] == [
        1,
        2,
        3,
        4,
        15,
        18,
        25,
        25,
        25,
    ]


def test_sampler_carries_paper_settings_without_warning() -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sampler = build_sampler(7)
    assert [str(w.message) for w in caught] == []
    assert sampler._gamma is paper_gamma
    assert sampler._n_startup_trials == 20
    assert sampler._n_ei_candidates == 20
    assert sampler._multivariate is True
    assert sampler._constant_liar is True
    custom = build_sampler(7, n_startup_trials=5, n_ei_candidates=8)
    assert (custom._n_startup_trials, custom._n_ei_candidates) == (5, 8)


@pytest.mark.parametrize(
    ("kwargs", "message"), [({"n_startup_trials": -1}, "n_startup"), ({"n_ei_candidates": 0}, "n_ei")]
)
def test_sampler_rejects_bad_settings(kwargs: dict[str, int], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        build_sampler(0, **kwargs)


def test_suggestions_in_bounds_log_where_flagged_and_reproducible() -> None:
    # 30 trials: 20 random start-up trials, then 10 TPE trials
    first, second = _run(3, 30), _run(3, 30)
    other = _run(4, 30)
    for trial in first.trials:
        assert list(trial.params) == list(TUNABLE_NAMES)
        for name, (low, high, log) in TUNABLE_BOUNDS.items():
            assert low <= trial.params[name] <= high
            distribution = trial.distributions[name]
            assert isinstance(distribution, optuna.distributions.FloatDistribution)
            assert (distribution.low, distribution.high, distribution.log) == (low, high, log)
    assert [t.params for t in first.trials] == [t.params for t in second.trials]
    assert [t.params for t in first.trials] != [t.params for t in other.trials]


def test_enqueue_baseline_makes_trial_zero_theta0_once() -> None:
    theta0 = StackParams().mpc.theta()
    study = optuna.create_study(direction=STUDY_DIRECTION, sampler=build_sampler(0))
    enqueue_baseline(study, theta0)
    enqueue_baseline(study, theta0)  # a restarted tuner must not queue it twice
    study.optimize(_objective, n_trials=3)
    assert study.trials[0].params == theta0
    assert study.trials[0].user_attrs[BASELINE_ATTR] is True
    assert all(BASELINE_ATTR not in t.user_attrs for t in study.trials[1:])


@pytest.mark.parametrize(
    ("change", "message"),
    [({"Q_x": 1e4}, "outside its bounds"), ({"bogus": 1.0}, "unknown"), ({"Q_x": None}, "missing")],
)
def test_enqueue_baseline_rejects_bad_theta(change: dict[str, float | None], message: str) -> None:
    theta: dict[str, float] = StackParams().mpc.theta()
    for name, value in change.items():
        if value is None:
            del theta[name]
        else:
            theta[name] = value
    study = optuna.create_study(direction=STUDY_DIRECTION)
    with pytest.raises(ValueError, match=message):
        enqueue_baseline(study, theta)
