"""The tuner's public API for reading a study from the layers above it (``navstack eval --study``).

A study's storage and the study report (:func:`services.tuner.report.write_study_report`: its
figures, best params and summary, with eq. 19's score terms of the baseline and best trials).
How the tuner stores them (storage URLs, user attribute names) stays inside the tuner.
"""

from __future__ import annotations

import optuna

from services.tuner.farm import FarmError
from services.tuner.report import ReportError, write_study_report
from services.tuner.tuner import open_storage

__all__ = [
    "FarmError",
    "ReportError",
    "load_study",
    "study_names",
    "write_study_report",
]


def study_names(storage: str) -> set[str]:
    """The names of the studies in ``storage`` (a URL); a :class:`FarmError` when it cannot be opened."""
    return {s.study_name for s in open_storage(storage).get_all_studies()}


def load_study(study: str, storage: str) -> optuna.Study:
    """The study ``study`` in ``storage``, with Optuna's own logging at warnings only."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna.load_study(study_name=study, storage=open_storage(storage))
