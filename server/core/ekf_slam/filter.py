"""The EKF-SLAM filter :class:`EkfSlam`: prediction, the stacked (iterated, FEJ) update and
its Jacobians.

The model is in the :mod:`server.core.ekf_slam` docstring. The state, the constructor and
the accessors are in :mod:`.state`, the association in :mod:`.association`, the map
upkeep in :mod:`.upkeep`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ..landmark_model import jacobian_measurement, measure
from ..motion import jacobian_motion, motion_model
from ..se2 import wrap_angle
from ..types import FloatArray, IntArray
from .association import JointAssociation
from .readings import BY_GATE, BY_ID, NEW, REJECTED, SlamReadings, UpdateResult
from .state import _wrap_bearing_rows
from .upkeep import MapUpkeep


class EkfSlam(JointAssociation, MapUpkeep):
    """EKF-SLAM over a planar robot pose and 2-D point landmarks (see the module docstring).

    The filter never samples, reads clocks or does I/O; it starts with no landmarks.

    Args:
        odometry: Noise of the odometry increments (Q; times ``config.odometry_inflation``).
        sensor: The range-bearing sensor: its noise (R) and field of view.
        start_pose: The robot's start pose (x, y, θ), world frame, metres and radians.
            Shape (3,).
        start_cov: Its covariance, shape (3, 3), symmetric positive semi-definite; None
            is 1e-12 I (a pose that anchors the map).
        config: Association, upkeep and estimation switches; None is ``EkfSlamConfig()``.
    """

    # ------------------------------------------------------------------ predict

    def predict(self, u: ArrayLike) -> None:
        """Propagate with the odometry increment ``u``: x_r ← x_r ⊕ u,
        P_rr ← F P_rr Fᵀ + G Q Gᵀ, P_rl ← F P_rl. O(n).

        Args:
            u: Increment (dx, dy, dθ) in the robot frame of the previous pose, metres and
                radians. Shape (3,), finite (else ValueError).

        F = ∂f/∂x_r and G = ∂f/∂u from :func:`~server.core.motion.jacobian_motion`; with
        ``first_estimates`` the heading column of F is J (p̂_{k+1|k} − p̂_{k|k−1}), between
        predicted positions, instead of J (p̂_{k+1|k} − p̂_{k|k}).
        """
        d = np.asarray(u, dtype=np.float64)
        if d.shape != (3,) or not np.isfinite(d).all():
            raise ValueError(f"odometry u must be 3 finite numbers (dx, dy, dtheta), got {d!r}")
        F, G = self.motion_jacobians(d)
        self._x[:3] = motion_model(self._x[:3], d)
        self._p_lin = self._x[:2].copy()
        P = self._P
        P[:3, :3] = F @ P[:3, :3] @ F.T + G @ self.Q @ G.T
        if P.shape[0] > 3:
            P_rl = F @ P[:3, 3:]
            P[:3, 3:] = P_rl
            P[3:, :3] = P_rl.T

    # ------------------------------------------------------------------ update

    def update(self, readings: SlamReadings) -> UpdateResult:
        """Correct with one frame of readings; initialize new landmarks; upkeep the map.

        Args:
            readings: One frame of K readings at the current (predicted) pose, validated:
                ``z`` (K, 2) range (m) and bearing (rad, robot frame), ``ids`` (K,) the
                landmark id or -1 when unknown, ``descriptors`` K entries (None where
                there is none). Anything but :class:`SlamReadings` raises TypeError.

        Returns:
            What the update did (:class:`UpdateResult`): per reading (K,), the id of the
            landmark it was matched to or created (-1: rejected), its outcome (REJECTED,
            BY_ID, BY_GATE, NEW) and its d² against the prior; the NIS of the stacked
            update with its dof (2 × matched readings); the ids of the tentative landmarks
            deleted after this frame.

        Matched readings are stacked into one update (S is 2k × 2k). The covariance uses the
        Joseph form because it holds for any gain K (here the iterated gain with the FEJ
        mismatch noise) and stays symmetric, where P − K H P drifts from symmetry and can
        turn indefinite when 8 mm readings meet a metre-wide prior. With M = P Hᵀ it expands
        to P − K Mᵀ − M Kᵀ + K S Kᵀ, evaluated as one symmetric rank-4k product: O(n² k),
        and no n × n inverse.
        New landmarks are initialized from the posterior robot pose; one created from a
        reading without id gets the next id above every id the filter has seen.
        """
        if not isinstance(readings, SlamReadings):
            raise TypeError(f"readings must be SlamReadings, got {type(readings).__name__}")
        stats = self.association_stats
        row, kind, d2 = self._associate(readings)
        matched = np.flatnonzero(row >= 0)
        nis, dof = math.nan, 2 * int(matched.size)
        if matched.size:
            scale = np.ones(matched.size)
            if self.config.robust_d2 is not None:
                scale = np.maximum(1.0, d2[matched] / self.config.robust_d2)
            nis = self._correct(row[matched], readings.z[matched], scale)
            self._obs[row[matched]] += 1
        landmark_id = np.full(len(readings), -1, dtype=np.int64)
        landmark_id[matched] = self._ids[row[matched]]
        new = np.flatnonzero(kind == NEW)
        if new.size:
            landmark_id[new] = self._add_landmarks(
                readings.z[new],
                readings.ids[new],
                [readings.descriptors[i] for i in new.tolist()],
            )
        stats.by_id += int((kind == BY_ID).sum())
        stats.by_gate += int((kind == BY_GATE).sum())
        stats.new += int(new.size)
        stats.rejected += int((kind == REJECTED).sum())
        seen = np.zeros(self.n_landmarks, dtype=bool)
        seen[row[matched]] = True
        deleted = self._upkeep(seen, created=new.size)
        return UpdateResult(
            landmark_id=landmark_id, kind=kind, d2=d2, nis=nis, dof=dof, deleted=deleted
        )

    def _jacobian(
        self, rows: IntArray, x_c: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Predicted readings h (2k,), Jacobian H (2k, 3 + 2k) restricted to the touched
        entries [robot, landmark rows...] and the FEJ mismatch ΔH_θ (2k,), linearized at the
        touched state ``x_c`` (3 + 2k,).

        H_x, H_l come from :func:`~server.core.landmark_model.jacobian_measurement`. With
        ``first_estimates`` the heading column is ∂h/∂θ = −H_l J (l₁ − p_lin) instead of
        −H_l J (l − p) = (0, −1), where l₁ is the landmark's first estimate.
        """
        k = rows.shape[0]
        H = np.zeros((2 * k, 3 + 2 * k))
        h = np.empty(2 * k)
        dH = np.zeros(2 * k)
        pose = x_c[:3]
        for a in range(k):
            l_a = x_c[3 + 2 * a : 5 + 2 * a]
            H_x, H_l = jacobian_measurement(pose, l_a)
            if self.config.first_estimates:
                d = self._l_first[rows[a]] - self._p_lin
                fej_column = -H_l @ np.array([-d[1], d[0]])
                dH[2 * a : 2 * a + 2] = fej_column - H_x[:, 2]
                H_x[:, 2] = fej_column
            H[2 * a : 2 * a + 2, :3] = H_x
            H[2 * a : 2 * a + 2, 3 + 2 * a : 5 + 2 * a] = H_l
            h[2 * a : 2 * a + 2] = measure(pose, l_a[None])[0]
        return h, H, dH

    def measurement_jacobian(self, landmark_ids: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The filter's stacked readings model at the current state.

        Args:
            landmark_ids: Ids of k landmarks in the state (ValueError otherwise). Shape (k,).

        Returns:
            ``(h, H)``: the predicted readings h (2k,), range and bearing (robot frame) per
            landmark, and their Jacobian H = ∂h/∂x (2k, n), with the FEJ heading columns
            when ``first_estimates`` is on.
        """
        wanted = [int(i) for i in np.asarray(landmark_ids).ravel()]
        missing = [i for i in wanted if i not in self._row]
        if missing:
            raise ValueError(f"no landmark with id {missing[0]} in the state")
        rows = np.array([self._row[i] for i in wanted], dtype=np.int64)
        cols = self._touched(rows)
        h, H_c, _ = self._jacobian(rows, self._x[cols])
        H = np.zeros((2 * rows.shape[0], self._x.shape[0]))
        H[:, cols] = H_c
        return h, H

    def motion_jacobians(self, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The filter's motion Jacobians at the current state.

        Args:
            u: Odometry increment (dx, dy, dθ), robot frame of the current pose. Shape (3,).

        Returns:
            ``(F, G)``: F = ∂f/∂x_r and G = ∂f/∂u, each (3, 3), with the FEJ heading column
            of F when ``first_estimates`` is on (see :meth:`predict`).
        """
        d = np.asarray(u, dtype=np.float64)
        F, G = jacobian_motion(self._x[:3], d)
        if self.config.first_estimates:
            new = motion_model(self._x[:3], d)
            F[0, 2] = -(new[1] - self._p_lin[1])
            F[1, 2] = new[0] - self._p_lin[0]
        return F, G

    def _correct(self, rows: IntArray, z: FloatArray, scale: FloatArray | None = None) -> float:
        """The stacked (iterated) EKF update with readings ``z`` (k, 2) of landmark ``rows``
        (k,), reading a's noise R times ``scale[a]`` (default 1). Returns the NIS νᵀ S⁻¹ ν at
        the prior (with the scaled noise).

        Iterated EKF: x_{i+1} = x₀ + K_i (z − h(x_i) − H_i (x₀ − x_i)), K_i = P H_iᵀ S_i⁻¹;
        only the 3 + 2k touched entries are re-linearized, each pass costs O(n k).
        """
        cols = self._touched(rows)
        P = self._P
        P_c = P[:, cols]  # P Eᵀ (n, 3 + 2k), E selecting the touched entries
        P_cc = P_c[cols]
        x0 = self._x[cols].copy()
        z_flat = z.ravel()
        R = self._stacked_R(z)
        if scale is not None:  # block a times scale[a] (R is block-diagonal)
            R = R * np.repeat(scale, 2)[:, None]
        x_i = x0.copy()
        nis = math.nan
        for it in range(self.config.iterations):
            h, H, dH = self._jacobian(rows, x_i)
            if it == 0 and self.config.first_estimates and self.config.fej_compensation:
                R = R + P[2, 2] * np.outer(dH, dH)
            step = x0 - x_i
            step[2] = float(wrap_angle(step[2]))
            nu = _wrap_bearing_rows(z_flat - h) - H @ step
            M = P_c @ H.T  # P Hᵀ (n, 2k)
            S = H @ P_cc @ H.T + R
            S = 0.5 * (S + S.T)
            w = np.linalg.solve(S, nu)  # S⁻¹ ν
            if it == 0:
                nis = float(nu @ w)
            dx = M @ w  # K ν
            if it + 1 < self.config.iterations:
                x_i = x0 + dx[cols]
                x_i[2] = float(wrap_angle(x_i[2]))
        K = np.linalg.solve(S, M.T).T  # P Hᵀ S⁻¹ (n, 2k)
        self._x += dx
        self._x[2] = float(wrap_angle(self._x[2]))
        # Joseph form, expanded: (I − K H) P (I − K H)ᵀ + K R Kᵀ = P − K Mᵀ − M Kᵀ + K S Kᵀ
        # = P − (K Cᵀ + C Kᵀ) with C = M − ½ K S; one (n × 4k)(4k × n) product, in place.
        C = M - 0.5 * (K @ S)
        n = P.shape[0]
        if self._work.shape != (n, n):
            self._work = np.empty((n, n))
        np.matmul(np.hstack([K, C]), np.hstack([C, K]).T, out=self._work)
        np.subtract(P, self._work, out=P)
        return nis
