"""Map change announcements between the server instances of one cluster.

After a write to a map (its metadata, landmarks, beacons or occupancy grid) has committed to
the shared store, the instance that made it publishes one :class:`MapChanged` on
``<prefix>/cluster/<c>/events/maps`` (:meth:`server.protocol.keys.Keys.cluster_map_events`).
The announcement says only *which* map changed, to which store revision, how, and who
wrote it: a receiver re-reads the map from the store (the store is the truth) and never
uses the payload's content beyond deciding whether that re-read is needed.

Encoded as a MessagePack map like every bus message (:mod:`server.protocol.messages`),
Zenoh encoding ``application/msgpack;beaconloc.MapChanged/1``.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, get_args

import msgspec

from . import bounds
from .ids import is_valid_id
from .messages import PROTOCOL_VERSION, ProtocolError, encoding_of

MapChangeKind = Literal[
    "map_created",
    "map_deleted",
    "landmarks_replaced",
    "beacon_created",
    "beacon_updated",
    "beacon_deleted",
    "grid_replaced",
    "grid_deleted",
]
"""What a write did to the map."""

MAP_CHANGE_KINDS: tuple[str, ...] = get_args(MapChangeKind)

MAX_ANNOUNCEMENT_BYTES = 1024
"""A larger payload is not decoded (an announcement is ~150 bytes)."""


class MapChanged(msgspec.Struct, frozen=True, kw_only=True):
    """One committed write to a map, announced to the other instances of the cluster.

    ``cluster``: the cluster id; ``origin``: the instance that wrote (its own
    announcements are ignored by it); ``map_id``: the map written; ``revision``: the map's
    store revision right after the write (``Store.revision``; 0 for ``map_deleted``, a
    deleted map has none); ``kind``: one of :data:`MAP_CHANGE_KINDS`; ``t``: the origin's
    wall clock (Unix s) when it announced (for latency figures only, never for ordering);
    ``mac``: its HMAC-SHA256 under the cluster key (:mod:`server.protocol.cluster_auth`;
    empty from an instance without one, which a receiver with a key ignores).
    """

    v: int = PROTOCOL_VERSION
    cluster: str
    origin: str
    map_id: str
    revision: int
    kind: str
    t: float
    mac: Annotated[bytes, msgspec.Meta(max_length=64)] = b""


MAP_CHANGED_ENCODING = encoding_of(MapChanged)
_decoder = msgspec.msgpack.Decoder(MapChanged)
_encoder = msgspec.msgpack.Encoder()


def encode_map_changed(msg: MapChanged) -> bytes:
    """MessagePack bytes of ``msg``."""
    return _encoder.encode(msg)


def decode_map_changed(payload: bytes) -> MapChanged:
    """Decode and validate an announcement; :class:`ProtocolError` saying which field is
    wrong and why."""
    if len(payload) > MAX_ANNOUNCEMENT_BYTES:
        raise ProtocolError(
            f"MapChanged: {len(payload)} bytes exceed {MAX_ANNOUNCEMENT_BYTES}", "bad_value"
        )
    try:
        msg = _decoder.decode(payload)
    except msgspec.ValidationError as err:
        raise ProtocolError(f"MapChanged: {err}", "invalid_field") from None
    except msgspec.DecodeError as err:
        raise ProtocolError(f"MapChanged: {err}", "undecodable") from None
    if msg.v != PROTOCOL_VERSION:
        raise ProtocolError(
            f"MapChanged: protocol version {msg.v} is not supported (expected {PROTOCOL_VERSION})",
            "bad_version",
        )
    for name in ("cluster", "origin", "map_id"):
        value = getattr(msg, name)
        if not is_valid_id(value):
            raise ProtocolError(
                f"MapChanged: field {name!r}: {value[:80]!r} must match [A-Za-z0-9_-]{{1,64}}",
                "bad_value",
            )
    if not 0 <= msg.revision <= bounds.INT64_MAX:
        raise ProtocolError(
            f"MapChanged: field 'revision': {msg.revision} is outside 0..2**63-1", "bad_value"
        )
    if msg.kind not in MAP_CHANGE_KINDS:
        raise ProtocolError(
            f"MapChanged: field 'kind': {msg.kind[:64]!r} is not one of {MAP_CHANGE_KINDS}",
            "bad_value",
        )
    if not math.isfinite(msg.t):
        raise ProtocolError("MapChanged: field 't' is not finite", "non_finite")
    return msg
