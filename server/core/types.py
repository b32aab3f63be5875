"""The array aliases and the room type of the estimation core, defined once.

Shapes and frames are given where each is used; these only name the dtypes.
"""

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
"""float64 array: poses, positions, readings, covariances, log-weights."""
IntArray = NDArray[np.int64]
"""int64 array: landmark ids, map rows, counts."""
IndexArray = NDArray[np.intp]
"""Platform index array (what ``searchsorted`` and ``argsort`` return): the particle
indices that resampling draws."""
BoolArray = NDArray[np.bool_]
"""bool array: masks."""

Room = tuple[float, float, float, float]
"""Axis-aligned bounds ``(xmin, ymin, xmax, ymax)`` in metres, world frame."""
