"""Rows ⇄ records, shared by the SQL backends (``sqlite``, ``postgres``): both store the same
columns under the same names (metres, world frame, Unix seconds; see ``server.store.base``).

Rows are read back without validation (``stored_record``): a row an older version wrote may
break today's bounds, and reading it must not fail; the service checks what it uses.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .base import BeaconRecord, LandmarkRecord, MapRecord, stored_record

MAP_COLS = (
    "id, name, frame, room_xmin, room_ymin, room_xmax, room_ymax, source, created_at, updated_at"
)
LANDMARK_COLS = "id, x, y, z, cov_xx, cov_xy, cov_yx, cov_yy, observations, descriptor"
BEACON_COLS = (
    "id, x, y, z, radius, kind, tx_power_dbm, path_loss_exponent, sigma_db, created_at, updated_at"
)


def map_from_row(row: Sequence[Any]) -> MapRecord:
    mid, name, frame, x0, y0, x1, y1, source, created, updated = row
    room = None if x0 is None else (x0, y0, x1, y1)
    return stored_record(
        MapRecord,
        id=mid,
        name=name,
        frame=frame,
        room=room,
        source=source,
        created_at=created,
        updated_at=updated,
    )


def landmark_from_row(row: Sequence[Any]) -> LandmarkRecord:
    lid, x, y, z, cxx, cxy, cyx, cyy, obs, desc = row
    cov = None if cxx is None else (cxx, cxy, cyx, cyy)
    return stored_record(
        LandmarkRecord, id=lid, x=x, y=y, z=z, cov=cov, observations=obs, descriptor=desc
    )


def landmark_row(map_id: str, lm: LandmarkRecord) -> tuple[Any, ...]:
    cov = lm.cov if lm.cov is not None else (None, None, None, None)
    return (map_id, lm.id, lm.x, lm.y, lm.z, *cov, lm.observations, lm.descriptor)


def beacon_from_row(row: Sequence[Any]) -> BeaconRecord:
    bid, x, y, z, radius, kind, tx, n, sigma, created, updated = row
    return stored_record(
        BeaconRecord,
        id=bid,
        x=x,
        y=y,
        z=z,
        radius=radius,
        kind=kind,
        tx_power_dbm=tx,
        path_loss_exponent=n,
        sigma_db=sigma,
        created_at=created,
        updated_at=updated,
    )


def beacon_values(b: BeaconRecord) -> tuple[Any, ...]:
    return (b.x, b.y, b.z, b.radius, b.kind, b.tx_power_dbm, b.path_loss_exponent, b.sigma_db)
