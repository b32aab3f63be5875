"""The environment variables that servers, routers and clients share, read in one place.

The server reads its own settings through ``server.settings.Settings`` (pydantic, the
``BEACONLOC_`` prefix); the variables here are the ones a process without those settings
needs too (a robot client, the router, the ROS 2 type store), so this module is the one
reader of them for every process. It imports only the standard library, so clients may
import it (they never import the server's core).

A list value is JSON (``'["tcp/zenoh:7447", "tcp/b:7447"]'``) or comma-separated
(``tcp/zenoh:7447,tcp/b:7447``): :func:`split_list`, which ``Settings`` uses for its
lists as well, so the server and its clients read the same text the same way.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from .zenoh_config import TLS_ENV, TlsFiles

CONNECT_ENV: Final = "BEACONLOC_ZENOH_CONNECT"
"""Router endpoints to connect to (a list: JSON or comma-separated)."""
LISTEN_ENV: Final = "BEACONLOC_ZENOH_LISTEN"
"""Endpoints the router listens on (a list: JSON or comma-separated)."""
MSGS_DIR_ENV: Final = "BEACONLOC_MSGS_DIR"
"""Where the ``beaconloc_msgs/msg`` files are read from (overrides the repository's)."""

NAMES: Final = (CONNECT_ENV, LISTEN_ENV, MSGS_DIR_ENV, *TLS_ENV)
"""Every variable this module reads."""


def split_list(text: str) -> list[str]:
    """The items of a list-valued variable: a JSON array of strings (text starting with
    ``[``), as written; else comma-separated, items stripped and blanks dropped.
    ValueError for a JSON array that is malformed or holds anything but strings."""
    text = text.strip()
    if text.startswith("["):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"not a JSON list: {text!r} ({err})") from err
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"not a JSON list of strings: {text!r}")
        return value
    return [v.strip() for v in text.split(",") if v.strip()]


@dataclass(frozen=True)
class ZenohEnv:
    """The Zenoh variables of one environment: ``connect`` and ``listen`` endpoints (empty:
    unset) and the TLS files (None: unset)."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    tls: TlsFiles | None = None


def zenoh_env(environ: Mapping[str, str] | None = None) -> ZenohEnv:
    """The Zenoh variables of ``environ`` (default: this process's environment).
    ValueError for a malformed list, or a TLS certificate without its key."""
    env = os.environ if environ is None else environ
    return ZenohEnv(
        connect=tuple(split_list(env.get(CONNECT_ENV, ""))),
        listen=tuple(split_list(env.get(LISTEN_ENV, ""))),
        tls=TlsFiles.from_env(env),
    )


def msgs_dir_override(environ: Mapping[str, str] | None = None) -> Path | None:
    """The directory ``BEACONLOC_MSGS_DIR`` names in ``environ`` (default: this process's
    environment), or None when unset or empty."""
    env = os.environ if environ is None else environ
    value = env.get(MSGS_DIR_ENV)
    return Path(value) if value else None


__all__ = [
    "CONNECT_ENV",
    "LISTEN_ENV",
    "MSGS_DIR_ENV",
    "NAMES",
    "ZenohEnv",
    "msgs_dir_override",
    "split_list",
    "zenoh_env",
]
