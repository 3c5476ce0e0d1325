"""Our Zenoh settings on real sessions through a real router."""

from __future__ import annotations

import threading
import time

import pytest
import zenoh

from shared.runtime.zenoh_config import open_session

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
