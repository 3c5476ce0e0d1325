"""``navstack eval`` columns: single worlds with their suite, and the generated clutter family."""

from __future__ import annotations

from pathlib import Path

import pytest

from navstack.errors import UsageError
from navstack.eval_plan import load_worlds, parse_params_sets, plan_episodes
from navstack.eval_report import _family_seeds

BASELINE = Path(__file__).resolve().parents[1] / "params" / "baseline.toml"


def test_the_clutter_family_is_one_column_of_one_episode_per_seed() -> None:
    sets = parse_params_sets([f"a={BASELINE}", f"b={BASELINE}"])
    columns = load_worlds("E2,clutter", "smoke")
    assert [c.name for c in columns] == ["E2", "clutter"] and [c.family for c in columns] == [False, True]
    assert [ref for ref, _, _ in columns[1].runs] == ["clutter-0"]
    episodes = plan_episodes(sets, columns, [0, 1], None, "E2")
    family = [e for e in episodes if e.world == "clutter"]
    assert len(family) == 4 and {e.world_ref for e in family} == {"clutter-0"}
    assert {e.task for e in family} == {"cross"} and {e.task_label for e in family} == {"clutter-0"}
    assert [e.record_trace for e in episodes if e.world == "E2"] == [True, True, False, False]
    assert not any(e.record_trace for e in family)
    fewer = plan_episodes(sets, columns, [0, 1], None, "E2", family_seeds=[0])  # --family-repeats 1
    assert [e.seed for e in fewer if e.world == "clutter"] == [0, 0]  # one seed, both sets
    assert [(e.seed, e.params_set) for e in fewer if e.world == "E2"] == [
        (e.seed, e.params_set) for e in episodes if e.world == "E2"
    ]
    three = load_worlds("clutter", "clutter:3")[0]
    assert [w.name for _, w, _ in three.runs] == ["clutter-0", "clutter-1", "clutter-2"]
    with pytest.raises(UsageError, match="no clutter suite"):
        load_worlds("clutter", "train")


def test_the_report_names_a_family_s_own_seeds() -> None:
    config = {"seeds": [0, 1, 2], "families": ["clutter"], "family_seeds": [0]}
    assert _family_seeds(config) == " (clutter: seed 0)"
    assert _family_seeds(config | {"family_seeds": [0, 1, 2]}) == ""  # the same seeds: nothing to say
    assert _family_seeds(config | {"families": []}) == ""
