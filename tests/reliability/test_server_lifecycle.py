"""The server process's life on its database: one owner per SQLite file (a second server
refuses to start; a ``kill -9`` of the first frees the file at once), and SIGTERM during
a big write stops the server with exit code 0 (after closing in order, or at the 4 s
deadline when a request's thread is still busy) and the write whole or absent, never
half-written.

Real processes over loopback: a router, ``python -m beaconloc server`` on a temporary file.
"""

from __future__ import annotations

import http.client
import json
import signal
import threading
import time
from pathlib import Path

import pytest

from beaconloc.http_client import http as call
from beaconloc.runner import SHUTDOWN_DEADLINE_S
from beaconloc.stack import LocalStack, free_port
from tests.support import wait_for

pytestmark = pytest.mark.slow

N_LANDMARKS = 100_000


def _db(stack: LocalStack) -> Path:
    return stack.tmp / "beaconloc.db"


def test_a_second_server_on_the_same_database_refuses_to_start(stack: LocalStack) -> None:
    stack.extra_env["BEACONLOC_VIEWER"] = "false"
    stack.start_router()
    stack.start_server()
    first = stack.procs["server"]
    second = stack.start("second", "server", "--port", str(free_port()))
    assert second.wait(timeout=60) == 1, stack.log("second")
    refusal = stack.log("second")
    assert f"{_db(stack)} is in use by another BeaconLoc server" in refusal, refusal
    assert f"pid={first.pid}" in refusal, refusal
    assert "Traceback" not in refusal, refusal
    assert first.poll() is None and call("GET", f"{stack.base}/readyz")[0] == 200

    first.send_signal(signal.SIGKILL)  # the kernel drops the lock with the process
    first.wait(timeout=30)
    stack.procs.pop("server")
    stack.start_server()  # on the same file, at once: no stale lock to clean up
    status, maps = call("GET", f"{stack.api}/maps")
    assert status == 200 and maps["total"] == 0, maps


def _wal_size(stack: LocalStack) -> int:
    wal = Path(f"{_db(stack)}-wal")
    return wal.stat().st_size if wal.exists() else 0


def test_sigterm_during_a_big_import_stops_cleanly_and_leaves_it_whole_or_absent(
    stack: LocalStack,
) -> None:
    stack.extra_env["BEACONLOC_VIEWER"] = "false"
    stack.start_router()
    stack.start_server()
    body = json.dumps(
        {
            "format": "beaconloc.map/1",
            "id": "big",
            "name": "a big map",
            "landmarks": [
                {"id": i, "x": float(i % 300), "y": float(i // 300)} for i in range(N_LANDMARKS)
            ],
        }
    ).encode()
    wal_before = _wal_size(stack)
    outcome: dict[str, object] = {}
    sent = threading.Event()

    def post() -> None:
        conn = http.client.HTTPConnection("127.0.0.1", stack.http_port, timeout=120)
        try:
            conn.request("POST", "/api/v1/maps/import", body, {"content-type": "application/json"})
            sent.set()
            outcome["status"] = conn.getresponse().status
        except OSError as err:  # the server went away first: not acknowledged
            outcome["error"] = repr(err)
        finally:
            sent.set()
            conn.close()

    poster = threading.Thread(target=post)
    poster.start()
    assert sent.wait(timeout=120)
    # The store is writing once its WAL grows (100k rows spill SQLite's page
    # cache); SIGTERM then lands mid-write. A write already done is fine too.
    wait_for(
        lambda: _wal_size(stack) > wal_before + (256 << 10) or "status" in outcome,
        120.0,
        "the import's write to start",
    )
    server = stack.procs["server"]
    t0 = time.monotonic()
    server.send_signal(signal.SIGTERM)
    code = server.wait(timeout=120)
    elapsed = time.monotonic() - t0
    poster.join(timeout=120)
    log = stack.log("server")
    print(f"SIGTERM mid-import: exit {code} after {elapsed:.2f} s; client saw {outcome}")
    print("\n".join(log.splitlines()[-6:]))
    assert code == 0, log
    # The only traceback allowed is uvicorn's note of a request it cancelled after the
    # grace period (say, while streaming the 100k-landmark reply).
    cancelled = log.count("CancelledError: Task cancelled, timeout graceful shutdown exceeded")
    assert log.count("Traceback") == cancelled, log
    closed = "stopped: viewer, bus, workers and store closed" in log
    forced = f"SIGTERM: still stopping after {SHUTDOWN_DEADLINE_S:.1f} s; exiting now" in log
    assert closed or forced, log
    print("closed in order" if closed else "exited at the deadline")
    stack.procs.pop("server")

    stack.start_server()  # restart on the same file: the owner lock was released
    status, got = call("GET", f"{stack.api}/maps/big", timeout=120)
    if outcome.get("status") == 201:
        assert status == 200, got  # acknowledged: present
    assert status in (200, 404), got
    print(f"after the restart: map {'present' if status == 200 else 'absent'}")
    if status == 200:
        assert len(got["landmarks"]) == N_LANDMARKS  # whole, never half-written
