"""Tiny planar geometry helpers of the simulated world (deliberately not shared with the
estimator; angles wrap with the protocol's :func:`~server.protocol.angles.wrap_angle`).

Poses are (x, y, theta) in the world frame: x right, y up, theta counter-clockwise from +x.
"""

from __future__ import annotations

import numpy as np

from server.protocol.angles import wrap_angle
from server.protocol.types import FloatArray


def relative_pose(start: FloatArray, end: FloatArray) -> FloatArray:
    """The motion from ``start`` to ``end`` poses, in the frame of ``start``.

    ``start``, ``end``: shape (n, 3), world frame. Returns shape (n, 3) of (dx, dy, dtheta),
    dtheta wrapped to (-pi, pi].
    """
    a = np.asarray(start, dtype=np.float64)
    b = np.asarray(end, dtype=np.float64)
    c = np.cos(a[:, 2])
    s = np.sin(a[:, 2])
    gx = b[:, 0] - a[:, 0]
    gy = b[:, 1] - a[:, 1]
    out = np.empty((len(a), 3))
    out[:, 0] = c * gx + s * gy
    out[:, 1] = -s * gx + c * gy
    out[:, 2] = wrap_angle(b[:, 2] - a[:, 2])
    return out


def arc_length(points: FloatArray) -> FloatArray:
    """Cumulative length along a polyline. ``points``: shape (n, 2). Returns shape (n,), [0] = 0."""
    seg = np.hypot(np.diff(points[:, 0]), np.diff(points[:, 1]))
    return np.concatenate(([0.0], np.cumsum(seg)))
