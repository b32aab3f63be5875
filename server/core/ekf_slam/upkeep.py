"""Map upkeep of the EKF-SLAM filter: new landmarks from the inverse observation model,
confirmation after ``confirm_after`` sightings, and deletion of stale tentative landmarks.

:class:`MapUpkeep` is a base class of :class:`~server.core.ekf_slam.EkfSlam`, not used alone.
"""

from __future__ import annotations

import numpy as np

from ..landmark_model import inverse_measure, jacobian_inverse_measurement, measure
from ..types import BoolArray, FloatArray, IntArray
from .readings import Descriptor
from .state import FilterState


class MapUpkeep(FilterState):
    """Adding, confirming and deleting the landmarks of the state."""

    def _add_landmarks(
        self, z: FloatArray, ids: IntArray, descriptors: list[Descriptor | None]
    ) -> IntArray:
        """Append m landmarks from readings z (m, 2): l = g(x_r, z),
        P_ll = G_x P_rr G_xᵀ + G_z R G_zᵀ, P_l· = G_x P_r·. Returns their ids (m,)."""
        m = z.shape[0]
        n = self._x.shape[0]
        x_r = self._x[:3].copy()
        G_X = np.empty((2 * m, 3))
        noise = np.zeros((2 * m, 2 * m))
        xy = inverse_measure(x_r, z)
        for a in range(m):
            G_x, G_z = jacobian_inverse_measurement(x_r, z[a])
            if self.config.first_estimates:
                # ∂g/∂θ = J (l − p); FEJ takes p at the linearization point p_lin.
                G_x[0, 2] = -(xy[a, 1] - self._p_lin[1])
                G_x[1, 2] = xy[a, 0] - self._p_lin[0]
            G_X[2 * a : 2 * a + 2] = G_x
            noise[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = G_z @ self._reading_R(z[a]) @ G_z.T
        P_lx = G_X @ self._P[:3, :]  # (2m, n)
        P_new = np.empty((n + 2 * m, n + 2 * m))
        P_new[:n, :n] = self._P
        P_new[n:, :n] = P_lx
        P_new[:n, n:] = P_lx.T
        ll = P_lx[:, :3] @ G_X.T + noise
        P_new[n:, n:] = 0.5 * (ll + ll.T)
        self._P = P_new
        self._x = np.concatenate([self._x, xy.ravel()])
        self._l_first = np.concatenate([self._l_first, xy])
        new_ids = np.empty(m, dtype=np.int64)
        for a in range(m):
            lid = int(ids[a])
            if lid < 0:
                lid = self._next_id
            self._next_id = max(self._next_id, lid + 1)
            new_ids[a] = lid
        self._ids = np.concatenate([self._ids, new_ids])
        self._obs = np.concatenate([self._obs, np.ones(m, dtype=np.int64)])
        self._expected = np.concatenate([self._expected, np.zeros(m, dtype=np.int64)])
        self._confirmed = np.concatenate(
            [self._confirmed, np.full(m, self.config.confirm_after <= 1)]
        )
        self._descriptors.extend(descriptors)
        self._desc_cache.clear()
        for a in range(m):
            self._row[int(new_ids[a])] = (n - 3) // 2 + a  # n = 3 + 2L before the append
        return new_ids

    def _predicted_visible(self, rows: IntArray) -> BoolArray:
        """Whether landmarks ``rows`` are inside the sensor's view from the current pose,
        shrunk by ``visibility_margin`` standard deviations of range and bearing."""
        lm = self._x[3:].reshape(-1, 2)[rows]
        z_hat = measure(self._x[:3], lm)
        var = self._P[3 + 2 * rows, 3 + 2 * rows] + self._P[4 + 2 * rows, 4 + 2 * rows]
        sd = np.sqrt(var + self._P[0, 0] + self._P[1, 1])
        r = z_hat[:, 0]
        sd_b = np.sqrt(sd * sd / np.maximum(r * r, 1e-18) + self._P[2, 2])
        m = self.config.visibility_margin
        s = self.sensor
        return np.asarray(
            (r - m * sd >= s.min_range)
            & (r + m * sd <= s.max_range)
            & (np.abs(z_hat[:, 1]) + m * sd_b <= s.fov / 2.0)
        )

    def _upkeep(self, seen: BoolArray, *, created: int) -> tuple[int, ...]:
        """Confirm landmarks sighted often enough; delete stale tentative ones."""
        cfg = self.config
        self._confirmed |= self._obs >= cfg.confirm_after
        n_old = self.n_landmarks - created
        tentative = np.flatnonzero(~self._confirmed[:n_old])
        if tentative.size == 0:
            return ()
        vis = self._predicted_visible(tentative)
        self._expected[tentative[vis | seen[tentative]]] += 1
        stale = tentative[self._expected[tentative] >= cfg.delete_after]
        if stale.size == 0:
            return ()
        deleted = tuple(int(i) for i in self._ids[stale])
        self._delete(stale)
        self.association_stats.deleted_landmarks += len(deleted)
        return deleted

    def _delete(self, rows: IntArray) -> None:
        """Remove landmarks ``rows`` and their rows and columns of x and P."""
        keep_lm = np.ones(self.n_landmarks, dtype=bool)
        keep_lm[rows] = False
        keep = np.concatenate([np.ones(3, dtype=bool), np.repeat(keep_lm, 2)])
        self._x = self._x[keep]
        self._P = self._P[np.ix_(keep, keep)]
        self._ids = self._ids[keep_lm]
        self._l_first = self._l_first[keep_lm]
        self._obs = self._obs[keep_lm]
        self._expected = self._expected[keep_lm]
        self._confirmed = self._confirmed[keep_lm]
        self._descriptors = [d for d, k in zip(self._descriptors, keep_lm, strict=True) if k]
        self._desc_cache.clear()
        self._row = {int(lid): j for j, lid in enumerate(self._ids)}
