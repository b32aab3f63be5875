"""The ROS 2 adapter (server/bus/ros2.py) on the in-memory bus: a robot that speaks only
ROS 2 (rmw_zenoh keys, CDR, attachments) is localized like a native one, gets nav2-style
outputs back, relocalizes through ``initialpose`` and shows up in the ROS graph."""

from __future__ import annotations

import contextlib
import math
import struct
import threading
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.base import PublisherOptions, Sample
from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.bus.ros2 import (
    AMCL_POSE_QOS,
    PARTICLE_CLOUD_QOS,
    TF_QOS,
    Ros2Adapter,
    Ros2Config,
    publisher_options,
    robot_id_of,
)
from server.core.modes import Mode, covering_cov
from server.protocol import bounds
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    encode,
    f64,
    i64,
)
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.typehash import type_hash
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig, UnknownRobot
from tests.support import WAIT_S, make_store, wait_for

NS = "/robot1"
ROBOT = "robot1"
ZID = "0123456789abcdef0123456789abcdef"
T0 = 1000.0


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=300), 11)


def key(topic: str, type_name: str, *, ns: str = NS, domain: int = 0) -> str:
    return wire.topic_key(domain, wire.fully_qualified(ns, topic), type_name, type_hash(type_name))


class RosRobot:
    """A robot speaking only rmw_zenoh: its odometry driver integrates the scenario's
    increments into poses in ``odom``; readings and detections as beaconloc_msgs."""

    def __init__(self, bus: Any, world: Scenario, *, ns: str = NS, domain: int = 0) -> None:
        self.bus, self.world, self.ns, self.domain = bus, world, ns, domain
        self.pose = (0.0, 0.0, 0.0)
        self.k = 0
        self.seq = 0
        self.gid = bytes(16)

    def t(self, k: int) -> float:
        return T0 + k * self.world.dt

    def put(self, topic: str, type_name: str, msg: Any) -> None:
        self.seq += 1
        attachment = wire.Attachment(self.seq, 0, self.gid).encode()
        self.bus.publish(
            key(topic, type_name, ns=self.ns, domain=self.domain),
            cdr.encode(msg, type_name),
            attachment=attachment,
        )

    def step(self) -> None:
        k, w = self.k, self.world
        self.pose = convert.compose(self.pose, tuple(w.odometry[k]))
        t = self.t(k)
        self.put("odom", it.ODOMETRY, convert.odometry_msg(t, "odom", "base_link", self.pose))
        o = w.observations
        sel = o.step == k
        self.put(
            "landmarks",
            it.LANDMARK_READINGS,
            convert.landmark_readings_msg(
                t, "base_link", o.landmark_id[sel], o.range[sel], o.bearing[sel]
            ),
        )
        d = w.detections
        ids = [b for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
        self.put(
            "beacons",
            it.BEACON_DETECTIONS,
            convert.beacon_detections_msg(t, "base_link", ids, [math.nan] * len(ids)),
        )
        self.k += 1


class NativeRobot:
    """The same scenario through the native protocol (tests/test_service.py's robot)."""

    def __init__(self, bus: Any, world: Scenario) -> None:
        self.bus, self.world, self.k = bus, world, 0
        self.keys = Keys()

    def step(self) -> None:
        k, w = self.k, self.world
        t = T0 + k * w.dt
        dx, dy, dth = w.odometry[k]
        pub = self.bus.publish
        pub(
            self.keys.robot(ROBOT, "odom"),
            encode(Odometry(robot_id=ROBOT, seq=k, t=t, dx=dx, dy=dy, dtheta=dth)),
        )
        o = w.observations
        sel = o.step == k
        msg = LandmarkObservations(
            robot_id=ROBOT,
            seq=k,
            t=t,
            ids=i64(o.landmark_id[sel]),
            ranges=f64(o.range[sel]),
            bearings=f64(o.bearing[sel]),
        )
        pub(self.keys.robot(ROBOT, "landmarks"), encode(msg))
        d = w.detections
        ids = [b for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
        beacons = BeaconObservations(
            robot_id=ROBOT, seq=k, t=t, ids=ids, rssi=f64([np.nan] * len(ids))
        )
        pub(self.keys.robot(ROBOT, "beacons"), encode(beacons))
        self.k += 1


@contextlib.contextmanager
def make_service(tmp_path: Path, world: Scenario, **config: Any) -> Iterator[LocalizationService]:
    store = make_store(tmp_path / "db.sqlite", world)
    service = LocalizationService(
        store,
        ServiceConfig(
            **{"n_particles": 500, "seed": 1, "default_map": "paper", "hold_s": 5.0, **config}
        ),
    )
    service.start()
    try:
        yield service
    finally:
        service.stop()
        store.close()


@pytest.fixture
def ros(
    request: pytest.FixtureRequest, tmp_path: Path, world: Scenario
) -> Iterator[tuple[LocalizationService, InMemoryBus, Ros2Adapter]]:
    """(service, the robot's bus, the adapter) with the adapter serving /robot1 on domain 0
    (``@pytest.mark.parametrize("ros", [config], indirect=True)``: service config)."""
    config = getattr(request, "param", {})
    with make_service(tmp_path, world, **config) as service:
        server_bus = InMemoryBus()
        robot_bus = server_bus.peer()
        adapter = Ros2Adapter(server_bus, service, Ros2Config(namespaces=(NS,)), zid=ZID)
        try:
            yield service, robot_bus, adapter
        finally:
            adapter.close()
            robot_bus.close()
            server_bus.close()


def pose_of(service: LocalizationService) -> Any:
    """The robot's latest estimate, None before it (or the robot) exists."""
    try:
        return service.pose(ROBOT)
    except UnknownRobot:
        return None


def errors(service: LocalizationService, world: Scenario, n: int, run: Any) -> list[float]:
    """Mean position error after each of ``n`` steps of ``run`` (waiting for each)."""
    assert world.groundtruth is not None
    out = []
    for k in range(n):
        run()
        snap = wait_for(
            lambda k=k: (
                (s := pose_of(service)) is not None and s.t >= T0 + k * world.dt - 1e-6 and s
            ),
            what=f"the estimate of step {k}",
        )
        out.append(float(np.hypot(*(snap.mean[:2] - world.groundtruth.poses[k, :2]))))
    return out


def test_robot_ids_of_namespaces() -> None:
    assert robot_id_of("/robot1") == "robot1"
    assert robot_id_of("fleet/r1/") == "fleet_r1"
    assert robot_id_of("/") == robot_id_of("") == "root"  # nav2's single-robot layout
    for bad in ("/" + "r" * 65, "/robot 1"):
        with pytest.raises(ValueError):
            robot_id_of(bad)


def test_a_ros_only_robot_localizes_as_accurately_as_a_native_one(tmp_path, world) -> None:
    n = 200
    with make_service(tmp_path / "native", world) as service:
        server_bus = InMemoryBus()
        bridge = BusBridge(server_bus, service, keys=Keys(), instance="test")
        native = NativeRobot(server_bus.peer(), world)
        native_errors = errors(service, world, n, native.step)
        bridge.close()
    with make_service(tmp_path / "ros", world) as service:
        server_bus = InMemoryBus()
        adapter = Ros2Adapter(server_bus, service, Ros2Config(namespaces=(NS,)), zid=ZID)
        robot = RosRobot(server_bus.peer(), world)
        ros_errors = errors(service, world, n, robot.step)
        rejected = dict(service.rejected)
        adapter.close()
    assert rejected == {}
    print(
        f"steady-state mean error: native {np.mean(native_errors[n // 5 :]):.4f} m, "
        f"ROS 2 {np.mean(ros_errors[n // 5 :]):.4f} m"
    )
    steady_native = float(np.mean(native_errors[n // 5 :]))
    steady_ros = float(np.mean(ros_errors[n // 5 :]))
    assert steady_ros <= 0.2, f"steady-state mean error {steady_ros:.3f} m"
    assert steady_ros <= 1.1 * steady_native + 1e-3, (steady_ros, steady_native)


def test_outputs_are_nav2_style_with_rmw_attachments(ros, world) -> None:
    service, bus, _ = ros
    got: dict[str, list[Sample]] = {"amcl_pose": [], "particle_cloud": [], "tf": []}
    bus.subscribe(key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), got["amcl_pose"].append)
    bus.subscribe(key("particle_cloud", it.PARTICLE_CLOUD), got["particle_cloud"].append)
    bus.subscribe(key("tf", it.TF_MESSAGE), got["tf"].append)
    robot = RosRobot(bus, world)
    for _ in range(30):
        robot.step()
    wait_for(lambda: all(len(v) >= 30 for v in got.values()), what="30 of each output")
    snap = pose_of(service)
    assert snap is not None
    amcl = cdr.decode(got["amcl_pose"][-1].payload, it.POSE_WITH_COVARIANCE_STAMPED)
    assert amcl.header.frame_id == "map"
    assert convert.stamp_seconds(amcl.header.stamp) == pytest.approx(snap.t)
    assert convert.planar(amcl.pose.pose) == pytest.approx(tuple(snap.mean), abs=1e-9)
    np.testing.assert_allclose(convert.cov3_from_cov6(amcl.pose.covariance), snap.cov)
    cloud = cdr.decode(got["particle_cloud"][-1].payload, it.PARTICLE_CLOUD)
    assert 0 < len(cloud.particles) <= 500
    assert sum(p.weight for p in cloud.particles) == pytest.approx(1.0)
    tf = cdr.decode(got["tf"][-1].payload, it.TF_MESSAGE)
    (transform,) = tf.transforms
    assert (transform.header.frame_id, transform.child_frame_id) == ("map", "odom")
    correction = (
        transform.transform.translation.x,
        transform.transform.translation.y,
        convert.yaw_of(transform.transform.rotation),
    )
    # map → odom applied to the robot's odometry pose gives the estimate (REP-105)
    assert convert.compose(correction, robot.pose) == pytest.approx(tuple(snap.mean), abs=1e-6)
    for samples in got.values():
        atts = [wire.Attachment.decode(s.attachment or b"") for s in samples]
        assert [a.sequence_number for a in atts] == list(range(1, len(atts) + 1))
        assert len({a.gid for a in atts}) == 1 and len(atts[0].gid) == 16
        assert all(a.source_timestamp_ns > 1_600_000_000 * 10**9 for a in atts)


def test_publishers_block_only_when_reliable_and_keep_all_as_rmw_zenohs() -> None:
    """rmw_zenoh's ``PublisherData::make``: congestion control DROP unless RELIABLE +
    KEEP_ALL; a TRANSIENT_LOCAL publisher keeps ``depth`` samples for late joiners, with a
    sporadic 500 ms heartbeat when it is reliable."""
    assert publisher_options(AMCL_POSE_QOS) == PublisherOptions(
        reliable=True, block=False, cache=1, heartbeat_s=0.5
    )
    assert publisher_options(PARTICLE_CLOUD_QOS) == PublisherOptions(reliable=False, block=False)
    assert publisher_options(TF_QOS) == PublisherOptions(reliable=True, block=False)
    assert publisher_options(wire.Qos(history=wire.KEEP_ALL)).block
    best_effort_all = wire.Qos(reliability=wire.BEST_EFFORT, history=wire.KEEP_ALL)
    assert not publisher_options(best_effort_all).block
    best_effort_latched = wire.Qos(reliability=wire.BEST_EFFORT, durability=wire.TRANSIENT_LOCAL)
    assert publisher_options(best_effort_latched) == PublisherOptions(
        reliable=False, block=False, cache=42, heartbeat_s=None
    )


def test_a_late_transient_local_subscriber_gets_the_last_amcl_pose_at_once(ros, world) -> None:
    """nav2_amcl's QoS: ``amcl_pose`` reliable, transient local, depth 1 (a subscriber
    that joins late, as nav2_simple_commander's does, gets the last pose without waiting
    for the next estimate); ``particle_cloud`` best effort (SensorDataQoS)."""
    service, bus, _ = ros
    tokens: dict[str, bool] = {}
    bus.watch_liveliness(wire.domain_tokens(0), lambda k, alive: tokens.__setitem__(k, alive))
    pubs = {
        t.topic: t
        for t in (wire.parse_token(k) for k, alive in tokens.items() if alive)
        if t.kind == wire.PUBLISHER
    }
    assert pubs["/robot1/amcl_pose"].qos == wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=1)
    assert pubs["/robot1/particle_cloud"].qos == wire.Qos(reliability=wire.BEST_EFFORT, depth=5)
    early: list[Sample] = []
    bus.subscribe(key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), early.append)
    robot = RosRobot(bus, world)
    for _ in range(5):
        robot.step()
    wait_for(lambda: len(early) >= 5, what="5 amcl poses")
    service.wait_idle()
    late: list[Sample] = []
    bus.subscribe(key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), late.append, history=1)
    assert [(s.payload, s.attachment) for s in late] == [(early[-1].payload, early[-1].attachment)]
    cloud: list[Sample] = []
    bus.subscribe(key("particle_cloud", it.PARTICLE_CLOUD), cloud.append, history=1)
    assert cloud == []  # volatile: nothing kept for late joiners


class _StuckPublisherBus:
    """An in-memory bus whose publishers on keys containing ``stuck`` block in ``put``
    (as a put on a congested link would with BLOCK) until ``release`` is set."""

    def __init__(self, bus: InMemoryBus, stuck: str) -> None:
        self._bus, self._stuck = bus, stuck
        self.entered, self.release = threading.Event(), threading.Event()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def declare_publisher(self, key: str, options: PublisherOptions) -> Any:
        pub = self._bus.declare_publisher(key, options)
        if self._stuck not in key:
            return pub
        outer = self

        class Stuck:
            def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
                outer.entered.set()
                outer.release.wait()
                pub.put(payload, attachment=attachment)

            def close(self) -> None:
                pub.close()

        return Stuck()


def test_a_robot_stuck_writing_does_not_hold_up_another_robots_output(tmp_path, world) -> None:
    """Two robots on two service workers; robot ``slow``'s particle-cloud put never
    returns (until the end). robot ``fast``'s poses keep coming: no lock shared by the
    robots is held while one of them writes to the bus."""
    with make_service(tmp_path, world, workers=2) as service:
        assert service._worker_of("slow") is not service._worker_of("fast")
        hub = InMemoryBus()
        bus = _StuckPublisherBus(hub, "/slow/particle_cloud/")
        adapter = Ros2Adapter(
            bus,  # type: ignore[arg-type]
            service,
            Ros2Config(namespaces=("/slow", "/fast")),
            zid=ZID,
        )
        try:
            peer = hub.peer()
            fast: list[Sample] = []
            peer.subscribe(
                key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED, ns="/fast"), fast.append
            )
            slow_robot, fast_robot = (
                RosRobot(peer, world, ns="/slow"),
                RosRobot(peer, world, ns="/fast"),
            )
            slow_robot.step()
            assert bus.entered.wait(WAIT_S), "robot slow never wrote its cloud"
            for k in range(5):
                fast_robot.step()
                wait_for(lambda k=k: len(fast) > k, what=f"robot fast's pose {k}")
            assert not bus.release.is_set()
        finally:
            bus.release.set()
            adapter.close()
            hub.close()


def _tf_of(sample: Sample) -> tuple[float, tuple[float, float, float]]:
    """(stamp, (x, y, yaw)) of a one-transform TFMessage sample."""
    (tr,) = cdr.decode(sample.payload, it.TF_MESSAGE).transforms
    corr = (
        tr.transform.translation.x,
        tr.transform.translation.y,
        convert.yaw_of(tr.transform.rotation),
    )
    return convert.stamp_seconds(tr.header.stamp), corr


def test_map_to_odom_is_post_dated_and_republished_between_estimates(tmp_path, world) -> None:
    """As nav2_amcl's: the transform is stamped ``transform_tolerance`` after the estimate
    (0.4 s here), and the latest one is republished on every odometry message (stamped
    at it, plus the tolerance) and by the rate thread (here called by hand with a clock
    of the test's: the robot's latest stamp advanced by the time since). Stamps only
    increase."""
    now = [100.0]
    with make_service(tmp_path, world) as service:
        server_bus = InMemoryBus()
        config = Ros2Config(namespaces=(NS,), transform_tolerance=0.4, tf_rate_hz=0.0)
        adapter = Ros2Adapter(server_bus, service, config, zid=ZID, monotonic=lambda: now[0])
        try:
            bus = server_bus.peer()
            tfs: list[Sample] = []
            bus.subscribe(key("tf", it.TF_MESSAGE), tfs.append)
            amcl: list[Sample] = []
            bus.subscribe(key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), amcl.append)
            robot = RosRobot(bus, world)
            for _ in range(5):
                robot.step()
            wait_for(lambda: len(amcl) >= 5, what="5 estimates")
            service.wait_idle()
            last = pose_of(service)
            assert last is not None and last.t == pytest.approx(robot.t(4))
            stamp, corr = _tf_of(tfs[-1])
            assert stamp == pytest.approx(robot.t(4) + 0.4, abs=1e-6)  # post-dated
            assert convert.compose(corr, robot.pose) == pytest.approx(tuple(last.mean), abs=1e-6)
            # no readings from here on: odometry only, each message republishes it
            n = len(tfs)
            pose = robot.pose
            for k in range(5, 8):
                pose = convert.compose(pose, tuple(world.odometry[k]))
                msg = convert.odometry_msg(robot.t(k), "odom", "base_link", pose)
                robot.put("odom", it.ODOMETRY, msg)
            republished = [_tf_of(s) for s in tfs[n:]]
            assert [st for st, _ in republished] == pytest.approx(
                [robot.t(k) + 0.4 for k in range(5, 8)], abs=1e-6
            )
            assert all(c == pytest.approx(corr, abs=1e-12) for _, c in republished)
            # the rate thread's call: nothing new until the clock moves on
            assert adapter.republish_tf() == 0
            now[0] += 0.25
            assert adapter.republish_tf() == 1
            stamp, again = _tf_of(tfs[-1])
            assert stamp == pytest.approx(robot.t(7) + 0.25 + 0.4, abs=1e-6)
            assert again == pytest.approx(corr, abs=1e-12)
            stamps = [_tf_of(s)[0] for s in tfs]
            assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
            assert service.rejected == {}
        finally:
            adapter.close()
            server_bus.close()


def test_transform_settings_are_checked() -> None:
    from pydantic import ValidationError

    from server.settings import Settings

    assert Settings.load().ros2_transform_tolerance == 1.0  # nav2_amcl's default
    assert Settings.load(ros2_tf_rate="20").ros2_tf_rate == 20.0
    for bad in ({"ros2_transform_tolerance": "-1"}, {"ros2_tf_rate": "-1"}):
        with pytest.raises(ValidationError):
            Settings.load(**bad)
    for bad_config in ({"transform_tolerance": math.nan}, {"tf_rate_hz": -1.0}):
        with pytest.raises(ValueError):
            Ros2Config(namespaces=(), **bad_config)


def test_a_root_robot_and_a_namespaced_one_with_nav2_bringup_defaults(tmp_path, world) -> None:
    """nav2's single-robot bringup (no namespace: ``/odom``, ``/amcl_pose``, ``/tf``) and its
    multi-robot one (``/robot2/amcl_pose``, ``/tf`` remapped to ``/robot2/tf``), each with
    the default frames ``map`` and ``odom``, served side by side by one adapter with its
    default config; each robot's map → odom puts its own odometry pose on its own
    estimate."""
    spaces = ("/", "/robot2")
    with make_service(tmp_path, world) as service:
        server_bus = InMemoryBus()
        adapter = Ros2Adapter(server_bus, service, Ros2Config(namespaces=spaces), zid=ZID)
        try:
            assert adapter.namespaces == {"/": "root", "/robot2": "robot2"}
            bus = server_bus.peer()
            got: dict[str, dict[str, list[Sample]]] = {ns: {"amcl": [], "tf": []} for ns in spaces}
            for ns in spaces:
                amcl_key = key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED, ns=ns)
                bus.subscribe(amcl_key, got[ns]["amcl"].append)
                bus.subscribe(key("tf", it.TF_MESSAGE, ns=ns), got[ns]["tf"].append)
            robots = {ns: RosRobot(bus, world, ns=ns) for ns in spaces}
            for _ in range(20):
                for r in robots.values():
                    r.step()
            wait_for(lambda: all(len(g["amcl"]) >= 20 for g in got.values()), what="20 poses each")
            service.wait_idle()
            assert sorted(service.robot_ids()) == ["robot2", "root"]
            for ns, rid, amcl_topic, tf_topic in (
                ("/", "root", "/amcl_pose", "/tf"),
                ("/robot2", "robot2", "/robot2/amcl_pose", "/robot2/tf"),
            ):
                assert wire.parse_topic_key(got[ns]["amcl"][-1].key).fq_name == amcl_topic
                assert wire.parse_topic_key(got[ns]["tf"][-1].key).fq_name == tf_topic
                snap = service.pose(rid)
                amcl = cdr.decode(got[ns]["amcl"][-1].payload, it.POSE_WITH_COVARIANCE_STAMPED)
                assert amcl.header.frame_id == "map"
                (tr,) = cdr.decode(got[ns]["tf"][-1].payload, it.TF_MESSAGE).transforms
                assert (tr.header.frame_id, tr.child_frame_id) == ("map", "odom")
                _stamp, corr = _tf_of(got[ns]["tf"][-1])
                placed = convert.compose(corr, robots[ns].pose)
                assert placed == pytest.approx(tuple(snap.mean), abs=1e-6)
                assert world.groundtruth is not None
                assert np.hypot(*(snap.mean[:2] - world.groundtruth.poses[19, :2])) < 0.3
            assert service.rejected == {}
        finally:
            adapter.close()
            server_bus.close()


def test_frame_templates_and_a_shared_tf(tmp_path, world) -> None:
    """Robots sharing one absolute ``/tf`` need distinct frames: ``{namespace}/odom``
    gives ``robot2/odom`` (and ``odom`` for the root robot), ``{robot}`` the robot id."""
    config = Ros2Config(
        namespaces=("/", "/fleet/r2"),
        tf_topic="/tf",
        map_frame="map",
        odom_frame="{namespace}/odom",
    )
    with make_service(tmp_path, world) as service:
        server_bus = InMemoryBus()
        adapter = Ros2Adapter(server_bus, service, config, zid=ZID)
        try:
            assert adapter._frame(config.odom_frame, "fleet_r2") == "fleet/r2/odom"
            assert adapter._frame(config.odom_frame, "root") == "odom"
            assert adapter._frame("{robot}/base_link", "fleet_r2") == "fleet_r2/base_link"
            bus = server_bus.peer()
            tfs: list[Sample] = []
            bus.subscribe(key("/tf", it.TF_MESSAGE), tfs.append)  # one topic for both
            robot = RosRobot(bus, world, ns="/fleet/r2")
            for _ in range(3):
                robot.step()
            wait_for(lambda: len(tfs) >= 1, what="a transform on /tf")
            (tr,) = cdr.decode(tfs[-1].payload, it.TF_MESSAGE).transforms
            assert (tr.header.frame_id, tr.child_frame_id) == ("map", "fleet/r2/odom")
        finally:
            adapter.close()
            server_bus.close()


def call(bus: Any, name: str, srv: str, request: Any, *, ns: str = NS, seq: int = 7) -> Any:
    """Call a service as an rmw_zenoh client does (request CDR, 33-byte attachment); the
    decoded response, or the error reply's text (str)."""
    gid = bytes(range(16))
    att = wire.Attachment(seq, 1, gid).encode()
    k = wire.topic_key(0, wire.fully_qualified(ns, name), srv, type_hash(srv))
    (reply,) = bus.get(
        k, payload=cdr.encode(request, f"{srv}_Request"), attachment=att, with_errors=True
    )
    if reply.error:
        return reply.payload.decode()
    back = wire.Attachment.decode(reply.attachment or b"")
    assert (back.sequence_number, back.gid) == (seq, gid)  # correlated as rmw_zenoh's
    return cdr.decode(reply.payload, f"{srv}_Response")


def empty(srv: str) -> Any:
    return cdr.msg_class(f"{srv}_Request")(structure_needs_at_least_one_member=0)


@pytest.mark.parametrize("ros", [{"strategy": "none"}], indirect=True)
def test_amcls_services_answer_as_amcls_do(ros, world) -> None:
    """waitUntilNav2Active's ``amcl/get_state`` says active; ChangeState deactivates and
    activates; ``reinitialize_global_localization`` spreads the cloud over the map;
    ``set_initial_pose`` relocalizes through the REST checks and refuses a NaN with
    their words; ``request_nomotion_update`` is answered. Each is in the graph as an
    rmw_zenoh service server."""
    service, bus, adapter = ros
    tokens: dict[str, bool] = {}
    bus.watch_liveliness(wire.domain_tokens(0), lambda k, alive: tokens.__setitem__(k, alive))
    servers = {
        t.topic: t
        for t in (wire.parse_token(k) for k, alive in tokens.items() if alive)
        if t.kind == wire.SERVICE
    }
    assert {n: t.type_name for n, t in servers.items()} == {
        "/robot1/amcl/get_state": it.GET_STATE,
        "/robot1/amcl/change_state": it.CHANGE_STATE,
        "/robot1/reinitialize_global_localization": it.EMPTY_SRV,
        "/robot1/request_nomotion_update": it.EMPTY_SRV,
        "/robot1/set_initial_pose": it.SET_INITIAL_POSE,
    }
    assert servers["/robot1/amcl/get_state"].type_hash == type_hash(it.GET_STATE)
    robot = RosRobot(bus, world)
    for _ in range(5):
        robot.step()
    wait_for(lambda: (s := pose_of(service)) is not None and s.t >= robot.t(4) - 1e-6)
    state = call(bus, "amcl/get_state", it.GET_STATE, empty(it.GET_STATE)).current_state
    assert (state.id, state.label) == (3, "active")
    # deactivate: its inputs are dropped (no estimate), then activate again
    transition = cdr.msg_class("lifecycle_msgs/msg/Transition")
    req = cdr.msg_class(f"{it.CHANGE_STATE}_Request")
    assert call(bus, "amcl/change_state", it.CHANGE_STATE, req(transition(id=4, label=""))).success
    state = call(bus, "amcl/get_state", it.GET_STATE, empty(it.GET_STATE)).current_state
    assert (state.id, state.label) == (2, "inactive")
    robot.step()
    service.wait_idle()
    assert pose_of(service).t == pytest.approx(robot.t(4))
    assert call(bus, "amcl/change_state", it.CHANGE_STATE, req(transition(id=3, label=""))).success
    assert not call(
        bus, "amcl/change_state", it.CHANGE_STATE, req(transition(id=1, label=""))
    ).success
    # set_initial_pose: REST's checks; a NaN refused with their words
    assert world.groundtruth is not None
    truth = world.groundtruth.poses[5]
    cov = np.diag([0.01, 0.01, 0.005])
    initial = cdr.msg_class(f"{it.SET_INITIAL_POSE}_Request")
    pose = convert.pose_with_covariance_stamped(robot.t(5), "map", tuple(truth), cov)
    call(bus, "set_initial_pose", it.SET_INITIAL_POSE, initial(pose=pose))
    assert adapter.initial_poses == 1
    robot.step()
    snap = wait_for(
        lambda: (s := pose_of(service)) is not None and s.t >= robot.t(6) - 1e-6 and s,
        what="the estimate after set_initial_pose",
    )
    assert np.hypot(*(snap.mean[:2] - world.groundtruth.poses[6, :2])) < 0.3
    assert snap.position_std < 1.0
    bad = convert.pose_with_covariance_stamped(robot.t(6), "map", (math.nan, 0.0, 0.0), cov)
    said = call(bus, "set_initial_pose", it.SET_INITIAL_POSE, initial(pose=bad))
    with pytest.raises(ValueError) as rest:
        service.relocalize(ROBOT, "pose", pose=(math.nan, 0.0, 0.0), cov=cov.tolist())
    assert isinstance(said, str) and str(rest.value) in said
    assert adapter.initial_poses == 1 and service.rejected == {"refused": 1}
    # reinitialize_global_localization: the cloud over the whole map
    call(bus, "reinitialize_global_localization", it.EMPTY_SRV, empty(it.EMPTY_SRV))
    robot.step()
    spread = wait_for(
        lambda: (s := pose_of(service)) is not None and s.t >= robot.t(7) - 1e-6 and s,
        what="the estimate after the global reinitialization",
    )
    assert spread.position_std > 2.0, spread.position_std  # the room is 16 m × 12 m
    call(bus, "request_nomotion_update", it.EMPTY_SRV, empty(it.EMPTY_SRV))
    assert adapter.service_calls == {
        "amcl/get_state": 2,
        "amcl/change_state": 3,
        "reinitialize_global_localization": 1,
        "set_initial_pose": 1,
        "request_nomotion_update": 1,
    }


def test_service_type_hashes_are_computed_like_the_messages() -> None:
    """The request and response hashes equal rosidl's generated ones for
    lifecycle_msgs/srv/GetState; so does the service's own hash (over its request,
    response and event), computed with the ServiceEventInfo of the distribution that
    generated them (Kilted: ``uint8[16] client_gid``; Jazzy's is ``char[16]``, rosbags'
    Jazzy store, which the server uses)."""
    from rosbags.typesys.base import Nodetype

    from server.protocol.ros2.interfaces import typestore
    from server.protocol.ros2.typehash import rihs01

    # rosidl_generator_c's get_state__description.c (lifecycle_msgs, Kilted)
    assert rihs01(f"{it.GET_STATE}_Request") == (
        "RIHS01_77a9c844e7975f15bc2221e8bbebafc4d118afb78c7f7071eef91f83f940f2f6"
    )
    assert rihs01(f"{it.GET_STATE}_Response") == (
        "RIHS01_fe249babab472e42cb5653b5d6a6b0c42a003b0fdfb84851aea3fde08760b4f5"
    )
    store = typestore()
    info = "service_msgs/msg/ServiceEventInfo"
    consts, fields = store.fielddefs[info]
    uint8_gid = (Nodetype.ARRAY, ((Nodetype.BASE, ("uint8", 0)), 16))
    kilted = [(n, uint8_gid if n == "client_gid" else d) for n, d in fields]
    store.fielddefs[info] = (consts, kilted)
    try:
        assert rihs01(it.GET_STATE) == (
            "RIHS01_800a0a5aae599782b02932de0caf563f6dc4e7e94b794eadde075ba2cbef9795"
        )
    finally:
        store.fielddefs[info] = (consts, fields)
    assert type_hash(it.GET_STATE) == rihs01(it.GET_STATE)  # Jazzy's, as served
    assert type_hash(it.GET_STATE) != (
        "RIHS01_800a0a5aae599782b02932de0caf563f6dc4e7e94b794eadde075ba2cbef9795"
    )


def laser_scan_cdr(
    t: float,
    ranges: list[float],
    *,
    angle_min: float = -1.0,
    angle_increment: float = 0.5,
    range_min: float = 0.1,
    range_max: float = 10.0,
    frame_id: str = "base_scan",
) -> bytes:
    """A ``sensor_msgs/LaserScan`` as rmw_zenoh sends it, built by hand (XCDR1 little
    endian; alignment counted from after the 4-byte encapsulation header)."""
    sec, nanosec = divmod(round(t * 1e9), 1_000_000_000)
    frame = frame_id.encode() + b"\0"
    body = struct.pack("<iI", sec, nanosec) + struct.pack("<I", len(frame)) + frame
    body += b"\0" * (-len(body) % 4)
    angle_max = angle_min + angle_increment * (len(ranges) - 1)
    body += struct.pack(
        "<7f", angle_min, angle_max, angle_increment, 0.0, 0.1, range_min, range_max
    )
    body += struct.pack(f"<I{len(ranges)}f", len(ranges), *ranges)
    body += struct.pack("<I", 0)  # no intensities
    return b"\x00\x01\x00\x00" + body


def put_raw(bus: Any, topic: str, type_name: str, payload: bytes, seq: int) -> None:
    attachment = wire.Attachment(seq, 0, bytes(16)).encode()
    bus.publish(key(topic, type_name), payload, attachment=attachment)


def test_laser_scans_reach_the_service_through_the_bus_decoder(ros, world) -> None:
    """``<ns>/scan`` (subscribed as amcl does, SensorDataQoS) becomes the bus's ``scan``:
    ROS's NaN (erroneous) becomes +inf (no return) and -inf (too close) 0.0; the robot's
    snapshots carry the latest scan (the viewer's path), counted as received by the
    adapter and, on this map without a grid, as unused by the service, never as a message
    the filter used (a map with a grid: tests/test_ros2_laser.py)."""
    service, bus, adapter = ros
    robot = RosRobot(bus, world)
    robot.step()
    wait_for(lambda: pose_of(service) is not None, what="a first estimate")
    raw = laser_scan_cdr(robot.t(0), [2.0, math.nan, -math.inf, math.inf, 3.5])
    put_raw(bus, "scan", it.LASER_SCAN, raw, 100)
    robot.step()
    snap = wait_for(
        lambda: (s := pose_of(service)) is not None and s.scan is not None and s,
        what="a snapshot with the scan",
    )
    scan = snap.scan
    assert scan.ranges.tolist() == [2.0, math.inf, 0.0, math.inf, 3.5]
    np.testing.assert_allclose(scan.angles, [-1.0, -0.5, 0.0, 0.5, 1.0])
    assert scan.message.t == pytest.approx(robot.t(0))
    assert scan.sensor_pose == (0.0, 0.0, 0.0)
    assert (scan.range_min, scan.range_max) == (pytest.approx(0.1), 10.0)
    assert adapter.laser_scans == 1
    m = service.metrics()
    assert m.laser_scans_unused == 1 and m.messages_received["scan"] == 0  # no grid
    assert service.rejected == {}


@pytest.mark.parametrize(
    ("ranges", "fields", "kind"),
    [
        ([1.0, -0.5, 2.0], {}, "bad_value"),  # a negative range
        ([1.0, 2.0], {"angle_increment": 0.0}, "bad_value"),
        ([1.0, 2.0], {"range_min": 5.0, "range_max": 1.0}, "bad_value"),
        ([1.0] * (bounds.MAX_SCAN_BEAMS + 1), {"angle_increment": 0.001}, "too_many_readings"),
        ([], {}, "bad_array"),
    ],
)
def test_bad_laser_scans_are_refused_by_the_bus_validation(
    ros, world, ranges: list[float], fields: dict[str, float], kind: str
) -> None:
    """The same refusals as a native robot's ``scan`` (one validation: the bus decoder's),
    counted ``malformed/<kind>``; the robot's other inputs are untouched."""
    service, bus, adapter = ros
    robot = RosRobot(bus, world)
    robot.step()
    wait_for(lambda: pose_of(service) is not None, what="a first estimate")
    put_raw(bus, "scan", it.LASER_SCAN, laser_scan_cdr(robot.t(0), ranges, **fields), 100)
    robot.step()
    wait_for(lambda: service.rejected.get("malformed") == 1, what="the rejection")
    assert adapter.laser_scans == 1
    (got,) = service.counts.rejected_kinds
    assert got[0] == "malformed" and got[1] == kind, got
    assert service.metrics().laser_scans_unused == 0
    assert pose_of(service).scan is None


def test_a_payload_that_is_no_laser_scan_is_undecodable(ros, world) -> None:
    service, bus, adapter = ros
    put_raw(bus, "scan", it.LASER_SCAN, laser_scan_cdr(T0, [1.0, 2.0])[:30], 1)
    wait_for(lambda: service.rejected.get("malformed") == 1, what="the rejection")
    assert service.counts.rejected_kinds == {("malformed", "undecodable"): 1}
    assert adapter.laser_scans == 0


def test_older_rmw_zenoh_peers_are_warned_about(ros, world, caplog) -> None:
    """A sample with a labelled attachment (rmw_zenoh Jazzy 0.2.0-0.2.3) and a token
    without type hashes (Humble's rmw_zenoh) are each warned about once, and listed; the
    sample's data is still used."""
    import logging

    service, bus, adapter = ros
    robot = RosRobot(bus, world)
    msg = convert.odometry_msg(robot.t(0), "odom", "base_link", (0.0, 0.0, 0.0))
    labelled = b"sequence_number" + bytes(8) + b"source_timestamp" + bytes(8) + bytes(17)
    with caplog.at_level(logging.WARNING, logger="beaconloc.ros2"):
        for _ in range(2):
            bus.publish(key("odom", it.ODOMETRY), cdr.encode(msg, it.ODOMETRY), attachment=labelled)
        humble = wire.Token(0, "beef", "0", "1", wire.NODE, "/", "rviz").key().replace(
            "/NN/", "/MP/"
        ) + (
            "/%robot1%amcl_pose/geometry_msgs::msg::dds_::PoseWithCovarianceStamped_/"
            "TypeHashNotSupported/::,10:,:,:,,"
        )
        token = bus.liveliness_token(humble)
    assert adapter.older_peers == {
        key("odom", it.ODOMETRY): "a labelled attachment (rmw_zenoh < 0.2.4)",
        "zid beef": "no type hashes (Humble's rmw_zenoh)",
    }
    warned = [
        r.getMessage()
        for r in caplog.records
        if "older" in r.getMessage() or "speaks" in r.getMessage()
    ]
    assert len(warned) == 2 and all(">= 0.2.4" in w for w in warned), warned
    token.close()
    assert service.rejected == {}


def test_amcl_pose_of_an_ambiguous_belief_is_its_best_mode_with_the_covering_cov(
    ros, world
) -> None:
    """nav2's amcl_pose has one pose: the best mode's mean, and the covariance of the whole
    belief about it (so a far second mode shows as a wide covariance, never as certainty)."""
    service, bus, adapter = ros
    got: list[Sample] = []
    bus.subscribe(key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), got.append)
    robot = RosRobot(bus, world)
    for _ in range(5):
        robot.step()
    wait_for(lambda: len(got) >= 5, what="5 amcl poses")
    service.wait_idle()
    snap = pose_of(service)
    assert snap is not None
    near = np.diag([0.01, 0.01, 0.005])
    best = Mode(mean=np.asarray(snap.mean), cov=near, weight=0.6)
    other = Mode(mean=snap.mean + np.array([4.0, 0.0, 0.0]), cov=near, weight=0.4)
    cov = covering_cov((best, other), best.mean)
    ambiguous = replace(snap, seq=snap.seq + 1, cov=cov, health="ambiguous", modes=(best, other))
    n = len(got)
    adapter._on_snapshot(ambiguous)  # the service's snapshot listener, as after a step
    wait_for(lambda: len(got) > n, what="the ambiguous amcl pose")
    amcl = cdr.decode(got[-1].payload, it.POSE_WITH_COVARIANCE_STAMPED)
    assert convert.planar(amcl.pose.pose) == pytest.approx(tuple(best.mean), abs=1e-9)
    cov3 = convert.cov3_from_cov6(amcl.pose.covariance)
    np.testing.assert_allclose(cov3, cov)
    assert cov3[0, 0] == pytest.approx(0.01 + 0.4 * 4.0**2)  # the far mode widens it


def test_the_graph_shows_a_beaconloc_node_and_robot_liveliness(ros, world) -> None:
    service, bus, _ = ros
    tokens: dict[str, bool] = {}
    bus.watch_liveliness(wire.domain_tokens(0), lambda k, alive: tokens.__setitem__(k, alive))
    parsed = [wire.parse_token(k) for k, alive in tokens.items() if alive]
    nodes = [t for t in parsed if t.kind == wire.NODE]
    assert [(t.node_name, t.namespace, t.zid) for t in nodes] == [("beaconloc", "/", ZID)]
    subs = {t.topic: t for t in parsed if t.kind == wire.SUBSCRIPTION}
    pubs = {t.topic: t for t in parsed if t.kind == wire.PUBLISHER}
    assert set(subs) == {
        "/robot1/odom",
        "/robot1/landmarks",
        "/robot1/beacons",
        "/robot1/initialpose",
        "/robot1/scan",
        "/robot1/tf",
        "/robot1/tf_static",
    }
    assert subs["/robot1/scan"].qos == wire.Qos(reliability=wire.BEST_EFFORT, depth=5)
    assert subs["/robot1/tf"].qos == wire.Qos(depth=100)  # tf2's listener
    assert subs["/robot1/tf_static"].qos == wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=100)
    assert set(pubs) == {"/robot1/amcl_pose", "/robot1/particle_cloud", "/robot1/tf"}
    assert subs["/robot1/odom"].type_name == it.ODOMETRY
    assert subs["/robot1/odom"].type_hash == type_hash(it.ODOMETRY)
    assert pubs["/robot1/tf"].qos == wire.Qos(depth=100)
    assert len({t.entity_id for t in parsed}) == len(parsed)
    # the robot's odometry publisher token makes it online; its withdrawal offline
    driver = wire.Token(
        0,
        "ffff",
        "0",
        "1",
        wire.PUBLISHER,
        NS,
        "driver",
        topic="/robot1/odom",
        type_name=it.ODOMETRY,
        type_hash=type_hash(it.ODOMETRY),
        qos=wire.Qos(depth=10),
    )
    token = bus.liveliness_token(driver.key())
    RosRobot(bus, world).step()
    wait_for(lambda: service.robots() and service.robot(ROBOT).online, what="robot online")
    token.close()
    wait_for(lambda: not service.robot(ROBOT).online, what="robot offline")


def test_an_oversize_ros_payload_is_counted(tmp_path, world) -> None:
    with make_service(tmp_path, world) as service:
        server_bus = InMemoryBus()
        capped = server_bus.peer(max_payload_bytes=1000)
        adapter = Ros2Adapter(capped, service, Ros2Config(namespaces=(NS,)), zid=ZID)
        server_bus.publish(key("landmarks", it.LANDMARK_READINGS), bytes(2000))
        assert service.rejected == {"oversize": 1}
        adapter.close()


def test_bad_ros_input_is_counted_like_native_input(ros, world) -> None:
    service, bus, _ = ros
    robot = RosRobot(bus, world)
    robot.step()
    wrong_hash = key("odom", it.ODOMETRY).rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
    bus.publish(wrong_hash, b"\x00\x01\x00\x00")
    bus.publish(key("landmarks", it.LANDMARK_READINGS), b"\x00\x01\x00\x00garbage")
    # a NaN range passes CDR but not the service's own validation
    nan = convert.landmark_readings_msg(T0 + 5, "base_link", [1], [math.nan], [0.0])
    robot.put("landmarks", it.LANDMARK_READINGS, nan)
    wait_for(lambda: sum(service.rejected.values()) >= 3, what="three rejections")
    assert service.rejected == {"bad_key": 1, "malformed": 2}


# the plain filter: no recovery moves the particles back before the test looks
@pytest.mark.parametrize("ros", [{"strategy": "none"}], indirect=True)
def test_initialpose_relocalizes_through_the_validated_path(ros, world) -> None:
    service, bus, adapter = ros
    robot = RosRobot(bus, world)
    for _ in range(5):
        robot.step()
    wait_for(lambda: (s := pose_of(service)) is not None and s.t >= robot.t(4) - 1e-6)
    cov = np.diag([0.01, 0.01, 0.005])
    assert world.groundtruth is not None
    truth = world.groundtruth.poses[4]
    target = (float(truth[0]) + 1.5, float(truth[1]), float(truth[2]))
    msg = convert.pose_with_covariance_stamped(robot.t(4), "map", target, cov)
    robot.put("initialpose", it.POSE_WITH_COVARIANCE_STAMPED, msg)
    wait_for(lambda: adapter.initial_poses == 1, what="the initial pose applied")
    robot.step()  # an estimate after the relocalization
    snap = wait_for(
        lambda: (s := pose_of(service)) is not None and s.t >= robot.t(5) - 1e-6 and s,
        what="the estimate after the initial pose",
    )
    moved = np.asarray(target[:2]) + (world.groundtruth.poses[5, :2] - truth[:2])
    assert np.hypot(*(snap.mean[:2] - moved)) < 0.5  # it went there
    assert np.hypot(*(snap.mean[:2] - world.groundtruth.poses[5, :2])) > 1.0
    far = convert.pose_with_covariance_stamped(robot.t(5), "map", (1e6, 0.0, 0.0), cov)
    robot.put("initialpose", it.POSE_WITH_COVARIANCE_STAMPED, far)
    other = convert.pose_with_covariance_stamped(robot.t(5), "odom", target, cov)
    robot.put("initialpose", it.POSE_WITH_COVARIANCE_STAMPED, other)
    wait_for(lambda: service.rejected.get("refused", 0) >= 2, what="two refused initial poses")
    assert service.rejected == {"refused": 2}
    assert adapter.initial_poses == 1


def test_settings_name_the_ros2_robots_and_domain(monkeypatch: pytest.MonkeyPatch) -> None:
    from pydantic import ValidationError

    from beaconloc.runner import ros2_node_name
    from server.settings import Settings

    monkeypatch.setenv("BEACONLOC_ROS2_NAMESPACES", "/robot1, robot2/")
    monkeypatch.setenv("BEACONLOC_ROS2_DOMAIN", "7")
    st = Settings.load()
    assert (st.ros2_namespaces, st.ros2_domain) == (["/robot1", "/robot2"], 7)
    assert Settings.load(ros2_namespaces='["/a"]').ros2_namespaces == ["/a"]
    monkeypatch.delenv("BEACONLOC_INSTANCE", raising=False)
    monkeypatch.delenv("BEACONLOC_ROS2_NODE_NAME", raising=False)
    assert ros2_node_name(Settings.load()) == "beaconloc"  # alone: today's /beaconloc
    assert ros2_node_name(Settings.load(instance="shard-2")) == "beaconloc_shard_2"
    assert ros2_node_name(Settings.load(instance="s1", ros2_node_name="loc")) == "loc"
    with pytest.raises(ValidationError):
        Settings.load(ros2_node_name="shard/1")
    monkeypatch.setenv("BEACONLOC_ROS2_NAMESPACES", "/, /robot2")  # a root robot too
    assert Settings.load().ros2_namespaces == ["/", "/robot2"]
    for bad in ("/robot 1", "/root, /"):  # /root and / are both robot "root"
        monkeypatch.setenv("BEACONLOC_ROS2_NAMESPACES", bad)
        with pytest.raises(ValidationError):
            Settings.load()
    monkeypatch.delenv("BEACONLOC_ROS2_NAMESPACES")
    assert Settings.load().ros2_namespaces == []


class _OwnsAll:
    """Shards' ownership that owns every robot (the adapter then starts its mover thread)."""

    def __init__(self) -> None:
        self.listeners: list[Any] = []

    def owns(self, robot_id: str) -> bool:
        return True

    def add_ownership_listener(self, listener: Any) -> None:
        self.listeners.append(listener)


@pytest.mark.parametrize("ownership", [None, _OwnsAll()], ids=["alone", "shards"])
def test_a_refused_namespace_at_start_leaves_nothing_declared(
    tmp_path: Path, world: Scenario, ownership: Any
) -> None:
    """Two namespaces with one robot id (``/fleet/r1``, ``/fleet_r1``): the constructor
    raises, and what it declared before (the node, the first robot's subscriptions and
    tokens, the ownership thread) is gone: that robot's data no longer reaches the service."""
    from server.bus.ros2 import NamespaceConflict

    with make_service(tmp_path, world) as service:
        bus = InMemoryBus()
        config = Ros2Config(namespaces=("/fleet/r1", "/fleet_r1"))
        with pytest.raises(NamespaceConflict, match="fleet_r1"):
            Ros2Adapter(bus, service, config, zid=ZID, ownership=ownership)
        assert bus.hub.subscribers == {} and bus.hub.alive() == [] and bus.hub.watchers == {}
        assert bus._decls == {}
        wait_for(
            lambda: not [t for t in threading.enumerate() if t.name.startswith("beaconloc-ros2")],
            what="the adapter's threads to end",
        )
        robot = RosRobot(bus.peer(), world, ns="/fleet/r1")
        for _ in range(5):
            robot.step()
        assert service.robots() == [] and service.rejected == {}
        bus.close()
