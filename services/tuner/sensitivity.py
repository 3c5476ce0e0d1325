"""Parameter sensitivity of a tuning study (paper section III.E, "GP Surrogate for Sensitivity
Analysis"), with fANOVA as a cross-check.

:func:`gp_sensitivity` fits ``k = sigma_f^2 Matern_5/2(r) + sigma_n^2 delta`` (eq. 22) with one
length scale per parameter (ARD) by maximising the log marginal likelihood, from several random
restarts. The parameters are first mapped to [0, 1] by their bounds (in log space where the
bounds are flagged ``log``, the space the tuner samples in), so that length scales are comparable
across parameters, and the scores are standardised so that one prior on ``sigma_f`` suits any
score scale. Sensitivity is the normalised inverse length scale
``l~_i = (1 / l_i) / sum_j (1 / l_j)``: a short length scale means the score changes quickly
along that parameter. Irrelevant parameters drive their length scale to the upper bound; the
optimiser's "close to the bound" warnings are expected there and silenced.

:func:`fanova_importance` is Optuna's fANOVA (random-forest functional ANOVA), an independent
estimate of the same ranking. It works on the raw parameter values (a forest is invariant to the
log map, its variance integral is not), so its numbers are not expected to match the GP's, only
the ordering of clearly important parameters.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import optuna
from sklearn.exceptions import ConvergenceWarning
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import ConstantKernel, Kernel, Matern, WhiteKernel

from shared.params import TUNABLE_BOUNDS

LENGTH_SCALE_BOUNDS = (1e-2, 1e3)  # in units of the [0, 1]-normalised parameter range
SIGNAL_VARIANCE_BOUNDS = (1e-3, 1e2)  # sigma_f^2 of the standardised scores
NOISE_VARIANCE_BOUNDS = (1e-6, 1e1)  # sigma_n^2 of the standardised scores
N_RESTARTS = 5  # random restarts of the marginal-likelihood maximisation
BOUNDS_TOLERANCE = 1e-9  # relative slack when checking that thetas lie inside their bounds

Bounds = dict[str, tuple[float, float, bool]]


class SensitivityError(ValueError):
    """Data a sensitivity analysis cannot use: too few points, a flat score, values off bounds."""


@dataclass(frozen=True)
class SensitivityResult:
    """The fitted GP and what it says about each parameter, in ``bounds`` order."""

    names: tuple[str, ...]
    length_scales: np.ndarray = field(repr=False)  # (d,) in normalised units
    sensitivity: dict[str, float]  # normalised inverse length scale, sums to 1
    kernel: Kernel = field(repr=False)  # the fitted kernel (standardised-score units)
    log_marginal_likelihood: float  # at the fitted hyperparameters
    signal_variance: float  # sigma_f^2 (standardised units)
    noise_variance: float  # sigma_n^2 (standardised units)
    n_points: int


def minimum_points(n_params: int) -> int:
    """Fewest observations a GP sensitivity fit accepts for ``n_params`` parameters."""
    return n_params + 2


def normalise_thetas(thetas: np.ndarray, bounds: Bounds = TUNABLE_BOUNDS) -> np.ndarray:
    """Map (n, d) parameter values to [0, 1] by their bounds, through log where flagged."""
    x = np.asarray(thetas, dtype=np.float64)
    d = len(bounds)
    if x.ndim != 2 or x.shape[1] != d:
        raise SensitivityError(f"thetas must have shape (n, {d}), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise SensitivityError("thetas must be finite")
    out = np.empty_like(x)
    for i, (name, (low, high, log)) in enumerate(bounds.items()):
        if not high > low:
            raise SensitivityError(f"bounds of {name} are empty: [{low}, {high}]")
        column = x[:, i]
        slack = BOUNDS_TOLERANCE * (high - low)
        if np.any(column < low - slack) or np.any(column > high + slack):
            raise SensitivityError(f"{name} has values outside its bounds [{low}, {high}]")
        column = np.clip(column, low, high)
        if log:
            out[:, i] = (np.log(column) - math.log(low)) / (math.log(high) - math.log(low))
        else:
            out[:, i] = (column - low) / (high - low)
    return out


def gp_sensitivity(
    thetas: np.ndarray,
    scores: np.ndarray,
    bounds: Bounds = TUNABLE_BOUNDS,
    seed: int = 0,
    n_restarts: int = N_RESTARTS,
) -> SensitivityResult:
    """Fit the ARD Matern-5/2 GP to (thetas, scores) and rank the parameters by 1 / length scale."""
    x = normalise_thetas(thetas, bounds)
    y = np.asarray(scores, dtype=np.float64).reshape(-1)
    n, d = x.shape
    if y.size != n:
        raise SensitivityError(f"{n} thetas but {y.size} scores")
    if not np.all(np.isfinite(y)):
        raise SensitivityError("scores must be finite")
    if n < minimum_points(d):
        raise SensitivityError(f"a GP over {d} parameters needs at least {minimum_points(d)} trials, got {n}")
    spread = float(np.std(y))
    if spread == 0.0:
        raise SensitivityError("all scores are equal: the GP has no variation to explain")
    y_std = (y - float(np.mean(y))) / spread

    kernel = ConstantKernel(1.0, SIGNAL_VARIANCE_BOUNDS) * Matern(
        length_scale=np.full(d, 0.5), length_scale_bounds=LENGTH_SCALE_BOUNDS, nu=2.5
    ) + WhiteKernel(0.1, NOISE_VARIANCE_BOUNDS)
    gp = GaussianProcessRegressor(kernel=kernel, n_restarts_optimizer=n_restarts, random_state=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        gp.fit(x, y_std)

    fitted = gp.kernel_
    product, white = fitted.k1, fitted.k2
    length_scales = np.atleast_1d(np.asarray(product.k2.length_scale, dtype=np.float64))
    inverse = 1.0 / length_scales
    share = inverse / float(np.sum(inverse))
    names = tuple(bounds)
    return SensitivityResult(
        names=names,
        length_scales=length_scales,
        sensitivity={name: float(value) for name, value in zip(names, share, strict=True)},
        kernel=fitted,
        log_marginal_likelihood=float(gp.log_marginal_likelihood_value_),
        signal_variance=float(product.k1.constant_value),
        noise_variance=float(white.noise_level),
        n_points=n,
    )


def study_observations(study: optuna.Study, bounds: Bounds = TUNABLE_BOUNDS) -> tuple[np.ndarray, np.ndarray]:
    """(thetas (n, d), scores (n,)) of the complete trials that carry every parameter of ``bounds``."""
    names = list(bounds)
    rows: list[list[float]] = []
    values: list[float] = []
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
        if trial.value is None or not all(name in trial.params for name in names):
            continue
        rows.append([float(trial.params[name]) for name in names])
        values.append(float(trial.value))
    return np.array(rows, dtype=np.float64).reshape(-1, len(names)), np.array(values, dtype=np.float64)


def fanova_importance(study: optuna.Study, bounds: Bounds = TUNABLE_BOUNDS, seed: int = 0) -> dict[str, float]:
    """fANOVA importance of each parameter of ``bounds`` (sums to 1), in ``bounds`` order."""
    names = list(bounds)
    n = study_observations(study, bounds)[0].shape[0]
    if n < minimum_points(len(names)):
        raise SensitivityError(
            f"fANOVA over {len(names)} parameters needs at least {minimum_points(len(names))} trials, got {n}"
        )
    evaluator = optuna.importance.FanovaImportanceEvaluator(seed=seed)
    importances = optuna.importance.get_param_importances(study, evaluator=evaluator, params=names)
    return {name: float(importances[name]) for name in names}
