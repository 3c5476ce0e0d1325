"""Statistics of ``navstack eval``: which differences between two params sets are real.

* Success rates get Wilson score intervals (:func:`wilson_interval`; no continuity correction,
  as ``scipy.stats.binomtest(k, n).proportion_ci(method="wilson")``).
* Differences of means are paired by episode: the two sets ran the same (world, task, seed,
  plant), so each pair's difference ``second - first`` removes what the task itself costs. Their
  mean gets a percentile bootstrap interval (:func:`bootstrap_interval`, as
  ``scipy.stats.bootstrap(method="percentile")``) from a fixed RNG seed, so a report made twice
  from the same episodes gives the same intervals. Over several worlds (the paper's E_avg) the
  statistic is the mean over worlds of each world's mean difference, resampled within each world.
* Which episodes pair: success (and the clutter metric) over every episode, a set's episode the
  farm could not run counting as a failure; time to goal and path length over the episodes both
  sets finished successfully (a failure's path is not comparable); MPC solve time over the
  episodes both sets ran.

:func:`statistics` computes all of it from ``results.json``'s episodes; :func:`claims` states,
for each of the paper's claims (higher success rate, shorter time to goal, shorter path, lower
MPC solve time, gains that carry over to the worlds never tuned on), whether it held: *held*
when the difference points the claimed way and its interval excludes 0, *contradicted* when the
interval excludes 0 the other way, *not shown* otherwise, and with fewer than ``MIN_PAIRS`` pairs
(a held-out column with differences both ways is *mixed*).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np

from navstack.eval_plan import NOMINAL, PERTURBED

CONFIDENCE = 0.95
N_RESAMPLES = 10_000
BOOTSTRAP_SEED = 0  # the same intervals every time the report is made from the same episodes
MIN_PAIRS = 5  # fewer pairs have too few distinct resamples (3 pairs: 10) for a percentile interval to mean much
TRAIN_WORLDS = ("E1", "E2")  # the worlds the tuner's train sets draw on; every other column is held out
# metric -> (label, unit, lower is better, which pairs)
METRICS: dict[str, tuple[str, str, bool, str]] = {
    "success": ("SR", "pp", False, "all"),
    "time_to_goal_s": ("TTG", "s", True, "both succeeded"),
    "path_length_m": ("PL", "m", True, "both succeeded"),
    "mpc_solve_ms_mean": ("TSM", "ms", True, "both ran"),
    "clutter_metric": ("clutter metric", "", False, "all"),
}
WORLD_METRICS = ("success", "time_to_goal_s", "path_length_m", "mpc_solve_ms_mean")
FAMILY_METRICS = ("success", "clutter_metric", "time_to_goal_s")  # a family's column of Table I, and its speed


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a success rate ``successes / n``."""
    if n <= 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n and n > 0, got {successes}/{n}")
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    p = successes / n
    denominator = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denominator
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_interval(
    values: Sequence[float],
    strata: Sequence[str] | None = None,
    confidence: float = CONFIDENCE,
    n_resamples: int = N_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values``; with ``strata``, of the mean over
    strata of each stratum's mean, each stratum resampled on its own."""
    data = np.asarray(values, dtype=float)
    if data.size == 0:
        raise ValueError("bootstrap_interval needs at least one value")
    labels = np.asarray(strata if strata is not None else ["all"] * data.size)
    if labels.size != data.size:
        raise ValueError(f"{data.size} values but {labels.size} strata")
    rng = np.random.default_rng(seed)
    groups = [data[labels == name] for name in dict.fromkeys(labels.tolist())]
    means = np.zeros(n_resamples)
    for group in groups:
        picks = rng.integers(0, group.size, size=(n_resamples, group.size))
        means += group[picks].mean(axis=1)
    means /= len(groups)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.percentile(means, [100.0 * alpha, 100.0 * (1.0 - alpha)])
    return float(low), float(high)


# --- pairing the episodes ------------------------------------------------------------------------


def _key(record: dict[str, Any]) -> tuple[str, str, int, str]:
    return record["world"], record["task"], int(record["seed"]), record["plant"]


def _value(record: dict[str, Any], metric: str) -> float | None:
    if metric == "success":
        return float(bool(record["success"]))
    if metric == "clutter_metric":
        value = record.get("clutter_metric") if record["ran"] else 0.0
        return None if value is None else float(value)
    value = record.get(metric)
    return None if value is None or not math.isfinite(float(value)) else float(value)


def _pairs_wanted(a: dict[str, Any], b: dict[str, Any], which: str) -> bool:
    if which == "both succeeded":
        return bool(a["success"] and b["success"])
    if which == "both ran":
        return bool(a["ran"] and b["ran"])
    return True


@dataclass(frozen=True)
class Difference:
    """The paired difference ``second - first`` of one metric on a group of columns."""

    metric: str
    columns: tuple[str, ...]
    n: int  # pairs
    mean: float | None  # the statistic (mean over columns of each column's mean difference)
    interval: tuple[float, float] | None
    first_mean: float | None  # the same statistic of each set's own values over the pairs
    second_mean: float | None

    @property
    def verdict(self) -> str:
        """held / contradicted / not shown for the claim that the second set is better (not shown
        with fewer than MIN_PAIRS pairs, whatever the interval)."""
        if self.interval is None or self.n < MIN_PAIRS:
            return "not shown"
        lower_better = METRICS[self.metric][2]
        low, high = self.interval
        better, worse = (high < 0.0, low > 0.0) if lower_better else (low > 0.0, high < 0.0)
        return "held" if better else "contradicted" if worse else "not shown"

    def as_dict(self) -> dict[str, Any]:
        return {
            "metric": self.metric,
            "columns": list(self.columns),
            "pairs": self.n,
            "mean_difference": self.mean,
            "interval": list(self.interval) if self.interval else None,
            "first_mean": self.first_mean,
            "second_mean": self.second_mean,
            "verdict": self.verdict,
            "reason": self.reason,
        }

    @property
    def reason(self) -> str:
        """Why the verdict is what it is, in a few words."""
        if self.n == 0:
            return "no paired episodes"
        if self.n < MIN_PAIRS:
            return f"{self.n} pairs, fewer than {MIN_PAIRS}"
        return "the interval excludes 0" if self.verdict != "not shown" else "the interval includes 0"


def paired_difference(
    records: Sequence[dict[str, Any]], first: str, second: str, metric: str, columns: Sequence[tuple[str, str]]
) -> Difference:
    """``second - first`` of ``metric`` over the paired episodes of ``columns`` ((world, plant) pairs)."""
    which = METRICS[metric][3]
    by_set: dict[str, dict[tuple[str, str, int, str], dict[str, Any]]] = {first: {}, second: {}}
    wanted = set(columns)
    for r in records:
        if r["params_set"] in by_set and (r["world"], r["plant"]) in wanted:
            by_set[r["params_set"]][_key(r)] = r
    diffs, strata, firsts, seconds = [], [], [], []
    for key, a in sorted(by_set[first].items()):
        b = by_set[second].get(key)
        if b is None or not _pairs_wanted(a, b, which):
            continue
        x, y = _value(a, metric), _value(b, metric)
        if x is None or y is None:
            continue
        diffs.append(y - x)
        firsts.append(x)
        seconds.append(y)
        strata.append(f"{key[0]}/{key[3]}")
    names = tuple(f"{w}{'' if p == NOMINAL else ' ' + p}" for w, p in columns)
    if not diffs:
        return Difference(metric, names, 0, None, None, None, None)

    def stratified_mean(values: Sequence[float]) -> float:
        groups: dict[str, list[float]] = {}
        for stratum, v in zip(strata, values, strict=True):
            groups.setdefault(stratum, []).append(v)
        return float(np.mean([np.mean(g) for g in groups.values()]))

    return Difference(
        metric,
        names,
        len(diffs),
        stratified_mean(diffs),
        bootstrap_interval(diffs, strata),
        stratified_mean(firsts),
        stratified_mean(seconds),
    )


def success_counts(records: Sequence[dict[str, Any]], name: str, world: str, plant: str) -> dict[str, Any] | None:
    """k/n of one set on one column, with its Wilson interval (None without episodes)."""
    mine = [r for r in records if r["params_set"] == name and r["world"] == world and r["plant"] == plant]
    if not mine:
        return None
    k = sum(bool(r["success"]) for r in mine)
    return {"successes": k, "episodes": len(mine), "rate": k / len(mine), "wilson": list(wilson_interval(k, len(mine)))}


# --- the whole evaluation ------------------------------------------------------------------------


def _columns(results: dict[str, Any]) -> tuple[list[str], list[str]]:
    """(single worlds, families) of the evaluation, in order."""
    config = results["config"]
    families = list(config.get("families", []))
    return [w for w in config["worlds"] if w not in families], families


def statistics(results: dict[str, Any]) -> dict[str, Any]:
    """``results.json``'s ``statistics``: success counts with Wilson intervals per set and column,
    and the paired differences of the second set against the first per column and over the single
    worlds (E_avg), with bootstrap intervals; empty differences with fewer than two sets."""
    records = results["episodes"]
    sets = list(results["params_sets"])
    singles, families = _columns(results)
    perturbed = results.get("perturbed")
    columns = [(w, NOMINAL) for w in (*singles, *families)]
    if perturbed:
        columns.append((perturbed["world"], PERTURBED))
    label = {c: f"{c[0]}{'' if c[1] == NOMINAL else ' ' + c[1]}" for c in columns}
    out: dict[str, Any] = {
        "confidence": CONFIDENCE,
        "bootstrap": {"method": "percentile, paired by episode", "resamples": N_RESAMPLES, "seed": BOOTSTRAP_SEED},
        "success": {name: {label[c]: success_counts(records, name, c[0], c[1]) for c in columns} for name in sets},
        "differences": {},
    }
    if len(sets) < 2:
        return out
    first, second = sets[:2]
    groups: dict[str, list[tuple[str, str]]] = {label[c]: [c] for c in columns}
    if len(singles) > 1:
        groups["avg"] = [(w, NOMINAL) for w in singles]
    for group, cols in groups.items():
        metrics = FAMILY_METRICS if cols[0][0] in families else WORLD_METRICS
        out["differences"][group] = {m: paired_difference(records, first, second, m, cols).as_dict() for m in metrics}
    perturbed_label = label[(perturbed["world"], PERTURBED)] if perturbed else None
    out["claims"] = claims(out, first, second, singles, families, perturbed_label)
    return out


def _signed(value: float, metric: str) -> str:
    unit = METRICS[metric][1]
    if metric == "success":
        return f"{100.0 * value:+.1f} pp"
    return f"{value:+.3f}{' ' + unit if unit else ''}" if metric == "clutter_metric" else f"{value:+.2f} {unit}"


def _interval_text(d: dict[str, Any]) -> str:
    low, high = d["interval"]
    return f"[{_signed(low, d['metric'])}, {_signed(high, d['metric'])}]"


def _level(value: float | None, metric: str) -> str:
    if value is None:
        return "-"
    if metric == "success":
        return f"{100.0 * value:.1f}%"
    return f"{value:.3f}" if metric == "clutter_metric" else f"{value:.2f} {METRICS[metric][1]}"


def difference_sentence(d: dict[str, Any], first: str, second: str) -> str:
    """One difference in words: the two levels over the pairs, the difference and its interval."""
    label, _, lower, which = METRICS[d["metric"]]
    where = ", ".join(d["columns"])
    if d["pairs"] == 0:
        return f"{label} on {where}: no paired episodes ({which})."
    pct = int(round(100 * CONFIDENCE))
    return (
        f"{label} on {where} ({d['pairs']} pairs, {which}): {second} {_level(d['second_mean'], d['metric'])} vs "
        f"{first} {_level(d['first_mean'], d['metric'])}, difference {_signed(d['mean_difference'], d['metric'])}, "
        f"{pct}% interval {_interval_text(d)}"
    )


CLAIMS = (
    ("success", "a higher success rate"),
    ("time_to_goal_s", "a shorter time to goal"),
    ("path_length_m", "a shorter path"),
    ("mpc_solve_ms_mean", "a lower MPC solve time"),
)
VERDICT_WORDS = {
    "held": "held",
    "contradicted": "did not hold, the other way",
    "not shown": "not shown",
}


def claims(
    stats: dict[str, Any],
    first: str,
    second: str,
    singles: Sequence[str],
    families: Sequence[str],
    perturbed: str | None,
) -> list[dict[str, Any]]:
    """The paper's claims for ``second`` against ``first``, each with its verdict and sentence.

    The first four are judged on E_avg over the single worlds ("avg"; the one world when there is
    one); the fifth on each column the tuner never trained on (every single world but E1 and E2,
    every family, the perturbed plant): it held on a column when the second set is better there on
    at least one metric with the interval excluding 0 and worse on none (mixed: better on some,
    worse on others).
    """
    diffs = stats["differences"]
    main = "avg" if "avg" in diffs else (singles[0] if singles else None)
    out = []
    if main is not None:
        for metric, words in CLAIMS:
            d = diffs[main][metric]
            out.append(
                {
                    "claim": f"{second} has {words} than {first}",
                    "metric": metric,
                    "column": main,
                    "verdict": d["verdict"],
                    "sentence": f"{second} has {words} than {first}: {VERDICT_WORDS[d['verdict']]} ({d['reason']}). "
                    + difference_sentence(d, first, second)
                    + ".",
                }
            )
    held_out = [(w, f"{w}, a world never tuned on") for w in singles if w not in TRAIN_WORLDS]
    held_out += [(f, f"{f}, worlds never tuned on") for f in families]
    if perturbed:
        held_out.append((perturbed, f"{perturbed.split()[0]} under the perturbed plant, never tuned on"))
    for column, where in held_out:
        ds = [d for d in diffs[column].values() if d["pairs"]]
        better = ", ".join(METRICS[d["metric"]][0] for d in ds if d["verdict"] == "held")
        worse = ", ".join(METRICS[d["metric"]][0] for d in ds if d["verdict"] == "contradicted")
        verdict = "mixed" if better and worse else "held" if better else "contradicted" if worse else "not shown"
        detail = "; ".join(difference_sentence(d, first, second) for d in ds) or "no paired episodes"
        summary = {
            "held": f"held ({better} better with the interval excluding 0, nothing worse)",
            "mixed": f"mixed ({better} better, {worse} worse, each with the interval excluding 0)",
            "contradicted": f"did not hold ({worse} worse with the interval excluding 0, nothing better)",
            "not shown": f"not shown (no difference over {MIN_PAIRS} or more pairs with an interval that excludes 0)",
        }[verdict]
        out.append(
            {
                "claim": f"the gains of {second} carry over to {where}",
                "metric": None,
                "column": column,
                "verdict": verdict,
                "sentence": f"The gains of {second} carry over to {where}: {summary}. {detail}.",
            }
        )
    return out
