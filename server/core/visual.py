"""Visual landmarks: SIFT descriptors matched against a map, and geometric outlier rejection.

A frame's features arrive as 3-D points in the robot frame (x forward, y left, z up) with
128-D descriptors. :class:`VisualMatcher` turns them into landmark readings for the
particle filter in three stages:

1. **Candidates.** A uniform grid over the map's landmarks (:class:`DescriptorIndex`)
   returns those within reach of the pose prior (the cloud's mean, with a radius of the
   sensor range plus a few of the cloud's standard deviations), so the cost of a frame
   grows with the landmarks near the robot, not with the map. Without a prior (a lost or
   uninitialized filter) every landmark is a candidate.
2. **Descriptor matching.** Unit-normalized L2 distances by one matrix product; a match
   needs a nearest distance ≤ ``max_distance`` and Lowe's ratio test (nearest /
   second-nearest ≤ ``ratio``); a landmark claimed by two features keeps the closer one.
3. **Geometric check.** RANSAC over 2-point minimal sets fits the rigid SE(2) transform
   that takes the features' floor-plane points onto their landmarks; matches farther than
   ``inlier_threshold`` from it are outliers. A frame with fewer than
   ``min_ransac_matches`` matches has no redundancy to check and keeps them all (the
   filter's likelihood has an outlier floor). The fitted transform is the robot's pose
   implied by the frame alone, which recovery can use as a hypothesis.

Pure numpy; randomness from the passed ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .ekf_slam import EkfSlam, SlamReadings
from .landmark_model import RangeBearingSensor, inverse_measure
from .se2 import wrap_angle
from .types import BoolArray, FloatArray, IntArray

SIFT_SIZE = 128
VISUAL_SIGMA_RANGE = 0.05
"""σ of a visual reading's range, m: RGB-D depth noise at a few metres (σ_z ≈ 0.03 m at
4.5 m for a Kinect-like camera) plus the spread of a keypoint's 3-D point."""
VISUAL_SIGMA_BEARING = float(np.deg2rad(0.7))
"""σ of a visual reading's bearing: a few pixels of keypoint jitter at ~320 px focal length."""
VISUAL_OUTLIER_PROB = 0.1


def visual_sensor(base: RangeBearingSensor) -> RangeBearingSensor:
    """``base``'s geometry with the noise of readings made from matched visual features."""
    return replace(
        base,
        sigma_range=VISUAL_SIGMA_RANGE,
        sigma_bearing=VISUAL_SIGMA_BEARING,
        outlier_prob=VISUAL_OUTLIER_PROB,
    )


def unit_rows(descriptors: ArrayLike) -> NDArray[np.float32]:
    """Rows scaled to unit L2 norm, float32 (a zero row stays zero)."""
    d = np.asarray(descriptors, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"descriptors must be a (K, D) array, got shape {d.shape}")
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    return np.asarray(d / np.maximum(norm, 1e-12), dtype=np.float32)


def readings_from_points(points: ArrayLike) -> FloatArray:
    """(K, 2) range (horizontal distance, m) and bearing (rad) of robot-frame points (K, 3)."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.column_stack([np.hypot(p[:, 0], p[:, 1]), np.arctan2(p[:, 1], p[:, 0])])


class DescriptorIndex:
    """Landmarks (ids, floor positions, unit descriptors) bucketed on a square grid."""

    def __init__(
        self,
        ids: ArrayLike,
        xy: ArrayLike,
        descriptors: ArrayLike,
        *,
        cell: float = 2.0,
    ) -> None:
        self.ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        self.xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        n = self.ids.shape[0]
        d = np.asarray(descriptors, dtype=np.float32)
        if d.size == 0:
            d = d.reshape(0, SIFT_SIZE)
        if self.xy.shape[0] != n or d.ndim != 2 or d.shape[0] != n:
            raise ValueError(
                f"ids ({n}), xy ({self.xy.shape[0]}) and descriptors "
                f"({d.shape[0] if d.ndim == 2 else d.shape}) must have one row per landmark"
            )
        if not np.isfinite(self.xy).all() or not np.isfinite(d).all():
            raise ValueError("landmark positions and descriptors must be finite")
        if not cell > 0:
            raise ValueError(f"cell must be > 0, got {cell}")
        self.descriptors = unit_rows(d)
        self.cell = float(cell)
        keys = np.floor(self.xy / self.cell).astype(np.int64)
        self._order = np.lexsort((keys[:, 1], keys[:, 0])) if n else np.zeros(0, np.int64)
        self._cells: dict[tuple[int, int], IntArray] = {}
        if n:
            sk = keys[self._order]
            change = np.flatnonzero(np.any(np.diff(sk, axis=0) != 0, axis=1)) + 1
            for rows in np.split(self._order, change):
                kx, ky = keys[rows[0]]
                self._cells[(int(kx), int(ky))] = rows

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def near(self, center: ArrayLike, radius: float) -> IntArray:
        """Rows of the landmarks within ``radius`` of ``center`` (2,), ascending."""
        c = np.asarray(center, dtype=np.float64).reshape(2)
        lo = np.floor((c - radius) / self.cell).astype(np.int64)
        hi = np.floor((c + radius) / self.cell).astype(np.int64)
        if (hi - lo + 1).prod() > 4 * len(self._cells) + 16:  # a huge disc: scan the table
            found = np.arange(len(self), dtype=np.int64)
        else:
            parts = [
                self._cells[(i, j)]
                for i in range(int(lo[0]), int(hi[0]) + 1)
                for j in range(int(lo[1]), int(hi[1]) + 1)
                if (i, j) in self._cells
            ]
            if not parts:
                return np.zeros(0, dtype=np.int64)
            found = np.sort(np.concatenate(parts))
        d2 = ((self.xy[found] - c) ** 2).sum(axis=1)
        return found[d2 <= radius * radius]


def match_descriptors(
    query: ArrayLike,
    table: ArrayLike,
    *,
    ratio: float = 0.8,
    max_distance: float = 0.7,
    allowed: BoolArray | None = None,
) -> tuple[IntArray, IntArray, FloatArray]:
    """Match unit descriptors ``query`` (K, D) to ``table`` (M, D).

    Returns ``(query_rows, table_rows, distances)``, one entry per accepted match: nearest
    distance ≤ ``max_distance``, nearest ≤ ``ratio`` × second nearest (when M ≥ 2), and
    each table row used at most once (the closest query keeps it). ``allowed`` (K, M), if
    given, limits each query's candidates (e.g. to a geometric gate); the ratio test then
    runs among its candidates only.
    """
    q = np.asarray(query, dtype=np.float32)
    t = np.asarray(table, dtype=np.float32)
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if q.shape[0] == 0 or t.shape[0] == 0:
        return empty
    d2 = np.maximum(2.0 - 2.0 * (q @ t.T), 0.0)  # unit rows: |a-b|^2 = 2 - 2 a.b
    if allowed is not None:
        d2 = np.where(allowed, d2, np.inf)
    if t.shape[0] >= 2:
        two = np.argpartition(d2, 1, axis=1)[:, :2]
        rows = np.arange(q.shape[0])
        a, b = d2[rows, two[:, 0]], d2[rows, two[:, 1]]
        swap = b < a
        best = np.where(swap, two[:, 1], two[:, 0])
        d_best = np.sqrt(np.minimum(a, b))
        d_second = np.sqrt(np.maximum(a, b))
        ok = (d_best <= max_distance) & (d_best <= ratio * d_second)
    else:
        best = np.zeros(q.shape[0], dtype=np.int64)
        d_best = np.sqrt(d2[:, 0])
        ok = d_best <= max_distance
    qi = np.flatnonzero(ok)
    ti = best[qi].astype(np.int64)
    dist = d_best[qi].astype(np.float64)
    if qi.size:  # one feature per landmark: keep the closest
        order = np.lexsort((dist, ti))
        first = np.ones(order.size, dtype=bool)
        first[1:] = ti[order][1:] != ti[order][:-1]
        keep = np.sort(order[first])
        qi, ti, dist = qi[keep], ti[keep], dist[keep]
    return qi.astype(np.int64), ti, dist


@dataclass(frozen=True)
class RigidFit:
    """A RANSAC fit: ``pose`` (3,) maps robot-frame points to the world (None: no fit);
    ``inliers`` (n,) bool over the matches given."""

    pose: FloatArray | None
    inliers: BoolArray


def _pose_from_pairs(a: FloatArray, b: FloatArray) -> FloatArray:
    """Least-squares SE(2) (x, y, theta) taking points ``a`` (n, 2) onto ``b`` (n, 2)."""
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    a0, b0 = a - ca, b - cb
    s = float((a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0]).sum())
    c = float((a0 * b0).sum())
    th = float(np.arctan2(s, c))
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    t = cb - rot @ ca
    return np.array([t[0], t[1], float(wrap_angle(th))])


def ransac_rigid(
    robot_xy: ArrayLike,
    world_xy: ArrayLike,
    rng: np.random.Generator,
    *,
    threshold: float = 0.3,
    iterations: int = 64,
) -> RigidFit:
    """Fit the SE(2) pose that maps ``robot_xy`` (n, 2) onto ``world_xy`` (n, 2) with
    RANSAC over 2-point samples (all hypotheses scored in one vectorized pass), then refit
    on the inliers by least squares. Needs n ≥ 2; a pair whose two distances disagree by
    more than ``threshold`` is not a hypothesis."""
    a = np.asarray(robot_xy, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(world_xy, dtype=np.float64).reshape(-1, 2)
    n = a.shape[0]
    if n < 2:
        return RigidFit(None, np.zeros(n, dtype=bool))
    i = rng.integers(0, n, size=iterations)
    j = (i + 1 + rng.integers(0, n - 1, size=iterations)) % n
    da, db = a[j] - a[i], b[j] - b[i]
    consistent = np.abs(np.hypot(*da.T) - np.hypot(*db.T)) <= threshold
    if not consistent.any():
        return RigidFit(None, np.zeros(n, dtype=bool))
    i, j, da, db = i[consistent], j[consistent], da[consistent], db[consistent]
    th = np.arctan2(db[:, 1], db[:, 0]) - np.arctan2(da[:, 1], da[:, 0])
    c, s = np.cos(th), np.sin(th)
    tx = b[i, 0] - (c * a[i, 0] - s * a[i, 1])
    ty = b[i, 1] - (s * a[i, 0] + c * a[i, 1])
    px = c[:, None] * a[None, :, 0] - s[:, None] * a[None, :, 1] + tx[:, None]
    py = s[:, None] * a[None, :, 0] + c[:, None] * a[None, :, 1] + ty[:, None]
    resid2 = (px - b[None, :, 0]) ** 2 + (py - b[None, :, 1]) ** 2  # (H, n)
    inl = resid2 <= threshold * threshold
    best = int(np.argmax(inl.sum(axis=1)))
    inliers = inl[best]
    for _ in range(2):  # refit on the inliers, re-score
        pose = _pose_from_pairs(a[inliers], b[inliers])
        c0, s0 = np.cos(pose[2]), np.sin(pose[2])
        qx = c0 * a[:, 0] - s0 * a[:, 1] + pose[0]
        qy = s0 * a[:, 0] + c0 * a[:, 1] + pose[1]
        new = (qx - b[:, 0]) ** 2 + (qy - b[:, 1]) ** 2 <= threshold * threshold
        if new.sum() < 2:
            break
        inliers = new
    return RigidFit(_pose_from_pairs(a[inliers], b[inliers]), inliers)


@dataclass(frozen=True, kw_only=True)
class MatcherConfig:
    """Tuning of :class:`VisualMatcher` (see the module docstring)."""

    ratio: float = 0.8
    max_distance: float = 0.7
    inlier_threshold: float = 0.3
    ransac_iterations: int = 64
    min_ransac_matches: int = 4
    max_range: float = 6.0
    prior_sigmas: float = 3.0
    """The candidate disc's radius is max_range + margin + prior_sigmas × the cloud's std."""
    prior_margin: float = 0.5
    max_prior_std: float = 2.0
    """A prior looser than this (m) is no prior: every landmark is a candidate."""

    def __post_init__(self) -> None:
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio must be in (0, 1], got {self.ratio}")
        if not self.max_distance > 0 or not self.inlier_threshold > 0:
            raise ValueError("max_distance and inlier_threshold must be > 0")
        if self.ransac_iterations < 1 or self.min_ransac_matches < 2:
            raise ValueError("ransac_iterations must be >= 1 and min_ransac_matches >= 2")


@dataclass(frozen=True)
class VisualMatch:
    """One frame matched against the map.

    ``feature``: (m,) rows of the frame's features that matched; ``landmark``: (m,) rows of
    the index; ``inlier``: (m,) bool after the geometric check; ``z``: (m, 2) range and
    bearing of the matched features; ``fit``: the RANSAC fit (pose None without one);
    ``candidates``: how many landmarks were searched."""

    feature: IntArray
    landmark: IntArray
    inlier: BoolArray
    z: FloatArray
    fit: RigidFit
    candidates: int

    @property
    def n_matches(self) -> int:
        return int(self.feature.shape[0])

    @property
    def n_inliers(self) -> int:
        return int(self.inlier.sum())


class VisualMatcher:
    """Matches frames of features against one :class:`DescriptorIndex`."""

    def __init__(self, index: DescriptorIndex, config: MatcherConfig | None = None) -> None:
        self.index = index
        self.config = config or MatcherConfig()

    def match(
        self,
        points: ArrayLike,
        descriptors: ArrayLike,
        rng: np.random.Generator,
        *,
        prior_xy: ArrayLike | None = None,
        prior_std: float = np.inf,
    ) -> VisualMatch:
        """Match one frame: ``points`` (K, 3) robot frame, ``descriptors`` (K, 128)."""
        cfg = self.config
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        desc = np.asarray(descriptors)
        if desc.size == 0:
            desc = desc.reshape(0, SIFT_SIZE)
        if desc.ndim != 2 or desc.shape[0] != pts.shape[0]:
            raise ValueError(
                f"{pts.shape[0]} points but descriptors of shape {desc.shape}: "
                "need one descriptor row per point"
            )
        if desc.shape[0] and desc.shape[1] != self.index.descriptors.shape[1]:
            raise ValueError(
                f"descriptors have {desc.shape[1]} components, the map's have "
                f"{self.index.descriptors.shape[1]}"
            )
        if prior_xy is not None and prior_std <= cfg.max_prior_std:
            radius = cfg.max_range + cfg.prior_margin + cfg.prior_sigmas * prior_std
            cand = self.index.near(prior_xy, radius)
        else:
            cand = np.arange(len(self.index), dtype=np.int64)
        qi, ti, _ = match_descriptors(
            unit_rows(desc),
            self.index.descriptors[cand],
            ratio=cfg.ratio,
            max_distance=cfg.max_distance,
        )
        rows = cand[ti]
        z = readings_from_points(pts[qi])
        if qi.size >= cfg.min_ransac_matches:
            fit = ransac_rigid(
                pts[qi, :2],
                self.index.xy[rows],
                rng,
                threshold=cfg.inlier_threshold,
                iterations=cfg.ransac_iterations,
            )
            inlier = fit.inliers
            if fit.pose is None:
                inlier = np.zeros(qi.size, dtype=bool)
        else:
            fit = RigidFit(None, np.ones(qi.size, dtype=bool))
            inlier = fit.inliers
        return VisualMatch(
            feature=qi, landmark=rows, inlier=inlier, z=z, fit=fit, candidates=int(cand.size)
        )


def associate_by_descriptor(
    ekf: EkfSlam,
    z: FloatArray,
    descriptors: NDArray[np.float32],
    next_id: int,
    *,
    ratio: float = 0.8,
    max_distance: float = 0.6,
    gate_sigmas: float = 3.0,
    min_gate: float = 0.3,
    min_separation: float = 0.05,
) -> tuple[IntArray, int]:
    """Landmark ids for one frame's readings ``z`` (K, 2) with unit ``descriptors``.

    Gating first, then descriptors: each reading's candidates are the landmarks within a
    gate of its world point (``min_gate`` plus ``gate_sigmas`` of the pose's position and
    heading uncertainty at that range). Among them the nearest descriptor wins if it is
    within ``max_distance`` and passes the ratio test against the next candidate; each
    landmark takes one reading (the closest descriptor). The filter's ``id_gate`` then
    rejects a match that is implausible under the full covariance. An unmatched reading
    gets a fresh id (a new tentative landmark) unless it lies within ``min_separation`` of
    a landmark, where it is dropped (-1) as ambiguous.

    For readings that carry a distinctive descriptor this replaces the joint-compatibility
    search: one (K, L) distance pass instead of a tree search. Returns ``(ids, next_id)``.
    """
    k = z.shape[0]
    ids = np.full(k, -1, dtype=np.int64)
    lms = ekf.landmarks()
    world = inverse_measure(ekf.pose, z)
    has = np.array([d is not None for d in lms.descriptors], dtype=bool)
    if k == 0:
        return ids, next_id
    gap = np.full(k, np.inf)
    if has.any():
        rows = np.flatnonzero(has)
        dist = np.hypot(*(world[:, None, :] - lms.xy[None, rows, :]).transpose(2, 0, 1))
        gap = dist.min(axis=1)
        pc = ekf.pose_cov
        sd_xy = float(np.sqrt(max(pc[0, 0] + pc[1, 1], 0.0)))
        sd_th = float(np.sqrt(max(pc[2, 2], 0.0)))
        gate = min_gate + gate_sigmas * (sd_xy + z[:, 0] * sd_th)
        inside = dist < gate[:, None]
        cols = np.flatnonzero(inside.any(axis=0))
        if cols.size:
            table = unit_rows(np.stack([lms.descriptors[j] for j in rows[cols].tolist()]))
            qi, ti, _ = match_descriptors(
                descriptors, table, ratio=ratio, max_distance=max_distance, allowed=inside[:, cols]
            )
            ids[qi] = lms.ids[rows[cols[ti]]]
    free = np.flatnonzero((ids < 0) & (gap >= min_separation))
    ids[free] = next_id + np.arange(free.size)
    return ids, next_id + int(free.size)


def mapping_readings(
    ekf: EkfSlam,
    points: ArrayLike,
    descriptors: ArrayLike,
    next_id: int,
    *,
    max_matched: int = 30,
    max_new: int = 10,
) -> tuple[SlamReadings, int]:
    """One frame's readings for EKF-SLAM from its features (``points`` (K, 3) robot frame,
    ``descriptors`` (K, D)), in the front end's order (strongest first): those inside the
    filter's sensor range, associated by :func:`associate_by_descriptor`; every
    re-observed landmark (the first ``max_matched``) and up to ``max_new`` new ones (the
    first unmatched), with their unit descriptors. Returns ``(readings, next_id)``."""
    z = readings_from_points(points)
    s = ekf.sensor
    inside = np.flatnonzero((z[:, 0] > max(s.min_range, 1e-3)) & (z[:, 0] < s.max_range))
    desc = np.asarray(descriptors)
    desc = desc.reshape(0, SIFT_SIZE) if desc.size == 0 else desc.reshape(desc.shape[0], -1)
    z = z[inside]
    d = unit_rows(desc[inside])
    ids, _ = associate_by_descriptor(ekf, z, d, next_id)
    old = np.flatnonzero((ids >= 0) & (ids < next_id))[:max_matched]
    new = np.flatnonzero(ids >= next_id)[:max_new]
    ids[new] = next_id + np.arange(new.size)
    keep = np.sort(np.concatenate([old, new]))
    readings = SlamReadings(z[keep], ids[keep], list(np.asarray(d[keep], dtype=np.float64)))
    return readings, next_id + int(new.size)
