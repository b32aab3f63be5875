"""Evaluation metrics of an estimated trajectory against ground truth.

Convergence follows Fox et al.'s kidnap-recovery criterion: the filter has (re)converged
at the first step from which the position error stays below ``threshold`` (0.45 m) for
``hold_s`` (10 s) of consecutive steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .se2 import wrap_angle
from .types import FloatArray

CONVERGED_ERROR_M = 0.45
CONVERGED_HOLD_S = 10.0


@dataclass(frozen=True, kw_only=True)
class TrajectoryMetrics:
    """Position errors in metres, heading errors in degrees, steps as indices."""

    mean_position_error_m: float
    median_position_error_m: float
    rmse_position_m: float
    final_position_error_m: float
    max_position_error_m: float
    mean_heading_error_deg: float
    converged_step: int | None
    steps: int


def position_errors(estimated: FloatArray, truth: FloatArray) -> FloatArray:
    """Euclidean position error per step: (T,) from two (T, 3) trajectories."""
    return np.asarray(np.hypot(*(estimated[:, :2] - truth[:, :2]).T), dtype=np.float64)


def heading_errors(estimated: FloatArray, truth: FloatArray) -> FloatArray:
    """Absolute wrapped heading error per step, radians: (T,)."""
    return np.abs(wrap_angle(estimated[:, 2] - truth[:, 2]))


def converged_step(
    errors: FloatArray,
    *,
    dt: float,
    start: int = 0,
    threshold: float = CONVERGED_ERROR_M,
    hold_s: float = CONVERGED_HOLD_S,
) -> int | None:
    """First step k ≥ start from which errors < threshold for hold_s seconds, else None.

    A run that ends before hold_s has elapsed counts if the error stays below threshold
    to the end (and at least one step qualifies).
    """
    hold = max(1, round(hold_s / dt))
    good = errors[start:] < threshold
    n = good.shape[0]
    if n == 0:
        return None
    # run[i] = number of consecutive good steps starting at i
    run = np.zeros(n + 1, dtype=np.int64)
    for i in range(n - 1, -1, -1):
        run[i] = run[i + 1] + 1 if good[i] else 0
    ok = (run[:n] >= hold) | ((run[:n] > 0) & (run[:n] == n - np.arange(n)))
    hits = np.flatnonzero(ok)
    return None if hits.size == 0 else int(hits[0]) + start


def trajectory_metrics(estimated: FloatArray, truth: FloatArray, *, dt: float) -> TrajectoryMetrics:
    """All metrics over the whole run. estimated, truth: (T, 3)."""
    e = position_errors(estimated, truth)
    h = heading_errors(estimated, truth)
    return TrajectoryMetrics(
        mean_position_error_m=float(e.mean()),
        median_position_error_m=float(np.median(e)),
        rmse_position_m=float(np.sqrt(np.mean(e * e))),
        final_position_error_m=float(e[-1]),
        max_position_error_m=float(e.max()),
        mean_heading_error_deg=float(np.rad2deg(h.mean())),
        converged_step=converged_step(e, dt=dt),
        steps=int(e.shape[0]),
    )


def kidnap_recovery_times(
    errors: FloatArray, kidnap_steps: list[int], *, dt: float
) -> list[float | None]:
    """Seconds from each kidnap until the filter has re-converged (None if never)."""
    out: list[float | None] = []
    for k in kidnap_steps:
        c = converged_step(errors, dt=dt, start=k)
        out.append(None if c is None else (c - k) * dt)
    return out
