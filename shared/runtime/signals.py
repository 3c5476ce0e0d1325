"""Stop requests from SIGTERM/SIGINT, taken off the signal handler.

A Python signal handler runs on the main thread between two bytecodes, also while that thread
holds a lock, so a handler that takes a lock the main thread may hold deadlocks. ``Event.set``
takes one: a second SIGTERM that came while the first handler was inside ``stop.set()`` (as
``timeout`` sends, to the process and to its group) hung ``navstack tune`` for good.

``stop_on_signals`` therefore installs handlers that do nothing in Python; the interpreter's own C
handler writes each signal's number to a wakeup socket (``signal.set_wakeup_fd``), and a thread of
its own reads it and calls ``stop``, an ordinary call on an ordinary thread.
"""

from __future__ import annotations

import signal
import socket
import threading
from collections.abc import Callable, Sequence
from typing import Any

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


def _ignore(*_: Any) -> None:
    """The Python-level handler: the wakeup socket carries the signal (see the module docstring)."""


def stop_on_signals(stop: Callable[[], None], signals: Sequence[signal.Signals] = STOP_SIGNALS) -> Callable[[], None]:
    """Call ``stop`` on a thread of its own each time one of ``signals`` arrives; call this on the
    main thread. Returns a function that puts back the previous handlers and wakeup socket."""
    receiver, sender = socket.socketpair()
    sender.setblocking(False)
    previous_fd = signal.set_wakeup_fd(sender.fileno(), warn_on_full_buffer=False)
    previous = {number: signal.signal(number, _ignore) for number in signals}
    wanted = {int(number) for number in signals}

    def relay(receiver: socket.socket, _sender: socket.socket) -> None:  # the thread keeps both open
        while True:
            try:
                received = receiver.recv(64)
            except OSError:  # closed by restore
                return
            if not received:
                return
            if wanted.intersection(received):
                stop()

    threading.Thread(target=relay, args=(receiver, sender), name="signals", daemon=True).start()

    def restore() -> None:
        signal.set_wakeup_fd(previous_fd)
        for number, handler in previous.items():
            signal.signal(number, handler)
        sender.close()
        receiver.shutdown(socket.SHUT_RDWR)
        receiver.close()

    return restore
