"""Evaluation metrics of an estimated trajectory against ground truth.

Convergence follows Fox et al.'s kidnap-recovery criterion: the filter has (re)converged
at the first step from which the position error stays below ``threshold`` (0.45 m) for
``hold_s`` (10 s) of consecutive steps.

Trust, beside error: :func:`coverage95` is the share of steps whose true position lies in
the belief's 95 % region (the union of its modes' position ellipses), which a consistent
filter keeps near 0.95; :func:`overconfident_s` the time the reported estimate was off by
more than a metre and by more than three of its own reported spreads.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .modes import Mode
from .se2 import wrap_angle
from .types import BoolArray, FloatArray

CONVERGED_ERROR_M = 0.45
CONVERGED_HOLD_S = 10.0
CHI2_2DOF_95 = 5.991
"""The 95 % quantile of χ² with 2 degrees of freedom: a position ellipse's 95 % boundary."""
WARMUP_S = 1.0
""":func:`coverage95` scores steps from this long after the first informative step."""
DEGENERATE_STD_M = 1e-9
"""A position covariance direction with a spread below this is a point along it: the
truth is inside only within this distance of the mean along that direction."""
OVERCONFIDENT_ERROR_M = 1.0
OVERCONFIDENT_SIGMAS = 3.0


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


def step_durations(t: FloatArray) -> FloatArray:
    """How long each step's report stood (s): (T,) from step times ``t`` (T,), ascending.

    Step k lasts until step k+1; the last step, which has no successor, lasts the median of
    the others (0 for a single step).
    """
    t = np.asarray(t, dtype=np.float64)
    if t.shape[0] == 0:
        return np.zeros(0)
    gaps = np.diff(t)
    last = float(np.median(gaps)) if gaps.size else 0.0
    return np.append(gaps, last)


def scored_steps(t: FloatArray, informative: BoolArray, *, warmup_s: float = WARMUP_S) -> BoolArray:
    """(T,) bool: the steps :func:`coverage95` scores, ``t >= t_first + warmup_s``.

    Args:
        t: (T,) step times, s.
        informative: (T,) bool, the steps at which the filter was given any landmark
            reading or beacon detection; ``t_first`` is the time of the first of them.
            Without any, no step is scored (nothing ever told the filter where it was).
        warmup_s: how long after ``t_first`` the scoring starts.
    """
    t = np.asarray(t, dtype=np.float64)
    hits = np.flatnonzero(informative)
    if hits.size == 0:
        return np.zeros(t.shape[0], dtype=bool)
    return np.asarray(t >= t[hits[0]] + warmup_s, dtype=bool)


def inside_95(xy: FloatArray, modes: Sequence[Mode]) -> bool:
    """Whether the position ``xy`` (2,) (world frame, m) lies in the 95 % region of a belief:
    the union over ``modes`` of {p : (p − μ)ᵀ P⁻¹ (p − μ) ≤ :data:`CHI2_2DOF_95`}, with μ a
    mode's mean position and P the 2×2 position block of its covariance.

    Every reported mode counts, whatever its weight. P is taken apart by its eigenvectors,
    so a singular P needs no inverse: along a direction whose spread is below
    :data:`DEGENERATE_STD_M` the mode is a point, and the truth must be within that distance
    of μ along it (a point mode covers only its own point). A mode with a non-finite mean or
    covariance covers nothing; no modes cover nothing.
    """
    p = np.asarray(xy, dtype=np.float64)[:2]
    for m in modes:
        mu, cov = m.mean[:2], m.cov[:2, :2]
        if not (np.isfinite(mu).all() and np.isfinite(cov).all()):
            continue
        lam, vec = np.linalg.eigh(0.5 * (cov + cov.T))
        z = vec.T @ (p - mu)  # the offset along P's principal axes
        flat = lam <= DEGENERATE_STD_M**2
        if (np.abs(z[flat]) > DEGENERATE_STD_M).any():
            continue
        if float(np.sum(z[~flat] ** 2 / lam[~flat])) <= CHI2_2DOF_95:
            return True
    return False


def coverage95(
    truth: FloatArray, modes: Sequence[Sequence[Mode]], *, scored: BoolArray
) -> float | None:
    """The share of the ``scored`` steps whose true position is inside the belief's 95 %
    region (:func:`inside_95`); None when no step is scored.

    Args:
        truth: (T, 2) or (T, 3) true poses, world frame; only x and y are used.
        modes: T beliefs, each the modes reported at that step.
        scored: (T,) bool, the steps to score (:func:`scored_steps`: from one second after
            the first informative step).
    """
    if len(modes) != truth.shape[0] or scored.shape[0] != truth.shape[0]:
        raise ValueError(
            f"coverage95: {truth.shape[0]} true poses, {len(modes)} beliefs, "
            f"{scored.shape[0]} scored flags"
        )
    steps = np.flatnonzero(scored)
    if steps.size == 0:
        return None
    inside = sum(inside_95(truth[k, :2], modes[k]) for k in steps.tolist())
    return inside / int(steps.size)


def overconfident_steps(errors: FloatArray, spread: FloatArray) -> BoolArray:
    """(T,) bool: the position error ``errors`` (T,) m exceeds both
    :data:`OVERCONFIDENT_ERROR_M` and :data:`OVERCONFIDENT_SIGMAS` × the reported spread
    ``spread`` (T,) m (the reported mode's :attr:`~.modes.Mode.position_std`)."""
    return np.asarray(
        (errors > OVERCONFIDENT_ERROR_M) & (errors > OVERCONFIDENT_SIGMAS * spread), dtype=bool
    )


def overconfident_s(
    errors: FloatArray, spread: FloatArray, t: FloatArray, *, among: BoolArray | None = None
) -> float:
    """Seconds of :func:`overconfident_steps`, each weighted by its :func:`step_durations`
    (until the next step; the last step lasts the median step).

    Args:
        errors: (T,) position error of the reported estimate, m.
        spread: (T,) the reported mode's position spread, m (its ``position_std``, the
            sqrt of the largest eigenvalue of its 2×2 position covariance).
        t: (T,) step times, s, ascending.
        among: (T,) bool, if given: count only these steps (e.g. those whose health
            claimed ``tracking``: :func:`silently_overconfident_s`).
    """
    bad = overconfident_steps(errors, spread)
    if among is not None:
        if among.shape != bad.shape:
            raise ValueError(f"overconfident_s: {bad.shape[0]} steps but a mask of {among.shape}")
        bad = bad & among
    return float(step_durations(t)[bad].sum())


def silently_overconfident_s(
    errors: FloatArray, spread: FloatArray, t: FloatArray, health: Sequence[str]
) -> float:
    """:func:`overconfident_s` counted only over the steps whose health said ``tracking``:
    wrong and sure with no flag raised -- the case a robot acting on the pose cannot
    tell. (A step reported ``lost``, ``ambiguous`` or ``uncertain`` is over-confident by
    its spread but says so by its health.)

    Args:
        health: (T,) each step's health value ("tracking", "uncertain", "ambiguous",
            "lost").
    """
    if len(health) != errors.shape[0]:
        raise ValueError(
            f"silently_overconfident_s: {errors.shape[0]} steps but {len(health)} healths"
        )
    tracking = np.array([h == "tracking" for h in health], dtype=bool)
    return overconfident_s(errors, spread, t, among=tracking)
