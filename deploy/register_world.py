"""``python -m deploy.register_world``: the compose stack's one-shot ``setup`` service.

Waits until the server at ``--api`` is ready (``/readyz``), then creates the paper world's
map (its landmarks) and registers its beacons through the REST API, the same calls a user
makes. Idempotent: a map or beacon that already exists (409) is left as it is, so the
service can run again after a restart. Exit 0 when the world is registered, 1 when the
server never became ready or refused a call (the message says which), 2 on bad options.

A ``beaconloc`` subcommand would be the natural home of this; until the CLI has one, the
image runs this module (``entrypoint: ["python", "-m", "deploy.register_world"]``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from typing import Any

DEFAULT_MAP = "paper-world"
TOKEN_ENV = "BEACONLOC_API_TOKEN"
"""Bearer token sent with every call when set (a server started with an API token wants it)."""


class SetupError(RuntimeError):
    """The server was not ready in time, or refused a call."""


def http(
    method: str, url: str, body: Any = None, *, token: str | None = None, timeout: float = 5.0
) -> tuple[int, Any]:
    """One JSON request with the standard library; returns (status, decoded body)."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("content-type", "application/json")
    if token:
        req.add_header("authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            raw = resp.read()
            return int(resp.status), json.loads(raw) if raw else None
    except urllib.error.HTTPError as err:
        raw = err.read()
        try:
            return int(err.code), json.loads(raw) if raw else None
        except ValueError:
            return int(err.code), raw.decode(errors="replace")


def base_of(api: str) -> str:
    """``http://host:port`` of an API root such as ``http://host:port/api/v1``."""
    api = api.rstrip("/")
    return api[: -len("/api/v1")] if api.endswith("/api/v1") else api


def wait_ready(api: str, timeout: float) -> None:
    """Poll ``/readyz`` until it answers 200; SetupError after ``timeout`` s."""
    url = f"{base_of(api)}/readyz"
    end = time.monotonic() + timeout
    last = "no answer"
    while True:
        try:
            status, body = http("GET", url, timeout=2.0)
            if status == 200:
                return
            last = f"{status} {body}"
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError) as err:
            last = str(err)
        if time.monotonic() >= end:
            raise SetupError(f"the server at {url} was not ready within {timeout:g} s ({last})")
        time.sleep(0.5)


def register(
    api: str,
    *,
    map_id: str = DEFAULT_MAP,
    n_landmarks: int = 20,
    n_beacons: int = 6,
    token: str | None = None,
) -> tuple[int, int]:
    """Create map ``map_id`` with the paper world's landmarks and register its beacons
    (idempotent). Returns (landmarks, beacons) of the world."""
    from clients.sim.config import SimConfig
    from clients.sim.world import beacon_layout, landmark_layout

    cfg = SimConfig(n_landmarks=n_landmarks, n_beacons=n_beacons)
    lm = landmark_layout(cfg)
    landmarks = [
        {"id": int(i), "x": float(p[0]), "y": float(p[1]), "z": float(p[2])}
        for i, p in zip(lm.ids, lm.xyz, strict=True)
    ]
    api = api.rstrip("/")
    body = {
        "id": map_id,
        "name": "The paper's world",
        "room": list(cfg.room),
        "landmarks": landmarks,
    }
    status, reply = http("POST", f"{api}/maps", body, token=token)
    if status not in (201, 409):
        raise SetupError(f"POST {api}/maps ({map_id}) failed: {status} {reply}")
    b = beacon_layout(cfg)
    for bid, xy, r, kind in zip(b.ids, b.xy, b.radius, b.kind, strict=True):
        beacon = {"id": bid, "x": float(xy[0]), "y": float(xy[1]), "radius": float(r), "kind": kind}
        status, reply = http("POST", f"{api}/maps/{map_id}/beacons", beacon, token=token)
        if status not in (201, 409):
            raise SetupError(f"POST {api}/maps/{map_id}/beacons ({bid}) failed: {status} {reply}")
    return len(landmarks), len(b.ids)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m deploy.register_world",
        description="Register the paper world's map and beacons through the REST API.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--api", required=True, help="API root, e.g. http://server:8080/api/v1")
    p.add_argument("--map", default=DEFAULT_MAP, dest="map_id", help="id of the map to create")
    p.add_argument("--landmarks", type=int, default=20, help="landmarks of the world")
    p.add_argument("--beacons", type=int, default=6, help="beacons of the world")
    p.add_argument(
        "--wait", type=float, default=60.0, metavar="S", help="wait up to S s for /readyz"
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.landmarks < 0 or args.beacons < 0 or args.wait < 0:
        print("error: --landmarks, --beacons and --wait must be >= 0", file=sys.stderr)
        return 2
    token = os.environ.get(TOKEN_ENV) or None
    try:
        wait_ready(args.api, args.wait)
        n_lm, n_b = register(
            args.api,
            map_id=args.map_id,
            n_landmarks=args.landmarks,
            n_beacons=args.beacons,
            token=token,
        )
    except (SetupError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(
        f"registered map {args.map_id}: {n_lm} landmarks, {n_b} beacons at {args.api}", flush=True
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
