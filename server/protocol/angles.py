"""Angles wrapped to (-π, π], the project's one convention, for the protocol and the clients.

The core has the same function (:func:`server.core.se2.wrap_angle`): the protocol does not
import the core (clients that must not see the estimator import the protocol), so the two
definitions are kept on purpose, and ``tests/test_se2.py`` holds both to the convention
(π stays π, -π becomes π)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from server.protocol.types import FloatArray

_TWO_PI = 2.0 * math.pi


def wrap_angle(angle: ArrayLike) -> FloatArray:
    """Angles (radians, any shape, preserved) wrapped to (-π, π]."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + np.pi, _TWO_PI) - np.pi
    # mod maps odd multiples of pi to -pi; the convention is (-pi, pi].
    return np.where(wrapped <= -np.pi, wrapped + _TWO_PI, wrapped)


def wrap_scalar(angle: float) -> float:
    """One angle (radians) wrapped to (-π, π], without numpy's per-call cost; the same
    value as :func:`wrap_angle` bit for bit (``fmod`` then a shift is how numpy's ``mod``
    computes)."""
    wrapped = math.fmod(angle + math.pi, _TWO_PI)
    if wrapped < 0.0:
        wrapped += _TWO_PI
    wrapped -= math.pi
    return math.pi if wrapped <= -math.pi else wrapped
