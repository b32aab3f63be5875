"""The bus interface the service is written against.

Callbacks and handlers may run on the bus's own threads (Zenoh's, for the real bus):
whatever they touch must be thread-safe, and they must return quickly (hand work to a
queue). Key expressions follow Zenoh's rules: ``*`` matches one chunk, ``**`` any number
of chunks (including none).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True)
class Sample:
    """One message: its concrete key, payload bytes and encoding string; ``attachment``:
    the bytes a publisher attached beside the payload (None: none), e.g. rmw_zenoh's
    sequence number, source timestamp and publisher gid (:mod:`server.bus.ros2`)."""

    key: str
    payload: bytes
    encoding: str = ""
    attachment: bytes | None = None


class Closeable(Protocol):
    """A declaration (subscriber, queryable, token) that is undone by ``close()``."""

    def close(self) -> None: ...


QueryHandler = Callable[[str], list[Sample]]
"""Called with the query's key expression; returns the replies (each with its own key)."""

RequestHandler = Callable[[str, bytes], list[Sample]]
"""Called with the query's key expression and the payload the querier sent (``b""``:
none); returns the replies (each with its own key)."""

OversizeHandler = Callable[[str, int], None]
"""Called with the key and the payload size (bytes) of a sample that a subscription
dropped for being larger than its bus's ``max_payload_bytes``."""


class Bus(Protocol):
    def publish(
        self, key: str, payload: bytes, *, encoding: str = "", attachment: bytes | None = None
    ) -> None:
        """Publish one sample on a concrete key (with ``attachment`` bytes, if given)."""

    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[Sample], None],
        *,
        on_oversize: OversizeHandler | None = None,
    ) -> Closeable:
        """Call ``callback`` for every sample published on a key matching ``key_expr``.

        A sample whose payload is over the bus's ``max_payload_bytes`` (if it has one) is
        dropped before its payload is copied or reaches ``callback``; ``on_oversize(key,
        size)`` hears of it."""

    def queryable(self, key_expr: str, handler: QueryHandler) -> Closeable:
        """Answer queries intersecting ``key_expr`` with ``handler``'s samples."""

    def queryable_with_payload(self, key_expr: str, handler: RequestHandler) -> Closeable:
        """Like :meth:`queryable`, but ``handler`` also gets the query's payload (a request
        body: a query whose payload is over ``max_payload_bytes``, if set, is not answered)."""

    def get(
        self, selector: str, *, timeout: float = 2.0, payload: bytes | None = None
    ) -> list[Sample]:
        """Query every queryable that intersects ``selector`` (sending ``payload``, if
        given); gather replies until timeout."""

    def liveliness_token(self, key: str) -> Closeable:
        """Declare this process alive on ``key`` until the token is closed or the process dies."""

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Closeable:
        """Call ``callback(key, alive)`` for tokens matching ``key_expr``: first for those
        already alive, then on every appearance and disappearance."""

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent."""
