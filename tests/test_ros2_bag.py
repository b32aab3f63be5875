"""rosbag2 export and import (server/protocol/ros2/bag.py, ``beaconloc export rosbag`` and
``beaconloc import rosbag``): a scenario written as a bag and imported back gives the same
``evaluate`` figures; a bag recorded at its own rates (odometry faster than the readings,
detections a little late, truth as Odometry, no static message) imports with ``--like``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import Reader, Writer

from beaconloc.cli import main
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.protocol.ros2 import cdr, convert
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.bag import BagError, read_bag, write_bag
from server.protocol.ros2.typehash import type_hash
from server.protocol.scenario import Scenario, read_scenario, write_scenario

TIMING = ("wall_s", "step_ms_mean", "step_ms_median")


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=150), 11)


def figures(capsys: pytest.CaptureFixture[str], scenario_dir: Path) -> dict:
    capsys.readouterr()
    assert main(["evaluate", str(scenario_dir), "--json", "--particles", "300", "--seed", "4"]) == 0
    out: dict = json.loads(capsys.readouterr().out)
    for key in TIMING:
        out.pop(key)
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_scenario_round_trips_through_a_bag_with_the_same_figures(
    tmp_path: Path, world: Scenario, storage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    write_scenario(tmp_path / "s", world)
    bag = tmp_path / "bag"
    assert main(["export", "rosbag", str(tmp_path / "s"), str(bag), "--storage", storage]) == 0
    assert main(["export", "rosbag", str(tmp_path / "s"), str(bag)]) == 2  # exists
    with Reader(bag) as reader:
        topics = {c.topic: (c.msgtype, c.digest) for c in reader.connections}
        assert reader.message_count == 1 + 4 * world.n_steps
    assert topics["/odom"] == (it.ODOMETRY, type_hash(it.ODOMETRY))
    assert topics["/landmarks"] == (it.LANDMARK_READINGS, type_hash(it.LANDMARK_READINGS))
    assert topics["/beacons"][0] == it.BEACON_DETECTIONS
    assert topics["/truth"][0] == "geometry_msgs/msg/PoseStamped"
    assert main(["import", "rosbag", str(bag), str(tmp_path / "back")]) == 0
    back = read_scenario(tmp_path / "back")
    np.testing.assert_allclose(back.odometry, world.odometry, atol=1e-12)
    np.testing.assert_array_equal(back.observations.range, world.observations.range)
    np.testing.assert_array_equal(back.observations.landmark_id, world.observations.landmark_id)
    assert back.detections.beacon_id == world.detections.beacon_id
    assert back.landmarks.ids.tolist() == world.landmarks.ids.tolist()
    assert (back.dt, back.room, back.sensor, back.meta) == (
        world.dt,
        world.room,
        world.sensor,
        world.meta,
    )
    original = figures(capsys, tmp_path / "s")
    imported = figures(capsys, tmp_path / "back")
    assert imported.keys() == original.keys()
    for key, value in original.items():
        if isinstance(value, float):
            assert imported[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        else:
            assert imported[key] == value, key


def test_a_recorded_bag_imports_with_interpolated_odometry(tmp_path: Path, world: Scenario) -> None:
    """Odometry at twice the readings' rate and offset from them, beacons 10 ms late, the
    truth as nav_msgs/Odometry on its own topic, no /beaconloc/scenario message."""
    store = it.typestore()
    dt = world.dt
    t0 = 50.0
    assert world.groundtruth is not None
    poses = [(0.0, 0.0, 0.0)]
    for k in range(1, world.n_steps):
        poses.append(convert.compose(poses[-1], tuple(world.odometry[k])))
    bag = tmp_path / "rec"
    with Writer(bag, version=9) as w:
        odom = w.add_connection("/robot1/odom", it.ODOMETRY, typestore=store)
        lm = w.add_connection("/robot1/landmarks", it.LANDMARK_READINGS, typestore=store)
        bc = w.add_connection("/robot1/beacons", it.BEACON_DETECTIONS, typestore=store)
        gt = w.add_connection("/ground_truth", it.ODOMETRY, typestore=store)

        def put(conn: object, type_name: str, t: float, msg: object) -> None:
            w.write(conn, round(t * 1e9), cdr.encode(msg, type_name))

        for k in range(world.n_steps):
            t = t0 + k * dt
            # odometry at the step and halfway to the next (on the straight line between)
            put(odom, it.ODOMETRY, t, convert.odometry_msg(t, "odom", "base_link", poses[k]))
            if k + 1 < world.n_steps:
                mid = convert.interpolate(poses[k], poses[k + 1], 0.5)
                put(
                    odom,
                    it.ODOMETRY,
                    t + dt / 2,
                    convert.odometry_msg(t + dt / 2, "odom", "b", mid),
                )
            sel = world.observations.step == k
            o = world.observations
            put(
                lm,
                it.LANDMARK_READINGS,
                t,
                convert.landmark_readings_msg(
                    t, "base_link", o.landmark_id[sel], o.range[sel], o.bearing[sel]
                ),
            )
            d = world.detections
            ids = [b for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
            late = t + 0.01
            put(
                bc,
                it.BEACON_DETECTIONS,
                late,
                convert.beacon_detections_msg(late, "base_link", ids, [math.nan] * len(ids)),
            )
            put(
                gt,
                it.ODOMETRY,
                t,
                convert.odometry_msg(t, "map", "base_link", world.groundtruth.poses[k]),
            )
    with pytest.raises(BagError, match="no /beaconloc/scenario"):
        read_bag(bag, odom_topic="/robot1/odom", landmarks_topic="/robot1/landmarks")
    with pytest.raises(BagError, match="no messages on /odom"):
        read_bag(bag, like=world)
    scenario, report = read_bag(
        bag,
        odom_topic="/robot1/odom",
        landmarks_topic="/robot1/landmarks",
        beacons_topic="/robot1/beacons",
        truth_topic="/ground_truth",
        like=world,
    )
    assert report.steps == world.n_steps and report.beacon_messages_dropped == 0
    assert report.odometry_messages == 2 * world.n_steps - 1
    assert scenario.dt == pytest.approx(dt)
    np.testing.assert_allclose(scenario.odometry, world.odometry, atol=1e-9)
    assert scenario.detections.beacon_id == world.detections.beacon_id
    np.testing.assert_array_equal(scenario.detections.step, world.detections.step)
    assert scenario.groundtruth is not None
    np.testing.assert_allclose(scenario.groundtruth.poses[:, :2], world.groundtruth.poses[:, :2])
    assert scenario.groundtruth.t[0] == pytest.approx(t0)
    # through the CLI, with the topics named
    out = tmp_path / "imported"
    args = [
        "import",
        "rosbag",
        str(bag),
        str(out),
        "--odom-topic",
        "/robot1/odom",
        "--landmarks-topic",
        "/robot1/landmarks",
        "--beacons-topic",
        "/robot1/beacons",
        "--truth-topic",
        "/ground_truth",
    ]
    assert main(args) == 2  # no static parts
    write_scenario(tmp_path / "like", world)
    assert main([*args, "--like", str(tmp_path / "like")]) == 0
    assert read_scenario(out).n_steps == world.n_steps


def test_a_topic_of_the_wrong_type_is_refused(tmp_path: Path, world: Scenario) -> None:
    write_bag(world, tmp_path / "bag", storage="sqlite3")
    with pytest.raises(BagError, match="expected"):
        read_bag(tmp_path / "bag", odom_topic="/truth", truth_topic=None)
    with pytest.raises(BagError, match="two roles"):
        read_bag(tmp_path / "bag", odom_topic="/truth")
    with pytest.raises(ValueError, match="storage"):
        write_bag(world, tmp_path / "other", storage="zip")
