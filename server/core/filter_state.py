"""One robot's particle filter as plain data: :class:`FilterState`, which
:func:`~server.core.batch.step_batch` reads and writes, and the few functions that make,
reset and re-map it.

A state is *seeded* once it holds a :class:`Cloud` (``state.cloud`` is None until the
first step, or after a reset that forgets the particles): the particles of a seeded state
are never optional. The strategy parts read and write the fields they own and nothing
else: the beacon strategy (:mod:`.beacon_strategy`) ``last_beacon`` and
``respread_streak``; recovery (:mod:`.injection`) ``mcl``, ``fit_ema``,
``surprise_streak``, ``unexplained`` and ``trusted``; the estimate ``anchor``; the
covariance floor (:mod:`.info_floor`) ``floor``; the agreement tallies (:mod:`.agreement`)
``agreement``. ``seeding`` is derived from the maps (:func:`seed_areas`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Final, Protocol

import numpy as np

from .agreement import AgreementState
from .grid import OccupancyGrid
from .info_floor import FloorMemory
from .laser_map import LaserMap, laser_map
from .localizer_config import LocalizerConfig
from .maps import BeaconMap, LandmarkMap
from .particles import as_particles
from .recovery import AugmentedMcl
from .se2 import wrap_angle
from .types import BoolArray, FloatArray, Room

SEED_MARGIN_M = 1.0
"""Margin (m) about the landmarks' bounding box when it stands in for the room."""


@dataclass(eq=False)
class Cloud:
    """A seeded particle set (mutable: the step replaces its arrays).

    poses: (N, 3) x, y (m), θ (rad, in (-π, π]), world frame, column-major; log_w: (N,)
    log-weights (normalized after a step); cos_sin: cos and sin (N,) of the headings of
    ``poses`` when known (a cache the motion update reuses), else None.
    """

    poses: FloatArray
    log_w: FloatArray
    cos_sin: tuple[FloatArray, FloatArray] | None = None


@dataclass(frozen=True, eq=False)
class SeedAreas:
    """Where a filter on these maps may seed (see :func:`seed_areas`)."""

    region: tuple[Room, str] | None
    """The box of the uniform start and its label (``'room'`` or ``'landmarks'``), or None
    when neither the room nor the landmarks are usable."""
    beacon_ok: BoolArray
    """(B,) which beacons' discs are usable seed regions (finite, within
    ``max_coordinate``)."""
    min_radius: float
    """The smallest scope radius on the map (m; inf without beacons, NaN if one is NaN)."""


@dataclass(eq=False, kw_only=True)
class FilterState:
    """One robot's filter: its configuration, maps and generator, its particles, and the
    bookkeeping of the strategy parts (see the module docstring). Mutable; every draw
    uses ``rng``."""

    config: LocalizerConfig
    landmarks: LandmarkMap
    beacons: BeaconMap
    room: Room
    rng: np.random.Generator
    seeding: SeedAreas
    laser_map: LaserMap | None = None
    """The occupancy grid with its distance field and free cells (:mod:`.laser_map`), or
    None: the map has no grid. With one that has a free cell, a uniform start draws from
    its free space instead of the room (:func:`~.beacon_strategy.seed_region`)."""
    cloud: Cloud | None = None
    """The particles; None until seeded."""
    mcl: AugmentedMcl
    """Augmented MCL's slow and fast fit averages."""
    fit_ema: float | None = None
    """A smoothed per-reading fit (health)."""
    surprise_streak: int = 0
    """Consecutive frames with readings that the cloud did not explain."""
    unexplained: dict[int, int] = field(default_factory=dict)
    """Map row -> consecutive frames in which its reading went unexplained."""
    trusted: bool = False
    """Whether a particle of the cloud has explained a frame's readings since it was
    seeded (until then, a low fit injects at once: there is no track to keep)."""
    last_beacon: str | None = None
    """Id of the beacon detected most recently (a seed region of last resort)."""
    respread_streak: int = 0
    """Consecutive steps on which consistency control wanted to re-spread."""
    anchor: FloatArray | None = None
    """The last reported pose moved by the odometry since (the mode estimate's prior)."""
    floor: FloorMemory = field(default_factory=FloorMemory)
    """What the covariance floor has counted since the cloud was seeded."""
    beacon_evidence: dict[str, float] = field(default_factory=dict)
    """Beacon id -> the nats by which its recent detections contradict the cloud
    (:mod:`.beacon_evidence`)."""
    agreement: AgreementState | None = None
    """The tallies of the readings' agreement with the belief (:mod:`.agreement`): they
    are about the data, so a reset keeps them; a map edit drops those of what moved."""


class KeepGrid(Enum):
    """The type of :data:`KEEP_GRID`."""

    KEEP = "keep"


KEEP_GRID: Final = KeepGrid.KEEP
""":func:`set_maps`'s default for ``grid``: the filter keeps the grid it has."""


def _laser_map_of(grid: OccupancyGrid | LaserMap | None) -> LaserMap | None:
    if grid is None or isinstance(grid, LaserMap):
        return grid
    return laser_map(grid)


class HasFilterState(Protocol):
    """What the batched step takes: anything that holds a :class:`FilterState` (the
    :class:`~server.core.localizer.Localizer`)."""

    @property
    def state(self) -> FilterState: ...


def new_state(
    config: LocalizerConfig,
    *,
    landmarks: LandmarkMap,
    beacons: BeaconMap,
    room: Room,
    rng: np.random.Generator,
    grid: OccupancyGrid | LaserMap | None = None,
) -> FilterState:
    """A filter on these maps, not seeded yet (its first step seeds it). ``grid``'s
    distance field is computed here, once (:func:`~.laser_map.laser_map`); a
    :class:`~.laser_map.LaserMap` is used as given (several filters may share one)."""
    return FilterState(
        config=config,
        landmarks=landmarks,
        beacons=beacons,
        room=room,
        rng=rng,
        seeding=seed_areas(config, landmarks, beacons, room),
        laser_map=_laser_map_of(grid),
        mcl=AugmentedMcl(alpha_slow=config.alpha_slow, alpha_fast=config.alpha_fast),
        agreement=None if config.agreement is None else AgreementState(config.agreement),
    )


def reset(state: FilterState, poses: FloatArray | None) -> Cloud | None:
    """Start over: seed with ``poses`` (N, 3), world frame, or with None forget the
    particles (the next step seeds them). The recovery streaks, the trust, the floor's
    count and the mode estimate's anchor start over too; the agreement tallies stay.

    Headings outside (-π, π] are wrapped; poses that are unusable anyway (non-finite, too
    far) are kept as given (the next step re-seeds them). Returns the new cloud."""
    if poses is None:
        state.cloud = None
    else:
        particles = as_particles(poses)
        if particles.shape[0] > 0:
            theta = particles[:, 2]
            out = np.abs(theta) > np.pi
            if out.any():
                theta[out] = wrap_angle(theta[out])
        n = len(poses)
        state.cloud = Cloud(poses=particles, log_w=np.full(n, -np.log(max(n, 1))))
    cfg = state.config
    state.mcl = AugmentedMcl(alpha_slow=cfg.alpha_slow, alpha_fast=cfg.alpha_fast)
    state.fit_ema = None
    state.surprise_streak = 0
    state.respread_streak = 0
    state.trusted = False
    state.anchor = None
    state.floor = FloorMemory()
    state.unexplained = {}
    state.beacon_evidence = {}
    return state.cloud


def seed_areas(
    config: LocalizerConfig, landmarks: LandmarkMap, beacons: BeaconMap, room: Room
) -> SeedAreas:
    """Where the filter may seed (see :func:`~.beacon_strategy.seed_region`) and which
    beacons' discs it may seed in (finite, within ``max_coordinate``)."""
    lim = config.max_coordinate
    box = np.asarray(room, dtype=np.float64)
    region: tuple[Room, str] | None
    if (
        box.shape == (4,)
        and bool(np.all(np.abs(box) <= lim))
        and box[0] < box[2]
        and box[1] < box[3]
    ):
        region = (room, "room")
    else:
        xy = landmarks.xy
        xy = xy[np.all(np.abs(xy) <= lim - SEED_MARGIN_M, axis=1)]
        if xy.shape[0]:
            lo, hi = xy.min(axis=0) - SEED_MARGIN_M, xy.max(axis=0) + SEED_MARGIN_M
            region = ((float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), "landmarks")
        else:
            region = None
    b = beacons
    return SeedAreas(
        region=region,
        beacon_ok=np.asarray(
            np.all(np.abs(b.xy) <= lim, axis=1) & (b.radius > 0.0) & (b.radius <= lim)
        ).reshape(len(b)),
        min_radius=float(b.radius.min()) if len(b) else np.inf,
    )


def set_maps(
    state: FilterState,
    *,
    landmarks: LandmarkMap | None = None,
    beacons: BeaconMap | None = None,
    room: Room | None = None,
    grid: OccupancyGrid | LaserMap | KeepGrid | None = KEEP_GRID,
) -> None:
    """Swap the maps under a running filter (a beacon registered, a map edited): the
    agreement tallies of what moved are dropped, the seed areas recomputed; a new ``grid``
    gets its distance field computed (a :class:`~.laser_map.LaserMap` is used as given),
    None removes the grid, :data:`KEEP_GRID` (the default) leaves it as it is."""
    if state.agreement is not None:
        state.agreement.forget(
            state.landmarks if landmarks is None else landmarks,
            None if landmarks is None else state.landmarks,
            state.beacons if beacons is None else beacons,
            None if beacons is None else state.beacons,
        )
    if landmarks is not None:
        state.landmarks = landmarks
    if beacons is not None:
        state.beacons = beacons
    if room is not None:
        state.room = room
    if not isinstance(grid, KeepGrid):
        state.laser_map = _laser_map_of(grid)
    state.seeding = seed_areas(state.config, state.landmarks, state.beacons, state.room)


def unusable(cloud: Cloud | None, config: LocalizerConfig) -> str | None:
    """Why a particle set cannot be used, or None if it can (or is not seeded yet: the
    next step seeds it): no particles, a NaN or infinite coordinate or one past
    ``max_coordinate``, a NaN or infinite log-weight, or every weight zero. O(N): two
    reductions over the poses, one over the weights."""
    if cloud is None:
        return None
    poses, log_w = cloud.poses, cloud.log_w
    if poses.shape[0] == 0 or log_w.shape[0] != poses.shape[0]:
        return "empty particle set"
    lim = config.max_coordinate
    if not (float(poses.max()) <= lim and float(poses.min()) >= -lim):  # NaN fails too
        return "non-finite or out-of-range particles"
    return None if np.isfinite(log_w.max()) else "non-finite or all-zero weights"
