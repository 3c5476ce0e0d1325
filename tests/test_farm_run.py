"""The tuning farm with real processes: tuner, workers, sim+stack slots, Zenoh, SQLite and PostgreSQL.

Every test runs the ``smoke`` suite (one short task in E1 and one in E2, so a trial is two jobs)
for one or two trials. Workers are killed with SIGKILL, the tuner too; the study in storage must
still end with exactly the asked number of COMPLETE trials, each scored from both scenarios.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState

from services.tuner.farm import FarmError
from services.tuner.score import aggregate
from services.tuner.tuner import JOB_ATTR_PREFIX, RERUN_OF_ATTR, open_storage
from shared.params import TUNABLE_NAMES, load_params
from shared.runtime.zenoh_config import open_session
from tests.conftest import REPO, free_port

pytestmark = pytest.mark.integration
optuna.logging.set_verbosity(optuna.logging.WARNING)

SCENARIOS = ("E1/e1_smoke", "E2/e2_smoke")
RUN_TIMEOUT_S = 150.0  # [s] generous bound for one farm run on a loaded 2-core machine
PG_URL = os.environ.get("NAVSTACK_TEST_PG_URL", "postgresql://navstack:navstack@127.0.0.1:5432/navstack_test")


class Processes:
    """Processes a test started; all killed (by pid) at teardown, their output kept in files."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.started: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.root / f"{name}.log", "wb")  # noqa: SIM115 - owned by the child
        process = subprocess.Popen(
            [sys.executable, "-m", "navstack.cli", *args],
            cwd=self.root,
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        log.close()
        self.started.append(process)
        return process

    def output(self, name: str) -> str:
        return (self.root / f"{name}.log").read_text(errors="replace")

    def wait_for_text(self, name: str, text: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.output(name):
            assert time.monotonic() < deadline, f"{name} never printed {text!r}:\n{self.output(name)[-3000:]}"
            time.sleep(0.1)

    def finish(self, name: str, process: subprocess.Popen[bytes], timeout_s: float = RUN_TIMEOUT_S) -> int:
        try:
            return process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            pytest.fail(f"{name} did not finish in {timeout_s:.0f} s:\n{self.output(name)[-3000:]}")

    def stop_all(self) -> None:
        for process in self.started:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in self.started:
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Processes]:
    processes = Processes(tmp_path)
    yield processes
    processes.stop_all()


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("farm-secrets")
    subprocess.run(["bash", str(REPO / "deploy/farm/make-secrets.sh"), str(out)], check=True, capture_output=True)
    return out


def _tune(storage: str, study: str, trials: int, *extra: str) -> list[str]:
    return ["tune", "--study", study, "--storage", storage, "--trials", str(trials), "--suite", "smoke", *extra]


def _check_complete_study(storage: str, study_name: str, n_trials: int) -> optuna.Study:
    """Exactly ``n_trials`` COMPLETE trials, each the weighted score of both smoke scenarios."""
    study = optuna.load_study(study_name=study_name, storage=open_storage(storage))
    complete = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(complete) == n_trials
    assert not study.get_trials(states=(TrialState.RUNNING,))
    for trial in complete:
        records = [trial.user_attrs[JOB_ATTR_PREFIX + s] for s in SCENARIOS]
        assert trial.value == pytest.approx(aggregate([r["score"] for r in records], [1.0, 1.0]))
        assert set(trial.params) == set(TUNABLE_NAMES)
    assert (study.user_attrs["suite"], study.user_attrs["seed"]) == ("smoke", 0)
    return study


def _slot_processes(worker_id: str) -> list[int]:
    """Pids of live processes whose command line names the worker's slot namespaces."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes()
            state = (entry / "stat").read_text().split()[2]
        except OSError:
            continue
        if f"farm/slots/{worker_id}/".encode() in cmdline and state != "Z":
            pids.append(int(entry.name))
    return pids


def test_two_local_workers_on_postgresql_then_report(procs: Processes, tmp_path: Path) -> None:
    try:
        open_storage(PG_URL)
    except FarmError as error:
        pytest.skip(f"PostgreSQL not reachable ({error}); deploy/postgres/ensure.sh starts it (CI runs it)")
    study_name = f"farm-pg-{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    try:
        tuner = procs.start("tuner", *_tune(PG_URL, study_name, 2, "--workers", "2", "--listen", endpoint))
        assert procs.finish("tuner", tuner) == 0, procs.output("tuner")[-3000:]
        study = _check_complete_study(PG_URL, study_name, 2)
        workers = {study.trials[0].user_attrs[JOB_ATTR_PREFIX + s]["worker"] for s in SCENARIOS}
        assert len(workers) == 2, f"trial 0 should spread over both workers, ran on {workers}"
        assert "trials 2/2" in procs.output("tuner")

        again = procs.start("again", *_tune(PG_URL, study_name, 2, "--workers", "2", "--listen", endpoint))
        assert procs.finish("again", again, 30) == 0
        assert "already holds 2 complete trials" in procs.output("again")

        report = procs.start(
            "report", "tune", "report", "--study", study_name, "--storage", PG_URL, "--out", str(tmp_path / "report")
        )
        assert procs.finish("report", report, 60) == 0, procs.output("report")
        best = load_params(tmp_path / "report" / "best_params.toml")
        assert best.mpc.theta() == pytest.approx(study.best_params)
        assert (tmp_path / "report" / "convergence.png").stat().st_size > 0
    finally:
        optuna.delete_study(study_name=study_name, storage=open_storage(PG_URL))


def test_sigkilled_worker_has_its_job_run_elsewhere(procs: Processes, secrets: Path, tmp_path: Path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tag = uuid.uuid4().hex[:6]
    doomed, survivor = f"doomed-{tag}", f"survivor-{tag}"
    tuner = procs.start(
        "tuner",
        *_tune(
            storage,
            "kill-worker",
            2,
            "--workers",
            "0",
            "--listen",
            endpoint,
            "--zenoh-config",
            str(secrets / "router-auth.json5"),
        ),
    )
    worker_args = ("worker", "--connect", endpoint, "--zenoh-config", str(secrets / "worker-auth.json5"))
    victim = procs.start("doomed", *worker_args, "--id", doomed)
    procs.start("survivor", *worker_args, "--id", survivor)
    procs.wait_for_text("doomed", "started (", 90)
    time.sleep(1.0)  # mid-episode
    victim.kill()
    victim.wait()
    deadline = time.monotonic() + 10
    while _slot_processes(doomed) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _slot_processes(doomed), "a killed worker's stack processes must die with it"

    assert procs.finish("tuner", tuner) == 0, procs.output("tuner")[-3000:]
    study = _check_complete_study(storage, "kill-worker", 2)
    records = [
        t.user_attrs[JOB_ATTR_PREFIX + s]
        for t in study.trials
        for s in SCENARIOS
        if JOB_ATTR_PREFIX + s in t.user_attrs
    ]
    assert all(r["worker"] == f"{survivor}/0" for r in records)  # the doomed worker finished nothing
    assert max(r["attempts"] for r in records) == 2  # the lost job ran once more, elsewhere
    assert "runs again" in procs.output("tuner")  # through the vanished token or the dropped query


def test_sigkilled_tuner_resumes_with_the_same_params(procs: Processes, tmp_path: Path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    command = _tune(storage, "resume", 2, "--workers", "0", "--listen", endpoint)
    procs.start("worker", "worker", "--connect", endpoint, "--id", f"w-{uuid.uuid4().hex[:6]}")
    first = procs.start("first", *command)

    # kill the tuner once trial 0 holds one scenario's score but not the other's
    deadline = time.monotonic() + 90
    while True:
        assert time.monotonic() < deadline, procs.output("first")[-3000:]
        try:
            running = optuna.load_study(study_name="resume", storage=open_storage(storage)).get_trials(
                states=(TrialState.RUNNING,)
            )
        except KeyError:  # the tuner has not created the study yet
            running = []
        if running and any(k.startswith(JOB_ATTR_PREFIX) for k in running[0].user_attrs):
            break
        time.sleep(0.2)
    first.kill()
    first.wait()
    (interrupted,) = optuna.load_study(study_name="resume", storage=open_storage(storage)).get_trials(
        states=(TrialState.RUNNING,)
    )
    (done_scenario,) = [k for k in interrupted.user_attrs if k.startswith(JOB_ATTR_PREFIX)]

    second = procs.start("second", *command)
    assert procs.finish("second", second) == 0, procs.output("second")[-3000:]
    study = _check_complete_study(storage, "resume", 2)
    assert "resuming" in procs.output("second")
    assert study.trials[interrupted.number].state == TrialState.FAIL  # not counted
    (rerun,) = [t for t in study.trials if t.user_attrs.get(RERUN_OF_ATTR) == interrupted.number]
    assert rerun.state == TrialState.COMPLETE and rerun.params == interrupted.params
    assert rerun.user_attrs[done_scenario] == interrupted.user_attrs[done_scenario]  # carried, not rerun


def test_worker_without_credentials_is_refused(procs: Processes, secrets: Path, tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    procs.start(
        "tuner",
        *_tune(
            f"sqlite:///{tmp_path / 'study.db'}",
            "auth",
            1,
            "--workers",
            "0",
            "--listen",
            endpoint,
            "--zenoh-config",
            str(secrets / "router-auth.json5"),
        ),
    )
    procs.wait_for_text("tuner", "trials 0/1", 60)
    config = (secrets / "worker-auth.json5").read_text()
    (tmp_path / "no-credentials.json5").write_text(
        "".join(line for line in config.splitlines(keepends=True) if "usrpwd" not in line)
    )  # TLS CA only
    (tmp_path / "wrong-password.json5").write_text(config.replace('password: "', 'password: "x'))
    strangers = {  # name: (endpoint, config)
        "no-credentials": (endpoint, tmp_path / "no-credentials.json5"),
        "wrong-password": (endpoint, tmp_path / "wrong-password.json5"),
        "plain-tcp": (f"tcp/127.0.0.1:{port}", None),
    }
    started = {
        name: procs.start(
            name,
            "worker",
            "--connect",
            target,
            "--connect-timeout",
            "2",
            *(("--zenoh-config", str(path)) if path else ()),
        )
        for name, (target, path) in strangers.items()
    }
    for name, process in started.items():
        assert procs.finish(name, process, 60) == 2, procs.output(name)
        assert "cannot join the farm router" in procs.output(name)
    # the generated worker config, through the same client path a worker uses, is accepted
    session = open_session("client", connect=[endpoint], config_file=secrets / "worker-auth.json5")
    assert session.info.routers_zid()
    session.close()
