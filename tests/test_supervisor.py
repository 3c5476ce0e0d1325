"""Launch files and argument expansion of the supervisor (the restart path runs in the integration test)."""

from __future__ import annotations

from pathlib import Path

import pytest

from deploy.supervisor import LaunchError, expand_args, load_launch


def test_optional_flags_are_dropped_when_empty() -> None:
    variables = {"namespace": "nav", "params": "", "world": "E2"}
    args = ["--namespace", "{namespace}", "--params={params}", "--world={world}"]
    assert expand_args(args, variables) == ["--namespace", "nav", "--world=E2"]


def test_unknown_variable_is_a_launch_error() -> None:
    with pytest.raises(LaunchError, match="unknown variable"):
        expand_args(["--x", "{nope}"], {})


def test_shipped_profiles_load() -> None:
    for profile in ("sim", "go2"):
        launch = load_launch(profile)
        assert sum(p.router for p in launch.process) == 1
        assert {"odom_bridge", "mapper", "planner", "mpc", "tracker"} <= {p.name for p in launch.process}


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("[[process]]\nname = 'x'\n", "module"),
        ("[[process]]\nname = 'Bad Name'\nmodule = 'm'\n", "name"),
        ("[[process]]\nname = 'x'\nmodule = 'm'\ntypo = 1\n", "typo"),
        ("not toml [", r"bad\.toml: (?!.*process)"),
    ],
)
def test_bad_launch_files_name_the_problem(tmp_path: Path, text: str, reason: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(LaunchError, match=reason):
        load_launch(str(path))


def test_unknown_profile_lists_the_known_ones() -> None:
    with pytest.raises(LaunchError, match="known: .*sim"):
        load_launch("no-such-profile")
