"""The parts behind the service facade: the map catalogue's rules and reads, relocalize
seeding, the worker pool's typed items and the metrics dataclass."""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from server.core.particles import gaussian_poses, uniform_in_disc, uniform_in_polygon
from server.core.seeding import Disc, Polygon, PoseGaussian, seed_poses
from server.service.metrics import ServiceMetrics
from server.service.relocalize import relocalize_region
from server.service.service import LocalizationService, ServiceConfig
from server.service.workers import Call, Payload, Stop, Worker, WorkerPool
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord, NotFound
from server.store.sqlite import SqliteStore


def _old_draw(mode: str, n: int, rng: np.random.Generator, **kw: object) -> np.ndarray | None:
    """What LocalizationService.relocalize drew before seed_poses (copied as it was)."""
    headings = np.pi - 2.0 * np.pi * rng.random(n)
    if mode == "global":
        return None
    if mode == "circle":
        xy = uniform_in_disc(np.asarray(kw["center"], dtype=float), kw["radius"], n, rng)  # type: ignore[arg-type]
        return np.column_stack([xy, headings])
    if mode == "polygon":
        xy = uniform_in_polygon(np.asarray(kw["polygon"], dtype=float), n, rng)
        return np.column_stack([xy, headings])
    return gaussian_poses(np.asarray(kw["pose"]), np.asarray(kw["cov"]), n, rng)


@pytest.mark.parametrize(
    ("mode", "kw"),
    [
        ("global", {}),
        ("circle", {"center": (2.0, 3.0), "radius": 1.5}),
        ("polygon", {"polygon": [(1.0, 1.0), (4.0, 1.0), (4.0, 3.0), (1.0, 3.0)]}),
        ("pose", {"pose": (2.0, 2.0, 0.3), "cov": [[0.1, 0, 0], [0, 0.2, 0], [0, 0, 0.05]]}),
    ],
)
def test_seed_poses_draws_bit_for_bit_what_relocalize_drew(mode: str, kw: dict) -> None:
    region = relocalize_region(mode, (0.0, 0.0, 10.0, 10.0), **kw)  # type: ignore[arg-type]
    a, b = np.random.default_rng(7), np.random.default_rng(7)
    new = seed_poses(region, 300, a)
    old = _old_draw(mode, 300, b, **kw)
    if old is None:
        assert new is None
    else:
        assert new is not None and np.array_equal(new, old)
    assert a.random() == b.random()  # the stream goes on from the same place


def test_relocalize_region_types_and_refusals() -> None:
    assert isinstance(relocalize_region("circle", None, center=(0, 0), radius=1), Disc)
    square = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)]
    assert isinstance(relocalize_region("polygon", None, polygon=square), Polygon)
    pose = relocalize_region("pose", None, pose=(0, 0, 0), cov=np.eye(3).tolist())
    assert isinstance(pose, PoseGaussian)
    assert relocalize_region("global", None) is None
    with pytest.raises(ValueError, match="radius: does not belong"):
        relocalize_region("global", None, radius=1.0)
    with pytest.raises(ValueError, match="circle"):
        relocalize_region("circle", (0.0, 0.0, 1.0, 1.0), center=(50.0, 50.0), radius=1.0)


def test_the_worker_pool_takes_typed_items() -> None:
    seen: list[Payload] = []
    from server.service.workers import WorkerHooks, WorkerTiming

    hooks = WorkerHooks(
        process=lambda w, item: seen.append(item),
        applied=lambda snaps, t0: None,
        forget=lambda rid: None,
        clock=lambda: 0.0,
    )
    pool = WorkerPool(2, hooks, WorkerTiming(hold_s=0.01, offline_after_s=5, forget_after_s=60))
    pool.start()
    try:
        pool.put(Payload("r1", "odom", b"x", 1.0))
        worker = pool.of("r1")
        assert pool.call("r1", lambda w: w is worker)
        assert seen == [Payload("r1", "odom", b"x", 1.0)]
        fut: Future[object] = Future()
        worker.inbox.put(Call(lambda w: 1 / 0, fut))
        with pytest.raises(ZeroDivisionError):
            fut.result(timeout=5)
        pool.on_every(lambda w: None, wait=True)
    finally:
        pool.stop()
    assert not any(w.is_alive() for w in pool.workers)
    assert isinstance(Stop(), Stop) and all(isinstance(w, Worker) for w in pool.workers)


@pytest.fixture
def service(tmp_path: Path) -> LocalizationService:
    return LocalizationService(SqliteStore(tmp_path / "m.db"), ServiceConfig())


def test_the_catalogue_default_map_rule(tmp_path: Path, service: LocalizationService) -> None:
    cat = service.catalogue
    assert cat.default_map() is None and cat.only_map() is None
    cat.create_map(MapRecord(id="a", name="a"))
    assert cat.default_map() == cat.only_map() == "a"
    cat.create_map(MapRecord(id="b", name="b"))
    assert cat.default_map() is None and cat.only_map() is None  # two maps: no default
    assert cat.map_for("r1") is None
    cat.assign("r1", "b")
    assert cat.map_for("r1") == "b"
    configured = LocalizationService(service.store, ServiceConfig(default_map="a")).catalogue
    assert configured.configured_default == configured.default_map() == "a"
    cat.delete_map("b")
    assert cat.map_for("r1") == "a"  # the assignment went with the map; "a" is the only one


def test_the_catalogue_reads(service: LocalizationService) -> None:
    cat = service.catalogue
    cat.create_map(
        MapRecord(id="m", name="m", room=(0.0, 0.0, 10.0, 10.0)),
        [LandmarkRecord(id=1, x=1.0, y=2.0), LandmarkRecord(id=2, x=3.0, y=4.0)],
    )
    first = cat.revision("m")
    cat.create_beacon("m", BeaconRecord(id="b1", x=1.0, y=1.0, radius=2.0, kind="ir"))
    assert cat.revision("m") > first
    assert cat.map_ids() == ["m"] and cat.count_maps() == 1
    assert [lm.id for lm in cat.landmarks("m")] == [1, 2]
    assert [b.id for b in cat.beacons("m", limit=100_000)] == ["b1"]
    assert cat.beacon("m", "b1").x == 1.0
    info = cat.info(cat.get_map("m"))
    assert (info.landmark_count, info.beacon_count, info.revision) == (2, 1, cat.revision("m"))
    assert "b1" in cat.map_model("m").beacons.ids
    assert cat.ping()
    with pytest.raises(NotFound):
        cat.beacons("nope")
    assert cat.map_users("m") == ([], [])


def test_metrics_is_a_dataclass_of_copies(service: LocalizationService) -> None:
    m = service.metrics()
    assert isinstance(m, ServiceMetrics)
    assert {f.name for f in fields(m)} >= {"messages_received", "queue_depth", "session_counters"}
    m.messages_received["odom"] = 99
    assert service.metrics().messages_received["odom"] == 0
