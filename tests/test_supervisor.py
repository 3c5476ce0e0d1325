"""Launch files, argument expansion and the children's environment of the supervisor (the restart
path runs in the integration test)."""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import pytest

from deploy.supervisor import LaunchError, LaunchFile, ProcessSpec, Supervisor, expand_args, load_launch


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


def test_a_supervised_child_computes_with_one_blas_thread_and_pinned_kernels(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Whatever the caller's environment says about threads and kernels, the child gets the pinned
    ones, and keeps the rest of that environment (PYTHONPATH included)."""
    for name, value in {
        "OPENBLAS_NUM_THREADS": "2",
        "OMP_NUM_THREADS": "2",
        "OPENBLAS_CORETYPE": "Prescott",
        "NPY_ENABLE_CPU_FEATURES": "X86_V3",
        "PYTHONHASHSEED": "random",
        "NAVSTACK_PROBE_MARK": "kept",
    }.items():
        monkeypatch.setenv(name, value)
    monkeypatch.delenv("NPY_DISABLE_CPU_FEATURES", raising=False)
    out = tmp_path / "probe.json"
    launch = LaunchFile(
        process=[ProcessSpec(name="probe", module="tests.supervised_probe", args=[str(out)], restart=False)]
    )
    with Supervisor(launch, {}, tmp_path / "logs") as supervisor:
        deadline = time.monotonic() + 60.0
        while not out.exists() and supervisor.children[0].process is not None and time.monotonic() < deadline:
            supervisor.poll()
            time.sleep(0.1)
    assert out.exists(), (tmp_path / "logs" / "probe.log").read_text()
    report = json.loads(out.read_text())
    assert report["env"] == {
        "PYTHONPATH": os.environ.get("PYTHONPATH"),
        "PYTHONHASHSEED": "0",
        "NAVSTACK_PROBE_MARK": "kept",
    }
    assert report["casadi_blas_threads"] == 1
    assert report["threadpools"] and all(pool["num_threads"] == 1 for pool in report["threadpools"])
    if platform.machine().lower() in {"x86_64", "amd64"}:
        assert {pool["architecture"] for pool in report["threadpools"] if pool["internal_api"] == "openblas"} == {
            "Haswell"
        }
        assert not report["x86_v4"]
