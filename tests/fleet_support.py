"""Two server instances of one cluster on the in-memory bus, each with its bridge, its
fleet directory (:class:`server.bus.forward.BusFleet`) and its REST app: what the fleet
unit tests share."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from fastapi.testclient import TestClient

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.api.app import create_app
from server.api.robots import execute_command
from server.bus.bridge import BusBridge
from server.bus.forward import BusFleet
from server.bus.memory import InMemoryBus
from server.protocol.keys import Keys
from server.protocol.rendezvous import owner
from server.protocol.scenario import Scenario
from server.service.fleet import robots_on
from server.service.service import LocalizationService, ServiceConfig
from tests.reliability.support import Robot
from tests.support import make_store, wait_for

KEYS = Keys()


def make_world() -> Scenario:
    """The simulated world the fleet tests' robots drive in (map ``paper``)."""
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=400), 11)


class Instance:
    """One instance: a service on its own SQLite file, its bridge and fleet directory on
    ``bus``, and a REST client of its app."""

    def __init__(self, tmp: Path, world: Scenario, bus: InMemoryBus, name: str) -> None:
        self.name = name
        self.world = world
        self.store = make_store(tmp / f"{name}.sqlite", world)
        cfg = ServiceConfig(n_particles=200, seed=1, default_map="paper")
        self.service = LocalizationService(self.store, cfg)
        self.service.start()
        self.bus = bus
        self.bridge = BusBridge(bus, self.service, keys=KEYS, instance=name, cluster="default")
        svc = self.service
        self.fleet = BusFleet(
            bus,
            KEYS,
            self.bridge.shards,
            lambda rid, op, body: execute_command(svc, rid, op, body),
            timeout_s=0.5,
            retry_s=0.01,
        )
        fleet = self.fleet
        self.service.catalogue.set_users_elsewhere(lambda map_id: robots_on(fleet, map_id))
        self.client = TestClient(create_app(self.service, fleet=self.fleet))
        self.robots: dict[str, Robot] = {}

    def feed(self, robot_id: str, steps: int) -> None:
        """``steps`` of the scenario from robot ``robot_id`` on the bus, then wait until
        its owner's pose report of the last one is on the bus."""
        robot = self.robots.setdefault(robot_id, Robot(self.bus.peer(), robot_id, self.world))
        robot.run(steps)
        self.service.wait_idle()
        t = robot.t(robot.k - 1)
        wait_for(
            lambda: (rep := self.bridge.shards.report(robot_id)) is not None and rep.t >= t,
            what=f"the pose report of {robot_id} at t={t}",
        )

    def close(self) -> None:
        self.client.close()
        self.fleet.close()
        self.bridge.close()
        self.service.stop()
        self.bus.close()
        self.store.close()


@contextlib.contextmanager
def instances(
    tmp: Path, world: Scenario, names: tuple[str, ...] = ("a", "b")
) -> Iterator[tuple[InMemoryBus, list[Instance]]]:
    hub = InMemoryBus()
    started: list[Instance] = []
    try:
        for name in names:
            started.append(Instance(tmp, world, hub.peer(), name))
        yield hub, started
    finally:
        for inst in started:
            if not inst.bus.closed:
                inst.close()
        hub.close()


def robot_owned_by(inst: Instance, members: list[str], skip: int = 0) -> str:
    """A robot id (``r0``, ``r1``, ...) that ``inst`` owns among ``members``."""
    ids = (f"r{i}" for i in range(1000))
    found = [r for r in ids if owner(r, members) == inst.name]
    return found[skip]
