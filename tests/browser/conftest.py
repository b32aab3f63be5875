"""An in-process world for the viewer's browser tests: a real service over SQLite, an
in-memory bus with the real bridge, and simulated robots publishing on it.

``LiveWorld`` is the demo in one process: the paper's world (20 landmarks, six IR beacons,
one radio beacon), robots r1..rN from :class:`clients.sim.live.LiveRobot` publishing
odometry, landmarks, beacons and truth on the bus as ``beaconloc robots`` does, obeying
kidnap commands, and the viewer subscribed to that bus.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from clients.sim.config import SimConfig
from clients.sim.live import LiveRobot
from clients.sim.world import beacon_layout, landmark_layout
from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.core.localizer import Strategy
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Message,
    Odometry,
    RobotCommand,
    Truth,
    decode,
    encode,
    encoding_of,
    f64,
    i64,
)
from server.service.service import LocalizationService, ServiceConfig
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.support import wait_for
from web.viewer import Viewer, ViewerConfig

MAP_ID = "paper-world"
KEYS = Keys()
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def paper_world(service: LocalizationService, *, radio_beacon: bool = True) -> SimConfig:
    """Create the paper's map and beacons in ``service`` (the store); return the config."""
    cfg = SimConfig(n_landmarks=20, n_beacons=6)
    lm = landmark_layout(cfg)
    landmarks = [
        LandmarkRecord(id=int(i), x=float(p[0]), y=float(p[1]), z=float(p[2]))
        for i, p in zip(lm.ids, lm.xyz, strict=True)
    ]
    service.create_map(
        MapRecord(id=MAP_ID, name="The paper's world", room=cfg.room), landmarks=landmarks
    )
    b = beacon_layout(cfg)
    for bid, xy, r, kind in zip(b.ids, b.xy, b.radius, b.kind, strict=True):
        service.create_beacon(
            MAP_ID,
            BeaconRecord(id=bid, x=float(xy[0]), y=float(xy[1]), z=2.4, radius=float(r), kind=kind),
        )
    if radio_beacon:
        service.create_beacon(
            MAP_ID, BeaconRecord(id="radio-1", x=8.0, y=10.5, z=2.6, radius=2.0, kind="radio")
        )
    return cfg


class SimRobots:
    """Robots r1..rN stepping in a thread and publishing on ``bus`` (like ``beaconloc
    robots``: robot i starts ``spread``·i steps into the loop); kidnap commands are obeyed."""

    def __init__(
        self, bus: InMemoryBus, config: SimConfig, count: int, *, hz: float, spread: int = 37
    ) -> None:
        self.bus = bus
        self.robots = {f"r{i + 1}": LiveRobot(config, 7 + i) for i in range(count)}
        for i, robot in enumerate(self.robots.values()):
            for _ in range(spread * i):
                robot.step()
        self.dt = config.dt
        self.period = 1.0 / hz
        self.t0 = time.time()
        self.k = 0
        self.seq: dict[str, int] = {}
        self.commands: list[RobotCommand] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._decl = bus.subscribe(KEYS.all_robots("cmd"), self._on_cmd)
        self._thread = threading.Thread(target=self._run, name="sim-robots", daemon=True)

    def _on_cmd(self, sample) -> None:  # type: ignore[no-untyped-def]
        cmd = decode(RobotCommand, sample.payload)
        with self._lock:
            self.commands.append(cmd)
            robot = self.robots.get(cmd.robot_id)
            if robot is not None and cmd.kind == "kidnap":
                robot.kidnap(None)

    def _put(self, rid: str, topic: str, msg: Message) -> None:
        self.bus.publish(KEYS.robot(rid, topic), encode(msg), encoding=encoding_of(type(msg)))

    def _next(self, rid: str, topic: str) -> int:
        key = f"{rid}/{topic}"
        seq = self.seq.get(key, 0)
        self.seq[key] = seq + 1
        return seq

    def step(self) -> None:
        t = self.t0 + self.k * self.dt
        self.k += 1
        for rid, robot in self.robots.items():
            with self._lock:
                s = robot.step()
            dx, dy, dth = (float(v) for v in s.odometry)
            self._put(
                rid,
                "odom",
                Odometry(robot_id=rid, seq=self._next(rid, "odom"), t=t, dx=dx, dy=dy, dtheta=dth),
            )
            self._put(
                rid,
                "landmarks",
                LandmarkObservations(
                    robot_id=rid,
                    seq=self._next(rid, "landmarks"),
                    t=t,
                    ids=i64(s.landmark_ids),
                    ranges=f64(s.ranges),
                    bearings=f64(s.bearings),
                ),
            )
            self._put(
                rid,
                "beacons",
                BeaconObservations(
                    robot_id=rid,
                    seq=self._next(rid, "beacons"),
                    t=t,
                    ids=list(s.beacon_ids),
                    rssi=f64(s.rssi),
                ),
            )
            x, y, th = (float(v) for v in s.true_pose)
            self._put(
                rid,
                "truth",
                Truth(robot_id=rid, seq=self._next(rid, "truth"), t=t, x=x, y=y, theta=th),
            )

    def blind_frame(self, rid: str) -> None:
        """One more frame of ``rid`` in which it neither moves nor sees anything (empty
        landmark and beacon readings): the filter's next estimate keeps its cloud's spread."""
        t = self.t0 + self.k * self.dt
        self.k += 1
        z = Odometry(robot_id=rid, seq=self._next(rid, "odom"), t=t, dx=0.0, dy=0.0, dtheta=0.0)
        self._put(rid, "odom", z)
        empty = LandmarkObservations(
            robot_id=rid,
            seq=self._next(rid, "landmarks"),
            t=t,
            ids=i64([]),
            ranges=f64([]),
            bearings=f64([]),
        )
        self._put(rid, "landmarks", empty)
        none = BeaconObservations(
            robot_id=rid, seq=self._next(rid, "beacons"), t=t, ids=[], rssi=f64([])
        )
        self._put(rid, "beacons", none)

    def _run(self) -> None:
        while not self._stop.is_set():
            t0 = time.perf_counter()
            self.step()
            self._stop.wait(max(0.0, self.period - (time.perf_counter() - t0)))

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=60.0)
        self._decl.close()


class LiveWorld:
    """Service + in-memory bus + bridge + viewer (+ robots once :meth:`run_robots`)."""

    def __init__(
        self,
        tmp: Path,
        *,
        particles: int = 1000,
        strategy: Strategy = "full",
        render_hz: float = 10.0,
        api_token: str | None = None,
    ) -> None:
        self.store = SqliteStore(tmp / "viewer.sqlite")
        self.service = LocalizationService(
            self.store,
            ServiceConfig(
                strategy=strategy, n_particles=particles, default_map=MAP_ID, seed=7, workers=2
            ),
        )
        self.service.start()
        self.config = paper_world(self.service)
        self.bus = InMemoryBus()
        self.bridge = BusBridge(self.bus, self.service, keys=KEYS, instance="test-server")
        self.viewer = Viewer(
            self.service, ViewerConfig(port=0, render_hz=render_hz), api_token=api_token
        )
        self.viewer.start()
        self.viewer.connect_bus(self.bus.peer(), KEYS)
        self.robots: SimRobots | None = None

    def run_robots(
        self, count: int = 3, *, hz: float = 25.0, spread: int = 37, warmup_steps: int = 0
    ) -> SimRobots:
        robots = self.robots = SimRobots(self.bus.peer(), self.config, count, hz=hz, spread=spread)
        for _ in range(warmup_steps):
            robots.step()
        robots.start()
        return robots

    def wait_robots(self, ids: list[str]) -> None:
        wait_for(
            lambda: all(self.viewer.history.latest(r) is not None for r in ids),
            what=f"snapshots of {ids}",
        )

    def close(self) -> None:
        if self.robots is not None:
            self.robots.stop()
        self.viewer.stop()
        self.bridge.close()
        self.service.stop()
        self.bus.close()
        self.store.close()


@pytest.fixture
def world(tmp_path: Path) -> Iterator[LiveWorld]:
    w = LiveWorld(tmp_path)
    try:
        yield w
    finally:
        w.close()
