"""The Zenoh session configuration of every BeaconLoc process, as plain data.

:func:`session_config` returns the ``(key, value)`` pairs of a Zenoh configuration
(JSON values, for ``zenoh.Config.insert_json5(key, json.dumps(value))``); the server's
bus (``server.bus.zenoh_bus``) and the clients (``clients.transport``) each apply them to
a ``zenoh.Config``, so both sides connect the same way. This module does not import
zenoh.

Every session has explicit endpoints and multicast scouting off. A client (or peer)
also has gossip scouting off, so it never connects to anything it was not told of, and
retries a lost router 0.2 s apart, backing off to 1 s. TLS links name their PEM files
(:class:`TlsFiles`): from the server's settings, or from the ``BEACONLOC_ZENOH_TLS_*``
environment variables (:meth:`TlsFiles.from_env`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

MODES = ("client", "peer", "router")
DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
RETRY_PERIOD_INIT_MS = 200
RETRY_PERIOD_MAX_MS = 1000
"""While waiting for (or after losing) the router, reconnect attempts start 0.2 s apart
and back off (×2) to 1 s."""

TLS_ENV = {
    "BEACONLOC_ZENOH_TLS_ROOT_CA": "root_ca",
    "BEACONLOC_ZENOH_TLS_CERT": "cert",
    "BEACONLOC_ZENOH_TLS_KEY": "key",
}
"""Environment variables naming the PEM files of a ``tls/...`` link (→ the
:class:`TlsFiles` field): the CA that signed the router's certificate, and this
client's certificate and key under mutual TLS."""

ConfigItems = list[tuple[str, object]]
"""Zenoh configuration keys (``"connect/endpoints"``) and their JSON values."""


@dataclass(frozen=True)
class TlsFiles:
    """PEM files of a client's TLS link to the router: ``root_ca`` verifies the router's
    certificate; ``cert`` and ``key`` (both or neither) identify this client under mutual
    TLS, where the router's access control can tell clients apart by certificate name."""

    root_ca: str | None = None
    cert: str | None = None
    key: str | None = None

    def __post_init__(self) -> None:
        if (self.cert is None) != (self.key is None):
            raise ValueError("TLS: a client certificate needs its key, and a key its certificate")

    @classmethod
    def from_env(cls, environ: Mapping[str, str]) -> TlsFiles | None:
        """The files the ``BEACONLOC_ZENOH_TLS_*`` variables of ``environ`` name (empty
        ones count as unset); None when none is set. ValueError for a certificate
        without its key, or a key without its certificate."""
        given = {field: environ.get(env) or None for env, field in TLS_ENV.items()}
        if not any(given.values()):
            return None
        return cls(**given)

    def config_items(self) -> ConfigItems:
        base = "transport/link/tls/"
        out: ConfigItems = []
        if self.root_ca is not None:
            out.append((base + "root_ca_certificate", self.root_ca))
        if self.cert is not None and self.key is not None:
            out += [
                (base + "connect_certificate", self.cert),
                (base + "connect_private_key", self.key),
                (base + "enable_mtls", True),  # else Zenoh does not send the certificate
            ]
        return out


def session_config(
    *,
    mode: str = "client",
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    wait_for_router: bool = True,
    tls: TlsFiles | None = None,
) -> ConfigItems:
    """The configuration of a Zenoh session, as ``(key, JSON value)`` pairs.

    Args:
        mode: "client" (the normal case: talk to the router at ``connect``), "peer" or
            "router".
        connect: endpoints to connect to (``tcp/<host>:7447``); blanks are dropped. A
            client needs one.
        listen: endpoints to listen on (a router's).
        wait_for_router: in client mode, opening the session waits (forever) for the
            router instead of failing at once when it is not up yet.
        tls: the certificate files for ``tls/<host>:<port>`` endpoints.

    Returns:
        The pairs, in the order to insert them. ValueError for an unknown mode or a
        client without an endpoint.
    """
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} must be one of {MODES}")
    endpoints = [str(e).strip() for e in connect if str(e).strip()]
    if mode == "client" and not endpoints:
        raise ValueError(
            "a zenoh client needs at least one connect endpoint (e.g. tcp/127.0.0.1:7447)"
        )
    items: ConfigItems = [
        ("mode", mode),
        ("scouting/multicast/enabled", False),
    ]
    if mode != "router":  # a router's gossip tells its peers of each other: left on
        items.append(("scouting/gossip/enabled", False))
    items += [
        ("connect/endpoints", endpoints),
        ("listen/endpoints", [str(e).strip() for e in listen if str(e).strip()]),
    ]
    if mode == "client" and wait_for_router:
        items += [("connect/timeout_ms", -1), ("connect/exit_on_failure", False)]
    if mode == "client":  # after losing the router, try again soon
        retry = {
            "period_init_ms": RETRY_PERIOD_INIT_MS,
            "period_max_ms": RETRY_PERIOD_MAX_MS,
            "period_increase_factor": 2,
        }
        items.append(("connect/retry", retry))
    if tls is not None:
        items += tls.config_items()
    return items
