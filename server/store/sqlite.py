"""``SqliteStore``: the ``Store`` interface on one SQLite file (standard library ``sqlite3``).

Durability. The file is in WAL journal mode with ``synchronous=FULL``: every mutating method
is one ``BEGIN IMMEDIATE … COMMIT`` transaction and returns only after the COMMIT, by which
time the WAL has been fsynced — an acknowledged write survives a crash of the process or of
the machine. Any error rolls the whole transaction back (all or nothing).

Concurrency. Writes go through one connection guarded by a ``threading.Lock`` (calls
from different threads are serialized, which is what SQLite does with writers anyway).
Reads use connections of their own (a pool of up to ``MAX_READERS``, one per concurrently
reading thread), each read one transaction: in WAL mode a reader sees the last committed
state and is never blocked by a write in progress, so a long write (replacing a
100k-landmark map) does not stall the reads of other maps, ``ping`` or ``/readyz``. A
``":memory:"`` database (one per connection) reads through the writer's connection
instead. Several processes (or several ``SqliteStore`` objects) may open the same file:
writers wait for each other up to ``busy_timeout`` seconds before ``StoreError`` is raised.
Do not share a store across ``fork()``; open one per process. To run several server
instances on separate machines, use a client-server database behind the same ``Store``
interface.

Ownership. ``SqliteStore(path, owner="...")`` (what the server does) also takes an
exclusive ``flock`` on ``<path>.lock`` beside the database for the store's lifetime, so a
second server on the same file refuses to start (``StoreLocked``, naming the file and the
owner's pid and name). The kernel drops the lock when the process ends in any way, ``kill
-9`` included: there is no stale pid file to clean up. Stores opened without ``owner``
(tools, tests, read-only commands) take no lock.

Schema. ``PRAGMA user_version`` holds the schema version. ``MIGRATIONS[k]`` is the list of
SQL statements that upgrade version ``k`` to ``k + 1``; at open, the runner shared with the
other backends (``server.store.migrate``) applies the missing ones in order, each in its own
transaction together with its version bump. A file whose version is newer than
``len(MIGRATIONS)`` is refused with ``SchemaVersionError`` and left untouched.

Units and frames are those of ``server.store.base``: metres, world frame, Unix seconds.
"""

from __future__ import annotations

import dataclasses
import fcntl
import os
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path

from . import rows
from .base import (
    BeaconRecord,
    Conflict,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    Room,
    StoreError,
    check_beacon_changes,
    check_count,
    check_landmark_batch,
    check_lookup_id,
    check_room,
    renamed_or_moved,
)
from .migrate import check_version, migrate

MIGRATIONS: tuple[tuple[str, ...], ...] = (
    # 0 -> 1: maps, landmarks, beacons and the store-wide revision counter.
    (
        """CREATE TABLE maps (
            id          TEXT PRIMARY KEY NOT NULL,
            name        TEXT NOT NULL,
            frame       TEXT NOT NULL,
            room_xmin   REAL,
            room_ymin   REAL,
            room_xmax   REAL,
            room_ymax   REAL,
            source      TEXT NOT NULL,
            created_at  REAL NOT NULL,
            updated_at  REAL NOT NULL,
            revision    INTEGER NOT NULL,
            CHECK ((room_xmin IS NULL AND room_ymin IS NULL
                    AND room_xmax IS NULL AND room_ymax IS NULL)
                OR (room_xmin < room_xmax AND room_ymin < room_ymax))
        ) WITHOUT ROWID""",
        """CREATE TABLE landmarks (
            map_id        TEXT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
            id            INTEGER NOT NULL CHECK (id >= 0),
            x             REAL NOT NULL,
            y             REAL NOT NULL,
            z             REAL,
            cov_xx        REAL,
            cov_xy        REAL,
            cov_yx        REAL,
            cov_yy        REAL,
            observations  INTEGER NOT NULL CHECK (observations >= 0),
            descriptor    BLOB,
            PRIMARY KEY (map_id, id),
            CHECK ((cov_xx IS NULL AND cov_xy IS NULL AND cov_yx IS NULL AND cov_yy IS NULL)
                OR (cov_xx IS NOT NULL AND cov_xy IS NOT NULL
                    AND cov_yx IS NOT NULL AND cov_yy IS NOT NULL))
        ) WITHOUT ROWID""",
        """CREATE TABLE beacons (
            map_id              TEXT NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
            id                  TEXT NOT NULL,
            x                   REAL NOT NULL,
            y                   REAL NOT NULL,
            z                   REAL,
            radius              REAL NOT NULL CHECK (radius > 0),
            kind                TEXT NOT NULL CHECK (kind IN ('ir', 'radio')),
            tx_power_dbm        REAL,
            path_loss_exponent  REAL CHECK (path_loss_exponent > 0),
            sigma_db            REAL CHECK (sigma_db > 0),
            created_at          REAL NOT NULL,
            updated_at          REAL NOT NULL,
            PRIMARY KEY (map_id, id)
        ) WITHOUT ROWID""",
        """CREATE TABLE counters (
            name   TEXT PRIMARY KEY NOT NULL,
            value  INTEGER NOT NULL
        ) WITHOUT ROWID""",
        "INSERT INTO counters (name, value) VALUES ('revision', 0)",
    ),
    # 1 -> 2: maps becomes a rowid table. As WITHOUT ROWID its whole row (a long name
    # included) was the primary-key b-tree entry, and the foreign-key check of every
    # landmark insert read it: 3 ms a row with a 10 MB name, minutes for a 100k map. Now
    # the key is in its own index and the check never touches the row. (Run with foreign
    # keys off, so dropping the old table cascades nothing; checked before the commit.)
    (
        """CREATE TABLE maps_v2 (
            id          TEXT PRIMARY KEY NOT NULL,
            name        TEXT NOT NULL,
            frame       TEXT NOT NULL,
            room_xmin   REAL,
            room_ymin   REAL,
            room_xmax   REAL,
            room_ymax   REAL,
            source      TEXT NOT NULL,
            created_at  REAL NOT NULL,
            updated_at  REAL NOT NULL,
            revision    INTEGER NOT NULL,
            CHECK ((room_xmin IS NULL AND room_ymin IS NULL
                    AND room_xmax IS NULL AND room_ymax IS NULL)
                OR (room_xmin < room_xmax AND room_ymin < room_ymax))
        )""",
        "INSERT INTO maps_v2 SELECT id, name, frame, room_xmin, room_ymin, room_xmax, room_ymax, "
        "source, created_at, updated_at, revision FROM maps",
        "DROP TABLE maps",
        "ALTER TABLE maps_v2 RENAME TO maps",
    ),
)
"""``MIGRATIONS[k]`` upgrades schema version ``k`` to ``k + 1``. Append; never edit."""

SCHEMA_VERSION = len(MIGRATIONS)
"""The schema version this code writes (and the newest it can open)."""

MAX_READERS = 8
"""Read connections a store opens at most (each has its own page cache); more concurrent
reads wait for a free one."""

# The rows of both SQL backends are the same (server.store.rows); the names stay this
# module's own (a test replaces ``_landmark_row`` here to fail a write half-way).
_MAP_COLS = rows.MAP_COLS
_LANDMARK_COLS = rows.LANDMARK_COLS
_BEACON_COLS = rows.BEACON_COLS
_map_from_row = rows.map_from_row
_landmark_from_row = rows.landmark_from_row
_landmark_row = rows.landmark_row
_beacon_from_row = rows.beacon_from_row
_beacon_values = rows.beacon_values
_lookup_id = check_lookup_id


class StoreLocked(StoreError):
    """Another live process owns the database (``SqliteStore(..., owner=...)``)."""


class _OwnerLock:
    """An exclusive ``flock`` on ``<database>.lock``, held until :meth:`release`.

    The file says who holds it (``pid=<pid> owner=<name>``) for the refusal's message; the
    lock itself is the kernel's, released when the process dies however it dies.
    """

    def __init__(self, db_path: str, owner: str) -> None:
        self.path = f"{db_path}.lock"
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited by children
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_holder(fd)
            os.close(fd)
            raise StoreLocked(
                f"{db_path} is in use by another BeaconLoc server ({holder or 'pid unknown'}; "
                f"lock {self.path}). One server owns a database: stop that one, or give this "
                "one another --db / BEACONLOC_DB_PATH."
            ) from None
        except OSError as exc:
            os.close(fd)
            raise StoreError(f"cannot lock {self.path}: {exc}") from exc
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid={os.getpid()} owner={owner}\n".encode(), 0)
        self._fd: int | None = fd

    def release(self) -> None:
        if self._fd is not None:
            with suppress(OSError):  # the next owner overwrites the holder line
                os.close(self._fd)  # closing the only descriptor releases the flock
            self._fd = None


def _read_holder(fd: int) -> str:
    with suppress(OSError):
        return os.pread(fd, 300, 0).decode(errors="replace").strip()
    return ""


class _SqliteMigration:
    """The migration runner's view of a SQLite connection (see ``server.store.migrate``):
    the version is ``PRAGMA user_version``, the lock SQLite's write lock."""

    errors: tuple[type[BaseException], ...] = (sqlite3.Error,)

    def __init__(self, conn: sqlite3.Connection, where: str) -> None:
        self.conn, self.where = conn, where

    @contextmanager
    def exclusive(self) -> Iterator[None]:
        self.conn.execute("BEGIN IMMEDIATE")
        try:
            yield
            self.conn.execute("COMMIT")
        except BaseException:
            if self.conn.in_transaction:
                self.conn.execute("ROLLBACK")
            raise

    def version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    def execute(self, statement: str) -> None:
        self.conn.execute(statement)

    def verify(self, version: int) -> None:
        broken = self.conn.execute("PRAGMA foreign_key_check").fetchall()
        if broken:
            raise sqlite3.IntegrityError(
                f"step {version} -> {version + 1} breaks foreign keys: {broken[:5]}"
            )

    def set_version(self, version: int) -> None:
        self.conn.execute(f"PRAGMA user_version = {int(version)}")


class SqliteStore:
    """A ``Store`` on one SQLite file (or ``":memory:"``); see the module docstring.

    ``path``: the database file; missing parent directories are created. ``busy_timeout``:
    seconds a writer waits for another process's write lock before ``StoreError``.
    ``migrations``: the schema steps (defaults to ``MIGRATIONS``; overridable for tests).
    ``owner``: the name of the server that owns the database; when given, the store takes
    the database's owner lock (``StoreLocked`` if another process holds it), see the module
    docstring. Tools and tests that only look leave it None.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        busy_timeout: float = 5.0,
        migrations: Sequence[Sequence[str]] = MIGRATIONS,
        owner: str | None = None,
    ) -> None:
        self._path = str(path)
        self._lock = threading.Lock()
        self._migrations = tuple(tuple(step) for step in migrations)
        self._busy_timeout = busy_timeout
        self._in_memory = in_memory = self._path == ":memory:"
        self._readers: list[sqlite3.Connection] = []  # idle read connections
        self._readers_lock = threading.Lock()
        self._reader_slots = threading.BoundedSemaphore(MAX_READERS)
        self._closed = False
        self._owner_lock: _OwnerLock | None = None
        if not in_memory:
            Path(self._path).parent.mkdir(parents=True, exist_ok=True)
            if owner is not None:
                self._owner_lock = _OwnerLock(self._path, owner)
        try:
            conn = self._connect()
        except BaseException:
            self._release_owner()
            raise
        try:
            self._configure(conn, busy_timeout, in_memory)
            self._migrate(conn)
            conn.execute("PRAGMA foreign_keys = ON")
        except BaseException:
            conn.close()
            self._release_owner()
            raise
        self._conn: sqlite3.Connection | None = conn

    # ------------------------------------------------------------------ opening

    def _connect(self) -> sqlite3.Connection:
        try:
            return sqlite3.connect(
                self._path,
                timeout=self._busy_timeout,
                isolation_level=None,  # autocommit; transactions are explicit BEGIN … COMMIT
                check_same_thread=False,
            )
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open SQLite database {self._path}: {exc}") from exc

    def _release_owner(self) -> None:
        if self._owner_lock is not None:
            self._owner_lock.release()
            self._owner_lock = None

    def _configure(self, conn: sqlite3.Connection, busy_timeout: float, in_memory: bool) -> None:
        try:
            conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout * 1000)}")
            self._check_version(int(conn.execute("PRAGMA user_version").fetchone()[0]))
            mode = str(conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]).lower()
            if mode != "wal" and not in_memory:
                raise StoreError(
                    f"{self._path}: cannot switch to WAL journal mode (got {mode!r}); "
                    "is the file on a filesystem without shared-memory support?"
                )
            conn.execute("PRAGMA synchronous = FULL")
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"cannot open {self._path} as a SQLite database: {exc}") from exc

    def _check_version(self, version: int) -> None:
        check_version(self._path, version, len(self._migrations))

    def _migrate(self, conn: sqlite3.Connection) -> None:
        # Foreign keys stay off while migrating (a step may rebuild a parent table; dropping
        # the old one must not cascade) and are checked before each step commits.
        conn.execute("PRAGMA foreign_keys = OFF")
        migrate(_SqliteMigration(conn, self._path), self._migrations)

    # ------------------------------------------------------------------ plumbing

    @property
    def path(self) -> str:
        """The database path as given (``":memory:"`` for an in-memory database)."""
        return self._path

    def _live(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StoreError(f"store {self._path} is closed")
        return self._conn

    def _take_reader(self, timeout: float | None = None) -> sqlite3.Connection:
        """A read connection of the pool (at most ``MAX_READERS`` at once: more readers
        wait for one, up to ``timeout`` seconds if given, then ``StoreError``)."""
        if not self._reader_slots.acquire(timeout=timeout):
            raise StoreError(f"{self._path}: no read connection free within {timeout} s")
        try:
            with self._readers_lock:
                if self._closed:
                    raise StoreError(f"store {self._path} is closed")
                if self._readers:
                    return self._readers.pop()
            conn = self._connect()
            try:
                conn.execute(f"PRAGMA busy_timeout = {int(self._busy_timeout * 1000)}")
                conn.execute("PRAGMA query_only = ON")
            except sqlite3.Error as exc:
                conn.close()
                raise StoreError(f"{self._path}: {exc}") from exc
            return conn
        except BaseException:
            self._reader_slots.release()
            raise

    def _give_back(self, conn: sqlite3.Connection) -> None:
        try:
            with self._readers_lock:
                if not self._closed:
                    self._readers.append(conn)
                    return
            conn.close()
        finally:
            self._reader_slots.release()

    @contextmanager
    def _tx(self, *, write: bool, timeout: float | None = None) -> Iterator[sqlite3.Connection]:
        """One transaction: committed on success, rolled back on any error.

        Writes run on the writer connection under the lock and take SQLite's write lock up
        front (``BEGIN IMMEDIATE``) so that they wait for other writers (``busy_timeout``)
        instead of failing half-way. Reads run on a reader connection of their own (in a
        ``":memory:"`` database, on the writer's under the lock). ``sqlite3`` errors come out
        as ``StoreError``.
        """
        if write or self._in_memory:
            with self._lock:
                conn = self._live()
                with self._transaction(conn, "BEGIN IMMEDIATE" if write else "BEGIN"):
                    yield conn
            return
        conn = self._take_reader(timeout)
        try:
            with self._transaction(conn, "BEGIN"):
                yield conn
        finally:
            self._give_back(conn)

    @contextmanager
    def _transaction(self, conn: sqlite3.Connection, begin: str) -> Iterator[None]:
        try:
            conn.execute(begin)
            yield
            conn.execute("COMMIT")
        except BaseException as exc:
            if conn.in_transaction:
                with suppress(sqlite3.Error):  # the original error is worth reporting
                    conn.execute("ROLLBACK")
            if isinstance(exc, sqlite3.Error):
                raise StoreError(f"{self._path}: {exc}") from exc
            raise

    @staticmethod
    def _require_map(conn: sqlite3.Connection, map_id: str) -> None:
        if conn.execute("SELECT 1 FROM maps WHERE id = ?", (map_id,)).fetchone() is None:
            raise NotFound(f"map {map_id!r} not found")

    @staticmethod
    def _touch(conn: sqlite3.Connection, map_id: str, now: float) -> int:
        """Give the map the next store-wide revision number and ``updated_at = now``."""
        conn.execute("UPDATE counters SET value = value + 1 WHERE name = 'revision'")
        rev = int(conn.execute("SELECT value FROM counters WHERE name = 'revision'").fetchone()[0])
        conn.execute(
            "UPDATE maps SET revision = ?, updated_at = ? WHERE id = ?", (rev, now, map_id)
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
            if conn.execute("SELECT 1 FROM maps WHERE id = ?", (rec.id,)).fetchone():
                raise Conflict(f"map {rec.id!r} already exists")
            conn.execute(
                f"INSERT INTO maps ({_MAP_COLS}, revision) VALUES (?,?,?,?,?,?,?,?,?,?,0)",
                (rec.id, rec.name, rec.frame, *room, rec.source, now, now),
            )
            self._insert_landmarks(conn, rec.id, batch)
            self._touch(conn, rec.id, now)
        return rec

    def get_map(self, map_id: str) -> MapRecord:
        """The map's metadata. ``NotFound`` if absent."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            row = conn.execute(f"SELECT {_MAP_COLS} FROM maps WHERE id = ?", (map_id,)).fetchone()
        if row is None:
            raise NotFound(f"map {map_id!r} not found")
        return _map_from_row(row)

    def list_maps(self, *, limit: int = 100, offset: int = 0) -> list[MapRecord]:
        """Maps ordered by id (code-point order), ``limit`` of them from ``offset``."""
        lim, off = check_count("limit", limit), check_count("offset", offset)
        with self._tx(write=False) as conn:
            rows = conn.execute(
                f"SELECT {_MAP_COLS} FROM maps ORDER BY id LIMIT ? OFFSET ?", (lim, off)
            ).fetchall()
        return [_map_from_row(r) for r in rows]

    def count_maps(self) -> int:
        """Number of maps."""
        with self._tx(write=False) as conn:
            return int(conn.execute("SELECT count(*) FROM maps").fetchone()[0])

    def delete_map(self, map_id: str) -> None:
        """Delete the map and (by cascade) its landmarks and beacons. ``NotFound`` if absent."""
        _lookup_id("map_id", map_id)
        with self._tx(write=True) as conn:
            if conn.execute("DELETE FROM maps WHERE id = ?", (map_id,)).rowcount == 0:
                raise NotFound(f"map {map_id!r} not found")

    def update_map(
        self, map_id: str, *, name: str | None = None, room: Room | None = None
    ) -> MapRecord:
        """Set the name and/or room (metres, world frame); None leaves a field unchanged."""
        _lookup_id("map_id", map_id)
        new_room = check_room("map.room", room)
        with self._tx(write=True) as conn:
            row = conn.execute(f"SELECT {_MAP_COLS} FROM maps WHERE id = ?", (map_id,)).fetchone()
            if row is None:
                raise NotFound(f"map {map_id!r} not found")
            current = _map_from_row(row)
            if name is None and new_room is None:
                return current
            rec, room_cols = renamed_or_moved(current, name, new_room, time.time())
            conn.execute(
                "UPDATE maps SET name = ?, room_xmin = ?, room_ymin = ?, room_xmax = ?, "
                "room_ymax = ? WHERE id = ?",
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
            self._require_map(conn, map_id)
            conn.execute("DELETE FROM landmarks WHERE map_id = ?", (map_id,))
            self._insert_landmarks(conn, map_id, batch)
            self._touch(conn, map_id, time.time())
        return len(batch)

    @staticmethod
    def _insert_landmarks(
        conn: sqlite3.Connection, map_id: str, batch: Sequence[LandmarkRecord]
    ) -> None:
        conn.executemany(
            f"INSERT INTO landmarks (map_id, {_LANDMARK_COLS}) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (_landmark_row(map_id, lm) for lm in batch),
        )

    def add_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        """Add landmarks (atomic). ``Conflict`` naming the ids already in the map."""
        _lookup_id("map_id", map_id)
        batch = check_landmark_batch(landmarks)
        if not batch:
            with self._tx(write=False) as conn:
                self._require_map(conn, map_id)
            return 0
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id)
            try:
                conn.executemany(
                    f"INSERT INTO landmarks (map_id, {_LANDMARK_COLS}) "
                    "VALUES (?,?,?,?,?,?,?,?,?,?,?)",
                    [_landmark_row(map_id, lm) for lm in batch],
                )
            except sqlite3.IntegrityError:
                existing = {
                    int(r[0])
                    for r in conn.execute("SELECT id FROM landmarks WHERE map_id = ?", (map_id,))
                }
                dup = sorted(existing & {lm.id for lm in batch})
                if not dup:
                    raise
                shown = ", ".join(map(str, dup[:20])) + (", …" if len(dup) > 20 else "")
                raise Conflict(
                    f"map {map_id!r} already has landmark id(s) {shown} ({len(dup)} in all); "
                    "nothing was added"
                ) from None
            self._touch(conn, map_id, time.time())
        return len(batch)

    def get_landmarks(self, map_id: str) -> list[LandmarkRecord]:
        """All the map's landmarks ordered by id."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            rows = conn.execute(
                f"SELECT {_LANDMARK_COLS} FROM landmarks WHERE map_id = ? ORDER BY id", (map_id,)
            ).fetchall()
        return [_landmark_from_row(r) for r in rows]

    def count_landmarks(self, map_id: str) -> int:
        """Number of landmarks in the map."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            q = "SELECT count(*) FROM landmarks WHERE map_id = ?"
            return int(conn.execute(q, (map_id,)).fetchone()[0])

    # ------------------------------------------------------------------ beacons

    def create_beacon(self, map_id: str, record: BeaconRecord) -> BeaconRecord:
        """Add a beacon with ``created_at = updated_at = now``. ``Conflict`` if its id exists."""
        _lookup_id("map_id", map_id)
        if not isinstance(record, BeaconRecord):
            raise InvalidRecord("beacon: must be a BeaconRecord", field="beacon")
        now = time.time()
        rec = dataclasses.replace(record, created_at=now, updated_at=now)  # re-validates
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id)
            q = "SELECT 1 FROM beacons WHERE map_id = ? AND id = ?"
            if conn.execute(q, (map_id, rec.id)).fetchone():
                raise Conflict(f"beacon {rec.id!r} already exists in map {map_id!r}")
            conn.execute(
                f"INSERT INTO beacons (map_id, {_BEACON_COLS}) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                (map_id, rec.id, *_beacon_values(rec), now, now),
            )
            self._touch(conn, map_id, now)
        return rec

    @staticmethod
    def _select_beacon(conn: sqlite3.Connection, map_id: str, beacon_id: str) -> BeaconRecord:
        row = conn.execute(
            f"SELECT {_BEACON_COLS} FROM beacons WHERE map_id = ? AND id = ?", (map_id, beacon_id)
        ).fetchone()
        if row is None:
            SqliteStore._require_map(conn, map_id)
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
            rows = conn.execute(
                f"SELECT {_BEACON_COLS} FROM beacons WHERE map_id = ? ORDER BY id LIMIT ? OFFSET ?",
                (map_id, lim, off),
            ).fetchall()
        return [_beacon_from_row(r) for r in rows]

    def update_beacon(self, map_id: str, beacon_id: str, **changes: object) -> BeaconRecord:
        """Change some of ``BEACON_FIELDS_UPDATABLE`` (validated; None clears optional ones)."""
        _lookup_id("map_id", map_id)
        _lookup_id("beacon_id", beacon_id)
        check_beacon_changes(changes)
        with self._tx(write=True) as conn:
            current = self._select_beacon(conn, map_id, beacon_id)
            if not changes:
                return current
            now = time.time()
            rec = dataclasses.replace(current, **changes, updated_at=now)  # type: ignore[arg-type]
            conn.execute(
                "UPDATE beacons SET x = ?, y = ?, z = ?, radius = ?, kind = ?, tx_power_dbm = ?, "
                "path_loss_exponent = ?, sigma_db = ?, updated_at = ? WHERE map_id = ? AND id = ?",
                (*_beacon_values(rec), now, map_id, beacon_id),
            )
            self._touch(conn, map_id, now)
        return rec

    def delete_beacon(self, map_id: str, beacon_id: str) -> None:
        """Delete one beacon. ``NotFound`` naming the map or the beacon that is absent."""
        _lookup_id("map_id", map_id)
        _lookup_id("beacon_id", beacon_id)
        with self._tx(write=True) as conn:
            self._require_map(conn, map_id)
            q = "DELETE FROM beacons WHERE map_id = ? AND id = ?"
            if conn.execute(q, (map_id, beacon_id)).rowcount == 0:
                raise NotFound(f"beacon {beacon_id!r} not found in map {map_id!r}")
            self._touch(conn, map_id, time.time())

    def count_beacons(self, map_id: str) -> int:
        """Number of beacons in the map."""
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            self._require_map(conn, map_id)
            q = "SELECT count(*) FROM beacons WHERE map_id = ?"
            return int(conn.execute(q, (map_id,)).fetchone()[0])

    # ------------------------------------------------------------------ housekeeping

    def revision(self, map_id: str) -> int:
        """The map's revision: a store-wide counter value taken by each change to the map.

        It strictly increases with every change to the map's metadata, landmarks or beacons
        (also when made by another process on the same file) and never on reads; a map
        deleted and created again never repeats an earlier value.
        """
        _lookup_id("map_id", map_id)
        with self._tx(write=False) as conn:
            row = conn.execute("SELECT revision FROM maps WHERE id = ?", (map_id,)).fetchone()
        if row is None:
            raise NotFound(f"map {map_id!r} not found")
        return int(row[0])

    def ping(self, *, timeout: float = 2.0) -> bool:
        """True if the database answers a query within ``timeout`` seconds. Never raises.

        On a file it asks through a reader connection, so a long write does not make it fail.
        """
        if self._in_memory:
            if not self._lock.acquire(timeout=timeout):
                return False
            try:
                if self._conn is None:
                    return False
                self._conn.execute("SELECT value FROM counters WHERE name = 'revision'").fetchone()
                return True
            except sqlite3.Error:
                return False
            finally:
                self._lock.release()
        try:
            with self._tx(write=False, timeout=timeout) as conn:
                conn.execute("SELECT value FROM counters WHERE name = 'revision'").fetchone()
            return True
        except StoreError:
            return False

    def schema_version(self) -> int:
        """The open database's schema version (``PRAGMA user_version``)."""
        with self._tx(write=False) as conn:
            return int(conn.execute("PRAGMA user_version").fetchone()[0])

    def close(self) -> None:
        """Close the connections (after the write in progress, if any, has committed) and
        release the owner lock. Idempotent; later calls (except ``ping``) raise
        ``StoreError``."""
        with self._lock:
            with self._readers_lock:
                self._closed = True
                idle, self._readers = self._readers, []
            for conn in idle:
                conn.close()
            if self._conn is not None:
                self._conn.close()
                self._conn = None
            self._release_owner()

    def __enter__(self) -> SqliteStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._conn is None else "open"
        return f"SqliteStore({self._path!r}, {state})"
