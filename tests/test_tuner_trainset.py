"""What a study tunes on: the train+clutter set, the refused held-out worlds and seeds, tau's
reference time from the sim's ground-truth route, and a study's time reference kept across resumes."""

from __future__ import annotations

import re

import optuna
import pytest

from services.tuner.farm import FarmError
from services.tuner.score import ScoreInputError, time_reference
from services.tuner.trainset import CLUTTER_TRAIN_SEEDS, HELD_OUT_WORLDS, TRAIN_SETS
from services.tuner.tuner import T_REF_ATTR, WEIGHTS_ATTR, prepare_study, suite_scenarios
from shared.params import ParamsError, StackParams, parse_params
from shared.worlds import clutter
from tests.conftest import successful_result

optuna.logging.set_verbosity(optuna.logging.WARNING)

ROUTE = parse_params({"score": {"t_ref": "route"}})


def test_train_clutter_is_the_tuning_tasks_plus_a_fixed_sample_of_clutter_train() -> None:
    scenarios = suite_scenarios(None, "train+clutter")
    tuning = [s.name for s in suite_scenarios(None, "train")]
    assert len(tuning) == 8
    assert [s.name for s in scenarios[:8]] == tuning
    seeds = [clutter.parse_world_name(s.world) for s in scenarios[8:]]
    assert seeds == list(range(100, 100 + CLUTTER_TRAIN_SEEDS))
    # the sample spans the difficulty range (from open fields to the narrowest gaps)
    densities = [clutter.seed_density(seed) for seed in seeds if seed is not None]
    span = clutter.DENSITY_MAX - clutter.DENSITY_MIN
    assert min(densities) < clutter.DENSITY_MIN + 0.2 * span and max(densities) > clutter.DENSITY_MAX - 0.2 * span
    # each part weighs half of eq. 16
    assert sum(s.weight for s in scenarios[:8]) == pytest.approx(1.0)
    assert sum(s.weight for s in scenarios[8:]) == pytest.approx(1.0)
    assert set(TRAIN_SETS) == {"train+clutter"}


@pytest.mark.parametrize(
    ("world", "suite", "message"),
    [
        ("clutter", "clutter", "clutter-0: the clutter evaluation seeds are never tuned on"),
        ("clutter", "all", "clutter-0: the clutter evaluation seeds are never tuned on"),
        ("clutter", "clutter:3", "clutter-0: the clutter evaluation seeds are never tuned on"),
        ("E3", "test", "E3 is held out of tuning"),
        ("E3", "smoke", "E3 is held out of tuning"),
        ("E1", "train+clutter", "train set 'train+clutter' spans its own worlds"),
        (None, "nothing", "no suite 'nothing'"),
    ],
)
def test_the_evaluation_seeds_and_the_held_out_world_never_enter_tuning(
    world: str | None, suite: str, message: str
) -> None:
    with pytest.raises(FarmError, match=re.escape(message)):
        suite_scenarios(world, suite)
    assert HELD_OUT_WORLDS == ("E3",)


def test_no_train_set_holds_an_evaluation_seed_or_the_held_out_world() -> None:
    for name in TRAIN_SETS:
        for s in suite_scenarios(None, name):
            assert not clutter.is_evaluation_world(s.world) and s.world not in HELD_OUT_WORLDS


def test_the_route_reference_is_the_sims_route_over_vx_max() -> None:
    result = successful_result("e1_straight", route_m=10.5)
    assert time_reference(result, "paper", 1.0) is None  # the score's d0 / 0.5 m/s
    assert time_reference(result, "route", 1.0) == pytest.approx(10.5)
    assert time_reference(result, "route", ROUTE.limits.vx_max / 2) == pytest.approx(21.0)
    with pytest.raises(ScoreInputError, match="no ground-truth route for E1/e1_straight"):
        time_reference(successful_result("e1_straight"), "route", 1.0)


def test_the_params_file_names_the_time_reference() -> None:
    assert StackParams().score.t_ref == "paper"
    assert ROUTE.score.t_ref == "route"
    with pytest.raises(ParamsError, match="score.t_ref"):
        parse_params({"score": {"t_ref": "fast"}})


def test_a_study_keeps_its_time_reference() -> None:
    storage = optuna.storages.InMemoryStorage()
    scenarios = suite_scenarios("E1", "smoke")
    theta = StackParams().mpc.theta()
    study = prepare_study(storage, "r", 0, "smoke", "E1", scenarios, theta, "route")
    assert study.user_attrs[T_REF_ATTR] == "route"
    assert study.user_attrs[WEIGHTS_ATTR] == {s.name: s.weight for s in scenarios}
    prepare_study(storage, "r", 0, "smoke", "E1", scenarios, theta, "route")  # resumes
    with pytest.raises(FarmError, match="was made with"):
        prepare_study(storage, "r", 0, "smoke", "E1", scenarios, theta, "paper")
    # a study made before the choice existed scored with the paper's reference
    old = optuna.create_study(study_name="old", storage=storage, direction="maximize")
    for key, value in {"seed": 0, "suite": "smoke", "world": "E1"}.items():
        old.set_user_attr(key, value)
    prepare_study(storage, "old", 0, "smoke", "E1", scenarios, theta)
    with pytest.raises(FarmError, match="'t_ref': 'paper'"):
        prepare_study(storage, "old", 0, "smoke", "E1", scenarios, theta, "route")
