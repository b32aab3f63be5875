"""Helpers shared by the service tests (tests/test_service.py) and the reliability tests:
a seeded world's map in a real SQLite store, and polling for a condition (the one
``wait_for`` of the suite, with a timeout generous enough for a busy machine); and where
the real-data tests find UTIAS MRCLAM dataset 6 (:data:`MRCLAM_DIR`, :data:`needs_mrclam`)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import pytest

from server.protocol.scenario import Scenario
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore

WAIT_S = 60.0
"""The longest a test waits for a condition: an upper bound for a loaded machine (a
condition normally holds within milliseconds), never a speed a test measures."""

T = TypeVar("T")


def wait_for(
    cond: Callable[[], T],
    timeout: float = WAIT_S,
    what: str | Callable[[], str] = "condition",
    *,
    every: float = 0.02,
    retry: tuple[type[Exception], ...] = (),
) -> T:
    """Poll ``cond`` every ``every`` s until it returns something truthy, and return that.
    An exception of a ``retry`` type counts as not yet (a server restarting, say).
    AssertionError naming ``what`` (a callable: called then, for the state at the time)
    and ``cond``'s last value after ``timeout`` s."""
    end = time.monotonic() + timeout
    while True:
        last: object
        try:
            value = cond()
        except retry as err:
            last = err
        else:
            if value:
                return value
            last = value
        if time.monotonic() >= end:
            said = what() if callable(what) else what
            raise AssertionError(f"{said}: not reached in {timeout:g} s (last: {last!r})")
        time.sleep(every)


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


def _mrclam_dir() -> Path:
    """BEACONLOC_MRCLAM_DIR, else ``shared/datasets/mrclam/MRCLAM_Dataset6`` beside the
    repository (``parents[2]`` of this file in a checkout at /work/main; one level up in a
    worktree)."""
    if "BEACONLOC_MRCLAM_DIR" in os.environ:
        return Path(os.environ["BEACONLOC_MRCLAM_DIR"])
    here = Path(__file__).resolve()
    candidates = [
        p / "shared" / "datasets" / "mrclam" / "MRCLAM_Dataset6" for p in here.parents[2:4]
    ]
    return next((c for c in candidates if c.is_dir()), candidates[0])


MRCLAM_DIR = _mrclam_dir()
"""UTIAS MRCLAM dataset 6 (real recorded robots), for the tests that read it."""
needs_mrclam = pytest.mark.skipif(
    not (MRCLAM_DIR / "Barcodes.dat").is_file(),
    reason=f"MRCLAM dataset 6 not found at {MRCLAM_DIR} (set BEACONLOC_MRCLAM_DIR)",
)


def _intel_log() -> Path:
    """BEACONLOC_INTEL_LOG, else ``shared/datasets/carmen/intel/intel-corrected.log.gz``
    beside the repository (as :func:`_mrclam_dir` looks for MRCLAM)."""
    if "BEACONLOC_INTEL_LOG" in os.environ:
        return Path(os.environ["BEACONLOC_INTEL_LOG"])
    here = Path(__file__).resolve()
    tail = Path("shared", "datasets", "carmen", "intel", "intel-corrected.log.gz")
    candidates = [p / tail for p in here.parents[2:4]]
    return next((c for c in candidates if c.is_file()), candidates[0])


INTEL_LOG = _intel_log()
"""The Intel Research Lab CARMEN log (corrected poses, 910 scans), for the tests that read it."""
needs_intel = pytest.mark.skipif(
    not INTEL_LOG.is_file(),
    reason=f"the Intel CARMEN log is not at {INTEL_LOG} (set BEACONLOC_INTEL_LOG)",
)


CLUSTER_KEY = "test-cluster-key-not-a-secret-0001"
"""The cluster key of the tests' multi-instance clusters (BEACONLOC_CLUSTER_KEY)."""
