"""``navstack eval`` through real processes (a local farm worker, its sim+stack slot, Zenoh) and its
argument checks; the aggregation checked against the per-episode records it wrote."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import optuna
import pytest

from navstack.cli import main
from navstack.eval_report import percent_change
from navstack.evaluate import METRICS
from services.tuner.space import suggest_theta
from shared.params import dump_params, load_params
from tests.conftest import REPO

BASELINE = REPO / "params" / "baseline.toml"


@pytest.fixture(scope="module")
def other_params(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The baseline with a different theta: a second params set."""
    params = load_params(BASELINE)
    theta = params.mpc.theta() | {"Q_x": 320.0, "Q_y": 320.0, "R_jerk": 1.2, "W_obs": 150.0}
    path = tmp_path_factory.mktemp("params") / "other.toml"
    dump_params(params.with_theta(theta), path, header="test copy of the baseline with another theta")
    return path


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--params", "baseline"], "--params expects NAME=FILE"),
        (["--params", "baseline=no/such.toml"], "params set 'baseline': no such file: no/such.toml"),
        (["--params", f"a={BASELINE}", "--params", f"a={BASELINE}"], "params set 'a' given twice"),
        (["--params", f"a={BASELINE}", "--worlds", "E1,E9"], "E9: no such world file"),
        (["--params", f"a={BASELINE}", "--worlds", "E1", "--suite", "nope"], "no suite 'nope'"),
        (["--params", f"a={BASELINE}", "--worlds", "E1", "--perturbed", "Atlantis"], "Atlantis: no such world"),
        (["--params", f"a={BASELINE}", "--study", "none", "--storage", "sqlite:///{tmp}/s.db"], "no study 'none'"),
        (["--params", f"a={BASELINE}", "--repeats", "0"], "expected at least 1"),
    ],
)
def test_bad_arguments_are_one_line_and_exit_2(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    try:
        code = main(["eval", *argv, "--out", str(tmp_path / "out")])
    except SystemExit as exit_:  # argparse's own errors
        code = int(exit_.code or 0)
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.strip().count("\n") == 0, err
    assert not (tmp_path / "out" / "results.json").exists()


def _tiny_study(storage: str) -> None:
    """A real three-trial study (values made up: only the report's plots read it)."""
    study = optuna.create_study(study_name="tiny", storage=storage, direction="maximize")
    for value in (0.2, 0.5, 0.4):
        trial = study.ask()
        suggest_theta(trial)
        study.tell(trial, value)


def _row(report: str, name: str) -> list[str]:
    line = next(line for line in report.splitlines() if line.startswith(f"| {name} |"))
    return [cell.strip() for cell in line.strip("|").split("|")]


@pytest.mark.integration
def test_tiny_eval_through_the_farm(tmp_path: Path, other_params: Path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    _tiny_study(storage)
    out = tmp_path / "report"
    argv = [
        "eval",
        "--params",
        f"baseline={BASELINE}",
        "--params",
        f"other={other_params}",
        "--worlds",
        "E2",
        "--suite",
        "smoke",
        "--repeats",
        "1",
        "--perturbed",
        "--study",
        "tiny",
        "--storage",
        storage,
        "--out",
        str(out),
        "--log-dir",
        str(tmp_path / "logs"),
    ]
    run = _navstack(argv)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "eval 4/4 episodes" in run.stderr  # the progress line

    results = json.loads((out / "results.json").read_text())
    assert set(results["params_sets"]) == {"baseline", "other"}
    for table in results["params_sets"].values():
        assert set(table) == {"E2", "overall"}
        assert all(list(cell) == list(METRICS) for cell in table.values())
    episodes = results["episodes"]
    assert len(episodes) == 4 and all(e["ran"] for e in episodes)
    assert all(len(e["trajectory_digest"]) == len(e["command_digest"]) == 64 for e in episodes)
    assert sorted((e["params_set"], e["plant"]) for e in episodes) == [
        ("baseline", "nominal"),
        ("baseline", "perturbed"),
        ("other", "nominal"),
        ("other", "perturbed"),
    ]
    for name, table in results["params_sets"].items():
        [nominal] = [e for e in episodes if e["params_set"] == name and e["plant"] == "nominal"]
        assert table["E2"]["success_rate"] == float(nominal["success"])
        assert table["E2"]["path_length_m"] == pytest.approx(nominal["path_length_m"])
        assert table["E2"]["mpc_solve_ms_mean"] == pytest.approx(nominal["mpc_solve_ms_mean"])
        assert table["E2"]["collisions"] == int(nominal["collision"])
        assert table["overall"] == table["E2"]  # one world: its mean is itself
        assert 0.0 < nominal["mpc_solve_ms_mean"] < 1e4 and nominal["path_length_m"] > 0.0
        assert nominal["mpc_plans"] > 10 and nominal["mpc_cost_median"] > 0.0  # the per-plan objective arrived
        [perturbed] = [e for e in episodes if e["params_set"] == name and e["plant"] == "perturbed"]
        column = results["perturbed"]["params_sets"][name]
        assert (column["successes"], column["episodes"]) == (int(perturbed["success"]), 1)
    assert results["perturbed"]["world"] == "E2"

    report = (out / "report.md").read_text()
    assert report.splitlines()[5].startswith("navstack eval --params baseline=")  # the exact command
    header = _row(report, "Method")
    assert header == [
        "Method",
        "E2 PL",
        "E2 TSM",
        "avg PL",
        "avg TSM",
        "avg TTG",
        "avg SR",
        "E4* (perturbed) SR",
    ]
    a, b = results["params_sets"]["baseline"]["E2"], results["params_sets"]["other"]["E2"]
    assert _row(report, "baseline")[1:3] == [f"{a['path_length_m']:.2f}", f"{a['mpc_solve_ms_mean']:.2f}"]
    other_perturbed = results["perturbed"]["params_sets"]["other"]
    assert _row(report, "other")[-1] == f"{other_perturbed['successes']}/{other_perturbed['episodes']}"
    change = _row(report, "change other vs baseline (%)")
    expected = percent_change(a["path_length_m"], b["path_length_m"])
    assert expected is not None and change[1] == f"{expected:+.1f}"
    assert "## Verdict" in report and "Targets of " in report and "issue" not in report.lower()
    for png in ("mpc_cost_E2.png", "trajectories_E2.png", "trajectories_E2_perturbed.png", "study/convergence.png"):
        assert (out / png).stat().st_size > 10_000, png
        assert png in report
    assert "No sensitivity chart" in report  # three trials are too few for the GP
    assert np.isfinite(results["config"]["wall_s"])

    # stopped after two episodes: run again, it runs the other two only, with the same results
    journal = out / "episodes.jsonl"
    lines = journal.read_text().splitlines()
    assert len(lines) == 5  # the code's fingerprint, then the four episodes
    journal.write_text("\n".join(lines[:3]) + "\n")
    again = _navstack(argv)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming: 2 of 4 episodes" in again.stderr and again.stderr.count("wall ") == 2
    assert "(2 of them ran before, taken from the journal)" in (out / "report.md").read_text()
    redone = json.loads((out / "results.json").read_text())["episodes"]
    assert [(e["trajectory_digest"], e["command_digest"]) for e in redone] == [
        (e["trajectory_digest"], e["command_digest"]) for e in episodes
    ]


def _navstack(argv: list[str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "navstack.cli", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
