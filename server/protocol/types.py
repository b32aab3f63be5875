"""The protocol's array and geometry aliases, used by every protocol module and by clients.

The core has the same aliases in ``server/core/types.py``: the protocol does not import
the core (it is the wire contract, shared with clients that must not see the estimator),
so the two definitions are kept on purpose; they are the same types to mypy."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
"""float64 array."""
IntArray = NDArray[np.int64]
"""int64 array (ids, steps)."""
Room = tuple[float, float, float, float]
"""Axis-aligned bounds ``(xmin, ymin, xmax, ymax)`` in metres, world frame."""
