"""Accuracy through the batched service path (issue 15): six robots on two maps, each a
seeded run of the simulator, sent as bus payloads to a service that steps them in
batches (window on, odometry merged into the batched step). Against the single-robot
path, the run of ``beaconloc.evaluate`` (``Localizer.step`` per robot) over the same
scenarios:

* with the service's seeds, every pose is bit for bit the single-robot one, so the
  accuracy metrics are equal exactly;
* with ``evaluate``'s own seeds (independent draws), the RMSE agrees within noise: the
  mean over the robots of the paired difference is within three of its standard errors
  (measured: batched 0.012-0.306 m, evaluate 0.010-0.298 m, mean difference 7 mm, its
  standard error 6.5 mm), and no robot is lost.
"""

from __future__ import annotations

import zlib
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from beaconloc.evaluate import base_config, evaluate, prepare
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.core.localizer import BeaconReadings, Localizer, config_for_strategy
from server.core.metrics import trajectory_metrics
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig
from server.service.session import Snapshot
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.test_service_batching import payloads

STEPS = 160
PARTICLES = 300
SEED = 5
LAYOUTS = {
    "paper": SimConfig(n_landmarks=20, n_beacons=6, n_steps=STEPS),
    "sparse": SimConfig(n_landmarks=12, n_beacons=4, n_steps=STEPS, layout_seed=7),
}
ROBOTS = {f"{m}{i}": (m, 40 + 10 * i + len(m)) for m in LAYOUTS for i in range(3)}
"""Robot id -> (its map, its simulator noise seed)."""


@pytest.fixture(scope="module")
def worlds() -> dict[str, Scenario]:
    return {rid: simulate(LAYOUTS[m], seed) for rid, (m, seed) in ROBOTS.items()}


def _store(path: Path, worlds: dict[str, Scenario]) -> SqliteStore:
    store = SqliteStore(path)
    for map_id in LAYOUTS:
        world = next(w for rid, w in worlds.items() if ROBOTS[rid][0] == map_id)
        store.create_map(MapRecord(id=map_id, name=map_id, room=world.room))
        lm = world.landmarks
        store.replace_landmarks(
            map_id,
            [
                LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]))
                for i, p in zip(lm.ids, lm.xyz, strict=True)
            ],
        )
        b = world.beacons
        for bid, xy, r in zip(b.ids, b.xy, b.radius, strict=True):
            store.create_beacon(
                map_id,
                BeaconRecord(id=bid, x=float(xy[0]), y=float(xy[1]), radius=float(r), kind="ir"),
            )
    return store


def _batched_service(tmp_path: Path, worlds: dict[str, Scenario]) -> tuple[dict, dict, int]:
    """Every robot's snapshots from the batched service, its maps, and the batch count."""
    store = _store(tmp_path / "db.sqlite", worlds)
    base = base_config(next(iter(worlds.values())))  # (the layouts share their sensors)
    cfg = ServiceConfig(
        n_particles=PARTICLES,
        seed=SEED,
        default_map="paper",
        base=base,
        # a window no test waits out: a batch is stepped when one of its robots sends
        # again or a call comes, never by the wall clock (so the test is deterministic)
        batch_window_ms=600_000.0,
        hold_s=600.0,
    )
    service = LocalizationService(store, cfg, clock=lambda: 5000.0)
    snaps: dict[str, list[Snapshot]] = defaultdict(list)
    service.add_listener(lambda s: snaps[s.robot_id].append(s))
    service.start()
    try:
        for rid, (map_id, _) in ROBOTS.items():
            service.set_robot_map(rid, map_id)
        for k in range(STEPS):
            for rid, world in worlds.items():
                for topic, payload in payloads(world, rid, k):
                    service.ingest(rid, topic, payload)
        service.wait_idle()
        models = {m: service.map_model(m) for m in LAYOUTS}
        batch = service._workers[0].batch
        assert batch is not None and batch.stepped == STEPS * len(ROBOTS)
        assert batch.moved >= (STEPS - 1) * len(ROBOTS)  # the odometry went into the batch
        batches = batch.batches
    finally:
        service.stop()
        store.close()
    return snaps, models, batches


def _single(world: Scenario, rid: str, model) -> np.ndarray:  # type: ignore[no-untyped-def]
    """The single-robot path with the service's seed for ``rid``: evaluate's loop
    (``Localizer.step`` with the step's odometry), on the service's map; (T, 3) means."""
    prepared = prepare(world, landmarks=model.landmarks)
    cfg = config_for_strategy("full", PARTICLES, base=base_config(world))
    rng = np.random.default_rng([SEED, zlib.crc32(rid.encode())])
    loc = Localizer(cfg, landmarks=model.landmarks, beacons=model.beacons, room=model.room, rng=rng)
    d = world.detections
    means = np.zeros((STEPS, 3))
    for k in range(STEPS):
        detected = np.zeros(len(model.beacons), dtype=bool)
        for step, bid in zip(d.step, d.beacon_id, strict=True):
            if step == k:
                detected[model.beacons.index(bid)] = True
        det = BeaconReadings(detected=detected, rssi=np.full(len(model.beacons), np.nan))
        res = loc.step(world.odometry[k], prepared.readings[k], det)
        means[k] = res.estimate.mean
    return means


def test_the_batched_service_is_as_accurate_as_the_single_robot_path(
    tmp_path: Path, worlds: dict[str, Scenario]
) -> None:
    snaps, models, batches = _batched_service(tmp_path, worlds)
    assert batches <= STEPS + 2  # every step's six robots went in about one batch
    rmse_batched, rmse_evaluate = [], []
    for rid, world in worlds.items():
        got = snaps[rid]
        assert [s.t for s in got] == [1000.0 + k * world.dt for k in range(STEPS)]
        batched = np.array([s.mean for s in got])
        truth = world.groundtruth.poses[:STEPS]  # type: ignore[union-attr]
        # the same seeds: bit for bit, so the metrics are equal exactly
        single = _single(world, rid, models[ROBOTS[rid][0]])
        assert np.array_equal(batched, single), rid
        m_batched = trajectory_metrics(batched, truth, dt=world.dt)
        assert m_batched == trajectory_metrics(single, truth, dt=world.dt)
        # evaluate's own seed: independent draws, the same accuracy within noise
        metrics, _ = evaluate(prepare(world), strategy="full", n_particles=PARTICLES, seed=3)
        rmse_batched.append(m_batched.rmse_position_m)
        rmse_evaluate.append(metrics["rmse_position_m"])
        assert m_batched.converged_step is not None, rid
    # paired by robot (the same world): the mean difference within three of its standard
    # errors (plus 5 mm, for a pair that happens to agree too well)
    a, b = np.array(rmse_batched), np.array(rmse_evaluate)
    d = a - b
    se = d.std(ddof=1) / np.sqrt(d.size)
    assert abs(d.mean()) <= 3.0 * se + 0.005, (a, b)
    assert a.max() < 0.5 and b.max() < 0.5  # both tracked every robot (no lost run)
