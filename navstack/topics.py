"""The message model behind each key of a stack instance, and readable forms of its messages.

One table for every tool that reads the bus: ``navstack echo``, the MCAP recorder and the Foxglove
bridge.
"""

from __future__ import annotations

import json
from typing import Any

from shared.schemas import (
    Clock,
    EpisodeResult,
    EpisodeStart,
    Goal,
    Health,
    Message,
    MpcPlan,
    NavGraphMsg,
    OccupancyGridMsg,
    PathMsg,
    PointCloud,
    Pose2D,
    Ready,
    StackKeys,
    VelocityCommand,
)

SUMMARY_ITEMS = 3  # items of a long list shown in a summary
LONG_LIST = 8  # lists longer than this are summarised unless asked in full


def topic_models(keys: StackKeys) -> dict[str, type[Message]]:
    """The message model of every fixed msgpack key of a stack instance."""
    return {
        keys.cloud: PointCloud,
        keys.odom_raw: Pose2D,
        keys.pose: Pose2D,
        keys.grid: OccupancyGridMsg,
        keys.graph: NavGraphMsg,
        keys.goal: Goal,
        keys.path: PathMsg,
        keys.plan: MpcPlan,
        keys.cmd_raw: VelocityCommand,
        keys.cmd_vel: VelocityCommand,
        keys.clock: Clock,
        keys.episode_start: EpisodeStart,
        keys.episode_result: EpisodeResult,
    }


def model_of(keys: StackKeys, key: str) -> type[Message] | None:
    """The model of ``key`` (health and ready keys per service included); None for other keys."""
    if key.startswith(keys.health("")):
        return Health
    if key.startswith(keys.ready("")):
        return Ready
    return topic_models(keys).get(key)


def _summary(value: Any) -> Any:
    if isinstance(value, bytes):
        return f"<{len(value)} bytes>"
    if isinstance(value, dict):
        return {k: _summary(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        items = [_summary(v) for v in value[: SUMMARY_ITEMS if len(value) > LONG_LIST else len(value)]]
        return [*items, f"... {len(value)} items"] if len(value) > LONG_LIST else items
    return value


def message_dict(message: Message, full: bool = False) -> dict[str, Any]:
    """The message as JSON-ready data: binary fields base64 and every list in full when ``full``,
    otherwise byte counts and the first few items of long lists."""
    if full:
        data: dict[str, Any] = message.model_dump(mode="json")
        return data
    return {k: _summary(v) for k, v in message.model_dump(mode="python").items()}


def _flat(data: dict[str, Any], prefix: str = "") -> list[str]:
    parts = []
    for name, value in data.items():
        if name == "v":
            continue
        if isinstance(value, dict) and value:
            parts += _flat(value, f"{prefix}{name}.")
        elif isinstance(value, float):
            parts.append(f"{prefix}{name}={value:.3f}" if abs(value) >= 1e4 else f"{prefix}{name}={value:.4g}")
        else:
            parts.append(f"{prefix}{name}={json.dumps(value) if isinstance(value, list | str) else value}")
    return parts


def message_line(key: str, message: Message, full: bool = False) -> str:
    """One readable line: the key, then field=value pairs (nested fields dotted)."""
    return f"{key}  " + " ".join(_flat(message_dict(message, full)))
