"""The state of the EKF-SLAM filter: x, P and the per-landmark bookkeeping, the accessors,
and the noise and index helpers that the update, the association and the upkeep share.

:class:`FilterState` is the base class of :class:`~server.core.ekf_slam.EkfSlam` (its
constructor is the filter's), not used alone.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..landmark_model import RangeBearingSensor
from ..motion import OdometryNoise
from ..se2 import wrap_angle
from ..types import FloatArray, IntArray
from .config import EkfSlamConfig
from .readings import AssociationStats, Descriptor, LandmarkEstimates


def _wrap_bearing_rows(v: FloatArray) -> FloatArray:
    """Wrap every odd entry (the bearings) of a stacked (2k,) innovation."""
    v[1::2] = wrap_angle(v[1::2])
    return v


class FilterState:
    """The state, constructor and accessors of :class:`~server.core.ekf_slam.EkfSlam`."""

    def __init__(
        self,
        *,
        odometry: OdometryNoise,
        sensor: RangeBearingSensor,
        start_pose: ArrayLike = (0.0, 0.0, 0.0),
        start_cov: ArrayLike | None = None,
        config: EkfSlamConfig | None = None,
    ) -> None:
        pose = np.asarray(start_pose, dtype=np.float64)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise ValueError(f"start_pose must be 3 finite numbers, got {pose.tolist()}")
        cov = np.eye(3) * 1e-12 if start_cov is None else np.asarray(start_cov, dtype=np.float64)
        if cov.shape != (3, 3) or not np.isfinite(cov).all():
            raise ValueError(f"start_cov must be a finite (3, 3) matrix, got shape {cov.shape}")
        if not np.allclose(cov, cov.T) or np.linalg.eigvalsh(cov).min() < 0:
            raise ValueError("start_cov must be symmetric positive semi-definite")
        self.config = config if config is not None else EkfSlamConfig()
        self.odometry = odometry
        self.sensor = sensor
        self.Q = odometry.covariance() * self.config.odometry_inflation
        """Odometry increment noise covariance (3, 3)."""
        self.R = sensor.covariance()
        """Range-bearing noise covariance per reading (2, 2) (at zero range: with
        ``sensor.sigma_range_per_m`` > 0 a reading's own is :meth:`_reading_R`'s)."""
        self._x = np.array([pose[0], pose[1], float(wrap_angle(pose[2]))])
        self._P = cov.copy()
        self._work = np.empty((0, 0))
        """Scratch (n, n) for the covariance update, reused while n stays the same."""
        self._p_lin = self._x[:2].copy()
        """Robot position of the last prediction: the FEJ linearization point, (2,)."""
        self._l_first = np.zeros((0, 2))
        """First estimate of each landmark, (L, 2) (FEJ)."""
        self._ids = np.zeros(0, dtype=np.int64)
        self._obs = np.zeros(0, dtype=np.int64)
        self._expected = np.zeros(0, dtype=np.int64)
        self._confirmed = np.zeros(0, dtype=bool)
        self._descriptors: list[Descriptor | None] = []
        self._desc_cache: dict[
            tuple[bool, int], tuple[IntArray, NDArray[np.float64] | NDArray[np.uint8]]
        ] = {}
        self._row: dict[int, int] = {}
        self._next_id = 0
        self.association_stats = AssociationStats()
        self._gates: dict[int, float] = {}

    # ------------------------------------------------------------------ accessors

    @property
    def n_landmarks(self) -> int:
        return int(self._ids.shape[0])

    @property
    def x(self) -> FloatArray:
        """The state x, shape (n,): a read-only view, valid until the next step."""
        view = self._x.view()
        view.flags.writeable = False
        return view

    @property
    def P(self) -> FloatArray:
        """The covariance P, shape (n, n): a read-only view, valid until the next step."""
        view = self._P.view()
        view.flags.writeable = False
        return view

    @property
    def state(self) -> FloatArray:
        """A copy of x, shape (n,)."""
        return self._x.copy()

    @property
    def covariance(self) -> FloatArray:
        """A copy of P, shape (n, n)."""
        return self._P.copy()

    @property
    def pose(self) -> FloatArray:
        """Robot pose estimate T_world_robot, (3,)."""
        return self._x[:3].copy()

    @property
    def pose_cov(self) -> FloatArray:
        """Covariance of the robot pose P_rr, (3, 3)."""
        return self._P[:3, :3].copy()

    def landmarks(self) -> LandmarkEstimates:
        """Every landmark in the state, tentative ones included (filter by ``confirmed``).

        Returns:
            The map part of the state (:class:`LandmarkEstimates`): ids (L,), positions
            (L, 2) and covariances (L, 2, 2) in the world frame, sightings (L,), whether
            each is confirmed (L,), and the descriptors (L entries).
        """
        n_l = self.n_landmarks
        rows = 3 + 2 * np.arange(n_l)
        cov = np.empty((n_l, 2, 2))
        cov[:, 0, 0] = self._P[rows, rows]
        cov[:, 0, 1] = self._P[rows, rows + 1]
        cov[:, 1, 0] = self._P[rows + 1, rows]
        cov[:, 1, 1] = self._P[rows + 1, rows + 1]
        return LandmarkEstimates(
            ids=self._ids.copy(),
            xy=self._x[3:].reshape(n_l, 2).copy(),
            cov=cov,
            observations=self._obs.copy(),
            confirmed=self._confirmed.copy(),
            descriptors=tuple(self._descriptors),
        )

    def nees(self, true_pose: ArrayLike) -> float:
        """NEES of the robot pose, eᵀ P_rr⁻¹ e with e = true − x_r (heading wrapped).

        Args:
            true_pose: The true pose (x, y, θ), world frame. Shape (3,).

        Returns:
            The NEES, χ²(3)-distributed when the filter is consistent.
        """
        t = np.asarray(true_pose, dtype=np.float64)
        if t.shape != (3,):
            raise ValueError(f"true_pose must have shape (3,), got {t.shape}")
        e = t - self._x[:3]
        e[2] = wrap_angle(e[2])
        return float(e @ np.linalg.solve(self._P[:3, :3], e))

    # ------------------------------------------------------------------ noise and indices

    def _reading_R(self, z: FloatArray) -> FloatArray:
        """R (2, 2) of one reading z (2,): its range sigma at its measured range."""
        if self.sensor.sigma_range_per_m == 0.0:
            return self.R
        return self.sensor.reading_covariances(z[:1])[0]

    def _stacked_R(self, z: FloatArray) -> FloatArray:
        """Block-diagonal R (2k, 2k) of readings z (k, 2)."""
        k = z.shape[0]
        if self.sensor.sigma_range_per_m == 0.0:
            return np.asarray(np.kron(np.eye(k), self.R), dtype=np.float64)
        R = np.zeros((2 * k, 2 * k))
        i = np.arange(k)
        R[2 * i, 2 * i] = self.sensor.range_sigmas(z[:, 0]) ** 2
        R[2 * i + 1, 2 * i + 1] = self.sensor.sigma_bearing**2
        return R

    def _touched(self, rows: IntArray) -> IntArray:
        """State indices of the robot and landmarks ``rows``: (3 + 2k,)."""
        return np.concatenate([np.arange(3), (3 + 2 * rows[:, None] + np.arange(2)).ravel()])
