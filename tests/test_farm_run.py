"""The tuning farm with real processes: tuner, workers, sim+stack slots, Zenoh, SQLite and PostgreSQL.

Every test runs the ``smoke`` suite (one short task in E1 and one in E2, so a trial is two jobs)
for one or two trials. Workers are killed with SIGKILL, the tuner too, the PostgreSQL server is
restarted under a running study, and a worker lies about its results; the study in storage must
still end with exactly the asked number of COMPLETE trials, each scored from both scenarios by
honest workers.
"""

from __future__ import annotations

import os
import shutil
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
from services.tuner.tuner import FLAGGED_ATTR, JOB_ATTR_PREFIX, RERUN_OF_ATTR, TAINTED_ATTR, open_storage
from shared.params import TUNABLE_NAMES, load_params
from shared.runtime.zenoh_config import open_session
from tests.conftest import REPO, free_port

RUN_TIMEOUT_S = 240.0  # [s] generous bound for one farm run on a loaded 2-core machine (slot start-up included)
pytestmark = [pytest.mark.integration, pytest.mark.timeout(3 * RUN_TIMEOUT_S)]  # a test waits for 2 or 3 such steps
optuna.logging.set_verbosity(optuna.logging.WARNING)

SCENARIOS = ("E1/e1_smoke", "E2/e2_smoke")
PG_URL = os.environ.get("NAVSTACK_TEST_PG_URL", "postgresql://navstack:navstack@127.0.0.1:5432/navstack_test")


class Processes:
    """Processes a test started; all killed (by pid) at teardown, their output kept in files."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.started: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str, module: str = "navstack.cli") -> subprocess.Popen[bytes]:
        log = open(self.root / f"{name}.log", "wb")  # noqa: SIM115 - owned by the child
        process = subprocess.Popen(
            [sys.executable, "-m", module, *args],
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


TAG = uuid.uuid4().hex[:6]  # worker ids unique on this machine (slot processes are found by them)
DOOMED, SURVIVOR, HONEST_1, HONEST_2, LIAR = (f"{name}-{TAG}" for name in ("doomed", "survivor", "h1", "h2", "liar"))


@pytest.fixture(scope="module")
def secrets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """make-secrets.sh output: router-auth.json5, tuner-auth.json5, worker-<id>.json5 per worker."""
    out = tmp_path_factory.mktemp("farm-secrets")
    subprocess.run(
        ["bash", str(REPO / "deploy/farm/make-secrets.sh"), str(out)],
        check=True,
        capture_output=True,
        env={**os.environ, "FARM_WORKERS": ",".join((DOOMED, SURVIVOR, HONEST_1, HONEST_2, LIAR))},
    )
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
    doomed, survivor = DOOMED, SURVIVOR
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
    victim = procs.start(
        "doomed", "worker", "--connect", endpoint, "--zenoh-config", str(secrets / f"worker-{doomed}.json5")
    )
    procs.start(
        "survivor", "worker", "--connect", endpoint, "--zenoh-config", str(secrets / f"worker-{survivor}.json5")
    )
    procs.wait_for_text("doomed", "started (", RUN_TIMEOUT_S)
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
    deadline = time.monotonic() + RUN_TIMEOUT_S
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
    config = (secrets / f"worker-{HONEST_1}.json5").read_text()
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
    impostor = procs.start(
        "impostor",
        "worker",
        "--connect",
        endpoint,
        "--zenoh-config",
        str(secrets / f"worker-{HONEST_1}.json5"),
        "--id",
        HONEST_2,
    )
    assert procs.finish("impostor", impostor, 60) == 2
    assert f"logs in as worker-{HONEST_1}" in procs.output("impostor")

    # the router's access control: a login serves only its own id's keys, whatever it declares
    worker = open_session("client", connect=[endpoint], config_file=secrets / f"worker-{HONEST_1}.json5")
    tuner = open_session("client", connect=[endpoint], config_file=secrets / "tuner-auth.json5")
    try:
        tokens = [worker.liveliness().declare_token(f"farm/workers/{w}/0") for w in (HONEST_1, HONEST_2)]
        served = [
            worker.declare_queryable(f"farm/jobs/{w}/0", lambda q, w=w: q.reply(f"farm/jobs/{w}/0", w.encode()))
            for w in (HONEST_1, HONEST_2)
        ]
        deadline = time.monotonic() + 30
        while True:  # the declarations need a moment to reach the router
            seen = {str(r.ok.key_expr) for r in tuner.liveliness().get("farm/workers/**", timeout=2) if r.ok}
            if f"farm/workers/{HONEST_1}/0" in seen or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert seen == {f"farm/workers/{HONEST_1}/0"}, seen
        replies = {
            w: [r.ok.payload.to_bytes() for r in tuner.get(f"farm/jobs/{w}/0", timeout=2) if r.ok]
            for w in (HONEST_1, HONEST_2)
        }
        assert replies == {HONEST_1: [HONEST_1.encode()], HONEST_2: []}
        del tokens, served  # declared until here
    finally:
        worker.close()
        tuner.close()


def _pg_cluster() -> tuple[str, str]:
    """(version, name) of the local PostgreSQL cluster the test may restart; skip when it cannot."""
    try:
        open_storage(PG_URL)
    except FarmError as error:
        pytest.skip(f"PostgreSQL not reachable ({error}); deploy/postgres/ensure.sh starts it (CI runs it)")
    if shutil.which("pg_ctlcluster") is None or os.geteuid() != 0:
        pytest.skip("restarting PostgreSQL needs pg_ctlcluster and root")
    listed = subprocess.run(["pg_lsclusters", "-h"], capture_output=True, text=True, check=True).stdout.split()
    if len(listed) < 3 or listed[2] != "5432":
        pytest.skip(f"no local cluster on port 5432: {listed}")
    return listed[0], listed[1]


def test_postgresql_restart_mid_study_and_the_study_completes_by_itself(procs: Processes) -> None:
    version, cluster = _pg_cluster()
    study_name = f"farm-outage-{uuid.uuid4().hex[:8]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    tuner = procs.start(
        "tuner", *_tune(PG_URL, study_name, 2, "--workers", "1", "--listen", endpoint, "--storage-retry", "120")
    )
    try:
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while True:  # stop the server once a running trial has one job stored: its other one is running
            assert time.monotonic() < deadline, procs.output("tuner")[-3000:]
            try:
                running = optuna.load_study(study_name=study_name, storage=open_storage(PG_URL)).get_trials(
                    states=(TrialState.RUNNING,)
                )
            except KeyError:
                running = []
            if any(sum(k.startswith(JOB_ATTR_PREFIX) for k in t.user_attrs) == 1 for t in running):
                break
            time.sleep(0.2)
        subprocess.run(["pg_ctlcluster", version, cluster, "stop"], check=True)
        try:
            procs.wait_for_text("tuner", "storage unreachable, retrying", RUN_TIMEOUT_S)
            time.sleep(2.0)  # an outage of a few seconds more: a retry fails too
        finally:
            subprocess.run(["pg_ctlcluster", version, cluster, "start"], check=True)
        assert procs.finish("tuner", tuner) == 0, procs.output("tuner")[-3000:]
        output = procs.output("tuner")
        assert "storage reachable again" in output and "trials 2/2" in output
        _check_complete_study(PG_URL, study_name, 2)
    finally:
        optuna.delete_study(study_name=study_name, storage=open_storage(PG_URL))


def test_a_lying_worker_is_caught_and_its_results_discarded(procs: Processes, secrets: Path, tmp_path: Path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    endpoint = f"tls/127.0.0.1:{free_port()}"
    procs.start(
        "router", "--listen", endpoint, "--zenoh-config", str(secrets / "router-auth.json5"), module="deploy.router"
    )
    for worker in (HONEST_1, HONEST_2, LIAR):
        lies = ("--fault-lie",) if worker == LIAR else ()
        config = str(secrets / f"worker-{worker}.json5")
        procs.start(worker, "worker", "--connect", endpoint, "--zenoh-config", config, "--connect-timeout", "60", *lies)
    for worker in (HONEST_1, HONEST_2, LIAR):  # all slots up before the first job: each may get one
        procs.wait_for_text(worker, "ready after", RUN_TIMEOUT_S)
    farm = ("--connect", endpoint, "--zenoh-config", str(secrets / "tuner-auth.json5"), "--workers", "0")
    tuner = procs.start("tuner", *_tune(storage, "liar", 2, *farm, "--verify-fraction", "1"))
    assert procs.finish("tuner", tuner) == 0, procs.output("tuner")[-3000:]
    output = procs.output("tuner")
    assert f"worker {LIAR} FLAGGED" in output and f"flagged: {LIAR}" in output
    assert "FAULT INJECTION, reporting a false result" in procs.output(LIAR)  # it did lie

    study = _check_complete_study(storage, "liar", 2)
    assert set(study.user_attrs[FLAGGED_ATTR]) == {LIAR}
    assert TAINTED_ATTR not in study.user_attrs  # every job was checked before its trial was told
    for trial in study.get_trials(states=(TrialState.COMPLETE,)):
        for scenario in SCENARIOS:
            record = trial.user_attrs[JOB_ATTR_PREFIX + scenario]
            ran, checked = record["worker"].split("/")[0], record["verified_by"].split("/")[0]
            assert {ran, checked} <= {HONEST_1, HONEST_2} and ran != checked
