"""``beaconloc bench pf``: particle-filter step time against the particle count.

The filter tracks a robot moving through a field of landmarks with five in view, so every
step does the full work (motion sampling, weighting, resampling when the ESS asks for it,
estimate). The process is pinned to one core. Figures are medians over the timed steps.

With ``--baseline REV`` the same table is measured on this tree and on revision REV,
interleaved over ``--rounds`` runs of each (:mod:`beaconloc.bench.compare`).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from beaconloc.bench import compare
from beaconloc.bench.common import pin_one_core
from server.core.landmark_model import RangeBearingSensor, measure
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.motion import motion_model


def time_steps(n_particles: int, strategy: str, steps: int, seed: int = 0) -> np.ndarray:
    """Per-step wall times (ms) of ``steps`` filter steps with 5 landmarks in view."""
    rng = np.random.default_rng(seed)
    sensor = RangeBearingSensor()
    # Five landmarks ahead of the robot, within range and field of view.
    landmarks = LandmarkMap.from_arrays(
        np.arange(5), np.array([[3.0, 0.5], [4.0, -1.0], [5.0, 1.5], [2.5, -0.8], [3.5, 2.0]])
    )
    beacons = BeaconMap.from_arrays(("b0",), np.array([[0.0, 0.0]]), np.array([1.0]), ("ir",))
    cfg = config_for_strategy(strategy, n_particles)  # type: ignore[arg-type]
    cfg = replace(cfg, kld=None)  # a fixed particle count: that is what is measured
    loc = Localizer(cfg, landmarks=landmarks, beacons=beacons, room=(-2, -3, 8, 3), rng=rng)
    truth = np.array([0.0, 0.0, 0.0])
    start = np.column_stack(
        [
            rng.normal(0, 0.02, n_particles),
            rng.normal(0, 0.02, n_particles),
            rng.normal(0, 0.01, n_particles),
        ]
    )
    loc.reset(start)
    u = np.array([0.0, 0.0, 0.0])
    detected = BeaconReadings(detected=np.array([True]), rssi=np.array([np.nan]))
    idx = np.arange(5)
    times = np.empty(steps)
    for k in range(steps):
        # Jitter in place: the robot wiggles, the landmarks stay in view.
        u = np.array([0.002 * np.sin(k), 0.0, 0.01 * np.cos(k)])
        truth = motion_model(truth, u)
        z = measure(truth, landmarks.xy) + rng.normal(
            0, [sensor.sigma_range, sensor.sigma_bearing], (5, 2)
        )
        readings = LandmarkReadings(index=idx, z=z)
        t0 = time.perf_counter()
        loc.step(u, readings, detected)
        times[k] = (time.perf_counter() - t0) * 1e3
    return times


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--particles", type=int, nargs="+", default=[1000, 2000, 10_000, 100_000, 1_000_000]
    )
    p.add_argument(
        "--strategies", nargs="+", default=["paper", "full"], choices=["none", "paper", "full"]
    )
    p.add_argument("--steps", type=int, default=0, help="timed steps per size (default: by size)")
    compare.add_arguments(p)


def baseline_argv(args: argparse.Namespace) -> list[str]:
    """The command line of one run under ``--baseline``: options every revision takes."""
    return [
        "bench",
        "pf",
        "--particles",
        *(str(n) for n in args.particles),
        "--strategies",
        *args.strategies,
        "--steps",
        str(args.steps),
    ]


def run(args: argparse.Namespace) -> int:
    if min(args.particles) < 1 or args.steps < 0:
        print("error: --particles must be ≥ 1 and --steps ≥ 0", file=sys.stderr)
        return 2
    if args.baseline is not None:
        return compare.run(args, baseline_argv(args))
    pinned = pin_one_core()
    print(f"bench pf: 5 landmarks in view, median of timed steps, {pinned}")
    header = "| particles | " + " | ".join(f"{s} ms/step (median)" for s in args.strategies) + " |"
    print(header)
    print("|" + "---|" * (1 + len(args.strategies)))
    for n in args.particles:
        steps = args.steps or max(5, min(400, int(2e6 // n)))
        cells = []
        for s in args.strategies:
            t = time_steps(n, s, steps + 3)[3:]  # first steps warm caches
            cells.append(f"{np.median(t):.3f}")
        print(f"| {n:,} | " + " | ".join(cells) + " |")
    return 0
