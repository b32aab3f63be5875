"""Map and beacon writes announced on the bus and applied by the other instances
(server/bus/map_events.py) on the in-memory bus: two services sharing one store object,
each with its own bus session; robots localizing on instance B follow writes made on A."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.map_events import MapEvents
from server.bus.memory import InMemoryBus
from server.protocol.keys import Keys
from server.protocol.map_events import (
    MAP_CHANGED_ENCODING,
    MapChanged,
    encode_map_changed,
)
from server.protocol.messages import Odometry, encode
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord, Store
from tests.support import WAIT_S, make_store, wait_for

KEYS = Keys()
CLUSTER = "c1"


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=50), 11)


@dataclass
class Instance:
    name: str
    service: LocalizationService
    bus: InMemoryBus
    events: MapEvents

    def session_map(self, robot_id: str):  # type: ignore[no-untyped-def]
        return self.service.registry.session(robot_id).map


@dataclass
class Pair:
    store: Store
    a: Instance
    b: Instance
    hub_bus: InMemoryBus
    """A third session on the hub (a forger, a foreign cluster)."""


def start_robot(inst: Instance, robot_id: str) -> None:
    """A robot with a session on ``inst`` (one odometry message ingested)."""
    msg = Odometry(robot_id=robot_id, seq=0, t=1000.0, dx=0.0, dy=0.0, dtheta=0.0)
    inst.service.ingest(robot_id, "odom", encode(msg))
    wait_for(lambda: robot_id in inst.service.robot_ids(), what=f"a session of {robot_id}")


@contextlib.contextmanager
def make_pair(tmp_path: Path, world: Scenario, *, resync_s: float = 60.0) -> Iterator[Pair]:
    store = make_store(tmp_path / "db.sqlite", world)
    root = InMemoryBus()
    made: list[Instance] = []
    try:
        for name in ("a", "b"):
            cfg = ServiceConfig(n_particles=200, seed=1, default_map="paper", workers=1)
            service = LocalizationService(store, cfg)
            service.start()
            bus = root.peer()
            events = MapEvents(
                bus,
                service.catalogue,
                keys=KEYS,
                cluster=CLUSTER,
                instance=name,
                resync_s=resync_s,
            )
            made.append(Instance(name, service, bus, events))
        yield Pair(store, made[0], made[1], root)
    finally:
        for inst in made:
            inst.events.close()
            inst.service.stop()
            inst.bus.close()
        root.close()
        store.close()


@pytest.fixture
def pair(tmp_path: Path, world: Scenario) -> Iterator[Pair]:
    with make_pair(tmp_path, world) as p:
        yield p


def beacon(bid: str, x: float = 2.0, y: float = 2.0) -> BeaconRecord:
    return BeaconRecord(id=bid, x=x, y=y, radius=1.0, kind="ir")


def forge(bus: InMemoryBus, map_id: str, revision: int, kind: str = "beacon_created", **kw) -> None:  # type: ignore[no-untyped-def]
    fields = {"cluster": CLUSTER, "origin": "mallory", "t": 0.0, **kw}
    msg = MapChanged(map_id=map_id, revision=revision, kind=kind, **fields)
    bus.publish(
        KEYS.cluster_map_events(fields["cluster"]),
        encode_map_changed(msg),
        encoding=MAP_CHANGED_ENCODING,
    )


def test_beacon_writes_on_a_reach_the_sessions_on_b(pair: Pair) -> None:
    a, b = pair.a, pair.b
    start_robot(b, "rb")
    before = b.session_map("rb")
    assert "new1" not in before.beacons.ids

    a.service.catalogue.create_beacon("paper", beacon("new1", 3.0, 4.0))
    rev = pair.store.revision("paper")
    wait_for(lambda: "new1" in b.session_map("rb").beacons.ids, what="the new beacon on b")
    model = b.session_map("rb")
    assert model.revision == rev
    k = model.beacons.ids.index("new1")
    assert tuple(model.beacons.xy[k]) == (3.0, 4.0)
    # b handled a's announcement: it applied it, or found its map already at that revision
    # (b's first resync, which a busy machine can run after a's write, re-read it first)
    wait_for(lambda: b.events.counts.received >= 1, what="a's announcement on b")
    c = b.events.counts
    assert a.events.counts.published == 1 and c.applied + c.current >= 1
    assert c.errors == 0 and c.store_errors == 0 and c.malformed == 0

    a.service.catalogue.update_beacon("paper", "new1", x=5.0)
    wait_for(
        lambda: b.session_map("rb").revision == pair.store.revision("paper"), what="the update"
    )
    model = b.session_map("rb")
    assert model.beacons.xy[model.beacons.ids.index("new1")][0] == 5.0

    a.service.catalogue.delete_beacon("paper", "new1")
    wait_for(lambda: "new1" not in b.session_map("rb").beacons.ids, what="the deletion")

    n = len(a.service.catalogue.landmarks("paper"))
    a.service.catalogue.replace_landmarks("paper", [LandmarkRecord(id=1, x=1.0, y=1.0)])
    wait_for(lambda: len(b.session_map("rb").landmarks.ids) == 1, what="the new landmarks")
    assert n > 1
    # a, the writer, ignored its own four announcements
    wait_for(lambda: a.events.counts.own == 4, what="a's own announcements")
    assert a.events.counts.applied == 0 and b.events.counts.published == 0


def test_a_map_deleted_on_a_is_deleted_on_b(pair: Pair) -> None:
    a, b = pair.a, pair.b
    start_robot(b, "rb")
    assert b.service.catalogue.map_for("rb") == "paper"
    # a has no robot on it: a plain delete succeeds there; b handles it as a forced one
    a.service.catalogue.delete_map("paper")
    wait_for(lambda: b.service.registry.session("rb").unbound is not None, what="rb unbound")
    assert "paper" in (b.service.registry.session("rb").unbound or "")
    assert "paper" not in b.service.catalogue.known_maps()
    # (counted once the re-read returns, a moment after its effects show)
    wait_for(lambda: b.events.counts.deleted == 1, what=lambda: f"counted: {b.events.counts}")
    # created again on a: a robot bound to it on b sees the new map, not the old model
    a.service.catalogue.create_map(MapRecord(id="paper", name="again", room=(0, 0, 10, 10)))
    b.service.set_robot_map("rb", "paper")
    assert b.session_map("rb").revision == pair.store.revision("paper")
    assert len(b.session_map("rb").beacons.ids) == 0


def test_forged_announcements_do_no_harm(pair: Pair) -> None:
    b = pair.b
    start_robot(b, "rb")
    held = b.session_map("rb")
    c = b.events.counts
    wait_for(lambda: c.resyncs == 1, what="the resync at the start")
    before = c.as_dict()
    forge(pair.hub_bus, "paper", 2**62)  # bogus revision: b asks the store, which disagrees
    wait_for(lambda: c.current == before["current"] + 1, what="the bogus revision")
    forge(pair.hub_bus, "paper", 0, kind="map_deleted")  # the map is still stored
    wait_for(lambda: c.current == before["current"] + 2, what="the bogus deletion")
    forge(pair.hub_bus, "nosuchmap", 10**9)  # not used here: not even a store query
    wait_for(lambda: c.unused == before["unused"] + 1, what="the unknown map")
    assert b.events.counts.applied == 0 and b.events.counts.deleted == 0
    assert b.session_map("rb") is held and b.service.registry.session("rb").unbound is None
    assert "paper" in b.service.catalogue.known_maps()


def test_stale_other_cluster_and_malformed_announcements_are_ignored(
    pair: Pair, caplog: pytest.LogCaptureFixture
) -> None:
    b, hub = pair.b, pair.hub_bus
    start_robot(b, "rb")
    held = b.session_map("rb")
    forge(hub, "paper", held.revision)  # what b already has
    wait_for(lambda: b.events.counts.stale == 1, what="the stale announcement")
    forge(hub, "paper", 2**62, cluster="c2")  # another cluster's key: never reaches b
    key = KEYS.cluster_map_events(CLUSTER)
    msg = MapChanged(cluster="c2", origin="x", map_id="paper", revision=9, kind="map_created", t=0)
    hub.publish(key, encode_map_changed(msg))  # on b's key, naming another cluster
    with caplog.at_level(logging.WARNING, logger="beaconloc.map_events"):
        for payload in (
            b"\xff\x00garbage",
            encode_map_changed(
                MapChanged(
                    cluster=CLUSTER, origin="x", map_id="a/b", revision=1, kind="map_created", t=0
                )
            ),
            encode_map_changed(
                MapChanged(
                    cluster=CLUSTER,
                    origin="x",
                    map_id="paper",
                    revision=-1,
                    kind="map_created",
                    t=0,
                )
            ),
            encode_map_changed(
                MapChanged(
                    cluster=CLUSTER, origin="x", map_id="paper", revision=1, kind="drop_table", t=0
                )
            ),
            b"\x80" * 5000,
        ):
            hub.publish(key, payload)
    assert b.events.counts.malformed == 5
    assert b.events.counts.other_cluster == 1
    said = [r.getMessage() for r in caplog.records]
    assert len([m for m in said if m.startswith("instance b: malformed map announcement")]) == 1
    assert b.events.counts.malformed == pair.a.events.counts.malformed == 5  # counted always
    assert b.events.counts.received == 7  # the stale one, the other-cluster one, five bad
    b.service.wait_idle()
    assert b.session_map("rb") is held and b.events.counts.applied == 0
    # and b keeps applying good ones
    pair.a.service.catalogue.create_beacon("paper", beacon("new2"))
    wait_for(lambda: "new2" in b.session_map("rb").beacons.ids, what="a good one after")


def test_a_missed_announcement_is_caught_up_by_the_periodic_resync(
    tmp_path: Path, world: Scenario
) -> None:
    with make_pair(tmp_path, world, resync_s=0.2) as pair:
        b = pair.b
        start_robot(b, "rb")
        pair.store.create_beacon("paper", beacon("quiet"))  # behind everyone's back
        wait_for(lambda: "quiet" in b.session_map("rb").beacons.ids, what="the resync")
        assert b.events.counts.resyncs >= 2 and b.events.counts.received == 0


def test_the_periodic_resync_runs_while_announcements_keep_arriving(
    tmp_path: Path, world: Scenario
) -> None:
    """A steady stream of announcements (each re-read queues the next one before b's
    thread looks again, so something is always pending) must not starve the resync."""
    with make_pair(tmp_path, world, resync_s=0.1) as pair:
        b, hub = pair.b, pair.hub_bus
        start_robot(b, "rb")
        c = b.events.counts
        wait_for(lambda: c.resyncs == 1, what="the resync at the start")
        streaming = threading.Event()
        streaming.set()

        def next_announcement(map_id: str, outcome: str) -> None:
            if streaming.is_set():  # a deletion is always re-read: never skipped as stale
                forge(hub, "elsewhere", 1, kind="map_deleted")

        b.events.on_reload = next_announcement
        forge(hub, "elsewhere", 1, kind="map_deleted")
        wait_for(lambda: c.received >= 3, what="the stream of announcements")
        pair.store.create_beacon("paper", beacon("quiet"))  # behind everyone's back
        try:
            wait_for(lambda: c.resyncs >= 3, what=lambda: f"resyncs during the stream: {c}")
            wait_for(lambda: "quiet" in b.session_map("rb").beacons.ids, what="the resync")
        finally:
            streaming.clear()


def test_a_model_rebuilt_for_a_reader_does_not_hide_a_change_from_the_filters(
    pair: Pair,
) -> None:
    b = pair.b
    start_robot(b, "rb")
    pair.store.create_beacon("paper", beacon("seen_by_viewer"))  # announced late, below
    rev = pair.store.revision("paper")
    assert b.service.map_model("paper").revision == rev  # the viewer's read rebuilds it
    assert "seen_by_viewer" not in b.session_map("rb").beacons.ids  # nobody pushed it
    forge(pair.hub_bus, "paper", rev)
    wait_for(lambda: "seen_by_viewer" in b.session_map("rb").beacons.ids, what="the push")
    # (the re-check may come a moment later when the start's resync checked the map just
    # before: MIN_RECHECK_S)
    wait_for(lambda: b.events.counts.applied == 1, what=lambda: f"applied: {b.events.counts}")
    assert b.events.counts.stale == 0


def test_a_member_appearing_triggers_a_resync(pair: Pair) -> None:
    b = pair.b
    start_robot(b, "rb")
    wait_for(lambda: b.events.counts.resyncs == 1, what="the resync at the start")
    pair.store.create_beacon("paper", beacon("while_away"))  # missed meanwhile
    token = pair.hub_bus.liveliness_token(KEYS.cluster_member(CLUSTER, "c"))
    try:
        wait_for(lambda: "while_away" in b.session_map("rb").beacons.ids, what="the resync")
        assert b.events.counts.resyncs == 2
    finally:
        token.close()


def test_a_burst_of_writes_ends_at_the_last_revision_on_b(pair: Pair) -> None:
    a, b = pair.a, pair.b
    start_robot(b, "rb")
    for i in range(20):
        a.service.catalogue.create_beacon("paper", beacon(f"burst{i}", 1.0 + 0.1 * i, 2.0))
    last = pair.store.revision("paper")
    wait_for(lambda: b.session_map("rb").revision == last, what="the last revision on b")
    assert len(b.session_map("rb").beacons.ids) == 6 + 20
    c = b.events.counts
    wait_for(lambda: c.received == 20, what="every announcement")
    # the announcements are re-checked (at most once per MIN_RECHECK_S per map): applied,
    # or found current when the start's resync, run late on a loaded machine, had already
    # read the last revision (applied 0, current 1 in a fresh-clone CI run)
    wait_for(lambda: c.applied + c.current >= 1, what=lambda: f"a re-check: {c}")
    # queued ones coalesce per map and those behind what b holds are skipped: at most
    # one re-read per announcement (plus the start's resync), never more
    assert c.applied + c.current <= 20 + c.resyncs and c.errors == 0


def test_the_write_hook_sees_every_catalogue_write_with_its_revision(pair: Pair) -> None:
    cat, store = pair.a.service.catalogue, pair.store
    seen: list[tuple[str, int, str]] = []
    remove = cat.add_write_hook(lambda m, r, k: seen.append((m, r, k)))

    def failing(m: str, r: int, k: str) -> None:
        raise RuntimeError("a broken hook")

    cat.add_write_hook(failing)  # logged; the write stands and the other hooks still run
    cat.create_map(MapRecord(id="m2", name="two"))
    r_created = store.revision("m2")
    cat.create_beacon("m2", beacon("x1"))
    r_beacon = store.revision("m2")
    cat.update_beacon("m2", "x1", radius=2.0)
    r_updated = store.revision("m2")
    cat.replace_landmarks("m2", [LandmarkRecord(id=3, x=0.0, y=0.0)])
    r_lm = store.revision("m2")
    cat.delete_beacon("m2", "x1")
    r_deleted = store.revision("m2")
    assert cat.ensure_map("m3", "three") is False and cat.ensure_map("m3", "three") is True
    r_m3 = store.revision("m3")
    cat.delete_map("m2")
    assert seen == [
        ("m2", r_created, "map_created"),
        ("m2", r_beacon, "beacon_created"),
        ("m2", r_updated, "beacon_updated"),
        ("m2", r_lm, "landmarks_replaced"),
        ("m2", r_deleted, "beacon_deleted"),
        ("m3", r_m3, "map_created"),
        ("m2", 0, "map_deleted"),
    ]
    assert r_created < r_beacon < r_updated < r_lm < r_deleted
    remove()
    cat.delete_map("m3")
    assert len(seen) == 7


def test_queued_announcements_coalesce_per_map_and_overflow_asks_for_a_resync(
    pair: Pair, monkeypatch: pytest.MonkeyPatch
) -> None:
    import server.bus.map_events as map_events

    b, hub = pair.b, pair.hub_bus
    start_robot(b, "rb")
    c = b.events.counts
    wait_for(lambda: c.resyncs == 1, what="the resync at the start")
    monkeypatch.setattr(map_events, "MAX_PENDING", 2)
    entered, gate = threading.Event(), threading.Event()

    def hold(map_id: str, outcome: str) -> None:
        entered.set()
        gate.wait(WAIT_S)

    b.events.on_reload = hold
    forge(hub, "first", 1)  # b's thread re-reads it, then waits in the listener
    assert entered.wait(WAIT_S)
    before = c.as_dict()
    for rev in (10**6, 10**6 + 2, 10**6 + 1):
        forge(hub, "paper", rev)  # one queued entry
    forge(hub, "other1", 5)  # the second
    forge(hub, "other2", 5)  # over MAX_PENDING: dropped, a resync asked for instead
    assert c.dropped == before["dropped"] + 1
    gate.set()
    # paper re-read once for three announcements (and not again for the resync, which
    # finds it queued already); other1 not used here
    wait_for(
        lambda: (c.current, c.unused) == (before["current"] + 1, before["unused"] + 1),
        what="the queued re-reads",
    )
    assert c.resyncs == before["resyncs"] + 1 and c.applied == before["applied"]
