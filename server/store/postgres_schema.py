"""The PostgreSQL backend's schema steps and its view for the migration runner.

``MIGRATIONS[k]`` upgrades schema version ``k`` to ``k + 1`` (see ``server.store.migrate``);
version ``v`` is the same tables and constraints as SQLite's version ``v``
(``server.store.sqlite.MIGRATIONS``). Types: ``DOUBLE PRECISION`` for every real (SQLite's
REAL is a double; PostgreSQL's REAL is not), ``BIGINT`` for ids and counters, ``BYTEA`` for
descriptors, and ids in the ``"C"`` collation: code-point order, as ``list_maps`` promises.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import psycopg
from psycopg import conninfo

MIGRATIONS: tuple[tuple[str, ...], ...] = (
    # 0 -> 1: maps, landmarks, beacons and the store-wide revision counter (the tables of
    # SQLite's version 1; ids in code-point order, as ``list_maps`` promises).
    (
        """CREATE TABLE maps (
            id          TEXT COLLATE "C" PRIMARY KEY NOT NULL,
            name        TEXT NOT NULL,
            frame       TEXT NOT NULL,
            room_xmin   DOUBLE PRECISION,
            room_ymin   DOUBLE PRECISION,
            room_xmax   DOUBLE PRECISION,
            room_ymax   DOUBLE PRECISION,
            source      TEXT NOT NULL,
            created_at  DOUBLE PRECISION NOT NULL,
            updated_at  DOUBLE PRECISION NOT NULL,
            revision    BIGINT NOT NULL,
            CHECK ((room_xmin IS NULL AND room_ymin IS NULL
                    AND room_xmax IS NULL AND room_ymax IS NULL)
                OR (room_xmin < room_xmax AND room_ymin < room_ymax))
        )""",
        """CREATE TABLE landmarks (
            map_id        TEXT COLLATE "C" NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
            id            BIGINT NOT NULL CHECK (id >= 0),
            x             DOUBLE PRECISION NOT NULL,
            y             DOUBLE PRECISION NOT NULL,
            z             DOUBLE PRECISION,
            cov_xx        DOUBLE PRECISION,
            cov_xy        DOUBLE PRECISION,
            cov_yx        DOUBLE PRECISION,
            cov_yy        DOUBLE PRECISION,
            observations  BIGINT NOT NULL CHECK (observations >= 0),
            descriptor    BYTEA,
            PRIMARY KEY (map_id, id),
            CHECK ((cov_xx IS NULL AND cov_xy IS NULL AND cov_yx IS NULL AND cov_yy IS NULL)
                OR (cov_xx IS NOT NULL AND cov_xy IS NOT NULL
                    AND cov_yx IS NOT NULL AND cov_yy IS NOT NULL))
        )""",
        """CREATE TABLE beacons (
            map_id              TEXT COLLATE "C" NOT NULL REFERENCES maps(id) ON DELETE CASCADE,
            id                  TEXT COLLATE "C" NOT NULL,
            x                   DOUBLE PRECISION NOT NULL,
            y                   DOUBLE PRECISION NOT NULL,
            z                   DOUBLE PRECISION,
            radius              DOUBLE PRECISION NOT NULL CHECK (radius > 0),
            kind                TEXT NOT NULL CHECK (kind IN ('ir', 'radio')),
            tx_power_dbm        DOUBLE PRECISION,
            path_loss_exponent  DOUBLE PRECISION CHECK (path_loss_exponent > 0),
            sigma_db            DOUBLE PRECISION CHECK (sigma_db > 0),
            created_at          DOUBLE PRECISION NOT NULL,
            updated_at          DOUBLE PRECISION NOT NULL,
            PRIMARY KEY (map_id, id)
        )""",
        """CREATE TABLE counters (
            name   TEXT PRIMARY KEY NOT NULL,
            value  BIGINT NOT NULL
        )""",
        "INSERT INTO counters (name, value) VALUES ('revision', 0)",
    ),
    # 1 -> 2: nothing. SQLite's step 2 rebuilt its maps table as a rowid table (a storage
    # detail of SQLite's WITHOUT ROWID tables); PostgreSQL tables always keep the key in
    # an index of its own.
    (),
    # 2 -> 3: a map's occupancy grid (SQLite's step 3; the cells zlib-compressed BYTEA).
    (
        """CREATE TABLE grids (
            map_id      TEXT COLLATE "C" PRIMARY KEY NOT NULL
                        REFERENCES maps(id) ON DELETE CASCADE,
            width       INTEGER NOT NULL CHECK (width BETWEEN 1 AND 4096),
            height      INTEGER NOT NULL CHECK (height BETWEEN 1 AND 4096),
            resolution  DOUBLE PRECISION NOT NULL CHECK (resolution > 0),
            origin_x    DOUBLE PRECISION NOT NULL,
            origin_y    DOUBLE PRECISION NOT NULL,
            origin_yaw  DOUBLE PRECISION NOT NULL,
            mode        TEXT NOT NULL CHECK (mode IN ('trinary', 'scale', 'raw')),
            revision    BIGINT NOT NULL,
            updated_at  DOUBLE PRECISION NOT NULL,
            cells_zlib  BYTEA NOT NULL
        )""",
    ),
)
"""``MIGRATIONS[k]`` upgrades schema version ``k`` to ``k + 1``. Append; never edit. As long
as ``server.store.sqlite.MIGRATIONS``: a version is the same schema in both backends."""

SCHEMA_VERSION = len(MIGRATIONS)
"""The schema version this code writes (and the newest it can open)."""


_MIGRATION_LOCK = 0x6265_6163_6F6E  # pg_advisory_xact_lock key ("beacon")


def redact(url: str) -> str:
    """``url`` without its password (for messages and logs)."""
    try:
        params = conninfo.conninfo_to_dict(url)
    except psycopg.ProgrammingError:
        return "postgresql://(unparsable URL)"
    user = f"{params['user']}@" if params.get("user") else ""
    host = params.get("host") or "localhost"
    port = f":{params['port']}" if params.get("port") else ""
    return f"postgresql://{user}{host}{port}/{params.get('dbname') or ''}"


class PostgresMigration:
    """The migration runner's view of a connection (see ``server.store.migrate``)."""

    errors: tuple[type[BaseException], ...] = (psycopg.Error,)

    def __init__(self, conn: psycopg.Connection, where: str) -> None:
        self.conn, self.where = conn, where

    @contextmanager
    def exclusive(self) -> Iterator[None]:
        with self.conn.transaction():
            self.conn.execute("SELECT pg_advisory_xact_lock(%s)", (_MIGRATION_LOCK,))
            yield

    def version(self) -> int:
        if self.conn.execute("SELECT to_regclass('beaconloc_schema')").fetchone() == (None,):
            return 0
        row = self.conn.execute("SELECT version FROM beaconloc_schema").fetchone()
        return 0 if row is None else int(row[0])

    def execute(self, statement: str) -> None:
        self.conn.execute(statement.encode())  # bytes: no placeholders in a step

    def verify(self, version: int) -> None:
        pass  # foreign keys are checked by every statement of a step already

    def set_version(self, version: int) -> None:
        self.conn.execute(
            "CREATE TABLE IF NOT EXISTS beaconloc_schema ("
            "one BOOLEAN PRIMARY KEY DEFAULT TRUE CHECK (one), version INTEGER NOT NULL)"
        )
        self.conn.execute(
            "INSERT INTO beaconloc_schema (one, version) VALUES (TRUE, %s) "
            "ON CONFLICT (one) DO UPDATE SET version = EXCLUDED.version",
            (version,),
        )
