"""BeaconLoc as a drop-in for nav2's amcl, live over a real Zenoh router (opened from
Python): what a nav2 user's nodes see of it through rmw_zenoh.

The subscribers here are written from rmw_zenoh's own sources, with zenoh and zenoh-ext
directly (not through this project's bus): a TRANSIENT_LOCAL subscription is zenoh-ext's
advanced subscriber with ``history`` (``detect_late_publishers``, ``max_samples`` = depth),
heartbeat recovery and ``subscriber_detection``, as ``SubscriptionData::init`` declares it;
a VOLATILE one is a plain subscriber."""

from __future__ import annotations

import contextlib
import queue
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
from server.protocol.ros2 import cdr, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService
from tests.support import WAIT_S
from tests.test_ros2_adapter import NS, RosRobot, key, make_service
from tests.test_ros2_live import endpoint  # noqa: F401 (fixture: the router)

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
    tmp: Path, world: Scenario, connect: str, **config: Any
) -> Iterator[tuple[LocalizationService, Ros2Adapter]]:
    """The service and the ROS 2 adapter (serving ``NS``) on a Zenoh session."""
    with make_service(tmp, world) as service:
        bus = ZenohBus.open([connect])
        adapter = Ros2Adapter(bus, service, Ros2Config(namespaces=(NS,), **config), zid=bus.zid)
        try:
            yield service, adapter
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
