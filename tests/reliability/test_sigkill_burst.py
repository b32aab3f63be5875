"""SIGKILL during a burst of beacon writes: a real server process on a real database (a
SQLite file, or a PostgreSQL database through BEACONLOC_DB_URL), many concurrent
authenticated REST writes (creates and updates), the server killed mid-burst, restarted on
the same database: every write that got a 2xx is there. The server ran at DEBUG level; its
token (and the database URL's password) must not be in its log."""

from __future__ import annotations

import http.client
import json
import signal
import threading

import pytest

from beaconloc.stack import LocalStack
from tests.support import CLUSTER_KEY

pytestmark = pytest.mark.slow

TOKEN = "burst-token-5d1e0c9b77a4"
MAP = "burst"
THREADS = 8
KILL_AFTER = 300
"""Acknowledged writes before the kill."""


def _request(conn: http.client.HTTPConnection, method: str, path: str, body: object) -> int:
    conn.request(
        method,
        path,
        body=json.dumps(body),
        headers={"content-type": "application/json", "authorization": f"Bearer {TOKEN}"},
    )
    resp = conn.getresponse()
    resp.read()
    return resp.status


@pytest.mark.parametrize("backend", ["sqlite", "postgres"])
def test_every_acknowledged_write_survives_a_sigkill(
    stack: LocalStack, backend: str, request: pytest.FixtureRequest
) -> None:
    stack.extra_env.update(
        {"BEACONLOC_API_TOKEN": TOKEN, "BEACONLOC_LOG_LEVEL": "DEBUG", "BEACONLOC_VIEWER": "false"}
    )
    if backend == "postgres":  # the URL takes precedence over the SQLite path
        url = request.getfixturevalue("pg_server").new_database()
        stack.extra_env["BEACONLOC_DB_URL"] = url.replace("beaconloc@", "beaconloc:pw-in-url@")
        stack.extra_env["BEACONLOC_CLUSTER_KEY"] = CLUSTER_KEY  # required on PostgreSQL
    stack.start_router()  # /readyz waits for the bus
    stack.start_server()
    conn = http.client.HTTPConnection("127.0.0.1", stack.http_port, timeout=60)
    assert _request(conn, "POST", "/api/v1/maps", {"id": MAP, "room": [0, 0, 20, 20]}) == 201
    conn.close()

    lock = threading.Lock()
    created: set[str] = set()  # acknowledged creates
    acked_x: dict[str, float] = {}  # the last acknowledged x of each beacon
    tried_after: dict[str, list[float]] = {}  # x values sent after the last ack (in flight)
    acked = threading.Semaphore(0)
    stop = threading.Event()
    failures: list[str] = []

    def writer(w: int) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", stack.http_port, timeout=60)
        i = 0
        mine: list[str] = []
        while not stop.is_set():
            try:
                if mine and i % 3 == 2:  # an update of one of its beacons
                    bid = mine[i % len(mine)]
                    x = float(i % 19) + 0.5
                    with lock:
                        tried_after.setdefault(bid, []).append(x)
                    status = _request(conn, "PATCH", f"/api/v1/maps/{MAP}/beacons/{bid}", {"x": x})
                    if status == 200:
                        with lock:
                            acked_x[bid] = x
                            tried_after[bid] = []
                    else:
                        failures.append(f"PATCH {bid}: {status}")
                else:
                    bid = f"w{w}-{i}"
                    body = {"id": bid, "x": 1.0, "y": float(w), "radius": 0.5, "kind": "ir"}
                    status = _request(conn, "POST", f"/api/v1/maps/{MAP}/beacons", body)
                    if status == 201:
                        mine.append(bid)
                        with lock:
                            created.add(bid)
                            acked_x[bid] = 1.0
                    else:
                        failures.append(f"POST {bid}: {status}")
                if status in (200, 201):
                    acked.release()
            except (OSError, http.client.HTTPException):
                return  # the server is gone
            i += 1

    threads = [threading.Thread(target=writer, args=(w,), daemon=True) for w in range(THREADS)]
    for t in threads:
        t.start()
    for _ in range(KILL_AFTER):
        assert acked.acquire(timeout=60), f"writes stalled: {stack.log('server')}"
    stack.stop("server", sig=signal.SIGKILL)  # mid-burst: writers are still sending
    stop.set()
    for t in threads:
        t.join(timeout=15)
    assert not failures, failures[:5]
    with lock:
        n_created, n_acked = len(created), len(acked_x)
    assert n_created >= KILL_AFTER // 2

    stack.start_server()  # the same database
    conn = http.client.HTTPConnection("127.0.0.1", stack.http_port, timeout=60)
    conn.request("GET", f"/api/v1/maps/{MAP}/beacons?limit=10000")
    resp = conn.getresponse()
    assert resp.status == 200
    present = {b["id"]: b for b in json.loads(resp.read())["items"]}
    missing = created - set(present)
    assert not missing, f"{len(missing)} acknowledged beacons lost: {sorted(missing)[:10]}"
    for bid, x in acked_x.items():
        got = present[bid]["x"]
        assert got == x or got in tried_after.get(bid, []), (bid, got, x, tried_after.get(bid))
    extra = set(present) - created  # creates in flight at the kill may or may not be there
    print(
        f"{n_created} acknowledged creates and {n_acked} beacons with acknowledged values, "
        f"all present after SIGKILL; {len(extra)} in-flight create(s) also committed"
    )
    log = (stack.tmp / "server.log").read_text(errors="replace")
    assert "DEBUG" in log or "INFO" in log
    assert TOKEN not in log
    assert CLUSTER_KEY not in log
    assert "pw-in-url" not in log
    if backend == "postgres":
        assert not (stack.tmp / "beaconloc.db").exists()  # the SQLite default was not used
