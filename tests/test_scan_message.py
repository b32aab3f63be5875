"""The ``scan`` message: round trip, the decoded frame, each refusal naming its field, the
beam-count bound, and its key and topic."""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np
import pytest

from server.protocol import bounds
from server.protocol.keys import ROBOT_TOPICS, Keys
from server.protocol.messages import (
    LaserScan,
    ProtocolError,
    ScanFrame,
    decode,
    decode_scan,
    encode,
    encoding_of,
    f32,
)
from server.protocol.topics import INBOUND, decode_inbound, topic_of


def scan(b: int = 4, **fields: Any) -> LaserScan:
    """A scan of ``b`` beams over [-π/2, π/2], a sensor 0.2 m ahead of the robot's centre."""
    base: dict[str, Any] = {
        "robot_id": "r1",
        "seq": 3,
        "t": 12.5,
        "ranges": f32(np.linspace(0.5, 3.5, b)),
        "angle_min": -math.pi / 2,
        "angle_increment": math.pi / max(b - 1, 1),
        "range_min": 0.1,
        "range_max": 8.0,
        "sensor_x": 0.2,
        "sensor_y": 0.0,
        "sensor_theta": 0.0,
    }
    return LaserScan(**{**base, **fields})


def corrupt(message: LaserScan, **changes: Any) -> bytes:
    fields: dict[str, Any] = msgspec.msgpack.decode(encode(message))
    for name, value in changes.items():
        if value is ...:
            fields.pop(name)
        else:
            fields[name] = value
    return msgspec.msgpack.encode(fields)


def reject(payload: bytes, *words: str, kind: str | None = None) -> ProtocolError:
    """Both decoders refuse ``payload`` with the same error, which holds ``words``."""
    with pytest.raises(ProtocolError) as info:
        decode(LaserScan, payload)
    with pytest.raises(ProtocolError) as framed:
        decode_scan(payload)
    assert str(framed.value) == str(info.value)
    for word in words:
        assert word in str(info.value), f"{word!r} not in {info.value}"
    if kind is not None:
        assert info.value.kind == kind
    return info.value


def test_round_trip_and_the_frame() -> None:
    msg = scan(5, ranges=f32([0.5, math.inf, 9.5, 0.0, 2.25]))
    payload = encode(msg)
    assert decode(LaserScan, payload) == msg
    frame = decode_scan(payload)
    assert isinstance(frame, ScanFrame) and len(frame) == 5
    assert frame.ranges.dtype == np.float32 and frame.angles.dtype == np.float32
    np.testing.assert_array_equal(frame.ranges, [0.5, np.inf, 9.5, 0.0, 2.25])
    np.testing.assert_allclose(frame.angles, np.linspace(-math.pi / 2, math.pi / 2, 5), atol=1e-6)
    assert frame.sensor_pose == (0.2, 0.0, 0.0)
    assert (frame.range_min, frame.range_max) == (0.1, 8.0)
    assert (frame.robot_id, frame.seq, frame.t) == ("r1", 3, 12.5)
    assert not frame.ranges.flags.writeable and not frame.angles.flags.writeable


def test_the_wire_map_is_the_documented_one() -> None:
    fields = msgspec.msgpack.decode(encode(scan(2, ranges=f32([1.5, math.inf]))))
    assert set(fields) == {
        "v",
        "robot_id",
        "seq",
        "t",
        "ranges",
        "angle_min",
        "angle_increment",
        "range_min",
        "range_max",
        "sensor_x",
        "sensor_y",
        "sensor_theta",
    }
    # float32 little-endian: 1.5 is 0x3fc00000, +inf is 0x7f800000.
    assert fields["ranges"] == bytes.fromhex("0000c03f0000807f")
    assert encoding_of(LaserScan) == "application/msgpack;beaconloc.LaserScan/1"


def test_a_foreign_clients_map_decodes() -> None:
    payload = msgspec.msgpack.encode(
        {
            "v": 1,
            "robot_id": "r1",
            "seq": 0,
            "t": 1,
            "ranges": np.asarray([2.0], "<f4").tobytes(),
            "angle_min": 0,
            "angle_increment": -0.01,  # a clockwise scanner
            "range_min": 0,
            "range_max": 30,
            "sensor_x": 0,
            "sensor_y": 0,
            "sensor_theta": math.pi,  # mounted backwards
        }
    )
    frame = decode_scan(payload)
    assert frame.ranges.tolist() == [2.0] and frame.sensor_pose[2] == math.pi


def test_a_full_turn_scanner_passes() -> None:
    """360 beams 1° apart, and 1025 beams over a full turn whose increment was rounded up
    in float32 (as a ROS driver's ``LaserScan`` carries it)."""
    assert len(decode_scan(encode(scan(360, angle_increment=2 * math.pi / 360)))) == 360
    inc = float(np.float32(2 * math.pi / 1024))
    assert inc * 1024 > 2 * math.pi
    assert len(decode_scan(encode(scan(1025, angle_min=-math.pi, angle_increment=inc)))) == 1025


def test_ranges_above_range_max_mean_no_return_and_pass() -> None:
    frame = decode_scan(encode(scan(3, ranges=f32([8.5, 1e30, np.finfo(np.float32).max]))))
    assert (frame.ranges > frame.range_max).all()


@pytest.mark.parametrize("b", [1, 2, bounds.MAX_SCAN_BEAMS])
def test_beam_counts_within_the_bound_pass(b: int) -> None:
    assert len(decode_scan(encode(scan(b)))) == b


def test_the_beam_count_is_bounded() -> None:
    b = bounds.MAX_SCAN_BEAMS + 1
    reject(encode(scan(b)), f"{b} beams", "limit of 4096", kind="too_many_readings")
    reject(corrupt(scan(), ranges=b""), "'ranges'", "at least one beam", kind="bad_array")
    reject(corrupt(scan(), ranges=bytes(6)), "'ranges'", "6 bytes", "float32", kind="bad_array")


@pytest.mark.parametrize(
    ("values", "words", "kind"),
    [
        ([1.0, math.nan, 2.0], ("'ranges'", "beam 1 is NaN"), "non_finite"),
        ([1.0, 2.0, -0.5], ("'ranges'", "beam 2 is negative"), "bad_value"),
        ([-math.inf, 1.0, 1.0], ("'ranges'", "beam 0 is negative"), "bad_value"),
    ],
)
def test_bad_ranges_are_refused(values: list[float], words: tuple[str, ...], kind: str) -> None:
    reject(corrupt(scan(3), ranges=f32(values)), *words, kind=kind)


@pytest.mark.parametrize(
    ("fields", "words"),
    [
        ({"angle_increment": 0.0}, ("'angle_increment'", "must not be 0")),
        ({"angle_increment": math.nan}, ("'angle_increment'", "not finite")),
        ({"angle_increment": math.inf}, ("'angle_increment'", "not finite")),
        ({"angle_increment": 7.0}, ("'angle_increment'", "exceeds")),
        ({"angle_increment": 3.2}, ("'angle_increment'", "3 beams", "more than 2π")),
        ({"angle_increment": -3.2}, ("'angle_increment'", "more than 2π")),
        ({"angle_min": math.nan}, ("'angle_min'", "not finite")),
        ({"angle_min": 7.0}, ("'angle_min'", "exceeds")),
        ({"range_min": -0.1}, ("'range_min'", "negative")),
        ({"range_min": math.inf}, ("'range_min'", "not finite")),
        ({"range_max": math.nan}, ("'range_max'", "not finite")),
        ({"range_max": math.inf}, ("'range_max'", "not finite")),
        ({"range_min": 8.0}, ("'range_max'", "must exceed range_min")),
        ({"range_max": 0.05}, ("'range_max'", "must exceed range_min")),
        ({"range_max": 5000.0}, ("'range_max'", "exceeds 1000 m")),
        ({"sensor_x": 11.0}, ("'sensor_x'", "exceeds 10 m")),
        ({"sensor_y": -1e300}, ("'sensor_y'",)),
        ({"sensor_x": math.nan}, ("'sensor_x'", "not finite")),
        ({"sensor_theta": math.inf}, ("'sensor_theta'", "not finite")),
        ({"sensor_theta": 7.0}, ("'sensor_theta'", "exceeds")),
        ({"t": math.nan}, ("'t'", "not finite")),
        ({"robot_id": "a/b"}, ("'robot_id'",)),
        ({"v": 2}, ("version 2",)),
        ({"sensor_theta": ...}, ("missing required field `sensor_theta`",)),
        ({"ranges": [1.0, 2.0]}, ("`$.ranges`", "bytes")),
    ],
)
def test_bad_fields_are_refused_naming_the_field(fields: dict[str, Any], words: tuple) -> None:
    reject(corrupt(scan(3), **fields), *words)


def test_a_single_beam_may_have_any_small_increment() -> None:
    assert len(decode_scan(encode(scan(1, angle_increment=6.0)))) == 1


def test_the_key_and_topic() -> None:
    assert "scan" in ROBOT_TOPICS
    assert INBOUND["scan"] is LaserScan  # the server subscribes to it
    frame = decode_inbound("scan", encode(scan(3)))  # one decoder: decode_scan's
    assert isinstance(frame, ScanFrame) and len(frame) == 3
    assert Keys().robot("r1", "scan") == "beaconloc/robot/r1/scan"
    assert Keys().parse_robot("beaconloc/robot/r1/scan") == ("r1", "scan")
    assert topic_of(scan()) == "scan" == topic_of(decode_scan(encode(scan())))
