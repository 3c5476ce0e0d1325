"""Shared fixtures: free loopback endpoints and Zenoh sessions for tests that spawn services."""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from shared.runtime.zenoh_config import open_session
from shared.schemas import EpisodeResult

REPO = Path(__file__).resolve().parents[1]
os.environ.setdefault("NAVSTACK_REFERENCE_WORLDS", str(REPO.parent / "shared" / "reference_worlds"))


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def router(endpoint: str) -> Iterator[zenoh.Session]:
    session = open_session("router", listen=[endpoint])
    yield session
    session.close()


def peer(endpoint: str) -> zenoh.Session:
    return open_session("peer", connect=[endpoint])


def decode_protobuf(schema_name: str, schema_data: bytes, payload: bytes) -> Any:
    """A protobuf message (Foxglove's well-known schemas) decoded from its FileDescriptorSet schema."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for file in files.file:
        pool.Add(file)
    message = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))()
    message.ParseFromString(payload)
    return message


def successful_result(task: str, world: str = "E1", **fields: Any) -> EpisodeResult:
    """A plausible EpisodeResult of a successful episode, for tests of what consumes one."""
    values: dict[str, Any] = {
        "episode": 1,
        "world": world,
        "task": task,
        "seed": 0,
        "success": True,
        "collision": False,
        "timed_out": False,
        "goals_reached": 1,
        "goal_count": 1,
        "time_to_goal_s": 9.0,
        "path_length_m": 10.0,
        "elapsed_s": 9.0,
        "d0": 10.0,
        "d_remaining": 0.0,
        "commands": [],
        "scan_min_distances": [],
        "mpc_solve_ms": [],
        "wall_s": 3.0,
        "trajectory_digest": "0" * 64,
        "command_digest": "0" * 64,
    }
    return EpisodeResult(**{**values, **fields})
