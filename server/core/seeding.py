"""Seeding a particle set in a region: what relocalizing a robot draws (pure numpy).

A region is a :class:`Disc`, a :class:`Polygon` (both with uniform headings) or a
:class:`PoseGaussian` (nav2's initial pose); ``None`` is the whole map, which the
localizer seeds itself. The service checks a relocalize request's bounds and hands the
region here; the draws come from the robot's filter RNG.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .particles import gaussian_poses, uniform_headings, uniform_in_disc, uniform_in_polygon
from .types import FloatArray


@dataclass(frozen=True)
class Disc:
    """Positions uniform in the disc of ``center`` (2,) and ``radius`` (m, world frame)."""

    center: tuple[float, float]
    radius: float


@dataclass(frozen=True)
class Polygon:
    """Positions uniform inside the simple polygon ``vertices`` ((V, 2) m, world frame)."""

    vertices: tuple[tuple[float, float], ...]


@dataclass(frozen=True)
class PoseGaussian:
    """Poses from N(``mean``, ``cov``): (x, y, θ) and its 3×3 covariance (m², rad²)."""

    mean: tuple[float, float, float]
    cov: tuple[tuple[float, float, float], ...]


Region = Disc | Polygon | PoseGaussian
"""Where a relocalized filter's particles are drawn."""


def seed_poses(region: Region | None, n: int, rng: np.random.Generator) -> FloatArray | None:
    """Draw ``n`` particle poses in ``region``.

    Args:
        region: a :class:`Disc` or :class:`Polygon` (positions uniform, headings uniform
            in (-π, π]), a :class:`PoseGaussian`, or None (the whole map: nothing drawn
            here; the localizer spreads its particles itself).
        n: the number of poses.
        rng: the filter's generator. ``n`` uniform headings are drawn from it first
            whatever the region (the order the service has always used, so a seeded run
            draws the same numbers), then the positions or the Gaussian poses.

    Returns:
        (n, 3) poses (x, y, θ) in the world frame, θ wrapped to (-π, π]; None for the
        whole map.
    """
    headings = uniform_headings(n, rng)
    if region is None:
        return None
    if isinstance(region, Disc):
        xy = uniform_in_disc(np.asarray(region.center, dtype=float), region.radius, n, rng)
        return np.column_stack([xy, headings])
    if isinstance(region, Polygon):
        xy = uniform_in_polygon(np.asarray(region.vertices, dtype=float), n, rng)
        return np.column_stack([xy, headings])
    return gaussian_poses(np.asarray(region.mean), np.asarray(region.cov), n, rng)
