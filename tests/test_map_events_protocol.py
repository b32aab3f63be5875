"""The map change announcement (server/protocol/map_events.py): its wire form, its
validation (each bad field named), and its key beside the membership keys."""

from __future__ import annotations

from typing import Any

import msgspec
import pytest

from server.bus.keyexpr import intersects
from server.protocol.keys import Keys
from server.protocol.map_events import (
    MAP_CHANGE_KINDS,
    MAP_CHANGED_ENCODING,
    MapChanged,
    decode_map_changed,
    encode_map_changed,
)
from server.protocol.messages import ProtocolError

GOOD: dict[str, Any] = {
    "v": 1,
    "cluster": "c1",
    "origin": "s1a",
    "map_id": "paper",
    "revision": 42,
    "kind": "beacon_created",
    "t": 1766050000.5,
}


def test_round_trip_is_a_plain_msgpack_map() -> None:
    for kind in MAP_CHANGE_KINDS:
        msg = MapChanged(**{**GOOD, "kind": kind})
        raw = encode_map_changed(msg)
        assert decode_map_changed(raw) == msg
        # any language's msgpack; ``mac`` empty: unsigned (an instance without a key)
        assert msgspec.msgpack.decode(raw) == {**GOOD, "kind": kind, "mac": b""}
    assert MAP_CHANGED_ENCODING == "application/msgpack;beaconloc.MapChanged/1"


@pytest.mark.parametrize(
    ("change", "says"),
    [
        ({"v": 2}, "protocol version 2"),
        ({"cluster": "a/b"}, "'cluster'"),
        ({"origin": ""}, "'origin'"),
        ({"map_id": "x" * 65}, "'map_id'"),
        ({"map_id": "**"}, "'map_id'"),
        ({"revision": -1}, "'revision'"),
        ({"kind": "drop"}, "'kind'"),
        ({"t": float("nan")}, "'t'"),
        ({"revision": "7"}, "revision"),
    ],
)
def test_a_bad_field_is_named(change: dict[str, Any], says: str) -> None:
    raw = msgspec.msgpack.encode({**GOOD, **change})
    with pytest.raises(ProtocolError, match=says.replace("*", r"\*")):
        decode_map_changed(raw)


def test_missing_fields_garbage_and_oversize_are_refused() -> None:
    missing = {k: v for k, v in GOOD.items() if k != "map_id"}
    with pytest.raises(ProtocolError, match="map_id") as info:
        decode_map_changed(msgspec.msgpack.encode(missing))
    assert info.value.kind == "invalid_field"
    with pytest.raises(ProtocolError) as info:
        decode_map_changed(b"\xc1")
    assert info.value.kind == "undecodable"
    with pytest.raises(ProtocolError, match="exceed"):
        decode_map_changed(msgspec.msgpack.encode({**GOOD, "origin": "x" * 2000}))


def test_the_key_is_cluster_scoped_and_never_a_member_key() -> None:
    keys = Keys("site/b")
    key = keys.cluster_map_events("c1")
    assert key == "site/b/cluster/c1/events/maps"
    assert not intersects(keys.cluster_members("c1"), key)  # an instance named "events"...
    assert not intersects(keys.cluster_members("c1"), keys.cluster_map_events("c2"))
    assert keys.parse_cluster_member("c1", key) is None
    with pytest.raises(ValueError, match="cluster id"):
        keys.cluster_map_events("c/1")
