"""Occupancy grids in the core, and their distance field.

A grid is axis-aligned in its own frame, whose pose in the world is ``origin`` (x, y, yaw:
the lower-left corner of cell (0, 0)). ``cells[i, j]`` covers, in the grid frame,
``[j, j + 1) × [i, i + 1)`` times ``resolution``: row 0 is y-min. Values as in nav2's
``OccupancyGrid``: -1 unknown, 0 free, 100 occupied, 1..99 in between.

:func:`distance_field` is the likelihood-field model's precomputation (Thrun et al.,
Probabilistic Robotics §6.4): for every cell, the Euclidean distance (m) from its centre to
the centre of the nearest occupied cell, capped at ``max_distance``, computed once per map
with OpenCV's exact distance transform.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .types import BoolArray, FloatArray

Int8Array = NDArray[np.int8]
Float32Array = NDArray[np.float32]

OCCUPIED_AT = 65
"""A cell value at or above this counts as occupied (map_saver's threshold; in a trinary
grid only 100 is)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class OccupancyGrid:
    """An occupancy grid (see the module docstring for the layout).

    ``cells``: (H, W) int8. ``resolution``: metres per cell (> 0). ``origin``: (x, y, yaw)
    of cell (0, 0)'s lower-left corner in the world frame.
    """

    cells: Int8Array
    resolution: float
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        if self.cells.ndim != 2 or self.cells.dtype != np.int8:
            raise ValueError(
                f"cells must be an (H, W) int8 array, got {self.cells.dtype} {self.cells.shape}"
            )
        if not (math.isfinite(self.resolution) and self.resolution > 0.0):
            raise ValueError(f"resolution must be a positive number, got {self.resolution!r}")
        if len(self.origin) != 3 or not all(math.isfinite(v) for v in self.origin):
            raise ValueError(f"origin must be three finite numbers, got {self.origin!r}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in cells."""
        return (int(self.cells.shape[0]), int(self.cells.shape[1]))

    @property
    def occupied(self) -> BoolArray:
        """(H, W): cells at or above :data:`OCCUPIED_AT`."""
        return np.asarray(self.cells >= OCCUPIED_AT)

    @property
    def free(self) -> BoolArray:
        """(H, W): cells known free (value 0)."""
        return np.asarray(self.cells == 0)

    @property
    def unknown(self) -> BoolArray:
        """(H, W): cells of unknown occupancy (negative values)."""
        return np.asarray(self.cells < 0)

    def world_to_grid(self, xy: FloatArray) -> FloatArray:
        """World points (..., 2) in the grid frame, in cells (continuous: cell (i, j) spans
        column j ≤ u < j + 1, row i ≤ v < i + 1). Returns (..., 2) as (u, v) = (column, row)."""
        x0, y0, yaw = self.origin
        c, s = math.cos(yaw), math.sin(yaw)
        dx = np.asarray(xy[..., 0], dtype=np.float64) - x0
        dy = np.asarray(xy[..., 1], dtype=np.float64) - y0
        return np.stack([(c * dx + s * dy), (-s * dx + c * dy)], axis=-1) / self.resolution

    def cell_centers(self, rows: NDArray[np.intp], cols: NDArray[np.intp]) -> FloatArray:
        """World (x, y) of the centres of cells (rows, cols), shape (..., 2)."""
        x0, y0, yaw = self.origin
        c, s = math.cos(yaw), math.sin(yaw)
        u = (np.asarray(cols, dtype=np.float64) + 0.5) * self.resolution
        v = (np.asarray(rows, dtype=np.float64) + 0.5) * self.resolution
        return np.stack([x0 + c * u - s * v, y0 + s * u + c * v], axis=-1)


@dataclass(frozen=True, kw_only=True, eq=False)
class DistanceField:
    """Distance (m) from each cell of a grid to the nearest occupied cell, capped.

    ``distance``: (H + 2, W + 2) float32: the grid's cells with a one-cell border of
    ``max_distance`` all round, so a lookup clipped into the padded array gives any point off
    the map the cap. ``max_distance``: the cap (m). The grid's frame: ``resolution``,
    ``origin`` as the grid's.
    """

    distance: Float32Array
    max_distance: float
    resolution: float
    origin: tuple[float, float, float]

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grid (without the border)."""
        return (int(self.distance.shape[0]) - 2, int(self.distance.shape[1]) - 2)


def distance_field(
    grid: OccupancyGrid, *, max_distance: float = 2.0, unknown_is_far: bool = False
) -> DistanceField:
    """The capped distance transform of ``grid`` (to the nearest occupied cell, centre to
    centre, exact Euclidean: ``cv2.distanceTransform`` with ``DIST_MASK_PRECISE``).

    Args:
        grid: The map.
        max_distance: The cap (m), > 0: farther cells, and all cells of a grid without an
            occupied cell, get this. nav2_amcl's ``laser_likelihood_max_dist`` (2 m).
        unknown_is_far: Give unknown cells the cap, whatever their distance. False (nav2's
            way): an unknown cell scores by its distance to the nearest wall like any other,
            so a beam that ends just behind a mapped wall, where a built map is unknown, is
            not punished; unknown space away from walls is at the cap either way.

    Returns:
        The field, float32, with its one-cell border at the cap.
    """
    if not (math.isfinite(max_distance) and max_distance > 0.0):
        raise ValueError(f"max_distance must be a positive number, got {max_distance!r}")
    import cv2  # here, not at the top: importing the grid type should not load OpenCV

    h, w = grid.shape
    out = np.full((h + 2, w + 2), max_distance, dtype=np.float32)
    occupied = grid.occupied
    if occupied.any():
        src = np.where(occupied, 0, 255).astype(np.uint8)
        cells = cv2.distanceTransform(src, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
        metres = np.minimum(
            np.asarray(cells, dtype=np.float32) * np.float32(grid.resolution),
            np.float32(max_distance),
        )
        if unknown_is_far:
            metres[grid.unknown] = np.float32(max_distance)
        out[1:-1, 1:-1] = metres
    return DistanceField(
        distance=out,
        max_distance=float(max_distance),
        resolution=grid.resolution,
        origin=grid.origin,
    )
