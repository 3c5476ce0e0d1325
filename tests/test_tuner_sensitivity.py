"""GP sensitivity (ARD Matern-5/2) and the fANOVA cross-check on synthetic landscapes."""

from __future__ import annotations

import math

import numpy as np
import optuna
import pytest
from scipy.linalg import cho_factor, cho_solve

from services.tuner.sensitivity import (
    SensitivityError,
    fanova_importance,
    gp_sensitivity,
    minimum_points,
    normalise_thetas,
    study_observations,
)
from services.tuner.space import STUDY_DIRECTION, suggest_theta
from shared.params import TUNABLE_BOUNDS, TUNABLE_NAMES

optuna.logging.set_verbosity(optuna.logging.WARNING)

RELEVANT = ("R_jerk", "W_obs")  # one log-scaled and one linear parameter


def _unit(name: str, value: float) -> float:
    low, high, log = TUNABLE_BOUNDS[name]
    if log:
        return math.log(value / low) / math.log(high / low)
    return (value - low) / (high - low)


@pytest.fixture(scope="module")
def synthetic_study() -> optuna.Study:
    """60 random trials of a score that depends on R_jerk and W_obs only (plus small noise)."""
    noise = np.random.default_rng(5)

    def objective(trial: optuna.Trial) -> float:
        theta = suggest_theta(trial)
        a, b = _unit("R_jerk", theta["R_jerk"]), _unit("W_obs", theta["W_obs"])
        return math.sin(3.0 * a) + 2.0 * (b - 0.3) ** 2 + 0.01 * float(noise.normal())

    study = optuna.create_study(direction=STUDY_DIRECTION, sampler=optuna.samplers.RandomSampler(seed=11))
    study.optimize(objective, n_trials=60)
    return study


def test_normalise_thetas_linear_and_log() -> None:
    lows = [TUNABLE_BOUNDS[n][0] for n in TUNABLE_NAMES]
    highs = [TUNABLE_BOUNDS[n][1] for n in TUNABLE_NAMES]
    # geometric mean for log parameters, arithmetic mean otherwise, maps to 0.5
    mids = [
        math.sqrt(lo * hi) if TUNABLE_BOUNDS[n][2] else 0.5 * (lo + hi)
        for n, lo, hi in zip(TUNABLE_NAMES, lows, highs, strict=True)
    ]
    x = normalise_thetas(np.array([lows, highs, mids]))
    np.testing.assert_allclose(x, [[0.0] * 11, [1.0] * 11, [0.5] * 11], atol=1e-12)


def test_gp_ranks_the_two_relevant_parameters_first(synthetic_study: optuna.Study) -> None:
    thetas, scores = study_observations(synthetic_study)
    result = gp_sensitivity(thetas, scores, seed=0)
    assert result.names == TUNABLE_NAMES
    assert result.n_points == 60
    assert sum(result.sensitivity.values()) == pytest.approx(1.0)
    ranked = sorted(result.sensitivity, key=result.sensitivity.__getitem__, reverse=True)
    assert set(ranked[:2]) == set(RELEVANT)
    # the irrelevant parameters together carry little of the sensitivity
    assert sum(result.sensitivity[n] for n in ranked[2:]) < 0.2
    # the same seed gives the same fit
    again = gp_sensitivity(thetas, scores, seed=0)
    np.testing.assert_allclose(again.length_scales, result.length_scales)


def test_fanova_agrees_on_the_top_two(synthetic_study: optuna.Study) -> None:
    importance = fanova_importance(synthetic_study, seed=0)
    assert list(importance) == list(TUNABLE_NAMES)
    assert sum(importance.values()) == pytest.approx(1.0)
    ranked = sorted(importance, key=importance.__getitem__, reverse=True)
    assert set(ranked[:2]) == set(RELEVANT)


def test_log_marginal_likelihood_matches_direct_computation() -> None:
    bounds = {"a": (0.0, 1.0, False), "b": (1.0, 100.0, True), "c": (-2.0, 2.0, False)}
    rng = np.random.default_rng(2)
    thetas = np.column_stack([rng.uniform(0, 1, 25), 10 ** rng.uniform(0, 2, 25), rng.uniform(-2, 2, 25)])
    scores = np.cos(4.0 * thetas[:, 0]) + 0.05 * rng.normal(size=25)
    result = gp_sensitivity(thetas, scores, bounds=bounds, seed=1)

    # recompute log p(y | X) of the standardised scores with numpy/scipy from the fitted kernel
    x = normalise_thetas(thetas, bounds)
    y = (scores - scores.mean()) / scores.std()
    k = result.kernel(x) + 1e-10 * np.eye(25)  # sklearn's default jitter alpha
    factor = cho_factor(k, lower=True)
    alpha = cho_solve(factor, y)
    log_det = 2.0 * np.sum(np.log(np.diag(factor[0])))
    direct = -0.5 * y @ alpha - 0.5 * log_det - 0.5 * 25 * math.log(2.0 * math.pi)
    assert result.log_marginal_likelihood == pytest.approx(direct, rel=1e-8)
    # only "a" matters
    assert max(result.sensitivity, key=result.sensitivity.__getitem__) == "a"
    assert result.noise_variance > 0.0 and result.signal_variance > 0.0


def test_study_observations_skips_unusable_trials(synthetic_study: optuna.Study) -> None:
    study = optuna.create_study(direction=STUDY_DIRECTION)
    study.add_trials(synthetic_study.trials[:3])
    study.optimize(lambda t: t.suggest_float("other", 0.0, 1.0), n_trials=1)  # lacks the tunables
    failed = study.ask()
    suggest_theta(failed)
    study.tell(failed, state=optuna.trial.TrialState.FAIL)
    thetas, scores = study_observations(study)
    assert thetas.shape == (3, 11)
    np.testing.assert_allclose(scores, [float(t.value or 0.0) for t in synthetic_study.trials[:3]])


def test_bad_input_raises_sensitivity_error() -> None:
    rng = np.random.default_rng(0)
    n = minimum_points(11)
    lows = np.array([TUNABLE_BOUNDS[name][0] for name in TUNABLE_NAMES])
    highs = np.array([TUNABLE_BOUNDS[name][1] for name in TUNABLE_NAMES])
    thetas = lows + rng.uniform(size=(n, 11)) * (highs - lows)
    with pytest.raises(SensitivityError, match="at least"):
        gp_sensitivity(thetas[:-1], rng.normal(size=n - 1))
    with pytest.raises(SensitivityError, match="all scores are equal"):
        gp_sensitivity(thetas, np.ones(n))
    with pytest.raises(SensitivityError, match="shape"):
        gp_sensitivity(thetas[:, :5], rng.normal(size=n))
    with pytest.raises(SensitivityError, match="scores"):
        gp_sensitivity(thetas, rng.normal(size=n + 1))
    off = thetas.copy()
    off[0, 0] = 1e4
    with pytest.raises(SensitivityError, match="Q_x has values outside"):
        gp_sensitivity(off, rng.normal(size=n))
    with pytest.raises(SensitivityError, match="at least"):
        fanova_importance(optuna.create_study())
