"""SE(2) poses as arrays ``(..., 3)`` of ``(x, y, theta)``.

Frames: a pose ``T_world_robot`` places the robot frame in the world frame; angles are
radians, counter-clockwise, wrapped to (-pi, pi]. Every function broadcasts over leading
axes, so one call handles a single pose or a whole particle set of shape (N, 3).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from .types import FloatArray


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Wrap angles to (-pi, pi]. Shape is preserved."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + np.pi, 2.0 * np.pi) - np.pi
    # mod maps odd multiples of pi to -pi; the convention is (-pi, pi].
    if wrapped.ndim == 0:
        return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)
    np.add(wrapped, 2.0 * np.pi, out=wrapped, where=wrapped <= -np.pi)  # (in place: cheaper)
    return wrapped


def compose(T_a_b: ArrayLike, T_b_c: ArrayLike) -> FloatArray:
    """Return ``T_a_c = T_a_b ⊕ T_b_c``. Inputs broadcast; shapes (..., 3)."""
    ab = np.asarray(T_a_b, dtype=np.float64)
    bc = np.asarray(T_b_c, dtype=np.float64)
    c, s = np.cos(ab[..., 2]), np.sin(ab[..., 2])
    x = ab[..., 0] + c * bc[..., 0] - s * bc[..., 1]
    out = np.empty((*x.shape, 3))  # (np.stack's result, without its per-call cost)
    out[..., 0] = x
    out[..., 1] = ab[..., 1] + s * bc[..., 0] + c * bc[..., 1]
    out[..., 2] = wrap_angle(ab[..., 2] + bc[..., 2])
    return out


def inverse(T_a_b: ArrayLike) -> FloatArray:
    """Return ``T_b_a = ⊖T_a_b``, so that ``compose(T, inverse(T))`` is the identity."""
    ab = np.asarray(T_a_b, dtype=np.float64)
    c, s = np.cos(ab[..., 2]), np.sin(ab[..., 2])
    x = -c * ab[..., 0] - s * ab[..., 1]
    y = s * ab[..., 0] - c * ab[..., 1]
    return np.stack([x, y, wrap_angle(-ab[..., 2])], axis=-1)


def relative(T_w_a: ArrayLike, T_w_b: ArrayLike) -> FloatArray:
    """Return ``T_a_b = ⊖T_w_a ⊕ T_w_b``: pose b seen from pose a (e.g. an odometry step)."""
    return compose(inverse(T_w_a), T_w_b)


def transform_points(T_a_b: ArrayLike, p_b: ArrayLike) -> FloatArray:
    """Map points ``p_b`` (..., 2) given in frame b into frame a."""
    ab = np.asarray(T_a_b, dtype=np.float64)
    p = np.asarray(p_b, dtype=np.float64)
    c, s = np.cos(ab[..., 2]), np.sin(ab[..., 2])
    return np.stack(
        [ab[..., 0] + c * p[..., 0] - s * p[..., 1], ab[..., 1] + s * p[..., 0] + c * p[..., 1]],
        axis=-1,
    )


def circular_mean(
    angles: ArrayLike, weights: ArrayLike | None = None, axis: int = -1
) -> FloatArray:
    """Weighted circular mean ``atan2(Σ w sin a, Σ w cos a)`` along ``axis``.

    Weights need not be normalized. The mean of angles whose resultant vanishes (e.g. two
    opposite angles) is undefined; this returns whatever ``atan2(0, 0)``-like value results.
    """
    a = np.asarray(angles, dtype=np.float64)
    w = np.ones_like(a) if weights is None else np.asarray(weights, dtype=np.float64)
    return wrap_angle(np.arctan2((w * np.sin(a)).sum(axis=axis), (w * np.cos(a)).sum(axis=axis)))


def circular_resultant(
    angles: ArrayLike, weights: ArrayLike | None = None, axis: int = -1
) -> FloatArray:
    """Mean resultant length R in [0, 1] (1: all equal, 0: spread evenly). Weights normalized."""
    a = np.asarray(angles, dtype=np.float64)
    w = np.ones_like(a) if weights is None else np.asarray(weights, dtype=np.float64)
    total = w.sum(axis=axis)
    return np.asarray(
        np.hypot((w * np.sin(a)).sum(axis=axis), (w * np.cos(a)).sum(axis=axis)) / total,
        dtype=np.float64,
    )
