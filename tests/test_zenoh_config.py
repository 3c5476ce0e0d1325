"""Our Zenoh settings on real sessions through a real router."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from shared.runtime.zenoh_config import open_session
from tests.conftest import REPO

pytestmark = pytest.mark.integration

BURSTS = 20
BURST = 16  # the adapter's Twist and sport request for 8 commands


def test_a_burst_of_dropping_real_time_puts_arrives_whole(router: zenoh.Session, endpoint: str) -> None:
    """Express, dropping puts like the adapter's. With zenoh's 2-batch queues, bursts like these lost
    messages on this loaded host in 4 of 5 runs (3-14 of 320 in the first)."""
    sender, receiver = (open_session("client", connect=[endpoint]) for _ in range(2))
    arrived: list[int] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            arrived.append(int(sample.payload.to_bytes()))

    subscriber = receiver.declare_subscriber("queues/burst", on_sample)
    publisher = sender.declare_publisher(
        "queues/burst", priority=zenoh.Priority.REAL_TIME, express=True, congestion_control=zenoh.CongestionControl.DROP
    )
    try:
        time.sleep(0.5)  # the subscription reaches the sender
        for burst in range(BURSTS):
            for i in range(BURST):
                publisher.put(str(burst * BURST + i).encode())
            time.sleep(0.1)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and len(arrived) < BURSTS * BURST:
            time.sleep(0.02)
        assert arrived == list(range(BURSTS * BURST))
    finally:
        subscriber.undeclare()
        sender.close()
        receiver.close()


# A router and a client in one process pass a message; then the names of zenoh's runtime threads.
THREADS_PROBE = """
import glob, json, socket, time
from shared.runtime.zenoh_config import open_session
with socket.socket() as sock:
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
router = open_session("router", listen=[f"tcp/127.0.0.1:{port}"])
client = open_session("client", connect=[f"tcp/127.0.0.1:{port}"], connect_timeout_s=10)
got = []
subscriber = client.declare_subscriber("probe/x", got.append)
time.sleep(0.3)
router.put("probe/x", b"1")
deadline = time.monotonic() + 5.0
while not got and time.monotonic() < deadline:
    time.sleep(0.05)
names = {open(f).read().strip().rsplit("-", 1)[0] for f in glob.glob("/proc/self/task/*/comm")}
subscriber.undeclare()
client.close()
router.close()
print(json.dumps({"delivered": bool(got), "runtimes": sorted(names & {"app", "acc", "net", "rx", "tx"})}))
"""


def runtime_threads(runtime_env: str | None) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if runtime_env is not None:
        env["ZENOH_RUNTIME"] = runtime_env
    proc = subprocess.run(
        [sys.executable, "-c", THREADS_PROBE], cwd=REPO, env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result: dict[str, object] = json.loads(proc.stdout.splitlines()[-1])
    return result


def test_receiving_runs_on_the_application_thread_and_sending_on_its_own() -> None:
    assert runtime_threads(None) == {"delivered": True, "runtimes": ["app", "tx"]}


def test_a_zenoh_runtime_setting_in_the_environment_wins() -> None:
    own = runtime_threads("(rx: (worker_threads: 1))")
    assert own == {"delivered": True, "runtimes": ["acc", "app", "net", "rx", "tx"]}
