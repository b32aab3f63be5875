"""Two server instances of one cluster on a real Zenoh router and one real PostgreSQL
database, wired as ``beaconloc server`` wires them (:class:`beaconloc.runner.BusHolder`:
bridge, shards and map events): a beacon added through instance A's REST is used by a
robot localizing on instance B, a map deleted on A is deleted on B, and forged
announcements on the bus do no harm.

``python -m tests.integration.test_map_sync [WRITES]`` measures the write→applied-on-B
latency (a beacon moved through A's REST until B's sessions hold the new revision)."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest
from fastapi.testclient import TestClient

from beaconloc.runner import BusHolder
from server.api.app import create_app
from server.bus.base import Sample
from server.bus.router import run_router
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.map_events import (
    MAP_CHANGED_ENCODING,
    MapChanged,
    decode_map_changed,
    encode_map_changed,
)
from server.protocol.messages import BeaconObservations, Odometry, encode, f64
from server.protocol.rendezvous import owner
from server.service.service import LocalizationService, ServiceConfig
from server.settings import Settings
from server.store.base import BeaconRecord, MapRecord
from server.store.postgres import PostgresStore
from tests.pgserver import PgServer
from tests.support import CLUSTER_KEY, WAIT_S, wait_for
from tests.test_bus import free_tcp_port

pytestmark = pytest.mark.slow

KEYS = Keys()
CLUSTER = "sync"
TOKEN = "map-sync-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
ROOM = (0.0, 0.0, 10.0, 10.0)


@contextlib.contextmanager
def router() -> Iterator[str]:
    """A zenoh router on a free loopback port, in a thread (its endpoint)."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop, opened = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=run_router,
        args=([endpoint],),
        kwargs={"stop": stop, "on_open": lambda _eps: opened.set()},
        daemon=True,
    )
    thread.start()
    assert opened.wait(10), "router did not open"
    try:
        yield endpoint
    finally:
        stop.set()
        thread.join(5)


@dataclass
class Instance:
    name: str
    store: PostgresStore
    service: LocalizationService
    holder: BusHolder
    rest: TestClient

    def session_map(self, robot_id: str):  # type: ignore[no-untyped-def]
        return self.service.registry.session(robot_id).map


@dataclass
class Cluster:
    a: Instance
    b: Instance
    robot_bus: ZenohBus
    robot: str
    """A robot id that instance b owns."""
    seq: dict[str, int] = field(default_factory=dict)

    def step(self, beacon_ids: list[str]) -> None:
        """One frame of the robot: standing still, detecting ``beacon_ids``."""
        k = self.seq.get("k", 0)
        self.seq["k"] = k + 1
        t = 1000.0 + 0.1 * k
        r = self.robot
        odom = Odometry(robot_id=r, seq=k, t=t, dx=0.0, dy=0.0, dtheta=0.0)
        seen = BeaconObservations(
            robot_id=r, seq=k, t=t, ids=beacon_ids, rssi=f64([np.nan] * len(beacon_ids))
        )
        self.robot_bus.publish(KEYS.robot(r, "odom"), encode(odom))
        self.robot_bus.publish(KEYS.robot(r, "beacons"), encode(seen))


def seed(store: PostgresStore) -> None:
    store.create_map(MapRecord(id="hall", name="hall", room=ROOM))
    store.create_beacon("hall", BeaconRecord(id="b0", x=2.0, y=2.0, radius=1.5, kind="ir"))


@contextlib.contextmanager
def two_instances(pg_url: str, endpoint: str) -> Iterator[Cluster]:
    """Instances ``a`` and ``b`` of one cluster on ``pg_url``, a robot bus, and a robot
    of b's (its session started on map ``hall``)."""
    made: list[Instance] = []
    robot_bus: ZenohBus | None = None
    try:
        for name in ("a", "b"):
            store = PostgresStore(pg_url)
            if name == "a":
                seed(store)
            cfg = ServiceConfig(n_particles=300, seed=1, default_map="hall", workers=1)
            service = LocalizationService(store, cfg)
            service.start()
            settings = Settings(
                instance=name,
                cluster=CLUSTER,
                zenoh_connect=[endpoint],
                viewer=False,
                cluster_key=CLUSTER_KEY,  # type: ignore[arg-type]
            )
            holder = BusHolder(settings, service)
            app = create_app(service, api_token=TOKEN, extra_metrics=holder.metrics)
            rest = TestClient(app)
            made.append(Instance(name, store, service, holder, rest))
            wait_for(lambda h=holder: h.map_events is not None, what=f"{name} on the bus")
        a, b = made
        for inst in made:
            assert inst.holder.bridge is not None
            shards = inst.holder.bridge.shards
            wait_for(lambda s=shards: s.members() == ["a", "b"], what="both members")
        robot = next(r for r in (f"r{i}" for i in range(1, 99)) if owner(r, ["a", "b"]) == "b")
        robot_bus = ZenohBus.open(connect=[endpoint])
        cluster = Cluster(a, b, robot_bus, robot)
        wait_for(
            lambda: (cluster.step(["b0"]), robot in b.service.robot_ids())[1],
            what=f"a session of {robot} on b",
            every=0.1,
        )
        assert robot not in a.service.robot_ids()
        yield cluster
    finally:
        if robot_bus is not None:
            robot_bus.close()
        for inst in reversed(made):
            inst.holder.close()
            inst.service.stop()
            inst.store.close()


@pytest.fixture
def cluster(pg_server: PgServer) -> Iterator[Cluster]:
    with router() as endpoint, two_instances(pg_server.new_database(), endpoint) as c:
        yield c


def forge(bus: ZenohBus, map_id: str, revision: int, kind: str) -> None:
    msg = MapChanged(
        cluster=CLUSTER, origin="mallory", map_id=map_id, revision=revision, kind=kind, t=0.0
    )
    key = KEYS.cluster_map_events(CLUSTER)
    bus.publish(key, encode_map_changed(msg), encoding=MAP_CHANGED_ENCODING)


def test_a_beacon_added_on_a_is_used_by_a_robot_on_b(cluster: Cluster) -> None:
    a, b, r = cluster.a, cluster.b, cluster.robot
    assert "b9" not in b.session_map(r).beacons.ids
    cluster.step(["b9"])  # not in the map yet: counted as unknown on b
    wait_for(
        lambda: b.service.robot(r).counters["unknown_beacon_detections"] >= 1,
        what="an unknown detection",
    )
    got = a.rest.post(
        "/api/v1/maps/hall/beacons",
        json={"id": "b9", "x": 7.0, "y": 7.0, "radius": 1.5, "kind": "ir"},
        headers=AUTH,
    )
    assert got.status_code == 201, got.text
    wait_for(lambda: "b9" in b.session_map(r).beacons.ids, what="b9 in b's session map")
    assert b.session_map(r).revision == b.store.revision("hall")
    used = b.service.robot(r).counters["beacon_detections_used"]
    unknown = b.service.robot(r).counters["unknown_beacon_detections"]

    def b9_used() -> bool:
        cluster.step(["b9"])
        counters = b.service.robot(r).counters
        return counters["beacon_detections_used"] > used + 2

    wait_for(b9_used, what="b9's detections used on b", every=0.1)
    assert b.service.robot(r).counters["unknown_beacon_detections"] == unknown
    events = b.holder.map_events
    assert events is not None and events.counts.applied >= 1
    # b's REST reads the shared store: the beacon is there too
    assert b.rest.get("/api/v1/maps/hall/beacons/b9").status_code == 200
    gauges = dict(
        line.split(" ", 1)
        for line in b.rest.get("/metrics").text.splitlines()
        if line.startswith("beaconloc_map_events_")
    )
    assert float(gauges["beaconloc_map_events_applied"]) >= 1
    assert float(gauges["beaconloc_map_events_malformed"]) == 0


def test_a_map_deleted_on_a_disappears_on_b(cluster: Cluster) -> None:
    a, b, r = cluster.a, cluster.b, cluster.robot
    assert b.service.robot(r).map_id == "hall"
    got = a.rest.delete("/api/v1/maps/hall", headers=AUTH)  # no robot of a's on it
    assert got.status_code == 204, got.text
    wait_for(lambda: b.service.robot(r).map_id is None, what=f"{r} unbound on b")
    assert b.service.robot(r).health == "unbound"
    assert b.rest.get("/api/v1/maps/hall").status_code == 404
    assert "hall" not in b.service.catalogue.known_maps()


def test_forged_announcements_do_no_harm(cluster: Cluster) -> None:
    a, b, r = cluster.a, cluster.b, cluster.robot
    events = b.holder.map_events
    assert events is not None
    held = b.session_map(r)
    c = events.counts
    wait_for(lambda: c.resyncs >= 1, what="the resync at the start")
    before = c.as_dict()  # (the periodic resync may count more "current" meanwhile)
    forge(cluster.robot_bus, "hall", 2**62, "beacon_deleted")  # a bogus revision
    forge(cluster.robot_bus, "hall", 0, "map_deleted")  # the map is still stored
    cluster.robot_bus.publish(KEYS.cluster_map_events(CLUSTER), b"\x93garbage")
    wait_for(lambda: c.malformed == before["malformed"] + 1, what="the garbage")
    # unsigned with the cluster key: dropped before any store query
    wait_for(lambda: c.unauthenticated == before["unauthenticated"] + 2, what="the forgeries")
    assert b.session_map(r) is held and c.applied == before["applied"]
    # a real write after them: once b has it, b has handled everything queued before it
    got = a.rest.post(
        "/api/v1/maps/hall/beacons",
        json={"id": "b7", "x": 5.0, "y": 5.0, "radius": 1.5, "kind": "ir"},
        headers=AUTH,
    )
    assert got.status_code == 201, got.text
    wait_for(lambda: "b7" in b.session_map(r).beacons.ids, what="b7 on b")
    assert c.deleted == 0 and c.received >= before["received"] + 4
    assert b.service.robot(r).map_id == "hall" and b.service.robot(r).health != "unbound"
    used = b.service.robot(r).counters["beacon_detections_used"]
    wait_for(
        lambda: (
            (cluster.step(["b0"]), b.service.robot(r).counters["beacon_detections_used"])[1]
            > used + 2
        ),
        what="b keeps localizing",
        every=0.1,
    )


# ---------------------------------------------------------------------- the figure
def measure(writes: int = 50) -> None:  # pragma: no cover - a manual tool
    """Move beacon ``b0`` ``writes`` times through A's REST, one at a time; print the
    write→applied-on-B latency (REST request start until B's reload has pushed that
    revision to its sessions) and the REST call's own time."""
    pg = PgServer()
    try:
        with router() as endpoint, two_instances(pg.new_database(), endpoint) as c:
            events = c.b.holder.map_events
            assert events is not None
            applied: list[tuple[float, int, float]] = []
            lock = threading.Condition()

            def on_reload(map_id: str, outcome: str) -> None:
                held = c.b.service.catalogue.known_maps().get(map_id, -1)
                with lock:
                    applied.append((time.perf_counter(), held, time.time()))
                    lock.notify_all()

            events.on_reload = on_reload
            announced: dict[int, float] = {}  # revision → the announcement's wall clock

            def on_announcement(sample: Sample) -> None:
                msg = decode_map_changed(sample.payload)
                announced[msg.revision] = msg.t

            sub = c.robot_bus.subscribe(KEYS.cluster_map_events(CLUSTER), on_announcement)
            latency: list[float] = []
            call: list[float] = []
            hop: list[float] = []
            for i in range(writes):
                t0 = time.perf_counter()
                got = c.a.rest.patch(
                    "/api/v1/maps/hall/beacons/b0", json={"x": 2.0 + 0.01 * (i + 1)}, headers=AUTH
                )
                t_call = time.perf_counter() - t0
                assert got.status_code == 200, got.text
                rev = c.a.store.revision("hall")
                end = time.monotonic() + WAIT_S
                with lock:
                    while not any(held >= rev for _t, held, _w in applied):
                        assert time.monotonic() < end, "not applied on b"
                        lock.wait(0.5)
                    t1, _held, wall1 = next(a for a in applied if a[1] >= rev)
                    applied.clear()
                assert c.b.session_map(c.robot).revision >= rev
                latency.append(t1 - t0)
                call.append(t_call)
                if rev in announced:
                    hop.append(wall1 - announced[rev])
            sub.close()

            def figures(seconds: list[float]) -> str:
                ms = np.array(seconds) * 1000
                return (
                    f"median {np.median(ms):.1f}, p95 {np.percentile(ms, 95):.1f}, "
                    f"max {ms.max():.1f}"
                )

            print(
                f"{writes} beacon writes through A's REST, one at a time (ms):\n"
                f"  request start -> applied on B: {figures(latency)}\n"
                f"  A's REST call alone:           {figures(call)}\n"
                f"  announced -> applied on B:     {figures(hop)} ({len(hop)} matched)",
                flush=True,
            )
    finally:
        pg.stop()


if __name__ == "__main__":  # pragma: no cover
    import sys

    measure(int(sys.argv[1]) if len(sys.argv) > 1 else 50)
