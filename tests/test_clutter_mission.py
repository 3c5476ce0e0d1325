"""A short clutter mission through the real processes: posts and boxes on a procedural field
(a training seed, never an evaluation one), crossed with no collision and the margin kept."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from shared.params import StackParams
from tests.conftest import REPO

pytestmark = pytest.mark.integration

SEED = 150  # clutter-train (100-199); the evaluation suite is seeds 0-99
DENSITY = 0.03  # a moderate field: several gaps narrower than the body is long


def test_a_clutter_field_is_crossed_with_no_collision(endpoint: str, tmp_path: Path) -> None:
    world = tmp_path / "clutter.toml"
    generate = [sys.executable, "-m", "navstack.cli", "world", "generate", "clutter", "--seed", str(SEED)]
    made = subprocess.run(
        [*generate, "--density", str(DENSITY), "--out", str(world)], cwd=REPO, capture_output=True, text=True
    )
    assert made.returncode == 0, made.stdout + made.stderr
    out = tmp_path / "r.json"
    run = [sys.executable, "-m", "navstack.cli", "run", "--world", str(world), "--zenoh-listen", endpoint]
    proc = subprocess.run(
        [*run, "--json", str(out), "--log-dir", str(tmp_path / "logs")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (task,) = json.loads(out.read_text())["tasks"]
    assert task["success"] and not task["collision"], task
    assert task["min_clearance_m"] >= 0.5 * StackParams().robot.margin_m  # the body never brushed a post
