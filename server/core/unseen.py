"""Negative information: the landmarks a particle should see and the frame did not read.

A frame's readings say where the robot is; so does what the frame lacks. A particle from
whose pose a map landmark lies well inside the sensor's range and field of view expects a
reading of it; a frame without one is less likely there than at a pose from which that
landmark is out of view. The likelihood of a frame that reads none of the ``k`` landmarks
a particle expects is ``(1 - p_d) ** k`` for a detection probability ``p_d`` (the range
sensor model of Thrun, Burgard and Fox, *Probabilistic Robotics*, §6.6, where an expected
and missing feature is evidence; nav2_amcl's likelihood field has no such term for
landmarks, and MRPT's landmark likelihood has none either).

Why it matters here: a clutter reading (one that names a landmark out of view, at a range
and bearing that fit a ring of poses around it) concentrates a diffuse cloud onto that
ring, and without this term nothing refutes the ring for as long as the robot reads
nothing else -- in a room where it is far from every landmark, for tens of seconds.
Every frame that then reads nothing at all is strong evidence against the ring, whose
poses all expect the landmark the clutter named.

Kept conservative, because the map knows nothing of what hides a landmark (walls, people,
another robot) and a camera's matcher misses landmarks that are in view:

- ``detection_prob`` is a lower bound on how often a landmark well inside the view is read
  (0.5 by default), not a fitted rate;
- only landmarks inside ``range_margin`` × the sensor's range and ``fov_margin`` × its
  half field of view count (a landmark near the edge of the view may be just outside it
  for the true pose; a view all round has no edge);
- at most ``max_missing`` misses count per frame, so that a frame lost whole, or a dense
  map of which the camera matches only a few, costs a bounded amount;
- the landmarks the robot's agreement tallies call disagreeing (a landmark moved or
  missing in the map: :mod:`.agreement`) are not expected.

Among particles that agree on what is in view -- a tracking cloud -- the term is the same
for every particle and changes nothing; it separates hypotheses that expect different
landmarks. It is evaluated once per frame; a step without a frame (odometry alone) is
not a frame that read nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .landmark_model import RangeBearingSensor
from .types import BoolArray, FloatArray

_CHUNK_ELEMENTS = 1 << 20
"""Particles × landmarks evaluated at a time (bounded memory for a diffuse cloud on a
large map)."""


@dataclass(frozen=True, kw_only=True)
class UnseenConfig:
    """How expected landmarks that were not read weigh a particle (see the module doc)."""

    detection_prob: float = 0.5
    """A lower bound on the probability that a landmark well inside the view is read."""
    range_margin: float = 0.85
    """Only landmarks within this fraction of the sensor's maximum range are expected."""
    fov_margin: float = 0.8
    """... and within this fraction of its half field of view."""
    max_missing: int = 2
    """At most this many expected landmarks count as missing per frame."""

    def __post_init__(self) -> None:
        if not 0.0 < self.detection_prob < 1.0:
            raise ValueError(f"detection_prob must be in (0, 1), got {self.detection_prob}")
        for name in ("range_margin", "fov_margin"):
            v = getattr(self, name)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"{name} must be in (0, 1], got {v}")
        if self.max_missing < 1:
            raise ValueError(f"max_missing must be at least 1, got {self.max_missing}")

    @property
    def log_miss(self) -> float:
        """log(1 - p_d): the log-likelihood of one expected landmark not read."""
        return math.log1p(-self.detection_prob)


def expected_counts(
    poses: FloatArray,
    cos_sin: tuple[FloatArray, FloatArray],
    landmarks_xy: FloatArray,
    sensor: RangeBearingSensor,
    config: UnseenConfig,
) -> FloatArray:
    """How many of ``landmarks_xy`` (M, 2) each pose of ``poses`` (N, 3) expects to read
    (well inside the view: see :class:`UnseenConfig`), (N,) float.

    Args:
        cos_sin: cos and sin of the poses' headings, each (N,).
    """
    n = poses.shape[0]
    counts = np.zeros(n)
    if landmarks_xy.shape[0] == 0 or n == 0:
        return counts
    reach = config.range_margin * sensor.max_range
    near = sensor.min_range / config.range_margin
    # only the landmarks within reach of the cloud's bounding box can be in view
    lo = poses[:, :2].min(axis=0) - reach
    hi = poses[:, :2].max(axis=0) + reach
    inside = np.all((landmarks_xy >= lo) & (landmarks_xy <= hi), axis=1)
    lm = landmarks_xy[inside]
    if lm.shape[0] == 0:
        return counts
    half = config.fov_margin * sensor.fov / 2.0
    cos, sin = cos_sin
    step = max(1, _CHUNK_ELEMENTS // n)
    for j in range(0, lm.shape[0], step):
        part = lm[j : j + step]
        dx = part[None, :, 0] - poses[:, 0:1]
        dy = part[None, :, 1] - poses[:, 1:2]
        r2 = dx * dx + dy * dy
        seen: BoolArray = r2 <= reach * reach
        if near > 0.0:
            seen &= r2 >= near * near
        ahead = cos[:, None] * dx + sin[:, None] * dy
        side = cos[:, None] * dy - sin[:, None] * dx
        if sensor.fov >= 2.0 * np.pi:
            pass  # a view all round has no edge
        elif half < np.pi / 2:
            seen &= (ahead > 0.0) & (np.abs(side) <= math.tan(half) * ahead)
        else:
            seen &= np.abs(np.arctan2(side, ahead)) <= half
        counts += seen.sum(axis=1)
    return counts


def unseen_log_likelihood(
    poses: FloatArray,
    cos_sin: tuple[FloatArray, FloatArray],
    landmarks_xy: FloatArray,
    read: BoolArray,
    sensor: RangeBearingSensor,
    config: UnseenConfig,
) -> FloatArray | None:
    """The log-likelihood (N,) of a frame not reading the landmarks each pose expects,
    or None when no pose expects any (the term is then zero for all).

    Args:
        poses: (N, 3) particle poses, world frame.
        cos_sin: cos and sin of their headings, each (N,).
        landmarks_xy: (M, 2) the map's landmarks, world frame.
        read: (M,) bool, the landmarks not to expect: those the frame read (any candidate
            of an ambiguous reading included) and those left out as disagreeing.
    """
    counts = expected_counts(poses, cos_sin, landmarks_xy[~read], sensor, config)
    if not counts.any():
        return None
    return np.minimum(counts, float(config.max_missing)) * config.log_miss
