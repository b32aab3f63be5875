"""The service stepping its robots in batches (issue 15, part 1): each robot gets exactly
the poses it gets stepped alone, whatever the batches it was stepped in."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from beaconloc.bench.worker import step_payloads as payloads
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.protocol.messages import (
    Odometry,
    encode,
)
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig, UnknownRobot
from server.service.session import Snapshot
from server.store.base import LandmarkRecord, MapRecord
from tests.support import make_store, wait_for

ROBOTS = ["r1", "r2", "r3", "r4", "r5"]


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=120), 11)


def run_fleet(
    tmp_path: Path, world: Scenario, steps: int, **config: object
) -> tuple[dict[str, list[Snapshot]], dict[str, dict[str, int]], LocalizationService]:
    """Every robot's snapshots and counters after ``steps`` steps of ``world``, the robots'
    messages interleaved step by step; robot r3 is on a second map (its landmarks only)."""
    store = make_store(tmp_path / "db.sqlite", world)
    store.create_map(MapRecord(id="other", name="landmarks only", room=world.room))
    lm = world.landmarks
    store.replace_landmarks(
        "other",
        [
            LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]))
            for i, p in zip(lm.ids, lm.xyz, strict=True)
        ],
    )
    cfg = ServiceConfig(**{"n_particles": 300, "seed": 3, "default_map": "paper", **config})  # type: ignore[arg-type]
    service = LocalizationService(store, cfg, clock=lambda: 5000.0)  # the tests' clock
    snaps: dict[str, list[Snapshot]] = defaultdict(list)
    service.add_listener(lambda s: snaps[s.robot_id].append(s))
    service.start()
    try:
        service.set_robot_map("r3", "other")
        for k in range(steps):
            for rid in ROBOTS:
                for topic, payload in payloads(world, rid, k):
                    service.ingest(rid, topic, payload)
            if k % 7 == 3:  # a read between steps: the batch is stepped before it
                service.wait_idle()
        service.wait_idle()
        counters = {rid: service.robot(rid).counters for rid in ROBOTS}
    finally:
        service.stop()
        store.close()
    return snaps, counters, service


def test_batched_steps_give_each_robot_exactly_its_unbatched_poses(tmp_path, world) -> None:
    steps = 40
    alone, alone_counters, _ = run_fleet(tmp_path / "alone", world, steps)
    # A window no test waits out: batches are stepped when a robot in one sends again,
    # before a call and on the hold tick, never by the wall clock.
    batched, batched_counters, service = run_fleet(
        tmp_path / "batched", world, steps, batch_window_ms=600_000.0, hold_s=600.0
    )
    batch = service._workers[0].batch
    assert batch is not None
    assert batch.stepped == steps * len(ROBOTS)
    assert batch.batches < batch.stepped / 3  # robots really were stepped together
    assert batched_counters == alone_counters
    for rid in ROBOTS:
        a, b = alone[rid], batched[rid]
        assert len(a) == len(b) == steps
        for sa, sb in zip(a, b, strict=True):
            assert (sa.seq, sa.t, sa.health, sa.map_id) == (sb.seq, sb.t, sb.health, sb.map_id)
            assert np.array_equal(sa.mean, sb.mean)
            assert np.array_equal(sa.cov, sb.cov)
            assert np.array_equal(sa.particles, sb.particles)
    assert {s.map_id for s in batched["r3"]} == {"other"}


def test_odometry_faster_than_frames_gives_the_unbatched_poses(tmp_path, world) -> None:
    """Three odometry messages per frame: an increment no frame has joined is applied
    alone before the robot's next one (the batch is not flushed for it), the last joins
    the frame's batched step; the poses equal the unbatched ones bit for bit."""

    def split(rid: str, k: int) -> list[tuple[str, bytes]]:
        odom, *rest = payloads(world, rid, k)
        t = 1000.0 + k * world.dt
        parts = [
            encode(Odometry(robot_id=rid, seq=3 * k + j, t=t - (2 - j) * world.dt / 3,
                            dx=d[0], dy=d[1], dtheta=d[2]))
            for j, d in enumerate([world.odometry[k] / 3] * 3)
        ]  # fmt: skip
        del odom
        return [("odom", p) for p in parts] + rest

    def run(**config: object) -> tuple[dict[str, list[Snapshot]], LocalizationService]:
        store = make_store(tmp_path / f"db{len(config)}.sqlite", world)
        cfg = ServiceConfig(**{"n_particles": 300, "seed": 3, "default_map": "paper", **config})  # type: ignore[arg-type]
        service = LocalizationService(store, cfg, clock=lambda: 5000.0)
        snaps: dict[str, list[Snapshot]] = defaultdict(list)
        service.add_listener(lambda s: snaps[s.robot_id].append(s))
        service.start()
        try:
            for k in range(20):
                for rid in ROBOTS:
                    for topic, payload in split(rid, k):
                        service.ingest(rid, topic, payload)
            service.wait_idle()
        finally:
            service.stop()
            store.close()
        return snaps, service

    alone, _ = run()
    batched, service = run(batch_window_ms=600_000.0, hold_s=600.0)
    batch = service._workers[0].batch
    assert batch is not None and batch.stepped == 20 * len(ROBOTS)
    assert batch.batches <= 21  # one per step (the robots' odometry did not flush it)
    for rid in ROBOTS:
        assert len(alone[rid]) == len(batched[rid]) == 20
        for sa, sb in zip(alone[rid], batched[rid], strict=True):
            assert sa.t == sb.t and np.array_equal(sa.particles, sb.particles)
            assert np.array_equal(sa.mean, sb.mean) and np.array_equal(sa.cov, sb.cov)


def test_a_robot_alone_is_stepped_once_its_window_passes(tmp_path, world) -> None:
    store = make_store(tmp_path / "db.sqlite", world)
    cfg = ServiceConfig(n_particles=300, seed=3, default_map="paper", batch_window_ms=2.0)
    service = LocalizationService(store, cfg)
    service.start()
    try:
        for k in range(3):
            for topic, payload in payloads(world, "r1", k):
                service.ingest("r1", topic, payload)
        # no call flushes it: the window does
        wait_for(
            lambda: (p := service.pose("r1")) is not None and p.t == 1000.0 + 2 * world.dt,
            retry=(UnknownRobot,),
        )
    finally:
        service.stop()
        store.close()


def test_a_batched_frame_is_stepped_before_its_robots_next_odometry(
    tmp_path, world, monkeypatch
) -> None:
    """The batched twin of test_service's waiting-frame test: a frame deferred to the
    batch is stepped (with the increment before it) before the same robot's next
    odometry moves its particles, and that increment, which no frame follows, is applied
    alone when the batch is flushed."""
    import server.service.batching as batching

    store = make_store(tmp_path / "db.sqlite", world)
    cfg = ServiceConfig(
        n_particles=300, seed=3, default_map="paper", batch_window_ms=600_000.0, hold_s=600.0
    )
    service = LocalizationService(store, cfg, clock=lambda: 5000.0)
    calls: list[str] = []
    step_batch, predict_batch = batching.step_batch, batching.predict_batch

    def counted_step(locs, odometry, *rest):  # type: ignore[no-untyped-def]
        moving = sum(u is not None for u in odometry)
        calls.append(f"step {len(locs)}, {moving} moving")
        return step_batch(locs, odometry, *rest)

    def counted_predict(locs, odometry):  # type: ignore[no-untyped-def]
        calls.append(f"predict {len(locs)}")
        return predict_batch(locs, odometry)

    monkeypatch.setattr(batching, "step_batch", counted_step)
    monkeypatch.setattr(batching, "predict_batch", counted_predict)
    service.start()
    try:
        for rid in ("r1", "r2"):
            for topic, payload in payloads(world, rid, 0):
                service.ingest(rid, topic, payload)
        service.wait_idle()
        assert calls == ["step 2, 2 moving"]
        calls.clear()
        for topic, payload in payloads(world, "r1", 1):  # ready: deferred to the batch
            service.ingest("r1", topic, payload)
        service.ingest("r1", *payloads(world, "r1", 2)[0])  # r1's next odometry
        service.wait_idle()  # (a call: the batch is flushed before it)
        session = service._session("r1")
        assert calls == ["step 1, 1 moving", "predict 1"]
        assert session.counters.applied_odometry == 3
        assert service.pose("r1").t == 1000.0 + world.dt  # type: ignore[union-attr]
    finally:
        service.stop()
        store.close()


@pytest.mark.parametrize("where", ["before", "after_motion"])
def test_a_robot_whose_batched_step_fails_loses_only_its_own_frames(
    tmp_path, world, monkeypatch, where
) -> None:
    """r3's step raises (it is the one robot on the beacon-less map "other"), before the
    batched call touches any filter or after its motion update moved every robot: the
    batch is stepped again robot by robot (those moved already without their increment),
    the others get exactly their unbatched poses, and only r3's frames are lost (counted)."""
    import server.core.batch as core_batch
    import server.service.batching as batching

    steps = 12
    alone, _, _ = run_fleet(tmp_path / "alone", world, steps)
    if where == "before":
        real_step = batching.step_batch

        def failing_step(locs, *rest):  # type: ignore[no-untyped-def]
            if any(len(loc.beacons) == 0 for loc in locs):
                raise FloatingPointError("r3's data breaks the step")
            return real_step(locs, *rest)

        monkeypatch.setattr(batching, "step_batch", failing_step)
    else:
        real_weigh = core_batch._weigh_landmarks

        def failing_weigh(work):  # type: ignore[no-untyped-def]
            if any(len(w.state.beacons) == 0 for w in work):
                raise FloatingPointError("r3's data breaks the step")
            return real_weigh(work)

        monkeypatch.setattr(core_batch, "_weigh_landmarks", failing_weigh)
    batched, _, service = run_fleet(
        tmp_path / "batched", world, steps, batch_window_ms=600_000.0, hold_s=600.0
    )
    batch = service._workers[0].batch
    assert batch is not None
    assert batched["r3"] == [] and batch.failed == steps
    assert batch.stepped == steps * (len(ROBOTS) - 1)
    for rid in ("r1", "r2", "r4", "r5"):
        assert len(batched[rid]) == len(alone[rid]) == steps, rid
        for sa, sb in zip(alone[rid], batched[rid], strict=True):
            assert (sa.seq, sa.t) == (sb.seq, sb.t)
            assert np.array_equal(sa.particles, sb.particles)
            assert np.array_equal(sa.mean, sb.mean) and np.array_equal(sa.cov, sb.cov)
