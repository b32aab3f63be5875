"""The ``Store`` methods written once in SQL, for both SQL backends (``sqlite``, ``postgres``).

The two backends keep the same tables, column for column (``server.store.rows``), and the
same rules: every mutating method is one transaction, validated before it starts; a write
to a map locks the map's row first (``FOR UPDATE`` on PostgreSQL; SQLite's ``BEGIN
IMMEDIATE`` already serializes writers) and takes the next store-wide revision last. What
differs is below a few hooks:

* ``_tx(write=...)``: one transaction on a connection whose ``execute(sql, params)``
  returns a cursor (``fetchone``, ``fetchall``, ``rowcount``, iteration), committed on
  success and rolled back on any error, with the driver's errors as ``StoreError``.
* ``PARAM``: the driver's placeholder. Queries here are written with ``?`` and turned
  into the backend's form once (``_q``).
* ``FOR_UPDATE``: what a locking read of a map's row appends.
* ``_insert_landmarks``: the bulk insert (``executemany`` on SQLite, ``COPY`` on
  PostgreSQL), and ``_existing_landmark_ids``: which of some ids a map has already.

Opening, connections, the schema and its version, ``ping`` and ``close`` are each backend's.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from contextlib import AbstractContextManager
from functools import cache
from typing import Any

from . import rows
from .base import (
    BeaconRecord,
    Conflict,
    GridInfo,
    GridRecord,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    Room,
    Stale,
    check_beacon_changes,
    check_count,
    check_landmark_batch,
    check_lookup_id,
    check_room,
    renamed_or_moved,
)

_MAP_COLS = rows.MAP_COLS
_LANDMARK_COLS = rows.LANDMARK_COLS
_BEACON_COLS = rows.BEACON_COLS
_lookup_id = check_lookup_id
IN_CHUNK = 500
"""Ids per ``IN (...)`` query."""


@cache
def _convert(sql: str, param: str) -> str:
    return sql if param == "?" else sql.replace("?", param)


def shown_ids(ids: Sequence[int]) -> str:
    """The first 20 of ``ids``, for an error message."""
    return ", ".join(map(str, ids[:20])) + (", …" if len(ids) > 20 else "")


class SqlStore:
    """The ``Store`` methods over the hooks of a SQL backend (see the module docstring)."""

    PARAM = "?"
    FOR_UPDATE = ""

    # ------------------------------------------------------------------ hooks

    def _tx(self, *, write: bool, timeout: float | None = None) -> AbstractContextManager[Any]:
        raise NotImplementedError

    def _insert_landmarks(self, conn: Any, map_id: str, batch: Sequence[LandmarkRecord]) -> None:
        raise NotImplementedError

    def _existing_landmark_ids(self, conn: Any, map_id: str, ids: Sequence[int]) -> list[int]:
        """The ones of ``ids`` the map has already, in increasing order: primary-key
        lookups, ``IN_CHUNK`` ids a query (under SQLite's limit of bound variables)."""
        found: list[int] = []
        for k in range(0, len(ids), IN_CHUNK):
            chunk = ids[k : k + IN_CHUNK]
            marks = ",".join("?" * len(chunk))
            q = f"SELECT id FROM landmarks WHERE map_id = ? AND id IN ({marks})"
            found += [int(r[0]) for r in self._run(conn, q, map_id, *chunk)]
        return sorted(found)

    # ------------------------------------------------------------------ helpers

    def _q(self, sql: str) -> str:
        return _convert(sql, self.PARAM)

    def _run(self, conn: Any, sql: str, *params: object) -> Any:
        """Execute ``sql`` (written with ``?``) with ``params``; the cursor."""
        return conn.execute(self._q(sql), params)

    def _count(self, conn: Any, sql: str, *params: object) -> int:
        row = self._run(conn, sql, *params).fetchone()
        assert row is not None
        return int(row[0])

    def _require_map(self, conn: Any, map_id: str, *, lock: bool = False) -> None:
        q = "SELECT 1 FROM maps WHERE id = ?" + (self.FOR_UPDATE if lock else "")
        if self._run(conn, q, map_id).fetchone() is None:
            raise NotFound(f"map {map_id!r} not found")

    def _touch(self, conn: Any, map_id: str, now: float) -> int:
        """Give the map the next store-wide revision number and ``updated_at = now`` (the
        counter's row stays locked until the commit, so revisions follow commit order)."""
        self._run(conn, "UPDATE counters SET value = value + 1 WHERE name = 'revision'")
        rev = self._count(conn, "SELECT value FROM counters WHERE name = 'revision'")
        self._run(
            conn, "UPDATE maps SET revision = ?, updated_at = ? WHERE id = ?", rev, now, map_id
        )
        return rev

    # ------------------------------------------------------------------ maps

    def create_map(self, record: MapRecord, landmarks: Sequence[LandmarkRecord] = ()) -> MapRecord:
        """Store a new map, with ``landmarks`` if given, in one transaction (all or nothing),
        with ``created_at = updated_at = now``. ``Conflict`` if it exists."""
        if not isinstance(record, MapRecord):
            raise InvalidRecord("map: must be a MapRecord", field="map")
        batch = check_landmark_batch(landmarks)
        now = time.time()
        rec = dataclasses.replace(record, created_at=now, updated_at=now)  # re-validates
        room = rec.room if rec.room is not None else (None, None, None, None)
        with self._tx(write=True) as conn:
            cur = self._run(
                conn,
                f"INSERT INTO maps ({_MAP_COLS}, revision) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,0) ON CONFLICT (id) DO NOTHING",
                *(rec.id, rec.name, rec.frame, *room, rec.source, now, now),
            )
            if cur.rowcount == 0:  # also when another process created it meanwhile
                raise Conflict(f"map {rec.id!r} already exists")
            self._insert_landmarks(conn, rec.id, batch)
            self._touch(conn, rec.id, now)
        return rec

    def get_map(self, map_id: str) -> MapRecord:
        """The map's metadata. ``NotFound`` if absent."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            row = self._run(conn, f"SELECT {_MAP_COLS} FROM maps WHERE id = ?", map_id).fetchone()
        if row is None:
            raise NotFound(f"map {map_id!r} not found")
        return rows.map_from_row(row)

    def list_maps(self, *, limit: int = 100, offset: int = 0) -> list[MapRecord]:
        """Maps ordered by id (code-point order), ``limit`` of them from ``offset``."""
        lim, off = check_count("limit", limit), check_count("offset", offset)
        with self._tx(write=False) as conn:
            q = f"SELECT {_MAP_COLS} FROM maps ORDER BY id LIMIT ? OFFSET ?"
            found = self._run(conn, q, lim, off).fetchall()
        return [rows.map_from_row(r) for r in found]

    def count_maps(self) -> int:
        """Number of maps."""
        with self._tx(write=False) as conn:
            return self._count(conn, "SELECT count(*) FROM maps")

    def delete_map(self, map_id: str) -> None:
        """Delete the map and (by cascade) its landmarks and beacons. ``NotFound`` if absent."""
        _lookup_id("map_id", map_id)
        with self._tx(write=True) as conn:
            if self._run(conn, "DELETE FROM maps WHERE id = ?", map_id).rowcount == 0:
                raise NotFound(f"map {map_id!r} not found")

    def update_map(
        self, map_id: str, *, name: str | None = None, room: Room | None = None
    ) -> MapRecord:
        """Set the name and/or room (metres, world frame); None leaves a field unchanged."""
        _lookup_id("map_id", map_id)
        new_room = check_room("map.room", room)
        with self._tx(write=True) as conn:
            q = f"SELECT {_MAP_COLS} FROM maps WHERE id = ?" + self.FOR_UPDATE
            row = self._run(conn, q, map_id).fetchone()
            if row is None:
                raise NotFound(f"map {map_id!r} not found")
            current = rows.map_from_row(row)
            if name is None and new_room is None:
                return current
            rec, room_cols = renamed_or_moved(current, name, new_room, time.time())
            self._run(
                conn,
                "UPDATE maps SET name = ?, room_xmin = ?, room_ymin = ?, room_xmax = ?, "
                "room_ymax = ? WHERE id = ?",
                *(rec.name, *room_cols, map_id),
            )
            self._touch(conn, map_id, rec.updated_at)
        return rec

    # ------------------------------------------------------------------ landmarks

    def replace_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        """Replace all the map's landmarks (atomic: on any error the old ones stay)."""
        _lookup_id("map_id", map_id)
        batch = check_landmark_batch(landmarks)
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)
            self._run(conn, "DELETE FROM landmarks WHERE map_id = ?", map_id)
            self._insert_landmarks(conn, map_id, batch)
            self._touch(conn, map_id, time.time())
        return len(batch)

    def add_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        """Add landmarks (atomic). ``Conflict`` naming the ids already in the map."""
        _lookup_id("map_id", map_id)
        batch = check_landmark_batch(landmarks)
        if not batch:
            with self._tx(write=False) as conn:
                self._require_map(conn, map_id)
            return 0
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)  # no other writer of this map now
            dup = self._existing_landmark_ids(conn, map_id, [lm.id for lm in batch])
            if dup:
                raise Conflict(
                    f"map {map_id!r} already has landmark id(s) {shown_ids(dup)} "
                    f"({len(dup)} in all); nothing was added"
                )
            self._insert_landmarks(conn, map_id, batch)
            self._touch(conn, map_id, time.time())
        return len(batch)

    def get_landmarks(self, map_id: str) -> list[LandmarkRecord]:
        """All the map's landmarks ordered by id."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            q = f"SELECT {_LANDMARK_COLS} FROM landmarks WHERE map_id = ? ORDER BY id"
            found = self._run(conn, q, map_id).fetchall()
        return [rows.landmark_from_row(r) for r in found]

    def count_landmarks(self, map_id: str) -> int:
        """Number of landmarks in the map."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            return self._count(conn, "SELECT count(*) FROM landmarks WHERE map_id = ?", map_id)

    # ------------------------------------------------------------------ beacons

    def create_beacon(self, map_id: str, record: BeaconRecord) -> BeaconRecord:
        """Add a beacon with ``created_at = updated_at = now``. ``Conflict`` if its id exists."""
        _lookup_id("map_id", map_id)
        if not isinstance(record, BeaconRecord):
            raise InvalidRecord("beacon: must be a BeaconRecord", field="beacon")
        now = time.time()
        rec = dataclasses.replace(record, created_at=now, updated_at=now)  # re-validates
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)
            cur = self._run(
                conn,
                f"INSERT INTO beacons (map_id, {_BEACON_COLS}) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,?,?) ON CONFLICT DO NOTHING",
                *(map_id, rec.id, *rows.beacon_values(rec), now, now),
            )
            if cur.rowcount == 0:
                raise Conflict(f"beacon {rec.id!r} already exists in map {map_id!r}")
            self._touch(conn, map_id, now)
        return rec

    def _select_beacon(
        self, conn: Any, map_id: str, beacon_id: str, *, lock: bool = False
    ) -> BeaconRecord:
        if lock:
            self._require_map(conn, map_id, lock=True)
        q = f"SELECT {_BEACON_COLS} FROM beacons WHERE map_id = ? AND id = ?"
        row = self._run(conn, q, map_id, beacon_id).fetchone()
        if row is None:
            self._require_map(conn, map_id)
            raise NotFound(f"beacon {beacon_id!r} not found in map {map_id!r}")
        return rows.beacon_from_row(row)

    def get_beacon(self, map_id: str, beacon_id: str) -> BeaconRecord:
        """One beacon. ``NotFound`` naming the map or the beacon that is absent."""
        _lookup_id("map_id", map_id)
        _lookup_id("beacon_id", beacon_id)
        with self._tx(write=False) as conn:
            return self._select_beacon(conn, map_id, beacon_id)

    def list_beacons(
        self, map_id: str, *, limit: int = 1000, offset: int = 0
    ) -> list[BeaconRecord]:
        """The map's beacons ordered by id (code-point order), ``limit`` from ``offset``."""
        _lookup_id("map_id", map_id)
        lim, off = check_count("limit", limit), check_count("offset", offset)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            q = f"SELECT {_BEACON_COLS} FROM beacons WHERE map_id = ? ORDER BY id LIMIT ? OFFSET ?"
            found = self._run(conn, q, map_id, lim, off).fetchall()
        return [rows.beacon_from_row(r) for r in found]

    def update_beacon(self, map_id: str, beacon_id: str, **changes: object) -> BeaconRecord:
        """Change some of ``BEACON_FIELDS_UPDATABLE`` (validated; None clears optional ones)."""
        _lookup_id("map_id", map_id)
        _lookup_id("beacon_id", beacon_id)
        check_beacon_changes(changes)
        with self._tx(write=True) as conn:
            current = self._select_beacon(conn, map_id, beacon_id, lock=True)
            if not changes:
                return current
            now = time.time()
            rec = dataclasses.replace(current, **changes, updated_at=now)  # type: ignore[arg-type]
            self._run(
                conn,
                "UPDATE beacons SET x = ?, y = ?, z = ?, radius = ?, kind = ?, tx_power_dbm = ?, "
                "path_loss_exponent = ?, sigma_db = ?, updated_at = ? WHERE map_id = ? AND id = ?",
                *(*rows.beacon_values(rec), now, map_id, beacon_id),
            )
            self._touch(conn, map_id, now)
        return rec

    def delete_beacon(self, map_id: str, beacon_id: str) -> None:
        """Delete one beacon. ``NotFound`` naming the map or the beacon that is absent."""
        _lookup_id("map_id", map_id)
        _lookup_id("beacon_id", beacon_id)
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)
            q = "DELETE FROM beacons WHERE map_id = ? AND id = ?"
            if self._run(conn, q, map_id, beacon_id).rowcount == 0:
                raise NotFound(f"beacon {beacon_id!r} not found in map {map_id!r}")
            self._touch(conn, map_id, time.time())

    def count_beacons(self, map_id: str) -> int:
        """Number of beacons in the map."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            return self._count(conn, "SELECT count(*) FROM beacons WHERE map_id = ?", map_id)

    # ------------------------------------------------------------------ grid

    def _grid_revision(self, conn: Any, map_id: str) -> int | None:
        row = self._run(conn, "SELECT revision FROM grids WHERE map_id = ?", map_id).fetchone()
        return None if row is None else int(row[0])

    def put_grid(
        self, map_id: str, grid: GridRecord, *, if_revision: int | None = None
    ) -> GridRecord:
        """Store the map's occupancy grid (one transaction). A map without a grid takes one
        freely (``if_revision``, if given, must then be 0); a grid already there is replaced
        only when ``if_revision`` is its revision: ``Conflict`` without one (nothing is
        overwritten by accident), ``Stale`` naming the current revision when it differs."""
        _lookup_id("map_id", map_id)
        if not isinstance(grid, GridRecord):
            raise InvalidRecord("grid: must be a GridRecord", field="grid")
        rec = dataclasses.replace(grid)  # re-validates (a record altered behind its back)
        if if_revision is not None:
            check_count("if_revision", if_revision)
        values = rows.grid_values(rec)
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)
            current = self._grid_revision(conn, map_id)
            _check_grid_precondition(map_id, current, if_revision, replacing=True)
            now = time.time()
            rev = self._touch(conn, map_id, now)
            self._run(conn, "DELETE FROM grids WHERE map_id = ?", map_id)
            self._run(
                conn,
                f"INSERT INTO grids (map_id, {rows.GRID_COLS}) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                *(map_id, *values[:7], rev, now, values[7]),
            )
        return dataclasses.replace(rec, revision=rev, updated_at=now)

    def get_grid(self, map_id: str) -> GridRecord:
        """The map's grid with its cells. ``NotFound`` for an unknown map or no grid."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            q = f"SELECT {rows.GRID_COLS} FROM grids WHERE map_id = ?"
            row = self._run(conn, q, map_id).fetchone()
            if row is None:
                self._require_map(conn, map_id)
                raise NotFound(f"map {map_id!r} has no grid")
        return rows.grid_from_row(map_id, row)

    def grid_info(self, map_id: str) -> GridInfo | None:
        """The map's grid without its cells (None: it has none; ``NotFound``: no map)."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            q = f"SELECT {rows.GRID_INFO_COLS} FROM grids WHERE map_id = ?"
            row = self._run(conn, q, map_id).fetchone()
            if row is None:
                self._require_map(conn, map_id)
                return None
        return rows.grid_info_from_row(row)

    def delete_grid(self, map_id: str, *, if_revision: int | None = None) -> None:
        """Delete the map's grid. ``NotFound`` if it has none; ``Stale`` if ``if_revision``
        is given and is not the grid's revision."""
        _lookup_id("map_id", map_id)
        if if_revision is not None:
            check_count("if_revision", if_revision)
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)
            current = self._grid_revision(conn, map_id)
            if current is None:
                raise NotFound(f"map {map_id!r} has no grid")
            _check_grid_precondition(map_id, current, if_revision, replacing=False)
            self._run(conn, "DELETE FROM grids WHERE map_id = ?", map_id)
            self._touch(conn, map_id, time.time())

    # ------------------------------------------------------------------ housekeeping

    def revision(self, map_id: str) -> int:
        """The map's revision: a store-wide counter value taken by each change to the map.

        It strictly increases with every change to the map's metadata, landmarks, beacons or grid
        (also when made by another process or server instance on the same database) and
        never on reads; a map deleted and created again never repeats an earlier value.
        """
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            row = self._run(conn, "SELECT revision FROM maps WHERE id = ?", map_id).fetchone()
        if row is None:
            raise NotFound(f"map {map_id!r} not found")
        return int(row[0])


def _check_grid_precondition(
    map_id: str, current: int | None, if_revision: int | None, *, replacing: bool
) -> None:
    """The rule of a grid write: ``current`` is the stored grid's revision (None: none)."""
    if if_revision is None:
        if current is not None and replacing:
            raise Conflict(
                f"map {map_id!r} has a grid already (revision {current}); replacing it "
                f'must name that revision (REST: If-Match: "{current}"); nothing was written'
            )
        return
    if (current or 0) != if_revision:
        now = "no grid (revision 0)" if current is None else f"grid revision {current}"
        raise Stale(
            f"map {map_id!r} has {now}, not revision {if_revision}: it changed since it was "
            "read; read it again; nothing was written"
        )
