"""stop_on_signals: a burst of SIGTERMs stops a process whose main thread keeps taking the stop
event's lock (with handlers that set the event themselves, 7 of 10 such processes hung here)."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from shared.runtime.signals import stop_on_signals

ROOT = Path(__file__).resolve().parents[1]

# The main thread holds the event's lock on nearly every bytecode, as a loop of stop.wait(0) does.
CHILD = """
import threading
from shared.runtime.signals import stop_on_signals
stop = threading.Event()
stop_on_signals(stop.set)
print("ready", flush=True)
while not stop.wait(0.0):
    pass
print("stopped", flush=True)
"""


def test_a_burst_of_sigterms_stops_a_process_that_holds_the_stop_lock() -> None:
    for _ in range(5):
        child = subprocess.Popen([sys.executable, "-c", CHILD], cwd=ROOT, stdout=subprocess.PIPE, text=True)
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            for _ in range(20):
                child.send_signal(signal.SIGTERM)
                time.sleep(0.001)
            out, _ = child.communicate(timeout=10)
        finally:
            child.kill()
            child.wait()
        assert out.strip() == "stopped"
        assert child.returncode in (0, -signal.SIGTERM)  # a late SIGTERM may meet the exiting interpreter's defaults


def test_restore_puts_back_the_previous_handler_and_wakeup_socket() -> None:
    called = threading.Event()
    before = signal.getsignal(signal.SIGUSR1)
    restore = stop_on_signals(called.set, (signal.SIGUSR1,))
    try:
        signal.raise_signal(signal.SIGUSR1)
        assert called.wait(5.0)
    finally:
        restore()
    assert signal.getsignal(signal.SIGUSR1) == before
    assert signal.set_wakeup_fd(-1) == -1  # none was set before
