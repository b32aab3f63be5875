"""``beaconloc bench worker``: the service's CPU per robot-frame on its worker, batched and
unbatched, in one run, without the bus.

R robots (each its own seeded run of the paper world, 20 landmarks and 6 IR beacons, on one
map) send odometry, landmarks and beacons for every step as MessagePack payloads. Two
services with identical seeds take them on their worker's code path, called in this thread:
decode and checks (:mod:`server.service.ingest`), the session's ordering, the filter and the
snapshot, and the pose report each snapshot becomes on the bus (``encode(pose_report(...))``).
One service steps each frame as it is ready (``batch_window_ms`` 0); the other steps the
frames of ``--per-batch`` robots in one batch (what the worker's window would gather). The
figure is the process CPU time per robot-frame, medians over steps, the two services
alternating step by step; the process is pinned to one core. The bus, its threads and the
router are left out (``bench service`` measures the whole stack).

``--decode``: instead, the decoding alone of one frame's three messages, µs per frame.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from beaconloc.bench.common import pin_one_core
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.bridge import pose_report
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    encode,
    f64,
    i64,
)
from server.protocol.scenario import Scenario
from server.protocol.topics import decode_inbound
from server.service.service import LocalizationService, ServiceConfig
from server.service.workers import Payload
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore


def step_payloads(world: Scenario, robot_id: str, k: int) -> list[tuple[str, bytes]]:
    """Robot ``robot_id``'s odometry, landmarks and beacons of ``world``'s step ``k``."""
    t = 1000.0 + k * world.dt
    dx, dy, dth = world.odometry[k]
    o, d = world.observations, world.detections
    sel = o.step == k
    ids = [str(b) for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
    return [
        ("odom", encode(Odometry(robot_id=robot_id, seq=k, t=t, dx=dx, dy=dy, dtheta=dth))),
        (
            "landmarks",
            encode(
                LandmarkObservations(
                    robot_id=robot_id,
                    seq=k,
                    t=t,
                    ids=i64(o.landmark_id[sel]),
                    ranges=f64(o.range[sel]),
                    bearings=f64(o.bearing[sel]),
                )
            ),
        ),
        (
            "beacons",
            encode(
                BeaconObservations(
                    robot_id=robot_id, seq=k, t=t, ids=ids, rssi=f64([np.nan] * len(ids))
                )
            ),
        ),
    ]


def _store(path: Path, world: Scenario) -> SqliteStore:
    store = SqliteStore(path)
    store.create_map(MapRecord(id="paper", name="paper world", room=world.room))
    store.replace_landmarks(
        "paper",
        [
            LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]))
            for i, p in zip(world.landmarks.ids, world.landmarks.xyz, strict=True)
        ],
    )
    b = world.beacons
    for bid, xy, r in zip(b.ids, b.xy, b.radius, strict=True):
        store.create_beacon(
            "paper",
            BeaconRecord(id=bid, x=float(xy[0]), y=float(xy[1]), radius=float(r), kind="ir"),
        )
    return store


class _Path:
    """One service and its worker, fed in this thread."""

    def __init__(self, tmp: Path, world: Scenario, particles: int, batched: bool) -> None:
        self.store = _store(tmp / ("batched.db" if batched else "alone.db"), world)
        cfg = ServiceConfig(
            n_particles=particles,
            seed=7,
            default_map="paper",
            batch_window_ms=600_000.0 if batched else 0.0,  # flushed by hand, below
            hold_s=600.0,
        )
        self.service = LocalizationService(self.store, cfg, clock=lambda: 5000.0)
        self.reports: list[bytes] = []
        self.service.add_listener(lambda s: self.reports.append(encode(pose_report(s))))
        self.worker = self.service._workers[0]

    def feed(self, payloads: list[tuple[str, str, bytes]], per_batch: int) -> None:
        """Handle one step's payloads (robot, topic, bytes), robot after robot; batched, the
        batch is stepped after every ``per_batch`` robots and at the end."""
        handle, batch = self.worker._handle, self.worker.batch
        robots = 0
        last = None
        for rid, topic, payload in payloads:
            if batch is not None and rid != last:
                if robots and robots % per_batch == 0:
                    batch.flush()
                robots += 1
                last = rid
            handle(Payload(rid, topic, payload, 5000.0))
        if batch is not None:
            batch.flush()
        self.reports.clear()

    def close(self) -> None:
        self.store.close()


def time_worker(
    n_robots: int, per_batch: int, particles: int, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """CPU ms per robot-frame of each step, unbatched and batched."""
    warm = 5
    cfg = SimConfig(n_landmarks=20, n_beacons=6, n_steps=steps + warm)
    worlds = [simulate(cfg, 100 + i) for i in range(n_robots)]
    rids = [f"r{i:03d}" for i in range(n_robots)]
    t_alone: list[float] = []
    t_batch: list[float] = []
    with tempfile.TemporaryDirectory(prefix="beaconloc-bench-worker-") as tmp:
        paths = [_Path(Path(tmp), worlds[0], particles, b) for b in (False, True)]
        try:
            for k in range(steps + warm):
                step = [
                    (rid, topic, p)
                    for rid, w in zip(rids, worlds, strict=True)
                    for topic, p in step_payloads(w, rid, k)
                ]
                for path, out in zip(paths, (t_alone, t_batch), strict=True):
                    t0 = time.process_time()
                    path.feed(step, per_batch)
                    if k >= warm:
                        out.append((time.process_time() - t0) * 1e3 / n_robots)
        finally:
            for path in paths:
                path.close()
    return np.array(t_alone), np.array(t_batch)


def time_decode(n_frames: int) -> float:
    """µs to decode and check one frame's three messages (median over ``n_frames``)."""
    world = simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=n_frames), 5)
    frames = [step_payloads(world, "r1", k) for k in range(n_frames)]
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for f in frames:
            for topic, payload in f:
                decode_inbound(topic, payload)
        times.append((time.perf_counter() - t0) * 1e6 / n_frames)
    return float(np.median(times))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, default=64, help="robots sending every step")
    p.add_argument("--per-batch", type=int, nargs="+", default=[4, 16, 64], help="robots per batch")
    p.add_argument("--particles", type=int, default=1000)
    p.add_argument("--steps", type=int, default=30, help="timed steps")
    p.add_argument("--decode", action="store_true", help="only the decoding of a frame")


def run(args: argparse.Namespace) -> int:
    if args.robots < 1 or min(args.per_batch) < 1 or args.steps < 1 or args.particles < 10:
        print("error: --robots, --per-batch, --steps ≥ 1, --particles ≥ 10", file=sys.stderr)
        return 2
    pinned = pin_one_core()
    if args.decode:
        us = time_decode(max(args.steps, 200))
        print(f"bench worker --decode: {us:.1f} µs per frame (odom, landmarks, beacons), {pinned}")
        return 0
    print(
        f"bench worker: {args.robots} robots, {args.particles} particles, CPU ms per "
        f"robot-frame on the worker path (median of {args.steps} steps), {pinned}"
    )
    print("| robots per batch | unbatched ms | batched ms | batched / unbatched |")
    print("|---|---|---|---|")
    for k in args.per_batch:
        a, b = time_worker(args.robots, k, args.particles, args.steps)
        ma, mb = float(np.median(a)), float(np.median(b))
        print(f"| {k} | {ma:.3f} | {mb:.3f} | {mb / ma:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(run(parser.parse_args()))
