"""The one codec of the bus: pydantic model <-> msgpack bytes.

``decode`` turns every way a payload can be bad (not msgpack, not a map, wrong schema version,
failed validation) into one ``MessageError`` that names the key and the reason, so a service can
count and log it and keep serving.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from shared.schemas.messages import SCHEMA_VERSION, Message

M = TypeVar("M", bound=Message)


class MessageError(ValueError):
    """A payload that is not a valid message of the expected model."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key}: {reason}")
        self.key = key
        self.reason = reason


def encode(message: Message, sent: tuple[float, float] | None = None) -> bytes:
    """msgpack bytes of a message (bytes fields stay binary).

    ``sent`` = (sent_s, work_ms) stamps the header, if the message has one, on the wire only
    (``Header.sent_s``, ``Header.work_ms``: benchmarks); the message object is left as it is.
    """
    data = message.model_dump(mode="python")
    header = data.get("header")
    if sent is not None and isinstance(header, dict):
        header["sent_s"], header["work_ms"] = sent
    return msgpack.packb(data, use_bin_type=True)


def _first_error(error: ValidationError) -> str:
    first = error.errors()[0]
    where = ".".join(str(part) for part in first["loc"]) or "<message>"
    return f"invalid {where}: {first['msg']}"


def decode(payload: bytes | bytearray | memoryview, model: type[M], key: str = "<payload>") -> M:
    """Parse and validate ``payload`` as ``model``; raises ``MessageError`` naming ``key``."""
    try:
        obj: Any = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as error:
        raise MessageError(key, f"not msgpack ({type(error).__name__})") from None
    if not isinstance(obj, dict):
        raise MessageError(key, f"expected a map, got {type(obj).__name__}")
    version = obj.get("v")
    if version != SCHEMA_VERSION:
        raise MessageError(key, f"schema version {version!r}, expected {SCHEMA_VERSION}")
    try:
        return model.model_validate(obj)
    except ValidationError as error:
        raise MessageError(key, f"{model.__name__}: {_first_error(error)}") from None
