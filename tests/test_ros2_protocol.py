"""The ROS 2 wire groundwork (server/protocol/ros2): type hashes, CDR, rmw_zenoh key
expressions, liveliness tokens, QoS strings, attachments, conversions and odometry
alignment, checked against values published by others and against two implementations
the project did not write (rosbags' ``hash_rihs01``, zenoh-ros2-sdk)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from server.protocol.messages import BeaconObservations, decode_landmarks, encode
from server.protocol.messages import decode as decode_native
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.odometry import OdometryAligner
from server.protocol.ros2.typehash import rihs01, type_description

ROOT = Path(__file__).resolve().parents[1]

STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"

PUBLISHED = {
    # ros2/rmw_zenoh docs/design.md, "Topic and Service name mapping to Zenoh key
    # expressions" (the demo_nodes_cpp chatter key expressions).
    "std_msgs/msg/String": STRING_HASH,
    # Published with the ROS 2 Jazzy interface packages (share/<pkg>/msg/<Name>.json) and
    # quoted in several independent rmw_zenoh clients' tables and live captures, e.g. a
    # capture of a Jazzy rmw_zenoh graph listing
    # "0/tf/tf2_msgs::msg::dds_::TFMessage_/RIHS01_e369d0f0..." and "nav_msgs/msg/Odometry
    # RIHS01_3cc97dc7...", found with the code search over public repositories.
    "builtin_interfaces/msg/Time": (
        "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"
    ),
    "nav_msgs/msg/Odometry": (
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    ),
    "tf2_msgs/msg/TFMessage": (
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"
    ),
    "geometry_msgs/msg/PoseWithCovarianceStamped": (
        "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"
    ),
    "sensor_msgs/msg/Imu": (
        "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"
    ),
    "sensor_msgs/msg/JointState": (
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    ),
}

OURS = [
    it.PARTICLE_CLOUD,
    "nav2_msgs/msg/Particle",
    it.LANDMARK_READINGS,
    "beaconloc_msgs/msg/LandmarkReading",
    it.BEACON_DETECTIONS,
    "beaconloc_msgs/msg/BeaconDetection",
]


def sdk_definitions(type_name: str) -> dict[str, str]:
    """``{type: .msg text}`` of ``type_name`` and every type it uses, for zenoh-ros2-sdk:
    the registered texts themselves where the project holds them (nav2_msgs,
    beaconloc_msgs), else rosbags' generated definition of the standard type."""
    text = it.typestore().generate_msgdef(type_name, ros_version=2)[0]
    parts = text.split("=" * 80 + "\n")
    names = [type_name]
    bodies = [parts[0]]
    for part in parts[1:]:
        head, _, body = part.partition("\n")
        pkg, name = head.removeprefix("MSG: ").split("/")
        names.append(f"{pkg}/msg/{name}")
        bodies.append(body)
    own = it.msg_texts()
    return {n: own.get(n, b) for n, b in zip(names, bodies, strict=True)}


# --------------------------------------------------------------------------- hashes


@pytest.mark.parametrize("type_name", sorted(PUBLISHED))
def test_computed_hashes_of_standard_types_equal_the_published_ones(type_name: str) -> None:
    assert rihs01(type_name) == PUBLISHED[type_name]


@pytest.mark.parametrize("type_name", sorted(PUBLISHED) + OURS)
def test_hashes_agree_with_rosbags_and_zenoh_ros2_sdk(type_name: str) -> None:
    from zenoh_ros2_sdk.utils import get_type_hash

    ours = rihs01(type_name)
    assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", ours)
    assert ours == it.typestore().hash_rihs01(type_name)
    defs = sdk_definitions(type_name)
    main = defs.pop(type_name)
    assert get_type_hash(type_name, main, defs) == ours


def test_a_changed_definition_changes_the_hash(tmp_path: Path) -> None:
    for path in it.BEACONLOC_MSGS_DIR.glob("*.msg"):
        (tmp_path / path.name).write_text(path.read_text())
    reading = tmp_path / "LandmarkReading.msg"
    reading.write_text(reading.read_text().replace("float64 bearing", "float32 bearing"))
    from rosbags.typesys import get_types_from_msg, get_typestore

    store = get_typestore(it.ROS_DISTRO)
    types = {}
    for name, text in it.beaconloc_msg_texts(tmp_path).items():
        types.update(get_types_from_msg(text, name))
    store.register(types)
    assert rihs01(it.LANDMARK_READINGS, store) != rihs01(it.LANDMARK_READINGS)


def test_the_type_description_lists_referenced_types_sorted() -> None:
    desc = type_description(it.LANDMARK_READINGS)
    assert desc["type_description"]["type_name"] == it.LANDMARK_READINGS
    names = [d["type_name"] for d in desc["referenced_type_descriptions"]]
    assert (
        names
        == sorted(names)
        == [
            "beaconloc_msgs/msg/LandmarkReading",
            "builtin_interfaces/msg/Time",
            "std_msgs/msg/Header",
        ]
    )
    readings = desc["type_description"]["fields"][1]
    # FIELD_TYPE_NESTED_TYPE_UNBOUNDED_SEQUENCE = 145 (type_description_interfaces)
    assert readings["type"] == {
        "type_id": 145,
        "capacity": 0,
        "string_capacity": 0,
        "nested_type_name": "beaconloc_msgs/msg/LandmarkReading",
    }


# --------------------------------------------------------------------------- interface package


def test_beaconloc_msgs_is_one_text_for_ros_and_the_server() -> None:
    pkg = ROOT / "beaconloc_msgs"
    files = sorted(p.name for p in (pkg / "msg").glob("*.msg"))
    assert files == [
        "BeaconDetection.msg",
        "BeaconDetections.msg",
        "LandmarkReading.msg",
        "LandmarkReadings.msg",
    ]
    cmake = (pkg / "CMakeLists.txt").read_text()
    assert sorted(re.findall(r'"msg/(\w+\.msg)"', cmake)) == files
    xml = (pkg / "package.xml").read_text()
    assert "<name>beaconloc_msgs</name>" in xml
    assert "<member_of_group>rosidl_interface_packages</member_of_group>" in xml
    texts = it.beaconloc_msg_texts()
    for name in files:
        assert texts[f"beaconloc_msgs/msg/{name[:-4]}"] == (pkg / "msg" / name).read_text()
        assert it.known(f"beaconloc_msgs/msg/{name[:-4]}")


def test_the_ros2_protocol_imports_neither_zenoh_nor_the_core() -> None:
    import ast

    for path in sorted((ROOT / "server" / "protocol" / "ros2").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            mods = []
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                mods = [node.module]
            for mod in mods:
                assert not mod.startswith(("zenoh", "server.core", "server.service")), (
                    f"{path.name} imports {mod}"
                )


# --------------------------------------------------------------------------- CDR


def test_cdr_of_a_string_is_the_documented_layout() -> None:
    msg = cdr.msg_class("std_msgs/msg/String")(data="Hello World: 1")
    raw = cdr.encode(msg, "std_msgs/msg/String")
    # encapsulation CDR_LE, options 0; uint32 length with the NUL; the bytes; the NUL
    assert raw == b"\x00\x01\x00\x00" + (15).to_bytes(4, "little") + b"Hello World: 1\x00"
    assert cdr.decode(raw, "std_msgs/msg/String").data == "Hello World: 1"


def test_cdr_round_trips_and_rejects_garbage() -> None:
    msg = convert.landmark_readings_msg(12.5, "base_link", [3, -1], [1.5, 2.0], [0.1, -0.2])
    raw = cdr.encode(msg, it.LANDMARK_READINGS)
    back = cdr.decode(raw, it.LANDMARK_READINGS)
    assert [r.id for r in back.readings] == [3, -1]
    assert back.header.frame_id == "base_link"
    with pytest.raises(cdr.CdrError):
        cdr.decode(raw[:9], it.LANDMARK_READINGS)


def test_a_laser_scan_built_by_hand_is_rosbags_cdr_and_the_bus_message() -> None:
    from server.protocol.messages import decode_scan, encode
    from tests.test_ros2_adapter import laser_scan_cdr

    raw = laser_scan_cdr(12.25, [1.5, float("nan"), 2.5], angle_min=-0.5)
    msg = cdr.decode(raw, it.LASER_SCAN)
    assert msg.header.frame_id == "base_scan" and msg.header.stamp.sec == 12
    assert cdr.encode(msg, it.LASER_SCAN) == raw  # the layout is rosbags' own
    out = convert.laser_scan(msg, "r1", 7, (0.2, -0.1, 0.5))
    frame = decode_scan(encode(out))
    assert frame.ranges.tolist() == [1.5, float("inf"), 2.5]
    assert (out.robot_id, out.seq, out.t) == ("r1", 7, 12.25)
    assert frame.sensor_pose == (0.2, -0.1, 0.5)
    assert frame.angles.tolist() == [-0.5, 0.0, 0.5]


# --------------------------------------------------------------------------- key expressions


def test_data_keys_match_rmw_zenohs_documented_examples() -> None:
    # ros2/rmw_zenoh docs/design.md
    assert (
        wire.topic_key(0, "/chatter", "std_msgs/msg/String", rihs01("std_msgs/msg/String"))
        == f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"
    )
    assert wire.topic_key(
        0, wire.fully_qualified("/robot1", "chatter"), "std_msgs/msg/String", STRING_HASH
    ) == (f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}")
    parsed = wire.parse_topic_key(
        "2/add_two_ints/example_interfaces::srv::dds_::AddTwoInts_/RIHS01_e118de6b"
    )
    assert parsed == wire.TopicKey(
        2, "/add_two_ints", "example_interfaces/srv/AddTwoInts", "RIHS01_e118de6b"
    )
    odom = wire.parse_topic_key(
        "0/robot1/odom/nav_msgs::msg::dds_::Odometry_/" + PUBLISHED["nav_msgs/msg/Odometry"]
    )
    assert (odom.fq_name, odom.type_name) == ("/robot1/odom", "nav_msgs/msg/Odometry")
    for bad in ("chatter/std_msgs::msg::dds_::String_/x", "0/x", "0/t/std_msgs/msg/String/h"):
        with pytest.raises(wire.WireError):
            wire.parse_topic_key(bad)


def test_names_qualify_and_mangle_as_ros_does() -> None:
    assert wire.fully_qualified("/robot1", "odom") == "/robot1/odom"
    assert wire.fully_qualified("robot1/", "odom") == "/robot1/odom"
    assert wire.fully_qualified("/robot1", "/tf") == "/tf"
    assert wire.fully_qualified("/", "chatter") == "/chatter"
    assert wire.mangle("/robot1/odom") == "%robot1%odom"
    assert wire.mangle("") == "%"
    assert wire.demangle("%robot1%odom") == "/robot1/odom"
    with pytest.raises(wire.WireError):
        wire.fully_qualified("/robot 1", "odom")
    assert (
        wire.dds_type_name("nav2_msgs/msg/ParticleCloud") == "nav2_msgs::msg::dds_::ParticleCloud_"
    )
    assert wire.ros_type_name("tf2_msgs::msg::dds_::TFMessage_") == "tf2_msgs/msg/TFMessage"


# --------------------------------------------------------------------------- tokens

# ros2/rmw_zenoh docs/design.md, "Graph Cache" (demo_nodes_cpp)
LISTENER = "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
LISTENER_SUB = (
    "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,"
)
TALKER_PUB = (
    "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
    f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
)


def test_tokens_build_and_parse_as_rmw_zenohs_documented_examples() -> None:
    node = wire.parse_token(LISTENER)
    assert (node.domain_id, node.kind, node.namespace, node.node_name) == (2, "NN", "/", "listener")
    assert node.key() == LISTENER
    sub = wire.parse_token(LISTENER_SUB)
    assert sub.kind == wire.SUBSCRIPTION and sub.topic == "/chatter"
    assert sub.type_name == "std_msgs/msg/String" and sub.type_hash == STRING_HASH
    assert sub.qos == wire.Qos(depth=10)
    # ours writes the durability out (":2:"); otherwise the documented token exactly
    assert sub.key() == LISTENER_SUB.replace("/::,10:", "/:2:,10:")
    built = wire.Token(
        domain_id=2,
        zid="8b20917502ee955ac4476e0266340d5c",
        node_id="0",
        entity_id="10",
        kind=wire.PUBLISHER,
        namespace="/",
        node_name="talker",
        topic="/chatter",
        type_name="std_msgs/msg/String",
        type_hash=rihs01("std_msgs/msg/String"),
        qos=wire.Qos(depth=7),
    )
    assert built.key() == TALKER_PUB.replace("/::,7:", "/:2:,7:")
    assert wire.parse_token(TALKER_PUB) == built
    assert wire.parse_token(built.key()) == built


def test_namespaced_tokens_and_bad_tokens() -> None:
    tok = wire.Token(
        0,
        "ab",
        "0",
        "3",
        wire.PUBLISHER,
        "/robot1",
        "driver",
        topic="/robot1/odom",
        type_name=it.ODOMETRY,
        type_hash="RIHS01_x",
        qos=wire.Qos(depth=10),
    )
    assert tok.key() == (
        "@ros2_lv/0/ab/0/3/MP/%/%robot1/driver/%robot1%odom/nav_msgs::msg::dds_::Odometry_/"
        "RIHS01_x/:2:,10:,:,:,,"
    )
    assert wire.parse_token(tok.key()) == tok
    for bad in (
        "@ros2_lv/0/ab/0/0/NN/%/%",  # too short
        "@ros2_lv/0/ab/0/0/XX/%/%/n",  # unknown kind
        "@other/0/ab/0/0/NN/%/%/n",
        "@ros2_lv/x/ab/0/0/NN/%/%/n",
        "@ros2_lv/0/ab/0/3/MP/%/%/n/%t/std_msgs::msg::dds_::String_/h",  # no qos
        "@ros2_lv/0/ab/0/3/MP/%/%/n/%t/std_msgs::msg::dds_::String_/h/1:2",  # bad qos
    ):
        with pytest.raises(wire.WireError):
            wire.parse_token(bad)


@pytest.mark.parametrize(
    "text",
    # observed on a Jazzy rmw_zenoh graph: /imu (best effort, depth 5), /joint_states,
    # /tf (depth 100), /tf_static (transient local, depth 1), /rosout (lifespan 10 s)
    ["2::,5:,:,:,,", "::,10:,:,:,,", "::,100:,:,:,,", ":1:,1:,:,:,,", ":1:,1000:,:10,0:,,"],
)
def test_qos_strings_round_trip(text: str) -> None:
    qos = wire.Qos.parse(text)
    assert wire.Qos.parse(qos.keyexpr()) == qos
    # ours differs from Jazzy's only in writing the durability out (2: volatile)
    durability = text.split(":")[1]
    assert qos.keyexpr() == text.replace(f":{durability}:", f":{qos.durability}:", 1)


def test_qos_values_and_the_sdks_encoding() -> None:
    from zenoh_ros2_sdk.qos import QosProfile

    assert wire.Qos.parse(":1:,1:,:,:,,") == wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=1)
    assert wire.Qos.parse("2::,5:,:,:,,").reliability == wire.BEST_EFFORT
    assert wire.Qos.parse(":1:,1000:,:10,0:,,").lifespan == (10, 0)
    # an empty durability is read as VOLATILE (rmw_zenoh >= 0.2.3); ours is never empty,
    # so a peer of before 0.2.3 (empty: TRANSIENT_LOCAL) reads it the same
    assert wire.Qos.parse("::,10:,:,:,,").durability == wire.VOLATILE
    assert wire.Qos().keyexpr() == ":2:,:,:,:,,"
    assert wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=1).keyexpr() == ":1:,1:,:,:,,"
    for text in ("2::,5:,:,:,,", "::,10:,:,:,,", ":1:,1:,:,:,,", ":1:,1000:,:10,0:,,"):
        ours = wire.Qos.parse(text).keyexpr()
        assert QosProfile.decode(ours) == QosProfile.decode(text)


# --------------------------------------------------------------------------- attachment


def test_attachment_layout_and_the_sdks_encoding() -> None:
    from zenoh_ros2_sdk.attachment import Attachment as SdkAttachment

    gid = bytes(range(16))
    ours = wire.Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    assert len(ours) == wire.ATTACHMENT_SIZE == 33
    assert ours[:8] == (7).to_bytes(8, "little")
    assert ours[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert ours[16] == 16 and ours[17:] == gid
    assert SdkAttachment(7, 1_700_000_000_123_456_789, gid).to_bytes() == ours
    back = SdkAttachment.from_bytes(ours)
    assert (back.sequence_id, back.gid) == (7, gid)
    assert wire.Attachment.decode(ours) == wire.Attachment(7, 1_700_000_000_123_456_789, gid)
    for bad in (ours[:16], ours + b"x", ours[:-1]):
        with pytest.raises(wire.WireError):
            wire.Attachment.decode(bad)
    assert wire.gid_of("a") != wire.gid_of("b") and len(wire.gid_of("a")) == 16


# gids computed by rmw_zenoh's own simplified_xxhash3.cpp (ros2/rmw_zenoh rolling,
# rmw_zenoh_cpp/src/detail/, compiled with g++ here, bytes as Entity's memcpy of low64
# then high64 on x86_64): short, 17..128, 129..240 and long inputs
RMW_ZENOH_GIDS = {
    LISTENER_SUB: "76148a538308fe55a6c5375462ca1de6",
    (
        "@ros2_lv/0/0123456789abcdef0123456789abcdef/0/5/MP/%/%/beaconloc/%robot1%amcl_pose/"
        "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/RIHS01_x/:1:,1:,:,:,,"
    ): "f9830b5de5592a429758b09fe7a59878",
    "a": "1f4e961eb632c6e63468f15a70af6fa9",
    "": "7f498d4624c30160d8984701d306aa99",
    "x" * 300: "5435c87d60b4d1a57abcd72aea375212",
}


@pytest.mark.parametrize(("token", "gid"), RMW_ZENOH_GIDS.items(), ids=lambda v: str(len(v)))
def test_gids_are_rmw_zenohs_xxh3_128_of_the_token(token: str, gid: str) -> None:
    assert wire.gid_of(token).hex() == gid


# --------------------------------------------------------------------------- conversions


def test_planar_poses_quaternions_and_covariances() -> None:
    for yaw in (-3.0, -0.5, 0.0, 1.0, 3.1):
        assert convert.yaw_of(convert.quaternion(yaw)) == pytest.approx(yaw)
    cov3 = np.array([[0.25, 0.01, 0.02], [0.01, 0.36, 0.03], [0.02, 0.03, 0.07]])
    cov6 = convert.cov6_from_cov3(cov3).reshape(6, 6)
    assert cov6[0, 0] == 0.25 and cov6[1, 1] == 0.36 and cov6[5, 5] == 0.07
    assert cov6[0, 5] == cov6[5, 0] == 0.02 and cov6[2, 2] == cov6[3, 3] == 0.0
    np.testing.assert_array_equal(convert.cov3_from_cov6(cov6.reshape(36)), cov3)
    msg = convert.pose_with_covariance_stamped(3.25, "map", [1.0, 2.0, 0.5], cov3)
    raw = cdr.encode(msg, it.POSE_WITH_COVARIANCE_STAMPED)
    back = convert.initial_pose(cdr.decode(raw, it.POSE_WITH_COVARIANCE_STAMPED))
    assert back.frame_id == "map" and back.t == pytest.approx(3.25)
    assert back.pose == pytest.approx((1.0, 2.0, 0.5))
    np.testing.assert_allclose(back.cov, cov3)


def test_map_to_odom_puts_the_robot_at_its_estimate() -> None:
    estimate = (4.0, -1.0, 2.5)
    odom_pose = (10.0, 3.0, -0.7)
    correction = convert.map_to_odom(estimate, odom_pose)
    assert convert.compose(correction, odom_pose) == pytest.approx(estimate)


def test_readings_become_the_services_messages() -> None:
    msg = convert.landmark_readings_msg(100.5, "base_link", [4, -1], [1.0, 2.5], [0.3, -1.2])
    native = convert.landmark_observations(msg, "robot1", 9)
    frame = decode_landmarks(encode(native))
    assert frame.t == 100.5 and frame.seq == 9 and list(frame.ids) == [4, -1]
    beacons = convert.beacon_detections_msg(100.5, "base_link", ["b1", "b2"], [-60.0, math.nan])
    nb = convert.beacon_observations(beacons, "robot1", 1)
    again = decode_native(BeaconObservations, encode(nb))
    assert again.ids == ["b1", "b2"]
    assert convert.stamp_seconds(convert.time_msg(1234.000000001)) == pytest.approx(1234.000000001)


# --------------------------------------------------------------------------- odometry


def test_odometry_increments_end_at_the_reading_stamps() -> None:
    al = OdometryAligner()
    assert al.odometry(10.0, (0.0, 0.0, 0.0))[0].dx == 0.0
    al.reading(10.25)
    al.reading(10.5)
    steps = al.odometry(11.0, (1.0, 0.0, math.pi / 2))
    assert [s.t for s in steps] == [10.25, 10.5, 11.0]
    # composed, the increments reach the odometry pose
    pose = (0.0, 0.0, 0.0)
    for s in steps:
        pose = convert.compose(pose, (s.dx, s.dy, s.dtheta))
    assert pose == pytest.approx((1.0, 0.0, math.pi / 2))
    # the first ends at the interpolated pose a quarter of the way
    assert (steps[0].dx, steps[0].dtheta) == pytest.approx((0.25, math.pi / 8))
    assert al.pose_at(10.3) == pytest.approx((0.25, 0.0, math.pi / 8))
    assert al.pose_at(9.0) is None


def test_late_readings_and_stale_odometry() -> None:
    al = OdometryAligner()
    al.odometry(10.0, (0.0, 0.0, 0.0))
    al.odometry(11.0, (1.0, 0.0, 0.0))
    al.reading(10.5)  # odometry is past it: no increment ends there
    steps = al.odometry(12.0, (2.0, 0.0, 0.0))
    assert [s.t for s in steps] == [12.0]
    assert al.odometry(12.0, (3.0, 0.0, 0.0)) == [] and al.stale == 1
    al.reading(13.0)  # a reading stamped like the next odometry: one increment there
    assert [s.t for s in al.odometry(13.0, (3.0, 0.0, 0.0))] == [13.0]
