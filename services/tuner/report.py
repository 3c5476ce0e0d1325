"""Report of a finished (or running) tuning study: plots, tuned params file and summary.

:func:`write_study_report` writes into ``out_dir``:

* ``convergence.png``: the score of every complete trial and the best score so far (the paper's
  convergence figure);
* ``sensitivity.png``: GP normalised inverse length scales and fANOVA importances side by side
  (skipped, with the reason in the summary, while the study has too few complete trials);
* ``best_params.toml``: ``base_params`` with the best trial's theta, loadable by ``load_params``;
* ``summary.json``: trial counts, best score and theta, the study's seed (``user_attrs["seed"]``
  when the tuner stored one), the sensitivity numbers and ``score_terms``: eq. 19's terms of
  the baseline and best trials, which sit at their bound, and theta_0's gap to the best
  achievable score (:func:`services.tuner.terms.terms_summary`; None without a baseline trial).

Figures are drawn on matplotlib ``Figure`` objects with the Agg canvas, never through pyplot, so
the report works headless and leaves no global figure state behind.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from services.tuner.sensitivity import (
    SensitivityError,
    fanova_importance,
    gp_sensitivity,
    study_observations,
)
from services.tuner.terms import terms_summary
from shared.params import TUNABLE_NAMES, StackParams, dump_params

CONVERGENCE_PNG = "convergence.png"
SENSITIVITY_PNG = "sensitivity.png"
BEST_PARAMS_TOML = "best_params.toml"
SUMMARY_JSON = "summary.json"


class ReportError(ValueError):
    """A study that cannot be reported on (no complete trial, or a best trial without theta)."""


def _save(fig: Figure, path: Path) -> None:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=120)


def _plot_convergence(numbers: np.ndarray, values: np.ndarray, maximize: bool, path: Path) -> None:
    best = np.maximum.accumulate(values) if maximize else np.minimum.accumulate(values)
    fig = Figure(figsize=(7.0, 4.0), layout="constrained")
    ax = fig.add_subplot()
    ax.scatter(numbers, values, s=14, color="tab:blue", alpha=0.7, label="trial score")
    ax.step(numbers, best, where="post", color="tab:red", label="best so far")
    ax.set_xlabel("trial")
    ax.set_ylabel("composite score J")
    ax.grid(alpha=0.3)
    ax.legend()
    _save(fig, path)


def _plot_sensitivity(gp: dict[str, float], fanova: dict[str, float], path: Path) -> None:
    names = list(gp)
    positions = np.arange(len(names))
    width = 0.4
    fig = Figure(figsize=(8.0, 4.0), layout="constrained")
    ax = fig.add_subplot()
    ax.bar(positions - width / 2, [gp[n] for n in names], width, label="GP normalised 1/length scale")
    ax.bar(positions + width / 2, [fanova[n] for n in names], width, label="fANOVA importance")
    ax.set_xticks(positions, names, rotation=45, ha="right")
    ax.set_ylabel("share (sums to 1)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend()
    _save(fig, path)


def _sensitivity_section(study: optuna.Study, seed: int, path: Path) -> dict[str, Any]:
    thetas, scores = study_observations(study)
    try:
        gp = gp_sensitivity(thetas, scores, seed=seed)
        fanova = fanova_importance(study, seed=seed)
    except SensitivityError as error:
        path.unlink(missing_ok=True)  # a figure from an earlier report would contradict the summary
        return {"status": "skipped", "reason": str(error)}
    _plot_sensitivity(gp.sensitivity, fanova, path)
    return {
        "status": "ok",
        "n_points": gp.n_points,
        "gp_inverse_length_scale": gp.sensitivity,
        "gp_length_scales": dict(zip(gp.names, gp.length_scales.tolist(), strict=True)),
        "gp_log_marginal_likelihood": gp.log_marginal_likelihood,
        "gp_signal_variance": gp.signal_variance,
        "gp_noise_variance": gp.noise_variance,
        "gp_kernel": str(gp.kernel),
        "fanova_importance": fanova,
        "figure": path.name,
    }


def write_study_report(study: optuna.Study, out_dir: Path, base_params: StackParams) -> dict[str, Any]:
    """Write the study's plots, best params and summary into ``out_dir``; returns the summary."""
    complete = [
        (t.number, float(t.value))
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        if t.value is not None
    ]
    if not complete:
        raise ReportError(f"study {study.study_name!r} has no complete trial to report on")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    maximize = study.direction == optuna.study.StudyDirection.MAXIMIZE
    numbers, values = (np.array(column) for column in zip(*complete, strict=True))
    _plot_convergence(numbers, values, maximize, out_dir / CONVERGENCE_PNG)

    best = study.best_trial
    missing = [name for name in TUNABLE_NAMES if name not in best.params]
    if missing:
        raise ReportError(f"best trial {best.number} lacks tunable parameter(s): {', '.join(missing)}")
    best_theta = {name: float(best.params[name]) for name in TUNABLE_NAMES}
    dump_params(
        base_params.with_theta(best_theta),
        out_dir / BEST_PARAMS_TOML,
        header=f"Tuned by study {study.study_name}, trial {best.number}, score {best.value}",
    )

    seed = study.user_attrs.get("seed")
    summary: dict[str, Any] = {
        "study": study.study_name,
        "direction": "maximize" if maximize else "minimize",
        "n_trials": len(study.get_trials(deepcopy=False)),
        "n_complete": len(complete),
        "seed": seed,
        "best_trial": best.number,
        "best_score": best.value,
        "best_theta": best_theta,
        "best_params_file": BEST_PARAMS_TOML,
        "convergence_figure": CONVERGENCE_PNG,
        "sensitivity": _sensitivity_section(study, seed if isinstance(seed, int) else 0, out_dir / SENSITIVITY_PNG),
        "score_terms": terms_summary(study),
    }
    (out_dir / SUMMARY_JSON).write_text(json.dumps(summary, indent=2) + "\n")
    return summary
