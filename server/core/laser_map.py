"""The occupancy grid a filter localizes a laser on: the grid, its distance field (computed
once, when the map is given to the filter) and its free cells (where a uniform start may
put a particle), with the two things the filter does with them: score a scan
(:func:`scan_log_likelihood`, with what the best particle explains of it,
:func:`scan_fit`) and draw poses uniform over free space (:func:`uniform_in_free`).

A cell is *free* when its value is 0 (known free, :attr:`.grid.OccupancyGrid.free`):
occupied, in-between and unknown cells never receive a particle of a uniform start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .grid import DistanceField, OccupancyGrid, distance_field
from .laser_model import (
    LaserScan,
    LikelihoodFieldConfig,
    endpoint_distances,
    log_likelihood,
    usable_range,
    used_beams,
)
from .types import FloatArray, IntArray

GATE_SIGMAS = 3.29
"""A beam is *explained* by a pose when its endpoint is within this many ``sigma_hit`` of
a wall: the two-sided 99.9 % gate of a Gaussian, the landmark readings' gate."""

SEED_INSET = 1e-3
"""Drawn positions stay this fraction of a cell away from the cell's edges, so that the
rounding of the world-to-grid transform never moves one into a neighbouring cell."""


@dataclass(frozen=True, kw_only=True, eq=False)
class LaserMap:
    """A grid ready for the filter.

    ``grid``: the map. ``field``: its distance field (:func:`~.grid.distance_field`).
    ``free_rows``, ``free_cols``: (F,) the cells of value 0, row-major order.
    """

    grid: OccupancyGrid
    field: DistanceField
    free_rows: IntArray
    free_cols: IntArray

    @property
    def n_free(self) -> int:
        return int(self.free_rows.shape[0])


def laser_map(grid: OccupancyGrid, *, max_distance: float = 2.0) -> LaserMap:
    """The grid with its distance field (capped at ``max_distance`` m, nav2_amcl's
    ``laser_likelihood_max_dist``) and its free cells."""
    rows, cols = np.nonzero(grid.free)
    return LaserMap(
        grid=grid,
        field=distance_field(grid, max_distance=max_distance),
        free_rows=rows.astype(np.int64),
        free_cols=cols.astype(np.int64),
    )


def uniform_in_free(lmap: LaserMap, n: int, rng: np.random.Generator) -> FloatArray:
    """n poses (n, 3) uniform over the grid's free cells (area-uniform: a cell is drawn,
    then a point inside it) and over headings, world frame. The grid must have a free
    cell."""
    if lmap.n_free == 0:
        raise ValueError("uniform_in_free: the grid has no free cell")
    pick = rng.integers(0, lmap.n_free, size=n)
    u = SEED_INSET + (1.0 - 2.0 * SEED_INSET) * rng.random((n, 3))
    g = lmap.grid
    x0, y0, yaw = g.origin
    c, s = math.cos(yaw), math.sin(yaw)
    gu = (lmap.free_cols[pick] + u[:, 0]) * g.resolution
    gv = (lmap.free_rows[pick] + u[:, 1]) * g.resolution
    return np.column_stack(
        [x0 + c * gu - s * gv, y0 + s * gu + c * gv, np.pi - 2.0 * np.pi * u[:, 2]]
    )


def scan_log_likelihood(
    lmap: LaserMap,
    particles: FloatArray,
    scan: LaserScan,
    config: LikelihoodFieldConfig,
    *,
    converged: bool = True,
) -> tuple[FloatArray, int]:
    """The scan's log-likelihood (N,) for each particle (:func:`.laser_model.log_likelihood`)
    and the number of beams it used (0: the scan says nothing, the log-likelihood is 0)."""
    n_beams = int(used_beams(scan, config)[0].shape[0])
    if n_beams == 0:
        return np.zeros(np.asarray(particles).shape[0]), 0
    return log_likelihood(lmap.field, particles, scan, config, converged=converged), n_beams


def scan_fit(
    lmap: LaserMap, best: FloatArray, scan: LaserScan, config: LikelihoodFieldConfig
) -> tuple[float, bool, bool]:
    """How well the best particle ``best`` (3,) explains the scan, as a landmark frame's
    fit is computed (:func:`~.recovery.observation_fit`): ``(fit, explained, tight)``.

    ``fit`` in (0, 1]: the geometric mean over the used beams of ``p(z_k | best)`` over the
    largest a beam can have (``z_hit + z_rand / range_max``, an endpoint on a wall).
    ``explained``: at least half of the used beams end within :data:`GATE_SIGMAS`
    ``sigma_hit`` of a wall. ``tight`` is the same (a laser frame has no Gaussian
    fallback: the best particle is the only test), returned apart so the caller can earn
    trust with it as it does with a landmark frame.
    """
    d = endpoint_distances(lmap.field, np.asarray(best, dtype=np.float64)[None], scan, config)[0]
    k = d.shape[0]
    if k == 0:
        return 1.0, True, True
    _, range_max = usable_range(scan, config)
    floor = config.z_rand / range_max
    peak = config.z_hit + floor
    dd = d.astype(np.float64)
    pz = config.z_hit * np.exp(-0.5 * dd * dd / (config.sigma_hit * config.sigma_hit)) + floor
    fit = float(np.exp(np.mean(np.log(pz / peak))))
    ok = 2 * int(np.count_nonzero(dd <= GATE_SIGMAS * config.sigma_hit)) >= k
    return fit, ok, ok
