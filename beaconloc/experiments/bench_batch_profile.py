"""``beaconloc bench batch --profile``: where a batched robot-frame's CPU goes.

The robots and frames of ``bench batch`` (:func:`~beaconloc.experiments.bench_batch.make_robot`)
are stepped in one :func:`~server.core.batch.step_batch` call per frame while the phases of
the step and the numeric kernels inside them are timed (``time.perf_counter`` around each
call, the process pinned to one core). A phase's *Python* time is its time less that of the
kernels it called: the per-robot bookkeeping, gathering and stacking. *Outside phases* is the
rest of ``step_batch``: building the work items, the beacon bookkeeping before the motion
update, the unusable-cloud check and the stacking of the headings' cos/sin.

Timing wrappers cost about a microsecond per call, charged to the phase that makes the
call; the table is a breakdown, the plain ``bench batch`` the figure to quote.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import server.core.batch as batch_mod
import server.core.batch_stacks as stacks_mod
from beaconloc.experiments.bench_batch import make_robot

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
