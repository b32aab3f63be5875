"""The service against the in-memory bus: a simulated robot's messages in, poses out."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    PoseReport,
    VisualFeatures,
    decode,
    encode,
    encoding_of,
    f64,
    f64_array,
    i64,
    visual_fields,
)
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig, UnknownRobot
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.support import make_store, wait_for

KEYS = Keys()


def t_of(service: LocalizationService, robot_id: str) -> float | None:
    """Robot time of the latest estimate, None before the first one."""
    try:
        snap = service.pose(robot_id)
    except UnknownRobot:
        return None
    return None if snap is None else snap.t


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=400), 11)


class Robot:
    """Publishes a scenario's steps on a bus like a robot client (one step per call)."""

    def __init__(self, bus: InMemoryBus, robot_id: str, world: Scenario, t0: float = 1000.0):
        self.bus, self.id, self.world, self.t0 = bus, robot_id, world, t0
        self.k = 0

    def t(self, k: int) -> float:
        return self.t0 + k * self.world.dt

    def odom(self, k: int, seq: int | None = None) -> None:
        dx, dy, dth = self.world.odometry[k]
        msg = Odometry(
            robot_id=self.id, seq=k if seq is None else seq, t=self.t(k), dx=dx, dy=dy, dtheta=dth
        )
        self.bus.publish(KEYS.robot(self.id, "odom"), encode(msg), encoding=encoding_of(Odometry))

    def landmarks(self, k: int, seq: int | None = None) -> None:
        o = self.world.observations
        sel = o.step == k
        msg = LandmarkObservations(
            robot_id=self.id,
            seq=k if seq is None else seq,
            t=self.t(k),
            ids=i64(o.landmark_id[sel]),
            ranges=f64(o.range[sel]),
            bearings=f64(o.bearing[sel]),
        )
        self.bus.publish(KEYS.robot(self.id, "landmarks"), encode(msg))

    def beacons(self, k: int, ids: list[str] | None = None) -> None:
        d = self.world.detections
        if ids is None:
            ids = [b for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
        msg = BeaconObservations(
            robot_id=self.id, seq=k, t=self.t(k), ids=ids, rssi=f64([np.nan] * len(ids))
        )
        self.bus.publish(KEYS.robot(self.id, "beacons"), encode(msg))

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.odom(self.k)
            self.landmarks(self.k)
            self.beacons(self.k)
            self.k += 1


@contextlib.contextmanager
def make_stack(
    tmp_path: Path, world: Scenario, **config: object
) -> Iterator[tuple[LocalizationService, InMemoryBus, InMemoryBus]]:
    store = make_store(tmp_path / "db.sqlite", world)
    cfg = ServiceConfig(**{"n_particles": 500, "seed": 1, "default_map": "paper", **config})  # type: ignore[arg-type]
    service = LocalizationService(store, cfg)
    service.start()
    server_bus = InMemoryBus()
    robot_bus = server_bus.peer()
    bridge = BusBridge(server_bus, service, keys=KEYS, instance="test")
    try:
        yield service, server_bus, robot_bus
    finally:
        bridge.close()
        service.stop()
        robot_bus.close()
        server_bus.close()
        store.close()


@pytest.fixture
def stack(
    tmp_path: Path, world: Scenario
) -> Iterator[tuple[LocalizationService, InMemoryBus, InMemoryBus]]:
    with make_stack(tmp_path, world) as parts:
        yield parts


def error_of(service: LocalizationService, robot_id: str, world: Scenario, k: int) -> float:
    snap = service.pose(robot_id)
    assert snap is not None
    assert world.groundtruth is not None
    return float(np.hypot(*(snap.mean[:2] - world.groundtruth.poses[k, :2])))


def test_robot_messages_become_poses_on_the_bus_and_queryable(stack, world) -> None:
    service, _, robot_bus = stack
    poses: list[PoseReport] = []
    robot_bus.subscribe(
        KEYS.all_robots("pose"), lambda s: poses.append(decode(PoseReport, s.payload))
    )
    robot = Robot(robot_bus, "r1", world)
    robot.run(300)
    wait_for(lambda: t_of(service, "r1") == robot.t(299))
    errors = [error_of(service, "r1", world, 299)]
    assert errors[0] < 0.15
    status = service.robot("r1")
    assert status.online and status.map_id == "paper"
    assert status.counters["applied_frames"] == 300
    assert status.counters["beacon_detections_used"] > 0
    wait_for(lambda: len(poses) == 300)
    assert poses[-1].robot_id == "r1" and poses[-1].t == robot.t(299)
    replies = robot_bus.get(KEYS.all_robots("pose"))
    assert [r.key for r in replies] == [KEYS.robot("r1", "pose")]
    report = decode(PoseReport, replies[0].payload)
    assert np.allclose(f64_array("mean", report.mean), service.pose("r1").mean)


def test_duplicates_late_and_out_of_order_are_counted_not_applied(stack, world) -> None:
    service, _, robot_bus = stack
    robot = Robot(robot_bus, "r2", world)
    robot.run(20)
    wait_for(lambda: t_of(service, "r2") == robot.t(19))
    robot.landmarks(19)  # the same message again: a duplicate
    robot.landmarks(5, seq=500)  # new seq but its time has passed: late
    robot.odom(20, seq=25)
    robot.odom(21, seq=24)  # an unseen but lower seq: out of order, still integrated
    wait_for(lambda: service.robot("r2").counters["received"] >= 64)
    service.wait_idle()  # received is counted first: let the last one finish
    c = service.robot("r2").counters
    assert c["duplicates"] == 1, c
    assert c["late_observations"] == 1, c
    assert c["out_of_order"] == 1, c
    assert c["applied_frames"] == 20 and c["applied_odometry"] == 22


def test_frames_wait_for_odometry_then_apply_in_time_order(tmp_path, world) -> None:
    with make_stack(tmp_path, world, hold_s=60.0) as (service, _, robot_bus):
        robot = Robot(robot_bus, "r3", world)
        robot.run(5)
        wait_for(lambda: t_of(service, "r3") == robot.t(4))
        # Step 5 arrives observation-first: the frame waits for its odometry.
        robot.landmarks(5)
        robot.beacons(5)
        service.wait_idle()  # both handled
        assert t_of(service, "r3") == robot.t(4)
        assert service.robot("r3").counters["applied_frames"] == 5
        robot.odom(5)
        wait_for(lambda: t_of(service, "r3") == robot.t(5))


def test_a_waiting_frame_is_applied_before_the_next_odometry(tmp_path, world) -> None:
    """A frame still waiting for its beacons when the next step's odometry arrives is
    applied first: its readings are taken at its own pose, never at the moved one."""
    with make_stack(tmp_path, world, hold_s=60.0) as (service, _, robot_bus):
        robot = Robot(robot_bus, "r4", world)
        robot.run(5)
        wait_for(lambda: t_of(service, "r4") == robot.t(4))
        session = service._session("r4")
        calls: list[str] = []
        predict, step = session.localizer.predict, session.localizer.step
        session.localizer.predict = lambda u: (calls.append("predict"), predict(u))[1]  # type: ignore[method-assign]
        session.localizer.step = lambda *a: (calls.append("step"), step(*a))[1]  # type: ignore[method-assign]
        robot.odom(5)
        robot.landmarks(5)  # its beacons never come
        service.wait_idle()
        assert t_of(service, "r4") == robot.t(4)  # waiting (hold 60 s)
        robot.odom(6)
        wait_for(lambda: t_of(service, "r4") == robot.t(5))
        assert calls == ["predict", "step", "predict"]
        assert service.robot("r4").counters["incomplete_frames"] == 1


def test_an_incomplete_frame_is_applied_after_the_hold_time(stack, world) -> None:
    service, _, robot_bus = stack
    robot = Robot(robot_bus, "r4", world)
    robot.run(3)
    robot.odom(3)
    robot.landmarks(3)  # its beacon message never comes
    wait_for(lambda: t_of(service, "r4") == robot.t(3))
    assert service.robot("r4").counters["incomplete_frames"] == 1


def test_malformed_and_mismatched_messages_are_rejected_without_harm(stack, world) -> None:
    service, _, robot_bus = stack
    good = Robot(robot_bus, "good", world)
    good.run(50)
    robot_bus.publish(KEYS.robot("bad", "odom"), b"\x00garbage")
    robot_bus.publish(
        KEYS.robot("bad", "landmarks"),
        encode(Odometry(robot_id="bad", seq=0, t=0, dx=0, dy=0, dtheta=0)),
    )
    robot_bus.publish(
        KEYS.robot("bad", "odom"),
        encode(Odometry(robot_id="other", seq=0, t=0, dx=0, dy=0, dtheta=0)),
    )
    good.run(50)
    wait_for(lambda: t_of(service, "good") == good.t(99))
    rejected = service.metrics().messages_rejected
    assert rejected["malformed"] == 2 and rejected["robot_id_mismatch"] == 1
    with pytest.raises(UnknownRobot):
        service.robot("bad")
    assert error_of(service, "good", world, 99) < 0.15


def test_registering_a_beacon_reaches_the_running_filter(tmp_path: Path, world: Scenario) -> None:
    store = make_store(tmp_path / "db.sqlite", world, beacons=False)
    service = LocalizationService(
        store, ServiceConfig(n_particles=300, seed=2, default_map="paper")
    )
    service.start()
    bus = InMemoryBus()
    bridge = BusBridge(bus, service, keys=KEYS, instance="t")
    try:
        robot = Robot(bus.peer(), "r1", world)
        robot.run(5)
        robot.beacons(5, ids=["b0"])
        robot.odom(5)
        robot.landmarks(5)
        robot.k = 6
        wait_for(lambda: t_of(service, "r1") == robot.t(5))
        before = service.robot("r1").counters
        assert before["unknown_beacon_detections"] >= 1 and before["beacon_detections_used"] == 0
        b = world.beacons
        service.create_beacon(
            "paper",
            BeaconRecord(id="b0", x=float(b.xy[0, 0]), y=float(b.xy[0, 1]), radius=1.0, kind="ir"),
        )
        robot.beacons(6, ids=["b0"])
        robot.odom(6)
        robot.landmarks(6)
        wait_for(lambda: t_of(service, "r1") == robot.t(6))
        after = service.robot("r1").counters
        assert after["beacon_detections_used"] == 1
        # A restart from scratch now starts inside the beacon's disc (strategy control).
        service.relocalize("r1", "global")
        robot.beacons(7, ids=["b0"])
        robot.odom(7)
        robot.landmarks(7)
        wait_for(lambda: t_of(service, "r1") == robot.t(7))
        snap = service.pose("r1")
        assert np.all(np.hypot(*(snap.particles[:, :2] - b.xy[0]).T) <= 1.5)
    finally:
        bridge.close()
        service.stop()
        store.close()


def test_liveliness_marks_robots_offline_and_keeps_their_state(stack, world) -> None:
    service, _, robot_bus = stack
    token = robot_bus.liveliness_token(KEYS.robot("r5", "alive"))
    wait_for(lambda: "r5" in service.robot_ids() and service.robot("r5").online)
    robot = Robot(robot_bus, "r5", world)
    robot.run(10)
    wait_for(lambda: t_of(service, "r5") == robot.t(9))
    token.close()
    wait_for(lambda: not service.robot("r5").online)
    assert service.pose("r5") is not None  # the last state stays readable


def test_relocalize_modes_and_validation(stack, world) -> None:
    service, _, robot_bus = stack
    robot = Robot(robot_bus, "r6", world)
    robot.run(30)
    wait_for(lambda: t_of(service, "r6") == robot.t(29))
    service.relocalize("r6", "circle", center=(5.0, 5.0), radius=0.5)
    service.relocalize("r6", "polygon", polygon=[(1, 1), (3, 1), (3, 3), (1, 3)])
    truth = world.groundtruth.poses[29]
    service.relocalize("r6", "pose", pose=tuple(truth), cov=np.diag([0.01, 0.01, 0.001]).tolist())
    robot.run(5)
    wait_for(lambda: t_of(service, "r6") == robot.t(34))
    assert error_of(service, "r6", world, 34) < 0.2
    with pytest.raises(UnknownRobot):
        service.relocalize("nobody", "global")


def test_a_mapping_session_builds_a_map_that_localization_then_uses(tmp_path, world) -> None:
    from fastapi.testclient import TestClient

    from server.api.app import create_app

    with make_stack(tmp_path, world) as (service, _, robot_bus):
        client = TestClient(create_app(service))
        start = list(map(float, world.groundtruth.poses[0]))
        r = client.post(
            "/api/v1/mapping", json={"robot_id": "m1", "map_id": "built", "start_pose": start}
        )
        assert r.status_code == 201, r.text
        again = client.post("/api/v1/mapping", json={"robot_id": "m1", "map_id": "built"})
        assert again.status_code == 409
        robot = Robot(robot_bus, "m1", world)
        robot.run(300)
        wait_for(lambda: t_of(service, "m1") == robot.t(299))
        status = client.get("/api/v1/mapping/m1").json()
        assert status["frames"] == 300 and status["confirmed"] >= 8
        done = client.post("/api/v1/mapping/m1/finish").json()
        assert done["saved"] is True
        built = client.get("/api/v1/maps/built").json()
        assert built["landmark_count"] == done["confirmed"]
        true_xy = {
            int(i): p[:2] for i, p in zip(world.landmarks.ids, world.landmarks.xyz, strict=True)
        }
        errors = [
            np.hypot(lm["x"] - true_xy[lm["id"]][0], lm["y"] - true_xy[lm["id"]][1])
            for lm in built["landmarks"]
        ]
        assert np.sqrt(np.mean(np.square(errors))) < 0.3  # 30 s of mapping, no loop closed
        assert client.get("/api/v1/mapping/m1").status_code == 404
        # The robot now localizes on the map it built.
        robot.run(50)
        wait_for(lambda: t_of(service, "m1") == robot.t(349))
        assert service.robot("m1").map_id == "built"
        assert error_of(service, "m1", world, 349) < 0.4  # within the young map's own error


# -- visual features ---------------------------------------------------------------------------


def landmark_sift(n: int) -> np.ndarray:
    """A random SIFT-like uint8 descriptor per landmark (fixed seed)."""
    d = np.abs(np.random.default_rng(5).normal(size=(n, 128)))
    return np.asarray(np.clip(255 * d / d.max(axis=1, keepdims=True), 0, 255), dtype=np.uint8)


def features_msg(world: Scenario, robot_id: str, k: int, t: float, rng) -> VisualFeatures:
    """Step k's landmark readings as a camera front end would send them: 3-D points and
    noisy descriptors, plus clutter features that look like landmarks elsewhere."""
    o = world.observations
    sel = np.flatnonzero(o.step == k)
    desc = landmark_sift(len(world.landmarks.ids))
    r, b = o.range[sel], o.bearing[sel]
    pts = np.column_stack([r * np.cos(b), r * np.sin(b), np.full(sel.size, 1.2)])
    d = desc[o.landmark_id[sel]].astype(float) + rng.normal(scale=5, size=(sel.size, 128))
    clutter = rng.integers(0, len(desc), 2)
    pts = np.vstack([pts, np.column_stack([rng.uniform(1, 5, (2, 2)), np.ones(2)])])
    d = np.vstack([d, desc[clutter]])
    return VisualFeatures(robot_id=robot_id, seq=k, t=t, **visual_fields(pts, np.clip(d, 0, 255)))


def test_a_robot_sending_visual_features_is_localized_by_descriptor(tmp_path, world) -> None:
    store = make_store(tmp_path / "db.sqlite", world)
    desc = landmark_sift(len(world.landmarks.ids))
    lm = world.landmarks
    store.create_map(MapRecord(id="visual", name="with descriptors", room=world.room))
    store.replace_landmarks(
        "visual",
        [
            LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]), descriptor=desc[i].tobytes())
            for i, p in zip(lm.ids, lm.xyz, strict=True)
        ],
    )
    store.close()
    service = LocalizationService(
        SqliteStore(tmp_path / "db.sqlite"),
        ServiceConfig(n_particles=500, seed=1, default_map="visual"),
    )
    service.start()
    bus = InMemoryBus()
    robot_bus = bus.peer()
    bridge = BusBridge(bus, service, keys=KEYS, instance="test")
    rng = np.random.default_rng(0)
    try:
        robot = Robot(robot_bus, "cam1", world)
        for k in range(300):
            robot.odom(k)
            msg = features_msg(world, "cam1", k, robot.t(k), rng)
            robot_bus.publish(KEYS.robot("cam1", "features"), encode(msg))
        wait_for(lambda: t_of(service, "cam1") == robot.t(299))
        assert error_of(service, "cam1", world, 299) < 0.2
        c = service.robot("cam1").counters
        assert c["visual_frames"] == 300
        assert c["visual_inliers"] > 0.8 * (world.observations.step < 300).sum()
        assert c["visual_matches"] - c["visual_inliers"] > 0  # clutter was rejected
        # the same robot's features against a map without descriptors: counted, no harm
        service.set_robot_map("cam1", "paper")
        robot_bus.publish(
            KEYS.robot("cam1", "features"),
            encode(features_msg(world, "cam1", 300, robot.t(300), rng)),
        )
        robot.odom(300)
        wait_for(lambda: service.robot("cam1").counters["visual_frames_without_map"] == 1)
    finally:
        bridge.close()
        service.stop()
        robot_bus.close()
        bus.close()


def test_radio_beacon_parameters_reach_the_filter(tmp_path, world) -> None:
    store = make_store(tmp_path / "db.sqlite", world, beacons=False)
    store.create_beacon(
        "paper",
        BeaconRecord(
            id="wifi", x=3.0, y=4.0, radius=5.0, kind="radio", tx_power_dbm=-35.0, sigma_db=4.0
        ),
    )
    store.close()
    service = LocalizationService(SqliteStore(tmp_path / "db.sqlite"), ServiceConfig())
    params = service.map_model("paper").beacons.radio_params
    assert params is not None
    np.testing.assert_array_equal(params[0, [0, 2]], [-35.0, 4.0])
    assert np.isnan(params[0, 1])  # not given: the filter's default


def test_a_visual_mapping_session_stores_descriptors_that_localization_matches(
    tmp_path,
) -> None:
    """A camera robot maps without ids (gate + descriptor); the stored map keeps each
    landmark's descriptor, and the robot then localizes on it from features alone."""
    # a camera-like world: many landmarks, centimetre readings (the real front end's are)
    world = simulate(
        SimConfig(n_landmarks=60, n_steps=400, sigma_range=0.02, sigma_bearing_deg=0.5), 11
    )
    rng = np.random.default_rng(1)
    with make_stack(tmp_path, world) as (service, _, robot_bus):
        robot = Robot(robot_bus, "v1", world)

        def step(k: int) -> None:
            robot.odom(k)
            msg = features_msg(world, "v1", k, robot.t(k), rng)
            robot_bus.publish(KEYS.robot("v1", "features"), encode(msg))

        robot.odom(
            0
        )  # the robot appears; mapping starts at its step-0 pose, before its first frame
        wait_for(lambda: "v1" in service.robot_ids())
        start = tuple(float(v) for v in world.groundtruth.poses[0])
        service.start_mapping("v1", "vbuilt", start_pose=start)  # type: ignore[arg-type]
        robot_bus.publish(
            KEYS.robot("v1", "features"), encode(features_msg(world, "v1", 0, robot.t(0), rng))
        )
        for k in range(1, 300):
            step(k)
        wait_for(lambda: t_of(service, "v1") == robot.t(299))
        status = service.finish_mapping("v1")
        assert status.confirmed >= 20
        stored = service.store.get_landmarks("vbuilt")
        assert all(lm.descriptor is not None and len(lm.descriptor) == 512 for lm in stored)
        true_xy = world.landmarks.xyz[:, :2]
        gaps = [np.hypot(*(true_xy - (lm.x, lm.y)).T).min() for lm in stored]
        assert np.median(gaps) < 0.15  # mapped where the landmarks are, ids never given
        for k in range(300, 360):
            step(k)
        wait_for(lambda: t_of(service, "v1") == robot.t(359))
        assert service.robot("v1").map_id == "vbuilt"
        assert service.robot("v1").counters["visual_inliers"] > 0
        assert error_of(service, "v1", world, 359) < 0.4
