"""The tuner's public API for reading a study from the layers above it (``navstack eval --study``).

A study's storage, its baseline trial, every trial's job records (one per scored scenario) and
the study report (:func:`services.tuner.report.write_study_report`). How the tuner stores them
(storage URLs, user attribute names) stays inside the tuner.
"""

from __future__ import annotations

from typing import Any

import optuna

from services.tuner.farm import FarmError
from services.tuner.report import ReportError, write_study_report
from services.tuner.space import BASELINE_ATTR
from services.tuner.tuner import JOB_ATTR_PREFIX, open_storage

__all__ = [
    "FarmError",
    "ReportError",
    "baseline_trial",
    "load_study",
    "study_names",
    "trial_jobs",
    "write_study_report",
]


def study_names(storage: str) -> set[str]:
    """The names of the studies in ``storage`` (a URL); a :class:`FarmError` when it cannot be opened."""
    return {s.study_name for s in open_storage(storage).get_all_studies()}


def load_study(study: str, storage: str) -> optuna.Study:
    """The study ``study`` in ``storage``, with Optuna's own logging at warnings only."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.load_study(study_name=study, storage=open_storage(storage))


def baseline_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    """The trial of the enqueued hand-tuned theta_0 once it has a value, else None."""
    return next((t for t in study.trials if t.user_attrs.get(BASELINE_ATTR) and t.value is not None), None)


def trial_jobs(trial: optuna.trial.FrozenTrial) -> list[dict[str, Any]]:
    """Every job record of a trial (one per scenario it was scored on: eq. 19's terms and score)."""
    return [v for k, v in trial.user_attrs.items() if k.startswith(JOB_ATTR_PREFIX)]
