"""What the score could see: eq. 19's terms on a study's scenarios, which of them sit at their
bound, and how far a trial is from the best score the train set allows.

A reached scenario scores ``J_s = 0.35 + 0.2 eta + 0.15 s + 0.2 O + 0.1 tau`` (each term in
[0, 1]), so the bound of a trial is 1.0: every scenario reached with every term at 1 (``tau = 1``:
the goal reached within T_ref). A trial's *gap* ``1 - J`` splits exactly into what its failures
cost (``sum_failed w_s (1 - J_s)``) and what each term costs on the reached scenarios
(``sum_reached w_s c_t (1 - t)``, ``c_t`` the term's weight), all over ``sum w_s``. A term whose
cost is 0 for theta_0 and for the best trial alike (it is at its bound on every scenario) gives
the tuning nothing to improve; ``at_bound`` is the share of the reached scenarios where it is.

:func:`terms_summary` reads the job records of the study's trials (``job:<world>/<task>``:
``score``, ``branch`` and the terms; ``tau_paper``, tau with the paper's T_ref, where the tuner
stored it) and the scenario weights (study attribute ``weights``; equal weights for a study
that predates it).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import optuna

from services.tuner.attrs import JOB_ATTR_PREFIX, T_REF_ATTR, WEIGHTS_ATTR
from services.tuner.space import BASELINE_ATTR
from shared.worlds.clutter import parse_world_name

TERMS = ("eta", "smoothness", "obstacle", "tau")
TERM_WEIGHTS = {"eta": 0.2, "smoothness": 0.15, "obstacle": 0.2, "tau": 0.1}  # eq. 19, reached branch
AT_BOUND = 1.0 - 1e-9  # a term at least this is at its bound (min(1, ...) clipped, or exactly 1)


@dataclass(frozen=True)
class Job:
    """One scored scenario of a trial."""

    scenario: str
    weight: float
    score: float
    reached: bool
    terms: dict[str, float]
    tau_paper: float | None  # tau with the paper's T_ref (None: not recorded)

    @property
    def group(self) -> str:
        """The part of the train set it belongs to: its world, the clutter-train worlds as one."""
        world = self.scenario.split("/", 1)[0]
        return "clutter-train" if parse_world_name(world) is not None else world


def scored_jobs(trial: optuna.trial.FrozenTrial, weights: dict[str, float]) -> list[Job]:
    """The scored scenarios of ``trial`` (records without a score or its terms, e.g. discarded
    ones, skipped)."""
    records = {
        key[len(JOB_ATTR_PREFIX) :]: value
        for key, value in trial.user_attrs.items()
        if key.startswith(JOB_ATTR_PREFIX) and isinstance(value, dict) and {"score", "branch", *TERMS} <= set(value)
    }
    jobs = []
    for scenario, record in sorted(records.items()):
        reached = record.get("branch") == "reached"
        tau_paper = record.get("tau_paper")
        jobs.append(
            Job(
                scenario,
                float(weights.get(scenario, 1.0)),
                float(record["score"]),
                reached,
                {t: float(record[t]) for t in TERMS},
                float(tau_paper) if tau_paper is not None else None,
            )
        )
    return jobs


def _share(flags: Sequence[bool]) -> float | None:
    return sum(flags) / len(flags) if flags else None


def at_bound(jobs: Sequence[Job]) -> dict[str, float | None]:
    """Per term (and ``tau_paper``), the share of the reached scenarios where it is at its bound."""
    reached = [j for j in jobs if j.reached]
    out: dict[str, float | None] = {t: _share([j.terms[t] >= AT_BOUND for j in reached]) for t in TERMS}
    papers = [j.tau_paper for j in reached if j.tau_paper is not None]
    out["tau_paper"] = _share([t >= AT_BOUND for t in papers])
    return out


def headroom(jobs: Sequence[Job]) -> dict[str, Any]:
    """The weighted score J, its gap to the bound 1.0 and the gap's exact split (module docstring)."""
    total = sum(j.weight for j in jobs)
    if not jobs or total <= 0.0:
        return {"score": None, "gap": None, "split": {}}
    split = {"failures": sum(j.weight * (1.0 - j.score) for j in jobs if not j.reached) / total}
    for t in TERMS:
        split[t] = sum(j.weight * TERM_WEIGHTS[t] * (1.0 - j.terms[t]) for j in jobs if j.reached) / total
    score = sum(j.weight * j.score for j in jobs) / total
    return {"score": score, "gap": 1.0 - score, "split": split}


def trial_summary(trial: optuna.trial.FrozenTrial, weights: dict[str, float]) -> dict[str, Any]:
    """A trial's terms: success share, mean terms of its reached scenarios, at-bound shares, the
    headroom, and per part of the train set (E1, E2, clutter-train) its score and successes."""
    jobs = scored_jobs(trial, weights)
    reached = [j for j in jobs if j.reached]
    groups: dict[str, list[Job]] = {}
    for job in jobs:
        groups.setdefault(job.group, []).append(job)
    return {
        "number": trial.number,
        "value": trial.value,
        "scenarios": len(jobs),
        "reached": len(reached),
        "mean_reached": {t: sum(j.terms[t] for j in reached) / len(reached) if reached else None for t in TERMS},
        "at_bound": at_bound(jobs),
        "headroom": headroom(jobs),
        "groups": {
            name: {"scenarios": len(g), "reached": sum(j.reached for j in g), "score": headroom(g)["score"]}
            for name, g in groups.items()
        },
    }


def terms_summary(study: optuna.Study) -> dict[str, Any] | None:
    """The baseline (theta_0) and best trials' terms, and the at-bound shares over every complete
    trial's scenarios; None without a complete baseline trial."""
    complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
    baseline = next((t for t in complete if t.user_attrs.get(BASELINE_ATTR)), None)
    if baseline is None:
        return None
    stored = study.user_attrs.get(WEIGHTS_ATTR)
    weights = {str(k): float(v) for k, v in stored.items()} if isinstance(stored, dict) else {}
    every = [job for trial in complete for job in scored_jobs(trial, weights)]
    return {
        "t_ref": study.user_attrs.get(T_REF_ATTR, "paper"),
        "weights": "study" if weights else "equal (the study stored none)",
        "baseline": trial_summary(baseline, weights),
        "best": trial_summary(study.best_trial, weights),
        "study_at_bound": at_bound(every),
        "study_reached": sum(j.reached for j in every),
        "study_scenarios": len(every),
    }
