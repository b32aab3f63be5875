"""``beaconloc bench batch``: CPU time per robot-frame, K robots stepped one by one against
the same K robots in one batched call (:func:`server.core.batch.step_batch`), in one run.

Each robot has its own map (a field of landmarks and one beacon, placed at random), its
own seed and its own frames: a robot wiggling in place with 3 to 7 landmarks in view, so
every step does the full work (motion, weighting, resampling when the ESS asks, estimate)
and the readings of a batch are padded. Both paths step identical copies of the robots on
identical frames (and give identical results). A frame's time is the process CPU time of
stepping all K robots once, divided by K; the figures are the medians over the timed
frames, taken over ``--repeats`` rounds that alternate the two paths. The process is pinned
to one core.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

from beaconloc.experiments.bench import _pin_one_core
from server.core.batch import step_batch
from server.core.landmark_model import RangeBearingSensor, measure
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.motion import motion_model

Frame = tuple[np.ndarray, LandmarkReadings, BeaconReadings]


def make_robot(
    i: int, n_particles: int, strategy: str, steps: int
) -> tuple[Localizer, Localizer, list[Frame]]:
    """Robot i: two identical filters (one per path) and its frames."""
    g = np.random.default_rng(10_000 + i)
    sensor = RangeBearingSensor()
    n_view = int(g.integers(3, 8))
    ahead = np.column_stack([g.uniform(2.0, 5.0, n_view), g.uniform(-1.5, 1.5, n_view)])
    origin = g.uniform(-20.0, 20.0, 2)
    landmarks = LandmarkMap.from_arrays(np.arange(n_view), origin + ahead)
    beacons = BeaconMap.from_arrays(("b0",), origin[None, :], np.array([1.0]), ("ir",))
    cfg = replace(config_for_strategy(strategy, n_particles), kld=None)  # type: ignore[arg-type]
    room = (origin[0] - 2, origin[1] - 3, origin[0] + 8, origin[1] + 3)
    start = np.column_stack(
        [
            origin[0] + g.normal(0, 0.02, n_particles),
            origin[1] + g.normal(0, 0.02, n_particles),
            g.normal(0, 0.01, n_particles),
        ]
    )
    locs = []
    for _ in range(2):
        loc = Localizer(
            cfg, landmarks=landmarks, beacons=beacons, room=room, rng=np.random.default_rng(i)
        )
        loc.reset(start)
        locs.append(loc)
    truth = np.array([origin[0], origin[1], 0.0])
    detected = BeaconReadings(detected=np.array([True]), rssi=np.array([np.nan]))
    frames: list[Frame] = []
    for k in range(steps):
        u = np.array([0.002 * np.sin(k), 0.0, 0.01 * np.cos(k)])
        truth = motion_model(truth, u)
        noise = g.normal(0, [sensor.sigma_range, sensor.sigma_bearing], (n_view, 2))
        z = measure(truth, landmarks.xy) + noise
        frames.append((u, LandmarkReadings(index=np.arange(n_view), z=z), detected))
    return locs[0], locs[1], frames


def time_paths(
    n_robots: int, n_particles: int, strategy: str, steps: int, repeats: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per robot-frame CPU times (ms) of the one-by-one and the batched path."""
    warm = 3
    robots = [
        make_robot(i, n_particles, strategy, repeats * (steps + warm)) for i in range(n_robots)
    ]
    alone, batch = [r[0] for r in robots], [r[1] for r in robots]
    t_alone: list[float] = []
    t_batch: list[float] = []
    k = 0
    for _ in range(repeats):
        for path in ("alone", "batch"):
            kk = k
            for j in range(steps + warm):
                frames = [r[2][kk + j] for r in robots]
                t0 = time.process_time()
                if path == "alone":
                    for loc, f in zip(alone, frames, strict=True):
                        loc.step(*f)
                else:
                    step_batch(
                        batch,
                        [f[0] for f in frames],
                        [f[1] for f in frames],
                        [f[2] for f in frames],
                    )
                dt = (time.process_time() - t0) * 1e3 / n_robots
                if j >= warm:
                    (t_alone if path == "alone" else t_batch).append(dt)
        k += steps + warm
    for a, b in zip(alone, batch, strict=True):  # the two paths stepped the same filters
        assert a.poses is not None and b.poses is not None
        assert np.array_equal(a.poses, b.poses), "batched and one-by-one results differ"
    return np.array(t_alone), np.array(t_batch)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robots", type=int, nargs="+", default=[1, 4, 16, 64])
    p.add_argument("--particles", type=int, default=1000)
    p.add_argument("--strategy", default="full", choices=["none", "paper", "full"])
    p.add_argument("--steps", type=int, default=40, help="timed frames per path and repeat")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument(
        "--profile",
        action="store_true",
        help="instead: where a batched robot-frame's time goes, by phase and kernel",
    )


def run(args: argparse.Namespace) -> int:
    if min(args.robots) < 1 or args.particles < 1 or args.steps < 1 or args.repeats < 1:
        print("error: --robots, --particles, --steps and --repeats must be ≥ 1", file=sys.stderr)
        return 2
    pinned = _pin_one_core()
    if args.profile:
        from beaconloc.experiments.bench_batch_profile import run_profile

        print(f"bench batch --profile: {args.particles} particles, {args.strategy}, {pinned}")
        run_profile(args.robots, args.particles, args.strategy, args.steps)
        return 0
    print(
        f"bench batch: {args.particles} particles, strategy {args.strategy}, 3-7 landmarks in "
        f"view, CPU ms per robot-frame (median of {args.steps} frames × {args.repeats} "
        f"repeats), {pinned}"
    )
    print("| robots K | one by one ms | batched ms | batched / one by one |")
    print("|---|---|---|---|")
    for n in args.robots:
        t_alone, t_batch = time_paths(n, args.particles, args.strategy, args.steps, args.repeats)
        a, b = float(np.median(t_alone)), float(np.median(t_batch))
        print(f"| {n} | {a:.3f} | {b:.3f} | {b / a:.2f} |", flush=True)
    return 0
