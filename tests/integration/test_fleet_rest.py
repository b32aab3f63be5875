"""Any instance answers any robot REST call: two real shard processes on a real Zenoh
router, robots from a real simulator process. Reads on the non-owner come from the
owner's pose reports; commands POSTed to the non-owner run on the owner (over a Zenoh
query) and its refusals come back unchanged; a forged command sent straight on the bus
is refused by the owner's checks."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from beaconloc.http_client import http
from beaconloc.stack import LocalStack
from server.bus.base import Sample
from server.bus.forward import FleetCommand, command_key, decode_reply, encode_command
from server.bus.zenoh_bus import ZenohBus
from server.protocol.messages import PoseReport, decode
from tests.integration.fleet import KEYS, FleetRecorder, TwoShards
from tests.support import WAIT_S, wait_for

pytestmark = pytest.mark.slow


def test_any_instance_answers_any_robot_call(stack: LocalStack) -> None:
    fleet = TwoShards(stack, 4)
    fleet.start()
    a, b = fleet.names
    rid = fleet.owned_by(a)[0]
    bus = ZenohBus.open(connect=[stack.endpoint])
    rec = FleetRecorder(bus)
    reports = Reports(bus)
    try:

        def logs() -> str:
            return "\n".join(f"{n}: {stack.log(n)}" for n in (*fleet.names, "robots"))

        def pose_on(name: str) -> dict | None:
            status, body = http("GET", f"{fleet.api(name)}/robots/{rid}/pose")
            return body if status == 200 else None

        # (a) The non-owner answers the owner's pose, from its bus pose report.
        wait_for(
            lambda: len(rec.of(rid)) >= 20 and (p := pose_on(b)) is not None and p["shard"] == a,
            3 * WAIT_S,
            lambda: f"{rid}'s pose on {b}: {logs()}",
            every=0.2,
        )
        got = pose_on(b)
        assert got is not None and got["shard"] == a and got["epoch"] > 0
        status, traj = http(
            "GET", f"{fleet.api(a)}/robots/{rid}/trajectory?since={got['t']}&limit=100000"
        )
        assert status == 200 and traj["points"], traj
        t, x, y, theta = traj["points"][0]
        assert (t, x, y, theta) == (got["t"], got["x"], got["y"], got["theta"])
        # The same trajectory read through the non-owner (forwarded to the owner).
        status, via_b = http("GET", f"{fleet.api(b)}/robots/{rid}/trajectory?since={got['t']}")
        assert status == 200 and via_b["points"][0] == traj["points"][0]
        status, listed = http("GET", f"{fleet.api(b)}/robots")
        shards = {item["robot_id"]: item["shard"] for item in listed["items"]}
        assert shards == {r: (a if r in fleet.owned_by(a) else b) for r in fleet.robots}

        # (b) A relocalize POSTed to the non-owner takes effect on the owner: its filter
        # tracks the robot (a small spread), and the first report after a global
        # relocalize shows particles thrown over the room (or a beacon's scope): a
        # spread of about 0.5 m or more, health "lost", before the filter re-converges.
        wait_for(
            lambda: all(
                r.position_std < 0.25 and r.health == "tracking" for r in reports.of(rid)[-5:]
            ),
            3 * WAIT_S,
            lambda: f"{rid} tracked by {a}: {logs()}",
            every=0.2,
        )
        n_before = len(reports.of(rid))
        status, body = http("POST", f"{fleet.api(b)}/robots/{rid}/relocalize", {"mode": "global"})
        assert status == 202 and body == {"status": "relocalizing", "mode": "global"}, body
        wait_for(
            lambda: any(
                r.shard == a and (r.position_std > 0.4 or r.health != "tracking")
                for r in reports.of(rid)[n_before:]
            ),
            WAIT_S,
            lambda: f"{rid} spread out by the relocalize: {logs()}",
        )

        # (c) An invalid command forwarded gets the owner's 422 with its message.
        far = {"mode": "circle", "circle": {"x": 900.0, "y": 900.0, "radius": 1.0}}
        s_b, forwarded = http("POST", f"{fleet.api(b)}/robots/{rid}/relocalize", far)
        s_a, direct = http("POST", f"{fleet.api(a)}/robots/{rid}/relocalize", far)
        assert s_b == s_a == 422 and forwarded == direct, (forwarded, direct)
        assert "circle" in forwarded["detail"]

        # (d) A robot nobody has seen: 404 on both, the non-owner naming its owner.
        ghost = next(f"ghost{i}" for i in range(100) if f"ghost{i}" not in fleet.robots)
        for name in fleet.names:
            status, body = http("GET", f"{fleet.api(name)}/robots/{ghost}/pose")
            assert status == 404, (name, body)
        status, body = http("POST", f"{fleet.api(b)}/robots/{ghost}/relocalize", {"mode": "global"})
        assert status == 404 and ghost in body["detail"], body

        # A forged command straight on the bus, absurd values: the owner refuses it (it is
        # not signed with the cluster key; the values' own refusal, 422, is
        # tests/test_fleet_forward.py's).
        cov = [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]]
        absurd = {"mode": "pose", "pose": [1e12, -1e12, 0.0], "cov": cov}
        forged = FleetCommand(
            robot_id=rid,
            op="relocalize",
            body=json.dumps(absurd).encode(),
            deadline=time.time() + 30,
        )
        replies = bus.get(command_key(KEYS, "default", a), payload=encode_command(forged))
        assert len(replies) == 1
        reply, who = decode_reply(replies[0].payload)
        assert reply.status == 401 and who == a and "unsigned" in reply.body["detail"], reply
        replies = bus.get(command_key(KEYS, "default", a), payload=b"\x81\xa1v\x07")
        reply, _ = decode_reply(replies[0].payload)
        assert reply.status == 422 and "forwarded command" in reply.body["detail"], reply
        metrics = http_text(f"http://127.0.0.1:{fleet.ports[a]}/metrics")
        assert "beaconloc_forwarded_commands_rejected 2" in metrics
        assert "beaconloc_map_events_" in metrics  # the runner serves both sets of counters
        # The robot is still localized by its owner, nowhere near the forged pose.
        n_now = len(rec.of(rid))
        wait_for(lambda: len(rec.of(rid)) > n_now + 2, WAIT_S, "poses after the forgery")
        assert all(p.shard == a and np.all(np.abs(p.xy) < 1e3) for p in rec.of(rid)[n_now:])
    finally:
        reports.close()
        rec.close()
        bus.close()


class Reports:
    """Every pose report on ``bus``, whole, by robot (close it before the bus)."""

    def __init__(self, bus: ZenohBus) -> None:
        self._lock = threading.Lock()
        self._by_robot: dict[str, list[PoseReport]] = {}
        self._sub = bus.subscribe(KEYS.all_robots("pose"), self._on)

    def _on(self, sample: Sample) -> None:
        report = decode(PoseReport, sample.payload)
        with self._lock:
            self._by_robot.setdefault(report.robot_id, []).append(report)

    def of(self, robot_id: str) -> list[PoseReport]:
        with self._lock:
            return list(self._by_robot.get(robot_id, ()))

    def close(self) -> None:
        self._sub.close()


def http_text(url: str) -> str:
    import urllib.request

    with urllib.request.urlopen(url, timeout=5.0) as resp:
        return str(resp.read().decode())


def measure(n: int = 200) -> None:  # pragma: no cover - a manual tool
    """Median latency of robot REST calls on the owner and on the non-owner (forwarded
    or read from the bus), one stack, interleaved (``python -m
    tests.integration.test_fleet_rest [N]``)."""
    import statistics
    import tempfile
    import time
    from pathlib import Path

    with tempfile.TemporaryDirectory() as tmp:
        stack = LocalStack(Path(tmp))
        fleet = TwoShards(stack, 4)
        try:
            fleet.start()
            a, b = fleet.names
            rid = fleet.owned_by(a)[0]
            wait_for(
                lambda: http("GET", f"{fleet.api(b)}/robots/{rid}/pose")[0] == 200,
                3 * WAIT_S,
                "a pose on the non-owner",
            )
            calls = {
                "GET pose": ("GET", f"/robots/{rid}/pose", None),
                "GET trajectory?limit=100": ("GET", f"/robots/{rid}/trajectory?limit=100", None),
                "POST relocalize (circle)": (
                    "POST",
                    f"/robots/{rid}/relocalize",
                    {"mode": "circle", "circle": {"x": 5.0, "y": 4.0, "radius": 50.0}},
                ),
            }
            for what, (method, path, body) in calls.items():
                ms: dict[str, list[float]] = {a: [], b: []}
                for _ in range(n):
                    for name in (a, b):
                        t0 = time.perf_counter()
                        status, _ = http(method, fleet.api(name) + path, body)
                        ms[name].append((time.perf_counter() - t0) * 1e3)
                        assert status in (200, 202), (what, name, status)
                owner_ms, other_ms = statistics.median(ms[a]), statistics.median(ms[b])
                print(
                    f"{what}: owner {owner_ms:.2f} ms, non-owner {other_ms:.2f} ms "
                    f"(x{other_ms / owner_ms:.2f}), median of {n}",
                    flush=True,
                )
        finally:
            stack.close()


if __name__ == "__main__":  # pragma: no cover
    import sys

    measure(int(sys.argv[1]) if len(sys.argv) > 1 else 200)
