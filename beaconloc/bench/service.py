"""``beaconloc bench service``: sensor→pose latency, drops and CPU of the whole stack.

Every process runs on this machine and talks over loopback: a Zenoh router, the server
(with its REST API), and one process simulating N robots at a given rate. This command
subscribes to every robot's ``landmarks`` and ``pose`` keys through the router and
measures, for each observation frame, the time from seeing the robot's landmark message
to seeing the server's pose for the same robot and robot time ``t`` (:class:`LatencyProbe`,
shared with ``bench soak``). A frame of the measured window whose pose never arrives counts
as dropped. CPU is read from /proc.

``--shards K``: K server instances of one cluster share the robots (each its own SQLite
file and REST port, no viewer); the table then gives each shard's CPU, its share of the
poses (from the reports' ``shard`` field) and its CPU per robot-frame.

With ``--baseline REV`` the same table is measured on this tree and on revision REV,
interleaved over ``--rounds`` runs of each (:mod:`beaconloc.bench.compare`); a row is a
robot count and a batch window, and the figures compared are its numeric cells.
"""

from __future__ import annotations

import argparse
import secrets
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from beaconloc.bench import compare
from beaconloc.bench.common import cpu_seconds
from beaconloc.stack import LocalStack
from server.bus.base import Sample
from server.core.types import FloatArray
from server.protocol.messages import LandmarkObservations, PoseReport, decode


@dataclass
class Result:
    robots: int
    rate_hz: float
    particles: int
    frames: int
    poses: int
    dropped_pct: float
    p50_ms: float
    p99_ms: float
    max_ms: float
    cpu_pct: dict[str, float]
    poses_by_shard: dict[str, int] | None = None
    wall_s: float = 0.0

    @property
    def meets_target(self) -> bool:
        return self.p99_ms <= 20.0 and self.dropped_pct <= 0.1


class LatencyProbe:
    """Subscribes to every robot's ``landmarks`` and ``pose`` through the router and pairs
    them by (robot, robot time): the sensor→pose latency of each frame seen while
    :attr:`measuring` is set. A pose may be seen before its landmark message (this
    process's own callbacks lag on a loaded machine); it is kept, counted as answered and
    left out of the latencies (:attr:`Pairs.pose_first`)."""

    def __init__(self, endpoint: str) -> None:
        from server.bus.zenoh_bus import ZenohBus
        from server.protocol.keys import Keys

        keys = Keys()
        self.measuring = threading.Event()
        self._obs: dict[tuple[str, float], float] = {}
        self._pose: dict[tuple[str, float], float] = {}
        self.by_shard: dict[str, int] = {}
        """Poses seen while measuring, by the reports' ``shard``."""
        self._lock = threading.Lock()
        self._bus = ZenohBus.open(connect=[endpoint])
        self._subs = [
            self._bus.subscribe(keys.all_robots("landmarks"), self._on_obs),
            self._bus.subscribe(keys.all_robots("pose"), self._on_pose),
        ]

    def _on_obs(self, sample: Sample) -> None:
        now = time.perf_counter()
        if self.measuring.is_set():
            m = decode(LandmarkObservations, sample.payload)
            with self._lock:
                self._obs[(m.robot_id, round(m.t, 6))] = now

    def _on_pose(self, sample: Sample) -> None:
        now = time.perf_counter()
        m = decode(PoseReport, sample.payload)
        key = (m.robot_id, round(m.t, 6))
        with self._lock:
            if self.measuring.is_set() or key in self._obs:
                self._pose.setdefault(key, now)
            if self.measuring.is_set():
                self.by_shard[m.shard] = self.by_shard.get(m.shard, 0) + 1

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
        self._bus.close()

    def pairs(self) -> Pairs:
        """The frames seen so far, in the order their landmark messages were seen."""
        with self._lock:
            ordered = sorted(self._obs.items(), key=lambda kv: kv[1])
            answered = [(self._pose[k] - t, t) for k, t in ordered if k in self._pose]
        lat = np.array([a for a, _ in answered], dtype=float)
        seen = np.array([t for _, t in answered], dtype=float)
        first = lat < 0
        return Pairs(
            frames=len(ordered),
            answered=len(answered),
            latency_s=lat[~first],
            seen_at=seen[~first],
            pose_first=int(first.sum()),
        )


@dataclass
class Pairs:
    """What a :class:`LatencyProbe` saw: ``frames`` landmark messages, ``answered`` of
    them with a pose; ``latency_s`` and ``seen_at`` (perf_counter) of the answered ones
    whose pose came after them, oldest first; ``pose_first`` of those whose came before."""

    frames: int
    answered: int
    latency_s: FloatArray
    seen_at: FloatArray
    pose_first: int

    @property
    def dropped_pct(self) -> float:
        return 100.0 * (self.frames - self.answered) / max(self.frames, 1)

    def percentiles_ms(self) -> tuple[float, float, float]:
        """(p50, p99, max) in ms; infinite when no frame was answered."""
        lat = self.latency_s if self.latency_s.size else np.array([np.inf])
        return (
            float(np.percentile(lat, 50) * 1e3),
            float(np.percentile(lat, 99) * 1e3),
            float(lat.max() * 1e3),
        )


def start_server_and_robots(stack: LocalStack, n_robots: int, rate_hz: float) -> None:
    """The server with the paper world (20 landmarks, 6 beacons) and one process
    simulating ``n_robots`` robots at ``rate_hz`` frames per second each (the router is
    up already, so that a :class:`LatencyProbe` can subscribe before the first frame)."""
    from beaconloc.demo import register_world

    stack.start_server()
    register_world(stack.api, 20, 6)
    rate = rate_hz / 10.0  # the simulated robots step at 10 Hz in robot time
    stack.start(
        "robots",
        "robots",
        "--count",
        str(n_robots),
        "--connect",
        stack.endpoint,
        "--rate",
        str(rate),
    )


def shard_names(k: int) -> list[str]:
    """The instance names of ``k`` shards (one: the usual single server, "server")."""
    return ["server"] if k == 1 else [f"shard{i}" for i in range(1, k + 1)]


def start_shards(stack: LocalStack, k: int) -> None:
    """Start ``k`` server instances of one cluster on ``stack`` (``k`` = 1: the usual
    server), each with the paper world registered."""
    from beaconloc.demo import register_world
    from beaconloc.http_client import http
    from beaconloc.stack import free_port

    if k == 1:
        stack.start_server()
        register_world(stack.api, 20, 6)
        return
    key = secrets.token_urlsafe(32)  # the shards' cluster key, fresh for the run
    for name in shard_names(k):
        port = free_port()
        stack.extra_env.update(
            {
                "BEACONLOC_CLUSTER_KEY": key,
                "BEACONLOC_INSTANCE": name,
                "BEACONLOC_HTTP_PORT": str(port),
                "BEACONLOC_DB_PATH": str(stack.tmp / f"{name}.db"),
                "BEACONLOC_VIEWER": "false",
            }
        )
        stack.start(name, "server")
        base = f"http://127.0.0.1:{port}"
        end = time.monotonic() + 60
        while True:
            try:
                if http("GET", f"{base}/readyz", timeout=1.0)[0] == 200:
                    break
            except OSError:
                pass
            if time.monotonic() > end or stack.procs[name].poll() is not None:
                raise RuntimeError(f"{name} not ready: {stack.log(name)}")
            time.sleep(0.2)
        register_world(f"{base}/api/v1", 20, 6)


def run_one(
    n_robots: int,
    *,
    rate_hz: float,
    particles: int,
    duration: float,
    warmup: float,
    workers: int,
    tmp: Path,
    shards: int = 1,
    batch_window_ms: float = 0.0,
) -> Result:
    env = {
        "BEACONLOC_PARTICLES": str(particles),
        "BEACONLOC_WORKERS": str(workers),
        "BEACONLOC_BATCH_WINDOW_MS": str(batch_window_ms),
    }
    if shards == 1:
        env["BEACONLOC_INSTANCE"] = "server"  # the shard name its poses carry
    stack = LocalStack(tmp, extra_env=env)
    probe = None
    try:
        stack.start_router()
        probe = LatencyProbe(stack.endpoint)
        if shards == 1:
            start_server_and_robots(stack, n_robots, rate_hz)
        else:
            start_shards(stack, shards)
            stack.start(
                "robots", "robots", "--count", str(n_robots), "--connect", stack.endpoint,
                "--rate", str(rate_hz / 10.0),
            )  # fmt: skip
        time.sleep(warmup)
        pids = {name: p.pid for name, p in stack.procs.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        w0 = time.monotonic()
        probe.measuring.set()
        time.sleep(duration)
        probe.measuring.clear()
        wall = time.monotonic() - w0
        cpu = {n: 100.0 * (cpu_seconds(pid) - cpu0[n]) / wall for n, pid in pids.items()}
        time.sleep(1.0)  # let the last poses arrive
        seen = probe.pairs()
        by_shard = dict(probe.by_shard)
    finally:
        if probe is not None:
            probe.close()
        stack.close()
    p50, p99, worst = seen.percentiles_ms()
    return Result(
        robots=n_robots,
        rate_hz=rate_hz,
        particles=particles,
        frames=seen.frames,
        poses=seen.answered,
        dropped_pct=seen.dropped_pct,
        p50_ms=p50,
        p99_ms=p99,
        max_ms=worst,
        cpu_pct=cpu,
        poses_by_shard=by_shard,
        wall_s=wall,
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, nargs="+", default=[10, 50, 100], help="robot counts")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second per robot")
    p.add_argument("--particles", type=int, default=1000, help="particles per robot")
    p.add_argument("--duration", type=float, default=30.0, help="measured seconds per count")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring")
    p.add_argument("--workers", type=int, default=1, help="server filter worker threads")
    p.add_argument(
        "--shards", type=int, default=1, help="server instances sharing the robots (one cluster)"
    )
    p.add_argument(
        "--batch-window-ms",
        type=float,
        nargs="+",
        default=[0.0],
        help="the servers' batch_window_ms: frames ready within it are stepped in one call "
        "(0: unbatched); several: each robot count is run with each, in this order, and the "
        "capacity and CPU per robot-frame of each window are compared in one table",
    )
    compare.add_arguments(p)


def baseline_argv(args: argparse.Namespace) -> list[str]:
    """The command line of one run under ``--baseline``: options every revision takes."""
    return [
        "bench",
        "service",
        "--robots",
        *(str(n) for n in args.robots),
        "--rate",
        f"{args.rate:g}",
        "--particles",
        str(args.particles),
        "--duration",
        f"{args.duration:g}",
        "--warmup",
        f"{args.warmup:g}",
        "--workers",
        str(args.workers),
        "--shards",
        str(args.shards),
        "--batch-window-ms",
        *(f"{w:g}" for w in args.batch_window_ms),
    ]


def run(args: argparse.Namespace) -> int:
    if min(args.robots) < 1 or args.rate <= 0 or args.duration <= 0 or args.particles < 10:
        print("error: --robots ≥ 1, --rate > 0, --duration > 0, --particles ≥ 10", file=sys.stderr)
        return 2
    if args.shards < 1 or min(args.batch_window_ms) < 0:
        print("error: --shards ≥ 1, --batch-window-ms ≥ 0", file=sys.stderr)
        return 2
    if args.baseline is not None:
        return compare.run(args, baseline_argv(args), key_columns=2)
    names = shard_names(args.shards)
    windows = list(args.batch_window_ms)
    print(
        f"bench service: {args.rate:g} Hz per robot, {args.particles} particles, "
        f"{args.duration:g} s measured after {args.warmup:g} s, {args.workers} worker(s), "
        f"{args.shards} shard(s), batch window {' / '.join(f'{w:g}' for w in windows)} ms; "
        "target p99 ≤ 20 ms and ≤ 0.1% dropped"
    )
    servers = " / ".join(names)
    print(
        "| robots | window ms | frames | p50 ms | p99 ms | max ms | dropped "
        f"| CPU % {servers} / router / robots | poses by shard | CPU ms per robot-frame "
        "by shard | target |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    best: dict[float, int | None] = {w: None for w in windows}
    per_frame: dict[float, list[float]] = {w: [] for w in windows}
    with tempfile.TemporaryDirectory(prefix="beaconloc-bench-") as tmp:
        for n in args.robots:
            for w in windows:
                r = run_one(
                    n,
                    rate_hz=args.rate,
                    particles=args.particles,
                    duration=args.duration,
                    warmup=args.warmup,
                    workers=args.workers,
                    tmp=Path(tmp) / f"n{n}-w{w:g}",
                    shards=args.shards,
                    batch_window_ms=w,
                )
                cpu = " / ".join(
                    f"{r.cpu_pct.get(k, 0.0):.0f}" for k in (*names, "router", "robots")
                )
                by_shard = r.poses_by_shard or {}
                poses = " / ".join(str(by_shard.get(k, 0)) for k in names)
                frame_ms = [_cpu_ms_per_frame(r, k) for k in names]
                print(
                    f"| {n} | {w:g} | {r.frames} | {r.p50_ms:.1f} | {r.p99_ms:.1f} | "
                    f"{r.max_ms:.1f} | {r.dropped_pct:.2f}% | {cpu} | {poses} | "
                    f"{' / '.join('-' if f is None else f'{f:.2f}' for f in frame_ms)} | "
                    f"{'met' if r.meets_target else 'missed'} |",
                    flush=True,
                )
                if r.meets_target:
                    best[w] = n
                if args.shards == 1 and frame_ms[0] is not None:
                    per_frame[w].append(frame_ms[0])
    for w in windows:
        print(f"window {w:g} ms: largest robot count meeting the target: {best[w] or 'none'}")
    if len(windows) > 1 and args.shards == 1 and all(per_frame[w] for w in windows):
        first = windows[0]
        for w in windows[1:]:
            ratios = [b / a for a, b in zip(per_frame[first], per_frame[w], strict=True)]
            print(
                f"server CPU per robot-frame, window {w:g} / window {first:g} ms, per robot "
                f"count: {' '.join(f'{x:.2f}' for x in ratios)}"
            )
    return 0


def _cpu_ms_per_frame(r: Result, name: str) -> float | None:
    """A shard's CPU (ms) per pose it published while measuring (a single server's
    reports carry the shard name "server"); None without a pose."""
    poses = (r.poses_by_shard or {}).get(name, 0)
    if not poses:
        return None
    return r.cpu_pct.get(name, 0.0) / 100.0 * r.wall_s * 1000.0 / poses
