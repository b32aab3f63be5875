"""An in-process :class:`~server.bus.base.Bus` for unit tests of the service.

Several :class:`InMemoryBus` objects on one :class:`InMemoryHub` behave like Zenoh sessions
on one router: ``a = InMemoryBus(); b = a.peer()``. Unlike Zenoh, everything is
synchronous: :meth:`InMemoryBus.publish` returns after every matching subscriber's
callback has run (on the publishing thread), :meth:`InMemoryBus.get` calls the handlers on
the calling thread (one query at a time per queryable, as Zenoh's single callback thread
does; a queryable with ``workers`` runs them on its pool and ``get`` waits up to its
timeout), and a liveliness change is reported before the call that caused it
returns. No lock is held while user code runs, so callbacks may publish, subscribe or
close freely. A callback that raises is logged (logger ``beaconloc.bus``) and does not
stop other deliveries. Key expressions are checked and matched with Zenoh's rules
(:mod:`server.bus.keyexpr`); invalid ones raise ValueError, as in :class:`ZenohBus`.
After :meth:`InMemoryBus.close`, publishing or declaring raises RuntimeError. A declared
publisher's reliability and congestion control mean nothing here (delivery is a call); its
cache is kept, and a subscription with ``history`` gets the cached samples of every
matching publisher when it is declared, as zenoh-ext's advanced subscriber does.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections import deque
from collections.abc import Callable

from . import keyexpr
from .base import (
    BoundedPool,
    Closeable,
    OversizeHandler,
    PublisherOptions,
    QueryHandler,
    RequestHandler,
    Sample,
    ServiceHandler,
)

__all__ = ["InMemoryBus", "InMemoryHub"]

logger = logging.getLogger("beaconloc.bus")
_ids = itertools.count(1)


class InMemoryHub:
    """The shared "network" of several in-memory buses (the stand-in for a router)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subscribers: dict[int, _Subscriber] = {}
        self.queryables: dict[int, _Queryable] = {}
        self.watchers: dict[int, _Watcher] = {}
        self.publishers: dict[int, _Publisher] = {}
        """Declared publishers (their caches answer history subscriptions)."""
        self.tokens: dict[str, int] = {}
        """Alive token keys → number of tokens declared on that key (across buses)."""

    def alive(self) -> list[str]:
        """Keys of the liveliness tokens currently alive, sorted."""
        with self.lock:
            return sorted(self.tokens)


class _Decl:
    """One declaration; ``close()`` undeclares it (idempotent)."""

    def __init__(self, owner: InMemoryBus, key_expr: str) -> None:
        self.owner = owner
        self.key_expr = key_expr
        self.id = next(_ids)
        self.closed = False

    def close(self) -> None:
        self.owner._undeclare(self)


class _Subscriber(_Decl):
    def __init__(
        self,
        owner: InMemoryBus,
        key_expr: str,
        callback: Callable[[Sample], None],
        on_oversize: OversizeHandler | None = None,
    ) -> None:
        super().__init__(owner, key_expr)
        self.callback = callback
        self.on_oversize = on_oversize


class _Publisher(_Decl):
    def __init__(self, owner: InMemoryBus, key: str, options: PublisherOptions) -> None:
        super().__init__(owner, key)
        self.options = options
        self.cache: deque[Sample] = deque(maxlen=max(options.cache, 0) or None)
        self.lock = threading.Lock()

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        if self.closed:
            raise RuntimeError(f"publisher {self.key_expr!r} is closed")
        sample = self.owner._deliver(self.key_expr, payload, "", attachment)
        if self.options.cache > 0:
            with self.lock:
                self.cache.append(sample)

    def cached(self) -> list[Sample]:
        with self.lock:
            return list(self.cache)


class _Queryable(_Decl):
    def __init__(
        self,
        owner: InMemoryBus,
        key_expr: str,
        handler: RequestHandler,
        workers: int = 0,
        backlog: int | None = None,
        busy: RequestHandler | None = None,
    ) -> None:
        super().__init__(owner, key_expr)
        self.handler = handler
        self.busy = busy
        self.pool = BoundedPool(workers, backlog, name="memory-query") if workers else None
        self.serial = threading.RLock()  # Zenoh's one callback thread per queryable
        self.service: ServiceHandler | None = None
        """A service's handler (:meth:`InMemoryBus.service`): replies with attachments."""

    def answer(self, key_expr: str, payload: bytes, timeout: float) -> list[Sample]:
        """The handler's replies (raises what it raises; [] past ``timeout``)."""
        if self.pool is None:
            with self.serial:
                return self.handler(key_expr, payload)
        fut = self.pool.submit(lambda: self.handler(key_expr, payload))
        if fut is None:
            if self.busy is None:
                raise RuntimeError(f"queryable {self.key_expr!r} is busy")
            return self.busy(key_expr, payload)
        try:
            out: list[Sample] = fut.result(timeout)  # type: ignore[assignment]
        except TimeoutError:
            return []
        return out


class _Token(_Decl):
    pass


class _Watcher(_Decl):
    """Liveliness events go through a per-watcher queue so that each watcher sees them in
    the order the hub's state changed, even when several threads change it at once, while
    no lock is held during the callback."""

    def __init__(
        self, owner: InMemoryBus, key_expr: str, callback: Callable[[str, bool], None]
    ) -> None:
        super().__init__(owner, key_expr)
        self.callback = callback
        self.pending: deque[tuple[str, bool]] = deque()
        self.draining = False
        self.lock = threading.Lock()

    def push(self, key: str, alive: bool) -> None:
        with self.lock:
            self.pending.append((key, alive))

    def drain(self) -> None:
        """Deliver queued events, unless another thread is already doing so."""
        with self.lock:
            if self.draining:
                return  # that thread will deliver our events too
            self.draining = True
        while True:
            with self.lock:
                if self.closed:
                    self.pending.clear()
                if not self.pending:
                    self.draining = False
                    return
                key, alive = self.pending.popleft()
            try:
                self.callback(key, alive)
            except Exception:
                logger.exception("liveliness callback for %r failed on %r", self.key_expr, key)
            except BaseException:
                with self.lock:
                    self.draining = False
                raise


class InMemoryBus:
    """A :class:`~server.bus.base.Bus` whose network is an :class:`InMemoryHub`."""

    def __init__(
        self, hub: InMemoryHub | None = None, *, max_payload_bytes: int | None = None
    ) -> None:
        self.hub = hub if hub is not None else InMemoryHub()
        self.max_payload_bytes = max_payload_bytes
        """Samples larger than this are dropped by this bus's subscriptions (None: no cap)."""
        self._lock = threading.Lock()
        self._decls: dict[int, _Decl] = {}
        self._closed = False
        self._published = 0
        self._received = 0
        self._oversize = 0

    def peer(self, *, max_payload_bytes: int | None = None) -> InMemoryBus:
        """A new bus on the same hub (another "session" on the same router)."""
        return InMemoryBus(self.hub, max_payload_bytes=max_payload_bytes)

    @property
    def dropped_oversize(self) -> int:
        """Samples this bus's subscriptions dropped for their size."""
        return self._oversize

    @property
    def published(self) -> int:
        """Samples published through this bus."""
        return self._published

    @property
    def received(self) -> int:
        """Samples delivered to this bus's subscribers."""
        return self._received

    @property
    def closed(self) -> bool:
        return self._closed

    # -- pub/sub ---------------------------------------------------------------------------

    def publish(
        self, key: str, payload: bytes, *, encoding: str = "", attachment: bytes | None = None
    ) -> None:
        if not keyexpr.is_concrete(key):
            raise ValueError(f"cannot publish on {key!r}: the key must be concrete")
        self._deliver(key, payload, encoding, attachment)

    def declare_publisher(self, key: str, options: PublisherOptions) -> _Publisher:
        if not keyexpr.is_concrete(key):
            raise ValueError(f"cannot publish on {key!r}: the key must be concrete")
        pub = _Publisher(self, key, options)
        self._declare(pub)
        return pub

    def _deliver(self, key: str, payload: bytes, encoding: str, attachment: bytes | None) -> Sample:
        """Call every matching subscriber with the sample; returns it."""
        self._check_open()
        sample = Sample(
            key, bytes(payload), encoding, None if attachment is None else bytes(attachment)
        )
        with self._lock:
            self._published += 1
        with self.hub.lock:
            targets = [s for s in self.hub.subscribers.values() if keyexpr.matches(s.key_expr, key)]
        for sub in targets:
            if sub.closed:
                continue
            cap = sub.owner.max_payload_bytes
            if cap is not None and len(sample.payload) > cap:
                sub.owner._drop_oversize(sub.on_oversize, key, len(sample.payload))
                continue
            with sub.owner._lock:
                sub.owner._received += 1
            try:
                sub.callback(sample)
            except Exception:
                logger.exception("subscriber callback for %r failed on %r", sub.key_expr, key)
        return sample

    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[Sample], None],
        *,
        on_oversize: OversizeHandler | None = None,
        history: int = 0,
    ) -> Closeable:
        keyexpr.validate(key_expr)
        sub = _Subscriber(self, key_expr, callback, on_oversize)
        self._declare(sub)
        if history > 0:
            with self.hub.lock:
                pubs = [
                    p for p in self.hub.publishers.values() if keyexpr.matches(key_expr, p.key_expr)
                ]
            for pub in pubs:
                for sample in pub.cached()[-history:]:
                    try:
                        callback(sample)
                    except Exception:
                        logger.exception("subscriber callback for %r failed", key_expr)
        return sub

    def _drop_oversize(self, on_oversize: OversizeHandler | None, key: str, size: int) -> None:
        with self._lock:
            self._oversize += 1
        if on_oversize is not None:
            try:
                on_oversize(key, size)
            except Exception:
                logger.exception("oversize callback failed on %r", key)

    # -- query/reply -----------------------------------------------------------------------

    def queryable(self, key_expr: str, handler: QueryHandler) -> Closeable:
        return self.queryable_with_payload(key_expr, lambda key, _payload: handler(key))

    def queryable_with_payload(
        self,
        key_expr: str,
        handler: RequestHandler,
        *,
        workers: int = 0,
        backlog: int | None = None,
        busy: RequestHandler | None = None,
    ) -> Closeable:
        keyexpr.validate(key_expr)
        q = _Queryable(self, key_expr, handler, workers, backlog, busy)
        self._declare(q)
        return q

    def service(
        self, key: str, handler: ServiceHandler, *, pool: BoundedPool | None = None
    ) -> Closeable:
        """A service on ``key``; its handler runs on the querying thread (``pool`` is
        not used: :meth:`get` is synchronous here)."""
        if not keyexpr.is_concrete(key):
            raise ValueError(f"a service key must be concrete, not {key!r}")
        q = _Queryable(self, key, lambda _k, _p: [])
        q.service = handler
        self._declare(q)
        return q

    def get(
        self,
        selector: str,
        *,
        timeout: float = 2.0,
        payload: bytes | None = None,
        with_errors: bool = False,
        attachment: bytes | None = None,
    ) -> list[Sample]:
        """Replies of every intersecting queryable, in declaration order (each gets
        ``payload``; one over ``max_payload_bytes`` of the answering bus gets an error
        reply, as a handler that raises does). ``timeout`` bounds the wait for a queryable
        with ``workers``; the others run synchronously here."""
        key_expr, _params = keyexpr.split_selector(selector)
        self._check_open()
        with self.hub.lock:
            targets = [
                q for q in self.hub.queryables.values() if keyexpr.intersects(q.key_expr, key_expr)
            ]
        replies: list[Sample] = []
        for q in targets:
            if q.closed:
                continue
            cap = q.owner.max_payload_bytes
            if payload is not None and cap is not None and len(payload) > cap:
                text = f"query payload of {len(payload)} bytes over {cap}"
                logger.warning("queryable %r: %s", q.key_expr, text)
                if with_errors:
                    replies.append(Sample(key_expr, text.encode(), error=True))
                continue
            try:
                if q.service is not None:
                    body, att = q.service(payload or b"", attachment)
                    replies.append(Sample(q.key_expr, body, attachment=att))
                    continue
                answer = q.answer(key_expr, payload or b"", timeout)
            except Exception as err:
                logger.exception("query handler for %r failed on %r", q.key_expr, key_expr)
                if with_errors:
                    replies.append(
                        Sample(key_expr, f"{type(err).__name__}: {err}".encode(), error=True)
                    )
                continue
            for sample in answer:
                # Zenoh refuses replies outside the query (without ReplyKeyExpr.ANY).
                if keyexpr.intersects(sample.key, key_expr):
                    replies.append(sample)
                else:
                    logger.error(
                        "queryable %r replied on %r, which does not intersect query %r",
                        q.key_expr,
                        sample.key,
                        key_expr,
                    )
        return replies

    # -- liveliness ------------------------------------------------------------------------

    def liveliness_token(self, key: str) -> Closeable:
        keyexpr.validate(key)
        token = _Token(self, key)
        with self._lock:
            self._check_open()
            self._decls[token.id] = token
        with self.hub.lock:
            count = self.hub.tokens.get(key, 0)
            self.hub.tokens[key] = count + 1
            notify = self._push_locked(key, True) if count == 0 else []
        for w in notify:
            w.drain()
        return token

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Closeable:
        keyexpr.validate(key_expr)
        watcher = _Watcher(self, key_expr, callback)
        with self._lock:
            self._check_open()
            self._decls[watcher.id] = watcher
        with self.hub.lock:
            self.hub.watchers[watcher.id] = watcher
            for key in sorted(self.hub.tokens):
                if keyexpr.intersects(key_expr, key):
                    watcher.push(key, True)
        watcher.drain()
        return watcher

    # -- closing ---------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            decls = list(self._decls.values())
        # Stop our own callbacks first, then withdraw our tokens (others see them go).
        decls.sort(key=lambda d: isinstance(d, _Token))
        for d in decls:
            self._undeclare(d)

    def __enter__(self) -> InMemoryBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("bus is closed")

    def _declare(self, decl: _Subscriber | _Queryable | _Publisher) -> None:
        with self._lock:
            self._check_open()
            self._decls[decl.id] = decl
        with self.hub.lock:
            if isinstance(decl, _Subscriber):
                self.hub.subscribers[decl.id] = decl
            elif isinstance(decl, _Publisher):
                self.hub.publishers[decl.id] = decl
            else:
                self.hub.queryables[decl.id] = decl

    def _push_locked(self, key: str, alive: bool) -> list[_Watcher]:
        """Queue a liveliness event on every matching watcher; call with the hub lock held."""
        out = []
        for w in self.hub.watchers.values():
            if not w.closed and keyexpr.intersects(w.key_expr, key):
                w.push(key, alive)
                out.append(w)
        return out

    def _undeclare(self, decl: _Decl) -> None:
        with self._lock:
            if decl.closed:
                return
            decl.closed = True
            self._decls.pop(decl.id, None)
        notify: list[_Watcher] = []
        with self.hub.lock:
            if isinstance(decl, _Subscriber):
                self.hub.subscribers.pop(decl.id, None)
            elif isinstance(decl, _Publisher):
                self.hub.publishers.pop(decl.id, None)
            elif isinstance(decl, _Queryable):
                self.hub.queryables.pop(decl.id, None)
                if decl.pool is not None:
                    decl.pool.shutdown()
            elif isinstance(decl, _Watcher):
                self.hub.watchers.pop(decl.id, None)
            elif isinstance(decl, _Token):
                count = self.hub.tokens.get(decl.key_expr, 0) - 1
                if count > 0:
                    self.hub.tokens[decl.key_expr] = count
                else:
                    self.hub.tokens.pop(decl.key_expr, None)
                    notify = self._push_locked(decl.key_expr, False)
        for w in notify:
            w.drain()
