"""Where the tuner keeps things in an Optuna study: the names of its user attributes.

Kept apart from :mod:`services.tuner.tuner` so that the modules reading a study (the report, its
score terms) need not import the tuner itself.
"""

from __future__ import annotations

JOB_ATTR_PREFIX = "job:"  # trial attribute of one scored scenario: "job:<world>/<task>"
T_REF_ATTR = "t_ref"  # study attribute: the [score] t_ref the study scores with (absent: "paper")
WEIGHTS_ATTR = "weights"  # study attribute: {scenario: w_s of eq. 16}
