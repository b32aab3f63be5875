"""``PostgresStore``: the ``Store`` interface on a PostgreSQL database (psycopg 3).

The store for several server instances sharing the fleet's maps: every instance opens the
same database (``BEACONLOC_DB_URL``, e.g. ``postgresql://beaconloc@db:5432/beaconloc``).
Records, errors, revisions and validation are those of ``server.store.base``, exactly as
``SqliteStore`` gives them: the two run the same methods (``server.store.sql``) on the same
tables, column for column.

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

from collections.abc import Sequence
from contextlib import AbstractContextManager

import psycopg

from . import rows
from .base import LandmarkRecord
from .migrate import migrate
from .postgres_pool import MAX_READERS as MAX_READERS
from .postgres_pool import Connections
from .postgres_schema import MIGRATIONS, PostgresMigration, redact
from .postgres_schema import SCHEMA_VERSION as SCHEMA_VERSION
from .sql import SqlStore

# The bulk insert's row maker is this module's name (a test replaces ``_landmark_row``).
_LANDMARK_COLS = rows.LANDMARK_COLS
_landmark_row = rows.landmark_row


class PostgresStore(SqlStore):
    """A ``Store`` on a PostgreSQL database; see the module docstring. The methods of the
    interface are :class:`~server.store.sql.SqlStore`'s, over this class's connections and
    transactions (placeholders ``%s``, locking reads ``FOR UPDATE``).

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

    PARAM = "%s"
    FOR_UPDATE = " FOR UPDATE"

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

    def _insert_landmarks(
        self, conn: psycopg.Connection, map_id: str, batch: Sequence[LandmarkRecord]
    ) -> None:
        if not batch:
            return
        with (
            conn.cursor() as cur,
            cur.copy(f"COPY landmarks (map_id, {_LANDMARK_COLS}) FROM STDIN") as copy,
        ):
            for lm in batch:
                copy.write_row(_landmark_row(map_id, lm))

    def _existing_landmark_ids(
        self, conn: psycopg.Connection, map_id: str, ids: Sequence[int]
    ) -> list[int]:
        q = "SELECT id FROM landmarks WHERE map_id = %s AND id = ANY(%s) ORDER BY id"
        return [int(r[0]) for r in conn.execute(q, (map_id, list(ids)))]

    # ------------------------------------------------------------------ housekeeping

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
