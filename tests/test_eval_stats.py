"""Intervals of ``navstack eval`` against scipy.stats, episode pairing, the claims' verdicts and
the report's Table I with a clutter column."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from scipy import stats as scipy_stats

from navstack.eval_report import clutter_targets, interval_tables, table_one
from navstack.eval_stats import (
    bootstrap_interval,
    paired_difference,
    statistics,
    wilson_interval,
)


@pytest.mark.parametrize(("k", "n"), [(0, 1), (0, 7), (3, 7), (7, 7), (1, 30), (45, 50), (90, 100), (500, 1000)])
def test_wilson_matches_scipy(k: int, n: int) -> None:
    reference = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((reference.low, reference.high), abs=1e-12)
    reference = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.8, method="wilson")
    assert wilson_interval(k, n, 0.8) == pytest.approx((reference.low, reference.high), abs=1e-12)
    with pytest.raises(ValueError):
        wilson_interval(n + 1, n)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bootstrap_matches_scipy_percentile(seed: int) -> None:
    values = np.random.default_rng(seed).normal(0.4, 1.3, 40)
    ours = bootstrap_interval(values, n_resamples=40_000, seed=seed)
    reference = scipy_stats.bootstrap(
        (values,), np.mean, n_resamples=40_000, method="percentile", random_state=seed + 100
    ).confidence_interval
    spread = float(np.std(values) / np.sqrt(values.size))  # the mean's standard error
    # two independent Monte Carlo draws of the same quantiles: agree to a few percent of the standard error
    assert ours == pytest.approx((reference.low, reference.high), abs=0.05 * spread)
    # the same seed gives the same interval: reports are reproducible
    assert bootstrap_interval(values, seed=seed) == bootstrap_interval(values, seed=seed)


def test_stratified_bootstrap_matches_scipy_with_independent_samples() -> None:
    rng = np.random.default_rng(5)
    a, b = rng.normal(1.0, 0.5, 12), rng.normal(-2.0, 2.0, 30)
    values = np.concatenate([a, b])
    strata = ["E1"] * a.size + ["E2"] * b.size
    ours = bootstrap_interval(values, strata, n_resamples=40_000, seed=5)
    # scipy resamples each sample on its own when they are not paired: the per-world resampling of E_avg
    reference = scipy_stats.bootstrap(
        (a, b),
        lambda x, y, axis=-1: (np.mean(x, axis=axis) + np.mean(y, axis=axis)) / 2.0,
        paired=False,
        n_resamples=40_000,
        method="percentile",
        random_state=7,
    ).confidence_interval
    spread = float(np.sqrt(np.var(a) / a.size + np.var(b) / b.size) / 2.0)
    assert ours == pytest.approx((reference.low, reference.high), abs=0.05 * spread)
    centre = (a.mean() + b.mean()) / 2.0
    assert ours[0] < centre < ours[1]
    assert bootstrap_interval([2.0, 2.0, 2.0]) == (2.0, 2.0)


def _episode(name: str, world: str, task: str, seed: int, **fields: Any) -> dict[str, Any]:
    record = {
        "params_set": name,
        "world": world,
        "task": task,
        "seed": seed,
        "plant": "nominal",
        "ran": True,
        "success": True,
        "collision": False,
        "timed_out": False,
        "path_length_m": 10.0,
        "time_to_goal_s": 20.0,
        "mpc_solve_ms_mean": 5.0,
        "clutter_metric": None,
    }
    return record | fields


def test_pairs_are_the_same_episode_and_ttg_pairs_only_successes() -> None:
    records = [
        _episode("a", "E1", "t", 0, time_to_goal_s=20.0),
        _episode("b", "E1", "t", 0, time_to_goal_s=18.0),
        _episode("a", "E1", "t", 1, time_to_goal_s=21.0),
        _episode("b", "E1", "t", 1, success=False, time_to_goal_s=None),  # no TTG pair; an SR pair
        _episode("a", "E1", "u", 0, ran=False, success=False, mpc_solve_ms_mean=None),  # the farm failed it
        _episode("b", "E1", "u", 0, mpc_solve_ms_mean=4.0),
        _episode("b", "E1", "v", 0),  # no twin: not paired
    ]
    ttg = paired_difference(records, "a", "b", "time_to_goal_s", [("E1", "nominal")])
    assert (ttg.n, ttg.mean, ttg.interval) == (1, -2.0, (-2.0, -2.0))  # only t/0: both succeeded
    sr = paired_difference(records, "a", "b", "success", [("E1", "nominal")])
    assert (sr.n, sr.mean) == (3, pytest.approx(0.0))  # +0, -1, +1
    tsm = paired_difference(records, "a", "b", "mpc_solve_ms_mean", [("E1", "nominal")])
    assert (tsm.n, tsm.mean) == (2, 0.0)  # t/0 and t/1; u/0 did not run for a
    # one pair 2 s faster: a zero-width interval, but too few pairs for a verdict
    assert ttg.verdict == "not shown" and ttg.as_dict()["reason"] == "1 pairs, fewer than 5"
    many = [_episode(n, "E1", "t", seed, time_to_goal_s=20.0 - 2.0 * (n == "b")) for seed in range(5) for n in "ab"]
    five = paired_difference(many, "a", "b", "time_to_goal_s", [("E1", "nominal")])
    assert (five.n, five.interval, five.verdict) == (5, (-2.0, -2.0), "held")


def _results(gain: float, clutter_gain: float, n: int = 12) -> dict[str, Any]:
    """Two sets on E1, E3 and clutter, b faster than a by ``gain`` seconds (with noise)."""
    rng = np.random.default_rng(0)
    episodes = []
    for world in ("E1", "E3"):
        for seed in range(n):
            base = 20.0 + rng.normal(0.0, 1.0)
            noise = rng.normal(0.0, 0.3)
            episodes.append(_episode("a", world, "t", seed, time_to_goal_s=base))
            episodes.append(_episode("b", world, "t", seed, time_to_goal_s=base - gain + noise))
    for seed in range(n):
        metric = 0.3 + rng.normal(0.0, 0.01)
        a_ok = seed % 3 != 0  # a fails a third of the clutter worlds, b none
        episodes.append(_episode("a", "clutter", f"clutter-{seed}", 0, success=a_ok, clutter_metric=metric * a_ok))
        episodes.append(_episode("b", "clutter", f"clutter-{seed}", 0, clutter_metric=metric + clutter_gain))
    table = {}
    for name in ("a", "b"):
        rows = {}
        for world in ("E1", "E3", "clutter"):
            mine = [e for e in episodes if e["params_set"] == name and e["world"] == world]
            rows[world] = {
                "success_rate": np.mean([e["success"] for e in mine]),
                "path_length_m": 10.0,
                "mpc_solve_ms_mean": 5.0,
                "time_to_goal_s": np.mean([e["time_to_goal_s"] for e in mine]),
                "collisions": 0,
            }
        rows["overall"] = {m: np.mean([rows[w][m] for w in ("E1", "E3")]) for m in rows["E1"]}
        table[name] = rows
    safety = {
        name: {
            "clutter": {
                "clutter_metric": np.mean(
                    [e["clutter_metric"] for e in episodes if e["task"] != "t" and e["params_set"] == name]
                )
            }
        }
        for name in ("a", "b")
    }
    results = {
        "params_sets": table,
        "safety": safety,
        "episodes": episodes,
        "config": {"worlds": ["E1", "E3", "clutter"], "families": ["clutter"]},
    }
    results["statistics"] = statistics(results)
    return results


def test_claims_hold_when_the_interval_excludes_zero_and_not_otherwise() -> None:
    results = _results(gain=1.0, clutter_gain=0.02)
    stats = results["statistics"]
    claims = {c["claim"]: c for c in stats["claims"]}
    ttg = claims["b has a shorter time to goal than a"]
    assert ttg["verdict"] == "held" and ttg["column"] == "avg"
    assert "TTG on E1, E3 (24 pairs, both succeeded)" in ttg["sentence"]
    assert claims["b has a shorter path than a"]["verdict"] == "not shown"  # identical paths
    assert claims["b has a higher success rate than a"]["verdict"] == "not shown"  # E1 and E3: all succeed
    clutter = claims["the gains of b carry over to clutter, worlds never tuned on"]
    assert clutter["verdict"] == "held" and "SR, clutter metric" in clutter["sentence"]
    assert claims["the gains of b carry over to E3, a world never tuned on"]["verdict"] == "held"
    assert stats["success"]["a"]["clutter"]["successes"] == 8 and stats["success"]["b"]["clutter"]["episodes"] == 12
    # b slower: the TTG claim is contradicted, and E3 no longer carries a gain
    slower = _results(gain=-1.0, clutter_gain=0.0)["statistics"]
    claims = {c["claim"]: c for c in slower["claims"]}
    assert claims["b has a shorter time to goal than a"]["verdict"] == "contradicted"
    assert claims["the gains of b carry over to E3, a world never tuned on"]["verdict"] == "contradicted"
    assert claims["the gains of b carry over to clutter, worlds never tuned on"]["verdict"] == "held"  # SR still


def test_table_one_has_the_clutter_columns_and_the_targets_count_real_gains() -> None:
    results = _results(gain=1.0, clutter_gain=0.02)
    lines = table_one(results).splitlines()
    assert lines[0].split(" | ")[-3:] == ["clutter SR", "clutter metric", "clutter collisions |"]
    assert "| a |" in lines[2] and lines[2].split(" | ")[-3] == "66.7%"
    assert lines[-1].startswith("| change b vs a (%; collisions: count) |")
    assert lines[-1].split(" | ")[-3] == "+50.0" and lines[-1].split(" | ")[-1] == "+0 |"
    assert "E1 PL" in lines[0] and "clutter PL" not in lines[0]
    tables = "\n".join(interval_tables(results))
    assert "| b | 12/12 (100.0%, [75.8, 100.0]) |" in tables
    targets = clutter_targets(results)
    assert targets[0].endswith(": met") and targets[1].endswith(": met")
    assert "clutter SR (held), clutter metric (held), avg TTG (held), avg TSM (not shown): 3, met" in targets[2]
