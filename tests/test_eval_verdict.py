"""The report's verdict sentences name the tasks behind a loss, from the episodes alone."""

from __future__ import annotations

from typing import Any

import pytest

from navstack.eval_report import verdict


def _cell(sr: float, pl: float) -> dict[str, float]:
    return {"success_rate": sr, "path_length_m": pl, "mpc_solve_ms_mean": 5.0, "time_to_goal_s": 10.0, "collisions": 0}


def _episode(name: str, task: str, plant: str, success: bool, collision: bool) -> dict[str, Any]:
    return {
        "params_set": name,
        "world": "E2",
        "task": task,
        "seed": 0,
        "plant": plant,
        "ran": True,
        "success": success,
        "collision": collision,
        "timed_out": False,
        "path_length_m": 5.0,
        "time_to_goal_s": 10.0 if success else None,
        "mpc_solve_ms_mean": 5.0,
    }


def test_the_perturbed_verdict_names_the_tasks_the_second_set_loses() -> None:
    results = {
        "params_sets": {
            "baseline": {"E2": _cell(1.0, 5.0), "overall": _cell(1.0, 5.0)},
            "tuned": {"E2": _cell(1.0, 4.0), "overall": _cell(1.0, 4.0)},
        },
        "perturbed": {
            "world": "E2",
            "params_sets": {"baseline": {"successes": 2, "episodes": 2}, "tuned": {"successes": 1, "episodes": 2}},
        },
        "episodes": [
            _episode("baseline", "a", "nominal", True, False),
            _episode("tuned", "a", "nominal", True, False),
            _episode("baseline", "a", "perturbed", True, False),
            _episode("tuned", "a", "perturbed", False, True),
            _episode("baseline", "b", "perturbed", True, False),
            _episode("tuned", "b", "perturbed", True, False),
        ],
    }
    sentences = verdict(results)
    assert "tuned does not beat baseline on avg SR: both 100.0%." in sentences
    assert not any("PL" in s for s in sentences)  # tuned's shorter paths are no loss
    assert sentences[-1] == (
        "tuned does not beat baseline under the perturbed plant on E2: 1/2 against 2/2 successes; "
        "tuned fails where baseline succeeds on E2/a seed 0 (collision)."
    )


def test_score_terms_show_saturation_and_theta0s_headroom() -> None:
    import optuna

    from navstack.eval_report import score_terms
    from services.tuner.space import BASELINE_ATTR
    from services.tuner.terms import terms_summary
    from services.tuner.tuner import JOB_ATTR_PREFIX, WEIGHTS_ATTR

    study = optuna.create_study(direction="maximize")  # in-memory storage: a real Optuna study
    study.set_user_attr("t_ref", "route")
    study.set_user_attr(WEIGHTS_ATTR, {"E1/a": 1.0, "E2/b": 1.0, "clutter-100/cross": 2.0})
    for baseline, smoothness, tau, clutter_reached in ((True, 0.8, 0.5, False), (False, 0.9, 0.6, True)):
        trial = study.ask()
        if baseline:
            trial.set_user_attr(BASELINE_ATTR, True)
        jobs = {}
        for scenario in ("E1/a", "E2/b"):
            terms = {"eta": 1.0, "smoothness": smoothness, "obstacle": 0.9, "tau": tau, "tau_paper": 1.0}
            score = 0.35 + 0.2 * 1.0 + 0.15 * smoothness + 0.2 * 0.9 + 0.1 * tau
            jobs[scenario] = terms | {"score": score, "branch": "reached"}
        if clutter_reached:
            jobs["clutter-100/cross"] = jobs["E1/a"]
        else:
            jobs["clutter-100/cross"] = {"eta": 0.5, "smoothness": 0.5, "obstacle": 0.5, "tau": 0.0}
            jobs["clutter-100/cross"] |= {"score": 0.3, "branch": "collision", "tau_paper": 0.0}
        for scenario, record in jobs.items():
            trial.set_user_attr(JOB_ATTR_PREFIX + scenario, record)
        value = (jobs["E1/a"]["score"] + jobs["E2/b"]["score"] + 2 * jobs["clutter-100/cross"]["score"]) / 4
        study.tell(trial, value)
    summary = terms_summary(study)
    assert summary is not None
    room = summary["baseline"]["headroom"]
    j_reached = 0.35 + 0.2 + 0.15 * 0.8 + 0.2 * 0.9 + 0.1 * 0.5
    assert room["score"] == pytest.approx((2 * j_reached + 2 * 0.3) / 4)
    # the gap splits exactly: the failure's 1 - J_s, and each term's weighted shortfall on the reached ones
    split = room["split"]
    assert split["failures"] == pytest.approx(2 * 0.7 / 4)
    assert split["smoothness"] == pytest.approx(2 * 0.15 * 0.2 / 4)
    assert split["tau"] == pytest.approx(2 * 0.1 * 0.5 / 4)
    assert split["eta"] == 0.0
    assert sum(split.values()) == pytest.approx(room["gap"])
    assert summary["baseline"]["groups"]["clutter-train"] == {"scenarios": 1, "reached": 0, "score": 0.3}
    assert summary["baseline"]["at_bound"]["eta"] == 1.0 and summary["baseline"]["at_bound"]["tau"] == 0.0
    assert summary["study_at_bound"]["tau_paper"] == 1.0  # the paper's tau saturates, the route's does not
    text = "\n".join(score_terms(summary))
    assert "| baseline (trial 0) | " in text and "| 2/3 | 1.0000 (100% at 1) | 0.8000 (0% at 1) |" in text
    assert "eta is at the bound on at least 95% of them" in text
    assert f"a gap of {room['gap']:.4f} = failures 0.3500 + eta 0.0000" in text
    assert "clutter-train 0.3000 (0/1 reached)" in text
    assert text.endswith("the best trial gains on tau (+0.1000), smoothness (+0.1000).")
