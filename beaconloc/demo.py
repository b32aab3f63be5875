"""``beaconloc demo``: the whole stack on this machine, in one command.

Starts a Zenoh router, the localization server and three simulated robots as separate
processes; creates the paper world's map and registers its beacons through the REST API
(the same calls a user makes); prints the addresses; Ctrl-C stops every process.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
from pathlib import Path

from beaconloc.http_client import http

MAP_ID = "paper-world"


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether a server can listen on ``host:port`` now: nothing listens there.

    The probe binds with ``SO_REUSEADDR``, as uvicorn and zenoh do, so the TIME_WAIT
    sockets that the connections of a just-stopped demo leave behind (for up to a minute)
    do not count as "in use"; a listener does.
    """
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _name(p: subprocess.Popen[bytes]) -> str:
    args = p.args
    return " ".join(str(a) for a in args) if isinstance(args, list | tuple) else str(args)


def wait_ready(base: str, procs: list[subprocess.Popen[bytes]], timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{_name(p)} exited with {p.returncode}")
        try:
            status, _ = http("GET", f"{base}/readyz", timeout=1.0)
            if status == 200:
                return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the server at {base} was not ready within {timeout:.0f} s")


def register_world(api: str, n_landmarks: int, n_beacons: int) -> tuple[int, int]:
    """Create the paper world's map and beacons through REST (idempotent)."""
    from clients.sim.config import SimConfig
    from clients.sim.world import landmark_layout

    cfg = SimConfig(n_landmarks=n_landmarks, n_beacons=n_beacons)
    lm = landmark_layout(cfg)
    landmarks = [
        {"id": int(i), "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
        for i, p in zip(lm.ids, lm.xyz, strict=True)
    ]
    status, body = http(
        "POST",
        f"{api}/maps",
        {"id": MAP_ID, "name": "The paper's world", "room": list(cfg.room), "landmarks": landmarks},
    )
    if status not in (201, 409):
        raise RuntimeError(f"creating the map failed: {status} {body}")
    return len(landmarks), register_beacons(api, MAP_ID, n_beacons)


def register_beacons(api: str, map_id: str, n_beacons: int) -> int:
    """Register the paper world's first ``n_beacons`` beacons on ``map_id`` through REST
    (idempotent); returns how many."""
    from clients.sim.config import SimConfig
    from clients.sim.world import beacon_layout

    b = beacon_layout(SimConfig(n_beacons=n_beacons))
    for bid, xy, r, kind in zip(b.ids, b.xy, b.radius, b.kind, strict=True):
        beacon = {"id": bid, "x": float(xy[0]), "y": float(xy[1]), "radius": float(r), "kind": kind}
        status, body = http("POST", f"{api}/maps/{map_id}/beacons", beacon)
        if status not in (201, 409):
            raise RuntimeError(f"registering beacon {bid} failed: {status} {body}")
    return len(b.ids)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--port", type=int, default=8080, help="REST API port")
    p.add_argument("--router-port", type=int, default=7447, help="Zenoh router TCP port")
    p.add_argument("--viewer-port", type=int, default=8081, help="3D web viewer port")
    p.add_argument("--robots", type=int, default=3, help="simulated robots")
    p.add_argument("--data", type=Path, default=Path("data/demo"), help="folder of the SQLite file")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.add_argument("--rate", type=float, default=1.0, help="robots' real-time multiplier")


def run(args: argparse.Namespace) -> int:
    ports = (
        (args.port, "--port"),
        (args.router_port, "--router-port"),
        (args.viewer_port, "--viewer-port"),
    )
    for port, what in ports:
        if not port_free(port):
            print(f"error: port {port} ({what}) is in use; pick another", file=sys.stderr)
            return 2
    args.data.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{args.router_port}"
    base = f"http://127.0.0.1:{args.port}"
    api = f"{base}/api/v1"
    env = {
        **os.environ,
        "BEACONLOC_ZENOH_CONNECT": endpoint,
        "BEACONLOC_HTTP_PORT": str(args.port),
        "BEACONLOC_VIEWER_PORT": str(args.viewer_port),
        "BEACONLOC_DB_PATH": str(args.data / "beaconloc.db"),
        "BEACONLOC_DB_URL": "",  # the demo's own SQLite file, not a database the shell names
        "BEACONLOC_DEFAULT_MAP": MAP_ID,
    }
    py = [sys.executable, "-m", "beaconloc"]
    procs: list[subprocess.Popen[bytes]] = []
    try:
        procs.append(subprocess.Popen([*py, "router", "--listen", endpoint], env=env))
        procs.append(subprocess.Popen([*py, "server"], env=env))
        wait_ready(base, procs)
        n_lm, n_b = register_world(api, 20, 6)
        procs.append(
            subprocess.Popen(
                [
                    *py,
                    "robots",
                    "--count",
                    str(args.robots),
                    "--connect",
                    endpoint,
                    "--rate",
                    str(args.rate),
                    "--routes",
                    "demo",
                ],
                env=env,
            )
        )
        print(
            "\nBeaconLoc demo is running:\n"
            f"  viewer     http://127.0.0.1:{args.viewer_port}   (live 3D view, in a browser)\n"
            f"  REST API   {api}   (OpenAPI docs: {base}/docs)\n"
            f"  Zenoh      {endpoint}\n"
            f"  map        {MAP_ID}: {n_lm} landmarks, {n_b} beacons (registered through REST)\n"
            f"  robots     r1..r{args.robots}\n\n"
            "Try:\n"
            f"  curl {api}/robots/r1/pose\n"
            f"  curl -X POST {api}/maps/{MAP_ID}/beacons -H 'content-type: application/json' \\\n"
            '       -d \'{"id": "b-new", "x": 8.0, "y": 6.0, "radius": 1.0, "kind": "ir"}\'\n'
            "Ctrl-C stops everything.\n",
            flush=True,
        )
        end = None if args.duration is None else time.monotonic() + args.duration
        while end is None or time.monotonic() < end:
            for p in procs:
                if p.poll() is not None:
                    print(f"error: {_name(p)} exited with {p.returncode}", file=sys.stderr)
                    return 1
            time.sleep(0.5)
        return 0
    except KeyboardInterrupt:
        return 0
    except RuntimeError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        stop_all(procs)


def stop_all(procs: list[subprocess.Popen[bytes]], timeout: float = 10.0) -> None:
    """SIGINT every process (robots first, router last), then kill what is left."""
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    end = time.monotonic() + timeout
    for p in reversed(procs):
        try:
            p.wait(timeout=max(0.1, end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
