"""Likelihood tempering (progressive correction, Oudjane & Musso 2000): a step whose
likelihood would leave the effective sample size below a fraction of the particles is
scaled by the β in (0, 1] that keeps the ESS at that fraction (``temper_ess_fraction``;
``temper_ess_fraction_diffuse`` on a step whose prior cloud is spread past
``diffuse_spread_m``). The batched step computes the ESS at β = 1 for many robots at once
and calls :func:`tempered` per robot."""

from __future__ import annotations

import numpy as np

from .localizer_config import LocalizerConfig
from .particles import BOX_MARGIN, Box, box_spread_bound, position_spread
from .types import FloatArray


def tempered(
    ll: FloatArray,
    log_w: FloatArray,
    poses: FloatArray,
    config: LocalizerConfig,
    *,
    ess_full: float,
    finite: bool,
    box: Box | None = None,
) -> FloatArray:
    """The step's log-likelihood ``ll`` (N,) of a cloud (``poses`` (N, 3), normalized
    ``log_w`` (N,)), tempered where ``config`` asks and the full one leaves the ESS
    (``ess_full``, at β = 1) below its fraction; ``finite``: whether ``ll`` and ``log_w``
    are finite (else the caller's own guard handles them, and ``ll`` is kept). ``box``:
    the positions' bounding box, where the caller has it: a cloud whose box is too small
    to hold a spread past ``diffuse_spread_m`` (:func:`~.particles.box_spread_bound`, the
    usual tracking cloud) is not diffuse, and its spread is not computed."""
    frac = config.temper_ess_fraction
    assert frac is not None
    n = log_w.shape[0]
    diffuse = config.temper_ess_fraction_diffuse
    if (
        diffuse is not None
        and diffuse > frac
        and not ess_full >= diffuse * n
        and not (
            box is not None
            and box_spread_bound(box) * (1.0 + BOX_MARGIN) + BOX_MARGIN < config.diffuse_spread_m
        )
        and prior_position_spread(poses, log_w) > config.diffuse_spread_m
    ):
        frac = diffuse
    if finite and not ess_full >= frac * n:
        return ll * tempering(log_w, ll, frac, ess_at_one=ess_full)
    return ll


def tempering(
    log_w: FloatArray, ll: FloatArray, ess_fraction: float, *, ess_at_one: float | None = None
) -> float:
    """The largest β in (0, 1] with ESS(log_w + β ll) >= ``ess_fraction`` × N, to 1/64 in
    log2 β (β = 1 when the full likelihood keeps the ESS there). Non-finite weights give
    1: the caller's own guard handles them. ``ess_at_one``: the ESS at β = 1 if the caller
    has it (the batched step computes it for every robot at once)."""
    n = log_w.shape[0]
    target = ess_fraction * n

    def ess(beta: float) -> float:
        lw = log_w + beta * ll
        lw = lw - lw.max()
        w = np.exp(lw)
        return float(w.sum() ** 2 / np.dot(w, w))

    if n == 0 or not (np.isfinite(ll).all() and np.isfinite(log_w).all()):
        return 1.0
    if (ess(1.0) if ess_at_one is None else ess_at_one) >= target:
        return 1.0
    lo, hi = -20.0, 0.0  # log2 β: the ESS at β = 2^-20 is that of the prior, about N
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        if ess(2.0**mid) >= target:
            lo = mid
        else:
            hi = mid
    return float(2.0**lo)


def prior_position_spread(poses: FloatArray, log_w: FloatArray) -> float:
    """The position spread (m, major axis) of particles ``poses`` (N, 3) under normalized
    log-weights ``log_w`` (N,): :func:`~.particles.position_spread` of their weighted 2×2
    covariance, without the heading's circular mean (tempering needs only the width)."""
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    x, y = poses[:, 0], poses[:, 1]  # (strided columns: dot products, not a (N, 2) GEMM)
    dx, dy = x - np.dot(w, x), y - np.dot(w, y)
    wdx, wdy = w * dx, w * dy
    sxy = float(np.dot(wdx, dy))
    return position_spread(np.array([[np.dot(wdx, dx), sxy], [sxy, np.dot(wdy, dy)]]))
