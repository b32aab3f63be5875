"""The in-memory form of a stored map that filters localize on."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.core.maps import BeaconMap, LandmarkMap, Room

ROOM_MARGIN_M = 1.0


@dataclass(frozen=True)
class MapModel:
    """One map revision: landmarks, beacons and the room the uniform start covers."""

    map_id: str
    revision: int
    landmarks: LandmarkMap
    beacons: BeaconMap
    room: Room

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
    ) -> MapModel:
        """``beacon_radio_params``: per beacon (tx power dBm, path-loss exponent, sigma dB),
        NaN where the filter's default applies."""
        lm = LandmarkMap.from_arrays(
            np.asarray(landmark_ids, dtype=np.int64), np.asarray(landmark_xy).reshape(-1, 2)
        )
        bm = BeaconMap.from_arrays(
            tuple(beacon_ids),
            np.asarray(beacon_xy).reshape(-1, 2),
            beacon_radius,
            tuple(beacon_kind),
        )
        return cls(map_id, revision, lm, bm, room or derive_room(lm, bm))


def derive_room(landmarks: LandmarkMap, beacons: BeaconMap) -> Room:
    """Bounding box of everything on the map plus a margin (a map without a room)."""
    pts = [landmarks.xy]
    if len(beacons):
        r = beacons.radius[:, None]
        pts += [beacons.xy - r, beacons.xy + r]
    allpts = np.concatenate(pts) if sum(len(p) for p in pts) else np.zeros((1, 2))
    lo = allpts.min(axis=0) - ROOM_MARGIN_M
    hi = allpts.max(axis=0) + ROOM_MARGIN_M
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
