"""Record a stack instance's bus traffic to MCAP for Foxglove.

Every message under ``<ns>/`` is written as JSON with its pydantic JSON schema (MCAP's
``jsonschema`` encoding, which Foxglove reads natively); binary fields (clouds, grids) are base64
per pydantic's JSON mode. Topics are the Zenoh keys.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from pathlib import Path

import zenoh
from mcap.writer import Writer

from shared.schemas import (
    Clock,
    EpisodeResult,
    EpisodeStart,
    Goal,
    Health,
    Message,
    MessageError,
    MpcPlan,
    NavGraphMsg,
    OccupancyGridMsg,
    PathMsg,
    PointCloud,
    Pose2D,
    Ready,
    StackKeys,
    VelocityCommand,
    decode,
)


def topic_models(keys: StackKeys) -> dict[str, type[Message]]:
    """The message model of every msgpack key of a stack instance."""
    models: dict[str, type[Message]] = {
        keys.cloud: PointCloud,
        keys.odom_raw: Pose2D,
        keys.pose: Pose2D,
        keys.grid: OccupancyGridMsg,
        keys.graph: NavGraphMsg,
        keys.goal: Goal,
        keys.path: PathMsg,
        keys.plan: MpcPlan,
        keys.cmd_vel: VelocityCommand,
        keys.clock: Clock,
        keys.episode_start: EpisodeStart,
        keys.episode_result: EpisodeResult,
    }
    return models


class McapRecorder:
    """Subscribes to ``<ns>/**`` and writes each decodable message; a writer thread does the I/O."""

    def __init__(self, session: zenoh.Session, keys: StackKeys, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="navstack")
        self._models = topic_models(keys)
        self._health_prefix = keys.health("")
        self._ready_prefix = keys.ready("")
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, int] = {}
        self._queue: queue.SimpleQueue[tuple[str, bytes, int] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()
        self._subscriber = session.declare_subscriber(f"{keys.namespace}/**", self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    def _model(self, key: str) -> type[Message] | None:
        if key.startswith(self._health_prefix):
            return Health
        if key.startswith(self._ready_prefix):
            return Ready
        return self._models.get(key)

    def _channel(self, key: str, model: type[Message]) -> int:
        if key not in self._channels:
            if model not in self._schemas:
                self._schemas[model] = self._writer.register_schema(
                    name=model.__name__, encoding="jsonschema", data=json.dumps(model.model_json_schema()).encode()
                )
            self._channels[key] = self._writer.register_channel(
                topic=key, message_encoding="json", schema_id=self._schemas[model]
            )
        return self._channels[key]

    def _drain(self) -> None:
        while (item := self._queue.get()) is not None:
            key, payload, stamp_ns = item
            model = self._model(key)
            if model is None:
                continue
            try:
                message = decode(payload, model, key)
            except MessageError:
                continue  # a bad payload is the producer's error, counted there; the record goes on
            self._writer.add_message(
                channel_id=self._channel(key, model),
                log_time=stamp_ns,
                publish_time=stamp_ns,
                data=message.model_dump_json().encode(),
            )

    def close(self) -> None:
        self._subscriber.undeclare()
        self._queue.put(None)
        self._thread.join(timeout=30)
        self._writer.finish()
        self._file.close()
