"""Laser scans into the service: decoded and validated by the bus's own decoder, held by the
robot's session and carried by its snapshots (what the viewer draws), and refused like any
bad message. On a map with an occupancy grid they are readings of the robot's filter: a
simulated laser robot (odometry and scans only) localizes on the bus; on a map without a
grid they are held and counted apart (unused), and a grid written or deleted under a
running robot is taken up at once."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.core.laser_model import LikelihoodFieldConfig
from server.protocol.keys import Keys
from server.protocol.messages import LaserScan, encode, f32
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig
from server.settings import Settings, service_config
from server.store.sqlite import SqliteStore
from tests import laser_robot
from tests.laser_robot import LaserRun, laser_run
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
        assert m.messages_received["scan"] == 0  # not pretended to be used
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


# -- a laser robot on a map with a grid ---------------------------------------------------

KEYS = Keys()
LASER_CONFIG = {"n_particles": 2000, "seed": 3, "default_map": "room"}


@pytest.fixture(scope="module")
def run() -> LaserRun:
    return laser_run(300)


@contextlib.contextmanager
def laser_stack(
    tmp_path: Path, *, grid: bool = True, **config: object
) -> Iterator[tuple[LocalizationService, InMemoryBus]]:
    """The service on map ``room`` (with its grid unless ``grid`` is False), behind the
    in-memory bus: (service, the robots' bus)."""
    store = SqliteStore(tmp_path / "laser.sqlite")
    laser_robot.store_room_map(store, grid=grid)
    service = LocalizationService(store, ServiceConfig(**{**LASER_CONFIG, **config}))  # type: ignore[arg-type]
    service.start()
    server_bus = InMemoryBus()
    robot_bus = server_bus.peer()
    bridge = BusBridge(server_bus, service, keys=KEYS, instance="test")
    try:
        yield service, robot_bus
    finally:
        bridge.close()
        service.stop()
        robot_bus.close()
        server_bus.close()
        store.close()


def drive(bus: InMemoryBus, robot_id: str, run: LaserRun, steps: range) -> None:
    """Publish odometry, then the scan, of each step, as a laser robot does."""
    for k in steps:
        bus.publish(KEYS.robot(robot_id, "odom"), encode(run.odom_message(robot_id, k)))
        bus.publish(KEYS.robot(robot_id, "scan"), encode(run.scan_message(robot_id, k)))


def test_a_laser_robot_localizes_on_its_maps_grid_from_a_uniform_start(
    tmp_path: Path, run: LaserRun
) -> None:
    with laser_stack(tmp_path) as (service, bus):
        drive(bus, "r1", run, range(300))
        # the last frame waits for odometry past it (or hold_s): wait for the one before
        wait_for(lambda: t_of(service, "r1") is not None and t_of(service, "r1") >= run.t(298))
        err = laser_robot.errors(service.trajectory("r1"), run)
        assert err[-100:].max() < 0.15, (float(err[-100:].mean()), float(err[-100:].max()))
        assert err[-100:].mean() < 0.06
        c = service.robot("r1").counters
        assert c["laser_scans_used"] >= 299 and c["laser_scans_unused"] == 0
        assert c["applied_frames"] >= 299
        # the last scan may still be in the inbox (ci at 79fcc5e: 299 counted): waited for
        wait_for(lambda: service.metrics().messages_received["scan"] == 300)
        assert service.metrics().laser_scans_unused == 0
        snap = service.pose("r1")
        assert snap is not None and snap.scan is not None  # the viewer still draws it


def test_a_robot_on_a_map_without_a_grid_keeps_its_scans_unused_and_says_why_once(
    tmp_path: Path, run: LaserRun, caplog: pytest.LogCaptureFixture
) -> None:
    with (
        caplog.at_level(logging.INFO, "beaconloc.service"),
        laser_stack(tmp_path, grid=False) as (
            service,
            bus,
        ),
    ):
        drive(bus, "r1", run, range(20))
        service.wait_idle()
        c = service.robot("r1").counters
        assert c["laser_scans_unused"] == 20 and c["laser_scans_used"] == 0
        assert service.metrics().laser_scans_unused == 20
        assert service.metrics().messages_received["scan"] == 0
        told = [r for r in caplog.records if "no occupancy grid" in r.getMessage()]
        assert len(told) == 1 and "map room has no occupancy grid" in told[0].getMessage()
        assert "PUT /api/v1/maps/room/grid" in told[0].getMessage()


def test_a_grid_written_or_deleted_under_a_running_robot_is_taken_up(
    tmp_path: Path, run: LaserRun
) -> None:
    with laser_stack(tmp_path, grid=False) as (service, bus):
        drive(bus, "r1", run, range(10))
        service.wait_idle()
        assert service.robot("r1").counters["laser_scans_unused"] == 10
        service.catalogue.put_grid("room", laser_robot.grid_record(laser_robot.world()))
        drive(bus, "r1", run, range(10, 200))
        wait_for(lambda: (t_of(service, "r1") or 0.0) >= run.t(198))
        c = service.robot("r1").counters
        assert c["laser_scans_unused"] == 10 and c["laser_scans_used"] >= 189
        err = laser_robot.errors(service.trajectory("r1"), run)
        assert err[-30:].max() < 0.25, float(err[-30:].max())
        service.catalogue.delete_grid("room")
        drive(bus, "r1", run, range(200, 210))
        service.wait_idle()
        assert service.robot("r1").counters["laser_scans_unused"] == 20


def test_a_bad_scan_is_refused_naming_the_field_and_disturbs_no_other_robot(
    tmp_path: Path, run: LaserRun, caplog: pytest.LogCaptureFixture
) -> None:
    with (
        caplog.at_level(logging.WARNING, "beaconloc.service"),
        laser_stack(tmp_path) as (
            service,
            bus,
        ),
    ):
        drive(bus, "r1", run, range(150))
        wait_for(lambda: (t_of(service, "r1") or 0.0) >= run.t(148))
        bad = run.scan_message("r2", 0)
        ranges = np.frombuffer(bad.ranges, "<f4").copy()
        ranges[7] = np.nan
        bus.publish(
            KEYS.robot("r2", "scan"),
            encode(msgspec_replace(bad, ranges=f32(ranges))),
        )
        drive(bus, "r1", run, range(150, 250))
        wait_for(lambda: (t_of(service, "r1") or 0.0) >= run.t(248))
        m = service.metrics()
        assert m.messages_rejected_by_kind[("malformed", "non_finite")] == 1
        said = [r.getMessage() for r in caplog.records if "rejected malformed" in r.getMessage()]
        assert len(said) == 1 and "field 'ranges': beam 7 is NaN" in said[0], said
        err = laser_robot.errors(service.trajectory("r1"), run)
        assert err[-50:].max() < 0.25, float(err[-50:].max())
        assert service.robot("r1").counters["laser_scans_used"] >= 249


def test_laser_robots_stepped_together_in_batches_localize(tmp_path: Path, run: LaserRun) -> None:
    """Scans take the worker's batch path: the frames of two robots ready within the
    window are stepped in one step_batch call, and both robots localize. (Not compared
    bit for bit with a run alone: seen here, a laser robot's first pose differs by about
    1e-10 m between the first service run in a process and later identical ones, batched
    or not, which landmark robots do not; the cause in the laser path is not found yet.)"""
    with laser_stack(tmp_path, batch_window_ms=5.0) as (service, bus):
        for k in range(200):  # two robots' steps interleaved: their frames batch together
            drive(bus, "r1", run, range(k, k + 1))
            drive(bus, "r2", run, range(k, k + 1))
        wait_for(lambda: min(t_of(service, r) or 0.0 for r in ("r1", "r2")) >= run.t(198))
        batch = service._workers[0].batch
        assert batch.stepped >= 2 * 199 and batch.batches < batch.stepped  # some held two
        for rid in ("r1", "r2"):
            err = laser_robot.errors(service.trajectory(rid), run)
            assert err[-50:].max() < 0.15, (rid, float(err[-50:].max()))
            assert service.robot(rid).counters["laser_scans_used"] >= 199


def test_the_laser_settings_reach_the_running_filters(
    tmp_path: Path, run: LaserRun, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The server's ServiceConfig is built from its settings (``service_config``): the
    laser model of BEACONLOC_LASER_* is the one every robot's filter weighs scans with."""
    for k in list(os.environ):
        if k.startswith("BEACONLOC_"):
            monkeypatch.delenv(k)
    monkeypatch.setenv("BEACONLOC_LASER_MAX_BEAMS", "30")
    monkeypatch.setenv("BEACONLOC_LASER_SIGMA_HIT", "0.15")
    monkeypatch.setenv("BEACONLOC_LASER_BEAM_SKIP", "true")
    settings = Settings.load(particles=2000, seed=3, default_map="room")
    config = service_config(settings)
    expected = LikelihoodFieldConfig(max_beams=30, sigma_hit=0.15, beam_skip=True)
    assert config.laser == expected
    fields = {f.name: getattr(config, f.name) for f in dataclasses.fields(config)}
    with laser_stack(tmp_path, **fields) as (service, bus):
        drive(bus, "r1", run, range(60))
        wait_for(lambda: t_of(service, "r1") is not None and t_of(service, "r1") >= run.t(58))
        localizer = service._worker_of("r1").sessions["r1"].localizer  # type: ignore[attr-defined]
        assert localizer.config.laser == expected
        assert service.robot("r1").counters["laser_scans_used"] >= 59


def msgspec_replace(msg: LaserScan, **changes: object) -> LaserScan:
    import msgspec

    return msgspec.structs.replace(msg, **changes)
