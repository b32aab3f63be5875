"""The paper's strategy control over a :class:`~.filter_state.FilterState`: (a) where a
cloud is seeded (uniform in a detected beacon's disc with ``beacon_init``, else over the
room, see :func:`seed_region`) and (b) consistency control, the re-spread inside a
detected beacon's scope when the cloud has grown past ``respread_threshold`` of its radius
(:func:`consistency_control`; the ``full`` strategy's guards are in the
:mod:`server.core.localizer` docstring).

Reads the state's maps, seed areas and config; writes its ``cloud`` (seeding,
re-spread), ``last_beacon`` and ``respread_streak``. Every draw uses the state's ``rng``.
"""

from __future__ import annotations

import numpy as np

from .filter_state import Cloud, FilterState, reset
from .laser_map import uniform_in_free
from .localizer_io import BeaconReadings
from .particles import (
    PoseEstimate,
    as_particles,
    uniform_headings,
    uniform_in_disc,
    uniform_in_room,
)
from .resampling import systematic_resample
from .types import FloatArray


def detected_beacon(state: FilterState, detections: BeaconReadings, near: FloatArray | None) -> int:
    """Row of the detected beacon to use: the one nearest ``near`` (3,), else the
    smallest (among those whose disc is usable); -1 if none is detected."""
    ok, detected = state.seeding.beacon_ok, detections.detected
    if ok.shape[0] <= 8 and ok.shape == detected.shape:  # (a few: as lists, the same rows)
        pairs = zip(detected.tolist(), ok.tolist(), strict=True)
        found = [k for k, (d, usable) in enumerate(pairs) if d and usable]
        if len(found) <= 1:
            return found[0] if found else -1
        rows = np.array(found)
    else:
        rows = np.flatnonzero(detected & ok)
    if rows.size <= 1:
        return int(rows[0]) if rows.size else -1
    if near is None:
        return int(rows[np.argmin(state.beacons.radius[rows])])
    d = np.hypot(*(state.beacons.xy[rows] - near[:2]).T)
    return int(rows[np.argmin(d)])


def note_detections(state: FilterState, detections: BeaconReadings) -> None:
    """Remember the beacon detected this step (a seed region of last resort)."""
    if detections.detected.any():
        k = detected_beacon(state, detections, near=None)
        if k >= 0:
            state.last_beacon = state.beacons.ids[k]


def in_beacon_disc(
    state: FilterState, k: int, n: int, headings: FloatArray | None = None
) -> FloatArray:
    """n poses (n, 3) uniform in beacon k's scope, with ``headings`` (n,) or, if None,
    uniform headings (drawn after the positions)."""
    xy = uniform_in_disc(state.beacons.xy[k], float(state.beacons.radius[k]), n, state.rng)
    if headings is None:
        headings = uniform_headings(n, state.rng)
    return np.column_stack([xy, headings])


def seed_region(state: FilterState, n: int) -> tuple[FloatArray, str]:
    """n poses (n, 3) uniform over where the robot can be, with where that was: the free
    cells of the map's occupancy grid when it has one with a free cell (``'free space'``,
    :func:`~.laser_map.uniform_in_free`); else the map's room (``'room'``); if the room is
    unusable (not finite, no area, or past ``max_coordinate``), the landmarks' bounding box
    plus 1 m (``'landmarks'``); if no landmark is usable either, the disc of the beacon
    detected last (``'beacon:<id>'``); failing all of these, the 2 m square about the
    origin (the room of an empty map, ``'origin'``)."""
    seeding = state.seeding
    lmap = state.laser_map
    if lmap is not None and lmap.n_free > 0:
        return uniform_in_free(lmap, n, state.rng), "free space"
    if seeding.region is not None:
        box, label = seeding.region
        return uniform_in_room(box, n, state.rng), label
    k = -1 if state.last_beacon is None else state.beacons.index(state.last_beacon)
    if k >= 0 and seeding.beacon_ok[k]:
        return in_beacon_disc(state, k, n), f"beacon:{state.beacons.ids[k]}"
    return uniform_in_room((-1.0, -1.0, 1.0, 1.0), n, state.rng), "origin"


def seed(state: FilterState, detections: BeaconReadings, n: int) -> tuple[FloatArray, str]:
    """n poses (n, 3) where the strategy starts, with where that was: uniform in the
    detected beacon's disc (``'beacon:<id>'``) with ``beacon_init``, else uniform over
    :func:`seed_region`."""
    k = detected_beacon(state, detections, near=None) if state.config.beacon_init else -1
    if k >= 0:
        return in_beacon_disc(state, k, n), f"beacon:{state.beacons.ids[k]}"
    return seed_region(state, n)


def initialize(state: FilterState, detections: BeaconReadings) -> tuple[Cloud, str]:
    """Seed the state afresh (:func:`seed` of ``n_particles``, then
    :func:`~.filter_state.reset`): the new cloud and where it was seeded."""
    poses, label = seed(state, detections, state.config.n_particles)
    cloud = reset(state, poses)
    assert cloud is not None
    return cloud, label


def contradicts(cloud: Cloud, state: FilterState, k: int, n_inject: int) -> bool:
    """Whether the cloud contradicts beacon k's detection enough to re-spread (always,
    with the paper's rule; with ``respread_max_inside``, when at most that much of its
    weight is inside the scope and nothing was injected on this step)."""
    limit = state.config.respread_max_inside
    if limit is None:
        return True
    if n_inject > 0:
        return False
    inside = np.hypot(*(cloud.poses[:, :2] - state.beacons.xy[k]).T) <= state.beacons.radius[k]
    return float(np.exp(cloud.log_w)[inside].sum()) <= limit


def respread(cloud: Cloud, state: FilterState, k: int, fraction: float = 1.0) -> None:
    """Re-draw ``fraction`` of the particles uniformly in beacon k's scope, headings from
    the old set; the others are resampled from the old set (all of them re-drawn at 1.0,
    the paper's rule)."""
    n = state.config.n_particles
    w = np.exp(cloud.log_w)
    m = n if fraction >= 1.0 else max(1, round(fraction * n))
    idx = systematic_resample(w, n, state.rng)
    heading_idx = idx[state.rng.permutation(n)[:m]]
    drawn = in_beacon_disc(state, k, m, headings=cloud.poses[heading_idx, 2])
    kept = cloud.poses[idx[: n - m]] if m < n else np.zeros((0, 3))
    cloud.poses = as_particles(np.concatenate([kept, drawn]))
    cloud.log_w = np.full(n, -np.log(n))
    cloud.cos_sin = None


def consistency_control(
    cloud: Cloud,
    state: FilterState,
    est: PoseEstimate,
    detections: BeaconReadings,
    *,
    n_inject: int,
    landmarks_explained: bool,
    reseeded: bool,
) -> str | None:
    """(b): re-spread the cloud in the detected beacon's scope (nearest the estimate
    ``est``) when its spread exceeds ``respread_threshold`` × the radius, the cloud
    contradicts the detection (:func:`contradicts`) and, with
    ``respread_yields_to_landmarks``, the step's landmark readings were not explained
    (``landmarks_explained``), on ``respread_after`` steps in a row. Returns the beacon's
    id when it re-spread, else None. A ``reseeded`` step never re-spreads (and ends the
    streak)."""
    cfg = state.config
    wants = False
    k = -1
    # (a spread below every disc's threshold is never re-spread: no beacon search)
    small = est.position_std <= cfg.respread_threshold * state.seeding.min_radius
    if cfg.beacon_respread and not reseeded and not small and bool(detections.detected.any()):
        k = detected_beacon(state, detections, near=est.mean)
        wants = (
            est.position_std > cfg.respread_threshold * float(state.beacons.radius[k])
            and contradicts(cloud, state, k, n_inject)
            and not (cfg.respread_yields_to_landmarks and landmarks_explained)
        )
    state.respread_streak = state.respread_streak + 1 if wants else 0
    if wants and state.respread_streak >= cfg.respread_after:
        respread(cloud, state, k, cfg.respread_fraction)
        state.respread_streak = 0
        return state.beacons.ids[k]
    return None
