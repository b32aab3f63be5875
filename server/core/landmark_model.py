"""Range-bearing landmark measurement model ``p(z | x, m)`` (the paper's eq. 1).

A reading ``z = (r, b)`` of landmark ``l = (lx, ly)`` from pose ``x = (px, py, theta)``:

    r = ‖l - p‖,   b = atan2(ly - py, lx - px) - theta    (wrapped)

The sensor is the paper's RGB-D camera (§5.1): r ≤ 6 m, |b| ≤ 45 deg, sigma_r = 0.008 m,
sigma_b = 1 deg. The likelihood is a mixture of that Gaussian with a uniform floor over
the sensor's range × field of view, so that a wrong match or a clutter reading costs a
bounded amount instead of annihilating every particle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .se2 import wrap_angle

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True, kw_only=True)
class RangeBearingSensor:
    """Sensor geometry and noise. ``fov`` is the full horizontal field of view (rad).

    ``outlier_prob`` is the weight of the uniform component of the likelihood mixture.
    """

    max_range: float = 6.0
    min_range: float = 0.0
    fov: float = float(np.deg2rad(90.0))
    sigma_range: float = 0.008
    sigma_bearing: float = float(np.deg2rad(1.0))
    outlier_prob: float = 0.05

    def covariance(self) -> FloatArray:
        """Measurement noise covariance R of (r, b), shape (2, 2)."""
        return np.diag([self.sigma_range**2, self.sigma_bearing**2])

    def uniform_log_density(self) -> float:
        """Log density of the uniform clutter component over range × bearing."""
        return float(-np.log((self.max_range - self.min_range) * self.fov))


def measure(pose: ArrayLike, landmarks_xy: ArrayLike) -> FloatArray:
    """Noise-free readings ``h(x, l)``: shape (..., K, 2) of (range, bearing).

    pose: (..., 3); landmarks_xy: (K, 2). Leading axes of ``pose`` broadcast.
    """
    x = np.asarray(pose, dtype=np.float64)
    lm = np.asarray(landmarks_xy, dtype=np.float64)
    dx = lm[:, 0] - x[..., 0, None]
    dy = lm[:, 1] - x[..., 1, None]
    r = np.hypot(dx, dy)
    b = wrap_angle(np.arctan2(dy, dx) - x[..., 2, None])
    return np.stack([r, b], axis=-1)


def visible(pose: ArrayLike, landmarks_xy: ArrayLike, sensor: RangeBearingSensor) -> BoolArray:
    """Which landmarks the sensor can see from ``pose`` (3,): shape (K,) bool."""
    z = measure(pose, landmarks_xy)
    return np.asarray(
        (z[:, 0] >= sensor.min_range)
        & (z[:, 0] <= sensor.max_range)
        & (np.abs(z[:, 1]) <= sensor.fov / 2.0)
    )


def jacobian_measurement(pose: ArrayLike, landmark_xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of ``h`` for one pose and one landmark: ``(H_x (2, 3), H_l (2, 2))``.

    With d = l - p, q = ‖d‖², r = √q:
    H_x = [[-dx/r, -dy/r, 0], [dy/q, -dx/q, -1]],  H_l = [[dx/r, dy/r], [-dy/q, dx/q]].
    """
    x = np.asarray(pose, dtype=np.float64)
    lm = np.asarray(landmark_xy, dtype=np.float64)
    dx, dy = float(lm[0] - x[0]), float(lm[1] - x[1])
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    H_x = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    H_l = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    return H_x, H_l


def inverse_measure(pose: ArrayLike, z: ArrayLike) -> FloatArray:
    """Landmark position ``g(x, z) = p + r (cos(θ+b), sin(θ+b))``: shape (..., 2)."""
    x = np.asarray(pose, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    phi = x[..., 2] + zz[..., 1]
    return np.stack(
        [x[..., 0] + zz[..., 0] * np.cos(phi), x[..., 1] + zz[..., 0] * np.sin(phi)], axis=-1
    )


def jacobian_inverse_measurement(pose: ArrayLike, z: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`inverse_measure` at one pose/reading: ``(G_x (2, 3), G_z (2, 2))``."""
    x = np.asarray(pose, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    phi = float(x[2] + zz[1])
    r = float(zz[0])
    c, s = np.cos(phi), np.sin(phi)
    G_x = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    G_z = np.array([[c, -r * s], [s, r * c]])
    return G_x, G_z


def log_likelihood_matrix(
    poses: FloatArray, landmarks_xy: FloatArray, z: FloatArray, sensor: RangeBearingSensor
) -> FloatArray:
    """Per-reading log-likelihoods, shape (N, K).

    poses: (N, 3) particles; landmarks_xy: (K, 2) the map landmark each reading is matched
    to; z: (K, 2) the readings (range, bearing). Each entry is
    ``log((1-ε) N(z; h(x, l), R) + ε U)`` with ε = ``sensor.outlier_prob``.
    """
    dx = landmarks_xy[:, 0] - poses[:, 0, None]
    dy = landmarks_xy[:, 1] - poses[:, 1, None]
    e_r = (np.sqrt(dx * dx + dy * dy) - z[:, 0]) * (1.0 / sensor.sigma_range)
    e_b = z[:, 1] - (np.arctan2(dy, dx) - poses[:, 2, None])
    e_b = (np.mod(e_b + np.pi, _TWO_PI) - np.pi) * (1.0 / sensor.sigma_bearing)
    log_gauss = -0.5 * (e_r * e_r + e_b * e_b) + (
        np.log1p(-sensor.outlier_prob) - np.log(_TWO_PI * sensor.sigma_range * sensor.sigma_bearing)
    )
    if sensor.outlier_prob <= 0.0:
        return log_gauss
    log_floor = np.log(sensor.outlier_prob) + sensor.uniform_log_density()
    return np.logaddexp(log_gauss, log_floor)


def log_likelihood(
    poses: FloatArray, landmarks_xy: FloatArray, z: FloatArray, sensor: RangeBearingSensor
) -> FloatArray:
    """Joint log-likelihood of K independent readings for each particle: shape (N,)."""
    if z.shape[0] == 0:
        return np.zeros(poses.shape[0])
    return log_likelihood_matrix(poses, landmarks_xy, z, sensor).sum(axis=1)


def peak_log_likelihood(sensor: RangeBearingSensor) -> float:
    """Log-likelihood of one reading at zero residual (the mixture's maximum)."""
    log_gauss = np.log1p(-sensor.outlier_prob) - np.log(
        _TWO_PI * sensor.sigma_range * sensor.sigma_bearing
    )
    if sensor.outlier_prob <= 0.0:
        return float(log_gauss)
    return float(
        np.logaddexp(log_gauss, np.log(sensor.outlier_prob) + sensor.uniform_log_density())
    )
