"""``beaconloc router``: a Zenoh router in-process, the local stand-in for the
``eclipse/zenoh`` docker image (``docker run -p 7447:7447 eclipse/zenoh``).

Clients (the server, robots, simulators, viewers) open client sessions connected to it
(``tcp/<host>:7447``) with multicast scouting off; see :func:`server.bus.zenoh_bus.zenoh_config`.

``--config FILE`` takes zenohd's own option instead: the router runs on that configuration
file as it is (its mode must be ``router``), e.g. deploy/zenoh/router.json5. That makes this
the stand-in image for ``eclipse/zenoh`` in the compose stack (deploy/images/zenoh/), with
the arguments docker-compose.yml gives zenohd.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from types import FrameType
from typing import Any

import zenoh

from server.protocol.env import LISTEN_ENV, zenoh_env

from .zenoh_bus import at_shutdown, zenoh_config

__all__ = [
    "DEFAULT_LISTEN",
    "ENV_LISTEN",
    "add_arguments",
    "config_file",
    "listen_endpoints",
    "run",
    "run_router",
]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
ENV_LISTEN = LISTEN_ENV
"""Endpoints (JSON or comma-separated), used when ``--listen`` is not given."""


def run_router(
    listen: Sequence[str],
    *,
    stop: threading.Event | None = None,
    on_open: Callable[[list[str]], None] | None = None,
    config: zenoh.Config | None = None,
) -> None:
    """Run a zenoh router listening on ``listen`` until ``stop`` is set, SIGINT or SIGTERM
    arrives (signals only when called on the main thread), or the interpreter shuts down.

    ``config`` (from :func:`config_file`) replaces the configuration made from ``listen``,
    which then only names its endpoints. ``on_open(endpoints)`` is called once the router is
    listening. Raises ``zenoh.ZError`` when it cannot listen (e.g. the port is taken).
    """
    endpoints = list(listen)
    if not endpoints:
        raise ValueError("the router needs at least one listen endpoint")
    if config is None:
        config = zenoh_config(mode="router", listen=endpoints)
    stop = stop if stop is not None else threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():

        def on_signal(_signum: int, _frame: FrameType | None) -> None:
            stop.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    cancel_hook = at_shutdown(stop.set)  # lets a router thread end when the program exits
    try:
        session = zenoh.open(config)
        try:
            if on_open is not None:
                on_open(endpoints)
            while not stop.wait(0.2):
                pass
        finally:
            session.close()
    finally:
        cancel_hook()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def config_file(path: str) -> tuple[zenoh.Config, list[str]]:
    """A zenohd configuration file (JSON5) and its listen endpoints; ValueError for a file
    zenoh rejects, one whose mode is not ``router`` or one that listens nowhere."""
    try:
        config = zenoh.Config.from_file(path)
    except zenoh.ZError as err:
        raise ValueError(f"{path}: {err}") from err
    mode = json.loads(config.get_json("mode"))
    if mode != "router":
        raise ValueError(f"{path}: mode {mode!r}, not 'router'")
    endpoints = json.loads(config.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):  # per-mode endpoints: {"router": [...], ...}
        endpoints = endpoints.get("router", [])
    if not endpoints:
        raise ValueError(f"{path}: no listen endpoints")
    return config, [str(e) for e in endpoints]


def listen_endpoints(cli: Sequence[str] | None) -> list[str]:
    """``--listen`` values, else :data:`ENV_LISTEN` (JSON or comma-separated), else the
    default."""
    if cli:
        return list(cli)
    return list(zenoh_env().listen) or [DEFAULT_LISTEN]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=(
            f"zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default "
            f"${ENV_LISTEN} (JSON or comma-separated) or {DEFAULT_LISTEN})"
        ),
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="a zenohd configuration file (JSON5) to run on as it is, as `zenohd --config`",
    )


def run(args: argparse.Namespace) -> int:
    config = None
    if args.config:
        if args.listen:
            print("beaconloc router: --config and --listen exclude each other", file=sys.stderr)
            return 2
        try:
            config, endpoints = config_file(args.config)
        except ValueError as err:
            print(f"beaconloc router: {err}", file=sys.stderr)
            return 2
    else:
        endpoints = listen_endpoints(args.listen)

    def announce(eps: list[str]) -> None:
        print(f"zenoh router listening on {', '.join(eps)}", flush=True)

    try:
        run_router(endpoints, on_open=announce, config=config)
    except zenoh.ZError as err:
        print(f"beaconloc router: cannot listen on {', '.join(endpoints)}: {err}", file=sys.stderr)
        return 1
    return 0
