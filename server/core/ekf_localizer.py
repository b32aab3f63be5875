"""Textbook EKF localization on a known landmark map with known associations.

The baseline every particle-filter figure is read against: started at a known pose, it
needs no particles, no recovery and no association, so on a world where its Gaussian
linearization holds it is close to the best any filter can do with the same data (the
"achievable floor" of issue 12), and on real data it is the classic peer (issue 13).

State and covariance, world frame, metres and radians::

    x = (x_r, y_r, θ_r)  shape (3,),   P  shape (3, 3)

Prediction with the odometry increment u = (dx, dy, dθ) in the robot frame of the previous
pose and noise e ~ N(0, Q) on u (Q from :class:`~server.core.motion.OdometryNoise`)::

    x ← f(x, u) = x ⊕ u,   F = ∂f/∂x,  G = ∂f/∂u,   P ← F P Fᵀ + G Q Gᵀ

Correction, one reading z = (r, b) of map landmark l at a time (sequential updates are
exact for independent readings on a linear model), R = diag(σ_r², σ_b²)::

    ν = wrap(z − h(x, l)),  H = ∂h/∂x,  S = H P Hᵀ + R,  d² = νᵀ S⁻¹ ν
    reject if d² > gate (χ²(2)),  else  K = P Hᵀ S⁻¹,  x ← x + K ν
    P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ          (Joseph form: stays symmetric PSD
                                                   for any gain, unlike (I − K H) P)

The models are those of the particle filter: ``f`` is :func:`~server.core.motion.motion_model`
with its :func:`~server.core.motion.jacobian_motion`, ``h`` is
:func:`~server.core.landmark_model.measure` with its
:func:`~server.core.landmark_model.jacobian_measurement`. The gate makes one heavy-tailed
reading (a misread or a wrong id) cost nothing instead of pulling the estimate; the
uniform-floor mixture of the particle filter's likelihood has no place in a Gaussian
update. Non-finite increments and readings are dropped, as :class:`Localizer` drops them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .landmark_model import RangeBearingSensor, jacobian_measurement, measure
from .localizer_io import LandmarkReadings
from .maps import LandmarkMap
from .motion import OdometryNoise, jacobian_motion, motion_model
from .particles import PoseEstimate
from .se2 import wrap_angle
from .types import FloatArray

CHI2_2DOF_999 = 13.815510557964274
"""The 0.999 quantile of χ²(2), ``-2 ln(0.001)``: the default innovation gate."""

_MIN_RANGE = 1e-9
"""A landmark closer than this (m) to the estimate has no defined bearing: its reading is
ignored (the Jacobian divides by the range)."""


@dataclass(frozen=True, kw_only=True)
class EkfConfig:
    """Models and numerical guards of :class:`EkfLocalizer`.

    odometry: per-step increment noise (Q = ``odometry.covariance()``); sensor: the
    range-bearing sensor (R = ``sensor.covariance()``, or with ``sigma_range_per_m`` > 0
    each reading's ``sensor.reading_covariances`` at its measured range; its
    ``outlier_prob`` and geometry are not used); gate_chi2: a reading whose innovation d²
    exceeds this is rejected (default the 0.999 quantile of χ²(2); ``inf`` accepts
    everything); min_cov: floor of the covariance's eigenvalues (m², rad²), which keeps P
    positive definite after many confident updates.
    """

    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    sensor: RangeBearingSensor = field(default_factory=RangeBearingSensor)
    gate_chi2: float = CHI2_2DOF_999
    min_cov: float = 1e-12

    def __post_init__(self) -> None:
        if not self.gate_chi2 > 0:
            raise ValueError(f"EkfConfig.gate_chi2 must be positive, got {self.gate_chi2}")
        if not (math.isfinite(self.min_cov) and self.min_cov >= 0):
            raise ValueError(f"EkfConfig.min_cov must be finite and >= 0, got {self.min_cov}")
        o, s = self.odometry, self.sensor
        for name, value in (
            ("odometry.sigma_xy", o.sigma_xy),
            ("odometry.sigma_theta", o.sigma_theta),
            ("sensor.sigma_range", s.sigma_range),
            ("sensor.sigma_bearing", s.sigma_bearing),
            ("sensor.sigma_range_per_m", s.sigma_range_per_m),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"EkfConfig.{name} must be finite and >= 0, got {value}")
        if not (s.sigma_range > 0 and s.sigma_bearing > 0):
            raise ValueError("EkfConfig.sensor sigmas must be positive (R must be invertible)")


class EkfLocalizer:
    """One robot's EKF on one landmark map. Call :meth:`reset` before the first step.

    Args:
        config: the models and guards.
        landmarks: the map; a reading's ``index`` is a row of ``landmarks.xy``.
    """

    def __init__(self, config: EkfConfig, landmarks: LandmarkMap) -> None:
        self.config = config
        self.landmarks = landmarks
        self._xy = np.asarray(landmarks.xy, dtype=np.float64)
        self._Q = config.odometry.covariance()
        self._R = config.sensor.covariance()
        self.x = np.zeros(3)
        self.P = np.eye(3)
        self.rejected = 0
        """Readings rejected by the gate since the last :meth:`reset`."""
        self.last_rejected = 0
        """Readings rejected by the gate in the last :meth:`update`."""

    def reset(self, mean: ArrayLike, cov: ArrayLike) -> None:
        """Start at ``mean`` (3,) (x, y, θ; world frame) with covariance ``cov`` (3, 3).

        Raises ValueError for a wrong shape, a non-finite entry or a covariance that is not
        symmetric positive semi-definite (up to rounding).
        """
        m = np.asarray(mean, dtype=np.float64)
        c = np.asarray(cov, dtype=np.float64)
        if m.shape != (3,) or not np.all(np.isfinite(m)):
            raise ValueError(f"EkfLocalizer.reset: mean must be 3 finite numbers, got {m!r}")
        if c.shape != (3, 3) or not np.all(np.isfinite(c)):
            raise ValueError(f"EkfLocalizer.reset: cov must be a finite (3, 3) array, got {c!r}")
        scale = max(float(np.abs(c).max()), 1e-300)
        if not np.allclose(c, c.T, rtol=0.0, atol=1e-9 * scale):
            raise ValueError("EkfLocalizer.reset: cov is not symmetric")
        if float(np.linalg.eigvalsh(c).min()) < -1e-9 * scale:
            raise ValueError("EkfLocalizer.reset: cov is not positive semi-definite")
        self.x = np.array([m[0], m[1], float(wrap_angle(m[2]))])
        self.P = self._conditioned(c)
        self.rejected = 0
        self.last_rejected = 0

    def predict(self, u: ArrayLike) -> bool:
        """Apply the odometry increment ``u`` (3,) (dx, dy, dθ; robot frame of the current
        pose). Returns False, changing nothing, if ``u`` has a non-finite entry."""
        d = np.asarray(u, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(d)):
            return False
        F, G = jacobian_motion(self.x, d)
        self.x = motion_model(self.x, d)
        P = F @ self.P @ F.T + G @ self._Q @ G.T
        self.P = 0.5 * (P + P.T)
        return True

    def update(self, readings: LandmarkReadings) -> int:
        """Correct with each reading in turn; returns how many were accepted.

        ``readings.index`` (K,) are rows of the map (a row < 0 or past the map is
        ignored); ``readings.z`` (K, 2) are (range m, bearing rad). Non-finite readings are
        ignored; readings failing the gate are rejected and counted in
        :attr:`last_rejected` and :attr:`rejected`.
        """
        index = np.asarray(readings.index, dtype=np.int64).reshape(-1)
        z_all = np.asarray(readings.z, dtype=np.float64).reshape(-1, 2)
        if index.shape[0] != z_all.shape[0]:
            raise ValueError(
                f"EkfLocalizer.update: {index.shape[0]} indices for {z_all.shape[0]} readings"
            )
        usable = (index >= 0) & (index < self._xy.shape[0]) & np.isfinite(z_all).all(axis=1)
        accepted = rejected = 0
        x, P, R = self.x, self.P, self._R
        gate = self.config.gate_chi2
        per_reading = self.config.sensor.sigma_range_per_m != 0.0
        for k in np.flatnonzero(usable):
            if per_reading:
                R = self.config.sensor.reading_covariances(z_all[k, :1])[0]
            lm = self._xy[index[k]]
            z_hat = measure(x, lm[None, :])[0]
            if z_hat[0] < _MIN_RANGE:
                continue
            H, _ = jacobian_measurement(x, lm)
            nu = z_all[k] - z_hat
            nu[1] = wrap_angle(nu[1])
            PHt = P @ H.T
            S = H @ PHt + R
            S_inv = _inv2(S)
            d2 = float(nu @ S_inv @ nu)
            if not d2 <= gate:
                rejected += 1
                continue
            K = PHt @ S_inv
            x = x + K @ nu
            x[2] = wrap_angle(x[2])
            A = np.eye(3) - K @ H
            P = A @ P @ A.T + K @ R @ K.T
            accepted += 1
        self.x = x
        if accepted:
            self.P = self._conditioned(P)
        self.last_rejected = rejected
        self.rejected += rejected
        return accepted

    def step(self, u: ArrayLike | None, readings: LandmarkReadings) -> int:
        """:meth:`predict` with ``u`` (skipped when None, e.g. at step 0), then
        :meth:`update`; returns the number of readings accepted."""
        if u is not None:
            self.predict(u)
        return self.update(readings)

    def state(self) -> PoseEstimate:
        """The estimate: mean (3,), cov (3, 3), position_std (sqrt of the largest eigenvalue
        of the xy block, m), heading_std (sqrt of P_θθ, rad); ess is 1 (one Gaussian)."""
        xy = self.P[:2, :2]
        a, b, c = xy[0, 0], xy[0, 1], xy[1, 1]
        lam_max = 0.5 * (a + c) + math.sqrt(max(0.25 * (a - c) ** 2 + b * b, 0.0))
        return PoseEstimate(
            mean=self.x.copy(),
            cov=self.P.copy(),
            position_std=math.sqrt(max(lam_max, 0.0)),
            heading_std=math.sqrt(max(float(self.P[2, 2]), 0.0)),
            ess=1.0,
        )

    def nees(self, truth: ArrayLike) -> float:
        """Normalized estimation error squared ``eᵀ P⁻¹ e`` of the pose against ``truth``
        (3,), heading error wrapped. χ²(3) (mean 3) for a consistent filter."""
        t = np.asarray(truth, dtype=np.float64)
        e = self.x - t
        e[2] = wrap_angle(e[2])
        return float(e @ np.linalg.solve(self.P, e))

    def _conditioned(self, P: FloatArray) -> FloatArray:
        """P made exactly symmetric, its eigenvalues floored at ``min_cov``."""
        P = 0.5 * (P + P.T)
        floor = self.config.min_cov
        w, V = np.linalg.eigh(P)
        if float(w.min()) >= floor:
            return P
        P = (V * np.maximum(w, floor)) @ V.T
        return np.asarray(0.5 * (P + P.T), dtype=np.float64)


def _inv2(S: FloatArray) -> FloatArray:
    """Inverse of a symmetric positive-definite 2 × 2 matrix."""
    a, b, d = float(S[0, 0]), float(S[0, 1]), float(S[1, 1])
    det = a * d - b * b
    return np.array([[d, -b], [-b, a]]) / det
