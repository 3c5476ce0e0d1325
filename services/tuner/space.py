"""Search space and TPE sampler of the offline tuner (paper section III.E, "Tree-Structured
Parzen Estimator").

The 11 MPC weights are drawn from ``TUNABLE_BOUNDS`` (log-uniform where the bounds are flagged
``log``). The sampler is Optuna's TPE with the paper's settings: the good/bad split at the
0.15 quantile (``gamma(n) = min(ceil(0.15 n), 25)``), 20 random start-up trials, 20 EI
candidates drawn from ``l(theta)``, the multivariate Parzen estimator, and the constant liar so
that parallel workers do not sample the same point while their trials run. Studies maximise
the composite score (``STUDY_DIRECTION``).
"""

from __future__ import annotations

import math
import warnings
from typing import Literal

import optuna

from shared.params import TUNABLE_BOUNDS, TUNABLE_NAMES

N_TRIALS_PAPER = 120  # N_max, trials of a paper study
N_STARTUP_TRIALS_PAPER = 20  # N_rand, uniform cold-start trials
N_EI_CANDIDATES_PAPER = 20  # candidates drawn from l(theta) per TPE step
GAMMA_QUANTILE = 0.15  # fraction of trials in the "good" density l(theta)
GAMMA_CAP = 25  # most trials in l(theta), Optuna's usual cap
STUDY_DIRECTION: Literal["maximize"] = "maximize"  # the composite score is better when larger
BASELINE_ATTR = "baseline"  # user attribute marking the enqueued hand-tuned theta_0

# Optuna >= 4.9 deprecates a custom ``gamma`` but still honours it; the paper needs 0.15.
_GAMMA_DEPRECATION = r"`gamma` has been deprecated"


def paper_gamma(n: int) -> int:
    """Number of the ``n`` finished trials that form the good density: the 0.15 quantile, capped."""
    return min(math.ceil(GAMMA_QUANTILE * n), GAMMA_CAP)


def suggest_theta(trial: optuna.Trial) -> dict[str, float]:
    """Sample the 11 tunable weights for ``trial``, in ``TUNABLE_NAMES`` order."""
    return {name: trial.suggest_float(name, low, high, log=log) for name, (low, high, log) in TUNABLE_BOUNDS.items()}


def build_sampler(
    seed: int,
    n_startup_trials: int = N_STARTUP_TRIALS_PAPER,
    n_ei_candidates: int = N_EI_CANDIDATES_PAPER,
) -> optuna.samplers.TPESampler:
    """The paper's TPE sampler, seeded; only Optuna's ``gamma`` deprecation warning is silenced."""
    if n_startup_trials < 0:
        raise ValueError(f"n_startup_trials must be >= 0, got {n_startup_trials}")
    if n_ei_candidates < 1:
        raise ValueError(f"n_ei_candidates must be >= 1, got {n_ei_candidates}")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_GAMMA_DEPRECATION, category=FutureWarning)
        return optuna.samplers.TPESampler(
            n_startup_trials=n_startup_trials,
            n_ei_candidates=n_ei_candidates,
            gamma=paper_gamma,
            multivariate=True,
            constant_liar=True,
            seed=seed,
        )


def enqueue_baseline(study: optuna.Study, theta: dict[str, float]) -> None:
    """Queue the hand-tuned ``theta`` as the study's next trial, once.

    Trial 0 of a tuning study is then theta_0, so "did tuning beat the baseline" is answered
    inside the study under the same scenarios and seed. The trial counts as one of the random
    start-up trials. A second call with the same theta (a restarted tuner) queues nothing.
    """
    if set(theta) != set(TUNABLE_NAMES):
        missing = sorted(set(TUNABLE_NAMES) - set(theta))
        extra = sorted(set(theta) - set(TUNABLE_NAMES))
        raise ValueError(f"baseline theta must hold exactly the tunables; missing {missing}, unknown {extra}")
    for name, (low, high, _) in TUNABLE_BOUNDS.items():
        if not low <= theta[name] <= high:
            raise ValueError(f"baseline {name} = {theta[name]!r} is outside its bounds [{low}, {high}]")
    study.enqueue_trial(
        {name: float(theta[name]) for name in TUNABLE_NAMES},
        user_attrs={BASELINE_ATTR: True},
        skip_if_exists=True,
    )
