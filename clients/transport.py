"""The clients' small Zenoh runtime: sessions, publishers, signals and a fixed-rate ticker.

Deliberately separate from ``server.bus`` (the simulated world shares no code with the
estimator it tests); only the wire contract of ``server.protocol`` is common.

Sessions are Zenoh *clients* of a router at explicit endpoints (``tcp/127.0.0.1:7447``
...), with multicast scouting off. Zenoh runs callbacks on its own threads: hand data to
the main loop through a :class:`queue.Queue` or a lock. Close every session (a session
left open can keep the process from exiting).
"""

from __future__ import annotations

import argparse
import json
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from types import FrameType
from typing import Any

import zenoh

from server.protocol import zenoh_config
from server.protocol.env import CONNECT_ENV, zenoh_env
from server.protocol.keys import DEFAULT_PREFIX, Keys
from server.protocol.messages import Message, encode, encoding_of

DEFAULT_CONNECT = zenoh_config.DEFAULT_CONNECT[0]


class SessionAborted(RuntimeError):
    """:func:`open_session` gave up waiting for the router because ``stop`` was set."""


def client_config(connect: Sequence[str], *, wait: bool = True) -> zenoh.Config:
    """The Zenoh configuration of a client session to the routers at ``connect``: the
    server's own (:func:`server.protocol.zenoh_config.session_config`), with the TLS
    files of the ``BEACONLOC_ZENOH_TLS_*`` environment variables.

    With ``wait`` the session keeps trying to connect until a router answers
    (``connect/timeout_ms: -1``); without it, opening fails at once if none is reachable.
    ValueError without an endpoint, or for a TLS certificate without its key.
    """
    items = zenoh_config.session_config(
        mode="client",
        connect=connect,
        wait_for_router=wait,
        tls=zenoh_env().tls,
    )
    config = zenoh.Config()
    for key, value in items:
        config.insert_json5(key, json.dumps(value))
    return config


def open_session(
    connect: list[str], *, wait: bool = True, stop: threading.Event | None = None
) -> zenoh.Session:
    """Open a Zenoh client session to the routers at ``connect`` (e.g. ``tcp/host:7447``).

    With ``wait`` (the default) it blocks until a router is reachable; the wait is
    abandoned, raising :class:`SessionAborted`, as soon as ``stop`` is set (Zenoh's own
    wait cannot be interrupted, so it runs on a helper thread). Without ``wait`` it raises
    ``zenoh.ZError`` at once if no router answers. The caller must ``close()`` the session.
    """
    config = client_config(connect, wait=wait)
    if not wait:
        return zenoh.open(config)
    lock = threading.Lock()
    box: list[zenoh.Session] = []
    errors: list[BaseException] = []
    abandoned = threading.Event()
    done = threading.Event()

    def opener() -> None:
        try:
            session = zenoh.open(config)
        except BaseException as err:  # handed to the caller below
            errors.append(err)
            done.set()
            return
        with lock:
            if abandoned.is_set():
                session.close()
            else:
                box.append(session)
        done.set()

    thread = threading.Thread(target=opener, name="zenoh-open", daemon=True)
    thread.start()
    while not done.wait(0.05):
        if stop is not None and stop.is_set():
            with lock:
                if not box:
                    abandoned.set()
                    raise SessionAborted("stopped while waiting for the Zenoh router")
            break
    if errors:
        raise errors[0]
    return box[0]


class Publisher:
    """Publishes messages on concrete keys, declaring one Zenoh publisher per key on first
    use (with the message type's encoding, :func:`encoding_of`). Use from one thread.

    ``block`` (the default) makes a full transmission queue wait rather than drop: sensor
    streams should arrive whole and in order.
    """

    def __init__(self, session: zenoh.Session, *, block: bool = True) -> None:
        self._session = session
        self._congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
        self._publishers: dict[str, tuple[zenoh.Publisher, str]] = {}
        self.sent = 0

    def declare(self, key: str, message_type: type) -> zenoh.Publisher:
        """The Zenoh publisher of ``key`` for ``message_type`` (declared on first use)."""
        encoding = encoding_of(message_type)
        entry = self._publishers.get(key)
        if entry is None or entry[1] != encoding:
            if entry is not None:
                entry[0].undeclare()
            publisher = self._session.declare_publisher(
                key, encoding=encoding, congestion_control=self._congestion
            )
            entry = self._publishers[key] = (publisher, encoding)
        return entry[0]

    def put(self, key: str, message: Message) -> None:
        """Encode ``message`` (MessagePack) and publish it on ``key``."""
        self.declare(key, type(message)).put(encode(message))
        self.sent += 1

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare every publisher (not the session). Idempotent."""
        for publisher, _ in self._publishers.values():
            publisher.undeclare()
        self._publishers.clear()


def has_subscribers(publisher: zenoh.Publisher) -> bool:
    """Whether some subscriber matches ``publisher``'s key (as far as the router has told).

    (zenoh-python's stubs say ``matching_status`` is a bool; at run time it is a
    ``MatchingStatus`` with a ``matching`` field. Either works here.)
    """
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


def payload_bytes(sample: zenoh.Sample) -> bytes:
    """The payload of a received sample as bytes."""
    return bytes(sample.payload.to_bytes())


def close_quietly(*things: Any) -> None:
    """``undeclare()`` declarations and ``close()`` sessions, ignoring errors (shutdown)."""
    for thing in things:
        if thing is None:
            continue
        try:
            if hasattr(thing, "undeclare"):
                thing.undeclare()
            else:
                thing.close()
        except Exception:  # already closed, or the session went away first
            pass


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Set ``stop`` on SIGINT and SIGTERM while the block runs (main thread only: elsewhere
    signals cannot be handled, and this does nothing). Restores the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class Ticker:
    """A fixed-period schedule on the monotonic clock (``period`` in wall seconds).

    The first tick is due at once. :meth:`wait` sleeps until the next one is due. When the
    loop falls behind, missed ticks run back to back, but at most ``max_burst`` of them: if
    it is later than that the schedule restarts from now, and the ticks in between are
    dropped (:attr:`skipped`). :attr:`overruns` counts ticks that were already due when
    :meth:`wait` was called (the work of a tick took longer than a period).
    """

    def __init__(
        self, period: float, *, max_burst: int = 3, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not period > 0:
            raise ValueError(f"period must be > 0 s, got {period!r}")
        self.period = period
        self.max_burst = max_burst
        self._clock = clock
        self._due = clock()
        self._first = True
        self.overruns = 0
        self.skipped = 0

    def wait(self, stop: threading.Event) -> bool:
        """Wait for the next tick; False (at once) if ``stop`` is or becomes set."""
        if self._first:
            self._first = False
            return not stop.is_set()
        self._due += self.period
        now = self._clock()
        if now >= self._due:
            self.overruns += 1
            behind = int((now - self._due) / self.period + 1e-9)  # further ticks now due
            if behind >= self.max_burst:
                self.skipped += behind
                self._due = now
            return not stop.is_set()
        return not stop.wait(self._due - now)


def add_connect_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--connect`` (repeatable) and ``--prefix`` to ``parser``."""
    parser.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh router endpoint (repeatable; default ${CONNECT_ENV}, a JSON list or "
        "comma-separated, "
        f"or {DEFAULT_CONNECT})",
    )
    parser.add_argument(
        "--prefix", default=DEFAULT_PREFIX, help="key-expression prefix of the deployment"
    )


def connect_endpoints(values: Sequence[str] | None) -> list[str]:
    """The endpoints to connect to: ``values`` (each may be comma-separated), else the
    ``BEACONLOC_ZENOH_CONNECT`` environment variable (a JSON list or comma-separated, read
    as the server reads it: :func:`server.protocol.env.split_list`), else
    :data:`DEFAULT_CONNECT`."""
    if values:
        endpoints = [part.strip() for value in values for part in value.split(",")]
    else:
        endpoints = list(zenoh_env().connect)
    return [e for e in endpoints if e.strip()] or [DEFAULT_CONNECT]


def keys_from_args(args: argparse.Namespace) -> Keys:
    """The :class:`Keys` of ``--prefix`` (ValueError if invalid)."""
    return Keys(str(args.prefix))


__all__ = [
    "CONNECT_ENV",
    "DEFAULT_CONNECT",
    "Publisher",
    "SessionAborted",
    "Ticker",
    "add_connect_arguments",
    "client_config",
    "close_quietly",
    "connect_endpoints",
    "has_subscribers",
    "keys_from_args",
    "open_session",
    "payload_bytes",
    "stop_on_signals",
]
