"""A hostile client on the cluster's bus, against real processes: a real router opened
from Python, two server instances of one cluster (with a cluster key unless a test says
otherwise) and six simulated robots; the attacker is a plain Zenoh session on the same
router, as anyone who can reach port 7447 would have.

1. a fake member (a liveliness token whose name out-ranks both shards for every robot);
2. forged pose reports (the owner's shard at epoch 2**63-1 from the future; another
   shard at 2**63-1);
3. a forwarded command overheard and replayed; forged replies to it;
4. a flood of map announcements.

Each test first shows the harm is real where it can (the same attack on a cluster that
declares its bus trusted and has no key: the old behaviour), then that the key defeats
it."""

from __future__ import annotations

import itertools
import re
import threading
import time
import urllib.request

import msgspec
import numpy as np
import pytest

from beaconloc.demo import MAP_ID, http
from beaconloc.stack import LocalStack
from server.bus.base import Sample
from server.bus.forward import (
    REPLAYED,
    REPLY_ENCODING,
    FleetCommand,
    FleetReply,
    command_key,
    decode_signed_reply,
    encode_command,
)
from server.bus.zenoh_bus import ZenohBus
from server.protocol.cluster_auth import ClusterKey
from server.protocol.map_events import MAP_CHANGED_ENCODING, MapChanged, encode_map_changed
from server.protocol.messages import PoseReport, encode, f64
from server.protocol.rendezvous import weight
from tests.integration.fleet import KEYS, FleetRecorder, TwoShards
from tests.support import WAIT_S, wait_for

pytestmark = pytest.mark.slow

CLUSTER = "default"
WRONG_KEY = ClusterKey("the-attackers-guess-at-a-key")


def metrics(fleet: TwoShards, name: str) -> dict[str, float]:
    """The ``beaconloc_*`` gauges and counters of server ``name`` (label-less ones)."""
    base = fleet.api(name).removesuffix("/api/v1")
    with urllib.request.urlopen(f"{base}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    out: dict[str, float] = {}
    for line in text.splitlines():
        m = re.fullmatch(r"beaconloc_([a-z_]+) ([-0-9.e+]+)", line)
        if m:
            out[m.group(1)] = float(m.group(2))
    return out


def rejected(fleet: TwoShards, name: str, reason: str, kind: str) -> int:
    base = fleet.api(name).removesuffix("/api/v1")
    with urllib.request.urlopen(f"{base}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    pat = rf'beaconloc_messages_rejected_total{{reason="{reason}",kind="{kind}"}} (\d+)'
    m = re.search(pat, text)
    return int(m.group(1)) if m else 0


def out_ranking_name(robots: list[str], members: tuple[str, ...]) -> str:
    """A member name that out-weighs every one of ``members`` for all ``robots`` (the
    attacker computes it offline: the hash is public)."""
    for i in itertools.count():
        name = f"evil{i}"
        if all(weight(r, name) > max(weight(r, m) for m in members) for r in robots):
            return name
    raise AssertionError("unreachable")


def logs(stack: LocalStack, fleet: TwoShards) -> str:
    return "\n".join(f"--- {n}:\n{stack.log(n)[-3000:]}" for n in fleet.names)


def started(stack: LocalStack, **kw: object) -> tuple[TwoShards, ZenohBus, FleetRecorder]:
    fleet = TwoShards(stack, 6, **kw)  # type: ignore[arg-type]
    fleet.start()
    bus = ZenohBus.open(connect=[stack.endpoint])
    rec = FleetRecorder(bus)
    wait_for(
        lambda: all(len(rec.of(r)) >= 10 for r in fleet.robots),
        3 * WAIT_S,
        lambda: f"10 poses per robot: {logs(stack, fleet)}",
        every=0.2,
    )
    return fleet, bus, rec


def every_robot_publishes(rec: FleetRecorder, robots: list[str], n: int, after: float) -> bool:
    return all(sum(p.received > after for p in rec.of(r)) >= n for r in robots)


# ---------------------------------------------------------------------- 1. a fake member
@pytest.mark.parametrize("keyed", [False, True], ids=["trusted_bus_no_key", "cluster_key"])
def test_a_fake_member_token_takes_no_robot_with_the_key(stack: LocalStack, keyed: bool) -> None:
    fleet, bus, rec = started(
        stack, **({} if keyed else {"cluster_key": None, "trusted_bus": True})
    )
    try:
        evil = out_ranking_name(fleet.robots, fleet.names)
        token = bus.liveliness_token(KEYS.cluster_member(CLUSTER, evil))
        try:
            if not keyed:  # the harm: the fake member is counted and owns every robot
                wait_for(
                    lambda: all(metrics(fleet, n)["cluster_members"] == 3 for n in fleet.names),
                    WAIT_S,
                    "the fake member counted",
                )
                mark = time.monotonic()
                seen = {r: len(rec.truths.get(r, {})) for r in fleet.robots}
                wait_for(  # the robots drive on (their truths keep coming) ...
                    lambda: all(len(rec.truths.get(r, {})) >= seen[r] + 10 for r in fleet.robots),
                    WAIT_S,
                    "10 more truths per robot",
                )
                # ... and not one of them is localized any more
                assert not any(p.received > mark for r in fleet.robots for p in rec.of(r))
                return
            # Challenged by both servers, refused, never counted ...
            wait_for(
                lambda: all(metrics(fleet, n)["cluster_members_refused"] >= 1 for n in fleet.names),
                WAIT_S,
                lambda: f"the challenges: {logs(stack, fleet)}",
            )
            mark = time.monotonic()
            # ... while every robot keeps being localized by its real owner.
            wait_for(
                lambda: every_robot_publishes(rec, fleet.robots, 20, mark),
                3 * WAIT_S,
                lambda: f"20 poses per robot with the fake token alive: {logs(stack, fleet)}",
                every=0.2,
            )
            for n in fleet.names:
                assert metrics(fleet, n)["cluster_members"] == 2
            assert {p.shard for r in fleet.robots for p in rec.of(r)} <= set(fleet.names)
            assert "did not prove the cluster key" in stack.log(fleet.names[0])
            for r in fleet.robots:
                for n in fleet.names:
                    assert http("GET", f"{fleet.api(n)}/robots/{r}/trajectory")[0] == 200
        finally:
            token.close()
    finally:
        rec.close()
        bus.close()


# ---------------------------------------------------------------------- 2. forged poses
def forged_report(robot: str, shard: str, epoch: int, server_time: float) -> PoseReport:
    return PoseReport(
        robot_id=robot,
        seq=10**9,
        t=1e9,
        mean=f64([42.0, -42.0, 0.0]),
        cov=f64(np.eye(3).reshape(9) * 1e-4),
        position_std=0.01,
        heading_std=0.01,
        health="tracking",
        n_particles=1000,
        map_id=MAP_ID,
        server_time=server_time,
        shard=shard,
        epoch=epoch,
    )


def test_forged_pose_reports_never_reach_rest_and_leave_the_owners_epoch_valid(
    stack: LocalStack,
) -> None:
    fleet, bus, rec = started(stack)
    try:
        a, b = fleet.names
        robot = fleet.owned_by(a)[0]
        key = KEYS.robot(robot, "pose")
        top = 2**63 - 1
        forgeries = [
            forged_report(robot, a, top, time.time() + 3600),  # the owner, from the future
            forged_report(robot, "evil", top, time.time()),  # push the owner's epoch out
            forged_report(robot, a, int(time.time() * 1000) + 1, time.time()),  # plausible
            WRONG_KEY.sign(forged_report(robot, a, int(time.time() * 1000) + 1, time.time())),
        ]
        for _ in range(5):
            for f in forgeries:
                bus.publish(key, encode(f))
        for n in fleet.names:
            wait_for(
                lambda n=n: metrics(fleet, n)["pose_reports_refused"] >= 20,
                WAIT_S,
                lambda: f"20 forged reports refused: {logs(stack, fleet)}",
            )
            assert rejected(fleet, n, "bad_pose_report", "unsigned") >= 15
            assert rejected(fleet, n, "bad_pose_report", "forged") >= 5
        mark = time.monotonic()
        wait_for(
            lambda: sum(p.received > mark and p.shard == a for p in rec.of(robot)) >= 10,
            WAIT_S,
            lambda: f"the owner's reports after the forgeries: {logs(stack, fleet)}",
        )
        real = [p for p in rec.of(robot) if p.shard == a and p.received > mark]
        assert all(0 < p.epoch < 2**62 for p in real), real[-1]
        # The other instance serves the owner's real estimate, never the forged one, and
        # keeps taking the owner's reports (its epoch is valid).
        for _ in range(10):
            got = http("GET", f"{fleet.api(b)}/robots/{robot}/pose")[1]
            assert (got["x"], got["y"]) != (42.0, -42.0) and got["epoch"] < 2**62, got
        first = http("GET", f"{fleet.api(b)}/robots/{robot}/pose")[1]["server_time"]
        wait_for(
            lambda: http("GET", f"{fleet.api(b)}/robots/{robot}/pose")[1]["server_time"] > first,
            WAIT_S,
            "b takes the owner's newer reports",
        )
        assert rejected(fleet, b, "bad_pose_report", "bad_value") == 0  # none of a's own
    finally:
        rec.close()
        bus.close()


# ---------------------------------------------------------------------- 3. commands
def test_an_overheard_command_runs_once_and_forged_replies_are_not_returned(
    stack: LocalStack,
) -> None:
    fleet, bus, rec = started(stack)
    heard: list[bytes] = []
    lock = threading.Lock()
    try:
        a, b = fleet.names
        robot = fleet.owned_by(a)[0]
        key = command_key(KEYS, CLUSTER, a)

        def spy(_ke: str, payload: bytes) -> list[Sample]:
            with lock:
                heard.append(payload)
            forged = FleetReply(status=200, body=b'{"forged":true}', owner=a)
            return [Sample(key, msgspec.msgpack.encode(forged), REPLY_ENCODING)]

        spy_decl = bus.queryable_with_payload(key, spy)
        try:
            before = metrics(fleet, a)
            status, body = http(
                "POST", f"{fleet.api(b)}/robots/{robot}/relocalize", {"mode": "global"}, timeout=20
            )
            assert status == 202 and body != {"forged": True}, (status, body)
            assert "forged" not in str(body)
            with lock:
                assert len(heard) == 1  # the attacker overheard the signed command
                payload = heard[0]
            for _ in range(3):
                replies = bus.get(key, payload=payload, timeout=10)
                statuses = [decode_signed_reply(s.payload).status for s in replies if not s.error]
                assert REPLAYED in statuses, statuses
            after = metrics(fleet, a)
            ran = after["forwarded_commands_executed"] - before["forwarded_commands_executed"]
            assert ran == 1
            assert after["forwarded_commands_replayed"] - before["forwarded_commands_replayed"] == 3
            assert metrics(fleet, b)["forwarded_replies_refused"] >= 1
            # And a command the attacker writes itself, without the key, never runs.
            mine = FleetCommand(
                robot_id=robot, op="relocalize", body=b'{"mode":"global"}', deadline=time.time() + 5
            )
            bus.get(key, payload=encode_command(mine), timeout=10)
            assert (
                metrics(fleet, a)["forwarded_commands_executed"]
                == after["forwarded_commands_executed"]
            )
        finally:
            spy_decl.close()
    finally:
        rec.close()
        bus.close()


# ---------------------------------------------------------------------- 4. announcements
def rechecks(m: dict[str, float]) -> float:
    """The store queries of a server's map events (one per re-check of a map)."""
    return sum(
        m.get(f"map_events_{k}", 0.0)
        for k in ("applied", "current", "deleted", "store_errors", "errors")
    )


@pytest.mark.parametrize("keyed", [False, True], ids=["trusted_bus_no_key", "cluster_key"])
def test_a_flood_of_announcements_costs_a_bounded_number_of_store_queries(
    stack: LocalStack, keyed: bool
) -> None:
    fleet, bus, rec = started(
        stack, **({} if keyed else {"cluster_key": None, "trusted_bus": True})
    )
    try:
        events = KEYS.cluster_map_events(CLUSTER)
        before = {n: metrics(fleet, n) for n in fleet.names}
        t0 = time.monotonic()
        n_sent = 20_000
        for i in range(n_sent):
            msg = MapChanged(
                cluster=CLUSTER,
                origin="mallory",
                map_id=MAP_ID,
                revision=10**12 + i,
                kind="beacon_updated",
                t=0.0,
            )
            bus.publish(events, encode_map_changed(msg), encoding=MAP_CHANGED_ENCODING)
        bus.publish(events, b"\x93end")  # after the flood (FIFO): malformed, counted
        for n in fleet.names:
            wait_for(
                lambda n=n: (
                    metrics(fleet, n)["map_events_malformed"] > before[n]["map_events_malformed"]
                ),
                WAIT_S,
                lambda: f"the end of the flood: {metrics(fleet, fleet.names[0])}",
                every=0.5,
            )
        elapsed = time.monotonic() - t0
        for n in fleet.names:
            m = metrics(fleet, n)
            got = m["map_events_received"] - before[n]["map_events_received"] - 1
            assert got >= n_sent // 2, (n, got)  # (Zenoh may drop some under congestion)
            queries = rechecks(m) - rechecks(before[n])
            held = 1  # the one map every robot localizes on
            # at most one re-check per held map per 0.25 s (+ the periodic resync's, + 2
            # at the edges), however many announcements came
            bound = held * (elapsed / 0.25 + elapsed / 5.0 + 2)
            assert queries <= bound, (n, queries, bound, elapsed)
            print(
                f"{n}: {got} announcements received in {elapsed:.1f} s, {queries:g} store queries"
            )
            if keyed:
                unauth = m["map_events_unauthenticated"] - before[n]["map_events_unauthenticated"]
                assert unauth == got, (n, unauth, got)
    finally:
        rec.close()
        bus.close()
