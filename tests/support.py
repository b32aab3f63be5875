"""Helpers shared by the service tests (tests/test_service.py) and the reliability tests:
a seeded world's map in a real SQLite store, and polling for a condition."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

from server.protocol.scenario import Scenario
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore


def wait_for(cond: Callable[[], bool], timeout: float = 10.0, what: str = "condition") -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.005)
    raise AssertionError(f"{what}: not reached in {timeout} s")


def make_store(path: Path, world: Scenario, *, beacons: bool = True) -> SqliteStore:
    """Map ``paper`` of ``world``'s landmarks and (unless ``beacons`` is False) its IR
    beacons, in a SQLite file at ``path``."""
    store = SqliteStore(path)
    store.create_map(MapRecord(id="paper", name="paper world", room=world.room))
    lm = world.landmarks
    store.replace_landmarks(
        "paper",
        [
            LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]))
            for i, p in zip(lm.ids, lm.xyz, strict=True)
        ],
    )
    if beacons:
        b = world.beacons
        for bid, xy, r in zip(b.ids, b.xy, b.radius, strict=True):
            store.create_beacon(
                "paper",
                BeaconRecord(id=bid, x=float(xy[0]), y=float(xy[1]), radius=float(r), kind="ir"),
            )
    return store
