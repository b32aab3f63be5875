"""Faults at the service, on the in-memory bus with a clock the test moves: clock jumps,
a robot that falls silent, unknown robots beyond the cap, and every kind of bad message
counted by kind and logged once per kind."""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future
from pathlib import Path

import msgspec
import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.protocol.messages import (
    MAX_READINGS,
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    encode,
    f64,
    i64,
)
from server.protocol.scenario import Scenario
from server.service.service import UnknownRobot
from server.service.workers import Call

from .support import KEYS, ManualClock, Robot, error_of, make_stack, wait_for


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=300), 5)


def applied(service, robot_id: str) -> int:
    try:
        return service.robot(robot_id).counters["applied_frames"]
    except UnknownRobot:  # not seen yet
        return -1


def test_clock_jumps_forward_and_backward_are_rejected_not_integrated(
    tmp_path: Path, world: Scenario
) -> None:
    clock = ManualClock()
    with make_stack(tmp_path, world, clock) as (service, bus):
        robot = Robot(bus, "r1", world)
        robot.run(60)
        wait_for(lambda: applied(service, "r1") == 60)
        before = service.pose("r1")
        # The same robot, its clock suddenly a day ahead, then a day behind (one step each).
        robot.step(60, t=robot.t(60) + 86_400.0)
        robot.step(61, t=robot.t(61) - 86_400.0)
        robot.step(62, t=1e15)
        wait_for(lambda: service.robot("r1").counters["clock_jumps"] == 9)
        service.wait_idle()  # the messages after the counted one, too
        assert service.pose("r1") is before  # nothing was integrated
        kinds = service.metrics().messages_rejected_by_kind
        assert kinds[("clock_jump", "forward")] == 6 and kinds[("clock_jump", "backward")] == 3
        robot.k = 63
        robot.run(100)  # back on its own clock: it goes on as if nothing happened
        wait_for(lambda: applied(service, "r1") == 160)
        assert service.pose("r1").t == robot.t(162)
        assert error_of(service, "r1", world, 162) < 0.15
        c = service.robot("r1").counters
        assert c["clock_resets"] == 0 and c["late_observations"] == 0 and c["duplicates"] == 0


def test_a_rebooted_robot_clock_is_adopted_once_it_holds(tmp_path: Path, world: Scenario) -> None:
    clock = ManualClock()
    with make_stack(tmp_path, world, clock, clock_reset_after=20) as (service, bus):
        robot = Robot(bus, "r1", world, t0=5000.0)
        for _ in range(80):
            robot.step(robot.k)
            robot.k += 1
            clock.advance(0.1)
        wait_for(lambda: applied(service, "r1") == 80)
        # Reboot: the robot's clock restarts near zero (and its seq at zero).
        robot.t0, robot.seq = -robot.k * world.dt, 0
        for _ in range(40):
            robot.step(robot.k)
            robot.k += 1
            clock.advance(0.1)
        wait_for(lambda: service.pose("r1").t == robot.t(119))
        c = service.robot("r1").counters
        assert c["clock_resets"] == 1, c
        assert 20 <= c["clock_jumps"] <= 3 * 20, c  # the messages before the new clock held
        assert error_of(service, "r1", world, 119) < 0.2


def test_forged_timestamps_never_move_a_live_robot_clock(tmp_path: Path, world: Scenario) -> None:
    clock = ManualClock()
    rng = np.random.default_rng(3)
    with make_stack(tmp_path, world, clock, clock_reset_after=5) as (service, bus):
        robot = Robot(bus, "r1", world)
        for k in range(150):
            robot.step(k)
            robot.k = k + 1
            for _ in range(8):  # a burst of well-formed messages at one far-off time
                far = float(rng.choice([-1.0, 1.0]) * 10 ** rng.uniform(4, 12))
                msg = Odometry(robot_id="r1", seq=10_000 + k, t=far, dx=0.0, dy=0.0, dtheta=0.0)
                bus.publish(KEYS.robot("r1", "odom"), encode(msg))
            clock.advance(0.5)
        wait_for(lambda: applied(service, "r1") == 150)
        service.wait_idle()  # the messages after the counted one, too
        c = service.robot("r1").counters
        assert c["clock_resets"] == 0 and c["clock_jumps"] == 150 * 8, c
        assert c["applied_odometry"] == 150
        assert error_of(service, "r1", world, 149) < 0.15


def test_a_silent_robot_goes_offline_is_not_stepped_and_is_forgotten(
    tmp_path: Path, world: Scenario
) -> None:
    clock = ManualClock()
    cfg = {"offline_after_s": 5.0, "forget_after_s": 60.0, "trajectory_length": 50}
    with make_stack(tmp_path, world, clock, **cfg) as (service, bus):
        quiet, busy = Robot(bus, "quiet", world), Robot(bus, "busy", world)
        for _ in range(80):
            quiet.run(1)
            busy.run(1)
            clock.advance(0.1)
        wait_for(lambda: applied(service, "quiet") == 80 and applied(service, "busy") == 80)
        service.wait_idle()  # a frame is counted after it is applied: read once all is done
        steps = service.metrics().filter_updates
        session = service._session("quiet")
        assert len(session.trajectory) == 50  # bounded by trajectory_length
        for _ in range(20):  # 'quiet' falls silent; 'busy' goes on
            busy.run(1)
            clock.advance(0.5)
        wait_for(lambda: not service.robot("quiet").online, what="quiet offline")
        assert service.robot("busy").online
        # busy's last frames may still be in its worker's queue: wait for them
        wait_for(lambda: applied(service, "busy") == 100, what="busy's frames")
        service.wait_idle()
        assert service.robot("quiet").counters["applied_frames"] == 80  # never stepped again
        assert service.metrics().filter_updates == steps + 20
        assert session.pending_frames() == 0 and len(session.trajectory) == 50
        clock.advance(61.0)
        busy.run(1)
        wait_for(lambda: "quiet" not in service.robot_ids(), what="quiet forgotten")
        with pytest.raises(UnknownRobot):
            service.robot("quiet")
        assert service.metrics().robots_forgotten == 1
        assert sum(len(w.sessions) for w in service._workers) == 1
        assert service.robot_ids() == ["busy"]


def test_a_frame_released_by_the_hold_timer_counts_as_a_filter_update(
    tmp_path: Path, world: Scenario
) -> None:
    """A frame whose beacons never come is applied by the worker's tick after ``hold_s``;
    that update is counted in ``filter_updates`` like one applied on arrival."""
    clock = ManualClock()
    with make_stack(tmp_path, world, clock) as (service, bus):
        robot = Robot(bus, "r1", world)
        robot.run(5)
        wait_for(lambda: applied(service, "r1") == 5)
        k = robot.k
        robot.bus.publish(
            KEYS.robot("r1", "odom"),
            encode(Odometry(robot_id="r1", seq=k, t=robot.t(k), dx=0.0, dy=0.0, dtheta=0.0)),
        )
        o = world.observations
        sel = o.step == k
        landmarks = LandmarkObservations(
            robot_id="r1",
            seq=k,
            t=robot.t(k),
            ids=i64(o.landmark_id[sel]),
            ranges=f64(o.range[sel]),
            bearings=f64(o.bearing[sel]),
        )
        robot.bus.publish(KEYS.robot("r1", "landmarks"), encode(landmarks))  # no beacons
        service.wait_idle()
        assert applied(service, "r1") == 5  # the frame waits for its beacons
        clock.advance(1.0)  # past hold_s: the next tick applies it incomplete
        wait_for(lambda: applied(service, "r1") == 6, what="the held frame applied")
        service.wait_idle()
        assert service.robot("r1").counters["incomplete_frames"] == 1
        assert service.metrics().filter_updates == 6


def test_a_worker_behind_by_more_than_the_hold_time_still_applies_whole_frames(
    tmp_path: Path, world: Scenario
) -> None:
    """On a busy machine the worker falls behind: a frame whose beacons are still queued
    when the hold time is up waits for them (not applied incomplete, its beacons late)."""
    clock = ManualClock()
    with make_stack(tmp_path, world, clock) as (service, bus):
        robot = Robot(bus, "r1", world)
        robot.run(5)
        wait_for(lambda: applied(service, "r1") == 5)
        worker = service._worker_of("r1")
        go = threading.Event()
        worker.inbox.put(Call(lambda _w: go.wait(60), Future()))  # the worker is busy
        publish = robot.bus.publish
        queued: list[tuple[str, bytes]] = []
        robot.bus.publish = lambda key, payload, **kw: queued.append((key, payload))  # type: ignore[method-assign]
        robot.run(1)  # odometry, landmarks, beacons of one step
        robot.bus.publish = publish  # type: ignore[method-assign]
        for key, payload in queued[:2]:
            publish(key, payload)
        # busy past a tick between the frame's landmarks and its beacons
        worker.inbox.put(Call(lambda _w: time.sleep(0.2), Future()))
        publish(*queued[2])
        clock.advance(1.0)  # the frame's hold time is up by the service's clock
        go.set()
        wait_for(lambda: applied(service, "r1") == 6)
        service.wait_idle()
        c = service.robot("r1").counters
        assert c["incomplete_frames"] == 0 and c["late_observations"] == 0, c


def test_unknown_robots_beyond_the_cap_are_rejected(tmp_path: Path, world: Scenario) -> None:
    with make_stack(tmp_path, world, max_robots=4) as (service, bus):
        robots = [Robot(bus, f"x{i}", world) for i in range(30)]
        for r in robots:
            r.run(3)
        wait_for(lambda: service.metrics().messages_rejected.get("robot_limit", 0) == 26 * 9)
        assert len(service.robot_ids()) == 4
        assert sum(len(w.sessions) for w in service._workers) == 4


def _bad_messages() -> list[tuple[str, str, bytes, tuple[str, str]]]:
    """(robot id in the key, topic, payload, expected (reason, kind)) for every kind."""
    good = {"robot_id": "r1", "seq": 1, "t": 1000.0}
    odo = Odometry(**good, dx=0.1, dy=0.0, dtheta=0.0)
    lm3 = {"ids": i64([0, 1, 2]), "ranges": f64([1.0, 2.0, 3.0]), "bearings": f64([0.0] * 3)}
    raw = msgspec.msgpack.encode
    big = MAX_READINGS + 1
    return [
        ("r1", "odom", b"\xc1\xff\x00garbage", ("malformed", "undecodable")),
        ("r1", "odom", encode(odo)[:-3], ("malformed", "undecodable")),
        ("r1", "odom", raw({"v": 1, "robot_id": "r1"}), ("malformed", "invalid_field")),
        (
            "r1",
            "odom",
            raw({**good, "v": 1, "dx": "a", "dy": 0, "dtheta": 0}),
            ("malformed", "invalid_field"),
        ),
        (
            "r1",
            "odom",
            encode(Odometry(**good, v=2, dx=0, dy=0, dtheta=0)),
            ("malformed", "bad_version"),
        ),
        (
            "r1",
            "odom",
            encode(Odometry(**{**good, "robot_id": "r/1"}, dx=0, dy=0, dtheta=0)),
            ("malformed", "bad_robot_id"),
        ),
        (
            "r1",
            "odom",
            encode(Odometry(**{**good, "seq": -4}, dx=0, dy=0, dtheta=0)),
            ("malformed", "bad_seq"),
        ),
        (
            "r1",
            "odom",
            encode(Odometry(**good, dx=math.nan, dy=0, dtheta=0)),
            ("malformed", "non_finite"),
        ),
        (
            "r1",
            "odom",
            encode(Odometry(**{**good, "t": math.inf}, dx=0, dy=0, dtheta=0)),
            ("malformed", "non_finite"),
        ),
        (
            "r1",
            "landmarks",
            encode(LandmarkObservations(**good, **{**lm3, "ranges": b"\x00" * 7})),
            ("malformed", "bad_array"),
        ),
        (
            "r1",
            "landmarks",
            encode(LandmarkObservations(**good, **{**lm3, "ranges": f64([1.0])})),
            ("malformed", "length_mismatch"),
        ),
        (
            "r1",
            "landmarks",
            encode(
                LandmarkObservations(
                    **good, ids=i64(range(big)), ranges=f64([1.0] * big), bearings=f64([0.0] * big)
                )
            ),
            ("malformed", "too_many_readings"),
        ),
        (
            "r1",
            "landmarks",
            encode(LandmarkObservations(**good, **{**lm3, "ranges": f64([1, -1, 1])})),
            ("malformed", "bad_value"),
        ),
        (
            "r1",
            "beacons",
            encode(BeaconObservations(**good, ids=["b0"] * 3, rssi=f64([1.0]))),
            ("malformed", "length_mismatch"),
        ),
        (
            "r1",
            "beacons",
            encode(BeaconObservations(**good, ids=["b0"], rssi=f64([math.inf]))),
            ("malformed", "non_finite"),
        ),
        (
            "r1",
            "odom",
            encode(Odometry(**good, dx=100.0, dy=0, dtheta=0)),  # within the decoder's cap
            ("implausible", "odometry_step"),
        ),
        (
            "r1",
            "landmarks",
            encode(LandmarkObservations(**good, **{**lm3, "ranges": f64([1, 5e3, 1])})),
            ("implausible", "landmark_range"),
        ),
        ("r2", "odom", encode(odo), ("robot_id_mismatch", "odom")),
        ("r.1", "odom", encode(odo), ("bad_key", "robot_key")),
    ]


def test_every_kind_of_bad_message_is_counted_by_kind_and_logged_once(
    tmp_path: Path, world: Scenario, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.WARNING, logger="beaconloc.service")
    cases = _bad_messages()
    repeat = 25
    with make_stack(tmp_path, world) as (service, bus):
        good = Robot(bus, "r1", world)
        good.run(30)
        for i in range(repeat):
            for rid, topic, payload, _ in cases:
                bus.publish(f"beaconloc/robot/{rid}/{topic}", payload)
            good.run(1)
            if i == 0:
                wait_for(lambda: sum(service.rejected.values()) >= len(cases))
        wait_for(lambda: applied(service, "r1") == 30 + repeat)
        wait_for(lambda: sum(service.rejected.values()) == repeat * len(cases))
        by_kind = service.metrics().messages_rejected_by_kind
        expected: dict[tuple[str, str], int] = {}
        for *_, key in cases:
            expected[key] = expected.get(key, 0) + repeat
        assert by_kind == expected
        c = service.robot("r1").counters
        assert c["duplicates"] == 0 and c["out_of_order"] == 0 and c["clock_jumps"] == 0
        assert error_of(service, "r1", world, 30 + repeat - 1) < 0.15
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("rejected ")]
    logged = [line.split(":", 1)[0].removeprefix("rejected ") for line in lines]
    assert sorted(logged) == sorted({f"{r}/{k}" for r, k in expected}), logged
