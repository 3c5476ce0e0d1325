"""The journal that lets a stopped ``navstack eval`` resume: what it gives back and what it refuses."""

from __future__ import annotations

from pathlib import Path

from navstack.eval_journal import Journal, code_fingerprint, episode_keys
from navstack.eval_plan import Episode, Outcome, ParamsSet
from shared.params import StackParams
from tests.conftest import successful_result

SETS = [
    ParamsSet("baseline", Path("baseline.toml"), StackParams()),
    ParamsSet("tuned", Path("tuned.toml"), StackParams().with_theta(StackParams().mpc.theta() | {"Q_x": 321.0})),
]


def _episodes() -> list[Episode]:
    return [
        Episode(i, params_set, "E2", "E2", task, 0, "nominal", False, 60.0)
        for i, (params_set, task) in enumerate(
            [("baseline", "e2_smoke"), ("baseline", "e2_zigzag"), ("tuned", "e2_smoke"), ("tuned", "e2_zigzag")]
        )
    ]


def test_finished_episodes_come_back_for_the_same_code_and_episode_only(tmp_path: Path) -> None:
    episodes, path = _episodes(), tmp_path / "episodes.jsonl"
    keys = episode_keys(episodes, SETS)
    assert len(set(keys.values())) == 4  # the sets differ in theta only, and that tells them apart
    journal = Journal(path, "code-a", keys)
    assert journal.load(episodes) == {}
    results = {e.index: successful_result(e.task, "E2", path_length_m=5.0 + e.index) for e in episodes}
    journal.add(Outcome(episodes[0], results[0], worker="w/0", attempts=2))
    journal.add(Outcome(episodes[1], None, error="4 attempts"))  # not run: tried again on resume
    journal.add(Outcome(episodes[2], results[2], worker="w/1", attempts=1))
    with path.open("a") as cut:
        cut.write('{"key": "[\\"abc')  # a kill in the middle of a line

    back = Journal(path, "code-a", keys).load(episodes)
    assert sorted(back) == [0, 2]
    assert back[0].result == results[0] and (back[0].worker, back[0].attempts) == ("w/0", 2)
    assert back[2].episode is episodes[2] and back[2].result == results[2]

    # other code: the journal is set aside whole and a fresh one begun
    assert Journal(path, "code-b", keys).load(episodes) == {}
    assert len(path.read_text().splitlines()) == 1
    assert len((tmp_path / "episodes.jsonl.old").read_text().splitlines()) == 4
    assert Journal(path, "code-a", keys).load(episodes) == {}


def test_the_code_fingerprint_follows_every_source_of_the_stack(tmp_path: Path) -> None:
    (tmp_path / "shared").mkdir()
    source = tmp_path / "shared" / "a.py"
    source.write_text("x = 1\n")
    (tmp_path / "notes.md").write_text("not code")
    first = code_fingerprint(tmp_path, ["shared"])
    (tmp_path / "notes.md").write_text("still not code")
    assert code_fingerprint(tmp_path, ["shared"]) == first
    source.write_text("x = 2\n")
    assert code_fingerprint(tmp_path, ["shared"]) != first
    assert len(code_fingerprint()) == 64  # the installed stack's own
