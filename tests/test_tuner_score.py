"""Composite score (eqs. 16-19): hand-computed cases for both branches and the degenerate cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.tuner.score import (
    ScenarioMetrics,
    ScoreInputError,
    aggregate,
    mean_jerk,
    obstacle_score,
    route_reference_time,
    scenario_score,
)

# Second differences: k=1: [1,.5,0] - 2[1,0,0] + 0 = [-1,.5,0] (L1 1.5); k=2: [0,0,1] - 2[1,.5,0] + [1,0,0]
# = [-1,-1,1] (L1 3). jbar = 2.25, s = exp(-1.125).
COMMANDS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.0, 0.0, 1.0]])
S_COMMANDS = 0.32465246735834974  # exp(-1.125)
# danger 1/4, warning 1/4, capped mean (0.2 + 0.5 + 1 + 2) / 4 = 0.925:
# O = 0.5 * 0.75 + 0.3 * 0.75 + 0.2 * 0.4625 = 0.6925
SCANS = np.array([0.2, 0.5, 1.0, 3.0])
O_SCANS = 0.6925


def metrics(**overrides: object) -> ScenarioMetrics:
    base: dict[str, object] = {
        "reached": True,
        "collision": False,
        "d0": 10.0,
        "d_final": 0.3,
        "path_length": 12.5,
        "commands": COMMANDS,
        "scan_min_distances": SCANS,
        "elapsed_s": 25.0,
    }
    base.update(overrides)
    return ScenarioMetrics(**base)  # type: ignore[arg-type]


def test_metric_pieces_against_hand_values() -> None:
    assert mean_jerk(COMMANDS) == pytest.approx(2.25)
    # an explicit loop over k = 1..K-2 as written in eq. 17
    loop = sum(np.abs(COMMANDS[k + 1] - 2 * COMMANDS[k] + COMMANDS[k - 1]).sum() for k in range(1, 3)) / 2
    assert mean_jerk(COMMANDS) == pytest.approx(loop)
    assert obstacle_score(SCANS) == pytest.approx(O_SCANS)
    # a scan with no return counts as clear (capped at 2 m): O = 0.5 + 0.3 + 0.2 * 1
    assert obstacle_score(np.array([np.inf, 5.0])) == pytest.approx(1.0)
    # boundaries: 0.3 is warning, 0.6 is clear
    assert obstacle_score(np.array([0.3, 0.6])) == pytest.approx(0.5 + 0.3 * 0.5 + 0.2 * 0.45 / 2)


def test_reached_branch_hand_computed() -> None:
    b = scenario_score(metrics())
    # eta = 10 / 12.5 = 0.8; tau = (10 / 0.5) / 25 = 0.8; phi = 9.7 / 10
    assert b.branch == "reached"
    assert (b.phi, b.eta, b.tau) == pytest.approx((0.97, 0.8, 0.8))
    assert b.smoothness == pytest.approx(S_COMMANDS)
    assert b.obstacle == pytest.approx(O_SCANS)
    assert b.score == pytest.approx(0.35 + 0.2 * 0.8 + 0.15 * S_COMMANDS + 0.2 * O_SCANS + 0.1 * 0.8)
    assert b.score == pytest.approx(0.7771978701)


def test_route_time_reference_replaces_the_papers() -> None:
    # the same run as above, T_ref = 12.5 s (a 12.5 m route at 1 m/s) instead of 10 m / 0.5 m/s = 20 s
    b = scenario_score(metrics(t_ref_s=route_reference_time(12.5, 1.0)))
    assert b.tau == pytest.approx(12.5 / 25.0)
    assert b.score == pytest.approx(0.35 + 0.2 * 0.8 + 0.15 * S_COMMANDS + 0.2 * O_SCANS + 0.1 * 0.5)
    assert route_reference_time(12.5, 0.5) == pytest.approx(25.0)
    # where the paper's T_ref saturates tau (a robot faster than 0.5 m/s), the route's does not
    fast = {"path_length": 10.5, "elapsed_s": 16.0}
    assert scenario_score(metrics(**fast)).tau == 1.0
    assert scenario_score(metrics(**fast, t_ref_s=10.2)).tau == pytest.approx(10.2 / 16.0)
    with pytest.raises(ScoreInputError, match="route reference time"):
        route_reference_time(0.0, 1.0)


def test_reached_branch_caps_at_one() -> None:
    b = scenario_score(metrics(path_length=9.0, elapsed_s=5.0, commands=np.ones((10, 3)), scan_min_distances=[3.0]))
    assert (b.eta, b.tau, b.smoothness, b.obstacle) == pytest.approx((1.0, 1.0, 1.0, 1.0))
    assert b.score == pytest.approx(1.0)


def test_not_reached_branch_hand_computed() -> None:
    # phi = (4 - 2) / 4 = 0.5, eta = min(1, 4 / 8) = 0.5, constant commands: s = 1, all scans 1 m: O = 0.9
    b = scenario_score(
        metrics(
            reached=False,
            d0=4.0,
            d_final=2.0,
            path_length=8.0,
            commands=np.ones((6, 3)),
            scan_min_distances=[1.0, 1.0],
        )
    )
    assert b.branch == "not_reached"
    assert (b.phi, b.eta, b.smoothness, b.obstacle, b.tau) == pytest.approx((0.5, 0.5, 1.0, 0.9, 0.0))
    assert b.score == pytest.approx(0.25 * 0.5 + 0.1 * 0.5 + 0.1 * 1.0 + 0.15 * 0.9)
    assert b.score == pytest.approx(0.41)


def test_overshoot_gives_zero_progress() -> None:
    b = scenario_score(metrics(reached=False, d_final=12.0, commands=COMMANDS, scan_min_distances=SCANS))
    assert b.phi == 0.0
    assert b.score == pytest.approx(0.1 * b.eta + 0.1 * b.smoothness + 0.15 * b.obstacle)


def test_collision_counts_as_not_reached() -> None:
    b = scenario_score(metrics(collision=True))
    assert b.branch == "collision"
    expected = 0.25 * 0.97 + 0.1 * 0.8 + 0.1 * S_COMMANDS + 0.15 * O_SCANS
    assert b.score == pytest.approx(expected)
    assert b.tau == 0.0


def test_robot_that_never_moves_scores_zero() -> None:
    still = metrics(
        reached=False,
        d_final=10.0,
        path_length=0.0,
        commands=np.zeros((100, 3)),
        scan_min_distances=[3.0] * 50,
    )
    b = scenario_score(still)
    assert b.eta == 0.0
    assert b.score == 0.0
    # jittering in place (under MIN_MOVE_M of path) still counts as never having moved
    crept = scenario_score(metrics(**{**still.__dict__, "d_final": 9.99, "path_length": 0.01}))
    assert crept.score == 0.0
    # a robot that moved but failed gets eq. 19's not-reached branch as written
    moved = scenario_score(metrics(**{**still.__dict__, "d_final": 9.0, "path_length": 1.0}))
    assert moved.score == pytest.approx(0.25 * 0.1 + 0.1 * 1.0 + 0.1 * 1.0 + 0.15 * moved.obstacle)


def test_degenerate_inputs() -> None:
    # fewer than 3 commands: s = 1 only if reached
    assert scenario_score(metrics(commands=np.zeros((2, 3)))).smoothness == 1.0
    assert scenario_score(metrics(reached=False, commands=np.zeros((0, 3)))).smoothness == 0.0
    # no scans: O = 0
    assert scenario_score(metrics(scan_min_distances=[])).obstacle == 0.0
    # reached without moving (start within tolerance): efficient; zero elapsed time: tau = 1
    b = scenario_score(metrics(path_length=0.0, elapsed_s=0.0))
    assert (b.eta, b.tau) == (1.0, 1.0)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("d0", 0.0),
        ("d0", math.nan),
        ("d_final", -1.0),
        ("path_length", math.inf),
        ("elapsed_s", -0.1),
        ("commands", np.zeros((5, 2))),
        ("commands", np.full((5, 3), np.nan)),
        ("scan_min_distances", [1.0, math.nan]),
        ("scan_min_distances", [-0.1]),
        ("t_ref_s", 0.0),
        ("t_ref_s", math.inf),
    ],
)
def test_bad_metrics_raise(field: str, value: object) -> None:
    with pytest.raises(ScoreInputError, match=field):
        metrics(**{field: value})


def test_metrics_arrays_are_frozen_copies() -> None:
    source = COMMANDS.copy()
    m = metrics(commands=source)
    source[0, 0] = 99.0
    assert m.commands[0, 0] == 0.0
    with pytest.raises(ValueError):
        m.commands[0, 0] = 1.0


@settings(max_examples=200, deadline=None)
@given(
    reached=st.booleans(),
    collision=st.booleans(),
    d0=st.floats(0.01, 100.0),
    d_final=st.floats(0.0, 200.0),
    path_length=st.floats(0.0, 500.0),
    k=st.integers(0, 30),
    scans=st.lists(st.floats(0.0, 10.0), max_size=20),
    elapsed=st.floats(0.0, 1000.0),
    seed=st.integers(0, 1000),
)
def test_score_in_unit_interval(
    reached: bool,
    collision: bool,
    d0: float,
    d_final: float,
    path_length: float,
    k: int,
    scans: list[float],
    elapsed: float,
    seed: int,
) -> None:
    commands = np.random.default_rng(seed).uniform(-2.0, 2.0, (k, 3))
    b = scenario_score(
        ScenarioMetrics(reached, collision, d0, d_final, path_length, commands, np.array(scans), elapsed)
    )
    for value in (b.phi, b.eta, b.smoothness, b.obstacle, b.tau, b.score):
        assert 0.0 <= value <= 1.0
    assert (b.branch == "reached") == (reached and not collision)
    assert b.score >= 0.35 if b.branch == "reached" else b.score <= 0.6


def test_aggregate_normalises_weights() -> None:
    assert aggregate([0.2, 0.8], [1.0, 3.0]) == pytest.approx(0.2 * 0.25 + 0.8 * 0.75)
    assert aggregate([0.4], [7.0]) == pytest.approx(0.4)
    assert aggregate([0.5, 1.0], [0.0, 2.0]) == pytest.approx(1.0)


@pytest.mark.parametrize(
    ("scores", "weights", "message"),
    [
        ([], [], "at least one"),
        ([0.5, 0.5], [1.0], "2 scores but 1 weights"),
        ([0.5, 0.5], [1.0, -0.5], ">= 0"),
        ([0.5], [0.0], "sum to zero"),
        ([math.nan], [1.0], "finite"),
    ],
)
def test_aggregate_rejects_bad_input(scores: list[float], weights: list[float], message: str) -> None:
    with pytest.raises(ScoreInputError, match=message):
        aggregate(scores, weights)
