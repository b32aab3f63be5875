"""Who may write through the viewer, and which web pages may open its websocket.

Two independent checks, both server-side:

* **Origin** (every connection, token or not). A browser sends the ``Origin`` of the page
  that opens a websocket; a page on another site that opens ``ws://<viewer>`` (cross-site
  websocket hijacking) carries its own. :func:`guard_origins` closes a connection whose
  ``Origin`` is not in the allow-list (:func:`default_origins`: the viewer's own
  ``http://host:port`` and the loopback names for it) before viser sends it the scene or
  reads a single message from it. A client outside a browser can send any ``Origin``;
  against those the token is the gate.
* **The API token** (:class:`ViewerAuth`; only when one is configured). Each websocket
  connection starts read-only. The viewer's panel shows that connection alone a field
  for the token (a per-client GUI element, never broadcast); a constant-time match
  unlocks that connection's write controls. Every write handler checks the calling
  connection server-side, so a hand-made message that presses a button the connection
  cannot see does nothing. A reload or a new tab is a new connection and signs in again.
  Guesses are limited (:class:`SignInLimits`): per connection, per client address (with
  a doubling backoff) and for the whole viewer; a guess beyond a limit is refused without
  comparing it with the token, and the warnings it makes are rate-limited.

Viser has no public hook into its websocket handshake; :func:`guard_origins` is the one
place that reaches into its internals (and fails at start-up, closed, if they change).
"""

from __future__ import annotations

import hmac
import logging
import socket
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("beaconloc.viewer")

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "[::1]")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
MAX_FAILED_UNLOCKS = 5
"""Wrong tokens one connection may try; then it must reconnect (and is logged)."""
ORIGIN_REFUSED_CODE = 1008
"""The websocket close code of a refused Origin (policy violation)."""


@dataclass(frozen=True)
class SignInLimits:
    """How many wrong tokens the viewer takes, across connections.

    ``per_address``: misses one client address may make before each further guess waits
    a backoff (``backoff_s``, doubling per miss, at most ``max_backoff_s``), forgotten
    after ``forget_s`` without a miss; ``global_misses`` per ``global_window_s``: misses
    from every address together, beyond which every guess waits for the window to move
    (it limits a guesser with many addresses; an operator locked out meanwhile still has
    the REST API, whose token checks are not limited here); ``addresses``: the client
    addresses remembered at most (the oldest forgotten first).
    """

    per_address: int = 5
    backoff_s: float = 1.0
    max_backoff_s: float = 300.0
    forget_s: float = 3600.0
    global_misses: int = 30
    global_window_s: float = 60.0
    addresses: int = 4096


@dataclass(frozen=True)
class SignIn:
    """The outcome of one guess: ``ok``; ``limited`` (refused without a comparison) and
    ``retry_after_s`` (how long until a guess is compared again)."""

    ok: bool
    limited: bool = False
    retry_after_s: float = 0.0


class _Misses:
    __slots__ = ("count", "last")

    def __init__(self) -> None:
        self.count = 0
        self.last = 0.0


class ViewerAuth:
    """Which viewer connections (viser client ids) may write.

    ``token`` None: the viewer is open, every connection may write (as the REST API is
    without a token). Otherwise a connection may write once :meth:`unlock` matched the
    token for it. Thread-safe (GUI callbacks run on viser's thread pool).
    """

    def __init__(
        self,
        token: str | None = None,
        limits: SignInLimits | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._token = token.encode() if token else None  # "" is no token, never a password
        self.limits = limits or SignInLimits()
        self.clock = clock
        self._unlocked: set[int] = set()
        self._failures: dict[int, int] = {}
        self._address: dict[int, str] = {}
        self._by_address: OrderedDict[str, _Misses] = OrderedDict()
        self._global: list[float] = []  # when the misses of the global window were made
        self._lock = threading.Lock()
        self.compared = 0
        """Guesses compared with the token."""
        self.refused = 0
        """Guesses refused by a limit, never compared."""

    @property
    def required(self) -> bool:
        """True when writes need a signed-in connection."""
        return self._token is not None

    def allows(self, client_id: int | None) -> bool:
        """May connection ``client_id`` write? (None: no connection, e.g. a test's
        synthetic event: only when no token is configured.)"""
        if self._token is None:
            return True
        if client_id is None:
            return False
        with self._lock:
            return client_id in self._unlocked

    def unlock(self, client_id: int, attempt: str) -> bool:
        """Whether ``attempt`` signed connection ``client_id`` in (see :meth:`sign_in`)."""
        return self.sign_in(client_id, attempt).ok

    def remember_address(self, client_id: int, address: str) -> None:
        """The client address (IP) of connection ``client_id``, for the per-address limit
        (a connection without one counts as address ``"?"``)."""
        with self._lock:
            self._address[client_id] = address

    def sign_in(self, client_id: int, attempt: str) -> SignIn:
        """Compare ``attempt`` with the token in constant time; on a match ``client_id``
        may write. Refused without a comparison (``limited``) after
        :data:`MAX_FAILED_UNLOCKS` misses of the connection, during its address's backoff,
        or while the whole viewer is over its misses per window (:class:`SignInLimits`)."""
        if self._token is None:
            return SignIn(True)
        lim = self.limits
        with self._lock:
            now = self.clock()
            wait = self._wait(client_id, now)
            if wait is not None:
                self.refused += 1
                return SignIn(False, limited=True, retry_after_s=wait)
            self.compared += 1
        ok = hmac.compare_digest(attempt.encode(), self._token)
        with self._lock:
            address = self._address.get(client_id, "?")
            if ok:
                self._unlocked.add(client_id)
                self._failures.pop(client_id, None)
                self._by_address.pop(address, None)
                return SignIn(True)
            self._failures[client_id] = self._failures.get(client_id, 0) + 1
            misses = self._by_address.pop(address, None) or _Misses()
            misses.count += 1
            misses.last = now
            self._by_address[address] = misses  # the most recent last
            while len(self._by_address) > lim.addresses:
                self._by_address.popitem(last=False)
            self._global.append(now)
            return SignIn(False, retry_after_s=self._wait(client_id, now) or 0.0)

    def _wait(self, client_id: int, now: float) -> float | None:
        """Seconds before a guess of ``client_id`` is compared (None: now). Under the lock."""
        lim = self.limits
        if self._failures.get(client_id, 0) >= MAX_FAILED_UNLOCKS:
            return float("inf")  # this connection is done: reconnect
        cut = now - lim.global_window_s
        self._global = [t for t in self._global if t > cut]
        waits = []
        if len(self._global) >= lim.global_misses:
            waits.append(self._global[-lim.global_misses] + lim.global_window_s - now)
        misses = self._by_address.get(self._address.get(client_id, "?"))
        if misses is not None and now - misses.last > lim.forget_s:
            misses.count = 0
        if misses is not None and misses.count >= lim.per_address:
            backoff = min(lim.backoff_s * 2 ** (misses.count - lim.per_address), lim.max_backoff_s)
            waits.append(misses.last + backoff - now)
        wait = max(waits, default=0.0)
        return wait if wait > 0 else None

    def lock(self, client_id: int) -> None:
        """Back to read-only (sign out)."""
        with self._lock:
            self._unlocked.discard(client_id)

    def forget(self, client_id: int) -> None:
        """The connection closed: drop what is known about it."""
        with self._lock:
            self._unlocked.discard(client_id)
            self._failures.pop(client_id, None)
            self._address.pop(client_id, None)


def default_origins(host: str, port: int) -> tuple[str, ...]:
    """The Origins a browser sends for pages of the viewer itself at ``host:port``: the
    host as configured and the loopback names; for a wildcard bind (``0.0.0.0``) the
    machine's host names too. Behind a proxy or a remapped port, configure the Origins
    (``viewer_origins``) instead."""
    hosts: list[str] = []
    if host in WILDCARD_HOSTS:
        hosts += [socket.gethostname(), socket.getfqdn()]
    elif ":" in host and not host.startswith("["):
        hosts.append(f"[{host}]")  # an IPv6 literal
    else:
        hosts.append(host)
    hosts += LOOPBACK_HOSTS
    seen: dict[str, None] = {}
    for h in hosts:
        if h:
            seen[f"http://{h.lower()}:{port}"] = None
    return tuple(seen)


def normalize_origin(origin: str) -> str:
    """Origins compare as the browser writes them: scheme://host[:port], lower case,
    no trailing slash."""
    return origin.strip().rstrip("/").lower()


def origin_checker(allowed: Iterable[str]) -> Callable[[str | None], bool]:
    """A predicate: is a handshake's Origin (None: absent or repeated) in ``allowed``?
    An absent Origin is refused too: browsers always send one, and a client outside a
    browser can send an allowed one."""
    wanted = frozenset(normalize_origin(o) for o in allowed)

    def check(origin: str | None) -> bool:
        return origin is not None and normalize_origin(origin) in wanted

    return check


class OriginRefused(Exception):
    """Raised inside viser's connection handler to stop it before it serves a
    connection whose Origin was refused (never seen outside :func:`guard_origins`)."""


class _DropOriginRefused(logging.Filter):
    """websockets logs an exception out of a connection handler as an error with a
    traceback; a refused Origin is logged once, by :func:`guard_origins`, instead."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info
        return not (exc and exc[0] is OriginRefused)


_FILTER = _DropOriginRefused()


def guard_origins(
    server: Any,
    allowed: Callable[[str | None], bool],
    on_address: Callable[[int, str], None] | None = None,
) -> None:
    """Refuse every websocket of viser ``server`` (a started :class:`viser.ViserServer`)
    whose handshake ``Origin`` fails ``allowed``: close it (code 1008) before viser
    sends it anything or reads anything from it. ``on_address(client_id, ip)`` hears
    the client address of each connection let in (the sign-in limits' key).

    How, in viser 1.1 (the only function here that touches its internals): its
    ``WebsockServer`` runs its connect hooks (``on_client_connect`` of
    ``viser.infra.WebsockServer``) after the websocket handshake and before it starts
    the tasks that send the scene and read the client's messages; the raw websockets
    connection of each client, with the handshake request, sits in
    ``_live_connections``. A refused connection is closed there and the hook raises,
    which ends viser's handler before those tasks exist, so even messages the client
    sent right after the handshake are never read (closing alone would not do: a
    closed websockets connection still hands out the frames it had buffered).
    Connections that arrived before the hook are closed (browsers reconnect).

    Raises RuntimeError (the viewer does not start) if viser's internals changed.
    """
    ws = getattr(server, "_websock_server", None)
    live = getattr(ws, "_live_connections", None)
    states = getattr(ws, "_client_state_from_id", None)
    if ws is None or not isinstance(live, dict) or not isinstance(states, dict):
        raise RuntimeError(
            "viser's internals changed (no _websock_server._live_connections): the "
            "viewer cannot check the websocket Origin; update web/auth.py guard_origins"
        )

    async def check(conn: Any) -> None:
        connection = live[conn.client_id]
        values = connection.request.headers.get_all("Origin")
        origin = values[0] if len(values) == 1 else None
        if allowed(origin):
            if on_address is not None:
                remote = getattr(connection, "remote_address", None)
                on_address(conn.client_id, str(remote[0]) if remote else "?")
            return
        state = states.pop(conn.client_id, None)
        live.pop(conn.client_id, None)
        if state is not None:
            state.message_buffer.set_done()
        remote = getattr(connection, "remote_address", None)
        log.warning("viewer: refused a websocket from %s with Origin %r", remote, origin)
        await connection.close(ORIGIN_REFUSED_CODE, "origin not allowed")
        raise OriginRefused(origin)

    ws_log = logging.getLogger("websockets.server")
    if _FILTER not in ws_log.filters:
        ws_log.addFilter(_FILTER)
    ws.on_client_connect(check)
    ws.disconnect_all_clients()
