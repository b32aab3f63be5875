"""The two store backends side by side (tests/test_store.py runs the suite on both): one
schema, one migration runner, the upgrade of existing SQLite files, what PostgreSQL adds
(several server instances on one database, dropped connections), and ``open_store``."""

from __future__ import annotations

import hashlib
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

import psycopg
import pytest

import server.store.postgres as postgres_mod
import server.store.sqlite as sqlite_mod
from server.settings import Settings
from server.store import (
    SCHEMA_VERSION,
    BeaconRecord,
    Conflict,
    LandmarkRecord,
    MapRecord,
    SqliteStore,
    StoreError,
    open_store,
)
from server.store.factory import describe_store
from server.store.postgres import PostgresStore
from server.store.sqlite import StoreLocked
from tests.pgserver import PgServer
from tests.store_backends import Backend, make_backend


def lab(map_id: str = "lab") -> MapRecord:
    return MapRecord(id=map_id, name="Lab", room=(0, 0, 10, 8))


def landmarks(ids: range | list[int]) -> list[LandmarkRecord]:
    return [LandmarkRecord(id=i, x=i * 0.5, y=-1.0, cov=(0.01, 0.0, 0.0, 0.02)) for i in ids]


def beacon(bid: str = "b1", x: float = 1.0) -> BeaconRecord:
    return BeaconRecord(id=bid, x=x, y=2.0, radius=1.5, kind="ir")


@pytest.fixture
def pg(pg_server: PgServer) -> Backend:
    return Backend("postgres", pg_server.new_database())


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --------------------------------------------------------------------------- one schema


def test_both_backends_have_the_same_versions_and_columns(tmp_path: Path, pg: Backend) -> None:
    assert len(sqlite_mod.MIGRATIONS) == len(postgres_mod.MIGRATIONS) == SCHEMA_VERSION
    db = tmp_path / "s.db"
    with SqliteStore(db) as s, pg.open() as p:
        assert s.schema_version() == p.schema_version() == SCHEMA_VERSION
    raw = sqlite3.connect(db)
    try:
        for table in ("maps", "landmarks", "beacons", "counters", "grids"):
            lite = [r[1] for r in raw.execute(f"PRAGMA table_info({table})")]
            pgcols = [
                r[0]
                for r in pg.raw(
                    "SELECT column_name FROM information_schema.columns "
                    "WHERE table_name = ? ORDER BY ordinal_position",
                    (table,),
                )
            ]
            assert lite == pgcols, table
    finally:
        raw.close()


@pytest.mark.parametrize("backend", ["sqlite", "postgres"])
def test_readers_see_a_landmark_replace_whole_or_not_at_all(
    backend: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    """While one thread replaces the map's landmarks back and forth between two sets (the
    new rows inserted after the old ones are deleted), another reads them: every read is
    exactly one of the two sets, never a mix, a half or none."""
    pg_server = request.getfixturevalue("pg_server") if backend == "postgres" else None
    b = make_backend(backend, tmp_path, pg_server)
    one, two = landmarks(range(0, 3000)), landmarks(range(5000, 8000))
    sets = {frozenset(lm.id for lm in one), frozenset(lm.id for lm in two)}
    with b.open() as s:
        s.create_map(lab(), one)
        stop = threading.Event()
        seen: list[frozenset[int]] = []

        def read() -> None:
            while not stop.is_set():
                seen.append(frozenset(lm.id for lm in s.get_landmarks("lab")))

        reader = threading.Thread(target=read)
        reader.start()
        try:
            for k in range(8):
                s.replace_landmarks("lab", two if k % 2 == 0 else one)
        finally:
            stop.set()
            reader.join(timeout=60)
    assert seen and all(ids in sets for ids in seen), {len(ids) for ids in seen}


# --------------------------------------------------------------------------- SQLite files


def _raw_sqlite_file(path: Path, version: int) -> None:
    """A file as BeaconLoc left it at ``version``: the steps run by plain sqlite3 (not by
    the runner), then a map with landmarks and a beacon."""
    raw = sqlite3.connect(path)
    try:
        raw.execute("PRAGMA journal_mode = WAL")
        for step in sqlite_mod.MIGRATIONS[:version]:
            for statement in step:
                raw.execute(statement)
        raw.execute(f"PRAGMA user_version = {version}")
        raw.execute(
            "INSERT INTO maps VALUES ('lab', 'Lab', 'world', 0, 0, 10, 8, 'old', 1.0, 2.0, 3)"
        )
        raw.executemany(
            "INSERT INTO landmarks (map_id, id, x, y, observations) VALUES ('lab', ?, ?, 0, 1)",
            [(i, i * 0.5) for i in range(10)],
        )
        raw.execute(
            "INSERT INTO beacons (map_id, id, x, y, radius, kind, created_at, updated_at) "
            "VALUES ('lab', 'b1', 1, 2, 1.5, 'ir', 1.0, 1.0)"
        )
        raw.execute("UPDATE counters SET value = 3")
        raw.commit()
    finally:
        raw.close()


def test_a_sqlite_file_at_todays_version_opens_unchanged(tmp_path: Path) -> None:
    db = tmp_path / "today.db"
    _raw_sqlite_file(db, SCHEMA_VERSION)
    before = sha256(db)
    with SqliteStore(db) as s:
        assert s.schema_version() == SCHEMA_VERSION
        assert s.get_map("lab").source == "old" and s.count_landmarks("lab") == 10
        assert s.revision("lab") == 3
    assert sha256(db) == before  # not a byte written: no step ran


def test_an_older_sqlite_file_is_upgraded_from_its_user_version(tmp_path: Path) -> None:
    db = tmp_path / "v1.db"
    _raw_sqlite_file(db, 1)
    with SqliteStore(db) as s:
        assert s.schema_version() == SCHEMA_VERSION
        assert [lm.id for lm in s.get_landmarks("lab")] == list(range(10))
        assert s.get_beacon("lab", "b1").radius == 1.5 and s.revision("lab") == 3
        s.create_beacon("lab", beacon("b2"))  # writable, and the revision goes on
        assert s.revision("lab") == 4
    raw = sqlite3.connect(db)
    try:
        assert raw.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        sql = raw.execute("SELECT sql FROM sqlite_master WHERE name = 'maps'").fetchone()[0]
        assert "WITHOUT ROWID" not in sql  # step 1 -> 2 ran
    finally:
        raw.close()


# --------------------------------------------------------------------------- PostgreSQL


def test_postgres_durability_settings(pg: Backend) -> None:
    with PostgresStore(pg.target) as s:
        conn = s._conn
        assert conn is not None
        assert conn.execute("SHOW synchronous_commit").fetchone() == ("on",)
        assert conn.execute("SHOW fsync").fetchone() == ("on",)
        s.create_map(lab())
        assert conn.info.transaction_status == psycopg.pq.TransactionStatus.IDLE  # committed


def test_servers_opening_one_database_at_once_migrate_it_once(pg: Backend) -> None:
    start = threading.Barrier(4)
    opened: list[PostgresStore] = []
    errors: list[BaseException] = []

    def open_one() -> None:
        try:
            start.wait(timeout=30)
            opened.append(PostgresStore(pg.target))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=open_one) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    try:
        assert not errors, errors
        assert [s.schema_version() for s in opened] == [SCHEMA_VERSION] * 4
        assert pg.raw("SELECT count(*) FROM beaconloc_schema") == [(1,)]
        assert pg.raw("SELECT value FROM counters") == [(0,)]  # step 0 -> 1 ran once
    finally:
        for s in opened:
            s.close()


def test_two_instances_creating_the_same_records_get_one_conflict_each(pg: Backend) -> None:
    a, b = PostgresStore(pg.target), PostgresStore(pg.target)
    try:
        outcomes: list[str] = []
        start = threading.Barrier(2)

        def create(s: PostgresStore, x: float) -> None:
            start.wait(timeout=30)
            for k in range(20):
                try:
                    s.create_map(lab(f"m{k}"))
                    outcomes.append("map")
                except Conflict:
                    outcomes.append("conflict")
            try:
                s.create_beacon("m0", beacon("same", x=x))
                outcomes.append("beacon")
            except Conflict:
                outcomes.append("conflict")

        threads = [threading.Thread(target=create, args=(s, x)) for s, x in ((a, 1.0), (b, 2.0))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=60)
        assert sorted(outcomes).count("conflict") == 21 and outcomes.count("map") == 20
        assert a.count_maps() == b.count_maps() == 20 and b.count_beacons("m0") == 1
    finally:
        a.close()
        b.close()


def test_reads_go_on_while_another_instance_holds_a_write(pg: Backend) -> None:
    """Another server's transaction has deleted map 'big''s landmarks, not yet committed:
    reads (of it and of other maps) and ping answer at once; a write to 'big' waits for
    that transaction and then applies on top of it."""
    with PostgresStore(pg.target) as s:
        s.create_map(lab("big"), landmarks(range(500)))
        s.create_map(lab("other"), landmarks(range(5)))
        other = psycopg.connect(pg.target)
        try:
            other.execute("SELECT 1 FROM maps WHERE id = 'big' FOR UPDATE")
            other.execute("DELETE FROM landmarks WHERE map_id = 'big'")
            t0 = time.monotonic()
            assert s.count_landmarks("big") == 500  # the committed state
            assert len(s.get_landmarks("other")) == 5 and s.ping()
            assert time.monotonic() - t0 < 5.0
            added: list[int] = []
            writer = threading.Thread(
                target=lambda: added.append(s.add_landmarks("big", landmarks([1000])))
            )
            writer.start()
            writer.join(timeout=1.0)
            assert writer.is_alive()  # waits for the other instance's transaction
            other.commit()
            writer.join(timeout=30)
            assert added == [1]
            assert [lm.id for lm in s.get_landmarks("big")] == [1000]
        finally:
            other.close()


def test_dropped_connections_are_replaced_at_the_next_call(pg: Backend) -> None:
    """The server dropped every connection of the store (as a restart does): the next
    write and read run on new connections, without an error."""
    with PostgresStore(pg.target, application_name="to-drop") as s:
        s.create_map(lab())
        s.count_maps()  # a reader connection in the pool too
        for k in range(2):
            dropped = pg.raw(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE application_name = 'to-drop'"
            )
            assert len(dropped) == 2  # the writer and the idle reader
            s.create_beacon("lab", beacon(f"b{k}"))
            assert [b.id for b in s.list_beacons("lab")] == [f"b{j}" for j in range(k + 1)]
        assert s.ping() and s.revision("lab") > 1


def test_ping_is_false_while_the_database_refuses_and_true_again_after(
    pg: Backend, pg_server: PgServer
) -> None:
    dbname = pg.target.rsplit("/", 1)[1]
    with PostgresStore(pg.target, application_name="pinger") as s:
        assert s.ping()
        pg_server.sql(f"ALTER DATABASE {dbname} ALLOW_CONNECTIONS false")
        try:
            pg_server.sql(
                "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                "WHERE application_name = 'pinger'"
            )
            t0 = time.monotonic()
            assert s.ping(timeout=1.0) is False  # never raises
            assert time.monotonic() - t0 < 5.0
            with pytest.raises(StoreError):
                s.count_maps()
        finally:
            pg_server.sql(f"ALTER DATABASE {dbname} ALLOW_CONNECTIONS true")
        assert s.ping() and s.count_maps() == 0


def test_a_write_cut_off_mid_transaction_is_a_store_error_and_changes_nothing(
    pg: Backend,
) -> None:
    with PostgresStore(pg.target, application_name="cut-off") as s:
        s.create_map(lab(), landmarks(range(5)))
        rev = s.revision("lab")
        real_row = postgres_mod._landmark_row

        def drop_mid_way(map_id: str, lm: LandmarkRecord) -> tuple[Any, ...]:
            if lm.id == 103:  # the old landmarks are deleted, the copy half-way
                pg.raw(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE application_name = 'cut-off' AND state <> 'idle'"
                )
            return real_row(map_id, lm)

        postgres_mod._landmark_row = drop_mid_way
        try:
            with pytest.raises(StoreError):
                s.replace_landmarks("lab", landmarks(range(100, 110)))
        finally:
            postgres_mod._landmark_row = real_row
        assert [lm.id for lm in s.get_landmarks("lab")] == list(range(5))
        assert s.revision("lab") == rev
        s.add_landmarks("lab", landmarks([5]))  # and the store goes on
        assert s.count_landmarks("lab") == 6


def test_an_unreachable_database_is_a_store_error_without_the_password() -> None:
    from beaconloc.stack import free_port

    url = f"postgresql://robot:hunter2secret@127.0.0.1:{free_port()}/fleet"
    with pytest.raises(StoreError) as err:
        PostgresStore(url, connect_timeout=2)
    message = str(err.value)
    assert "cannot connect to PostgreSQL" in message
    assert f"postgresql://robot@127.0.0.1:{url.rsplit(':', 1)[1]}" in message
    assert "hunter2secret" not in message


# --------------------------------------------------------------------------- open_store


def test_open_store_prefers_the_url_over_the_path(tmp_path: Path, pg: Backend) -> None:
    db = tmp_path / "never.db"
    settings = Settings(db_url=pg.target, db_path=str(db), instance="srv-1")
    with open_store(settings) as s:
        assert isinstance(s, PostgresStore)
        s.create_map(lab())
    assert not db.exists()
    assert describe_store(settings) == pg.where
    with open_store(settings) as again:  # several instances share PostgreSQL: no lock
        assert [m.id for m in again.list_maps()] == ["lab"]
    assert pg.target not in repr(settings)  # a secret: it may hold a password


def test_open_store_without_a_url_is_the_sqlite_file_with_its_owner_lock(tmp_path: Path) -> None:
    db = tmp_path / "data" / "beaconloc.db"
    settings = Settings(db_path=str(db), db_url="", instance="srv-1")
    with open_store(settings) as s:
        assert isinstance(s, SqliteStore) and db.exists()
        assert describe_store(settings) == str(db)
        with pytest.raises(StoreLocked, match="owner=srv-1"):
            open_store(Settings(db_path=str(db), instance="srv-2"))


def test_a_url_that_is_not_postgresql_is_refused_without_its_password(tmp_path: Path) -> None:
    settings = Settings(db_url="mysql://root:topsecret@db/maps", db_path=str(tmp_path / "x.db"))
    with pytest.raises(StoreError, match=r"must be a postgresql:// URL \(got mysql://…\)") as err:
        open_store(settings)
    assert "topsecret" not in str(err.value)
    assert not (tmp_path / "x.db").exists()


def test_the_url_comes_from_the_environment_and_stays_secret(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("BEACONLOC_DB_URL", "postgresql://u:pw-in-url@db:5432/fleet")
    settings = Settings.load()
    assert settings.db_url is not None
    assert settings.db_url.get_secret_value() == "postgresql://u:pw-in-url@db:5432/fleet"
    assert "pw-in-url" not in repr(settings) and "pw-in-url" not in str(settings)
    assert describe_store(settings) == "postgresql://u@db:5432/fleet"
