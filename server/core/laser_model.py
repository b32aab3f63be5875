"""The likelihood-field model of a 2-D laser scan (Thrun et al., Probabilistic Robotics
§6.4; nav2_amcl's ``likelihood_field`` and ``likelihood_field_prob``).

Each beam's endpoint is projected from the particle's sensor pose into the map, and scored
by the distance ``d`` from it to the nearest occupied cell (:func:`server.core.grid.distance_field`,
precomputed once per map):

    p(z_k | x, m) = z_hit · exp(-d² / (2 sigma_hit²)) + z_rand / range_max

As in nav2_amcl, the Gaussian carries no ``1/(sqrt(2π) sigma_hit)`` factor (its ``z_hit``,
``z_rand`` and ``sigma_hit`` defaults are tuned that way), and readings at or beyond the
usable maximum range, at or below the minimum range, NaN or infinite are skipped (the
model has no ``z_max`` term). The scan's log-likelihood is ``Σ_k log p(z_k | x, m)`` over
the used beams (``combine="prob"``: the product of the beams, the book's model), or
nav2_amcl's ad-hoc ``log(1 + Σ_k p(z_k)³)`` (``combine="amcl"``).

An endpoint off the map, or in unknown space away from any wall, scores as at the
distance cap (``max_distance`` of the field): its term is the floor
``z_hit · exp(-max² / (2 sigma_hit²)) + z_rand / range_max``, the same for every particle
that sees it there, so unmapped places, people and a map smaller than the building cost a
bounded amount and never make a particle impossible.

Beam skipping (nav2's ``do_beamskip``, only when the filter has converged): a beam is kept
only if more than ``beam_skip_threshold`` of the particles put its endpoint within
``beam_skip_distance`` of a wall, so a beam that hits something unmapped (a person) is left
out for everyone instead of down-weighting the right particles; if more than
``beam_skip_error_threshold`` of the beams would be skipped, the filter has probably
converged to a wrong pose and every beam is used.

Batched over particles with numpy, float32 inside; no per-particle Python.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .grid import DistanceField
from .types import BoolArray, FloatArray, IntArray

Float32Array = NDArray[np.float32]


@dataclass(frozen=True, kw_only=True)
class LaserScan:
    """One scan in the sensor frame.

    ``ranges``: (B,) float32 (m; NaN or +inf for no return). ``angles``: (B,) bearing of
    each beam (rad, counter-clockwise from the sensor's x axis). ``range_min``,
    ``range_max``: the sensor's valid interval (m). ``sensor_pose``: (x, y, theta) of the
    sensor in the robot frame.
    """

    ranges: Float32Array
    angles: FloatArray
    range_min: float
    range_max: float
    sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def regular(
        cls,
        ranges: ArrayLike,
        *,
        angle_min: float,
        angle_increment: float,
        range_min: float,
        range_max: float,
        sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> LaserScan:
        """A scan whose beam k points at ``angle_min + k * angle_increment``."""
        r = np.asarray(ranges, dtype=np.float32).reshape(-1)
        angles = angle_min + angle_increment * np.arange(r.shape[0], dtype=np.float64)
        return cls(
            ranges=r,
            angles=angles,
            range_min=range_min,
            range_max=range_max,
            sensor_pose=sensor_pose,
        )


@dataclass(frozen=True, kw_only=True)
class LikelihoodFieldConfig:
    """The model's parameters (nav2_amcl's names and defaults).

    ``laser_max_range``, ``laser_min_range``: override the scan's interval when given (nav2:
    the usable range is ``min(scan.range_max, laser_max_range)`` and
    ``max(scan.range_min, laser_min_range)``). ``max_beams``: at most this many beams,
    evenly spread over the scan, first and last included.
    """

    z_hit: float = 0.5
    z_rand: float = 0.5
    sigma_hit: float = 0.2
    max_beams: int = 60
    laser_max_range: float | None = None
    laser_min_range: float | None = None
    combine: Literal["prob", "amcl"] = "prob"
    beam_skip: bool = False
    beam_skip_distance: float = 0.5
    beam_skip_threshold: float = 0.3
    beam_skip_error_threshold: float = 0.9

    def __post_init__(self) -> None:
        if not (self.z_hit >= 0.0 and self.z_rand >= 0.0 and self.z_hit + self.z_rand > 0.0):
            raise ValueError("z_hit and z_rand must be >= 0 and not both 0")
        if not (math.isfinite(self.sigma_hit) and self.sigma_hit > 0.0):
            raise ValueError(f"sigma_hit must be > 0, got {self.sigma_hit!r}")
        if self.max_beams < 1:
            raise ValueError(f"max_beams must be >= 1, got {self.max_beams}")
        if self.combine not in ("prob", "amcl"):
            raise ValueError(f"combine must be 'prob' or 'amcl', got {self.combine!r}")


def beam_indices(n_beams: int, max_beams: int) -> IntArray:
    """Indices of at most ``max_beams`` beams of ``n_beams``, evenly spread, first and
    last included (all of them if ``n_beams <= max_beams``)."""
    if n_beams <= max_beams:
        return np.arange(n_beams, dtype=np.int64)
    if max_beams == 1:
        return np.zeros(1, dtype=np.int64)
    return np.unique(np.rint(np.linspace(0.0, n_beams - 1, max_beams)).astype(np.int64))


def usable_range(scan: LaserScan, config: LikelihoodFieldConfig) -> tuple[float, float]:
    """(range_min, range_max) after the config's overrides."""
    lo, hi = float(scan.range_min), float(scan.range_max)
    if config.laser_min_range is not None:
        lo = max(lo, float(config.laser_min_range))
    if config.laser_max_range is not None and config.laser_max_range > 0.0:
        hi = min(hi, float(config.laser_max_range))
    return lo, hi


def used_beams(scan: LaserScan, config: LikelihoodFieldConfig) -> tuple[Float32Array, FloatArray]:
    """The subsampled beams that the model scores: (ranges (K,), angles (K,)); readings
    outside the usable range (open at both ends), NaN and infinite ones left out."""
    idx = beam_indices(int(scan.ranges.shape[0]), config.max_beams)
    r = np.asarray(scan.ranges, dtype=np.float32)[idx]
    a = np.asarray(scan.angles, dtype=np.float64)[idx]
    lo, hi = usable_range(scan, config)
    with np.errstate(invalid="ignore"):
        keep = np.isfinite(r) & (r > lo) & (r < hi)
    return r[keep], a[keep]


def endpoint_distances(
    field: DistanceField, particles: FloatArray, scan: LaserScan, config: LikelihoodFieldConfig
) -> Float32Array:
    """Distance (m) from each used beam's endpoint to the nearest wall, per particle.

    Args:
        field: The map's distance field.
        particles: (N, 3) robot poses (x, y, theta), world frame.
        scan: The scan (its ``sensor_pose`` is applied to every particle).
        config: Which beams are used (:func:`used_beams`).

    Returns:
        (N, K) float32, K the used beams; endpoints off the map at the field's cap.
    """
    r, a = used_beams(scan, config)
    p = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    n = p.shape[0]
    if r.shape[0] == 0 or n == 0:
        return np.zeros((n, r.shape[0]), dtype=np.float32)
    inv = 1.0 / field.resolution
    # Beam endpoints in the sensor frame, in cells.
    lx = (r * np.cos(a) * inv).astype(np.float32)
    ly = (r * np.sin(a) * inv).astype(np.float32)
    # Sensor poses in the grid frame (cells), in float64 once per particle.
    sx, sy, sth = scan.sensor_pose
    c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
    px = p[:, 0] + c * sx - s * sy
    py = p[:, 1] + s * sx + c * sy
    x0, y0, yaw = field.origin
    c0, s0 = math.cos(yaw), math.sin(yaw)
    u = ((c0 * (px - x0) + s0 * (py - y0)) * inv + 1.0).astype(np.float32)  # +1: the border
    v = ((-s0 * (px - x0) + c0 * (py - y0)) * inv + 1.0).astype(np.float32)
    phi = p[:, 2] + sth - yaw
    cu = np.cos(phi).astype(np.float32)[:, None]
    su = np.sin(phi).astype(np.float32)[:, None]
    h2, w2 = field.distance.shape
    col = u[:, None] + cu * lx - su * ly
    row = v[:, None] + su * lx + cu * ly
    # Clip into the padded field before truncating: the border holds the cap, and
    # truncation of a non-negative value is its floor.
    np.clip(col, 0.0, np.float32(w2 - 1), out=col)
    np.clip(row, 0.0, np.float32(h2 - 1), out=row)
    flat = row.astype(np.int32) * np.int32(w2) + col.astype(np.int32)
    return np.asarray(field.distance.reshape(-1)[flat], dtype=np.float32)


def beam_probabilities(
    distances: Float32Array, *, config: LikelihoodFieldConfig, range_max: float
) -> Float32Array:
    """``z_hit · exp(-d² / (2 sigma_hit²)) + z_rand / range_max`` per entry of ``distances``."""
    k = np.float32(-0.5 / (config.sigma_hit * config.sigma_hit))
    floor = np.float32(config.z_rand / range_max)
    return np.float32(config.z_hit) * np.exp(k * distances * distances) + floor


def beam_skip_mask(distances: Float32Array, config: LikelihoodFieldConfig) -> BoolArray:
    """(K,): the beams that beam skipping keeps (all, when too many would be skipped)."""
    n, k = distances.shape
    if k == 0 or n == 0:
        return np.ones(k, dtype=bool)
    agree = np.count_nonzero(distances < np.float32(config.beam_skip_distance), axis=0) / n
    keep = np.asarray(agree > config.beam_skip_threshold)
    if np.count_nonzero(~keep) >= k * config.beam_skip_error_threshold:
        return np.ones(k, dtype=bool)
    return keep


def log_likelihood(
    field: DistanceField,
    particles: FloatArray,
    scan: LaserScan,
    config: LikelihoodFieldConfig | None = None,
    *,
    converged: bool = True,
) -> FloatArray:
    """The scan's log-likelihood for each particle (module docstring).

    Args:
        field: The map's distance field (:func:`server.core.grid.distance_field`).
        particles: (N, 3) robot poses (x, y, theta), world frame.
        scan: One scan; its ``sensor_pose`` is the sensor on the robot.
        config: The model's parameters (default :class:`LikelihoodFieldConfig`).
        converged: Whether the filter has converged; beam skipping, when configured, acts
            only then (as nav2_amcl's).

    Returns:
        (N,) float64 log-likelihoods; all zeros if no beam is usable.
    """
    config = LikelihoodFieldConfig() if config is None else config
    d = endpoint_distances(field, particles, scan, config)
    if d.shape[1] == 0:
        return np.zeros(d.shape[0], dtype=np.float64)
    _, range_max = usable_range(scan, config)
    pz = beam_probabilities(d, config=config, range_max=range_max)
    if config.beam_skip and converged:
        pz = pz[:, beam_skip_mask(d, config)]
    if config.combine == "amcl":
        return np.log1p(np.sum(pz * pz * pz, axis=1, dtype=np.float64))
    return np.sum(np.log(pz), axis=1, dtype=np.float64)
