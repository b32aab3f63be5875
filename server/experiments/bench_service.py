"""``beaconloc bench service``: sensor→pose latency, drops and CPU of the whole stack.

Every process runs on this machine and talks over loopback: a Zenoh router, the server
(with its REST API), and one process simulating N robots at a given rate. This command
subscribes to every robot's ``landmarks`` and ``pose`` keys through the router and
measures, for each observation frame, the time from seeing the robot's landmark message
to seeing the server's pose for the same robot and robot time ``t``. A frame of the
measured window whose pose never arrives counts as dropped. CPU is read from /proc.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np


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

    @property
    def meets_target(self) -> bool:
        return self.p99_ms <= 20.0 and self.dropped_pct <= 0.1


def _cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def run_one(
    n_robots: int,
    *,
    rate_hz: float,
    particles: int,
    duration: float,
    warmup: float,
    workers: int,
    tmp: Path,
) -> Result:
    from server.bus.base import Sample
    from server.bus.zenoh_bus import ZenohBus
    from server.demo import register_world
    from server.experiments.stack import LocalStack
    from server.protocol.keys import Keys
    from server.protocol.messages import LandmarkObservations, PoseReport, decode

    keys = Keys()
    stack = LocalStack(
        tmp, extra_env={"BEACONLOC_PARTICLES": str(particles), "BEACONLOC_WORKERS": str(workers)}
    )
    seen_obs: dict[tuple[str, float], float] = {}
    seen_pose: dict[tuple[str, float], float] = {}
    lock = threading.Lock()
    measuring = threading.Event()

    def on_obs(sample: Sample) -> None:
        now = time.perf_counter()
        if measuring.is_set():
            m = decode(LandmarkObservations, sample.payload)
            with lock:
                seen_obs[(m.robot_id, round(m.t, 6))] = now

    def on_pose(sample: Sample) -> None:
        now = time.perf_counter()
        m = decode(PoseReport, sample.payload)
        with lock:
            seen_pose[(m.robot_id, round(m.t, 6))] = now

    bus = None
    try:
        stack.start_router()
        stack.start_server()
        register_world(stack.api, 20, 6)
        bus = ZenohBus.open(connect=[stack.endpoint])
        subs = [
            bus.subscribe(keys.all_robots("landmarks"), on_obs),
            bus.subscribe(keys.all_robots("pose"), on_pose),
        ]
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
        time.sleep(warmup)
        pids = {name: p.pid for name, p in stack.procs.items()}
        cpu0 = {name: _cpu_seconds(pid) for name, pid in pids.items()}
        w0 = time.monotonic()
        measuring.set()
        time.sleep(duration)
        measuring.clear()
        wall = time.monotonic() - w0
        cpu = {n: 100.0 * (_cpu_seconds(pid) - cpu0[n]) / wall for n, pid in pids.items()}
        time.sleep(1.0)  # let the last poses arrive
        for s in subs:
            s.close()
    finally:
        if bus is not None:
            bus.close()
        stack.close()
    with lock:
        latencies = np.array(
            [seen_pose[k] - t for k, t in seen_obs.items() if k in seen_pose], dtype=float
        )
        frames = len(seen_obs)
    answered = len(latencies)
    if answered == 0:
        latencies = np.array([np.inf])
    return Result(
        robots=n_robots,
        rate_hz=rate_hz,
        particles=particles,
        frames=frames,
        poses=answered,
        dropped_pct=100.0 * (frames - answered) / max(frames, 1),
        p50_ms=float(np.percentile(latencies, 50) * 1e3),
        p99_ms=float(np.percentile(latencies, 99) * 1e3),
        max_ms=float(latencies.max() * 1e3),
        cpu_pct=cpu,
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, nargs="+", default=[10, 50, 100], help="robot counts")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second per robot")
    p.add_argument("--particles", type=int, default=1000, help="particles per robot")
    p.add_argument("--duration", type=float, default=30.0, help="measured seconds per count")
    p.add_argument("--warmup", type=float, default=5.0, help="seconds before measuring")
    p.add_argument("--workers", type=int, default=1, help="server filter worker threads")


def run(args: argparse.Namespace) -> int:
    if min(args.robots) < 1 or args.rate <= 0 or args.duration <= 0 or args.particles < 10:
        print("error: --robots ≥ 1, --rate > 0, --duration > 0, --particles ≥ 10", file=sys.stderr)
        return 2
    print(
        f"bench service: {args.rate:g} Hz per robot, {args.particles} particles, "
        f"{args.duration:g} s measured after {args.warmup:g} s, {args.workers} worker(s); "
        "target p99 ≤ 20 ms and ≤ 0.1% dropped"
    )
    print(
        "| robots | frames | p50 ms | p99 ms | max ms | dropped "
        "| CPU % server / router / robots | target |"
    )
    print("|---|---|---|---|---|---|---|---|")
    best = None
    with tempfile.TemporaryDirectory(prefix="beaconloc-bench-") as tmp:
        for n in args.robots:
            r = run_one(
                n,
                rate_hz=args.rate,
                particles=args.particles,
                duration=args.duration,
                warmup=args.warmup,
                workers=args.workers,
                tmp=Path(tmp) / f"n{n}",
            )
            cpu = " / ".join(f"{r.cpu_pct.get(k, 0.0):.0f}" for k in ("server", "router", "robots"))
            print(
                f"| {n} | {r.frames} | {r.p50_ms:.1f} | {r.p99_ms:.1f} | {r.max_ms:.1f} | "
                f"{r.dropped_pct:.2f}% | {cpu} | {'met' if r.meets_target else 'missed'} |",
                flush=True,
            )
            if r.meets_target:
                best = n
    print(f"largest robot count meeting the target: {best if best is not None else 'none'}")
    return 0
