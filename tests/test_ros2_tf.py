"""The laser's pose on a ROS 2 robot from tf (server/protocol/ros2/tf.py, the adapter's
``tf_static`` and ``tf`` subscriptions): ``TFMessage`` in CDR built by hand, validated and
bounded; the scan's sensor pose is base_link → ... → its frame, projected to the plane;
until that chain is known, the ``scan_sensor_pose`` setting (counted)."""

from __future__ import annotations

import contextlib
import logging
import math
import struct
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.base import Sample
from server.bus.memory import InMemoryBus
from server.bus.ros2 import (
    TF_STATIC_SUB_QOS,
    TF_SUB_QOS,
    Ros2Adapter,
    Ros2Config,
    publisher_options,
)
from server.protocol.messages import ScanFrame, decode_scan
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2 import tf as tfs
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService
from tests.support import wait_for
from tests.test_ros2_adapter import (
    NS,
    ROBOT,
    T0,
    ZID,
    RosRobot,
    key,
    laser_scan_cdr,
    make_service,
    pose_of,
)

NS2, ROBOT2 = "/robot2", "robot2"


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=20), 11)


SETTING = (0.05, -0.02, 0.1)
"""The ``scan_sensor_pose`` of these tests (not the origin: a fallback shows)."""

Tf = tuple[str, str, tuple[float, float, float], tuple[float, float, float, float]]
"""(parent, child, translation xyz, rotation xyzw)."""


def q_rpy(roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> tuple[float, ...]:
    """The quaternion (x, y, z, w) of Rz(yaw) Ry(pitch) Rx(roll) (tf2's setRPY)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    )


def _string(body: bytes, text: str) -> bytes:
    body += b"\0" * (-len(body) % 4)
    raw = text.encode() + b"\0"
    return body + struct.pack("<I", len(raw)) + raw


def tf_message_cdr(transforms: list[Any], t: float = T0) -> bytes:
    """A ``tf2_msgs/TFMessage`` as rmw_zenoh sends it, built by hand (XCDR1 little endian;
    alignment counted from after the 4-byte encapsulation header)."""
    sec, nanosec = divmod(round(t * 1e9), 1_000_000_000)
    body = struct.pack("<I", len(transforms))
    for parent, child, xyz, xyzw in transforms:
        body += b"\0" * (-len(body) % 4)
        body = _string(body + struct.pack("<iI", sec, nanosec), parent)
        body = _string(body, child)
        body += b"\0" * (-len(body) % 8)
        body += struct.pack("<3d", *xyz) + struct.pack("<4d", *xyzw)
    return b"\x00\x01\x00\x00" + body


class Robots:
    """The robots' side of the bus: odometry, scans and tf in CDR, per namespace."""

    def __init__(self, bus: InMemoryBus, world: Any) -> None:
        self.bus = bus
        self.robots = {NS: RosRobot(bus, world), NS2: RosRobot(bus, world, ns=NS2)}
        self.seq = 1000

    def put(self, topic: str, type_name: str, payload: bytes, ns: str = NS) -> None:
        self.seq += 1
        attachment = wire.Attachment(self.seq, 0, bytes(16)).encode()
        self.bus.publish(key(topic, type_name, ns=ns), payload, attachment=attachment)

    def tf(self, transforms: list[Any], *, static: bool = True, ns: str = NS) -> None:
        self.put("tf_static" if static else "tf", it.TF_MESSAGE, tf_message_cdr(transforms), ns)

    def scan(self, frame: str = "laser", ns: str = NS, **fields: float) -> None:
        k = self.robots[ns].k if ns in self.robots else 0
        raw = laser_scan_cdr(T0 + k, [1.0, 2.0, 3.0], frame_id=frame, **fields)
        self.put("scan", it.LASER_SCAN, raw, ns)


@contextlib.contextmanager
def served(
    tmp_path: Path,
    world: Any,
    monkeypatch: pytest.MonkeyPatch,
    *,
    before: Callable[[InMemoryBus], None] | None = None,
    **config: Any,
) -> Iterator[tuple[LocalizationService, Robots, Ros2Adapter, list[tuple[str, ScanFrame]]]]:
    """(service, the robots, the adapter serving /robot1 and /robot2, the scans handed to
    the service's ingest as (robot id, decoded scan)); ``before(robot_bus)`` runs before
    the adapter starts (a late joiner's view)."""
    with make_service(tmp_path, world) as service:
        server_bus = InMemoryBus()
        robot_bus = server_bus.peer()
        if before is not None:
            before(robot_bus)
        scans: list[tuple[str, ScanFrame]] = []
        ingest = service.ingest

        def spy(robot_id: str, topic: str, payload: bytes) -> Any:
            if topic == "scan":
                scans.append((robot_id, decode_scan(payload)))
            return ingest(robot_id, topic, payload)

        monkeypatch.setattr(service, "ingest", spy)
        cfg = Ros2Config(
            namespaces=config.pop("namespaces", (NS, NS2)), scan_sensor_pose=SETTING, **config
        )
        adapter = Ros2Adapter(server_bus, service, cfg, zid=ZID)
        try:
            yield service, Robots(robot_bus, world), adapter, scans
        finally:
            adapter.close()
            robot_bus.close()
            server_bus.close()


def sensor(frame: ScanFrame) -> tuple[float, float, float]:
    m = frame.message
    return (m.sensor_x, m.sensor_y, m.sensor_theta)


LASER = ("base_link", "laser", (0.2, 0.0, 0.1), q_rpy(yaw=0.5))
"""base_link → laser: x 0.2 m (0.1 m up), yaw 0.5 rad."""


def test_a_static_transform_published_before_the_adapter_starts_places_the_laser(
    tmp_path, world, monkeypatch
) -> None:
    """robot_state_publisher's ``tf_static`` (transient local, keep-last 1) published
    before the server came: its cache answers the adapter's transient-local subscription
    (a late joiner), so the very first scan is placed by tf, end to end."""

    # the hand-built CDR is what rosbags writes of the same message
    ts = convert.transform_stamped(T0, "base_link", "laser", (0.2, 0.0, 0.5))
    tf2 = convert.tf_message([ts, ts])
    assert tf_message_cdr([("base_link", "laser", (0.2, 0.0, 0.0), q_rpy(yaw=0.5))] * 2) == (
        cdr.encode(tf2, it.TF_MESSAGE)
    )

    def publish_static(bus: InMemoryBus) -> None:
        options = publisher_options(wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=1))
        pub = bus.declare_publisher(key("tf_static", it.TF_MESSAGE), options)
        pub.put(tf_message_cdr([LASER]), attachment=wire.Attachment(1, 0, bytes(16)).encode())

    with served(tmp_path, world, monkeypatch, before=publish_static) as (service, r, ad, scans):
        robot = r.robots[NS]
        robot.step()
        wait_for(lambda: pose_of(service) is not None, what="a first estimate")
        r.scan()
        robot.step()
        snap = wait_for(
            lambda: (s := pose_of(service)) is not None and s.scan is not None and s,
            what="a snapshot with the scan",
        )
        assert snap.scan.sensor_pose == pytest.approx((0.2, 0.0, 0.5))
        assert [sensor(f) for _, f in scans] == [pytest.approx((0.2, 0.0, 0.5))]
        assert (ad.scan_pose_from_tf, ad.scan_pose_from_setting) == (1, 0)
        assert service.rejected == {}


def test_a_static_transform_published_after_the_first_scans_places_the_later_ones(
    tmp_path, world, monkeypatch, caplog
) -> None:
    """Scans before any transform: the setting, counted, said once in the log with why;
    after ``tf_static`` comes: tf's pose, said once."""
    with served(tmp_path, world, monkeypatch) as (service, r, ad, scans):
        with caplog.at_level(logging.INFO, logger="beaconloc.ros2"):
            r.scan()
            r.scan()
            r.tf([LASER])
            r.scan()
            r.scan()
        got = [sensor(f) for _, f in scans]
        assert got[:2] == [pytest.approx(SETTING)] * 2
        assert got[2:] == [pytest.approx((0.2, 0.0, 0.5))] * 2
        assert (ad.scan_pose_from_setting, ad.scan_pose_from_tf) == (2, 2)
        warned = [  # (the adapter's own: the service warns apart that the map has no grid)
            rec.getMessage()
            for rec in caplog.records
            if rec.levelno == logging.WARNING and rec.name == "beaconloc.ros2"
        ]
        assert len(warned) == 1 and "no transform of frame 'laser'" in warned[0], warned
        told = [
            rec.getMessage()
            for rec in caplog.records
            if rec.name == "beaconloc.ros2" and "from tf" in rec.getMessage()
        ]
        assert len(told) == 1, told
        assert service.rejected == {}


def test_a_two_link_chain_composes_static_and_dynamic_transforms(
    tmp_path, world, monkeypatch
) -> None:
    """base_link → mount (static) → laser (dynamic ``tf``, 0.3 m up): composed; the
    robot's odom → base_link (dynamic) above them changes nothing, the latest dynamic one
    is used, and ``map → odom`` (the adapter's own, and anyone's) is never kept."""
    with served(tmp_path, world, monkeypatch) as (service, r, ad, scans):
        heard: list[Sample] = []
        r.bus.subscribe(key("tf", it.TF_MESSAGE), heard.append)
        robot = r.robots[NS]
        for _ in range(3):
            robot.step()  # estimates: the adapter publishes map -> odom on /robot1/tf
        wait_for(lambda: pose_of(service) is not None, what="a first estimate")
        wait_for(lambda: len(heard) >= 1, what="a map -> odom")
        assert ad.tf_messages == 0  # its own samples: dropped by their gid, not decoded
        assert ad._from_self(heard[0])
        r.tf([("base_link", "mount", (0.1, 0.05, 0.0), q_rpy(yaw=0.3))])
        r.tf([("mount", "laser", (0.0, 0.0, 0.3), q_rpy(yaw=0.9))], static=False)
        r.tf([("mount", "laser", (0.1, 0.0, 0.3), q_rpy(yaw=0.2))], static=False)  # latest
        r.tf(
            [
                ("odom", "base_link", (3.0, 4.0, 0.0), q_rpy(yaw=1.0)),
                ("map", "odom", (9.0, 9.0, 0.0), q_rpy(yaw=2.0)),  # another localizer's
            ],
            static=False,
        )
        r.scan()
        (_, frame), *_ = scans
        expected = (0.1 + 0.1 * math.cos(0.3), 0.05 + 0.1 * math.sin(0.3), 0.5)
        assert sensor(frame) == pytest.approx(expected, abs=1e-12)
        tree = ad._robots[ROBOT].tf
        assert tree.parent_of("odom") is None and tree.parent_of("base_link") == "odom"
        assert ad.scan_pose_from_tf == 1 and service.rejected == {}


def test_an_upside_down_laser_mirrors_its_beams_and_a_tilted_one_is_refused(
    tmp_path, world, monkeypatch
) -> None:
    """Upside down (roll π): the beams are at yaw − angle, as amcl turns an inverted
    laser's angles into the base frame; tilted (roll 0.2 rad, beyond 0.05): refused
    ``refused/scan_tilted``, never handed on."""
    with served(tmp_path, world, monkeypatch) as (service, r, ad, scans):
        r.tf([("base_link", "laser", (0.2, 0.0, 0.3), q_rpy(roll=math.pi, yaw=0.5))])
        r.scan(angle_min=-1.0, angle_increment=0.5)  # beams at -1, -0.5, 0 in the laser
        (_, frame), *_ = scans
        assert sensor(frame) == pytest.approx((0.2, 0.0, 0.5))
        in_base = frame.message.sensor_theta + frame.angles.astype(np.float64)
        np.testing.assert_allclose(in_base, [0.5 + 1.0, 0.5 + 0.5, 0.5 - 0.0], atol=1e-6)
        r.tf([("base_link", "laser", (0.2, 0.0, 0.3), q_rpy(roll=0.2, yaw=0.5))])
        r.scan()
        assert len(scans) == 1
        assert service.counts.rejected_kinds == {("refused", "scan_tilted"): 1}
        r.tf([("base_link", "laser", (0.2, 0.0, 0.3), q_rpy(pitch=0.04, yaw=0.5))])
        r.scan()
        assert len(scans) == 2 and sensor(scans[1][1]) == pytest.approx((0.2, 0.0, 0.5), abs=1e-3)
        assert ad.laser_scans == 2


BAD_TF = {
    "nan_translation": [("base_link", "laser", (math.nan, 0.0, 0.0), q_rpy(yaw=0.5))],
    "inf_rotation": [("base_link", "laser", (0.2, 0.0, 0.0), (0.0, 0.0, math.inf, 1.0))],
    "not_unit": [("base_link", "laser", (0.2, 0.0, 0.0), (0.0, 0.0, 0.0, 2.0))],
    "far": [("base_link", "laser", (2e4, 0.0, 0.0), q_rpy())],
    "self": [("laser", "laser", (0.2, 0.0, 0.0), q_rpy())],
    "empty_frame": [("", "laser", (0.2, 0.0, 0.0), q_rpy())],
    "long_frame": [("base_link", "l" * 300, (0.2, 0.0, 0.0), q_rpy())],
    "too_many": [("base_link", f"f{i}", (0.0, 0.0, 0.0), q_rpy()) for i in range(1001)],
}


@pytest.mark.parametrize("bad", sorted(BAD_TF))
def test_a_bad_transform_message_is_refused_whole_and_counted(
    tmp_path, world, monkeypatch, bad: str
) -> None:
    """NaN, inf, a quaternion that is no rotation, a translation past the coordinate cap,
    a frame its own parent, an empty or 300-character frame id, more than 1000 transforms:
    refused ``malformed/tf`` with the good transforms beside it; scans keep the setting."""
    with served(tmp_path, world, monkeypatch) as (service, r, ad, scans):
        good = ("base_link", "laser", (0.2, 0.0, 0.0), q_rpy(yaw=0.5))
        r.tf([*BAD_TF[bad], good] if bad != "too_many" else BAD_TF[bad])
        assert service.counts.rejected_kinds == {("malformed", "tf"): 1}
        r.scan()
        assert [sensor(f) for _, f in scans] == [pytest.approx(SETTING)]
        assert ad.scan_pose_from_setting == 1 and ad.tf_messages == 0


def test_a_nan_is_said_clearly() -> None:
    msg = cdr.decode(tf_message_cdr(BAD_TF["nan_translation"]), it.TF_MESSAGE)
    with pytest.raises(tfs.TfError, match=r"base_link -> laser\): translation.x is nan"):
        tfs.edges_of(msg)


def test_a_scan_whose_frame_has_no_chain_uses_the_setting(tmp_path, world, monkeypatch) -> None:
    """A frame tf never named, or one on a tree of its own (camera → laser2, joined to
    no base_link), or a scan without a frame id: the setting, counted each time."""
    with served(tmp_path, world, monkeypatch) as (service, r, ad, scans):
        r.tf([LASER, ("camera", "laser2", (1.0, 0.0, 0.0), q_rpy())])
        r.scan(frame="other_laser")
        r.scan(frame="laser2")
        r.scan(frame="")
        r.scan(frame="/laser")  # tf2's leading slash dropped: from tf
        got = [sensor(f) for _, f in scans]
        assert got == [pytest.approx(SETTING)] * 3 + [pytest.approx((0.2, 0.0, 0.5))]
        assert (ad.scan_pose_from_setting, ad.scan_pose_from_tf) == (3, 1)
        assert service.rejected == {}


def test_one_robots_garbage_tf_does_not_disturb_another(tmp_path, world, monkeypatch) -> None:
    """robot2 sends undecodable bytes, a NaN, 1001 transforms, a loop of frames and a
    laser frame under a loop; robot1's tf, scans and counters are as if alone."""
    with served(tmp_path, world, monkeypatch) as (service, r, ad, scans):
        r.put("tf_static", it.TF_MESSAGE, b"\x00\x01\x00\x00\xff\xff\xff\x7f", NS2)
        r.tf(BAD_TF["nan_translation"], ns=NS2)
        r.tf(BAD_TF["too_many"], ns=NS2, static=False)
        r.tf(
            [
                ("a", "b", (0.0, 0.0, 0.0), q_rpy()),
                ("b", "a", (0.0, 0.0, 0.0), q_rpy()),
                ("a", "laser", (0.0, 0.0, 0.0), q_rpy()),
            ],
            ns=NS2,
        )
        r.tf([LASER])
        r.scan(ns=NS2)
        r.scan()
        by_robot = {rid: sensor(f) for rid, f in scans}
        assert by_robot == {ROBOT2: pytest.approx(SETTING), ROBOT: pytest.approx((0.2, 0.0, 0.5))}
        assert service.counts.rejected_kinds == {
            ("malformed", "undecodable"): 1,
            ("malformed", "tf"): 2,
        }
        assert len(ad._robots[ROBOT].tf) == 1


@pytest.mark.parametrize(
    ("namespaces", "tf_topic", "topic"),
    [
        (("/",), "tf", "/tf_static"),
        ((NS,), "/tf", "/tf_static"),
        ((NS,), "tf", "/robot1/tf_static"),
    ],
)
def test_tf_static_is_read_where_tf_is(
    tmp_path, world, monkeypatch, namespaces, tf_topic, topic
) -> None:
    """``tf_static`` beside ``tf_topic``: ``/tf_static`` for the root robot and for a
    shared ``/tf``, ``<ns>/tf_static`` otherwise; its graph token is transient local."""
    with served(tmp_path, world, monkeypatch, namespaces=namespaces, tf_topic=tf_topic) as (
        _,
        r,
        ad,
        scans,
    ):
        ns = namespaces[0]
        rid = ad.robot_ids[0]
        r.put(
            "tf_static",
            it.TF_MESSAGE,
            tf_message_cdr([LASER]),
            "/" if topic == "/tf_static" else ns,
        )
        r.scan(ns=ns)
        assert [(i, sensor(f)) for i, f in scans] == [(rid, pytest.approx((0.2, 0.0, 0.5)))]
        parsed = [wire.parse_token(k) for k in r.bus.hub.alive() if k.startswith("@ros2_lv")]
        subs = {t.topic: t for t in parsed if t.kind == wire.SUBSCRIPTION}
        assert subs[topic].qos == TF_STATIC_SUB_QOS
        assert subs[topic.removesuffix("_static")].qos == TF_SUB_QOS


# --------------------------------------------------------------------------- the tree


def _matrix(tr: tfs.Transform) -> np.ndarray:
    w, x, y, z = tr.q
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, tr.t
    return m


def test_composition_and_inverse_are_those_of_the_matrices() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        qs = rng.normal(size=(2, 4))
        qs /= np.linalg.norm(qs, axis=1, keepdims=True)
        a = tfs.Transform(tuple(qs[0]), tuple(rng.normal(size=3)))
        b = tfs.Transform(tuple(qs[1]), tuple(rng.normal(size=3)))
        np.testing.assert_allclose(_matrix(a.compose(b)), _matrix(a) @ _matrix(b), atol=1e-12)
        np.testing.assert_allclose(_matrix(a.inverse()), np.linalg.inv(_matrix(a)), atol=1e-12)


def _edge(parent: str, child: str, x: float, yaw: float) -> tfs.Edge:
    return tfs.Edge(
        parent, child, tfs.Transform((math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)), (x, 0, 0))
    )


def test_lookup_goes_through_the_nearest_common_ancestor() -> None:
    """base_footprint → base_link and base_footprint → laser: the laser in base_link is
    base_link⁻¹ ∘ laser; a loop ends the walk, and the cap refuses new frames."""
    tree = tfs.TfTree(max_frames=4)
    tree.update(
        [_edge("base_footprint", "base_link", 0.1, 0.2), _edge("base_footprint", "laser", 0.5, 0.7)]
    )
    mount = tfs.planar_mount(tree.lookup("base_link", "laser"))
    want = convert.between((0.1, 0.0, 0.2), (0.5, 0.0, 0.7))
    assert (mount.x, mount.y, mount.yaw) == pytest.approx(want, abs=1e-12)
    tree.update([_edge("a", "b", 1.0, 0.0), _edge("b", "a", 1.0, 0.0)])
    with pytest.raises(tfs.NoChain, match="not connected"):
        tree.lookup("base_link", "a")
    with pytest.raises(tfs.TfError, match="beyond the 4 kept"):
        tree.update([_edge("a", "c", 1.0, 0.0)])
    tree.update([_edge("base_link", "a", 1.0, 0.0)])  # a known frame: kept
