"""The report's verdict sentences name the tasks behind a loss, from the episodes alone."""

from __future__ import annotations

from typing import Any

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


def test_score_terms_compare_the_baseline_trial_with_the_best_and_name_a_saturated_term() -> None:
    import optuna

    from navstack.eval_report import score_terms
    from services.tuner.space import BASELINE_ATTR
    from services.tuner.tuner import JOB_ATTR_PREFIX

    study = optuna.create_study(direction="maximize")  # in-memory storage: a real Optuna study
    for baseline, smoothness, obstacle in ((True, 0.8, 0.9), (False, 0.9, 0.85)):
        trial = study.ask()
        if baseline:
            trial.set_user_attr(BASELINE_ATTR, True)
        for scenario in ("E1/a", "E2/b"):
            terms = {"eta": 0.9, "smoothness": smoothness, "obstacle": obstacle, "tau": 1.0}
            score = 0.35 + 0.2 * 0.9 + 0.15 * smoothness + 0.2 * obstacle + 0.1
            trial.set_user_attr(JOB_ATTR_PREFIX + scenario, terms | {"score": score})
        study.tell(trial, score)
    lines = score_terms(study)
    assert "| baseline (trial 0) | 0.9000 | 0.8000 | 0.9000 | 1.0000 |" in "\n".join(lines)
    assert lines[-1] == (
        "The best trial gains on smoothness (+0.1000); it gives up obstacle (-0.0500); tau (time) is 1.0 for both "
        "on every scenario, so the score could not tell the two apart on it."
    )
