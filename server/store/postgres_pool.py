"""The connections of a ``PostgresStore``: one writer under a lock, a bounded pool of readers,
and the transaction around every store call (see ``server.store.postgres``)."""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress

import psycopg

from .base import StoreError

MAX_READERS = 8
"""Read connections a store opens at most; more concurrent reads wait for a free one."""


class Connections:
    """The sessions of one store on the database at ``url`` (``where``: the URL as messages
    show it, without its password). ``connect_timeout``: seconds a new connection may wait
    for the server; ``application_name``: how the sessions appear in ``pg_stat_activity``."""

    def __init__(
        self, url: str, where: str, *, connect_timeout: float, application_name: str
    ) -> None:
        self._url = url
        self._where = where
        self._connect_timeout = max(1, math.ceil(connect_timeout))
        self._application_name = application_name[:63]
        self._lock = threading.Lock()
        self.readers: list[psycopg.Connection] = []  # idle read connections
        self._readers_lock = threading.Lock()
        self._reader_slots = threading.BoundedSemaphore(MAX_READERS)
        self._closed = False
        self.writer: psycopg.Connection | None = None

    def start(self, writer: psycopg.Connection) -> None:
        """Use ``writer`` (a connection from :meth:`connect`) for the writes."""
        self.writer = writer

    def connect(self, timeout: float | None = None) -> psycopg.Connection:
        """A new session; ``timeout`` (seconds, by default ``connect_timeout``) bounds the
        wait for the server."""
        wait = self._connect_timeout if timeout is None else max(1, math.ceil(timeout))
        try:
            conn = psycopg.connect(
                self._url,
                autocommit=True,  # transactions are explicit: BEGIN … COMMIT in _tx
                connect_timeout=wait,
                application_name=self._application_name,
            )
        except psycopg.Error as exc:
            raise StoreError(f"cannot connect to PostgreSQL {self._where}: {exc}") from exc
        try:
            conn.execute("SET synchronous_commit = on")
        except psycopg.Error as exc:
            conn.close()
            raise StoreError(f"{self._where}: {exc}") from exc
        return conn

    def _live(self) -> psycopg.Connection:
        if self._closed or self.writer is None:
            raise StoreError(f"store {self._where} is closed")
        if self.writer.broken or self.writer.closed:
            self.writer.close()
            self.writer = self.connect()  # the server restarted: a new session
        return self.writer

    def _new_writer(self) -> psycopg.Connection:
        if self.writer is not None:
            self.writer.close()  # kept until replaced: _live reconnects a closed one
        self.writer = self.connect()
        return self.writer

    def _take_reader(self, timeout: float | None = None) -> psycopg.Connection:
        if not self._reader_slots.acquire(timeout=timeout):
            raise StoreError(f"{self._where}: no read connection free within {timeout} s")
        try:
            with self._readers_lock:
                if self._closed:
                    raise StoreError(f"store {self._where} is closed")
                while self.readers:
                    conn = self.readers.pop()
                    if not (conn.broken or conn.closed):
                        return conn
                    conn.close()
            return self.connect(timeout)
        except BaseException:
            self._reader_slots.release()
            raise

    def _give_back(self, conn: psycopg.Connection) -> None:
        try:
            with self._readers_lock:
                if not self._closed and not (conn.broken or conn.closed):
                    self.readers.append(conn)
                    return
            conn.close()
        finally:
            self._reader_slots.release()

    @contextmanager
    def tx(self, *, write: bool, timeout: float | None = None) -> Iterator[psycopg.Connection]:
        """One transaction: committed on success, rolled back on any error; psycopg errors
        come out as ``StoreError``. Writes on the writer connection under the lock
        (``READ COMMITTED``: the row locks serialize them), reads on a reader connection of
        their own (``REPEATABLE READ READ ONLY``: one snapshot for the whole read)."""
        if write:
            with self._lock:
                conn = self._begin(self._live(), "BEGIN", self._new_writer)
                with self._finish(conn):
                    yield conn
            return
        held = [self._take_reader(timeout)]

        def replace() -> psycopg.Connection:
            held[0] = self.connect(timeout)
            return held[0]

        try:
            conn = self._begin(held[0], "BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY", replace)
            with self._finish(conn):
                yield conn
        finally:
            self._give_back(held[0])

    def _begin(
        self, conn: psycopg.Connection, begin: str, replace: Callable[[], psycopg.Connection]
    ) -> psycopg.Connection:
        """``begin`` on ``conn``; on a connection found dead there (the server restarted or
        dropped it since its last use: nothing of this transaction was sent), once more on
        a new connection from ``replace``."""
        try:
            conn.execute(begin)
            return conn
        except psycopg.Error as exc:
            if not conn.broken:
                raise StoreError(f"{self._where}: {exc}") from exc
        conn.close()
        fresh = replace()
        try:
            fresh.execute(begin)
        except psycopg.Error as exc:
            raise StoreError(f"{self._where}: {exc}") from exc
        return fresh

    @contextmanager
    def _finish(self, conn: psycopg.Connection) -> Iterator[None]:
        """COMMIT when the block ends normally (the method returns after it), ROLLBACK when
        it raises; psycopg errors as ``StoreError``."""
        try:
            yield
        except BaseException as exc:
            if not conn.broken:
                with suppress(psycopg.Error):  # the original error is worth reporting
                    conn.execute("ROLLBACK")
            if isinstance(exc, psycopg.Error):
                raise StoreError(f"{self._where}: {exc}") from exc
            raise
        try:
            conn.execute("COMMIT")
        except psycopg.Error as exc:
            raise StoreError(f"{self._where}: {exc}") from exc

    def close(self) -> None:
        """Close every connection (after the write in progress, if any, has committed)."""
        with self._lock:
            with self._readers_lock:
                self._closed = True
                idle, self.readers = self.readers, []
            for conn in idle:
                with suppress(psycopg.Error):
                    conn.close()
            if self.writer is not None:
                with suppress(psycopg.Error):
                    self.writer.close()
                self.writer = None
