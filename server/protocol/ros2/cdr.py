"""CDR payloads of ROS 2 messages, through rosbags (little-endian XCDR1 with its 4-byte
encapsulation header ``00 01 00 00``, as rmw_zenoh sends them)."""

from __future__ import annotations

from typing import Any

from .interfaces import typestore


class CdrError(ValueError):
    """A payload that does not decode as the expected type."""


def encode(message: Any, type_name: str) -> bytes:
    """The CDR bytes of ``message`` (an instance of ``msg_class(type_name)``)."""
    return bytes(typestore().serialize_cdr(message, type_name))


def decode(payload: bytes, type_name: str) -> Any:
    """The message of type ``type_name`` in ``payload`` (CdrError if it is not one)."""
    try:
        return typestore().deserialize_cdr(payload, type_name)
    except Exception as err:  # rosbags raises struct, index and assertion errors
        raise CdrError(f"{type_name}: {type(err).__name__}: {err}") from None


def msg_class(type_name: str) -> Any:
    """The rosbags dataclass of ``type_name`` (fields as keyword arguments)."""
    return typestore().types[type_name]
