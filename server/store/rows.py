"""Rows ⇄ records, shared by the SQL backends (``sqlite``, ``postgres``): both store the same
columns under the same names (metres, world frame, Unix seconds; see ``server.store.base``).

Rows are read back without validation (``stored_record``): a row an older version wrote may
break today's bounds, and reading it must not fail; the service checks what it uses.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from typing import Any

from .base import (
    BeaconRecord,
    GridInfo,
    GridRecord,
    LandmarkRecord,
    MapRecord,
    StoreError,
    stored_record,
)

MAP_COLS = (
    "id, name, frame, room_xmin, room_ymin, room_xmax, room_ymax, source, created_at, updated_at"
)
LANDMARK_COLS = "id, x, y, z, cov_xx, cov_xy, cov_yx, cov_yy, observations, descriptor"
GRID_INFO_COLS = (
    "width, height, resolution, origin_x, origin_y, origin_yaw, mode, revision, updated_at"
)
GRID_COLS = GRID_INFO_COLS + ", cells_zlib"
"""The grid's cells are stored zlib-compressed (occupancy grids are mostly runs of free
and unknown cells: a 4096² grid of 16 MiB is typically well under 1 MiB)."""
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


def grid_info_from_row(row: Sequence[Any]) -> GridInfo:
    w, h, res, x, y, yaw, mode, rev, updated = row[:9]
    return stored_record(
        GridInfo,
        width=w,
        height=h,
        resolution=res,
        origin=(x, y, yaw),
        mode=mode,
        revision=rev,
        updated_at=updated,
    )


def grid_from_row(map_id: str, row: Sequence[Any]) -> GridRecord:
    """The stored grid, its cells inflated (at most width * height bytes) and checked
    like any grid on the way in: a corrupt row is a ``StoreError`` naming the map."""
    info = grid_info_from_row(row)
    expected = int(info.width) * int(info.height)
    try:
        inflater = zlib.decompressobj()
        cells = inflater.decompress(bytes(row[9]), expected + 1)
        if len(cells) != expected or not inflater.eof:
            raise ValueError(f"its cells hold {len(cells)} bytes, expected {expected}")
        return GridRecord(
            width=info.width,
            height=info.height,
            resolution=info.resolution,
            origin=info.origin,
            mode=info.mode,
            revision=info.revision,
            updated_at=info.updated_at,
            cells=cells,
        )
    except (zlib.error, ValueError) as err:
        raise StoreError(f"the stored grid of map {map_id!r} is corrupt: {err}") from None


def grid_values(g: GridRecord) -> tuple[Any, ...]:
    """The columns ``GRID_COLS`` without ``revision`` and ``updated_at`` (set by the write)."""
    x, y, yaw = g.origin
    return (g.width, g.height, g.resolution, x, y, yaw, g.mode, zlib.compress(g.cells, 6))
