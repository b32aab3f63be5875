"""χ² distribution helpers: the CDF, its inverse and two-sided intervals.

For consistency tests (NEES and NIS bands) and Mahalanobis gates, e.g. the association gates
of :mod:`server.core.ekf_slam` and :mod:`server.core.map_merge`. Pure math (stdlib only).
"""

from __future__ import annotations

import math


def _gamma_p(a: float, x: float) -> float:
    """Regularized lower incomplete gamma P(a, x) (series / continued fraction)."""
    if x <= 0:
        return 0.0
    log_pre = -x + a * math.log(x) - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        ap = a
        for _ in range(1000):
            ap += 1.0
            term *= x / ap
            total += term
            if abs(term) < abs(total) * 1e-15:
                break
        return min(1.0, total * math.exp(log_pre))
    # Lentz's continued fraction for Q(a, x).
    tiny = 1e-300
    b = x + 1.0 - a
    c = 1.0 / tiny
    d = 1.0 / b
    h = d
    for i in range(1, 1000):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = tiny if abs(d) < tiny else d
        c = b + an / c
        c = tiny if abs(c) < tiny else c
        d = 1.0 / d
        delta = d * c
        h *= delta
        if abs(delta - 1.0) < 1e-15:
            break
    return max(0.0, 1.0 - math.exp(log_pre) * h)


def chi2_cdf(x: float, dof: int) -> float:
    """CDF of the χ² distribution with ``dof`` degrees of freedom."""
    return _gamma_p(dof / 2.0, x / 2.0)


def chi2_quantile(p: float, dof: int) -> float:
    """Inverse of :func:`chi2_cdf` by bisection (absolute tolerance 1e-10)."""
    if not 0.0 < p < 1.0 or dof < 1:
        raise ValueError(f"need 0 < p < 1 and dof >= 1, got p={p}, dof={dof}")
    lo, hi = 0.0, max(1.0, float(dof))
    while chi2_cdf(hi, dof) < p:
        hi *= 2.0
    while hi - lo > 1e-10 * max(1.0, hi):
        mid = 0.5 * (lo + hi)
        if chi2_cdf(mid, dof) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def chi2_interval(dof: int, mass: float = 0.95) -> tuple[float, float]:
    """Two-sided interval holding ``mass`` of χ²(dof), e.g. (0.216, 9.348) for 3 dof."""
    tail = (1.0 - mass) / 2.0
    return chi2_quantile(tail, dof), chi2_quantile(1.0 - tail, dof)
