"""Tiny planar geometry helpers of the simulated world (deliberately not shared with the server).

Poses are (x, y, theta) in the world frame: x right, y up, theta counter-clockwise from +x.
"""

from __future__ import annotations

import math

import numpy as np

from server.protocol.types import FloatArray

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: FloatArray) -> FloatArray:
    """Wrap angles (any shape, radians) to (-pi, pi]."""
    wrapped = np.asarray(np.mod(np.asarray(angle, dtype=np.float64) + math.pi, TWO_PI) - math.pi)
    return np.where(wrapped <= -math.pi, wrapped + TWO_PI, wrapped)


def wrap_scalar(angle: float) -> float:
    """Wrap one angle (radians) to (-pi, pi]."""
    wrapped = math.fmod(angle + math.pi, TWO_PI)
    if wrapped < 0.0:
        wrapped += TWO_PI
    wrapped -= math.pi
    return math.pi if wrapped <= -math.pi else wrapped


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
