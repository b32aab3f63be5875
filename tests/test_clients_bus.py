"""Clients on a real Zenoh router (started in-process): robots, kidnap, replay, record."""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from clients import record, replay
from clients.robot import (
    SPREAD_STEPS,
    RunStats,
    add_kidnap_arguments,
    add_robots_arguments,
    run_robots,
    send_kidnap,
    world_config,
)
from clients.sim import SimConfig, simulate
from clients.sim.live import LiveRobot
from clients.transport import Publisher, Ticker, has_subscribers, open_session
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    RobotCommand,
    Truth,
    decode,
    encoding_of,
    f64_array,
    i64_array,
)
from server.protocol.scenario import read_scenario, write_scenario
from tests.support import wait_for

TYPES: dict[str, Any] = {
    "odom": Odometry,
    "landmarks": LandmarkObservations,
    "beacons": BeaconObservations,
    "truth": Truth,
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def endpoint() -> Iterator[str]:
    """A Zenoh router listening on a free loopback port, for the whole module."""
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


def wait_until(condition: Callable[[], bool], what: str = "condition") -> None:
    wait_for(condition, what=what)


class Observer:
    """A subscriber session recording every robot message and liveliness change."""

    def __init__(self, endpoint: str, prefix: str) -> None:
        self.keys = Keys(prefix)
        self.lock = threading.Lock()
        self.samples: dict[tuple[str, str], list[tuple[str, bytes]]] = {}
        self.alive: dict[str, bool] = {}
        self.session = open_session([endpoint], wait=False)
        self.subscriber = self.session.declare_subscriber(f"{prefix}/robot/*/*", self._on_sample)
        self.liveliness = self.session.liveliness().declare_subscriber(
            f"{prefix}/robot/*/alive", self._on_token, history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_robot(str(sample.key_expr))
        assert parsed is not None
        with self.lock:
            self.samples.setdefault(parsed, []).append(
                (str(sample.encoding), bytes(sample.payload.to_bytes()))
            )

    def _on_token(self, sample: zenoh.Sample) -> None:
        parsed = self.keys.parse_robot(str(sample.key_expr))
        assert parsed is not None
        with self.lock:
            self.alive[parsed[0]] = sample.kind == zenoh.SampleKind.PUT

    def count(self, robot_id: str, topic: str) -> int:
        with self.lock:
            return len(self.samples.get((robot_id, topic), []))

    def is_alive(self, robot_id: str) -> bool | None:
        with self.lock:
            return self.alive.get(robot_id)

    def messages(self, robot_id: str, topic: str) -> list[Any]:
        """Decoded messages; checks the encoding of each."""
        with self.lock:
            raw = list(self.samples.get((robot_id, topic), []))
        out = []
        for encoding, payload in raw:
            assert encoding == encoding_of(TYPES[topic])
            out.append(decode(TYPES[topic], payload))
        return out

    def close(self) -> None:
        self.liveliness.undeclare()
        self.subscriber.undeclare()
        self.session.close()


@pytest.fixture
def observer_factory(endpoint: str) -> Iterator[Callable[[str], Observer]]:
    made: list[Observer] = []

    def make(prefix: str) -> Observer:
        obs = Observer(endpoint, prefix)
        made.append(obs)
        return obs

    try:
        yield make
    finally:
        for obs in made:
            obs.close()


def wait_routed(endpoint: str, key: str) -> None:
    """Wait until the router knows a subscriber of ``key``."""
    session = open_session([endpoint], wait=False)
    try:
        pub = session.declare_publisher(key)
        wait_until(lambda: has_subscribers(pub), f"a subscriber of {key}")
        pub.undeclare()
    finally:
        session.close()


def check_stream(obs: Observer, robot_id: str) -> list[list[Any]]:
    """Every topic of a robot: seq 0, 1, 2, ... and increasing t, the same t on every topic."""
    streams = [obs.messages(robot_id, topic) for topic in TYPES]
    for msgs in streams:
        assert msgs, f"no messages from {robot_id}"
        assert [m.robot_id for m in msgs] == [robot_id] * len(msgs)
        assert [m.seq for m in msgs] == list(range(len(msgs)))
        t = np.array([m.t for m in msgs])
        assert (np.diff(t) > 0).all()
    times = [[m.t for m in msgs] for msgs in streams]
    assert all(ts == times[0] for ts in times)
    return streams


# --------------------------------------------------------------------------- robots


def test_robots_publish_obey_kidnap_and_leave(
    endpoint: str, observer_factory: Callable[[str], Observer]
) -> None:
    prefix = "bltest/robots"
    obs = observer_factory(prefix)
    stop = threading.Event()
    result: list[RunStats] = []
    thread = threading.Thread(
        target=lambda: result.append(
            run_robots(["r1", "r2"], connect=[endpoint], prefix=prefix, rate=5.0, stop=stop)
        ),
        daemon=True,
    )
    started = time.monotonic()
    thread.start()
    try:
        wait_until(lambda: bool(obs.is_alive("r1") and obs.is_alive("r2")), what="tokens")
        wait_until(lambda: obs.count("r2", "truth") >= 3, what="r2 truth")
        assert send_kidnap([endpoint], "r2", (4.0, 7.0, 1.0), prefix=prefix)

        def kidnapped() -> bool:
            return any((m.x, m.y, m.theta) == (4.0, 7.0, 1.0) for m in obs.messages("r2", "truth"))

        wait_until(kidnapped, "the kidnapped pose in r2's truth")
        assert send_kidnap([endpoint], "r1", None, prefix=prefix)  # to a random pose
        assert not send_kidnap([endpoint], "nobody", prefix=prefix, wait_for_robot=0.2)
        # a malformed command (x without y, theta) is rejected, not fatal
        with Publisher(obs.session) as pub:
            pub.put(
                f"{prefix}/robot/r1/cmd",
                RobotCommand(robot_id="r1", seq=1, t=0.0, kind="kidnap", x=1.0),
            )
        wait_until(lambda: time.monotonic() - started >= 1.0 and obs.count("r1", "truth") >= 30)
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()
    wait_until(lambda: obs.is_alive("r1") is False and obs.is_alive("r2") is False, "tokens")
    (stats,) = result
    assert stats.commands == 2 and stats.rejected == 1
    assert stats.ticks >= 30 and stats.per_robot_steps == {"r1": stats.ticks, "r2": stats.ticks}
    for rid in ("r1", "r2"):
        wait_until(lambda: obs.count(rid, "truth") == stats.ticks, "last messages")  # noqa: B023
        odom, landmarks, beacons, truth = check_stream(obs, rid)
        assert len(odom) == stats.ticks
        for lm in landmarks:
            n = len(i64_array("ids", lm.ids))
            assert (
                len(f64_array("ranges", lm.ranges)) == len(f64_array("bearings", lm.bearings)) == n
            )
        if rid == "r1":  # the first beacon is at r1's start
            assert sum(len(b.ids) for b in beacons[:10]) > 0
        assert all(np.isnan(f64_array("rssi", b.rssi)).all() for b in beacons)  # IR
        assert np.diff([m.t for m in truth]) == pytest.approx(0.1, abs=1e-6)
    # r1 is LiveRobot(world, seed 0) from its first step; r2 (seed 1) starts 37 steps in.
    config = world_config()
    first = LiveRobot(config, 0).step()
    r1_odom, r1_truth = obs.messages("r1", "odom")[0], obs.messages("r1", "truth")[0]
    assert (r1_truth.x, r1_truth.y, r1_truth.theta) == tuple(first.true_pose.tolist())
    assert (r1_odom.dx, r1_odom.dy, r1_odom.dtheta) == (0.0, 0.0, 0.0)
    r2 = LiveRobot(config, 1)
    for _ in range(SPREAD_STEPS):
        r2.step()
    r2_first = r2.step()
    r2_odom, r2_truth = obs.messages("r2", "odom")[0], obs.messages("r2", "truth")[0]
    assert (r2_truth.x, r2_truth.y, r2_truth.theta) == tuple(r2_first.true_pose.tolist())
    assert (r2_odom.dx, r2_odom.dy, r2_odom.dtheta) == tuple(r2_first.odometry.tolist())
    # after the kidnap the robot drives on from the new pose
    truth2 = obs.messages("r2", "truth")
    at = next(i for i, m in enumerate(truth2) if (m.x, m.y) == (4.0, 7.0))
    assert 0.03 < np.hypot(truth2[at + 1].x - 4.0, truth2[at + 1].y - 7.0) <= 0.04 + 1e-9


def test_robots_stop_after_duration(
    endpoint: str, observer_factory: Callable[[str], Observer]
) -> None:
    prefix = "bltest/duration"
    obs = observer_factory(prefix)
    t = time.monotonic()
    stats = run_robots(["d1"], connect=[endpoint], prefix=prefix, rate=5.0, duration=0.3)
    elapsed = time.monotonic() - t
    assert elapsed < 30.0  # it stops by itself (a generous bound: a busy machine is slow)
    assert 5 <= stats.ticks <= 20  # 0.3 s at 50 steps/s
    wait_until(lambda: obs.count("d1", "truth") == stats.ticks, "all messages")
    check_stream(obs, "d1")
    wait_until(lambda: obs.is_alive("d1") is False, "the token to vanish")


def test_invalid_robot_arguments_open_nothing() -> None:
    with pytest.raises(ValueError, match="unique"):
        run_robots(["a", "a"], connect=["tcp/127.0.0.1:1"])
    with pytest.raises(ValueError, match="robot id"):
        run_robots(["a/b"], connect=["tcp/127.0.0.1:1"])
    with pytest.raises(ValueError, match="rate"):
        run_robots(["a"], connect=["tcp/127.0.0.1:1"], rate=0.0)


def test_cli_parsers() -> None:
    parser = argparse.ArgumentParser()
    add_robots_arguments(parser)
    args = parser.parse_args(["--count", "3", "--connect", "tcp/h:1", "--connect", "tcp/h:2"])
    assert (args.count, args.id_prefix, args.connect, args.rate) == (
        3,
        "r",
        ["tcp/h:1", "tcp/h:2"],
        1.0,
    )
    parser = argparse.ArgumentParser()
    add_kidnap_arguments(parser)
    args = parser.parse_args(["--id", "r1", "--x", "1", "--y", "2", "--theta", "0.5"])
    assert (args.robot_id, args.x, args.y, args.theta) == ("r1", 1.0, 2.0, 0.5)


def test_ticker_bursts_a_little_then_skips() -> None:
    now = [0.0]
    stop = threading.Event()
    ticker = Ticker(0.1, max_burst=3, clock=lambda: now[0])
    assert ticker.wait(stop)  # the first tick is due at once
    now[0] = 0.25  # ticks at 0.1 and 0.2 are late: run back to back
    assert ticker.wait(stop) and ticker.wait(stop)
    assert (ticker.overruns, ticker.skipped) == (2, 0)
    now[0] = 1.0  # far behind: the schedule restarts from now
    assert ticker.wait(stop)
    assert ticker.skipped == 7 and ticker.overruns == 3
    stop.set()
    assert not ticker.wait(stop)


# --------------------------------------------------------------------------- replay, record


def parse(add: Callable[[argparse.ArgumentParser], None], argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add(parser)
    return parser.parse_args(argv)


def test_replay_publishes_every_step_and_record_reproduces_it(
    endpoint: str, observer_factory: Callable[[str], Observer], tmp_path: Path
) -> None:
    prefix = "bltest/replay"
    sim = simulate(SimConfig(n_steps=50, beacon_kind="radio", n_landmarks=40), seed=3)
    assert sim.groundtruth is not None and len(sim.detections.step) > 0
    world = tmp_path / "scenario"
    write_scenario(world, sim)
    out = tmp_path / "recorded"
    record_args = parse(
        record.add_arguments,
        ["--robot-id", "rp", "-o", str(out), "--world", str(world), "--connect", endpoint,
         "--prefix", prefix, "--steps", "50", "--duration", "20"],
    )  # fmt: skip
    codes: list[int] = []
    recorder = threading.Thread(target=lambda: codes.append(record.run(record_args)), daemon=True)
    recorder.start()
    try:
        wait_routed(endpoint, f"{prefix}/robot/rp/odom")  # the recorder is listening
        obs = observer_factory(prefix)
        wait_routed(endpoint, f"{prefix}/robot/rp/pose")  # so is the observer
        replay_args = parse(
            replay.add_arguments,
            [str(world), "--robot-id", "rp", "--connect", endpoint, "--prefix", prefix,
             "--rate", "20"],
        )  # fmt: skip
        assert replay.run(replay_args) == 0
    finally:
        recorder.join(10.0)
    assert not recorder.is_alive() and codes == [0]

    # every step went out, in order, with the scenario's readings
    wait_until(lambda: obs.count("rp", "truth") == 50, "all 50 steps")
    odom, landmarks, beacons, truth = check_stream(obs, "rp")
    assert len(odom) == 50
    t = np.array([m.t for m in odom])
    np.testing.assert_allclose(t - t[0], np.arange(50) * 0.1, atol=1e-6)
    k = 17
    rows = sim.observations.step == k
    np.testing.assert_array_equal(
        i64_array("ids", landmarks[k].ids), sim.observations.landmark_id[rows]
    )
    np.testing.assert_array_equal(
        f64_array("ranges", landmarks[k].ranges), sim.observations.range[rows]
    )
    det = sim.detections
    expected = [(int(i), b) for i, b in zip(det.step.tolist(), det.beacon_id, strict=True)]
    assert [(i, b) for i, m in enumerate(beacons) for b in m.ids] == expected
    np.testing.assert_array_equal(
        np.array([(m.x, m.y, m.theta) for m in truth]), sim.groundtruth.poses
    )
    wait_until(lambda: obs.is_alive("rp") is False, "the replay's token to vanish")

    # the recording is the scenario again
    rec = read_scenario(out)
    assert rec.n_steps == 50 and rec.dt == 0.1
    assert (rec.room, rec.sensor, rec.odometry_noise) == (sim.room, sim.sensor, sim.odometry_noise)
    np.testing.assert_array_equal(rec.landmarks.xyz, sim.landmarks.xyz)
    assert rec.beacons.ids == sim.beacons.ids
    np.testing.assert_array_equal(rec.odometry[0], [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(rec.odometry[1:], sim.odometry[1:])
    for name in ("step", "landmark_id", "range", "bearing"):
        np.testing.assert_array_equal(
            getattr(rec.observations, name), getattr(sim.observations, name)
        )
    np.testing.assert_array_equal(rec.detections.step, sim.detections.step)
    assert rec.detections.beacon_id == sim.detections.beacon_id
    np.testing.assert_array_equal(rec.detections.rssi, sim.detections.rssi)
    assert rec.groundtruth is not None
    np.testing.assert_array_equal(rec.groundtruth.poses, sim.groundtruth.poses)
    assert rec.meta["generator"] == "beaconloc record" and rec.meta["robot_id"] == "rp"
    assert rec.meta["beacon_model"] == sim.meta["beacon_model"]


def test_replay_loop_continues_time_and_seq(
    endpoint: str, observer_factory: Callable[[str], Observer]
) -> None:
    prefix = "bltest/loop"
    sim = simulate(SimConfig(n_steps=5), seed=1)
    obs = observer_factory(prefix)
    wait_routed(endpoint, f"{prefix}/robot/lp/pose")
    stop = threading.Event()
    result: list[replay.ReplayStats] = []
    thread = threading.Thread(
        target=lambda: result.append(
            replay.replay_scenario(
                sim, "lp", connect=[endpoint], prefix=prefix, rate=50.0, loop=True, stop=stop
            )
        ),
        daemon=True,
    )
    thread.start()
    try:
        wait_until(lambda: obs.count("lp", "truth") >= 12, "three passes")
    finally:
        stop.set()
        thread.join(5.0)
    assert not thread.is_alive()
    (stats,) = result
    assert stats.passes >= 2
    wait_until(lambda: obs.count("lp", "truth") == stats.steps, "the last messages")
    odom, _, _, truth = check_stream(obs, "lp")
    assert sim.groundtruth is not None
    for i, m in enumerate(truth):
        assert (m.x, m.y, m.theta) == tuple(sim.groundtruth.poses[i % 5].tolist())
    assert [(m.dx, m.dy, m.dtheta) for m in odom[5:10]] == [tuple(r) for r in sim.odometry.tolist()]


def test_build_recording_drops_what_it_cannot_place(tmp_path: Path) -> None:
    world = simulate(SimConfig(n_steps=3, n_landmarks=5, n_beacons=2), seed=0)
    t0 = 1000.0
    odom = [
        Odometry(robot_id="r", seq=i, t=t0 + dt, dx=0.1, dy=0.0, dtheta=0.01)
        for i, dt in ((2, 0.4), (0, 0.0), (1, 0.2), (3, 1.0))  # any arrival order, a gap
    ]
    lms = [
        LandmarkObservations(
            robot_id="r", seq=0, t=t0 + 0.21, ids=b"\x01" + bytes(7) + b"\xff" * 8,
            ranges=np.array([1.0, 2.0]).tobytes(), bearings=np.array([0.1, 4.0]).tobytes(),
        ),
        LandmarkObservations(robot_id="r", seq=1, t=t0 + 0.7, ids=b"", ranges=b"", bearings=b""),
        LandmarkObservations(robot_id="r", seq=2, t=t0 + 5.0, ids=b"", ranges=b"", bearings=b""),
    ]  # fmt: skip
    beacons = [
        BeaconObservations(
            robot_id="r", seq=0, t=t0 + 0.4, ids=["b1", "zz"], rssi=np.full(2, np.nan).tobytes()
        )
    ]
    truths = [Truth(robot_id="r", seq=0, t=t0, x=1.0, y=1.0, theta=0.0)]
    rec = record.build_recording(world, odom, lms, beacons, truths)
    sc = rec.scenario
    assert sc.n_steps == 4 and sc.dt == 0.2  # the median spacing
    np.testing.assert_array_equal(sc.odometry, [[0, 0, 0]] + [[0.1, 0, 0.01]] * 3)
    # id -1 is not on the map
    assert sc.observations.step.tolist() == [1] and sc.observations.landmark_id.tolist() == [1]
    assert rec.unknown_landmarks == 1
    assert rec.unmatched["landmarks"] == 1 and rec.outside["landmarks"] == 1
    assert sc.detections.beacon_id == ("b1",) and sc.detections.step.tolist() == [2]
    assert rec.unknown_beacons == 1
    assert sc.groundtruth is None  # truth for one step of four
    write_scenario(tmp_path / "r", sc)
    assert read_scenario(tmp_path / "r").n_steps == 4
    with pytest.raises(record.RecordError):
        record.build_recording(world, [])
