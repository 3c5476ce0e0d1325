"""`navstack run --record`: a recording read back with the mcap package holds Foxglove's schemas on the
cloud, grid, scene and transform channels, the raw messages on their keys, and log time = sim time."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from navstack.foxglove_bridge import LogClock, goal_from_pose_json
from shared.schemas import Header
from tests.conftest import REPO, decode_protobuf

pytestmark = [pytest.mark.integration, pytest.mark.timeout(900)]


def test_recording_has_foxglove_schemas_and_sim_time(endpoint: str, tmp_path: Path) -> None:
    mcap = tmp_path / "run.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "navstack.cli", "run", "--world", "E2", "--suite", "smoke"]
        + ["--zenoh-listen", endpoint, "--record", str(mcap), "--json", str(tmp_path / "r.json")]
        + ["--log-dir", str(tmp_path / "logs")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (task,) = json.loads((tmp_path / "r.json").read_text())["tasks"]
    messages: dict[str, list[tuple[Any, int]]] = defaultdict(list)
    schemas: dict[str, tuple[str, str]] = {}
    with open(mcap, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            schemas[channel.topic] = (schema.name, schema.encoding)
            if schema.encoding == "protobuf":
                decoded = decode_protobuf(schema.name, schema.data, message.data)
            else:
                decoded = json.loads(message.data)
            messages[channel.topic].append((decoded, message.log_time))
    assert schemas["/nav/cloud"] == ("foxglove.PointCloud", "protobuf")
    assert schemas["/nav/grid"] == ("foxglove.Grid", "protobuf")
    assert schemas["/nav/scene"] == ("foxglove.SceneUpdate", "protobuf")
    assert schemas["/nav/tf"] == ("foxglove.FrameTransform", "protobuf")
    assert schemas["nav/sensors/cloud"] == ("PointCloud", "jsonschema")  # the raw messages stay
    for topic in ("/nav/cloud", "/nav/grid", "/nav/tf"):
        for decoded, log_time in messages[topic]:
            assert decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos == log_time
    # Sim time: one cloud per 0.1 s of sim time from 0, up to the episode's end (not wall time).
    cloud_times = sorted(t for _, t in messages["nav/sensors/cloud"])
    assert cloud_times[0] == 0
    assert all(abs(t / 1e8 - round(t / 1e8)) < 1e-3 for t in cloud_times)
    assert math.isclose(cloud_times[-1] / 1e9, task["elapsed_s"], abs_tol=0.15)
    for raw, log_time in messages["nav/odom/pose"]:
        assert log_time == round(raw["header"]["stamp"] * 1e9)
    cloud, _ = messages["/nav/cloud"][-1]
    assert cloud.point_stride == 12 and [f.name for f in cloud.fields] == ["x", "y", "z"]
    assert len(cloud.data) % 12 == 0 and cloud.data and cloud.frame_id == "odom"
    grid, _ = messages["/nav/grid"][-1]
    assert grid.column_count > 0 and len(grid.data) == grid.row_stride * (len(grid.data) // grid.row_stride)
    transform, _ = messages["/nav/tf"][-1]
    assert (transform.parent_frame_id, transform.child_frame_id) == ("odom", "base_link")
    entities = {e.id for update, _ in messages["/nav/scene"] for e in update.entities}
    assert {"footprint", "path", "prediction", "graph", "goal"} <= entities


def test_log_clock_lays_lock_step_episodes_end_to_end() -> None:
    clock = LogClock()
    assert clock.log_time(Header(stamp=0.0, tick=0, episode=1)) == 0
    assert clock.log_time(Header(stamp=4.0, tick=80, episode=1)) == 4_000_000_000
    assert clock.log_time(None) == 4_000_000_000  # no stamp: the newest
    assert clock.log_time(Header(stamp=0.5, tick=10, episode=2)) == 5_500_000_000  # 1 s after episode 1
    assert clock.log_time(Header(stamp=3.9, tick=78, episode=1)) == 3_900_000_000  # a late message of episode 1
    assert clock.log_time(Header(stamp=1.7e9, tick=-1)) == 1_700_000_000_000_000_000  # real time: wall clock


def test_goal_from_foxglove_pose() -> None:
    yaw = 0.7
    pose = {
        "pose": {
            "position": {"x": 1.5, "y": -2.0, "z": 0},
            "orientation": {"z": math.sin(yaw / 2), "w": math.cos(yaw / 2)},
        }
    }
    goal = goal_from_pose_json(json.dumps(pose).encode())
    assert (goal.x, goal.y) == (1.5, -2.0) and math.isclose(goal.yaw or 0.0, yaw) and not goal.cancel
    for bad in (b"not json", b"{}", b'{"position": {"x": "a", "y": 1}}', b'{"position": {"x": NaN, "y": 1}}'):
        with pytest.raises(ValueError):
            goal_from_pose_json(bad)
