"""Issue 16's "done": a simulated robot that publishes only ROS 2 messages localizes as
accurately as one speaking the native protocol, live, over a real Zenoh router.

The server is the composition ``beaconloc server`` runs (the service, the bus bridge and
the ROS 2 adapter on a :class:`~server.bus.zenoh_bus.ZenohBus`), started afresh with the
same seed for each run. The same scenario is driven twice from other Zenoh sessions:
natively (``beaconloc/robot/<id>/{odom,landmarks,beacons}``), and as ROS 2 messages from
zenoh-ros2-sdk's publishers (``nav_msgs/Odometry`` poses, the beaconloc_msgs readings,
with the SDK's own keys, type hashes and attachments). Each run is lock-step: a step is
published once the output of the one before has come back over the bus (the native
``pose``, the ROS ``amcl_pose`` decoded by the SDK's subscriber), so every frame is
applied and none is dropped by a congested queue. The steady-state mean position errors
(the last 4/5 of the run) of the outputs received must agree within 10 % (+ 1 mm)."""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.base import Sample
from server.bus.bridge import BusBridge
from server.bus.ros2 import Ros2Adapter, Ros2Config
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, decode, f64_array
from server.protocol.ros2 import convert
from server.protocol.ros2 import interfaces as it
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig
from tests.integration.ros2_robot import sdk_publish_step
from tests.support import WAIT_S, make_store, wait_for
from tests.test_ros2_adapter import ROBOT, T0, NativeRobot
from tests.test_ros2_live import endpoint, sdk  # noqa: F401 (fixtures: the router, the SDK)

pytestmark = pytest.mark.slow

NS, STEPS = "/robot1", 200


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=STEPS), 11)


class Outputs:
    """The position (x, y) of each estimate received, by its stamp; :meth:`wait` blocks
    until one stamped ``t`` or later has come."""

    def __init__(self) -> None:
        self.xy: dict[float, np.ndarray] = {}
        self._cond = threading.Condition()
        self._latest = -math.inf

    def put(self, t: float, xy: np.ndarray) -> None:
        with self._cond:
            self.xy[round(t, 6)] = xy
            self._latest = max(self._latest, t)
            self._cond.notify_all()

    def wait(self, t: float, what: Callable[..., str]) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: self._latest >= t - 1e-6, WAIT_S):
                raise AssertionError(f"no estimate stamped {t} in {WAIT_S} s: {what()}")

    def steady_error(self, world: Scenario) -> tuple[float, int]:
        """(mean position error (m) over the run's last 4/5, estimates received)."""
        assert world.groundtruth is not None
        with self._cond:
            got = dict(self.xy)
        err = [
            float(np.hypot(*(got[round(T0 + k * world.dt, 6)] - world.groundtruth.poses[k, :2])))
            for k in range(STEPS // 5, STEPS)
            if round(T0 + k * world.dt, 6) in got
        ]
        return float(np.mean(err)), len(got)


@contextlib.contextmanager
def server(tmp: Path, world: Scenario, connect: str) -> Iterator[LocalizationService]:
    """The service, bridge and ROS 2 adapter (serving ``NS``) on a Zenoh session."""
    store = make_store(tmp / "db.sqlite", world)
    service = LocalizationService(
        store, ServiceConfig(n_particles=500, seed=1, default_map="paper", hold_s=5.0)
    )
    service.start()
    bus = ZenohBus.open([connect])
    bridge = BusBridge(bus, service, keys=Keys(), instance="live")
    adapter = Ros2Adapter(bus, service, Ros2Config(namespaces=(NS,)), zid=bus.zid, ownership=bridge)
    try:
        yield service
    finally:
        adapter.close()
        bridge.close()
        bus.close()
        service.stop()
        store.close()


def native_run(tmp: Path, world: Scenario, connect: str) -> tuple[float, int, dict]:
    out = Outputs()
    with server(tmp / "native", world, connect) as service:
        bus = ZenohBus.open([connect])

        def on_pose(s: Sample) -> None:
            r = decode(PoseReport, s.payload)
            out.put(r.t, f64_array("mean", r.mean)[:2])

        sub = bus.subscribe(Keys().robot(ROBOT, "pose"), on_pose)
        robot = NativeRobot(bus, world)
        try:
            for k in range(STEPS):
                robot.step()
                out.wait(T0 + k * world.dt, lambda k=k: f"native step {k}, {service.rejected}")
            rejected = dict(service.rejected)
        finally:
            sub.close()
            bus.close()
    return (*out.steady_error(world), rejected)


def ros_run(tmp: Path, world: Scenario, lib: Any, port: int) -> tuple[float, int, dict]:
    out = Outputs()
    common = {"router_ip": "127.0.0.1", "router_port": port, "domain_id": 0}
    with server(tmp / "ros", world, f"tcp/127.0.0.1:{port}") as service:
        ends: list[Any] = []
        try:

            def on_amcl(msg: Any) -> None:
                x, y, _ = convert.planar(msg.pose.pose)
                out.put(convert.stamp_seconds(msg.header.stamp), np.array([x, y]))

            ends.append(
                lib.ROS2Subscriber(
                    f"{NS}/amcl_pose",
                    it.POSE_WITH_COVARIANCE_STAMPED,
                    on_amcl,
                    node_name="rviz",
                    **common,
                )
            )
            odom, landmarks, beacons = (
                lib.ROS2Publisher(
                    f"{NS}/{topic}", type_name, node_name="driver", namespace=NS, **common
                )
                for topic, type_name in (
                    ("odom", it.ODOMETRY),
                    ("landmarks", it.LANDMARK_READINGS),
                    ("beacons", it.BEACON_DETECTIONS),
                )
            )
            ends += [odom, landmarks, beacons]
            # the SDK's odometry publisher token reached the adapter: the paths are up
            wait_for(
                lambda: ROBOT in service.robot_ids() and service.robot(ROBOT).online,
                what="the robot online from its publisher token",
            )
            pose = (0.0, 0.0, 0.0)
            for k in range(STEPS):
                t = T0 + k * world.dt
                pose = sdk_publish_step(world, k, t, pose, odom, landmarks, beacons)
                out.wait(t, lambda k=k: f"ROS step {k}, {service.rejected}")
            rejected = dict(service.rejected)
        finally:
            for end in ends:
                end.close()
    return (*out.steady_error(world), rejected)


def test_a_ros_only_robot_localizes_live_as_accurately_as_a_native_one(
    tmp_path,
    endpoint,  # noqa: F811
    sdk,  # noqa: F811
    world,
) -> None:
    lib, port = sdk
    native, n_native, native_rejected = native_run(tmp_path, world, endpoint)
    ros, n_ros, ros_rejected = ros_run(tmp_path, world, lib, port)
    print(
        f"live steady-state mean error over {STEPS} steps: native {native:.5f} m "
        f"({n_native} poses), ROS 2 {ros:.5f} m ({n_ros} amcl_pose)"
    )
    assert native_rejected == {} and ros_rejected == {}
    assert n_native == STEPS and n_ros == STEPS  # every frame applied, every output heard
    assert ros <= 0.2, f"steady-state mean error {ros:.3f} m"
    assert ros <= 1.1 * native + 1e-3, (ros, native)
