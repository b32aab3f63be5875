"""Laser scans into the service: decoded and validated by the bus's own decoder, held by the
robot's session and carried by its snapshots (what the viewer draws), counted apart from
the messages the filter uses, and refused like any bad message. The filter does not use
them yet: the pose is the same with and without them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.protocol.messages import LaserScan, encode, f32
from server.protocol.scenario import Scenario
from tests.support import wait_for
from tests.test_service import Robot, make_stack, t_of


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=200), 11)


def scan(robot_id: str, seq: int, t: float, ranges: list[float] | None = None) -> bytes:
    values = ranges if ranges is not None else [1.0, 2.0, math.inf, 3.0]
    return encode(
        LaserScan(
            robot_id=robot_id,
            seq=seq,
            t=t,
            ranges=f32(np.array(values)),
            angle_min=-math.pi / 2,
            angle_increment=math.pi / (len(values) - 1),
            range_min=0.1,
            range_max=8.0,
            sensor_x=0.2,
            sensor_y=0.0,
            sensor_theta=0.0,
        )
    )


def test_a_scan_is_held_in_the_snapshots_and_counted_apart(tmp_path: Path, world: Scenario) -> None:
    with make_stack(tmp_path, world) as (service, _, robot_bus):
        robot = Robot(robot_bus, "r1", world)
        robot.run(20)
        wait_for(lambda: t_of(service, "r1") == robot.t(19))
        assert service.pose("r1").scan is None  # type: ignore[union-attr]
        service.ingest("r1", "scan", scan("r1", 0, robot.t(19)))
        robot.run(5)
        wait_for(lambda: t_of(service, "r1") == robot.t(24))
        snap = service.pose("r1")
        assert snap is not None and snap.scan is not None
        np.testing.assert_array_equal(snap.scan.ranges, np.float32([1.0, 2.0, math.inf, 3.0]))
        assert snap.scan.sensor_pose == (0.2, 0.0, 0.0)
        m = service.metrics()
        assert m.laser_scans_unused == 1
        assert "scan" not in m.messages_received  # not pretended to be used
        assert m.session_counters["laser_scans_unused"] == 1


def test_bad_scans_are_refused_like_any_bad_message(tmp_path: Path, world: Scenario) -> None:
    with make_stack(tmp_path, world) as (service, _, robot_bus):
        robot = Robot(robot_bus, "r1", world)
        robot.run(10)
        wait_for(lambda: t_of(service, "r1") == robot.t(9))
        service.ingest("r1", "scan", scan("r1", 0, robot.t(9), [1.0, math.nan, 2.0]))
        service.ingest("r1", "scan", scan("r2", 1, robot.t(9)))
        service.ingest("r1", "scan", b"\x00garbage")
        service.wait_idle()
        m = service.metrics()
        assert m.messages_rejected_by_kind[("malformed", "non_finite")] == 1
        assert m.messages_rejected_by_kind[("robot_id_mismatch", "scan")] == 1
        assert m.messages_rejected["malformed"] == 2
        assert m.laser_scans_unused == 0
        assert service.pose("r1").scan is None  # type: ignore[union-attr]


def test_an_older_or_repeated_scan_does_not_replace_the_newest(
    tmp_path: Path, world: Scenario
) -> None:
    with make_stack(tmp_path, world) as (service, _, robot_bus):
        robot = Robot(robot_bus, "r1", world)
        robot.run(10)
        wait_for(lambda: t_of(service, "r1") == robot.t(9))
        service.ingest("r1", "scan", scan("r1", 5, robot.t(9), [4.0, 4.0]))
        service.ingest("r1", "scan", scan("r1", 5, robot.t(9), [5.0, 5.0]))  # duplicate seq
        service.ingest("r1", "scan", scan("r1", 6, robot.t(8), [6.0, 6.0]))  # older
        robot.run(2)
        wait_for(lambda: t_of(service, "r1") == robot.t(11))
        snap = service.pose("r1")
        assert snap is not None and snap.scan is not None
        assert snap.scan.ranges.tolist() == [4.0, 4.0]
        assert (
            service.metrics().laser_scans_unused == 3
        )  # every valid scan; the repeat also as a duplicate
