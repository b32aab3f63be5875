"""Odometry motion model ``p(x_k | x_{k-1}, u_k)`` (the paper's eq. 2, Table 1 step 1).

The control ``u = (dx, dy, dtheta)`` is a gyro-odometry increment from pose k-1 to pose k,
expressed in the robot frame of pose k-1. The noise model is additive on the increment:
``u_true = u + e``, ``e ~ N(0, diag(sigma_xy², sigma_xy², sigma_theta²))`` per step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .se2 import wrap_angle
from .types import FloatArray

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True, kw_only=True)
class OdometryNoise:
    """Per-step odometry noise sigmas. Defaults: the paper's 0.005 m and 2 deg (§5.1)."""

    sigma_xy: float = 0.005
    sigma_theta: float = float(np.deg2rad(2.0))

    def covariance(self) -> FloatArray:
        """Covariance of the increment noise, shape (3, 3)."""
        return np.diag([self.sigma_xy**2, self.sigma_xy**2, self.sigma_theta**2])


def motion_model(pose: ArrayLike, u: ArrayLike) -> FloatArray:
    """Noise-free motion ``f(x, u) = x ⊕ u``. ``pose``: (..., 3); ``u``: (3,) or (..., 3)."""
    x = np.asarray(pose, dtype=np.float64)
    d = np.asarray(u, dtype=np.float64)
    c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
    return np.stack(
        [
            x[..., 0] + c * d[..., 0] - s * d[..., 1],
            x[..., 1] + s * d[..., 0] + c * d[..., 1],
            wrap_angle(x[..., 2] + d[..., 2]),
        ],
        axis=-1,
    )


def jacobian_motion(pose: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`motion_model` at one pose: ``(F_x, F_u)``, each (3, 3).

    F_x = ∂f/∂x = [[1, 0, -s dx - c dy], [0, 1, c dx - s dy], [0, 0, 1]]
    F_u = ∂f/∂u = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    """
    x = np.asarray(pose, dtype=np.float64)
    d = np.asarray(u, dtype=np.float64)
    c, s = float(np.cos(x[2])), float(np.sin(x[2]))
    F_x = np.array(
        [[1.0, 0.0, -s * d[0] - c * d[1]], [0.0, 1.0, c * d[0] - s * d[1]], [0.0, 0.0, 1.0]]
    )
    F_u = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return F_x, F_u


def sample_motion_model(
    poses: FloatArray,
    u: ArrayLike,
    noise: OdometryNoise,
    rng: np.random.Generator,
    *,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Draw ``x_k ~ p(x_k | x_{k-1}, u)`` for every particle (Table 1, step 1).

    poses: particle poses at k-1, shape (N, 3), world frame. ``cos_sin`` may pass the
    cos and sin of their headings, each (N,). Returns a new (N, 3) array.
    """
    d = np.asarray(u, dtype=np.float64)
    e = rng.standard_normal((3, poses.shape[0]))
    c, s = (np.cos(poses[:, 2]), np.sin(poses[:, 2])) if cos_sin is None else cos_sin
    sigmas = np.array([[noise.sigma_xy, noise.sigma_xy, noise.sigma_theta]])
    # Column-major (N, 3): each coordinate is one contiguous row of a (3, N) block, which
    # is what every vectorized pass over the particles reads.
    return sample_motion_batch(poses.T[None], d[None], sigmas, e[None], c[None], s[None])[0].T


def sample_motion_batch(
    poses: FloatArray,
    odometry: FloatArray,
    sigmas: FloatArray,
    noise: FloatArray,
    cos: FloatArray,
    sin: FloatArray,
) -> FloatArray:
    """Draw ``x_k ~ p(x_k | x_{k-1}, u)`` for every particle of R robots (Table 1, step 1).

    Args:
        poses: (R, 3, N) particles at k-1, world frame.
        odometry: (R, 3) each robot's increment (dx, dy, dθ), robot frame of pose k-1.
        sigmas: (R, 3) each robot's noise sigmas (σ_xy, σ_xy, σ_θ) (its ``OdometryNoise``).
        noise: (R, 3, N) standard normal draws, each robot's from its own generator (as
            :func:`~server.core.motion.sample_motion_model` draws them); overwritten.
        cos, sin: (R, N) cos and sin of the headings at k-1.

    Returns:
        (R, 3, N) the moved particles, headings wrapped into (-π, π].
    """
    e = noise
    one = e.shape[0] == 1  # (scalar operands for one robot: faster, and the same)
    for i in range(3):
        e[:, i] *= sigmas[0, i] if one else sigmas[:, i, None]
        e[:, i] += odometry[0, i] if one else odometry[:, i, None]
    out = np.empty_like(poses)
    out[:, 0] = poses[:, 0] + cos * e[:, 0] - sin * e[:, 1]
    out[:, 1] = poses[:, 1] + sin * e[:, 0] + cos * e[:, 1]
    t = poses[:, 2] + e[:, 2]
    # Cheap wrap into (-pi, pi]: the increment is small, so one fold suffices.
    t -= _TWO_PI * (t > np.pi)
    t += _TWO_PI * (t <= -np.pi)
    out[:, 2] = t
    return out
