"""The :class:`~server.bus.base.Bus` on a real Zenoh (1.x) session.

Deployment: one Zenoh router (``beaconloc router`` or the ``eclipse/zenoh`` image) on
``tcp/<host>:7447``; every process opens a *client* session connected to it, with
multicast scouting off (see :func:`zenoh_config`).

Threads: zenoh-python runs the callbacks of each declaration on a dedicated Python thread
of its own ("pyo3-closure"), which is not a daemon thread, so an unclosed session would
keep the interpreter from exiting. Every :class:`ZenohBus` still open at interpreter
shutdown is therefore closed by a hook that runs *before* Python joins its threads.
User callbacks are wrapped: an exception is logged (logger ``beaconloc.bus``) and never
reaches zenoh's thread.

Semantics shared with :class:`~server.bus.memory.InMemoryBus`: invalid key expressions
raise ValueError before anything reaches zenoh; after :meth:`ZenohBus.close`, publishing
or declaring raises RuntimeError; an empty encoding string is sent as zenoh's default
(``zenoh/bytes``) and received back as ``""``; with ``max_payload_bytes`` set, a sample
over it is dropped by every subscription before its payload leaves zenoh's buffer (the
subscription's ``on_oversize(key, size)`` hears of it); one publisher's samples reach
the callbacks of every subscription in the order they were published (subscription
callbacks run on the receiving Zenoh thread, not on a thread per subscription).

One file over 500 lines on purpose: the one adapter from the ``Bus`` interface to zenoh
(sessions, subscriptions, queryables with their pools, liveliness), so that every use of
zenoh's API, and its threading rules, is in one place.
"""

from __future__ import annotations

import json
import logging
import threading
import weakref
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import zenoh
import zenoh.ext

from server.protocol.zenoh_config import (
    DEFAULT_CONNECT,
    MODES,
    ConfigItems,
    TlsFiles,
    session_config,
)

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

__all__ = [
    "DEFAULT_CONNECT",
    "MODES",
    "TlsFiles",
    "ZenohBus",
    "apply_config",
    "at_shutdown",
    "zenoh_config",
]

logger = logging.getLogger("beaconloc.bus")

_DEFAULT_ENCODING = str(zenoh.Encoding.ZENOH_BYTES)


def apply_config(items: ConfigItems) -> zenoh.Config:
    """A ``zenoh.Config`` with the ``(key, JSON value)`` pairs of ``items`` inserted."""
    cfg = zenoh.Config()
    for key, value in items:
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def zenoh_config(
    *,
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    wait_for_router: bool = True,
    tls: TlsFiles | None = None,
) -> zenoh.Config:
    """The zenoh configuration of :func:`server.protocol.zenoh_config.session_config`
    (the clients' too): explicit endpoints, multicast scouting off.

    Args:
        mode: "client" (the normal case: talk to the router at ``connect``), "peer" or
            "router".
        connect: endpoints to connect to; a client needs one.
        listen: endpoints to listen on.
        wait_for_router: in client mode, opening the session waits (forever) for the
            router instead of failing at once when it is not up yet.
        tls: the certificate files for ``tls/<host>:<port>`` endpoints (see
            ``deploy/zenoh/``).

    Returns:
        The configuration. ValueError for an unknown mode or a client without endpoints.
    """
    return apply_config(
        session_config(
            mode=mode, connect=connect, listen=listen, wait_for_router=wait_for_router, tls=tls
        )
    )


# -- shutdown hook ----------------------------------------------------------------------------

_shutdown_lock = threading.Lock()
_shutdown_callbacks: dict[int, Callable[[], None]] = {}
_shutdown_ids = iter(range(1, 1 << 62))


def _run_shutdown_callbacks() -> None:
    with _shutdown_lock:
        callbacks = list(_shutdown_callbacks.values())
        _shutdown_callbacks.clear()
    for cb in reversed(callbacks):
        try:
            cb()
        except Exception:  # pragma: no cover - best effort at exit
            logger.exception("shutdown hook failed")


def _install_shutdown_hook() -> None:
    # threading._register_atexit runs before the interpreter joins non-daemon threads
    # (the plain atexit module runs after, too late); fall back to atexit if it is gone.
    register = getattr(threading, "_register_atexit", None)
    if register is not None:
        try:
            register(_run_shutdown_callbacks)
            return
        except RuntimeError:  # interpreter already shutting down
            return
    import atexit

    atexit.register(_run_shutdown_callbacks)


_install_shutdown_hook()


def at_shutdown(callback: Callable[[], None]) -> Callable[[], None]:
    """Run ``callback`` at interpreter shutdown, before non-daemon threads are joined.
    Returns a function that cancels the registration."""
    with _shutdown_lock:
        ident = next(_shutdown_ids)
        _shutdown_callbacks[ident] = callback

    def cancel() -> None:
        with _shutdown_lock:
            _shutdown_callbacks.pop(ident, None)

    return cancel


# -- the bus ----------------------------------------------------------------------------------


def _encoding_str(encoding: zenoh.Encoding | None) -> str:
    if encoding is None:
        return ""
    text = str(encoding)
    return "" if text == _DEFAULT_ENCODING else text


def _to_sample(zs: zenoh.Sample) -> Sample:
    attachment = zs.attachment
    return Sample(
        str(zs.key_expr),
        zs.payload.to_bytes(),
        _encoding_str(zs.encoding),
        None if attachment is None else attachment.to_bytes(),
    )


class _Declaration:
    """A subscriber, queryable, liveliness token or watcher of a :class:`ZenohBus`."""

    def __init__(self, bus: ZenohBus, what: str, key_expr: str) -> None:
        self.bus = bus
        self.what = what
        self.key_expr = key_expr
        self.closed = False
        self.entity: Any = None  # the zenoh object with undeclare()
        self.pool: BoundedPool | None = None  # a queryable's workers

    def close(self) -> None:
        self.bus._undeclare(self)

    def __repr__(self) -> str:
        state = "closed" if self.closed else "open"
        return f"<{self.what} {self.key_expr!r} {state}>"


class _Publisher(_Declaration):
    """A declared publisher (:meth:`ZenohBus.declare_publisher`): zenoh-ext's advanced
    publisher when it has a cache, a plain one otherwise."""

    def put(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        if self.closed:
            raise RuntimeError(f"publisher {self.key_expr!r} is closed")
        try:
            self.entity.put(payload, attachment=attachment)
        except zenoh.ZError:
            self.bus._check_open()
            raise
        with self.bus._count_lock:
            self.bus._published += 1


_D = TypeVar("_D", bound=_Declaration)


class ZenohBus:
    """A :class:`~server.bus.base.Bus` on a zenoh session (which it owns and closes)."""

    def __init__(self, session: zenoh.Session, *, max_payload_bytes: int | None = None) -> None:
        self._session = session
        self.max_payload_bytes = max_payload_bytes
        """Samples larger than this are dropped by this bus's subscriptions before their
        payload is copied out of zenoh (None: no cap)."""
        self._oversize = 0
        self._lock = threading.Lock()
        self._count_lock = threading.Lock()
        self._closed = False
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._decls: set[_Declaration] = set()
        self._published = 0
        self._received = 0
        ref = weakref.ref(self)

        def close_at_exit() -> None:
            bus = ref()
            if bus is not None:
                bus.close()

        self._cancel_hook = at_shutdown(close_at_exit)

    @classmethod
    def open(
        cls,
        connect: Sequence[str] = DEFAULT_CONNECT,
        *,
        mode: str = "client",
        listen: Sequence[str] = (),
        wait_for_router: bool = True,
        tls: TlsFiles | None = None,
        max_payload_bytes: int | None = None,
    ) -> ZenohBus:
        """Open a session (see :func:`zenoh_config`); in client mode with
        ``wait_for_router`` this blocks until the router at ``connect`` is reachable.
        ``max_payload_bytes``: the subscriptions' payload cap (see :class:`ZenohBus`)."""
        cfg = zenoh_config(
            mode=mode, connect=connect, listen=listen, wait_for_router=wait_for_router, tls=tls
        )
        return cls(zenoh.open(cfg), max_payload_bytes=max_payload_bytes)

    @property
    def session(self) -> zenoh.Session:
        return self._session

    @property
    def zid(self) -> str:
        """This session's Zenoh id (hex), as rmw_zenoh's liveliness tokens carry it."""
        return str(self._session.info.zid())

    @property
    def published(self) -> int:
        """Samples published through this bus."""
        return self._published

    @property
    def received(self) -> int:
        """Samples delivered to this bus's subscribers."""
        return self._received

    @property
    def dropped_oversize(self) -> int:
        """Samples this bus's subscriptions dropped for their size."""
        return self._oversize

    @property
    def closed(self) -> bool:
        return self._closed

    # -- pub/sub ---------------------------------------------------------------------------

    def publish(
        self, key: str, payload: bytes, *, encoding: str = "", attachment: bytes | None = None
    ) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publisher(key)
        try:
            pub.put(payload, encoding=encoding or None, attachment=attachment)
        except zenoh.ZError:
            self._check_open()
            raise
        with self._count_lock:
            self._published += 1

    def _publisher(self, key: str) -> zenoh.Publisher:
        if not keyexpr.is_concrete(key):
            raise ValueError(f"cannot publish on {key!r}: the key must be concrete")
        with self._lock:
            self._check_open()
            pub = self._publishers.get(key)
            if pub is None:
                # BLOCK: over the router's TCP link, a burst is delayed rather than dropped.
                pub = self._session.declare_publisher(
                    key, congestion_control=zenoh.CongestionControl.BLOCK
                )
                self._publishers[key] = pub
            return pub

    def declare_publisher(self, key: str, options: PublisherOptions) -> _Publisher:
        """A publisher of ``key`` with ``options``. With a cache it is zenoh-ext's
        advanced publisher, as rmw_zenoh declares a TRANSIENT_LOCAL one: the cache answers
        the history queries of advanced subscribers (``subscribe(..., history=n)``), and
        its liveliness makes it found by those declared before it
        (``publisher_detection``)."""
        if not keyexpr.is_concrete(key):
            raise ValueError(f"cannot publish on {key!r}: the key must be concrete")
        decl = _Publisher(self, "publisher", key)
        cc = zenoh.CongestionControl
        congestion = cc.BLOCK if options.block else cc.DROP
        reliability = (
            zenoh.Reliability.RELIABLE if options.reliable else zenoh.Reliability.BEST_EFFORT
        )
        if options.cache <= 0:
            return self._declare(
                decl,
                lambda: self._session.declare_publisher(
                    key, congestion_control=congestion, reliability=reliability
                ),
            )
        # sequence numbers always (without them zenoh-ext wants the session's timestamping)
        miss = zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=options.heartbeat_s)
        return self._declare(
            decl,
            lambda: zenoh.ext.declare_advanced_publisher(
                self._session,
                key,
                congestion_control=congestion,
                reliability=reliability,
                cache=zenoh.ext.CacheConfig(options.cache),
                sample_miss_detection=miss,
                publisher_detection=True,
            ),
        )

    def subscribe(
        self,
        key_expr: str,
        callback: Callable[[Sample], None],
        *,
        on_oversize: OversizeHandler | None = None,
        history: int = 0,
    ) -> Closeable:
        """See :meth:`Bus.subscribe <server.bus.base.Bus.subscribe>`. With ``history``,
        zenoh-ext's advanced subscriber, as rmw_zenoh declares a TRANSIENT_LOCAL
        subscription: it queries the caches of the matching advanced publishers (those
        declared later too: ``detect_late_publishers``) for their latest samples."""
        keyexpr.validate(key_expr)
        decl = _Declaration(self, "subscriber", key_expr)
        cap = self.max_payload_bytes

        def on_sample(zs: zenoh.Sample) -> None:
            if decl.closed:
                return
            try:
                if zs.kind != zenoh.SampleKind.PUT:
                    return  # deletions are not part of this bus
                if cap is not None and (size := len(zs.payload)) > cap:
                    # Dropped before to_bytes(): the payload is never copied into Python.
                    with self._count_lock:
                        self._oversize += 1
                    if on_oversize is not None:
                        on_oversize(str(zs.key_expr), size)
                    return
                sample = _to_sample(zs)
                with self._count_lock:
                    self._received += 1
                callback(sample)
            except Exception:
                logger.exception("subscriber callback for %r failed", key_expr)

        # indirect=False: the callback runs on the Zenoh thread that received the sample.
        # zenoh-python's default gives each subscription a Python thread of its own, and
        # then one publisher's samples on two subscriptions (a robot's beacons, then its
        # next odometry) reach their callbacks in either order. The callbacks on this bus
        # are short (the service bridge queues the payload; the viewer decodes a small
        # message into its history), so the network thread is not held up.
        handler = zenoh.handlers.Callback(on_sample, indirect=False)
        if history > 0:
            return self._declare(
                decl,
                lambda: zenoh.ext.declare_advanced_subscriber(
                    self._session,
                    key_expr,
                    handler,
                    history=zenoh.ext.HistoryConfig(
                        detect_late_publishers=True, max_samples=history
                    ),
                    recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                    subscriber_detection=True,
                ),
            )
        return self._declare(decl, lambda: self._session.declare_subscriber(key_expr, handler))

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
        """A queryable whose ``handler`` gets the query's key expression and payload
        (``b""``: none); a payload over ``max_payload_bytes`` gets an error reply, uncopied.
        With ``workers`` (see :meth:`Bus.queryable_with_payload
        <server.bus.base.Bus.queryable_with_payload>`) zenoh's callback hands the query to
        a :class:`~server.bus.base.BoundedPool` thread, which replies and then drops the
        query (zenoh-python 1.x lets a ``Query`` be kept and answered from any thread; the
        querier's reply stream ends when it is dropped)."""
        keyexpr.validate(key_expr)
        decl = _Declaration(self, "queryable", key_expr)
        cap = self.max_payload_bytes
        pool = BoundedPool(workers, backlog, name="zenoh-query") if workers else None
        decl.pool = pool

        def send(query: zenoh.Query, asked: str, replies: list[Sample]) -> None:
            for sample in replies:
                try:
                    query.reply(sample.key, sample.payload, encoding=sample.encoding or None)
                except Exception:
                    logger.exception("queryable %r could not reply on %r", key_expr, sample.key)

        def answer(query: zenoh.Query, asked: str, payload: bytes) -> None:
            # The query must be dropped (finalized) promptly, or the querier waits for its
            # timeout: ``with query`` does that, whatever happens inside.
            try:
                with query:
                    if decl.closed:
                        return
                    try:
                        replies = handler(asked, payload)
                    except Exception as err:
                        logger.exception("query handler for %r failed on %r", key_expr, asked)
                        query.reply_err(f"{type(err).__name__}: {err}".encode())
                        return
                    send(query, asked, replies)
            except Exception:
                logger.exception("queryable %r failed", key_expr)

        def on_query(query: zenoh.Query) -> None:
            try:
                if decl.closed:
                    query.drop()
                    return
                asked = str(query.key_expr)
                zp = query.payload
                if cap is not None and zp is not None and len(zp) > cap:
                    with query:
                        query.reply_err(f"query payload of {len(zp)} bytes over {cap}".encode())
                    return
                payload = b"" if zp is None else zp.to_bytes()
                if pool is None:
                    answer(query, asked, payload)
                    return
                if pool.submit(lambda: answer(query, asked, payload)) is None:
                    with query:
                        if busy is None:
                            query.reply_err(f"queryable {key_expr!r} is busy".encode())
                        else:
                            send(query, asked, busy(asked, payload))
            except Exception:
                logger.exception("queryable %r failed", key_expr)

        return self._declare(decl, lambda: self._session.declare_queryable(key_expr, on_query))

    def service(
        self, key: str, handler: ServiceHandler, *, pool: BoundedPool | None = None
    ) -> Closeable:
        """See :meth:`Bus.service <server.bus.base.Bus.service>`: the query is kept and
        answered from ``pool``'s thread (or at once on zenoh's), then dropped."""
        if not keyexpr.is_concrete(key):
            raise ValueError(f"a service key must be concrete, not {key!r}")
        decl = _Declaration(self, "queryable", key)
        cap = self.max_payload_bytes

        def answer(query: zenoh.Query, payload: bytes, attachment: bytes | None) -> None:
            try:
                with query:
                    if decl.closed:
                        return
                    try:
                        body, att = handler(payload, attachment)
                    except Exception as err:
                        query.reply_err(f"{type(err).__name__}: {err}".encode())
                        return
                    query.reply(key, body, attachment=att)
            except Exception:
                logger.exception("service %r failed", key)

        def on_query(query: zenoh.Query) -> None:
            try:
                zp, za = query.payload, query.attachment
                if decl.closed or (cap is not None and zp is not None and len(zp) > cap):
                    with query:
                        query.reply_err(b"request refused: closed or over the payload cap")
                    return
                payload = b"" if zp is None else zp.to_bytes()
                att = None if za is None else za.to_bytes()
                if pool is None:
                    answer(query, payload, att)
                elif pool.submit(lambda: answer(query, payload, att)) is None:
                    with query:
                        query.reply_err(f"service {key!r} is busy".encode())
            except Exception:
                logger.exception("service %r failed", key)

        return self._declare(decl, lambda: self._session.declare_queryable(key, on_query))

    def get(
        self,
        selector: str,
        *,
        timeout: float = 2.0,
        payload: bytes | None = None,
        with_errors: bool = False,
        attachment: bytes | None = None,
    ) -> list[Sample]:
        """Ask every intersecting queryable (``QueryTarget.ALL``, no consolidation: two
        queryables answering on one key give two samples), sending ``payload`` if given.
        Returns as soon as all have answered, or at ``timeout`` with what has arrived.
        Error replies are logged, and returned as ``error=True`` samples (key: the
        selector's key expression) with ``with_errors``."""
        key_expr, _params = keyexpr.split_selector(selector)
        self._check_open()
        try:
            replies = self._session.get(
                selector,
                target=zenoh.QueryTarget.ALL,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=timeout,
                payload=payload,
                attachment=attachment,
            )
        except zenoh.ZError:
            self._check_open()
            raise
        out: list[Sample] = []
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                out.append(_to_sample(ok))
            elif reply.err is not None:
                text = reply.err.payload.to_bytes()
                logger.warning("query %r: error reply %r", selector, text[:200])
                if with_errors:
                    out.append(
                        Sample(key_expr, text, _encoding_str(reply.err.encoding), error=True)
                    )
        return out

    # -- liveliness ------------------------------------------------------------------------

    def liveliness_token(self, key: str) -> Closeable:
        keyexpr.validate(key)
        decl = _Declaration(self, "liveliness token", key)
        return self._declare(decl, lambda: self._session.liveliness().declare_token(key))

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Closeable:
        """Call ``callback(key, alive)`` for the tokens alive now and as they come and go.
        Watch tokens of *other* sessions (robots and servers each declare their own): Zenoh
        may deliver a token declared on this very session twice, locally and back through
        the router."""
        keyexpr.validate(key_expr)
        decl = _Declaration(self, "liveliness watcher", key_expr)

        def on_change(zs: zenoh.Sample) -> None:
            if decl.closed:
                return
            try:
                callback(str(zs.key_expr), zs.kind == zenoh.SampleKind.PUT)
            except Exception:
                logger.exception("liveliness callback for %r failed", key_expr)

        return self._declare(
            decl,
            lambda: self._session.liveliness().declare_subscriber(
                key_expr, on_change, history=True
            ),
        )

    # -- closing ---------------------------------------------------------------------------

    def close(self) -> None:
        """Undeclare publishers, subscribers, queryables, watchers and tokens, then close
        the session. Idempotent; safe from any thread, including a callback's."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            decls = sorted(self._decls, key=lambda d: d.what == "liveliness token")
            self._decls.clear()
            publishers = list(self._publishers.values())
            self._publishers.clear()
        self._cancel_hook()
        for decl in decls:
            decl.closed = True
            _undeclare_quietly(decl.entity, decl)
            if decl.pool is not None:
                decl.pool.shutdown()
        for pub in publishers:
            _undeclare_quietly(pub, "publisher")
        try:
            self._session.close()
        except Exception:
            logger.exception("closing the zenoh session failed")

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- internals -------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("bus is closed")

    def _declare(self, decl: _D, make: Callable[[], Any]) -> _D:
        # Declare outside the lock: zenoh may run callbacks (a watcher's history) before
        # returning, and those may call back into this bus.
        self._check_open()
        try:
            entity = make()
        except zenoh.ZError:
            self._check_open()
            raise
        with self._lock:
            closed = self._closed
            if not closed:
                decl.entity = entity
                self._decls.add(decl)
        if closed:  # close() ran meanwhile: do not leak the declaration
            decl.closed = True
            _undeclare_quietly(entity, decl)
            self._check_open()
        return decl

    def _undeclare(self, decl: _Declaration) -> None:
        with self._lock:
            if decl.closed:
                return
            decl.closed = True
            self._decls.discard(decl)
        _undeclare_quietly(decl.entity, decl)
        if decl.pool is not None:
            decl.pool.shutdown()


def _undeclare_quietly(entity: Any, what: object) -> None:
    if entity is None:
        return
    try:
        entity.undeclare()
    except Exception:
        logger.debug("undeclaring %r failed", what, exc_info=True)
