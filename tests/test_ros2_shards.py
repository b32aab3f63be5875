"""ROS 2 robots with shards (server/bus/ros2.py with an ``ownership``), on the in-memory
bus: every shard is configured with the same namespaces; each serves (subscribes,
publishes, shows in the graph) only the robots it owns, as a node of its own, and follows
ownership when a shard joins or leaves."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.base import Sample
from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.bus.ros2 import Ros2Adapter, Ros2Config, node_name_of
from server.protocol.keys import Keys
from server.protocol.rendezvous import owner
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig
from tests.support import make_store, wait_for
from tests.test_ros2_adapter import ZID, RosRobot, key, make_service

ROBOTS = [f"r{i}" for i in range(6)]
NAMESPACES = tuple(f"/{r}" for r in ROBOTS)


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=300), 11)


class Shard:
    """One instance: a service, a bridge and a ROS 2 adapter (every namespace, node
    ``beaconloc_<name>``) on a bus of its own on ``hub``'s network."""

    def __init__(self, tmp: Path, world: Scenario, hub: InMemoryBus, name: str) -> None:
        self.name = name
        self.node = node_name_of(name)
        self.store = make_store(tmp / f"{name}.sqlite", world)
        cfg = ServiceConfig(n_particles=300, seed=1, default_map="paper", hold_s=5.0)
        self.service = LocalizationService(self.store, cfg)
        self.service.start()
        self.bus = hub.peer()
        self.bridge = BusBridge(self.bus, self.service, keys=Keys(), instance=name)
        zid = f"{sum(map(ord, name)):032x}"
        config = Ros2Config(namespaces=NAMESPACES, node_name=self.node)
        self.adapter = Ros2Adapter(self.bus, self.service, config, zid=zid, ownership=self.bridge)

    def close(self) -> None:
        self.adapter.close()
        self.bridge.close()
        self.bus.close()  # its tokens vanish, as when the process dies
        self.service.stop()
        self.store.close()


class Graph:
    """The ROS graph's alive tokens on a bus, and every ``amcl_pose`` with the node whose
    publisher (by the attachment's gid) sent it."""

    def __init__(self, bus: InMemoryBus) -> None:
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self.node_of_gid: dict[bytes, str] = {}
        self.poses: dict[str, list[tuple[str, Any]]] = {r: [] for r in ROBOTS}
        bus.watch_liveliness(wire.domain_tokens(0), self._on_token)
        for r in ROBOTS:
            bus.subscribe(
                key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED, ns=f"/{r}"),
                lambda s, r=r: self._on_pose(r, s),
            )

    def _on_token(self, k: str, alive: bool) -> None:
        token = wire.parse_token(k)
        with self._lock:
            (self.alive.add if alive else self.alive.discard)(k)
            if token.kind == wire.PUBLISHER:
                self.node_of_gid[wire.gid_of(k)] = token.node_name

    def _on_pose(self, robot_id: str, s: Sample) -> None:
        gid = wire.Attachment.decode(s.attachment or b"").gid
        msg = cdr.decode(s.payload, it.POSE_WITH_COVARIANCE_STAMPED)
        with self._lock:
            self.poses[robot_id].append((self.node_of_gid.get(gid, "?"), msg))

    def nodes(self) -> list[str]:
        with self._lock:
            tokens = [wire.parse_token(k) for k in self.alive]
        return sorted(t.node_name for t in tokens if t.kind == wire.NODE)

    def endpoints_of(self, robot_id: str) -> dict[str, set[str]]:
        """The nodes declaring each of the robot's topics, ``{topic: {node}}``."""
        with self._lock:
            tokens = [wire.parse_token(k) for k in self.alive]
        out: dict[str, set[str]] = {}
        for t in tokens:
            if t.topic is not None and t.topic.startswith(f"/{robot_id}/"):
                out.setdefault(t.topic, set()).add(t.node_name)
        return out

    def senders(self, robot_id: str, after: int = 0) -> set[str]:
        with self._lock:
            return {node for node, _ in self.poses[robot_id][after:]}

    def count(self, robot_id: str) -> int:
        with self._lock:
            return len(self.poses[robot_id])

    def last_xy(self, robot_id: str, after: int = 0) -> np.ndarray | None:
        with self._lock:
            got = self.poses[robot_id][after:]
        return None if not got else np.asarray(convert.planar(got[-1][1].pose.pose)[:2])

    def first_xy(self, robot_id: str, after: int) -> np.ndarray:
        with self._lock:
            return np.asarray(convert.planar(self.poses[robot_id][after][1].pose.pose)[:2])


@contextlib.contextmanager
def network() -> Iterator[InMemoryBus]:
    hub = InMemoryBus()
    try:
        yield hub
    finally:
        hub.close()


def drive(robots: list[RosRobot], steps: int, shards: list[Shard]) -> None:
    for _ in range(steps):
        for r in robots:
            r.step()
    for s in shards:
        s.service.wait_idle()


TOPICS = {
    "odom",
    "landmarks",
    "beacons",
    "initialpose",
    "scan",
    "amcl_pose",
    "particle_cloud",
    "tf",
    "tf_static",
}
ENDPOINTS = TOPICS | {
    "amcl/get_state",
    "amcl/change_state",
    "reinitialize_global_localization",
    "request_nomotion_update",
    "set_initial_pose",
}
"""A served robot's topics and nav2_amcl's services, relative to its namespace."""


def assert_served_by(graph: Graph, robot_id: str, shard: Shard) -> None:
    ends = graph.endpoints_of(robot_id)
    assert {t.removeprefix(f"/{robot_id}/") for t in ends} == ENDPOINTS, (robot_id, ends)
    assert all(nodes == {shard.node} for nodes in ends.values()), (robot_id, ends)


def test_each_shard_serves_the_ros_robots_it_owns_and_takes_a_leavers(tmp_path, world) -> None:
    with network() as hub:
        graph = Graph(hub)
        a = Shard(tmp_path, world, hub, "a")
        b = Shard(tmp_path, world, hub, "b")
        shards = [a, b]
        try:
            mine = {s.name: [r for r in ROBOTS if owner(r, ["a", "b"]) == s.name] for s in shards}
            assert mine["a"] and mine["b"]
            for s in shards:  # every namespace configured, only its own served
                assert list(s.adapter.namespaces.values()) == ROBOTS
                wait_for(s.adapter.settled, what=f"{s.name} settled")
                assert sorted(s.adapter.robot_ids) == mine[s.name]
                assert sorted(s.adapter.served.values()) == mine[s.name]
            assert graph.nodes() == ["beaconloc_a", "beaconloc_b"]
            robots = [RosRobot(hub, world, ns=f"/{r}") for r in ROBOTS]
            drive(robots, 40, shards)
            for s in shards:
                for r in mine[s.name]:
                    assert_served_by(graph, r, s)
                    wait_for(lambda r=r: graph.count(r) >= 40, what=f"40 poses of {r}")
                    assert graph.senders(r) == {s.node}, r
                assert sorted(s.service.robot_ids()) == mine[s.name]
                assert s.service.rejected == {}
            seen = {r: graph.count(r) for r in ROBOTS}
            before = {r: graph.last_xy(r) for r in mine["b"]}
            b.close()
            shards = [a]
            wait_for(a.adapter.settled, what="a settled after b left")
            assert sorted(a.adapter.robot_ids) == ROBOTS
            assert graph.nodes() == ["beaconloc_a"]
            drive(robots, 20, shards)
            for r in ROBOTS:
                assert_served_by(graph, r, a)
                wait_for(lambda r=r: graph.count(r) >= seen[r] + 20, what=f"{r} from a")
                assert graph.senders(r, seen[r]) == {a.node}, r
            for r in mine["b"]:  # started from b's last published pose: near it
                last = before[r]
                assert last is not None
                gap = float(np.hypot(*(graph.first_xy(r, seen[r]) - last)))
                assert gap < 0.3, (r, gap)
            assert a.service.rejected == {}
        finally:
            for s in shards:
                s.close()


def test_a_joining_shard_takes_its_ros_robots_and_the_other_lets_go(tmp_path, world) -> None:
    with network() as hub:
        graph = Graph(hub)
        a = Shard(tmp_path, world, hub, "a")
        shards = [a]
        try:
            assert sorted(a.adapter.robot_ids) == ROBOTS  # alone: every robot
            robots = [RosRobot(hub, world, ns=f"/{r}") for r in ROBOTS]
            drive(robots, 30, shards)
            seen = {r: graph.count(r) for r in ROBOTS}
            b = Shard(tmp_path, world, hub, "b")
            shards.append(b)
            for s in shards:
                wait_for(s.adapter.settled, what=f"{s.name} settled after b joined")
            theirs = [r for r in ROBOTS if owner(r, ["a", "b"]) == "b"]
            assert theirs and sorted(b.adapter.robot_ids) == theirs
            assert sorted(a.adapter.robot_ids) == [r for r in ROBOTS if r not in theirs]
            drive(robots, 20, shards)
            for r in ROBOTS:
                s = b if r in theirs else a
                assert_served_by(graph, r, s)
                wait_for(lambda r=r: graph.count(r) >= seen[r] + 20, what=f"poses of {r}")
                assert graph.senders(r, seen[r]) == {s.node}, r
            assert sorted(a.service.robot_ids()) == [r for r in ROBOTS if r not in theirs]
            assert a.service.rejected == {} and b.service.rejected == {}
        finally:
            for s in shards:
                s.close()


def topics_declared(bus: InMemoryBus) -> set[str]:
    tokens = [wire.parse_token(k) for k in bus.hub.alive() if k.startswith("@ros2_lv/")]
    return {t.topic for t in tokens if t.topic is not None}


class Owned:
    """A stand-in ownership: the robots in ``owned`` are this instance's."""

    def __init__(self, owned: set[str]) -> None:
        self.owned = owned
        self.listeners: list[Callable[[str, bool], None]] = []

    def owns(self, robot_id: str) -> bool:
        return robot_id in self.owned

    def add_ownership_listener(self, listener: Callable[[str, bool], None]) -> None:
        self.listeners.append(listener)

    def move(self, robot_id: str, owned: bool) -> None:
        (self.owned.add if owned else self.owned.discard)(robot_id)
        for listener in self.listeners:
            listener(robot_id, owned)


def test_namespaces_follow_ownership_and_foreign_samples_are_dropped(tmp_path, world) -> None:
    with make_service(tmp_path, world) as service:
        bus = InMemoryBus()
        robot_bus = bus.peer()
        ownership = Owned({"r0"})
        config = Ros2Config(namespaces=("/r0", "/r1"))
        adapter = Ros2Adapter(bus, service, config, zid=ZID, ownership=ownership)
        try:
            assert adapter.namespaces == {"/r0": "r0", "/r1": "r1"}
            assert adapter.served == {"/r0": "r0"}
            # added at runtime: kept, served once owned
            assert adapter.add_namespace("/r2") == "r2"
            assert adapter.served == {"/r0": "r0"}
            ownership.move("r2", True)
            wait_for(lambda: adapter.served == {"/r0": "r0", "/r2": "r2"}, what="r2 served")
            ownership.move("r0", False)
            wait_for(lambda: adapter.served == {"/r2": "r2"}, what="r0 no longer served")
            assert topics_declared(bus) == {f"/r2/{t}" for t in ENDPOINTS}
            # ownership gone before its undeclaration ran: the sample is dropped, counted
            ownership.owned.discard("r2")
            RosRobot(robot_bus, world, ns="/r2").step()
            assert adapter.not_owned == 3 and service.robot_ids() == []
            ownership.move("r2", False)
            wait_for(lambda: adapter.served == {}, what="nothing served")
            assert topics_declared(bus) == set()
            assert adapter.remove_namespace("/r1") == "r1"
            ownership.move("r1", True)  # a namespace no longer configured stays unserved
            wait_for(adapter.settled, what="settled")
            assert adapter.served == {} and adapter.namespaces == {"/r0": "r0", "/r2": "r2"}
        finally:
            adapter.close()
            robot_bus.close()
            bus.close()
