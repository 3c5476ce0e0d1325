"""The Foxglove bridge on a real Zenoh router, without a stack: service errors become foxglove.Log,
and a server without a client subscribes to nothing heavy (the stack's cloud has no listener)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import zenoh
from mcap.reader import make_reader
from websockets.sync.client import connect
from websockets.typing import Subprotocol

from navstack.foxglove_bridge import FoxgloveBridge
from shared.footprint import Footprint
from shared.schemas import Health, StackKeys, encode
from tests.conftest import decode_protobuf, peer


def _matching(publisher: zenoh.Publisher) -> bool:
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


def _until(predicate: Any, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_service_errors_become_foxglove_logs(router: zenoh.Session, endpoint: str, tmp_path: Path) -> None:
    keys = StackKeys("fx")
    bridge = FoxgloveBridge(peer(endpoint), keys, Footprint())
    bridge.record(tmp_path / "log.mcap")
    stack = peer(endpoint)
    try:
        publisher = stack.declare_publisher(keys.health("mapper"))
        assert _until(lambda: _matching(publisher))
        for error in ("", "grid: bad cloud", "grid: bad cloud", "planner timeout"):
            publisher.put(encode(Health(service="mapper", pid=1, stamp=time.time(), uptime_s=1.0, last_error=error)))
            time.sleep(0.1)
        time.sleep(0.5)
    finally:
        stack.close()
        bridge.close()
    logs = []
    with open(tmp_path / "log.mcap", "rb") as stream:
        for schema, _channel, message in make_reader(stream).iter_messages(topics=["/fx/log"]):
            assert schema.name == "foxglove.Log"
            logs.append(decode_protobuf(schema.name, schema.data, message.data))
    assert [(log.name, log.message) for log in logs] == [("mapper", "grid: bad cloud"), ("mapper", "planner timeout")]


def test_server_without_client_listens_to_no_cloud(router: zenoh.Session, endpoint: str) -> None:
    keys = StackKeys("fx")
    bridge = FoxgloveBridge(peer(endpoint), keys, Footprint())
    port = bridge.serve("127.0.0.1", 0)
    stack = peer(endpoint)
    try:
        cloud = stack.declare_publisher(keys.cloud)
        time.sleep(1.0)
        assert not _matching(cloud)  # nobody receives the stack's clouds
        with connect(f"ws://127.0.0.1:{port}", subprotocols=[Subprotocol("foxglove.sdk.v1")]) as ws:
            channels: dict[str, Any] = {}
            while "/fx/cloud" not in channels:
                message = json.loads(ws.recv(timeout=10))
                if message["op"] == "advertise":
                    channels.update({c["topic"]: c for c in message["channels"]})
            assert "fx/sensors/cloud" in channels  # the raw key is advertised before it is heard
            ws.send(
                json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channels["/fx/cloud"]["id"]}]})
            )
            assert _until(lambda: _matching(cloud))  # a client: the bridge subscribes
            ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": [1]}))
            assert _until(lambda: not _matching(cloud))  # and lets go again
    finally:
        stack.close()
        bridge.close()
