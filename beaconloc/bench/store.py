"""``beaconloc bench store``: replacing and deleting a big map while another map is read.

Each run makes a fresh SQLite file (WAL, ``synchronous=FULL``, as the server runs it) with
map ``other`` (1,000 landmarks) and map ``big`` (``--landmarks``, 100,000 by default, each
with a 128-byte descriptor, named by a ``--name-bytes`` long string: 10 MB reproduces the
map that once held the store for minutes). Then, while a reader thread reads ``other``
(all its landmarks) and pings the store every ``--read-pause-ms``, the run replaces
``big``'s landmarks (a new set of the same size) and then deletes ``big``. Reported: the
replace time (the whole call, and the part spent validating the records before the
store's transaction), the delete time, and the worst latency of a read of ``other``
during them. Medians over ``--runs``.
"""

from __future__ import annotations

import argparse
import os
import sqlite3
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from server.store.base import LandmarkRecord, MapRecord, check_landmark_batch
from server.store.sqlite import SqliteStore


def _landmarks(n: int, rng: np.random.Generator, shift: float = 0.0) -> list[LandmarkRecord]:
    xy = rng.uniform(0.0, 50.0, (n, 2)) + shift
    desc = rng.integers(0, 256, (n, 128), dtype=np.uint8)
    return [
        LandmarkRecord(
            id=i,
            x=float(xy[i, 0]),
            y=float(xy[i, 1]),
            z=1.0,
            cov=(0.01, 0.0, 0.0, 0.01),
            observations=3,
            descriptor=desc[i].tobytes(),
        )
        for i in range(n)
    ]


class _Reader(threading.Thread):
    """Reads map ``other`` and pings in a loop; keeps the latencies of reads that overlap
    a window opened by :meth:`watch` and closed by :meth:`unwatch`."""

    def __init__(self, store: SqliteStore, pause_s: float) -> None:
        super().__init__(daemon=True)
        self.store = store
        self.pause_s = pause_s
        self.stop = threading.Event()
        self.watching = False
        self.latencies: list[float] = []

    def run(self) -> None:
        while not self.stop.is_set():
            watched = self.watching
            t0 = time.perf_counter()
            n = len(self.store.get_landmarks("other"))
            ok = self.store.ping()
            dt = time.perf_counter() - t0
            if n != 1000 or not ok:
                raise RuntimeError(f"reader saw {n} landmarks, ping {ok}")
            if watched or self.watching:
                self.latencies.append(dt)
            self.stop.wait(self.pause_s)


def one_run(
    path: Path, n: int, name_bytes: int, seed: int, pause_s: float = 0.01
) -> tuple[float, float, float, float, int]:
    """(replace s, of which validation s, delete s, worst read s, reads during them)."""
    rng = np.random.default_rng(seed)
    store = SqliteStore(path, owner="bench")
    try:
        store.create_map(MapRecord(id="other", name="other"), _landmarks(1000, rng))
        store.create_map(MapRecord(id="big", name="big"), _landmarks(n, rng))
        if name_bytes > 0:  # as an older version, without today's 200-character bound, stored it
            raw = sqlite3.connect(path)
            try:
                with raw:
                    raw.execute("UPDATE maps SET name = ? WHERE id = 'big'", ("n" * name_bytes,))
            finally:
                raw.close()
        new = _landmarks(n, rng, shift=0.5)
        t0 = time.perf_counter()
        check_landmark_batch(new)
        validate = time.perf_counter() - t0
        reader = _Reader(store, pause_s)
        reader.start()
        reader.watching = True
        t0 = time.perf_counter()
        store.replace_landmarks("big", new)
        replace = time.perf_counter() - t0
        t0 = time.perf_counter()
        store.delete_map("big")
        delete = time.perf_counter() - t0
        reader.watching = False
        reader.stop.set()
        reader.join(timeout=60)
        lat = reader.latencies
        return replace, validate, delete, max(lat) if lat else float("nan"), len(lat)
    finally:
        store.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--landmarks", type=int, default=100_000, help="landmarks of the big map")
    p.add_argument(
        "--name-bytes", type=int, default=200, help="length of the big map's name (10000000: 10 MB)"
    )
    p.add_argument("--runs", type=int, default=3, help="runs (fresh file each); medians")
    p.add_argument(
        "--read-pause-ms", type=float, default=10.0, help="the reader's pause between reads"
    )
    p.add_argument("--dir", type=Path, default=None, help="folder of the files (default: tmp)")


def run(args: argparse.Namespace) -> int:
    if args.landmarks < 1 or args.runs < 1 or args.name_bytes < 1:
        print("error: --landmarks, --runs and --name-bytes must be ≥ 1", file=sys.stderr)
        return 2
    rows = []
    with tempfile.TemporaryDirectory(dir=args.dir) as tmp:
        for k in range(args.runs):
            path = Path(tmp) / f"bench-{k}.db"
            rows.append(one_run(path, args.landmarks, args.name_bytes, k, args.read_pause_ms / 1e3))
            for suffix in ("", "-wal", "-shm", ".lock"):
                with_suffix = Path(f"{path}{suffix}")
                if with_suffix.exists():
                    os.remove(with_suffix)
    a = np.array([r[:4] for r in rows])
    reads = [r[4] for r in rows]
    med = np.median(a, axis=0)
    print(
        f"bench store: {args.landmarks:,} landmarks (128-byte descriptors), name of "
        f"{args.name_bytes:,} bytes, {args.runs} runs, medians; reads of a 1,000-landmark "
        f"map + ping every {args.read_pause_ms:g} ms meanwhile"
    )
    print("| replace s (whole call) | of which validation s | delete s | worst read ms | reads |")
    print("|---|---|---|---|---|")
    print(
        f"| {med[0]:.3f} | {med[1]:.3f} | {med[2]:.3f} | {med[3] * 1e3:.1f} "
        f"| {int(np.median(reads))} |"
    )
    print(f"worst read over all runs: {np.nanmax(a[:, 3]) * 1e3:.1f} ms")
    return 0
