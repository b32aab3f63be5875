"""Particle-set statistics and the samplers that seed a particle set.

Particles are poses (N, 3) of (x, y, theta) in the world frame with log-weights (N,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .resampling import normalize_log_weights
from .types import BoolArray, FloatArray, IndexArray, Room

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True, kw_only=True)
class PoseEstimate:
    """Summary of a weighted particle set.

    mean: (3,) with the circular mean heading; cov: (3, 3) with the heading residuals
    wrapped about the mean; position_std: sqrt of the largest eigenvalue of the 2×2
    position covariance (the spread along the cloud's major axis, metres) — for particles
    uniform in a disc of radius r it is r/2; heading_std: circular std (rad); ess: the
    effective sample size.
    """

    mean: FloatArray
    cov: FloatArray
    position_std: float
    heading_std: float
    ess: float


def position_spread(cov: FloatArray) -> float:
    """The spread along the major axis (m) of a pose covariance ``cov`` (3, 3): the sqrt of
    the largest eigenvalue of its 2×2 position block (``PoseEstimate.position_std``)."""
    a, b, c = float(cov[0, 0]), 0.5 * (float(cov[0, 1]) + float(cov[1, 0])), float(cov[1, 1])
    # (the 2 × 2 eigenvalue in closed form, as estimate_batch takes it; a NaN gives NaN)
    lam = 0.5 * (a + c) + math.hypot(0.5 * (a - c), b)
    return math.sqrt(lam) if lam > 0.0 else (lam if lam != lam else 0.0)


Box = tuple[float, float, float, float]
"""A bounding box of particle positions: (x min, x max, y min, y max), metres."""

BOX_MARGIN = 1e-9
"""The relative margin past rounding that a test on a :data:`Box` keeps (its distances are
found otherwise than each particle's, so they may differ from those in the last digit)."""


def bounding_box(positions: FloatArray) -> Box:
    """The :data:`Box` of ``positions`` (N, 2); NaN where a coordinate is NaN, or where
    there is no particle (every test on it then fails)."""
    if positions.shape[0] == 0:
        return (math.nan,) * 4
    x, y = positions[:, 0], positions[:, 1]
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def box_distances(box: Box, xy: FloatArray) -> tuple[float, float]:
    """The least and the largest distance (m) from the point ``xy`` (2,) to the ``box``:
    each particle in it is that far or farther, and that near or nearer (up to rounding:
    see :data:`BOX_MARGIN`); NaN for a box that is not finite."""
    lo_x, hi_x, lo_y, hi_y = box
    bx, by = float(xy[0]), float(xy[1])
    near = math.hypot(max(lo_x - bx, bx - hi_x, 0.0), max(lo_y - by, by - hi_y, 0.0))
    far = math.hypot(max(abs(lo_x - bx), abs(hi_x - bx)), max(abs(lo_y - by), abs(hi_y - by)))
    if not math.isfinite(far):
        return math.nan, math.nan
    return near, far


def box_spread_bound(box: Box) -> float:
    """An upper bound (m) on the position spread (:func:`position_spread`) of any weighting
    of particles in ``box``: the variance along an axis is at most a quarter of the square
    of the box's width along it (Popoviciu), and the major axis's at most their sum."""
    lo_x, hi_x, lo_y, hi_y = box
    return 0.5 * math.hypot(hi_x - lo_x, hi_y - lo_y)


def estimate(
    poses: FloatArray,
    log_w: FloatArray,
    *,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> PoseEstimate:
    """Weighted mean, covariance and spread of the particle set.

    ``cos_sin`` may pass precomputed cos and sin of the headings, each (N,).
    """
    return estimate_weighted(poses, np.exp(normalize_log_weights(log_w)), cos_sin=cos_sin)


def estimate_weighted(
    poses: FloatArray,
    w: FloatArray,
    *,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> PoseEstimate:
    """:func:`estimate` from normalized weights ``w`` (N,) (sum 1)."""
    c, s = (np.cos(poses[:, 2]), np.sin(poses[:, 2])) if cos_sin is None else cos_sin
    return estimate_batch(poses.T[None], w[None], c[None], s[None])[0]


def estimate_batch(
    poses: FloatArray, w: FloatArray, cos: FloatArray, sin: FloatArray
) -> list[PoseEstimate]:
    """:func:`~server.core.particles.estimate_weighted` of R weighted particle sets.

    Args:
        poses: (R, 3, N) particles, world frame.
        w: (R, N) normalized weights (each row sums to 1).
        cos, sin: (R, N) cos and sin of the headings.

    Returns:
        R estimates: mean (3,) with the circular mean heading, covariance (3, 3) with the
        heading residuals wrapped about it, the spread along the major axis, the circular
        heading std and the ESS.
    """
    x, y, theta = poses[:, 0], poses[:, 1], poses[:, 2]
    mx, my = np.vecdot(w, x), np.vecdot(w, y)
    sin_m, cos_m = np.vecdot(w, sin), np.vecdot(w, cos)
    ww = np.vecdot(w, w)
    mt = [float(np.arctan2(float(a), float(b))) for a, b in zip(sin_m, cos_m, strict=True)]
    e = np.empty_like(poses)
    np.subtract(x, mx[:, None], out=e[:, 0])
    np.subtract(y, my[:, None], out=e[:, 1])
    np.subtract(theta, np.array(mt)[:, None], out=e[:, 2])
    e[:, 2] -= _TWO_PI * np.round(e[:, 2] * (1.0 / _TWO_PI))
    cov = np.matmul(e * w[:, None, :], e.transpose(0, 2, 1))
    out = []
    for r in range(poses.shape[0]):
        c = cov[r]
        a, b, cc = c[0, 0], c[0, 1], c[1, 1]
        lam_max = 0.5 * (a + cc) + np.sqrt(max(0.25 * (a - cc) ** 2 + b * b, 0.0))
        sm, cm = float(sin_m[r]), float(cos_m[r])
        resultant = min(np.hypot(sm, cm), 1.0)
        heading_std = float(np.sqrt(-2.0 * np.log(resultant))) if resultant > 0.0 else np.pi
        out.append(
            PoseEstimate(
                mean=np.array([float(mx[r]), float(my[r]), mt[r]]),
                cov=c,
                position_std=float(np.sqrt(max(lam_max, 0.0))),
                heading_std=heading_std,
                ess=float(1.0 / float(ww[r])),
            )
        )
    return out


def finite_estimate(est: PoseEstimate) -> bool:
    """Whether every number of ``est`` is finite (a step never reports one that is not)."""
    return bool(
        np.isfinite(est.mean).all()
        and np.isfinite(est.cov).all()
        and np.isfinite(est.position_std)
        and np.isfinite(est.heading_std)
    )


def gather(poses: FloatArray, idx: IndexArray) -> FloatArray:
    """``poses[idx]`` as a column-major (n, 3) array (contiguous coordinate rows)."""
    return np.ascontiguousarray(poses.T[:, idx]).T


def as_particles(poses: FloatArray) -> FloatArray:
    """A column-major float64 copy of poses (N, 3), the layout the filter works in."""
    return np.asfortranarray(np.array(poses, dtype=np.float64, copy=True))


def uniform_in_room(room: Room, n: int, rng: np.random.Generator) -> FloatArray:
    """n poses uniform over the room's rectangle and over headings: (n, 3)."""
    xmin, ymin, xmax, ymax = room
    u = rng.random((n, 3))
    return np.column_stack(
        [
            xmin + (xmax - xmin) * u[:, 0],
            ymin + (ymax - ymin) * u[:, 1],
            np.pi - 2 * np.pi * u[:, 2],
        ]
    )


def uniform_in_disc(
    center: FloatArray, radius: float, n: int, rng: np.random.Generator
) -> FloatArray:
    """n positions uniform in the disc (area-uniform: r = R sqrt(u)): shape (n, 2)."""
    u = rng.random((n, 2))
    r = radius * np.sqrt(u[:, 0])
    phi = 2.0 * np.pi * u[:, 1]
    return np.column_stack([center[0] + r * np.cos(phi), center[1] + r * np.sin(phi)])


def uniform_headings(n: int, rng: np.random.Generator) -> FloatArray:
    """n headings uniform in (-pi, pi]."""
    return np.pi - 2.0 * np.pi * rng.random(n)


def in_room(positions: FloatArray, room: Room) -> BoolArray:
    """Which positions (N, 2) lie inside the room: (N,) bool."""
    xmin, ymin, xmax, ymax = room
    return np.asarray(
        (positions[:, 0] >= xmin)
        & (positions[:, 0] <= xmax)
        & (positions[:, 1] >= ymin)
        & (positions[:, 1] <= ymax)
    )


def uniform_in_polygon(
    vertices: FloatArray, n: int, rng: np.random.Generator, *, max_rounds: int = 64
) -> FloatArray:
    """n positions uniform inside a simple polygon ``vertices`` (V, 2): shape (n, 2).

    Rejection sampling in the bounding box with an even-odd point-in-polygon test.
    Raises ValueError for a polygon of (nearly) zero area.
    """
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    x, y = vertices[:, 0], vertices[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
    if area <= 1e-9:
        raise ValueError("polygon has zero area")
    box = float(np.prod(hi - lo))
    out: list[FloatArray] = []
    have = 0
    for _ in range(max_rounds):
        m = int((n - have) * box / area * 1.2) + 16
        cand = lo + (hi - lo) * rng.random((m, 2))
        keep = cand[points_in_polygon(cand, vertices)]
        out.append(keep)
        have += len(keep)
        if have >= n:
            return np.concatenate(out)[:n]
    raise ValueError("polygon too thin to sample")


def points_in_polygon(points: FloatArray, vertices: FloatArray) -> BoolArray:
    """Even-odd rule: which points (N, 2) lie inside the polygon (V, 2). (N,) bool."""
    px, py = points[:, 0, None], points[:, 1, None]
    x0, y0 = vertices[:, 0], vertices[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > py) != (y1 > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (py - y0) * (x1 - x0) / (y1 - y0)
    inside = crosses & (px < x_at)
    return np.asarray(inside.sum(axis=1) % 2 == 1)


def gaussian_poses(
    mean: FloatArray, cov: FloatArray, n: int, rng: np.random.Generator
) -> FloatArray:
    """n poses from N(mean, cov) (the initial-pose convention of nav2): (n, 3), wrapped."""
    poses = rng.multivariate_normal(np.asarray(mean, dtype=np.float64), cov, size=n)
    poses[:, 2] = np.mod(poses[:, 2] + np.pi, _TWO_PI) - np.pi
    return poses
