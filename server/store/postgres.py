"""``PostgresStore``: the ``Store`` interface on a PostgreSQL database (psycopg 3).

The store for several server instances sharing the fleet's maps: every instance opens the
same database (``BEACONLOC_DB_URL``, e.g. ``postgresql://beaconloc@db:5432/beaconloc``).
Records, errors, revisions and validation are those of ``server.store.base``, exactly as
``SqliteStore`` gives them; the tables are the same, column for column.

Durability. Every mutating method is one transaction and returns only after its COMMIT, with
``synchronous_commit = on`` (the server has flushed the commit to its WAL on disk, with
PostgreSQL's default ``fsync = on``): an acknowledged write survives a crash of this
process, of the database server or of its machine. Any error rolls the whole transaction
back (all or nothing): a landmark replace deletes and inserts in one transaction, so that
readers see the old set or the new one.

Concurrency. Writes go through one connection guarded by a ``threading.Lock``; reads use
connections of their own (a pool of up to ``MAX_READERS``), each read one ``REPEATABLE
READ`` read-only transaction, never blocked by a write in progress. Between processes,
every write to a map first locks the map's row (``FOR UPDATE``), so that writes to one map
are serialized across instances (the id checks before an insert are exact), and takes the
next value of the store-wide revision counter last (one row, locked until the commit), so
that a map's revision strictly increases in commit order. A connection the server dropped
(a restart) is replaced: found dead at a transaction's BEGIN (nothing of it sent yet), the
transaction runs on a new connection; a call it fails later in raises ``StoreError`` and
changed nothing, unless the failure hit its COMMIT (then the change may have been made).
The connections and transactions are ``server.store.postgres_pool``'s.

Schema. The one-row table ``beaconloc_schema`` holds the version; ``MIGRATIONS`` are this
backend's steps, applied at open by the runner shared with SQLite (``server.store.migrate``)
under an advisory lock, so servers starting together upgrade the database once.

Units and frames are those of ``server.store.base``: metres, world frame, Unix seconds.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from contextlib import AbstractContextManager

import psycopg

from . import rows
from .base import (
    BeaconRecord,
    Conflict,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    Room,
    check_beacon_changes,
    check_count,
    check_landmark_batch,
    check_lookup_id,
    check_room,
    renamed_or_moved,
)
from .migrate import migrate
from .postgres_pool import MAX_READERS as MAX_READERS
from .postgres_pool import Connections
from .postgres_schema import MIGRATIONS, PostgresMigration, redact
from .postgres_schema import SCHEMA_VERSION as SCHEMA_VERSION

# The row helpers are this module's names (a test replaces ``_landmark_row`` here).
_MAP_COLS = rows.MAP_COLS
_LANDMARK_COLS = rows.LANDMARK_COLS
_BEACON_COLS = rows.BEACON_COLS
_map_from_row = rows.map_from_row
_landmark_from_row = rows.landmark_from_row
_landmark_row = rows.landmark_row
_beacon_from_row = rows.beacon_from_row
_beacon_values = rows.beacon_values
_lookup_id = check_lookup_id


class PostgresStore:
    """A ``Store`` on a PostgreSQL database; see the module docstring.

    Args:
        url: libpq connection URL or ``key=value`` string, e.g.
            ``postgresql://beaconloc@db:5432/beaconloc`` (a password in it, ``PGPASSWORD``
            or ``~/.pgpass`` as libpq reads them). The database must exist; the tables are
            created (and upgraded) at open.
        connect_timeout: seconds to wait for each new connection before ``StoreError``.
        migrations: the schema steps (defaults to ``MIGRATIONS``; overridable for tests).
        application_name: how the connections appear in ``pg_stat_activity`` (the server
            gives its instance name).

    Returns:
        An open store (``StoreError`` if the database cannot be reached, ``SchemaVersionError``
        if a newer BeaconLoc wrote it). Close it with :meth:`close`.
    """

    def __init__(
        self,
        url: str,
        *,
        connect_timeout: float = 10.0,
        migrations: Sequence[Sequence[str]] = MIGRATIONS,
        application_name: str = "beaconloc",
    ) -> None:
        self._where = redact(url)
        self._pool = Connections(
            url, self._where, connect_timeout=connect_timeout, application_name=application_name
        )
        conn = self._pool.connect()
        try:
            migrate(PostgresMigration(conn, self._where), tuple(tuple(s) for s in migrations))
        except BaseException:
            conn.close()
            raise
        self._pool.start(conn)

    # ------------------------------------------------------------------ plumbing

    @property
    def url(self) -> str:
        """The database's URL without its password."""
        return self._where

    def _tx(
        self, *, write: bool, timeout: float | None = None
    ) -> AbstractContextManager[psycopg.Connection]:
        """One transaction (see ``Connections.tx``): committed on success, else rolled back."""
        return self._pool.tx(write=write, timeout=timeout)

    @property
    def _conn(self) -> psycopg.Connection | None:
        return self._pool.writer  # the writer (tests look at its settings)

    @property
    def _readers(self) -> list[psycopg.Connection]:
        return self._pool.readers  # the idle readers (tests count them)

    @staticmethod
    def _require_map(conn: psycopg.Connection, map_id: str, *, lock: bool = False) -> None:
        q = "SELECT 1 FROM maps WHERE id = %s" + (" FOR UPDATE" if lock else "")
        if conn.execute(q, (map_id,)).fetchone() is None:
            raise NotFound(f"map {map_id!r} not found")

    @staticmethod
    def _touch(conn: psycopg.Connection, map_id: str, now: float) -> int:
        """Give the map the next store-wide revision number and ``updated_at = now``."""
        row = conn.execute(
            "UPDATE counters SET value = value + 1 WHERE name = 'revision' RETURNING value"
        ).fetchone()
        assert row is not None
        conn.execute(
            "UPDATE maps SET revision = %s, updated_at = %s WHERE id = %s", (row[0], now, map_id)
        )
        return int(row[0])

    @staticmethod
    def _insert_landmarks(
        conn: psycopg.Connection, map_id: str, batch: Sequence[LandmarkRecord]
    ) -> None:
        if not batch:
            return
        with (
            conn.cursor() as cur,
            cur.copy(f"COPY landmarks (map_id, {_LANDMARK_COLS}) FROM STDIN") as copy,
        ):
            for lm in batch:
                copy.write_row(_landmark_row(map_id, lm))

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
            cur = conn.execute(
                f"INSERT INTO maps ({_MAP_COLS}, revision) "
                "VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,0) ON CONFLICT (id) DO NOTHING",
                (rec.id, rec.name, rec.frame, *room, rec.source, now, now),
            )
            if cur.rowcount == 0:  # also when another instance created it meanwhile
                raise Conflict(f"map {rec.id!r} already exists")
            self._insert_landmarks(conn, rec.id, batch)
            self._touch(conn, rec.id, now)
        return rec

    def get_map(self, map_id: str) -> MapRecord:
        """The map's metadata. ``NotFound`` if absent."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            q = f"SELECT {_MAP_COLS} FROM maps WHERE id = %s"
            row = conn.execute(q, (map_id,)).fetchone()
        if row is None:
            raise NotFound(f"map {map_id!r} not found")
        return _map_from_row(row)

    def list_maps(self, *, limit: int = 100, offset: int = 0) -> list[MapRecord]:
        """Maps ordered by id (code-point order), ``limit`` of them from ``offset``."""
        lim, off = check_count("limit", limit), check_count("offset", offset)
        with self._tx(write=False) as conn:
            found = conn.execute(
                f"SELECT {_MAP_COLS} FROM maps ORDER BY id LIMIT %s OFFSET %s", (lim, off)
            ).fetchall()
        return [_map_from_row(r) for r in found]

    def count_maps(self) -> int:
        """Number of maps."""
        with self._tx(write=False) as conn:
            return _count(conn, "SELECT count(*) FROM maps", ())

    def delete_map(self, map_id: str) -> None:
        """Delete the map and (by cascade) its landmarks and beacons. ``NotFound`` if absent."""
        _lookup_id("map_id", map_id)
        with self._tx(write=True) as conn:
            if conn.execute("DELETE FROM maps WHERE id = %s", (map_id,)).rowcount == 0:
                raise NotFound(f"map {map_id!r} not found")

    def update_map(
        self, map_id: str, *, name: str | None = None, room: Room | None = None
    ) -> MapRecord:
        """Set the name and/or room (metres, world frame); None leaves a field unchanged."""
        _lookup_id("map_id", map_id)
        new_room = check_room("map.room", room)
        with self._tx(write=True) as conn:
            q = f"SELECT {_MAP_COLS} FROM maps WHERE id = %s FOR UPDATE"
            row = conn.execute(q, (map_id,)).fetchone()
            if row is None:
                raise NotFound(f"map {map_id!r} not found")
            current = _map_from_row(row)
            if name is None and new_room is None:
                return current
            rec, room_cols = renamed_or_moved(current, name, new_room, time.time())
            conn.execute(
                "UPDATE maps SET name = %s, room_xmin = %s, room_ymin = %s, room_xmax = %s, "
                "room_ymax = %s WHERE id = %s",
                (rec.name, *room_cols, map_id),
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
            conn.execute("DELETE FROM landmarks WHERE map_id = %s", (map_id,))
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
            dup = [
                int(r[0])
                for r in conn.execute(
                    "SELECT id FROM landmarks WHERE map_id = %s AND id = ANY(%s) ORDER BY id",
                    (map_id, [lm.id for lm in batch]),
                )
            ]
            if dup:
                shown = ", ".join(map(str, dup[:20])) + (", …" if len(dup) > 20 else "")
                raise Conflict(
                    f"map {map_id!r} already has landmark id(s) {shown} ({len(dup)} in all); "
                    "nothing was added"
                )
            self._insert_landmarks(conn, map_id, batch)
            self._touch(conn, map_id, time.time())
        return len(batch)

    def get_landmarks(self, map_id: str) -> list[LandmarkRecord]:
        """All the map's landmarks ordered by id."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            found = conn.execute(
                f"SELECT {_LANDMARK_COLS} FROM landmarks WHERE map_id = %s ORDER BY id",
                (map_id,),
            ).fetchall()
        return [_landmark_from_row(r) for r in found]

    def count_landmarks(self, map_id: str) -> int:
        """Number of landmarks in the map."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            return _count(conn, "SELECT count(*) FROM landmarks WHERE map_id = %s", (map_id,))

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
            cur = conn.execute(
                f"INSERT INTO beacons (map_id, {_BEACON_COLS}) "
                "VALUES (%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s,%s) ON CONFLICT DO NOTHING",
                (map_id, rec.id, *_beacon_values(rec), now, now),
            )
            if cur.rowcount == 0:
                raise Conflict(f"beacon {rec.id!r} already exists in map {map_id!r}")
            self._touch(conn, map_id, now)
        return rec

    @staticmethod
    def _select_beacon(
        conn: psycopg.Connection, map_id: str, beacon_id: str, *, lock: bool = False
    ) -> BeaconRecord:
        if lock:
            PostgresStore._require_map(conn, map_id, lock=True)
        row = conn.execute(
            f"SELECT {_BEACON_COLS} FROM beacons WHERE map_id = %s AND id = %s",
            (map_id, beacon_id),
        ).fetchone()
        if row is None:
            PostgresStore._require_map(conn, map_id)
            raise NotFound(f"beacon {beacon_id!r} not found in map {map_id!r}")
        return _beacon_from_row(row)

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
            found = conn.execute(
                f"SELECT {_BEACON_COLS} FROM beacons WHERE map_id = %s "
                "ORDER BY id LIMIT %s OFFSET %s",
                (map_id, lim, off),
            ).fetchall()
        return [_beacon_from_row(r) for r in found]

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
            conn.execute(
                "UPDATE beacons SET x = %s, y = %s, z = %s, radius = %s, kind = %s, "
                "tx_power_dbm = %s, path_loss_exponent = %s, sigma_db = %s, updated_at = %s "
                "WHERE map_id = %s AND id = %s",
                (*_beacon_values(rec), now, map_id, beacon_id),
            )
            self._touch(conn, map_id, now)
        return rec

    def delete_beacon(self, map_id: str, beacon_id: str) -> None:
        """Delete one beacon. ``NotFound`` naming the map or the beacon that is absent."""
        _lookup_id("map_id", map_id)
        _lookup_id("beacon_id", beacon_id)
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id, lock=True)
            q = "DELETE FROM beacons WHERE map_id = %s AND id = %s"
            if conn.execute(q, (map_id, beacon_id)).rowcount == 0:
                raise NotFound(f"beacon {beacon_id!r} not found in map {map_id!r}")
            self._touch(conn, map_id, time.time())

    def count_beacons(self, map_id: str) -> int:
        """Number of beacons in the map."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            return _count(conn, "SELECT count(*) FROM beacons WHERE map_id = %s", (map_id,))

    # ------------------------------------------------------------------ housekeeping

    def revision(self, map_id: str) -> int:
        """The map's revision: a store-wide counter value taken by each change to the map.

        It strictly increases with every change to the map's metadata, landmarks or beacons
        (also when made by another server instance) and never on reads; a map deleted and
        created again never repeats an earlier value.
        """
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            row = conn.execute("SELECT revision FROM maps WHERE id = %s", (map_id,)).fetchone()
        if row is None:
            raise NotFound(f"map {map_id!r} not found")
        return int(row[0])

    def ping(self, *, timeout: float = 2.0) -> bool:
        """True if the database answers a query within ``timeout`` seconds. Never raises.

        It asks through a reader connection, so a long write does not make it fail.
        """
        try:
            with self._tx(write=False, timeout=timeout) as conn:
                conn.execute(f"SET LOCAL statement_timeout = {max(1, int(timeout * 1000))}")
                conn.execute("SELECT value FROM counters WHERE name = 'revision'").fetchone()
            return True
        except Exception:  # StoreError, or whatever a dying connection raises
            return False

    def schema_version(self) -> int:
        """The open database's schema version (the table ``beaconloc_schema``)."""
        with self._tx(write=False) as conn:
            return _count(conn, "SELECT version FROM beaconloc_schema", ())

    def close(self) -> None:
        """Close the connections (after the write in progress, if any, has committed).
        Idempotent; later calls (except ``ping``) raise ``StoreError``."""
        self._pool.close()

    def __enter__(self) -> PostgresStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._conn is None else "open"
        return f"PostgresStore({self._where!r}, {state})"


def _count(conn: psycopg.Connection, query: str, params: tuple[object, ...]) -> int:
    row = conn.execute(query, params).fetchone()
    assert row is not None
    return int(row[0])
