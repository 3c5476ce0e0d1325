"""Re-run checks of the tuning farm: does a second worker reproduce a job's episode?

A lock-step episode is a pure function of (world, task, seed, params, code), so an honest worker
on the same machine reproduces another's episode exactly, and on another machine up to the
rounding of its CPU (issue #13). The tuner re-runs some jobs on a different worker and compares
the two *fingerprints*; a third worker breaks a disagreement, and the worker that the other two
contradict is the liar.

A fingerprint holds the episode's outcome, the scored quantities, the sim's
``trajectory_digest``, and the digests (:func:`shared.digest.series_digest`) of the command series
and the per-scan clearances that the tuner computes over the arrays it scores:

* same host: every field must be equal, numbers to the digests' 1e-9 (two slots of one host have
  given path lengths 4e-14 apart for the same episode, with equal digests);
* different hosts: the outcome (success, collision, goals reached) must be equal and the
  scenario scores within ``tolerance`` (the metrics differ in the last digits across CPUs).
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from shared.digest import DIGEST_DECIMALS, series_digest
from shared.schemas.messages import EpisodeResult

DEFAULT_VERIFY_FRACTION = 0.1  # share of jobs re-run on another worker (the best trial's always are)
DEFAULT_SCORE_TOLERANCE = 0.02  # |J_a - J_b| allowed between workers on different hosts
OUTCOME_FIELDS = ("success", "collision", "goals_reached")


def fingerprint(result: EpisodeResult) -> dict[str, Any]:
    """What must repeat when the episode runs again (wall-clock figures and the sim's episode
    counter excluded); JSON-ready, stored with the job's record."""
    return {
        "success": result.success,
        "collision": result.collision,
        "goals_reached": result.goals_reached,
        "time_to_goal_s": result.time_to_goal_s,
        "path_length_m": result.path_length_m,
        "elapsed_s": result.elapsed_s,
        "d_remaining": result.d_remaining,
        "trajectory_digest": result.trajectory_digest,
        "command_digest": series_digest(result.commands),  # the sim's definition, over what is scored
        "scan_digest": series_digest(result.scan_min_distances),
    }


def disagreement(a: dict[str, Any], b: dict[str, Any], tolerance: float) -> str | None:
    """Why two job records (``score``, ``host``, ``fingerprint``) do not describe the same
    episode, or None when they do."""
    fa, fb = a["fingerprint"], b["fingerprint"]
    if a.get("host") and a.get("host") == b.get("host"):
        for name in sorted(set(fa) | set(fb)):
            if not _equal(fa.get(name), fb.get(name)):
                return f"{name} {fa.get(name)!r} vs {fb.get(name)!r}"
        return None
    for name in OUTCOME_FIELDS:
        if fa.get(name) != fb.get(name):
            return f"{name} {fa.get(name)!r} vs {fb.get(name)!r}"
    if abs(float(a["score"]) - float(b["score"])) > tolerance:
        return f"score {a['score']:.6f} vs {b['score']:.6f} (tolerance {tolerance:g} across hosts)"
    return None


def _equal(a: Any, b: Any) -> bool:
    """Equal, and for two floats: equal when rounded as the digests round (``DIGEST_DECIMALS``)."""
    if isinstance(a, float) and isinstance(b, float):
        return round(a, DIGEST_DECIMALS) == round(b, DIGEST_DECIMALS)
    return bool(a == b)


@dataclass(frozen=True)
class Verdict:
    """The outcome of comparing the runs of one job: ``agreed`` (the runs that agree, first
    kept), the index of a ``liar``, or a ``conflict`` that no majority settles."""

    agreed: bool = False
    liar: int | None = None
    conflict: str = ""
    reason: str = ""  # the disagreement that led to the verdict


def judge(records: Sequence[dict[str, Any]], tolerance: float) -> Verdict:
    """Two runs: they agree, or a third is needed (an empty verdict). Three: the one the other
    two contradict is the liar; three mutually different runs are a conflict."""
    if len(records) < 2:
        raise ValueError("judge needs at least two runs")
    first = disagreement(records[0], records[1], tolerance)
    if first is None:
        return Verdict(agreed=True)
    if len(records) == 2:
        return Verdict(reason=first)
    with_first = disagreement(records[2], records[0], tolerance) is None
    with_second = disagreement(records[2], records[1], tolerance) is None
    if with_first:
        return Verdict(liar=1, reason=first)
    if with_second:
        return Verdict(liar=0, reason=first)
    return Verdict(conflict=f"three workers disagree ({first})", reason=first)


def chosen_for_check(seed: int, trial: int, scenario: str, fraction: float) -> bool:
    """Whether a job is re-run on another worker: a draw fixed by (seed, trial, scenario), so a
    resumed study checks the same jobs. A check is the same job as the first run, so a worker
    cannot tell which of its jobs is a check."""
    return random.Random(f"{seed}/{trial}/{scenario}").random() < fraction
