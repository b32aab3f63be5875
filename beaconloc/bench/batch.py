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

With ``--profile``, the same robots and frames (:func:`make_robot`) are stepped in one
:func:`~server.core.batch.step_batch` call per frame while the phases of the step and the
numeric kernels inside them are timed (``time.perf_counter`` around each call). A phase's
*Python* time is its time less that of the kernels it called: the per-robot bookkeeping,
gathering and stacking. *Outside phases* is the rest of ``step_batch``: building the work
items, the beacon bookkeeping before the motion update, the unusable-cloud check and the
stacking of the headings' cos/sin.

Timing wrappers cost about a microsecond per call, charged to the phase that makes the
call; the table is a breakdown, the plain ``bench batch`` the figure to quote.

With ``--baseline REV`` the plain table is measured on this tree and on revision REV,
interleaved over ``--rounds`` runs of each (:mod:`beaconloc.bench.compare`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

import server.core.batch as batch_mod
import server.core.batch_stacks as stacks_mod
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
                    batch_mod.step_batch(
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


PHASES = (
    ("predict_states", batch_mod),
    ("_weigh_landmarks", batch_mod),
    ("_weigh_beacons", batch_mod),
    ("_explain", batch_mod),
    ("_observe", batch_mod),
    ("_temper", batch_mod),
    ("_normalize", batch_mod),
    ("_plan_recovery", batch_mod),
    ("_resample", batch_mod),
    ("_estimate", batch_mod),
    ("_finish", batch_mod),
)
"""The step's phases, each a module-level function that ``step_batch`` calls by name."""

KERNELS = (
    ("sample_motion_batch", stacks_mod, "predict_states"),
    ("landmark_log_likelihood_batch", batch_mod, "_weigh_landmarks"),
    ("ir_beacon_log_likelihood_batch", batch_mod, "_weigh_beacons"),
    ("beacon_log_likelihood", batch_mod, "_weigh_beacons"),
    ("explained_by_pose_batch", batch_mod, "_explain"),
    ("normalize_log_weights_batch", batch_mod, "_normalize"),
    ("systematic_resample_batch", batch_mod, "_resample"),
    ("estimate_batch", batch_mod, "_estimate"),
)
"""The numeric kernels, each with the phase that calls it."""


def _timed(fn: Callable[..., Any], key: str, acc: dict[str, float]) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[key] += time.perf_counter() - t0

    return wrapper


def profile(n_robots: int, n_particles: int, strategy: str, steps: int) -> dict[str, float]:
    """Seconds spent in each phase, kernel and outside phases while ``steps`` frames of
    ``n_robots`` robots are stepped batched (after 3 untimed frames); ``"total"`` is the
    whole of the ``step_batch`` calls."""
    warm = 3
    robots = [make_robot(i, n_particles, strategy, steps + warm) for i in range(n_robots)]
    locs = [r[1] for r in robots]
    acc: dict[str, float] = defaultdict(float)
    saved: list[tuple[Any, str, Any]] = []
    try:
        for name, mod in PHASES:
            saved.append((mod, name, getattr(mod, name)))
            setattr(mod, name, _timed(getattr(mod, name), name, acc))
        for name, mod, _ in KERNELS:
            saved.append((mod, name, getattr(mod, name)))
            setattr(mod, name, _timed(getattr(mod, name), name, acc))
        for j in range(steps + warm):
            if j == warm:
                acc.clear()
            frames = [r[2][j] for r in robots]
            t0 = time.perf_counter()
            batch_mod.step_batch(
                locs, [f[0] for f in frames], [f[1] for f in frames], [f[2] for f in frames]
            )
            acc["total"] += time.perf_counter() - t0
    finally:
        for mod, name, fn in reversed(saved):
            setattr(mod, name, fn)
    return dict(acc)


def report(n_robots: int, n_particles: int, strategy: str, steps: int) -> list[str]:
    """The breakdown as Markdown table rows: µs per robot-frame of each phase (its
    kernels', and its Python), and the step's total."""
    acc = profile(n_robots, n_particles, strategy, steps)
    per = 1e6 / (n_robots * steps)
    total = acc["total"]
    rows = [
        f"K = {n_robots}: {total * per:.0f} µs per robot-frame in step_batch",
        "| phase | µs per robot-frame | of which kernels | Python | share |",
        "|---|---|---|---|---|",
    ]
    in_phases = 0.0
    py_sum, k_sum = 0.0, 0.0
    for name, _ in PHASES:
        t = acc.get(name, 0.0)
        k = sum(acc.get(kn, 0.0) for kn, _, ph in KERNELS if ph == name)
        in_phases += t
        k_sum += k
        py_sum += t - k
        rows.append(
            f"| {name} | {t * per:.1f} | {k * per:.1f} | {(t - k) * per:.1f} | "
            f"{100 * t / total:.0f} % |"
        )
    outside = total - in_phases
    rows.append(f"| outside phases | {outside * per:.1f} | 0.0 | {outside * per:.1f} | "
                f"{100 * outside / total:.0f} % |")  # fmt: skip
    rows.append(
        f"| **all** | {total * per:.1f} | {k_sum * per:.1f} | {(py_sum + outside) * per:.1f} | "
        f"kernels {100 * k_sum / total:.0f} % |"
    )
    return rows


def run_profile(robots: list[int], n_particles: int, strategy: str, steps: int) -> None:
    for n in robots:
        for line in report(n, n_particles, strategy, steps):
            print(line, flush=True)
        print()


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
    compare.add_arguments(p)


def baseline_argv(args: argparse.Namespace) -> list[str]:
    """The command line of one run under ``--baseline``: options every revision takes."""
    return [
        "bench",
        "batch",
        "--robots",
        *(str(n) for n in args.robots),
        "--particles",
        str(args.particles),
        "--strategy",
        args.strategy,
        "--steps",
        str(args.steps),
        "--repeats",
        str(args.repeats),
    ]


def run(args: argparse.Namespace) -> int:
    if min(args.robots) < 1 or args.particles < 1 or args.steps < 1 or args.repeats < 1:
        print("error: --robots, --particles, --steps and --repeats must be ≥ 1", file=sys.stderr)
        return 2
    if args.baseline is not None:
        if args.profile:
            print("error: --profile does not go with --baseline", file=sys.stderr)
            return 2
        return compare.run(args, baseline_argv(args))
    pinned = pin_one_core()
    if args.profile:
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
