"""Health of a filter: tracking, uncertain, ambiguous or lost, from spread, fit, ESS and
the number of hypotheses that matter."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from .modes import Mode, is_ambiguous
from .particles import PoseEstimate, position_spread
from .types import Room


class Health(StrEnum):
    TRACKING = "tracking"
    UNCERTAIN = "uncertain"
    AMBIGUOUS = "ambiguous"
    """More than one hypothesis weighs at least 0.1 (:func:`~.modes.is_ambiguous`)."""
    LOST = "lost"


HEALTH_STATES: tuple[str, ...] = tuple(h.value for h in Health)
"""Every health a step can report, by value ("tracking", "uncertain", "ambiguous", "lost")."""


@dataclass(frozen=True, kw_only=True)
class HealthConfig:
    """Thresholds. ``fit`` is the smoothed per-reading fit of :func:`observation_fit`."""

    tracking_std: float = 0.3
    lost_std: float = 2.0
    tracking_fit: float = float(math.exp(-4.0))
    lost_fit: float = float(math.exp(-8.0))
    min_ess_fraction: float = 0.02


def classify_health(
    *, position_std: float, fit: float | None, ess_fraction: float, config: HealthConfig
) -> Health:
    """``fit`` is None when no reading has been seen yet (the fit then does not count).

    lost: spread past ``lost_std``, readings that fit worse than ``lost_fit``, or any of
    the three not a finite number (a filter whose numbers have gone NaN or infinite knows
    nothing); tracking: spread under ``tracking_std``, fit at least ``tracking_fit`` (if
    known), ESS not collapsed; uncertain otherwise.
    """
    numbers = (position_std, ess_fraction) if fit is None else (position_std, ess_fraction, fit)
    if not all(math.isfinite(v) for v in numbers):
        return Health.LOST
    if position_std > config.lost_std or (fit is not None and fit < config.lost_fit):
        return Health.LOST
    if (
        position_std <= config.tracking_std
        and (fit is None or fit >= config.tracking_fit)
        and ess_fraction >= config.min_ess_fraction
    ):
        return Health.TRACKING
    return Health.UNCERTAIN


def step_health(
    *,
    reseeded: bool,
    position_std: float,
    fit: float | None,
    ess_fraction: float,
    surprised: bool,
    modes: Sequence[Mode],
    explained: bool,
    config: HealthConfig,
) -> Health:
    """The health a step reports: ``lost`` on a ``reseeded`` step or while the readings
    have contradicted the cloud for a while (``surprised``); else ``ambiguous`` when more
    than one of the ``modes`` matters (whatever the covering spread says: the modes say
    why); else :func:`classify_health` of the spread, the smoothed ``fit`` and the ESS,
    ``uncertain`` rather than ``tracking`` on a step whose readings the cloud did not
    explain."""
    health = (
        Health.LOST
        if reseeded
        else classify_health(
            position_std=position_std, fit=fit, ess_fraction=ess_fraction, config=config
        )
    )
    if surprised:
        return Health.LOST
    if not reseeded and is_ambiguous(modes):
        return Health.AMBIGUOUS
    if not explained and health is Health.TRACKING:
        return Health.UNCERTAIN
    return health


def lost_estimate(est: PoseEstimate, region: Room, eps: float) -> PoseEstimate:
    """``est`` reported as the mixture of the cloud it summarises (weight 1 - ``eps``) and
    the uniform prior over ``region`` (x0, y0, x1, y1; weight ``eps``), about the same
    pose. The mixture's second moment about ``est.mean`` is

        (1 - ε) C + ε (U + d dᵀ),   U = diag(w²/12, h²/12, π²/3),  d = region centre - mean

    (the heading uniform on the circle, whose squared residual about any heading averages
    π²/3). The report adds ε C back, C + ε (U + d dᵀ), so that it is never narrower than
    the cloud: a cloud re-seeded over the whole room is already as wide as the prior, and
    the mixture's moment would shrink it. The position spread is that covariance's; the
    circular heading spread is the mixture's (a uniform heading's resultant length is 0,
    so the mixture's is (1 - ε) times the cloud's). With ε = 0.1 in a 20 m room the spread
    is at least 1.8 m."""
    if not 0.0 < eps < 1.0:
        raise ValueError(f"lost_estimate: eps must be in (0, 1), got {eps}")
    x0, y0, x1, y1 = region
    d = np.array([0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.0]) - est.mean
    d[2] = 0.0  # (the heading's residual is in U: a uniform heading has no centre)
    u = np.diag([(x1 - x0) ** 2 / 12.0, (y1 - y0) ** 2 / 12.0, math.pi**2 / 3.0])
    cov = est.cov + eps * (u + np.outer(d, d))
    resultant = (1.0 - eps) * math.exp(-0.5 * est.heading_std**2)
    heading_std = math.sqrt(-2.0 * math.log(resultant)) if resultant > 0.0 else math.pi
    return replace(est, cov=cov, position_std=position_spread(cov), heading_std=heading_std)
