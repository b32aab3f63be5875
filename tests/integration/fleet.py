"""Two-shard fleets as real processes (router, two servers, the robots' simulator) and a
recorder of every robot's poses and truth from the bus: the failover test and its
measurement (``python -m tests.integration.fleet``) share them."""

from __future__ import annotations

import itertools
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from beaconloc.demo import register_world
from beaconloc.http_client import http
from beaconloc.stack import LocalStack, free_port
from server.bus.base import Sample
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, Truth, decode, f64_array
from server.protocol.rendezvous import owner
from tests.support import CLUSTER_KEY

KEYS = Keys()


@dataclass(frozen=True)
class Pose:
    received: float  # time.monotonic() at reception
    shard: str
    epoch: int
    t: float
    xy: np.ndarray


class FleetRecorder:
    """Every robot's pose reports and truths on ``bus`` (close it before the bus)."""

    def __init__(self, bus: ZenohBus) -> None:
        self.poses: dict[str, list[Pose]] = {}
        self.truths: dict[str, dict[float, np.ndarray]] = {}
        self._lock = threading.Lock()
        self._subs = [
            bus.subscribe(KEYS.all_robots("pose"), self._on_pose),
            bus.subscribe(KEYS.all_robots("truth"), self._on_truth),
        ]

    def _on_pose(self, s: Sample) -> None:
        m = decode(PoseReport, s.payload)
        p = Pose(time.monotonic(), m.shard, m.epoch, round(m.t, 6), f64_array("mean", m.mean)[:2])
        with self._lock:
            self.poses.setdefault(m.robot_id, []).append(p)

    def _on_truth(self, s: Sample) -> None:
        m = decode(Truth, s.payload)
        with self._lock:
            self.truths.setdefault(m.robot_id, {})[round(m.t, 6)] = np.array([m.x, m.y])

    def of(self, robot_id: str) -> list[Pose]:
        with self._lock:
            return list(self.poses.get(robot_id, ()))

    def error(self, robot_id: str, p: Pose) -> float | None:
        with self._lock:
            truth = self.truths.get(robot_id, {}).get(p.t)
        return None if truth is None else float(np.hypot(*(p.xy - truth)))

    def close(self) -> None:
        for s in self._subs:
            s.close()


def shard_names(robots: list[str], at_least: int) -> tuple[str, str]:
    """Two instance names that each own ``at_least`` of ``robots`` (deterministic)."""
    for i in itertools.count(1):
        a, b = f"s{i}a", f"s{i}b"
        n = sum(owner(r, [a, b]) == a for r in robots)
        if at_least <= n <= len(robots) - at_least:
            return a, b
    raise AssertionError("unreachable")


def seed_db(path: Path, n_landmarks: int = 20, n_beacons: int = 6) -> None:
    """The map :func:`beaconloc.demo.register_world` creates, written straight into the
    SQLite file at ``path`` before its server starts: an instance that joins a cluster
    must have the maps already (as with a shared store), or the robots it gains cannot
    start from their published poses."""
    from beaconloc.demo import MAP_ID
    from clients.sim.config import SimConfig
    from clients.sim.world import beacon_layout, landmark_layout
    from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
    from server.store.sqlite import SqliteStore

    cfg = SimConfig(n_landmarks=n_landmarks, n_beacons=n_beacons)
    lm = landmark_layout(cfg)
    b = beacon_layout(cfg)
    store = SqliteStore(path)
    try:
        store.create_map(
            MapRecord(id=MAP_ID, name="The paper's world", room=tuple(cfg.room)),  # type: ignore[arg-type]
            [
                LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]), z=float(p[2]))
                for i, p in zip(lm.ids, lm.xyz, strict=True)
            ],
        )
        for bid, xy, r, kind in zip(b.ids, b.xy, b.radius, b.kind, strict=True):
            store.create_beacon(
                MAP_ID,
                BeaconRecord(id=bid, x=float(xy[0]), y=float(xy[1]), radius=float(r), kind=kind),
            )
    finally:
        store.close()


class TwoShards:
    """A router, two servers (each its own SQLite file and REST port, one cluster) and
    the robots ``r1..rN`` of one simulator process, all on ``stack``."""

    def __init__(
        self,
        stack: LocalStack,
        n_robots: int,
        rate: float = 2.0,
        subscriptions: str = "wildcard",
        cluster_key: str | None = CLUSTER_KEY,
        trusted_bus: bool = False,
    ) -> None:
        self.stack = stack
        self.cluster_key = cluster_key
        self.trusted_bus = trusted_bus
        self.subscriptions = subscriptions
        self.robots = [f"r{i}" for i in range(1, n_robots + 1)]
        self.names = shard_names(self.robots, max(1, n_robots // 3))
        self.ports = {name: free_port() for name in self.names}
        self.rate = rate

    def api(self, name: str) -> str:
        return f"http://127.0.0.1:{self.ports[name]}/api/v1"

    def owned_by(self, name: str) -> list[str]:
        return [r for r in self.robots if owner(r, self.names) == name]

    def start_server(self, name: str) -> None:
        s = self.stack
        s.extra_env.update(
            {
                "BEACONLOC_INSTANCE": name,
                "BEACONLOC_HTTP_PORT": str(self.ports[name]),
                "BEACONLOC_DB_PATH": str(s.tmp / f"{name}.db"),
                "BEACONLOC_VIEWER": "false",
                "BEACONLOC_SHARD_SUBSCRIPTIONS": self.subscriptions,
                "BEACONLOC_CLUSTER_KEY": self.cluster_key or "",
                "BEACONLOC_TRUSTED_BUS": "1" if self.trusted_bus else "0",
            }
        )
        seed_db(s.tmp / f"{name}.db")
        s.start(name, "server")
        base = f"http://127.0.0.1:{self.ports[name]}"
        end = time.monotonic() + 60
        while time.monotonic() < end:
            if s.procs[name].poll() is not None:
                raise RuntimeError(f"server {name} exited: {s.log(name)}")
            try:
                if http("GET", f"{base}/readyz", timeout=1.0)[0] == 200:
                    register_world(self.api(name), 20, 6)
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server {name} not ready: {s.log(name)}")

    def start(self, servers: tuple[str, ...] | None = None) -> None:
        """The router, the ``servers`` (default both), then the robots."""
        self.stack.start_router()
        for name in self.names if servers is None else servers:
            self.start_server(name)
        count = str(len(self.robots))
        rate = str(self.rate)
        self.stack.start(
            "robots", "robots", "--count", count, "--connect", self.stack.endpoint, "--rate", rate
        )

    def kill(self, name: str) -> None:
        self.stack.stop(name, sig=signal.SIGKILL)


def p95(values: list[float]) -> float:
    return float(np.percentile(values, 95)) if values else float("nan")


def measure_once(
    tmp: Path, n_robots: int, subscriptions: str = "wildcard", rate: float = 2.0
) -> tuple[int, float, float, float]:  # pragma: no cover
    """One failover: ``(robots moved, seconds from kill -9 until every moved robot has a
    pose from the survivor, p95 error (m) over the 10 s of robot time before the kill,
    the same over the 10 s after)``."""
    stack = LocalStack(tmp)
    fleet = TwoShards(stack, n_robots, rate=rate, subscriptions=subscriptions)
    bus: ZenohBus | None = None
    try:
        fleet.start()
        bus = ZenohBus.open(connect=[stack.endpoint])
        rec = FleetRecorder(bus)
        survivor, victim = fleet.names
        moved = fleet.owned_by(victim)
        while not all(len(rec.of(r)) >= 400 for r in fleet.robots):  # converged
            time.sleep(0.2)
        kill_t = time.monotonic()
        last_t = {r: rec.of(r)[-1].t for r in fleet.robots}
        fleet.kill(victim)

        def back(r: str) -> Pose | None:
            return next((p for p in rec.of(r) if p.received > kill_t and p.shard == survivor), None)

        while not all(back(r) for r in moved):
            time.sleep(0.01)
        gap = max(p.received for r in moved if (p := back(r)) is not None) - kill_t
        time.sleep(10.0 / fleet.rate + 1)
        before: list[float] = []
        after: list[float] = []
        for r in fleet.robots:
            for p in rec.of(r):
                e = rec.error(r, p)
                if e is None:
                    continue
                if last_t[r] - 10 <= p.t <= last_t[r]:
                    before.append(e)
                elif last_t[r] < p.t <= last_t[r] + 10:
                    after.append(e)
        rec.close()
        return len(moved), gap, p95(before), p95(after)
    finally:
        if bus is not None:
            bus.close()
        stack.close()


def measure(
    n_robots: int = 6, runs: int = 3, subscriptions: str = "wildcard", rate: float = 2.0
) -> None:  # pragma: no cover - a manual tool
    """Print :func:`measure_once` of ``runs`` runs and the median time to poses again
    (``python -m tests.integration.fleet N RUNS [wildcard|per_robot] [RATE]``; the servers
    take ``BEACONLOC_PARTICLES`` and the other settings from the environment)."""
    import tempfile

    gaps = []
    for run in range(runs):
        with tempfile.TemporaryDirectory() as tmp:
            moved, gap, before, after = measure_once(Path(tmp), n_robots, subscriptions, rate)
        gaps.append(gap)
        print(
            f"run {run}: {moved} of {n_robots} robots moved; poses again after "
            f"{gap * 1000:.0f} ms; p95 error before {before:.3f} m, after {after:.3f} m",
            flush=True,
        )
    print(f"median time to poses again: {np.median(gaps) * 1000:.0f} ms", flush=True)


if __name__ == "__main__":  # pragma: no cover
    import sys

    a = sys.argv[1:]
    measure(
        int(a[0]) if a else 6,
        int(a[1]) if len(a) > 1 else 3,
        a[2] if len(a) > 2 else "wildcard",
        float(a[3]) if len(a) > 3 else 2.0,
    )
