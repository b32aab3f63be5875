"""Shared helpers of the reliability tests: a seeded world in a real SQLite store, a
scripted robot on the in-memory bus, and a clock the tests move by hand."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    encode,
    f64,
    i64,
)
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig
from tests.support import make_store, wait_for

__all__ = ["KEYS", "ManualClock", "Robot", "make_stack", "make_store", "wait_for"]

KEYS = Keys()


class ManualClock:
    """The service's wall clock, advanced only by the test."""

    def __init__(self, t: float = 1_700_000_000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


@contextlib.contextmanager
def make_stack(
    tmp_path: Path, world: Scenario, clock: Callable[[], float] = time.time, **config: object
) -> Iterator[tuple[LocalizationService, InMemoryBus]]:
    """A started service on a real SQLite file, bridged to an in-memory bus; yields the
    service and the robots' side of the bus."""
    store = make_store(tmp_path / "db.sqlite", world)
    cfg = ServiceConfig(**{"n_particles": 300, "seed": 1, "default_map": "paper", **config})  # type: ignore[arg-type]
    service = LocalizationService(store, cfg, clock=clock)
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


class Robot:
    """Publishes a scenario's steps like a robot client; ``t0`` is its clock at step 0."""

    def __init__(self, bus: InMemoryBus, robot_id: str, world: Scenario, t0: float = 1000.0):
        self.bus, self.id, self.world, self.t0 = bus, robot_id, world, t0
        self.k = 0
        self.seq = 0

    def t(self, k: int) -> float:
        return self.t0 + k * self.world.dt

    def step(self, k: int, t: float | None = None) -> None:
        """Odometry, landmarks and beacons of step ``k`` at robot time ``t`` (default t(k))."""
        t = self.t(k) if t is None else t
        w = self.world
        dx, dy, dth = w.odometry[k]
        seq = self.seq
        self.seq += 1
        o = w.observations
        sel = o.step == k
        d = w.detections
        ids = [b for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
        msgs = {
            "odom": Odometry(robot_id=self.id, seq=seq, t=t, dx=dx, dy=dy, dtheta=dth),
            "landmarks": LandmarkObservations(
                robot_id=self.id,
                seq=seq,
                t=t,
                ids=i64(o.landmark_id[sel]),
                ranges=f64(o.range[sel]),
                bearings=f64(o.bearing[sel]),
            ),
            "beacons": BeaconObservations(
                robot_id=self.id, seq=seq, t=t, ids=ids, rssi=f64([np.nan] * len(ids))
            ),
        }
        for topic, msg in msgs.items():
            self.bus.publish(KEYS.robot(self.id, topic), encode(msg))

    def run(self, steps: int) -> None:
        for _ in range(steps):
            self.step(self.k)
            self.k += 1


def error_of(service: LocalizationService, robot_id: str, world: Scenario, k: int) -> float:
    snap = service.pose(robot_id)
    assert snap is not None and world.groundtruth is not None
    return float(np.hypot(*(snap.mean[:2] - world.groundtruth.poses[k, :2])))
