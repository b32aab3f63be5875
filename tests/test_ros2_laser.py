"""A ROS 2 laser robot through the rmw_zenoh adapter: ``nav_msgs/Odometry`` poses and
``sensor_msgs/LaserScan`` in CDR (built by hand) on a map with an occupancy grid reach the
filter, which localizes the robot from them alone."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from server.bus.memory import InMemoryBus
from server.bus.ros2 import Ros2Adapter, Ros2Config
from server.protocol.messages import decode_scan, encode
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.service.service import LocalizationService, ServiceConfig
from server.store.sqlite import SqliteStore
from tests import laser_robot
from tests.laser_robot import LaserRun, laser_run
from tests.support import wait_for
from tests.test_ros2_adapter import NS, ROBOT, ZID, key, laser_scan_cdr, pose_of, put_raw
from tests.test_service_scans import LASER_CONFIG


@pytest.fixture(scope="module")
def run() -> LaserRun:
    return laser_run(250)


@contextlib.contextmanager
def ros_on_grid(tmp_path: Path) -> Iterator[tuple[LocalizationService, InMemoryBus, Ros2Adapter]]:
    store = SqliteStore(tmp_path / "laser.sqlite")
    laser_robot.store_room_map(store)
    service = LocalizationService(store, ServiceConfig(**LASER_CONFIG))  # type: ignore[arg-type]
    service.start()
    server_bus = InMemoryBus()
    robot_bus = server_bus.peer()
    adapter = Ros2Adapter(server_bus, service, Ros2Config(namespaces=(NS,)), zid=ZID)
    try:
        yield service, robot_bus, adapter
    finally:
        adapter.close()
        robot_bus.close()
        server_bus.close()
        service.stop()
        store.close()


def test_a_ros2_laser_robot_is_localized_by_its_laser_scans(tmp_path: Path, run: LaserRun) -> None:
    with ros_on_grid(tmp_path) as (service, bus, adapter):
        pose = (0.0, 0.0, 0.0)  # the robot's odometry frame: where it started
        n = len(run.scans)
        for k in range(n):
            t = run.t(k)
            pose = convert.compose(pose, tuple(run.odometry[k]))
            odom = convert.odometry_msg(t, "odom", "base_link", pose)
            attachment = wire.Attachment(2 * k, 0, bytes(16)).encode()
            bus.publish(
                key("odom", it.ODOMETRY), cdr.encode(odom, it.ODOMETRY), attachment=attachment
            )
            m = run.scans[k]
            ranges = np.frombuffer(m.ranges, "<f4").tolist()
            raw = laser_scan_cdr(
                t,
                ranges,
                angle_min=m.angle_min,
                angle_increment=m.angle_increment,
                range_min=m.range_min,
                range_max=m.range_max,
            )
            put_raw(bus, "scan", it.LASER_SCAN, raw, 2 * k + 1)
        wait_for(lambda: (s := pose_of(service)) is not None and s.t >= run.t(n - 2) - 1e-6)
        # (the last scan may still be on its way through the bus when that pose is out)
        wait_for(lambda: service.robot(ROBOT).counters["laser_scans_used"] >= n)
        assert adapter.laser_scans == n
        err = laser_robot.errors(service.trajectory(ROBOT), run)
        assert err[-80:].max() < 0.15, (float(err[-80:].mean()), float(err[-80:].max()))
        c = service.robot(ROBOT).counters
        assert c["laser_scans_used"] == n and c["laser_scans_unused"] == 0, c
        assert service.rejected == {}
        # what reached the filter is the scan the robot sent (float32 ranges as they were)
        snap = pose_of(service)
        k = round((snap.scan.t - laser_robot.T0) / laser_robot.DT)
        assert k >= n - 2
        sent = decode_scan(encode(run.scan_message(ROBOT, k)))
        np.testing.assert_array_equal(snap.scan.ranges, sent.ranges)
