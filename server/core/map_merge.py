"""Merging a mapping session's landmarks into an existing landmark map.

A mapping session (EKF-SLAM) that ran in a mapped area saw some of the map's landmarks
again and perhaps a few new ones; it saw nothing of the rest. :func:`merge_landmarks`
keeps every landmark of the map, fuses each one the session saw again with the session's
estimate, and appends the session's new landmarks:

1. *Association*, one to one: session landmark i and map landmark j are candidates when
   their Mahalanobis distance under both covariances,
   ``d² = (x_i − x_j)ᵀ (P_i + P_j)⁻¹ (x_i − x_j)``, is inside the χ²(2) gate and, where
   both carry descriptors of one length, their unit descriptors are within
   ``max_descriptor_distance``. Pairs are then taken greedily, pairs of the same id first
   (a robot that reads landmark ids names the landmark itself), then by increasing d²: a
   global nearest neighbour.
2. *Fusion* of a matched pair, in information form: ``P = (P_i⁻¹ + P_j⁻¹)⁻¹``,
   ``x = P (P_i⁻¹ x_i + P_j⁻¹ x_j)``; observations are summed; the map's id is kept.
3. Unmatched session landmarks are appended, keeping their own id where the map does
   not use it, else with a fresh id the map does not use.

A map landmark stored without a covariance (or with one that is not finite and positive
definite) is taken as ``default_sigma`` in x and y for the gate and the fusion.

Positions are in the map's world frame (the session's frame is the map's: its start pose
anchors it there); covariances (L, 2, 2) in m². Pure numpy; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from .stats import chi2_quantile
from .types import FloatArray, IntArray

MAX_LANDMARK_ID = 2**62
"""Largest landmark id handed out (the REST schema's bound)."""
MAX_OBSERVATIONS = 2**62
"""Summed observation counts are capped here (they stay within a signed 64-bit int)."""


@dataclass(frozen=True, kw_only=True)
class MergeConfig:
    gate_probability: float = 0.99
    """Probability mass of the χ²(2) association gate."""
    default_sigma: float = 0.1
    """Standard deviation (m, per axis) of a map landmark stored without a covariance."""
    max_descriptor_distance: float = 0.7
    """Largest distance between unit descriptors of a pair (where both have one)."""


@dataclass(frozen=True, kw_only=True)
class MapLandmarks:
    """Landmarks to merge. ``ids``: (L,) int64; ``xy``: (L, 2) world frame, m; ``cov``:
    (L, 2, 2) m², NaN where unknown; ``observations``: (L,) int64; ``descriptors``: L
    entries (1-D arrays, or None where a landmark has none), or empty for none at all."""

    ids: IntArray
    xy: FloatArray
    cov: FloatArray
    observations: IntArray
    descriptors: tuple[NDArray[np.floating] | None, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @classmethod
    def build(
        cls,
        ids: object,
        xy: object,
        cov: object | None = None,
        observations: object | None = None,
        descriptors: tuple[NDArray[np.floating] | None, ...] = (),
    ) -> MapLandmarks:
        i = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = i.shape[0]
        c = np.full((n, 2, 2), np.nan) if cov is None else np.asarray(cov, dtype=np.float64)
        o = np.zeros(n, np.int64) if observations is None else np.asarray(observations, np.int64)
        return cls(
            ids=i,
            xy=np.asarray(xy, dtype=np.float64).reshape(n, 2),
            cov=c.reshape(n, 2, 2),
            observations=o.reshape(n),
            descriptors=tuple(descriptors),
        )


@dataclass(frozen=True, kw_only=True)
class MergeResult:
    """The merged map: the map's landmarks in their order (fused or kept), then the new
    ones. ``map_row``: (M,) the row of ``existing`` each came from, -1 for a new one;
    ``session_row``: (M,) the session's row fused into it or appended, -1 if unseen.
    ``cov`` is NaN where a kept landmark had none."""

    ids: IntArray
    xy: FloatArray
    cov: FloatArray
    observations: IntArray
    map_row: IntArray
    session_row: IntArray

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def matched(self) -> int:
        """Map landmarks the session saw again (fused)."""
        return int(np.count_nonzero((self.map_row >= 0) & (self.session_row >= 0)))

    @property
    def added(self) -> int:
        """Session landmarks new to the map (appended)."""
        return int(np.count_nonzero(self.map_row < 0))

    @property
    def kept(self) -> int:
        """Map landmarks the session did not see (kept as they were)."""
        return int(np.count_nonzero(self.session_row < 0))


def usable_cov(cov: FloatArray, default_sigma: float) -> FloatArray:
    """``cov`` (L, 2, 2) with every entry that is not finite, symmetric and positive
    definite replaced by ``default_sigma² I``."""
    out = np.array(cov, dtype=np.float64, copy=True).reshape(-1, 2, 2)
    a, b, b2, c = out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1]
    with np.errstate(invalid="ignore", over="ignore"):
        ok = (
            np.isfinite(out).all(axis=(1, 2))
            & (a > 0.0)
            & (np.abs(b - b2) <= 1e-9 * (np.abs(a) + np.abs(c)))
            & (a * c - b * b > 0.0)
        )
    out[~ok] = default_sigma**2 * np.eye(2)
    return out


def _unit(d: NDArray[np.floating] | None) -> FloatArray | None:
    if d is None:
        return None
    v = np.asarray(d, dtype=np.float64).reshape(-1)
    norm = float(np.linalg.norm(v))
    return v / norm if v.size and np.isfinite(norm) and norm > 0.0 else None


def _max_eig(p: FloatArray) -> FloatArray:
    a, b, c = p[:, 0, 0], p[:, 0, 1], p[:, 1, 1]
    return np.asarray(0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b))


def associate(
    existing: MapLandmarks, session: MapLandmarks, config: MergeConfig | None = None
) -> tuple[IntArray, IntArray]:
    """One-to-one pairs ``(session_rows, map_rows)`` as described in the module docstring.

    Candidates come from a window sorted on x, so the cost is about O((S + E) log E)
    plus the candidates examined, not O(S × E)."""
    cfg = config or MergeConfig()
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(existing) == 0 or len(session) == 0:
        return empty
    gate = chi2_quantile(cfg.gate_probability, 2)
    pe = usable_cov(existing.cov, cfg.default_sigma)
    ps = usable_cov(session.cov, cfg.default_sigma)
    ex = existing.xy
    finite_e = np.flatnonzero(np.isfinite(ex).all(axis=1))
    order = finite_e[np.argsort(ex[finite_e, 0], kind="stable")]
    xs = ex[order, 0]
    reach_e = float(_max_eig(pe).max())
    reach_s = _max_eig(ps)
    ud_e = [_unit(d) for d in existing.descriptors] if existing.descriptors else None
    ud_s = [_unit(d) for d in session.descriptors] if session.descriptors else None

    cand_i: list[IntArray] = []
    cand_j: list[IntArray] = []
    cand_d2: list[FloatArray] = []
    for i in range(len(session)):
        p = session.xy[i]
        if not np.isfinite(p).all():
            continue
        r = float(np.sqrt(gate * (reach_s[i] + reach_e)))
        lo, hi = np.searchsorted(xs, p[0] - r), np.searchsorted(xs, p[0] + r, side="right")
        j = order[lo:hi]
        j = j[np.abs(ex[j, 1] - p[1]) <= r]
        if j.size == 0:
            continue
        s = pe[j] + ps[i]
        dx, dy = ex[j, 0] - p[0], ex[j, 1] - p[1]
        a, b, c = s[:, 0, 0], s[:, 0, 1], s[:, 1, 1]
        d2 = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / (a * c - b * b)
        ok = d2 <= gate
        u = None if ud_s is None else ud_s[i]
        if ud_e is not None and u is not None:
            for k in np.flatnonzero(ok):
                v = ud_e[int(j[k])]
                if v is not None and v.shape == u.shape:
                    ok[k] = float(np.linalg.norm(u - v)) <= cfg.max_descriptor_distance
        if ok.any():
            cand_i.append(np.full(int(ok.sum()), i, dtype=np.int64))
            cand_j.append(j[ok].astype(np.int64))
            cand_d2.append(d2[ok])
    if not cand_i:
        return empty
    ci, cj, cd = np.concatenate(cand_i), np.concatenate(cand_j), np.concatenate(cand_d2)
    same_id = session.ids[ci] == existing.ids[cj]
    rank = np.lexsort((cd, ~same_id))  # same id first, then nearest
    used_s: set[int] = set()
    used_e: set[int] = set()
    out_s: list[int] = []
    out_e: list[int] = []
    for k in rank.tolist():
        si, ej = int(ci[k]), int(cj[k])
        if si in used_s or ej in used_e:
            continue
        used_s.add(si)
        used_e.add(ej)
        out_s.append(si)
        out_e.append(ej)
    return np.array(out_s, dtype=np.int64), np.array(out_e, dtype=np.int64)


def fuse(
    x_a: FloatArray, p_a: FloatArray, x_b: FloatArray, p_b: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Information-weighted fusion of K pairs of estimates: ``x_a``, ``x_b`` (K, 2),
    ``p_a``, ``p_b`` (K, 2, 2) positive definite. Returns ``(x, P)``."""
    i_a, i_b = np.linalg.inv(p_a), np.linalg.inv(p_b)
    p = np.linalg.inv(i_a + i_b)
    p = 0.5 * (p + np.swapaxes(p, 1, 2))  # symmetric to round-off
    info = np.einsum("kij,kj->ki", i_a, x_a) + np.einsum("kij,kj->ki", i_b, x_b)
    return np.einsum("kij,kj->ki", p, info), p


def fresh_ids(taken: set[int], wanted: IntArray, *, max_id: int = MAX_LANDMARK_ID) -> IntArray:
    """An id for each of ``wanted`` (K,) that is not in ``taken`` nor given twice: the
    wanted id itself where it is free and in [0, max_id], else the next free one above
    the largest id in use (or, past ``max_id``, the smallest free one)."""
    used = set(taken)
    out = np.empty(wanted.shape[0], dtype=np.int64)
    nxt = max(used, default=-1) + 1
    gap = 0
    for k, w in enumerate(wanted.tolist()):
        if 0 <= w <= max_id and w not in used:
            lid = w
            nxt = max(nxt, w + 1)
        else:
            while nxt <= max_id and nxt in used:
                nxt += 1
            if nxt <= max_id:
                lid = nxt
            else:
                while gap in used:
                    gap += 1
                lid = gap
        used.add(lid)
        out[k] = lid
    return out


def merge_landmarks(
    existing: MapLandmarks, session: MapLandmarks, config: MergeConfig | None = None
) -> MergeResult:
    """Merge ``session``'s landmarks into ``existing`` (see the module docstring)."""
    cfg = config or MergeConfig()
    s_rows, e_rows = associate(existing, session, cfg)
    n_e = len(existing)
    ids = existing.ids.copy()
    xy = existing.xy.copy()
    cov = existing.cov.copy()
    obs = existing.observations.copy()
    session_row = np.full(n_e, -1, dtype=np.int64)
    if s_rows.size:
        pe = usable_cov(existing.cov[e_rows], cfg.default_sigma)
        ps = usable_cov(session.cov[s_rows], cfg.default_sigma)
        x, p = fuse(existing.xy[e_rows], pe, session.xy[s_rows], ps)
        xy[e_rows], cov[e_rows] = x, p
        o_e = np.minimum(existing.observations[e_rows], MAX_OBSERVATIONS)
        o_s = np.minimum(session.observations[s_rows], MAX_OBSERVATIONS)
        obs[e_rows] = np.minimum(o_e + o_s, MAX_OBSERVATIONS)  # no int64 overflow
        session_row[e_rows] = s_rows
    new = np.setdiff1d(np.arange(len(session)), s_rows)
    new = new[np.isfinite(session.xy[new]).all(axis=1)]
    new_ids = fresh_ids({int(i) for i in existing.ids.tolist()}, session.ids[new])
    return MergeResult(
        ids=np.concatenate([ids, new_ids]),
        xy=np.concatenate([xy, session.xy[new]]),
        cov=np.concatenate([cov, session.cov[new]]),
        observations=np.concatenate([obs, session.observations[new]]),
        map_row=np.concatenate([np.arange(n_e, dtype=np.int64), np.full(new.size, -1, np.int64)]),
        session_row=np.concatenate([session_row, new.astype(np.int64)]),
    )
