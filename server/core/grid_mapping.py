"""Occupancy-grid mapping with known poses (Thrun et al., Probabilistic Robotics §9.2):
log-odds updates by ray casting each scan into a grid.

For each scan, from the sensor's pose: the cells along a beam up to half a cell short of
its endpoint are observed free (``l_free``), the endpoint's cell occupied (``l_occupied``).
A beam without a return (at or beyond ``no_return_range``, or +inf) says only that the
space in front is free: it clears up to ``clear_range``. A return farther than
``max_usable_range`` is treated the same way (long returns are where a small heading error
smears a wall most). Within one scan a cell is updated at most once, and a cell that any of
the scan's beams ends in is occupied for that scan, whatever other beams passed through
it. Log-odds are clamped to ``[-clamp, clamp]`` so that a moved object can still be
unlearned.

Rays are sampled every half cell (a vectorized approximation of Bresenham's traversal: at
that spacing a ray can miss a cell only where it clips a corner).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .grid import OccupancyGrid
from .types import FloatArray, IntArray


def logit(p: float) -> float:
    """``log(p / (1 - p))``."""
    return math.log(p / (1.0 - p))


@dataclass(frozen=True, kw_only=True)
class GridMappingConfig:
    """Parameters of :func:`build_grid`.

    ``resolution``: metres per cell. ``l_occupied``, ``l_free``: the inverse sensor model's
    log-odds at a beam's endpoint and along it (p 0.9 and 0.4: a hit outweighs five
    passes, about Cartographer's ratio, so walls that beams graze stay walls).
    ``clamp``: |log-odds| at most. ``occupied_p``, ``free_p``: a cell is occupied above,
    free below these probabilities, else unknown (with these defaults one hit makes a cell
    occupied, three free passes make it free). ``margin``: metres of grid beyond every sensor
    position and endpoint. ``max_cells_side``: the grid's width and height at most.
    """

    resolution: float = 0.05
    l_occupied: float = logit(0.9)
    l_free: float = logit(0.4)
    clamp: float = 5.0
    occupied_p: float = 0.65
    free_p: float = 0.25
    range_min: float = 0.0
    no_return_range: float = 81.0
    max_usable_range: float = 30.0
    clear_range: float = 5.0
    margin: float = 1.0
    max_cells_side: int = 4096

    def __post_init__(self) -> None:
        if not (math.isfinite(self.resolution) and self.resolution > 0.0):
            raise ValueError(f"resolution must be > 0, got {self.resolution!r}")
        if not (self.l_occupied > 0.0 and self.l_free < 0.0 and self.clamp > 0.0):
            raise ValueError("l_occupied must be > 0, l_free < 0 and clamp > 0")
        if not 0.0 < self.free_p < self.occupied_p < 1.0:
            raise ValueError("needs 0 < free_p < occupied_p < 1")
        if not 0.0 < self.clear_range <= self.max_usable_range:
            raise ValueError("needs 0 < clear_range <= max_usable_range")


@dataclass(frozen=True, kw_only=True, eq=False)
class GridMapping:
    """The result of :func:`build_grid`: the classified ``grid`` and its ``log_odds``
    ((H, W) float32, the same layout), and how many beams were used as hits and as
    free-space-only rays."""

    grid: OccupancyGrid
    log_odds: NDArray[np.float32]
    hits: int
    clearing_rays: int


def _sensor_poses(poses: FloatArray, sensor_pose: tuple[float, float, float]) -> FloatArray:
    sx, sy, sth = sensor_pose
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    return np.column_stack(
        [
            poses[:, 0] + c * sx - s * sy,
            poses[:, 1] + s * sx + c * sy,
            poses[:, 2] + sth,
        ]
    )


def _beams(
    ranges: NDArray[np.float32], config: GridMappingConfig
) -> tuple[NDArray[np.bool_], NDArray[np.bool_], FloatArray]:
    """Per beam (S, B): is a hit, is a clearing ray, and its free length (m)."""
    r = np.asarray(ranges, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = ~np.isnan(r) & (r > config.range_min)
        hit = valid & (r < config.no_return_range) & (r <= config.max_usable_range)
    clear = valid & ~hit
    half = 0.5 * config.resolution
    length = np.where(hit, np.maximum(r - half, 0.0), np.where(clear, config.clear_range, 0.0))
    return hit, clear, length


def build_grid(
    poses: ArrayLike,
    ranges: ArrayLike,
    angles: ArrayLike,
    *,
    sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    config: GridMappingConfig | None = None,
) -> GridMapping:
    """Build an occupancy grid from scans taken at known poses (module docstring).

    Args:
        poses: (S, 3) robot poses (x, y, theta), world frame.
        ranges: (S, B) ranges (m); NaN is no reading, +inf or ``>= no_return_range`` no
            return.
        angles: (B,) beam bearings in the sensor frame (rad).
        sensor_pose: The sensor on the robot (x, y, theta).
        config: Parameters (default :class:`GridMappingConfig`).

    Returns:
        The grid (axis-aligned, origin yaw 0, spanning every sensor position and endpoint
        plus the margin) and its log-odds.

    Raises:
        ValueError: mismatched shapes, or a grid that would be wider or taller than
            ``max_cells_side`` (use a coarser resolution).
    """
    config = GridMappingConfig() if config is None else config
    p = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(ranges, dtype=np.float32)
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    if r.ndim != 2 or r.shape != (p.shape[0], a.shape[0]):
        raise ValueError(f"ranges must be (S, B) = ({p.shape[0]}, {a.shape[0]}), got {r.shape}")
    if p.shape[0] == 0:
        raise ValueError("needs at least one scan")
    if not np.isfinite(p).all():
        raise ValueError("poses must be finite")
    sensors = _sensor_poses(p, sensor_pose)
    hit, clear, length = _beams(r, config)
    reach = np.where(hit, r, np.where(clear, config.clear_range, 0.0))
    ang = sensors[:, 2:3] + a[None, :]
    ex = sensors[:, 0:1] + reach * np.cos(ang)
    ey = sensors[:, 1:2] + reach * np.sin(ang)
    xs = np.concatenate([sensors[:, 0], ex[hit | clear]])
    ys = np.concatenate([sensors[:, 1], ey[hit | clear]])
    res = config.resolution
    # whole cells from the world origin, rounded so that 0.05 * -418 prints as -20.9
    x0 = round(math.floor((xs.min() - config.margin) / res) * res, 9)
    y0 = round(math.floor((ys.min() - config.margin) / res) * res, 9)
    w = math.ceil((xs.max() + config.margin - x0) / res) + 1
    h = math.ceil((ys.max() + config.margin - y0) / res) + 1
    if w > config.max_cells_side or h > config.max_cells_side:
        raise ValueError(
            f"the grid would be {w} x {h} cells at {res:g} m, more than "
            f"{config.max_cells_side} a side: use a coarser resolution"
        )
    log_odds = np.zeros(h * w, dtype=np.float32)
    step = 0.5 * res
    l_free, l_occupied = np.float32(config.l_free), np.float32(config.l_occupied)
    clamp = np.float32(config.clamp)
    for k in range(p.shape[0]):
        occupied = _cells(ex[k, hit[k]], ey[k, hit[k]], x0, y0, res, (h, w))
        occupied = np.unique(occupied)
        n = np.floor(length[k] / step).astype(np.int64)
        total = int(n.sum())
        if total:
            beam = np.repeat(np.arange(n.shape[0]), n)
            starts = np.cumsum(n) - n
            t = (np.arange(total) - np.repeat(starts, n) + 0.5) * step
            fx = sensors[k, 0] + t * np.cos(ang[k, beam])
            fy = sensors[k, 1] + t * np.sin(ang[k, beam])
            free = np.unique(_cells(fx, fy, x0, y0, res, (h, w)))
            free = free[~np.isin(free, occupied, assume_unique=True)]
            log_odds[free] = np.maximum(log_odds[free] + l_free, -clamp)
        log_odds[occupied] = np.minimum(log_odds[occupied] + l_occupied, clamp)
    log_odds = log_odds.reshape(h, w)
    cells = np.full((h, w), -1, dtype=np.int8)
    cells[log_odds > logit(config.occupied_p)] = 100
    cells[log_odds < logit(config.free_p)] = 0
    grid = OccupancyGrid(cells=cells, resolution=res, origin=(x0, y0, 0.0))
    return GridMapping(
        grid=grid,
        log_odds=log_odds,
        hits=int(hit.sum()),
        clearing_rays=int(clear.sum()),
    )


def _cells(
    x: FloatArray, y: FloatArray, x0: float, y0: float, res: float, shape: tuple[int, int]
) -> IntArray:
    """Flat indices (row * w + col) of world points. The grid spans them all by
    construction; the clip only guards against rounding at its edges."""
    h, w = shape
    col = np.clip(np.floor((x - x0) / res), 0, w - 1).astype(np.int64)
    row = np.clip(np.floor((y - y0) / res), 0, h - 1).astype(np.int64)
    return row * w + col
