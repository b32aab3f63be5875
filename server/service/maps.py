"""The in-memory form of a stored map that filters localize on."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from server.core.grid import OccupancyGrid
from server.core.laser_map import LaserMap
from server.core.maps import BeaconMap, LandmarkMap
from server.core.types import Room
from server.core.visual import SIFT_SIZE, DescriptorIndex, VisualMatcher

ROOM_MARGIN_M = 1.0


def sift_descriptor(raw: bytes | None) -> np.ndarray | None:
    """A stored descriptor as a 128-D float vector, if it is a SIFT one: 128 bytes are
    uint8 components (as the bus carries them), 512 bytes little-endian float32 (as
    ``map build`` writes a visual map). Anything else is not SIFT: None."""
    if raw is None:
        return None
    if len(raw) == SIFT_SIZE:
        return np.frombuffer(raw, dtype=np.uint8).astype(np.float32)
    if len(raw) == 4 * SIFT_SIZE:
        v = np.frombuffer(raw, dtype="<f4").astype(np.float32)
        return v if np.isfinite(v).all() else None
    return None


def visual_matcher(
    ids: np.ndarray, xy: np.ndarray, descriptors: Sequence[bytes | None]
) -> VisualMatcher | None:
    """A matcher over the landmarks that have SIFT descriptors (None if none has)."""
    rows = [(k, d) for k, d in enumerate(sift_descriptor(r) for r in descriptors) if d is not None]
    if not rows:
        return None
    keep = np.array([k for k, _ in rows], dtype=np.int64)
    table = np.stack([d for _, d in rows])
    return VisualMatcher(DescriptorIndex(ids[keep], xy[keep], table))


@dataclass(frozen=True)
class MapModel:
    """One map revision: landmarks, beacons, the room the uniform start covers and the
    occupancy grid, if the map has one."""

    map_id: str
    revision: int
    landmarks: LandmarkMap
    beacons: BeaconMap
    room: Room
    visual: VisualMatcher | None = None
    """Descriptor matcher over the landmarks that carry SIFT descriptors, if any do; its
    index ids are landmark ids (map rows via ``landmarks.indices``)."""
    declared_room: Room | None = None
    """The room the map declares (None: it declares none and ``room`` is derived); the
    service holds beacons and relocalize regions to it plus a margin."""
    laser: LaserMap | None = None
    """The map's occupancy grid with its distance field (computed once per grid revision
    and shared, read-only, by every filter on the map); None: the map has no grid, and
    its robots' laser scans are not used."""
    grid_revision: int | None = None
    """The store revision at which the grid was last written (None without a grid): a
    new map revision with the same grid revision reuses :attr:`laser`."""

    @classmethod
    def build(
        cls,
        map_id: str,
        *,
        revision: int,
        landmark_ids: list[int],
        landmark_xy: list[tuple[float, float]],
        beacon_ids: list[str],
        beacon_xy: list[tuple[float, float]],
        beacon_radius: list[float],
        beacon_kind: list[str],
        room: Room | None,
        beacon_radio_params: list[tuple[float, float, float]] | None = None,
        landmark_descriptors: Sequence[bytes | None] | None = None,
        laser: LaserMap | None = None,
        grid_revision: int | None = None,
    ) -> MapModel:
        """``beacon_radio_params``: per beacon (tx power dBm, path-loss exponent, sigma dB),
        NaN where the filter's default applies. ``laser``: the grid ready for the filters
        (:func:`server.core.laser_map.laser_map`); a map without a declared room derives
        one that covers the grid too."""
        lm = LandmarkMap.from_arrays(
            np.asarray(landmark_ids, dtype=np.int64), np.asarray(landmark_xy).reshape(-1, 2)
        )
        bm = BeaconMap.from_arrays(
            tuple(beacon_ids),
            np.asarray(beacon_xy).reshape(-1, 2),
            beacon_radius,
            tuple(beacon_kind),
            None if beacon_radio_params is None else np.asarray(beacon_radio_params).reshape(-1, 3),
        )
        visual = None
        if landmark_descriptors is not None:
            if len(landmark_descriptors) != len(lm):
                raise ValueError("landmark_descriptors must have one entry per landmark")
            visual = visual_matcher(lm.ids, lm.xy, landmark_descriptors)
        derived = room or derive_room(lm, bm, None if laser is None else laser.grid)
        return cls(
            map_id,
            revision,
            lm,
            bm,
            derived,
            visual,
            room,
            laser=laser,
            grid_revision=None if laser is None else grid_revision,
        )


def grid_corners(grid: OccupancyGrid) -> np.ndarray:
    """The four corners (4, 2) of the grid's area in the world frame."""
    h, w = grid.shape
    x0, y0, yaw = grid.origin
    u = np.array([0.0, w, w, 0.0]) * grid.resolution
    v = np.array([0.0, 0.0, h, h]) * grid.resolution
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([x0 + c * u - s * v, y0 + s * u + c * v])


def derive_room(
    landmarks: LandmarkMap, beacons: BeaconMap, grid: OccupancyGrid | None = None
) -> Room:
    """Bounding box of everything on the map (the grid's area included) plus a margin
    (a map without a room)."""
    pts = [landmarks.xy]
    if len(beacons):
        r = beacons.radius[:, None]
        pts += [beacons.xy - r, beacons.xy + r]
    if grid is not None:
        pts.append(grid_corners(grid))
    allpts = np.concatenate(pts) if sum(len(p) for p in pts) else np.zeros((1, 2))
    lo = allpts.min(axis=0) - ROOM_MARGIN_M
    hi = allpts.max(axis=0) + ROOM_MARGIN_M
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
