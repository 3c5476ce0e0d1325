"""The command line a newcomer meets: --version, and help for every option with its default."""

from __future__ import annotations

import argparse
import importlib.metadata
import subprocess
import sys
from collections.abc import Iterator

from navstack.cli import build_parser
from navstack.world_cmd import info_text
from tests.conftest import REPO


def _options(
    parser: argparse.ArgumentParser, path: str
) -> Iterator[tuple[str, argparse.ArgumentParser, argparse.Action]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, f"{path} {name}")
        elif action.option_strings and not isinstance(action, argparse._HelpAction | argparse._VersionAction):
            yield path, parser, action


def test_every_option_has_help_that_states_its_default() -> None:
    for path, parser, action in _options(build_parser(), "navstack"):
        where = f"{path} {action.option_strings[0]}"
        assert action.help, f"{where}: no help"
        text = parser._get_formatter()._expand_help(action)
        if action.nargs != 0 and not action.required:  # flags are off unless given
            assert "default" in text, f"{where}: {text!r} does not say its default"
        if action.default not in (None, False) and isinstance(action.default, str | int | float):
            shown = f"{action.default:g}" if isinstance(action.default, float) else str(action.default)
            assert shown in text, f"{where}: {text!r} does not show {action.default!r}"


def test_version() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "navstack.cli", "--version"], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0 and proc.stdout.strip() == f"navstack {importlib.metadata.version('navstack')}"


def test_world_info_text_is_readable() -> None:
    info = {
        "name": "W",
        "obstacle_count": 3,
        "bounds": [-1.0, -2.0, 1.0, 2.0],
        "suites": {"all": 2, "smoke": 1},
        "tasks": [{"name": "a", "goals": 1, "d0_m": 2.5}, {"name": "long_name", "goals": 3, "d0_m": 10.0}],
    }
    text = info_text(info)
    assert "{" not in text and "[" not in text  # no Python dicts or lists
    lines = text.splitlines()
    assert "obstacle count  3" in lines and "suites          all 2, smoke 1" in lines
    header = next(i for i, line in enumerate(lines) if line.split() == ["name", "goals", "d0_m"])
    assert lines[header + 2].split() == ["long_name", "3", "10"]
