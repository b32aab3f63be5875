"""BeaconLoc as a drop-in for nav2's amcl, live over a real Zenoh router (opened from
Python): what a nav2 user's nodes see of it through rmw_zenoh.

The subscribers here are written from rmw_zenoh's own sources, with zenoh and zenoh-ext
directly (not through this project's bus): a TRANSIENT_LOCAL subscription is zenoh-ext's
advanced subscriber with ``history`` (``detect_late_publishers``, ``max_samples`` = depth),
heartbeat recovery and ``subscriber_detection``, as ``SubscriptionData::init`` declares it;
a VOLATILE one is a plain subscriber."""

from __future__ import annotations

import contextlib
import itertools
import queue
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
import zenoh.ext

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.ros2 import Ros2Adapter, Ros2Config
from server.bus.zenoh_bus import ZenohBus, zenoh_config
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.typehash import type_hash
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService
from tests.support import WAIT_S, wait_for
from tests.test_ros2_adapter import NS, RosRobot, key, laser_scan_cdr, make_service
from tests.test_ros2_live import endpoint  # noqa: F401 (fixture: the router)
from tests.test_ros2_tf import LASER, tf_message_cdr

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=60), 11)


class Received:
    """Samples handed over from Zenoh's callback thread: :meth:`put` only queues."""

    def __init__(self) -> None:
        self.q: queue.Queue[tuple[bytes, bytes | None]] = queue.Queue()

    def put(self, zs: zenoh.Sample) -> None:
        att = zs.attachment
        self.q.put((zs.payload.to_bytes(), None if att is None else att.to_bytes()))

    def next(self, what: str) -> tuple[bytes, bytes | None]:
        try:
            return self.q.get(timeout=WAIT_S)
        except queue.Empty:
            raise AssertionError(f"nothing received in {WAIT_S} s: {what}") from None


@contextlib.contextmanager
def session(connect: str) -> Iterator[zenoh.Session]:
    s = zenoh.open(zenoh_config(connect=[connect]))
    try:
        yield s
    finally:
        s.close()


def transient_local_subscriber(s: zenoh.Session, key_expr: str, depth: int, got: Received) -> Any:
    """A RELIABLE + TRANSIENT_LOCAL subscription as rmw_zenoh (Jazzy >= 0.2.2) declares it."""
    return zenoh.ext.declare_advanced_subscriber(
        s,
        key_expr,
        got.put,
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=depth),
        recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        subscriber_detection=True,
    )


@contextlib.contextmanager
def served(
    tmp: Path,
    world: Scenario,
    connect: str,
    namespaces: tuple[str, ...] = (NS,),
    service: dict[str, Any] | None = None,
    **config: Any,
) -> Iterator[tuple[LocalizationService, Ros2Adapter]]:
    """The service (``service``: its config) and the ROS 2 adapter (serving
    ``namespaces``; ``config``: its config) on a Zenoh session."""
    with make_service(tmp, world, **(service or {})) as svc:
        bus = ZenohBus.open([connect])
        adapter = Ros2Adapter(bus, svc, Ros2Config(namespaces=namespaces, **config), zid=bus.zid)
        try:
            yield svc, adapter
        finally:
            adapter.close()
            bus.close()


def test_a_late_transient_local_subscriber_gets_the_last_amcl_pose_at_once(
    tmp_path,
    endpoint,  # noqa: F811
    world,
) -> None:
    """No estimate is made after the late subscriber joins, so what it gets can only come
    from the publisher's cache: the last pose, with its attachment (sequence number, gid)."""
    amcl_key = key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED)
    with (
        served(tmp_path, world, endpoint) as (service, _adapter),
        ZenohBus.open([endpoint]) as robot_bus,
        session(endpoint) as early_s,
        session(endpoint) as late_s,
    ):
        early = Received()
        early_sub = early_s.declare_subscriber(amcl_key, early.put)
        robot = RosRobot(robot_bus, world)
        # the first step's pose reaching the early subscriber: every route is up
        robot.step()
        last = early.next("the first amcl_pose")
        for _ in range(4):
            robot.step()
        for k in range(4):
            last = early.next(f"amcl_pose {k + 2}")
        service.wait_idle()
        seq = wire.Attachment.decode(last[1] or b"").sequence_number
        assert seq == 5
        late = Received()
        late_sub = transient_local_subscriber(late_s, amcl_key, 1, late)
        got = late.next("the cached amcl_pose for the late transient_local subscriber")
        assert got == last
        msg = cdr.decode(got[0], it.POSE_WITH_COVARIANCE_STAMPED)
        assert msg.header.frame_id == "map"
        late_sub.undeclare()
        early_sub.undeclare()


def test_without_the_cache_a_late_subscriber_gets_nothing(
    tmp_path,
    endpoint,  # noqa: F811
    world,
) -> None:
    """The control of the test above: the same late subscription on ``particle_cloud``
    (best effort, volatile, as amcl's) gets nothing old: the next cloud is the first it
    sees."""
    cloud_key = key("particle_cloud", it.PARTICLE_CLOUD)
    with (
        served(tmp_path, world, endpoint) as (service, _adapter),
        ZenohBus.open([endpoint]) as robot_bus,
        session(endpoint) as early_s,
        session(endpoint) as late_s,
    ):
        early = Received()
        early_sub = early_s.declare_subscriber(cloud_key, early.put)
        robot = RosRobot(robot_bus, world)
        robot.step()
        early.next("the first particle cloud")
        service.wait_idle()
        late = Received()
        late_sub = transient_local_subscriber(late_s, cloud_key, 1, late)
        # the late subscription is routed once a fresh sample reaches it
        done = threading.Event()
        while not done.is_set():
            robot.step()
            seq_early = wire.Attachment.decode(early.next("a particle cloud")[1] or b"")
            got = late.next("a fresh particle cloud") if not late.q.empty() else None
            if got is not None:
                seq_late = wire.Attachment.decode(got[1] or b"").sequence_number
                assert seq_late > 1, "the late subscriber got an old cloud"
                done.set()
            assert seq_early.sequence_number < 50, "the late subscriber never heard a cloud"
        late_sub.undeclare()
        early_sub.undeclare()


def test_a_stalled_subscriber_does_not_delay_other_robots_poses(
    tmp_path,
    endpoint,  # noqa: F811
    world,
) -> None:
    """A subscriber of robot1's particle clouds whose Zenoh thread is stuck (a process of
    its own, :mod:`tests.integration.stalled_subscriber`) while both robots are served by
    one adapter on one session. robot1's large clouds (16000 particles, about 1 MB each)
    soon fill every buffer to it. With congestion control BLOCK, the router waits on the
    full link, so the server's next put waits too, with every robot's output behind it,
    until the router gives up on the stuck link after ``wait_before_close`` (5 s) and
    closes it: the stuck session's liveliness token then vanishes. With rmw_zenoh's DROP
    the router drops the clouds it cannot deliver, nothing waits and nothing is closed:
    robot2's pose of every step comes (each waited for, a condition with a generous
    timeout) while the stuck session stays connected throughout. No duration is
    measured: what fails under BLOCK is the link closed (seen by liveliness, an event)."""
    namespaces = ("/robot1", "/robot2")
    cloud_key = key("particle_cloud", it.PARTICLE_CLOUD, ns="/robot1")
    stuck = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.integration.stalled_subscriber",
            endpoint,
            cloud_key,
            "test/stuck",
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[2],
    )
    said: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(
        target=lambda: [said.put(line.strip()) for line in stuck.stdout or ()], daemon=True
    )
    reader.start()
    big = {"n_particles": 16000, "particle_sample": 16000}
    try:
        assert said.get(timeout=WAIT_S) == "ready"
        with (
            served(tmp_path, world, endpoint, namespaces, big, max_particles=16000) as (_s, _a),
            ZenohBus.open([endpoint]) as robot_bus,
            session(endpoint) as healthy_s,
        ):
            presence: queue.Queue[bool] = queue.Queue()
            watch = healthy_s.liveliness().declare_subscriber(
                "test/stuck",
                lambda zs: presence.put(zs.kind == zenoh.SampleKind.PUT),
                history=True,
            )
            assert presence.get(timeout=WAIT_S), "the stuck session's token never came"
            healthy = Received()
            poses = healthy_s.declare_subscriber(
                key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED, ns="/robot2"), healthy.put
            )
            robots = [RosRobot(robot_bus, world, ns=ns) for ns in namespaces]
            n = len(world.odometry)
            stalled_at: int | None = None
            for k in range(n):
                for r in robots:
                    r.step()
                t = robots[1].t(k)
                while True:  # robot2's estimate of step k (each step gives one)
                    payload, _att = healthy.next(f"robot2's amcl_pose of step {k}")
                    msg = cdr.decode(payload, it.POSE_WITH_COVARIANCE_STAMPED)
                    if convert.stamp_seconds(msg.header.stamp) >= t - 1e-6:
                        break
                if stalled_at is None and not said.empty():
                    assert said.get_nowait() == "stalled"
                    stalled_at = k
            # The first clouds may go out before the stuck session's subscription has reached
            # the server's session (ci at ff50a92: step 0's did), so the stall is seen at
            # the first cloud delivered, not necessarily step 0's; waited for, not timed.
            if stalled_at is None:
                assert said.get(timeout=WAIT_S) == "stalled", "the stuck subscriber never stalled"
                stalled_at = n
            assert stalled_at <= n // 4, (
                f"the subscriber stalled only at step {stalled_at} of {n}: too few steps tested"
            )
            assert stuck.poll() is None, "the stuck subscriber's process ended"
            changes = [presence.get_nowait() for _ in range(presence.qsize())]
            assert changes == [], f"the stuck subscriber's link was closed: {changes}"
            print(f"{n} steps: robot2's poses all came; robot1's stuck from step {stalled_at}")
            poses.undeclare()
            watch.undeclare()
    finally:
        if stuck.stdin is not None:
            stuck.stdin.close()
        stuck.kill()
        stuck.wait(WAIT_S)


def test_tf_carries_map_to_odom_post_dated_and_republished_while_no_readings_arrive(
    tmp_path,
    endpoint,  # noqa: F811
    world,
) -> None:
    """After the last estimate nothing more is sent, yet ``/tf`` keeps carrying the latest
    ``map → odom`` from the rate thread (50 Hz here), each stamped later than the one
    before and at least ``transform_tolerance`` (1 s, amcl's default) after the last
    estimate. Counted, not timed: the rate itself is checked with a test clock in
    ``tests/test_ros2_adapter.py``."""
    tf_key = key("tf", it.TF_MESSAGE)
    with (
        served(tmp_path, world, endpoint, tf_rate_hz=50.0) as (service, _adapter),
        ZenohBus.open([endpoint]) as robot_bus,
        session(endpoint) as tf_s,
    ):
        got = Received()
        sub = tf_s.declare_subscriber(tf_key, got.put)
        amcl = Received()
        amcl_sub = tf_s.declare_subscriber(
            key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), amcl.put
        )
        robot = RosRobot(robot_bus, world)
        robot.step()
        amcl.next("the first estimate")
        for _ in range(4):
            robot.step()
        for k in range(4):
            amcl.next(f"estimate {k + 2}")
        service.wait_idle()
        last_t = robot.t(4)

        def transform(sample: tuple[bytes, bytes | None]) -> tuple[float, tuple[float, ...]]:
            (tr,) = cdr.decode(sample[0], it.TF_MESSAGE).transforms
            assert (tr.header.frame_id, tr.child_frame_id) == ("map", "odom")
            v = tr.transform
            return convert.stamp_seconds(tr.header.stamp), (
                v.translation.x,
                v.translation.y,
                v.rotation.z,
                v.rotation.w,
            )

        # skip to the estimate's own transform, then count republications of it
        stamp, latest = transform(got.next("the last estimate's transform"))
        while stamp < last_t + 1.0 - 1e-6:
            stamp, latest = transform(got.next("the last estimate's transform"))
        seen = [stamp]
        while len(seen) < 10:
            st, corr = transform(got.next(f"republication {len(seen)}"))
            if corr != latest:  # the last estimate's transform came after this one
                latest = corr
                seen = [st]
                continue
            seen.append(st)
        assert all(b > a for a, b in itertools.pairwise(seen)), seen
        assert min(seen) >= last_t + 1.0 - 1e-6
        sub.undeclare()
        amcl_sub.undeclare()


def test_nav2_simple_commanders_get_state_is_answered_live(
    tmp_path,
    endpoint,  # noqa: F811
    world,
) -> None:
    """``waitUntilNav2Active(localizer='amcl')`` calls ``amcl/get_state`` until it says
    active: over a real router, a query written as rmw_zenoh's client sends it (CDR of
    ``GetState_Request``, the 33-byte attachment) gets one reply on the service's key,
    ``active``, whose attachment carries the request's sequence number and gid."""
    srv = it.GET_STATE
    name = wire.fully_qualified(NS, "amcl/get_state")
    k = wire.topic_key(0, name, srv, type_hash(srv))
    gid = bytes(range(16, 32))
    request = cdr.msg_class(f"{srv}_Request")(structure_needs_at_least_one_member=0)
    with (
        served(tmp_path, world, endpoint) as (_service, _adapter),
        session(endpoint) as client,
    ):
        tokens = [
            str(r.ok.key_expr)
            for r in client.liveliness().get(wire.domain_tokens(0), timeout=WAIT_S)
            if r.ok is not None
        ]
        servers = [t for t in map(wire.parse_token, tokens) if t.kind == wire.SERVICE]
        assert name in {t.topic for t in servers}
        replies = list(
            client.get(
                k,
                payload=cdr.encode(request, f"{srv}_Request"),
                attachment=wire.Attachment(42, 1, gid).encode(),
                timeout=WAIT_S,
            )
        )
        assert len(replies) == 1 and replies[0].ok is not None, replies
        ok = replies[0].ok
        assert str(ok.key_expr) == k
        state = cdr.decode(ok.payload.to_bytes(), f"{srv}_Response").current_state
        assert (state.id, state.label) == (3, "active")
        back = wire.Attachment.decode(ok.attachment.to_bytes())
        assert (back.sequence_number, back.gid) == (42, gid)


def static_broadcaster(s: zenoh.Session, key_expr: str) -> Any:
    """tf2_ros's ``StaticTransformBroadcaster`` as rmw_zenoh declares its publisher
    (RELIABLE + TRANSIENT_LOCAL, depth 1): zenoh-ext's advanced publisher with a cache of
    one sample, sample-miss detection by heartbeat and publisher detection."""
    return zenoh.ext.declare_advanced_publisher(
        s,
        key_expr,
        cache=zenoh.ext.CacheConfig(1),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=0.5),
        publisher_detection=True,
    )


def test_a_tf_static_published_before_the_server_places_its_laser_live(
    tmp_path,
    endpoint,  # noqa: F811
    world,
) -> None:
    """robot_state_publisher's ``tf_static`` (base_link → laser, x 0.2 m, yaw 0.5 rad) put
    once, before the adapter starts: the adapter's transient-local subscription (an
    advanced subscriber on the topic's key for any type hash) gets it from the robot's
    cache, so the first scan's sensor pose on the robot is tf's, not the setting's."""
    with session(endpoint) as robot_s, ZenohBus.open([endpoint]) as robot_bus:
        pub = static_broadcaster(robot_s, key("tf_static", it.TF_MESSAGE))
        pub.put(tf_message_cdr([LASER]), attachment=wire.Attachment(1, 0, bytes(16)).encode())
        with served(tmp_path, world, endpoint, scan_sensor_pose=(0.05, 0.0, 0.0)) as (
            service,
            adapter,
        ):
            wait_for(lambda: adapter.tf_messages >= 1, what="the cached tf_static")
            robot = RosRobot(robot_bus, world)
            robot.step()
            raw = laser_scan_cdr(robot.t(0), [1.0, 2.0, 3.0], frame_id="laser")
            attachment = wire.Attachment(9, 0, bytes(16)).encode()
            robot_bus.publish(key("scan", it.LASER_SCAN), raw, attachment=attachment)
            wait_for(lambda: adapter.laser_scans >= 1, what="the scan at the adapter")
            assert (adapter.scan_pose_from_tf, adapter.scan_pose_from_setting) == (1, 0)
            assert service.rejected == {}
        pub.undeclare()
