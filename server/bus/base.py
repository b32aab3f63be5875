"""The bus interface the service is written against.

Callbacks and handlers may run on the bus's own threads (Zenoh's, for the real bus):
whatever they touch must be thread-safe, and they must return quickly (hand work to a
queue). Key expressions follow Zenoh's rules: ``*`` matches one chunk, ``**`` any number
of chunks (including none).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class Sample:
    """One message: its concrete key, payload bytes and encoding string; ``attachment``:
    the bytes a publisher attached beside the payload (None: none), e.g. rmw_zenoh's
    sequence number, source timestamp and publisher gid (:mod:`server.bus.ros2`).
    ``error``: an error reply of a query (``get(..., with_errors=True)``), whose payload is
    the queryable's error text (UTF-8)."""

    key: str
    payload: bytes
    encoding: str = ""
    attachment: bytes | None = None
    error: bool = False


class Closeable(Protocol):
    """A declaration (subscriber, queryable, token) that is undone by ``close()``."""

    def close(self) -> None: ...


QueryHandler = Callable[[str], list[Sample]]
"""Called with the query's key expression; returns the replies (each with its own key)."""

RequestHandler = Callable[[str, bytes], list[Sample]]
"""Called with the query's key expression and the payload the querier sent (``b""``:
none); returns the replies (each with its own key)."""


@dataclass(frozen=True)
class PublisherOptions:
    """How a declared publisher sends (:meth:`Bus.declare_publisher`).

    Attributes:
        reliable: Zenoh's reliable transport (else best effort).
        block: congestion control BLOCK: a full link delays the put (and its caller);
            False: DROP, the sample is dropped for a subscriber that cannot keep up.
        cache: the latest samples kept for late joiners, answered to a subscription
            declared with ``history`` (0: none kept).
        heartbeat_s: with ``cache``, the period (s) of a sporadic heartbeat carrying the
            last sequence number, so that history subscribers detect a missed last sample
            (None: no heartbeat).
    """

    reliable: bool = True
    block: bool = True
    cache: int = 0
    heartbeat_s: float | None = None


class Publisher(Protocol):
    """A declared publisher on one concrete key (:meth:`Bus.declare_publisher`)."""

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        """Send one sample (with ``attachment`` bytes, if given), kept in the cache if
        the publisher has one."""

    def close(self) -> None:
        """Undeclare the publisher (its cache with it). Idempotent."""


ServiceHandler = Callable[[bytes, "bytes | None"], "tuple[bytes, bytes | None]"]
"""Called with a request's payload and attachment; returns the reply's payload and
attachment (rmw_zenoh's service server: :meth:`Bus.service`)."""

OversizeHandler = Callable[[str, int], None]
"""Called with the key and the payload size (bytes) of a sample that a subscription
dropped for being larger than its bus's ``max_payload_bytes``."""


class Bus(Protocol):
    def publish(
        self, key: str, payload: bytes, *, encoding: str = "", attachment: bytes | None = None
    ) -> None:
        """Publish one sample on a concrete key (with ``attachment`` bytes, if given)."""

    def declare_publisher(self, key: str, options: PublisherOptions) -> Publisher:
        """A publisher of its own on the concrete ``key`` with ``options`` (reliability,
        congestion control, a cache for late joiners), until it is closed."""

    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[Sample], None],
        *,
        on_oversize: OversizeHandler | None = None,
        history: int = 0,
    ) -> Closeable:
        """Call ``callback`` for every sample published on a key matching ``key_expr``.

        A sample whose payload is over the bus's ``max_payload_bytes`` (if it has one) is
        dropped before its payload is copied or reaches ``callback``; ``on_oversize(key,
        size)`` hears of it. ``history`` > 0: also receive, at once, up to that many of
        the latest samples of every matching publisher with a cache
        (:attr:`PublisherOptions.cache`), including publishers declared later."""

    def queryable(self, key_expr: str, handler: QueryHandler) -> Closeable:
        """Answer queries intersecting ``key_expr`` with ``handler``'s samples."""

    def queryable_with_payload(
        self,
        key_expr: str,
        handler: RequestHandler,
        *,
        workers: int = 0,
        backlog: int | None = None,
        busy: RequestHandler | None = None,
    ) -> Closeable:
        """Like :meth:`queryable`, but ``handler`` also gets the query's payload (a request
        body: a query whose payload is over ``max_payload_bytes``, if set, gets an error
        reply).

        Args:
            workers: 0: the queries run one at a time on the bus's thread for this
                queryable (Zenoh's callback thread). N > 0: each query is handed to one of
                N threads (a :class:`BoundedPool`) that replies when the handler returns,
                so a slow query does not hold up the others.
            backlog: with ``workers``, the queries that may wait for a thread (None:
                ``4 * workers``).
            busy: with ``workers``, answers at once (on the bus's thread) a query that
                finds the pool and its backlog full (None: it gets an error reply).
        """

    def service(
        self, key: str, handler: ServiceHandler, *, pool: BoundedPool | None = None
    ) -> Closeable:
        """Answer every query on the concrete ``key`` with one reply on ``key``:
        ``handler(payload, attachment)`` gives its payload and attachment (a handler that
        raises gets an error reply). It runs on ``pool`` (shared by several services; a
        full pool answers an error at once), or with None on the bus's thread (then it
        must be quick)."""

    def get(
        self,
        selector: str,
        *,
        timeout: float = 2.0,
        payload: bytes | None = None,
        with_errors: bool = False,
        attachment: bytes | None = None,
    ) -> list[Sample]:
        """Query every queryable that intersects ``selector`` (sending ``payload`` and
        ``attachment``, if given); gather replies until timeout (seconds). ``with_errors``:
        error replies (a handler that raised, a payload over the queryable's cap) are
        returned too, as samples with ``error=True``; without it they are logged and left
        out. Replies carry their attachments."""

    def liveliness_token(self, key: str) -> Closeable:
        """Declare this process alive on ``key`` until the token is closed or the process dies."""

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Closeable:
        """Call ``callback(key, alive)`` for tokens matching ``key_expr``: first for those
        already alive, then on every appearance and disappearance."""

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent."""


class BoundedPool:
    """N threads and a bounded backlog for query handlers (``workers`` of
    :meth:`Bus.queryable_with_payload`): :meth:`submit` refuses at once, rather than
    queueing without bound, when ``workers + backlog`` queries are already in hand.

    Args:
        workers: the threads.
        backlog: the queries that may wait for a thread (default ``4 * workers``).
        name: the threads' name prefix.
    """

    def __init__(self, workers: int, backlog: int | None = None, name: str = "query") -> None:
        if workers < 1:
            raise ValueError(f"workers: {workers} must be at least 1")
        self._slots = threading.BoundedSemaphore(
            workers + (4 * workers if backlog is None else backlog)
        )
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix=name)

    def submit(self, fn: Callable[[], object]) -> Future[object] | None:
        """Run ``fn`` on a pool thread; None (nothing run) if the pool is full or shut."""
        if not self._slots.acquire(blocking=False):
            return None
        try:
            fut = self._pool.submit(fn)
        except RuntimeError:  # shut down
            self._slots.release()
            return None
        fut.add_done_callback(lambda _f: self._slots.release())
        return fut

    def shutdown(self) -> None:
        """Stop taking queries; those already in hand still run (not waited for)."""
        self._pool.shutdown(wait=False)


def close_all(decls: list[Closeable], log: logging.Logger) -> None:
    """Close ``decls``, newest first, logging (not raising) each failure, and empty the
    list: how every bus user undeclares what it declared."""
    for d in reversed(decls):
        try:
            d.close()
        except Exception:
            log.exception("undeclaring failed")
    decls.clear()
