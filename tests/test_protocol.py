"""The wire contract: message round trips, decode errors that name the field, encoding
strings, and key expressions."""

from __future__ import annotations

import math
import re
from typing import Any, get_args

import msgspec
import numpy as np
import pytest

from server.protocol.keys import DEFAULT_PREFIX, ROBOT_TOPICS, Keys, check_id
from server.protocol.messages import (
    MAX_POSE_MODES,
    MAX_READINGS,
    PROTOCOL_VERSION,
    BeaconObservations,
    LandmarkObservations,
    LaserScan,
    Message,
    Odometry,
    PoseMode,
    PoseReport,
    ProtocolError,
    RobotCommand,
    Truth,
    VisualFeatures,
    decode,
    encode,
    encoding_of,
    f32,
    f64,
    f64_array,
    i64,
    i64_array,
    visual_arrays,
    visual_fields,
)

ALL_TYPES = get_args(Message)  # every message type of the protocol


def examples() -> list[Message]:
    return [
        Odometry(robot_id="r1", seq=7, t=0.7, dx=0.04, dy=0.0, dtheta=0.01),
        LandmarkObservations(
            robot_id="r1",
            seq=3,
            t=1.25,
            ids=i64([4, -1, 17]),
            ranges=f64([1.5, 2.25, 0.0]),
            bearings=f64([0.1, -0.7, math.pi]),
        ),
        LandmarkObservations(robot_id="r1", seq=4, t=1.5, ids=b"", ranges=b"", bearings=b""),
        BeaconObservations(
            robot_id="r_2", seq=0, t=2.0, ids=["b1", "b7"], rssi=f64([-61.5, np.nan])
        ),
        BeaconObservations(robot_id="r-3", seq=1, t=2.1, ids=[], rssi=b""),
        Truth(robot_id="r1", seq=9, t=0.9, x=1.0, y=-2.0, theta=3.0),
        PoseReport(
            robot_id="r1",
            seq=12,
            t=0.9,
            mean=f64([1.0, -2.0, 0.5]),
            cov=f64(np.eye(3).ravel() * 0.01),
            position_std=0.14,
            heading_std=0.1,
            health="tracking",
            n_particles=800,
            map_id="paper-20",
            server_time=1_700_000_000.25,
        ),
        RobotCommand(robot_id="r1", seq=0, t=5.0, kind="kidnap", x=1.0, y=2.0, theta=-1.5),
        RobotCommand(robot_id="r1", seq=1, t=6.0, kind="kidnap"),
        VisualFeatures(
            robot_id="r1",
            seq=5,
            t=1.3,
            **visual_fields([[2.0, 0.5, 1.2], [4.5, -1.0, 0.3]], np.arange(256) % 256),
        ),
        VisualFeatures(robot_id="r1", seq=6, t=1.4, points=b"", descriptors=b""),
        ambiguous_report(),
        LaserScan(
            robot_id="r1",
            seq=2,
            t=1.45,
            ranges=f32([1.25, math.inf, 3.5]),
            angle_min=-0.5,
            angle_increment=0.5,
            range_min=0.05,
            range_max=12.0,
            sensor_x=0.15,
            sensor_y=0.0,
            sensor_theta=0.0,
        ),
    ]


def pose_mode(xy: tuple[float, float], weight: float, *, var: float = 0.04) -> PoseMode:
    return PoseMode(
        mean=f64([xy[0], xy[1], 0.5]), cov=f64(np.diag([var, var, 0.01]).ravel()), weight=weight
    )


def ambiguous_report(**fields: Any) -> PoseReport:
    """A report of two hypotheses of weight 0.5 each, 6 m apart."""
    base: dict[str, Any] = {
        "robot_id": "r1",
        "seq": 13,
        "t": 1.0,
        "mean": f64([1.0, -2.0, 0.5]),
        "cov": f64(np.diag([9.04, 0.04, 0.01]).ravel()),
        "position_std": 3.0,
        "heading_std": 0.1,
        "health": "ambiguous",
        "n_particles": 800,
        "map_id": "paper-20",
        "server_time": 1_700_000_000.5,
        "modes": (pose_mode((1.0, -2.0), 0.5), pose_mode((7.0, -2.0), 0.5)),
    }
    return PoseReport(**{**base, **fields})


def raw(message: Message) -> dict[str, Any]:
    """The message as the plain MessagePack map a foreign client would build."""
    out: dict[str, Any] = msgspec.msgpack.decode(encode(message))
    return out


def corrupt(message: Message, **changes: Any) -> bytes:
    """``message``'s map with fields changed (a value of ``...`` removes the field)."""
    fields = raw(message)
    for name, value in changes.items():
        if value is ...:
            fields.pop(name)
        else:
            fields[name] = value
    return msgspec.msgpack.encode(fields)


def odom() -> Odometry:
    return Odometry(robot_id="r1", seq=7, t=0.7, dx=0.04, dy=0.0, dtheta=0.01)


def landmarks(k: int = 2) -> LandmarkObservations:
    return LandmarkObservations(
        robot_id="r1",
        seq=1,
        t=1.0,
        ids=i64(range(k)),
        ranges=f64(np.full(k, 2.0)),
        bearings=f64(np.zeros(k)),
    )


# -- round trips ------------------------------------------------------------------------------


@pytest.mark.parametrize("message", examples(), ids=lambda m: type(m).__name__)
def test_round_trip(message: Message) -> None:
    message_type: type[Any] = type(message)
    payload = encode(message)
    back = decode(message_type, payload)
    assert type(back) is message_type
    assert encode(back) == payload  # bytes, because NaN != NaN
    if not isinstance(message, BeaconObservations):  # the one example holding a NaN
        assert back == message


def test_every_message_is_a_map_with_version_and_header() -> None:
    for message in examples():
        fields = raw(message)
        assert fields["v"] == PROTOCOL_VERSION == 1
        assert {"robot_id", "seq", "t"} <= set(fields)
        assert set(fields) == set(message.__struct_fields__)


def test_arrays_are_raw_little_endian_bytes() -> None:
    lm = examples()[1]
    assert isinstance(lm, LandmarkObservations)
    fields = raw(lm)
    assert fields["ids"] == (4).to_bytes(8, "little") + (-1).to_bytes(8, "little", signed=True) + (
        17
    ).to_bytes(8, "little")
    assert np.array_equal(f64_array("ranges", fields["ranges"]), [1.5, 2.25, 0.0])
    assert np.array_equal(i64_array("ids", lm.ids), [4, -1, 17])
    assert f64([1.0]) == b"\x00\x00\x00\x00\x00\x00\xf0\x3f"


def test_worked_example_bytes_of_docs() -> None:
    """docs/protocol.md quotes these bytes; keep the two in step."""
    expected = bytes.fromhex(
        "87a17601a8726f626f745f6964a27231a373657107a174cb3fe6666666666666"
        "a26478cb3fa47ae147ae147ba26479cb0000000000000000"
        "a6647468657461cb3f847ae147ae147b"
    )
    assert encode(odom()) == expected
    assert decode(Odometry, expected) == odom()


def test_foreign_client_map_decodes() -> None:
    """Field order does not matter, ints are accepted for floats, unknown fields are ignored."""
    payload = msgspec.msgpack.encode(
        {"dtheta": 0, "dy": 0, "dx": 1, "t": 3, "seq": 1, "robot_id": "r1", "v": 1, "extra": "x"}
    )
    msg = decode(Odometry, payload)
    assert msg == Odometry(robot_id="r1", seq=1, t=3.0, dx=1.0, dy=0.0, dtheta=0.0)
    assert isinstance(msg.t, float)


def test_robot_command_optional_pose_is_nil() -> None:
    fields = raw(RobotCommand(robot_id="r1", seq=0, t=0.0, kind="kidnap"))
    assert fields["x"] is None and fields["y"] is None and fields["theta"] is None


# -- encoding strings -------------------------------------------------------------------------


@pytest.mark.parametrize("message_type", ALL_TYPES, ids=lambda t: t.__name__)
def test_encoding_strings(message_type: type) -> None:
    assert encoding_of(message_type) == f"application/msgpack;beaconloc.{message_type.__name__}/1"


# -- decode errors name the field -------------------------------------------------------------


def reject(message_type: type[Any], payload: bytes, *words: str) -> ProtocolError:
    with pytest.raises(ProtocolError) as info:
        decode(message_type, payload)
    text = str(info.value)
    for word in words:
        assert word in text, f"{word!r} not in {text!r}"
    return info.value


def test_wrong_type_names_the_field() -> None:
    reject(Odometry, corrupt(odom(), t="now"), "`$.t`", "float")
    reject(Odometry, corrupt(odom(), seq=7.5), "`$.seq`", "int")
    reject(Odometry, corrupt(odom(), robot_id=5), "`$.robot_id`")
    reject(LandmarkObservations, corrupt(landmarks(), ids=[0, 1]), "`$.ids`", "bytes")
    reject(BeaconObservations, corrupt(examples()[3], ids="b1"), "`$.ids`")


def test_missing_field_is_named() -> None:
    reject(Odometry, corrupt(odom(), dx=...), "missing required field `dx`")
    reject(PoseReport, corrupt(examples()[6], health=...), "`health`")


def test_not_a_map_or_garbage_is_rejected() -> None:
    reject(Odometry, msgspec.msgpack.encode([1, "r1", 7, 0.7]), "Odometry", "object")
    reject(Odometry, b"\xc1", "Odometry", "malformed")
    reject(Odometry, b"", "Odometry")


def test_wrong_version_is_rejected() -> None:
    err = reject(Odometry, corrupt(odom(), v=2), "version 2", "expected 1")
    assert "Odometry" in str(err)
    reject(Truth, corrupt(examples()[5], v=0), "version 0")


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_rejected(value: float) -> None:
    reject(Odometry, corrupt(odom(), t=value), "'t'", "not finite")
    reject(Odometry, corrupt(odom(), dtheta=value), "'dtheta'")
    reject(Truth, corrupt(examples()[5], x=value), "'x'")
    reject(LandmarkObservations, corrupt(landmarks(), ranges=f64([value, 1.0])), "'ranges'")
    reject(LandmarkObservations, corrupt(landmarks(), bearings=f64([0.0, value])), "'bearings'")


def test_mismatched_array_lengths_are_rejected() -> None:
    reject(
        LandmarkObservations,
        corrupt(landmarks(2), bearings=f64([0.0])),
        "'ids', 'ranges', 'bearings'",
        "2, 2, 1",
    )
    reject(BeaconObservations, corrupt(examples()[3], rssi=f64([-60.0])), "'rssi'", "1 values")


def test_odd_byte_counts_are_rejected() -> None:
    reject(LandmarkObservations, corrupt(landmarks(1), ranges=bytes(7)), "'ranges'", "7 bytes")
    reject(LandmarkObservations, corrupt(landmarks(1), ids=bytes(12)), "'ids'", "int64")
    reject(BeaconObservations, corrupt(examples()[3], rssi=bytes(15)), "'rssi'")
    reject(PoseReport, corrupt(examples()[6], mean=f64([1.0, 2.0])), "'mean'/'cov'")
    reject(PoseReport, corrupt(examples()[6], cov=bytes(71)), "'mean'/'cov'")


def test_negative_range_is_rejected() -> None:
    reject(LandmarkObservations, corrupt(landmarks(2), ranges=f64([1.0, -0.5])), "'ranges'")


def test_too_many_readings_are_rejected() -> None:
    assert decode(LandmarkObservations, encode(landmarks(MAX_READINGS)))
    reject(LandmarkObservations, encode(landmarks(MAX_READINGS + 1)), "limit of 4096")
    n = MAX_READINGS + 1
    too_many = BeaconObservations(
        robot_id="r1", seq=0, t=0.0, ids=[f"b{i}" for i in range(n)], rssi=f64(np.zeros(n))
    )
    reject(BeaconObservations, encode(too_many), "limit of 4096")


def test_infinite_rssi_is_rejected_but_nan_is_not() -> None:
    reject(BeaconObservations, corrupt(examples()[3], rssi=f64([-60.0, -math.inf])), "'rssi'")
    assert math.isnan(f64_array("rssi", decode(BeaconObservations, encode(examples()[3])).rssi)[1])


@pytest.mark.parametrize("bad", ["", "a/b", "r*", "r$", "r?", "r 1", "é", "x" * 65])
def test_bad_robot_id_is_rejected(bad: str) -> None:
    reject(Odometry, corrupt(odom(), robot_id=bad), "'robot_id'")


def test_negative_seq_and_unknown_command_are_rejected() -> None:
    reject(Odometry, corrupt(odom(), seq=-1), "'seq'", "negative")
    reject(RobotCommand, corrupt(examples()[7], kind="reboot"), "'kind'", "reboot")


def test_protocol_error_is_a_value_error() -> None:
    assert issubclass(ProtocolError, ValueError)


# -- keys ------------------------------------------------------------------------------------


@pytest.mark.parametrize("topic", ROBOT_TOPICS)
def test_keys_build_and_parse_round_trip(topic: str) -> None:
    keys = Keys()
    key = keys.robot("robot_1-a", topic)
    assert key == f"beaconloc/robot/robot_1-a/{topic}"
    assert keys.parse_robot(key) == ("robot_1-a", topic)
    assert keys.all_robots(topic) == f"beaconloc/robot/*/{topic}"
    custom = Keys("lab/floor2")
    assert custom.parse_robot(custom.robot("r9", topic)) == ("r9", topic)
    assert keys.parse_robot(custom.robot("r9", topic)) is None


def test_keys_defaults_and_server_keys() -> None:
    assert Keys().prefix == DEFAULT_PREFIX == "beaconloc"
    assert Keys().server_alive("main") == "beaconloc/server/main/alive"
    assert Keys().all_servers_alive() == "beaconloc/server/*/alive"
    with pytest.raises(ValueError, match="server instance"):
        Keys().server_alive("a/b")


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "r$*", "r?x", "r#", "x" * 65, "r 1"])
def test_keys_reject_bad_ids(bad: str) -> None:
    with pytest.raises(ValueError, match="robot id"):
        Keys().robot(bad, "odom")
    with pytest.raises(ValueError):
        check_id(bad)


def test_check_id_accepts_valid_ids() -> None:
    for good in ("r1", "R", "robot_1", "a-b", "x" * 64):
        assert check_id(good) == good


@pytest.mark.parametrize("bad", ["r1\n", "\nr1", "r1\r\n"])
def test_one_id_rule_refuses_a_trailing_newline(bad: str) -> None:
    # The protocol's rule used to be re.match with "$", which let "r1\n" through while
    # the store (fullmatch) refused it; the store's rule won, for every id.
    from server.store.base import InvalidRecord
    from server.store.base import check_id as store_check_id

    with pytest.raises(ValueError, match="robot id"):
        check_id(bad)
    with pytest.raises(InvalidRecord, match="must match") as err:
        store_check_id("map.id", bad)
    assert err.value.field == "map.id"
    assert Keys().parse_robot(f"beaconloc/robot/{bad}/odom") is None
    raw = encode(Odometry(robot_id="r1", seq=0, t=0.0, dx=0.0, dy=0.0, dtheta=0.0))
    payload = raw.replace(b"\xa2r1", b"\xa3r1\n")
    with pytest.raises(ProtocolError) as perr:
        decode(Odometry, payload)
    assert perr.value.kind == "bad_robot_id"


def test_check_id_refuses_a_non_string() -> None:
    with pytest.raises(ValueError, match="must be a string"):
        check_id(7, "beacon id")  # type: ignore[arg-type]


@pytest.mark.parametrize("bad", ["", "/", "a/", "/a", "a//b", "a/*", "**", "a$b", "a?", "a#b"])
def test_keys_reject_bad_prefixes(bad: str) -> None:
    with pytest.raises(ValueError, match="prefix"):
        Keys(bad)


def test_keys_reject_unknown_topics() -> None:
    with pytest.raises(ValueError, match="unknown topic"):
        Keys().robot("r1", "odometry")
    with pytest.raises(ValueError, match="unknown topic"):
        Keys().all_robots("status")


@pytest.mark.parametrize(
    "key",
    [
        "beaconloc/robot/r1",  # no topic
        "beaconloc/robot/r1/odom/extra",  # too deep
        "beaconloc/robot/r1/status",  # unknown topic
        "beaconloc/robot/*/odom",  # a wildcard, not an id
        "beaconloc/server/s1/alive",
        "other/robot/r1/odom",
        "beaconlocx/robot/r1/odom",
    ],
)
def test_parse_robot_rejects_other_keys(key: str) -> None:
    assert Keys().parse_robot(key) is None


# -- visual features -----------------------------------------------------------------------------


def features(k: int = 3) -> VisualFeatures:
    rng = np.random.default_rng(0)
    return VisualFeatures(
        robot_id="r1",
        seq=0,
        t=1.0,
        **visual_fields(rng.uniform(-3, 3, (k, 3)), rng.integers(0, 256, (k, 128))),
    )


def test_visual_features_arrays_round_trip() -> None:
    msg = features(4)
    points, desc = visual_arrays(decode(VisualFeatures, encode(msg)))
    assert points.shape == (4, 3) and desc.shape == (4, 128) and desc.dtype == np.uint8
    np.testing.assert_array_equal(desc, np.frombuffer(msg.descriptors, np.uint8).reshape(4, 128))
    np.testing.assert_allclose(points, np.frombuffer(msg.points, "<f4").reshape(4, 3))


def test_visual_features_inconsistent_sizes_are_rejected() -> None:
    msg = features(3)
    with pytest.raises(ProtocolError, match=r"'points'.*whole number"):
        decode(VisualFeatures, corrupt(msg, points=msg.points[:-1]))
    with pytest.raises(ProtocolError, match=r"'descriptors'.*expected 384"):
        decode(VisualFeatures, corrupt(msg, descriptors=msg.descriptors[:-128]))
    bad = np.frombuffer(msg.points, "<f4").copy()
    bad[4] = np.nan
    with pytest.raises(ProtocolError, match="NaN"):
        decode(VisualFeatures, corrupt(msg, points=bad.tobytes()))
    huge = visual_fields(np.zeros((3000, 3)), np.zeros((3000, 128)))
    with pytest.raises(ProtocolError, match="exceed the limit"):
        decode(VisualFeatures, corrupt(msg, **huge))


# --------------------------------------------------------------------------- bounds (issue 11)


def _odom(**over: Any) -> Odometry:
    return Odometry(
        **{"robot_id": "r1", "seq": 1, "t": 1.0, "dx": 0.0, "dy": 0.0, "dtheta": 0.0, **over}
    )


def _landmarks(ranges: list[float], bearings: list[float]) -> LandmarkObservations:
    ids = i64(range(len(ranges)))
    return LandmarkObservations(
        robot_id="r1", seq=1, t=1.0, ids=ids, ranges=f64(ranges), bearings=f64(bearings)
    )


@pytest.mark.parametrize(
    ("message", "field"),
    [
        (_odom(dx=1e308), "dx"),
        (_odom(dy=-2e4), "dy"),
        (_odom(dtheta=1e300), "dtheta"),
        (_landmarks([1e300], [0.0]), "ranges"),
        (_landmarks([1.0], [1e300]), "bearings"),
        (BeaconObservations(robot_id="r1", seq=1, t=1.0, ids=["b"], rssi=f64([-1e308])), "rssi"),
        (
            BeaconObservations(robot_id="r1", seq=1, t=1.0, ids=["b" * 10_000], rssi=f64([np.nan])),
            "ids[0]",
        ),
        (Truth(robot_id="r1", seq=1, t=1.0, x=1e308, y=0.0, theta=0.0), "x"),
        (RobotCommand(robot_id="r1", seq=1, t=1.0, kind="kidnap", x=0.0, y=-1e200, theta=0.0), "y"),
        (
            VisualFeatures(
                robot_id="r1", seq=1, t=1.0, **visual_fields([[1e30, 0.0, 0.0]], np.zeros((1, 128)))
            ),
            "points",
        ),
    ],
)
def test_the_decoder_applies_the_global_caps(message: Message, field: str) -> None:
    """The bus decoder knows no map, so it holds values to the global caps of
    ``server.protocol.bounds`` (coordinates ±10 km, angles, RSSI, string lengths)."""
    with pytest.raises(ProtocolError, match=re.escape(f"'{field}'")) as err:
        decode(type(message), encode(message))
    assert err.value.kind == "bad_value"


def test_the_decoder_accepts_values_within_the_caps() -> None:
    for message in (
        _odom(dx=4.0, dy=-4.0, dtheta=3.1),
        _landmarks([29_000.0], [-6.0]),
        BeaconObservations(robot_id="r1", seq=1, t=1.0, ids=["b" * 64], rssi=f64([-120.0])),
        Truth(robot_id="r1", seq=1, t=1.0, x=1e4, y=-1e4, theta=900.0),
    ):
        assert decode(type(message), encode(message)) == message


def test_session_config_is_plain_data() -> None:
    from server.protocol.zenoh_config import TlsFiles, session_config

    items = dict(session_config(connect=[" tcp/h:7447 ", ""], wait_for_router=False))
    assert items["mode"] == "client"
    assert items["connect/endpoints"] == ["tcp/h:7447"]
    assert items["scouting/multicast/enabled"] is False
    assert items["scouting/gossip/enabled"] is False
    assert "connect/timeout_ms" not in items and "connect/retry" in items
    waiting = dict(session_config(connect=["tcp/h:7447"]))
    assert waiting["connect/timeout_ms"] == -1 and waiting["connect/exit_on_failure"] is False
    router = dict(session_config(mode="router", listen=["tcp/0.0.0.0:7447"]))
    assert "scouting/gossip/enabled" not in router and "connect/retry" not in router
    with pytest.raises(ValueError, match="connect endpoint"):
        session_config(connect=[" "])
    with pytest.raises(ValueError, match="mode"):
        session_config(mode="server", connect=["tcp/h:7447"])
    assert TlsFiles.from_env({}) is None
    assert TlsFiles.from_env({"BEACONLOC_ZENOH_TLS_ROOT_CA": ""}) is None
    assert TlsFiles.from_env({"BEACONLOC_ZENOH_TLS_ROOT_CA": "ca.pem"}) == TlsFiles("ca.pem")
    with pytest.raises(ValueError, match="key"):
        TlsFiles.from_env({"BEACONLOC_ZENOH_TLS_KEY": "k.pem"})


@pytest.mark.parametrize(
    ("fields", "where"),
    [
        ({"health": "exploded"}, "'health'"),
        ({"health": "x" * 10_000}, "'health'"),
        ({"mean": f64([math.nan, 0.0, 0.0])}, "'mean'/'cov'"),
        ({"mean": f64([1e9, 0.0, 0.0])}, "'mean'"),
        ({"cov": f64([math.inf] + [0.0] * 8)}, "'mean'/'cov'"),
        ({"position_std": math.nan}, "'position_std'"),
        ({"heading_std": -0.1}, "'heading_std'"),
        ({"server_time": math.inf}, "'server_time'"),
        ({"map_id": "m" * 65}, "'map_id'"),
        ({"map_id": ""}, "'map_id'"),
        ({"map_id": "a/b"}, "'map_id'"),
        ({"n_particles": -1}, "'n_particles'"),
        ({"n_particles": 10**7}, "'n_particles'"),
    ],
)
def test_a_forged_pose_report_is_rejected(fields: dict[str, object], where: str) -> None:
    reject(PoseReport, corrupt(examples()[6], **fields), where)


def test_the_pose_report_health_set_is_the_filters() -> None:
    from server.core.health import Health
    from server.protocol.messages import POSE_HEALTH

    assert set(POSE_HEALTH) == {h.value for h in Health}


def test_the_pose_mode_bound_is_the_filters() -> None:
    from server.core.modes import MAX_MODES

    assert MAX_POSE_MODES == MAX_MODES


def test_an_ambiguous_report_round_trips_with_its_modes() -> None:
    report = ambiguous_report()
    got = decode(PoseReport, encode(report))
    assert got == report and got.health == "ambiguous"
    assert [f64_array("mean", m.mean)[0] for m in got.modes] == [1.0, 7.0]
    assert raw(report)["modes"][1]["weight"] == 0.5  # a list of maps on the wire


def test_a_pose_report_without_modes_still_decodes() -> None:
    old = {k: v for k, v in raw(ambiguous_report()).items() if k != "modes"}
    assert decode(PoseReport, msgspec.msgpack.encode(old)).modes == ()


def _mode_map(**changes: Any) -> dict[str, Any]:
    fields = msgspec.structs.asdict(pose_mode((1.0, -2.0), 0.5))
    return {**fields, **changes}


def _cov(**entries: float) -> bytes:
    c = np.diag([0.04, 0.04, 0.01])
    for name, value in entries.items():
        c[int(name[1]), int(name[2])] = value
    return f64(c.ravel())


@pytest.mark.parametrize(
    ("modes", "where"),
    [
        ([_mode_map()] * (MAX_POSE_MODES + 1), "`$.modes`"),
        ([_mode_map(mean=f64([1.0, 2.0]))], "'modes[0].mean'/'modes[0].cov'"),
        ([_mode_map(), _mode_map(cov=bytes(71))], "'modes[1].mean'/'modes[1].cov'"),
        ([_mode_map(mean=f64([math.nan, 0.0, 0.0]))], "'modes[0].mean'/'modes[0].cov'"),
        ([_mode_map(cov=_cov(c00=math.inf))], "'modes[0].mean'/'modes[0].cov'"),
        ([_mode_map(mean=f64([1e9, 0.0, 0.0]))], "'modes[0].mean'"),
        ([_mode_map(mean=f64([0.0, 0.0, 1e4]))], "'modes[0].mean[2]'"),
        ([_mode_map(cov=_cov(c11=-0.01))], "'modes[0].cov': variance [1][1]"),
        ([_mode_map(cov=_cov(c01=0.01))], "'modes[0].cov' is not symmetric"),
        ([_mode_map(weight=math.nan)], "'modes[0].weight'"),
        ([_mode_map(weight=-0.1)], "'modes[0].weight'"),
        ([_mode_map(weight=1.5)], "'modes[0].weight'"),
        ([_mode_map(weight=0.6), _mode_map(weight=0.6)], "'modes': the weights sum to 1.2"),
        ([_mode_map(weight="half")], "`$.modes[0].weight`"),
        ("none", "`$.modes`"),
    ],
)
def test_a_forged_mode_is_rejected_naming_it(modes: object, where: str) -> None:
    reject(PoseReport, corrupt(ambiguous_report(), modes=modes), where)


def test_mode_weights_may_sum_to_one_within_rounding() -> None:
    thirds = [_mode_map(weight=1 / 3 + 1e-7)] * 3
    assert len(decode(PoseReport, corrupt(ambiguous_report(), modes=thirds)).modes) == 3
    symmetric_enough = _mode_map(cov=_cov(c01=0.01, c10=0.01 + 1e-12))
    assert decode(PoseReport, corrupt(ambiguous_report(), modes=[symmetric_enough])).modes
