"""The two store backends as the tests see them: how to open a store on a fresh database,
what a child process passes to ``open_database``, and raw SQL beside the store (to read
what it wrote, or to plant rows and versions an older BeaconLoc could have left)."""

from __future__ import annotations

import sqlite3
import sys
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import server.store.postgres as postgres_mod
import server.store.sqlite as sqlite_mod
from server.store import SqliteStore, Store
from server.store.postgres import PostgresStore

BACKENDS = ("sqlite", "postgres")


@dataclass
class Backend:
    """One database of one backend: ``target`` is the SQLite path or the PostgreSQL URL."""

    name: str
    target: str

    @property
    def module(self) -> ModuleType:
        return sqlite_mod if self.name == "sqlite" else postgres_mod

    @property
    def migrations(self) -> tuple[tuple[str, ...], ...]:
        return self.module.MIGRATIONS

    @property
    def where(self) -> str:
        """How the store's messages name the database."""
        return self.target if self.name == "sqlite" else postgres_mod.redact(self.target)

    def open(self, **kw: Any) -> Store:
        if self.name == "sqlite":
            return SqliteStore(self.target, **kw)
        return PostgresStore(self.target, **kw)

    def raw(self, sql: str, params: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
        """Run ``sql`` (``?`` placeholders) in its own committed transaction; its rows."""
        if self.name == "sqlite":
            conn = sqlite3.connect(self.target)
            try:
                with conn:
                    return conn.execute(sql, params).fetchall()
            finally:
                conn.close()
        import psycopg

        with psycopg.connect(self.target, autocommit=True) as pg:
            cur = pg.execute(sql.replace("?", "%s").encode(), params)
            return cur.fetchall() if cur.description else []

    def set_version(self, version: int) -> None:
        if self.name == "sqlite":
            self.raw(f"PRAGMA user_version = {int(version)}")
        else:
            self.raw("UPDATE beaconloc_schema SET version = ?", (version,))

    def stored_version(self) -> int:
        if self.name == "sqlite":
            return int(self.raw("PRAGMA user_version")[0][0])
        return int(self.raw("SELECT version FROM beaconloc_schema")[0][0])

    def tables(self) -> set[str]:
        if self.name == "sqlite":
            return {r[0] for r in self.raw("SELECT name FROM sqlite_master WHERE type = 'table'")}
        q = "SELECT table_name FROM information_schema.tables WHERE table_schema = 'public'"
        return {r[0] for r in self.raw(q)}


def make_backend(name: str, tmp_path: Path, pg_server: Any = None) -> Backend:
    if name == "sqlite":
        return Backend("sqlite", str(tmp_path / "beaconloc.db"))
    assert pg_server is not None
    return Backend("postgres", pg_server.new_database())


def module_of(store: object) -> ModuleType:
    """The backend module of ``store`` (where its row helpers and limits live)."""
    return sys.modules[type(store).__module__]
