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

The methods of the ``Store`` interface are ``server.store.sql``'s, shared with PostgreSQL;
this module is the file, its connections, transactions, owner lock and schema.

Units and frames are those of ``server.store.base``: metres, world frame, Unix seconds.
"""

from __future__ import annotations

import fcntl
import os
import sqlite3
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path

from . import rows
from .base import LandmarkRecord, StoreError
from .migrate import check_version, migrate
from .sql import SqlStore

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
    # 2 -> 3: a map's occupancy grid (at most one; nav2 map_server's fields, the cells as
    # zlib-compressed int8 bytes, row 0 the bottom). A rowid table: its row holds a blob
    # of up to a few MiB, which must not be a key's b-tree entry.
    (
        """CREATE TABLE grids (
            map_id      TEXT PRIMARY KEY NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
            width       INTEGER NOT NULL CHECK (width BETWEEN 1 AND 4096),
            height      INTEGER NOT NULL CHECK (height BETWEEN 1 AND 4096),
            resolution  REAL NOT NULL CHECK (resolution > 0),
            origin_x    REAL NOT NULL,
            origin_y    REAL NOT NULL,
            origin_yaw  REAL NOT NULL,
            mode        TEXT NOT NULL CHECK (mode IN ('trinary', 'scale', 'raw')),
            revision    INTEGER NOT NULL,
            updated_at  REAL NOT NULL,
            cells_zlib  BLOB NOT NULL
        )""",
    ),
)
"""``MIGRATIONS[k]`` upgrades schema version ``k`` to ``k + 1``. Append; never edit."""

SCHEMA_VERSION = len(MIGRATIONS)
"""The schema version this code writes (and the newest it can open)."""

MAX_READERS = 8
"""Read connections a store opens at most (each has its own page cache); more concurrent
reads wait for a free one."""

# The rows of both SQL backends are the same (server.store.rows); the bulk insert's row
# maker is this module's name (a test replaces ``_landmark_row`` here to fail a write
# half-way).
_LANDMARK_COLS = rows.LANDMARK_COLS
_landmark_row = rows.landmark_row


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


class SqliteStore(SqlStore):
    """A ``Store`` on one SQLite file (or ``":memory:"``); see the module docstring. The
    methods of the interface are :class:`~server.store.sql.SqlStore`'s, over this class's
    connections and transactions.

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

    def _insert_landmarks(
        self, conn: sqlite3.Connection, map_id: str, batch: Sequence[LandmarkRecord]
    ) -> None:
        conn.executemany(
            f"INSERT INTO landmarks (map_id, {_LANDMARK_COLS}) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (_landmark_row(map_id, lm) for lm in batch),
        )

    # ------------------------------------------------------------------ housekeeping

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
