"""Data association of the EKF-SLAM filter: Mahalanobis gates, descriptors, and the joint
compatibility branch and bound over one frame (see the :mod:`server.core.ekf_slam` docstring).

:class:`JointAssociation` is a base class of :class:`~server.core.ekf_slam.EkfSlam`, not
used alone.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..landmark_model import measure
from ..se2 import wrap_angle
from ..stats import chi2_cdf, chi2_quantile
from ..types import BoolArray, FloatArray, IntArray
from .readings import BY_GATE, BY_ID, NEW, REJECTED, Descriptor, SlamReadings
from .state import FilterState, _wrap_bearing_rows


class JointAssociation(FilterState):
    """Association of one frame's readings with the landmarks of the state."""

    def _innovation_covariances(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Predicted readings ẑ (L, 2), innovation covariances S (L, 2, 2) and Jacobians
        H (L, 2, 5) of every landmark: S_j = H_j P_j H_jᵀ + R with H_j = [H_x | H_l] at the
        best estimate, P_j the 5 × 5 robot-and-landmark block. Vectorized over L."""
        n_l = self.n_landmarks
        P = self._P
        x_r = self._x[:3]
        lm = self._x[3:].reshape(n_l, 2)
        z_hat = measure(x_r, lm)
        d = lm - x_r[:2]
        q = np.maximum((d * d).sum(axis=1), 1e-18)
        r = np.sqrt(q)
        H = np.zeros((n_l, 2, 5))
        H[:, 0, 0] = -d[:, 0] / r
        H[:, 0, 1] = -d[:, 1] / r
        H[:, 1, 0] = d[:, 1] / q
        H[:, 1, 1] = -d[:, 0] / q
        H[:, 1, 2] = -1.0
        H[:, :, 3:5] = -H[:, :, 0:2]
        rows = 3 + 2 * np.arange(n_l)
        Pj = np.empty((n_l, 5, 5))
        Pj[:, :3, :3] = P[:3, :3]
        P_rl = P[:3, 3:].reshape(3, n_l, 2).transpose(1, 0, 2)  # (L, 3, 2)
        Pj[:, :3, 3:] = P_rl
        Pj[:, 3:, :3] = P_rl.transpose(0, 2, 1)
        Pj[:, 3, 3] = P[rows, rows]
        Pj[:, 3, 4] = P[rows, rows + 1]
        Pj[:, 4, 3] = P[rows + 1, rows]
        Pj[:, 4, 4] = P[rows + 1, rows + 1]
        S = np.einsum("lab,lbc,ldc->lad", H, Pj, H) + self.R
        return z_hat, S, H

    def _descriptor_table(
        self, binary: bool, length: int
    ) -> tuple[IntArray, NDArray[np.float64] | NDArray[np.uint8]]:
        """Rows of the landmarks whose descriptor has this kind and length, and those
        descriptors stacked (float ones normalized to unit length); cached until the map
        changes."""
        key = (binary, length)
        if key not in self._desc_cache:
            rows = [
                j
                for j, d in enumerate(self._descriptors)
                if d is not None and (d.dtype == np.uint8) == binary and d.shape[0] == length
            ]
            table: NDArray[np.float64] | NDArray[np.uint8]
            if binary:
                table = np.array([self._descriptors[j] for j in rows], dtype=np.uint8)
            else:
                f = np.array([self._descriptors[j] for j in rows], dtype=np.float64)
                f = f.reshape(-1, length)
                table = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-300)
            self._desc_cache[key] = (np.array(rows, dtype=np.int64), table.reshape(-1, length))
        return self._desc_cache[key]

    def _descriptor_ok(self, reading: Descriptor | None) -> BoolArray:
        """Which landmarks a reading's descriptor allows as candidates, (L,): those without
        a descriptor, and those whose descriptor is of the same kind and length and close
        enough (unit-normalized L2 for floats, Hamming bits for uint8)."""
        ok = np.ones(self.n_landmarks, dtype=bool)
        if reading is None:
            return ok
        has = np.array([d is not None for d in self._descriptors], dtype=bool)
        ok[has] = False
        binary = reading.dtype == np.uint8
        rows, table = self._descriptor_table(binary, int(reading.shape[0]))
        if rows.size == 0:
            return ok
        if binary:
            bits = np.unpackbits(np.bitwise_xor(table, reading[None, :]), axis=1).sum(axis=1)
            ok[rows] = bits <= self.config.descriptor_max_hamming
        else:
            b = reading / max(float(np.linalg.norm(reading)), 1e-300)
            dist = np.linalg.norm(table - b[None, :], axis=1)
            ok[rows] = dist <= self.config.descriptor_max_distance
        return ok

    def _joint_gate(self, dof: int) -> float:
        """The χ²(dof) quantile at the probability of ``gate`` for 2 dof (memoized)."""
        if dof not in self._gates:
            self._gates[dof] = chi2_quantile(chi2_cdf(self.config.gate, 2), dof)
        return self._gates[dof]

    def _joint_nis(
        self, z: FloatArray, pairs: list[tuple[int, int]], z_hat: FloatArray, H_all: FloatArray
    ) -> float:
        """Joint NIS νᵀ S⁻¹ ν of readings ``z[a]`` paired with landmark rows ``j`` for
        ``(a, j)`` in ``pairs``: S = H P Hᵀ + R over the robot and those landmarks, so the
        common robot error (chiefly heading) is accounted for."""
        m = len(pairs)
        a_idx = np.array([a for a, _ in pairs])
        rows = np.array([j for _, j in pairs], dtype=np.int64)
        cols = self._touched(rows)
        H = np.zeros((2 * m, 3 + 2 * m))
        for b in range(m):
            H[2 * b : 2 * b + 2, :3] = H_all[rows[b], :, :3]
            H[2 * b : 2 * b + 2, 3 + 2 * b : 5 + 2 * b] = H_all[rows[b], :, 3:]
        S = H @ self._P[np.ix_(cols, cols)] @ H.T + self._stacked_R(z[a_idx])
        nu = (z[a_idx] - z_hat[rows]).ravel()
        nu = _wrap_bearing_rows(nu)
        return float(nu @ np.linalg.solve(S, nu))

    def _joint_assignment(
        self,
        z: FloatArray,
        candidates: list[list[int]],
        z_hat: FloatArray,
        H_all: FloatArray,
    ) -> list[int]:
        """Landmark row for each reading ``z`` (K, 2) without id, or -1.

        Joint compatibility branch and bound (Neira and Tardós 2001): the hypotheses pair
        each reading with one of its gated ``candidates`` (at most one reading per landmark)
        or with nothing, and are kept while their joint NIS stays inside the χ²(2m) quantile
        of the gate's probability. Of the hypotheses with the most pairings, only the
        pairings they all share are returned: a reading that several equally good
        hypotheses explain differently is ambiguous and stays unmatched. If the search
        exceeds ``max_hypotheses`` nodes, only readings with a single candidate that no
        other reading shares are matched.
        """
        k = len(candidates)
        out = [-1] * k
        if k == 0 or not any(candidates):
            return out
        flat = [j for c in candidates for j in c]
        if all(len(c) <= 1 for c in candidates) and len(flat) == len(set(flat)):
            pairs = [(a, c[0]) for a, c in enumerate(candidates) if c]
            if self._joint_nis(z, pairs, z_hat, H_all) <= self._joint_gate(2 * len(pairs)):
                for a, j in pairs:
                    out[a] = j
                return out
        best_m = 0
        best: list[tuple[int, ...]] = []
        nodes = 0
        budget = self.config.max_hypotheses
        assign: list[int] = []
        used: set[int] = set()

        def search(a: int, m: int) -> bool:
            """Extend ``assign`` from reading a; False once the node budget is spent."""
            nonlocal best_m, best, nodes
            if a == k:
                if m > best_m:
                    best_m, best = m, [tuple(assign)]
                elif m == best_m and m > 0:
                    best.append(tuple(assign))
                return True
            if m + (k - a) < best_m:
                return True
            for j in candidates[a]:
                if j in used:
                    continue
                nodes += 1
                if nodes > budget:
                    return False
                pairs = [(b, jb) for b, jb in enumerate(assign) if jb >= 0] + [(a, j)]
                if self._joint_nis(z, pairs, z_hat, H_all) <= self._joint_gate(2 * m + 2):
                    assign.append(j)
                    used.add(j)
                    ok = search(a + 1, m + 1)
                    assign.pop()
                    used.discard(j)
                    if not ok:
                        return False
            assign.append(-1)
            ok = search(a + 1, m)
            assign.pop()
            return ok

        if not search(0, 0):
            counts: dict[int, int] = {}
            for j in flat:
                counts[j] = counts.get(j, 0) + 1
            return [c[0] if len(c) == 1 and counts[c[0]] == 1 else -1 for c in candidates]
        margin = self.config.ambiguity_margin
        if margin is not None and len(best) > 1:
            nis = [
                self._joint_nis(z, [(a, j) for a, j in enumerate(h) if j >= 0], z_hat, H_all)
                for h in best
            ]
            lowest = min(nis)
            best = [h for h, v in zip(best, nis, strict=True) if v <= lowest + margin]
        for a in range(k):
            choices = {h[a] for h in best}
            if len(choices) == 1:
                out[a] = choices.pop()
        return out

    def _associate(self, readings: SlamReadings) -> tuple[IntArray, NDArray[np.int8], FloatArray]:
        """Landmark row (or -1) and outcome of each reading, and its d² against the prior."""
        k = len(readings)
        cfg = self.config
        row = np.full(k, -1, dtype=np.int64)
        kind = np.full(k, REJECTED, dtype=np.int8)
        d2_out = np.full(k, np.nan)
        if k == 0:
            return row, kind, d2_out
        n_l = self.n_landmarks
        z_hat, H_all = np.zeros((0, 2)), np.zeros((0, 2, 5))
        if n_l:
            z_hat, S, H_all = self._innovation_covariances()
            det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
            # d²_ij = ν_ijᵀ S_j⁻¹ ν_ij for every reading i and landmark j: (K, L)
            nu_r = readings.z[:, 0, None] - z_hat[None, :, 0]
            nu_b = wrap_angle(readings.z[:, 1, None] - z_hat[None, :, 1])
            s00 = S[None, :, 0, 0]
            if self.sensor.sigma_range_per_m != 0.0:  # R's range term per reading (K, L)
                var_r = self.sensor.range_sigmas(readings.z[:, 0]) ** 2
                s00 = (S[:, 0, 0] - self.R[0, 0])[None, :] + var_r[:, None]
                det = s00 * S[None, :, 1, 1] - (S[:, 0, 1] * S[:, 1, 0])[None, :]
            d2 = (
                S[None, :, 1, 1] * nu_r * nu_r
                - (S[None, :, 0, 1] + S[None, :, 1, 0]) * nu_r * nu_b
                + s00 * nu_b * nu_b
            ) / det
        else:
            d2 = np.zeros((k, 0))
        claimed = np.zeros(n_l, dtype=bool)
        seen_ids: dict[int, int] = {}
        # Readings with ids: matched through the id, one reading per landmark (the nearest).
        for i in np.flatnonzero(readings.ids >= 0).tolist():
            lid = int(readings.ids[i])
            j = self._row.get(lid, -1)
            if j < 0:
                if lid in seen_ids:  # a second reading of a landmark new in this frame
                    continue
                seen_ids[lid] = i
                kind[i] = NEW
                continue
            if cfg.id_gate is not None and d2[i, j] > cfg.id_gate:
                continue
            if claimed[j]:
                other = int(np.flatnonzero((row == j) & (kind == BY_ID))[0])
                if d2[i, j] >= d2[other, j]:
                    continue
                row[other], kind[other], d2_out[other] = -1, REJECTED, np.nan
            claimed[j] = True
            row[i], kind[i], d2_out[i] = j, BY_ID, d2[i, j]
        # Readings without ids: joint compatibility over the candidates inside the gate.
        unknown = np.flatnonzero(readings.ids < 0)
        if unknown.size:
            cand = np.ones((unknown.size, n_l), dtype=bool)
            for a, i in enumerate(unknown.tolist()):
                cand[a] = self._descriptor_ok(readings.descriptors[i])
            du = np.where(cand, d2[unknown], np.inf)
            best = du.min(axis=1) if n_l else np.full(unknown.size, np.inf)
            free = du.copy()
            free[:, claimed] = np.inf
            candidates = []  # gated landmark rows of each reading, nearest first
            for a in range(unknown.size):
                inside = np.flatnonzero(free[a] < cfg.gate)
                candidates.append(inside[np.argsort(free[a, inside])].tolist())
            pairs = self._joint_assignment(readings.z[unknown], candidates, z_hat, H_all)
            taken = claimed.copy()
            taken[[j for j in pairs if j >= 0]] = True
            for a, i in enumerate(unknown.tolist()):
                j = pairs[a]
                if j >= 0:
                    claimed[j] = True
                    row[i], kind[i], d2_out[i] = j, BY_GATE, free[a, j]
                elif best[a] > cfg.new_landmark_gate:
                    kind[i] = NEW
                elif cfg.exclusive_birth and taken[du[a] <= cfg.new_landmark_gate].all():
                    kind[i] = NEW  # every plausible landmark is another reading's
        return row, kind, d2_out
