"""The live robot's lidar (off by default): its scans, the streams it leaves alone, the
publisher's order, the options, and scans on a real Zenoh router."""

from __future__ import annotations

import argparse
import json
import math
import socket
import threading
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from clients.robot import (
    RobotLidar,
    _lidar_from_args,
    _lidars,
    _Outlet,
    add_robot_arguments,
    add_robots_arguments,
    run_robots,
)
from clients.sim import SimConfig
from clients.sim.lidar import Lidar, LidarSpec, LiveLidar, lidar_rng, scan_period
from clients.sim.live import LiveRobot
from clients.sim.walls import box_world
from server.protocol.keys import Keys
from server.protocol.messages import LaserScan, decode, decode_scan, encode, encoding_of
from tests.support import wait_for

SPEC = LidarSpec(n_beams=120, range_max=30.0)
"""Past the paper room's diagonal (20 m): every beam hits."""


def live_lidar(config: SimConfig, seed: int, *, every: int = 1, phase: int = 0) -> LiveLidar:
    lidar = Lidar(SPEC, box_world(config.room))
    return LiveLidar(lidar, lidar_rng(seed), scan_every=every, phase=phase)


def test_without_a_lidar_nothing_changes_and_with_one_only_the_scan_is_added() -> None:
    config = SimConfig(n_landmarks=30, beacon_kind="radio")
    plain = LiveRobot(config, 3)
    scanning = LiveRobot(config, 3, lidar=live_lidar(config, 3))
    for _ in range(60):
        a, b = plain.step(), scanning.step()
        assert a.scan is None and b.scan is not None
        for name in ("odometry", "landmark_ids", "ranges", "bearings", "rssi", "true_pose"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.beacon_ids == b.beacon_ids


def test_scans_come_on_their_steps_from_the_true_pose() -> None:
    config = SimConfig()
    robot = LiveRobot(config, 0, lidar=live_lidar(config, 0, every=3, phase=1))
    walls = Lidar(SPEC, box_world(config.room))
    scanned = []
    for _ in range(12):
        step = robot.step()
        if step.scan is not None:
            scanned.append(step.k)
            # The paper room: 16 x 12 m, the robot at least 1 m from its walls.
            np.testing.assert_array_equal(step.scan.true_ranges, walls.true_ranges(step.true_pose))
            assert np.isfinite(step.scan.true_ranges).all()
            assert (step.scan.true_ranges >= 1.0 - 1e-9).all()
            hit = np.isfinite(step.scan.ranges)
            assert hit.mean() > 0.9
            assert np.abs(step.scan.ranges[hit] - step.scan.true_ranges[hit]).max() < 0.5
    assert scanned == [1, 4, 7, 10]
    assert scan_period(10.0, 0.1) == 1 and scan_period(2.0, 0.1) == 5
    with pytest.raises(ValueError, match="lidar rate"):
        scan_period(0.0, 0.1)
    with pytest.raises(ValueError, match="scan_every"):
        LiveLidar(walls, lidar_rng(0), scan_every=0)


class _Recorder:
    def __init__(self) -> None:
        self.sent: list[tuple[str, object]] = []

    def put(self, key: str, message: object) -> None:
        self.sent.append((key, message))


def test_the_robot_publishes_its_scans_before_the_beacons() -> None:
    config = SimConfig()
    recorder = _Recorder()
    outlet = _Outlet("r1", Keys("beaconloc"), recorder)  # type: ignore[arg-type]
    robot = LiveRobot(config, 0, lidar=live_lidar(config, 0, every=2))
    for _ in range(3):
        outlet.publish(robot.step(), 100.0)
    topics = [key.rsplit("/", 1)[1] for key, _ in recorder.sent]
    assert topics[:5] == ["odom", "landmarks", "scan", "beacons", "truth"]
    assert topics[5:9] == ["odom", "landmarks", "beacons", "truth"]  # step 1: no scan
    assert topics.count("scan") == 2
    scans = [(k, m) for k, m in recorder.sent if k.endswith("/scan")]
    assert scans[0][0] == "beaconloc/robot/r1/scan"
    assert [m.seq for _, m in scans if isinstance(m, LaserScan)] == [0, 1]
    message = scans[0][1]
    assert isinstance(message, LaserScan)
    frame = decode_scan(encode(message))
    assert frame.robot_id == "r1" and frame.t == 100.0 and len(frame) == 120


def test_a_robot_without_a_lidar_publishes_no_scan() -> None:
    recorder = _Recorder()
    outlet = _Outlet("r1", Keys("beaconloc"), recorder)  # type: ignore[arg-type]
    robot = LiveRobot(SimConfig(), 0)
    for _ in range(3):
        outlet.publish(robot.step(), 1.0)
    assert not any(key.endswith("/scan") for key, _ in recorder.sent)


def test_the_lidar_options() -> None:
    for add in (add_robot_arguments, add_robots_arguments):
        parser = argparse.ArgumentParser()
        add(parser)
        base = ["--id", "r1"] if add is add_robot_arguments else ["--count", "2"]
        assert _lidar_from_args(parser.parse_args(base)) is None  # off by default
        got = _lidar_from_args(
            parser.parse_args(
                [
                    *base,
                    "--lidar",
                    "--lidar-rate",
                    "5",
                    "--lidar-beams",
                    "180",
                    "--lidar-people",
                    "0",
                ]
            )
        )
        assert got == RobotLidar(rate_hz=5.0, beams=180, people=0)


def test_robot_lidars_share_a_world_and_differ_in_noise() -> None:
    config = SimConfig()
    a, b = _lidars(RobotLidar(people=3, boxes=1), config, 7, 2)
    assert a.lidar is b.lidar and a.phase == 0 and b.phase == 1
    assert a.lidar.clutter.start.shape == (3, 2) and a.lidar.clutter.boxes.shape == (1, 4)
    pose = (8.0, 6.0, 0.0)
    assert not np.array_equal(a.capture(pose, 0.0).ranges, b.capture(pose, 0.0).ranges)


@pytest.mark.parametrize(
    ("lidar", "match"),
    [
        (RobotLidar(rate_hz=0.0), "lidar rate"),
        (RobotLidar(rate_hz=math.nan), "lidar rate"),
        (RobotLidar(beams=0), "n_beams"),
        (RobotLidar(beams=5000), "n_beams"),
        (RobotLidar(people=-1), ">= 0"),
    ],
)
def test_invalid_lidar_options_open_nothing(lidar: RobotLidar, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        run_robots(["a"], connect=["tcp/127.0.0.1:1"], lidar=lidar)


# -- on a real router -----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def endpoint() -> Iterator[str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([ep]))
    config.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(config)
    try:
        yield ep
    finally:
        router.close()


def test_lidar_robots_publish_scans_on_the_bus(endpoint: str) -> None:
    prefix = "lidartest"
    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("scouting/multicast/enabled", "false")
    got: list[tuple[str, str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes()))

    def scans() -> int:
        with lock:
            return len(got)

    stop = threading.Event()
    with zenoh.open(config) as session:
        sub = session.declare_subscriber(f"{prefix}/robot/*/scan", on_sample)
        runner = threading.Thread(
            target=run_robots,
            args=(["r1", "r2"],),
            kwargs={
                "connect": [endpoint],
                "prefix": prefix,
                "rate": 5.0,
                "stop": stop,
                "lidar": RobotLidar(rate_hz=5.0, beams=90),
            },
        )
        runner.start()
        try:
            wait_for(lambda: scans() >= 6, what="six scans")
        finally:
            stop.set()
            runner.join(timeout=30)
            sub.undeclare()
    assert not runner.is_alive()
    with lock:
        samples = list(got)
    robots = set()
    for key, encoding, payload in samples:
        assert encoding == encoding_of(LaserScan)
        msg = decode(LaserScan, payload)
        assert key == f"{prefix}/robot/{msg.robot_id}/scan"
        assert len(decode_scan(payload)) == 90
        robots.add(msg.robot_id)
    assert robots == {"r1", "r2"}
