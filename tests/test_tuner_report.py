"""Study report: figures, best params file loadable by load_params, summary.json."""

from __future__ import annotations

import json
from pathlib import Path

import optuna
import pytest

from services.tuner.report import (
    BEST_PARAMS_TOML,
    CONVERGENCE_PNG,
    SENSITIVITY_PNG,
    SUMMARY_JSON,
    ReportError,
    write_study_report,
)
from services.tuner.space import STUDY_DIRECTION, build_sampler, suggest_theta
from shared.params import TUNABLE_NAMES, StackParams, load_params

optuna.logging.set_verbosity(optuna.logging.WARNING)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _objective(trial: optuna.Trial) -> float:
    theta = suggest_theta(trial)
    return 1.0 - abs(theta["R_jerk"] - 1.0) - abs(theta["W_obs"] - 150.0) / 350.0


def _study(n_trials: int, storage: str | None = None) -> optuna.Study:
    study = optuna.create_study(
        study_name="report-test",
        storage=storage,
        direction=STUDY_DIRECTION,
        sampler=build_sampler(9, n_startup_trials=10),
    )
    study.set_user_attr("seed", 9)
    study.optimize(_objective, n_trials=n_trials)
    return study


def test_full_report_from_sqlite_study(tmp_path: Path) -> None:
    study = _study(25, storage=f"sqlite:///{tmp_path / 'study.db'}")
    failed = study.ask()
    suggest_theta(failed)
    study.tell(failed, state=optuna.trial.TrialState.FAIL)
    base = StackParams().model_copy(
        update={"planner": StackParams().planner.model_copy(update={"w_obs": 9.0})}
    )  # a non-default section that must survive into best_params.toml
    reloaded = optuna.load_study(study_name="report-test", storage=f"sqlite:///{tmp_path / 'study.db'}")
    out = tmp_path / "report"
    summary = write_study_report(reloaded, out, base)

    for name in (CONVERGENCE_PNG, SENSITIVITY_PNG):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    assert json.loads((out / SUMMARY_JSON).read_text()) == summary

    assert (summary["n_trials"], summary["n_complete"], summary["seed"]) == (26, 25, 9)
    assert summary["best_trial"] == study.best_trial.number
    assert summary["best_score"] == pytest.approx(study.best_value)
    assert summary["best_theta"] == {name: study.best_params[name] for name in TUNABLE_NAMES}
    sensitivity = summary["sensitivity"]
    assert sensitivity["status"] == "ok"
    for key in ("gp_inverse_length_scale", "fanova_importance"):
        assert list(sensitivity[key]) == list(TUNABLE_NAMES)
        assert sum(sensitivity[key].values()) == pytest.approx(1.0)

    tuned = load_params(out / BEST_PARAMS_TOML)
    assert tuned.mpc.theta() == pytest.approx(summary["best_theta"])
    assert tuned.planner.w_obs == 9.0
    assert tuned.grid == base.grid


def test_too_few_trials_still_draws_convergence(tmp_path: Path) -> None:
    (tmp_path / SENSITIVITY_PNG).write_bytes(b"stale")  # from an earlier report in the same folder
    summary = write_study_report(_study(5), tmp_path, StackParams())
    assert (tmp_path / CONVERGENCE_PNG).read_bytes()[:8] == PNG_MAGIC
    assert not (tmp_path / SENSITIVITY_PNG).exists()
    assert summary["sensitivity"]["status"] == "skipped"
    assert "needs at least 13 trials, got 5" in summary["sensitivity"]["reason"]
    assert load_params(tmp_path / BEST_PARAMS_TOML).mpc.theta() == pytest.approx(summary["best_theta"])


def test_study_without_complete_trials_is_an_error(tmp_path: Path) -> None:
    study = optuna.create_study(direction=STUDY_DIRECTION)
    with pytest.raises(ReportError, match="no complete trial"):
        write_study_report(study, tmp_path, StackParams())
