"""What a forwarded command meets on its way (server.bus.forward.BusFleet on the in-memory
bus, whose queryables run one query at a time unless given workers, as Zenoh's callback
thread does): deadlines, concurrency, the owner's error replies, the command MAC and nonce
under the cluster key, replays, and replies forged or signed by another instance than the
one asked.

The instances here are bare fleet directories over a fixed membership with a recording
``execute``; tests/test_fleet_forward.py runs the real service behind them."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from server.bus.base import Sample
from server.bus.forward import (
    EXPIRED,
    REPLAYED,
    REPLY_ENCODING,
    UNAUTHORIZED,
    BusFleet,
    FleetCommand,
    command_key,
    decode_reply,
    encode_command,
    encode_reply,
)
from server.bus.memory import InMemoryBus
from server.protocol.cluster_auth import ClusterKey
from server.protocol.keys import Keys
from server.protocol.rendezvous import owner
from server.service.fleet import Reply
from tests.support import wait_for

KEYS = Keys()
MEMBERS = ["a", "b"]
ROBOTS_OF_B = [r for r in (f"r{i}" for i in range(200)) if owner(r, MEMBERS) == "b"]


class Members:
    """The membership view a :class:`BusFleet` reads (a fixed one: ``a`` and ``b``)."""

    cluster = "default"

    def __init__(self, instance: str) -> None:
        self.instance = instance

    def members(self) -> list[str]:
        return list(MEMBERS)

    def report(self, robot_id: str) -> None:
        return None

    def reported(self) -> list[str]:
        return []


class Recorder:
    """An ``execute`` that records what ran and, for robots in ``gated``, waits for the
    gate (``started`` is set once such a command is running)."""

    def __init__(self, reply: Callable[[str, str, bytes], Reply] | None = None) -> None:
        self.ran: list[tuple[str, str, bytes]] = []
        self.gated: set[str] = set()
        self.gate = threading.Event()
        self.started = threading.Event()
        self.reply = reply or (lambda rid, op, body: Reply(200, {"robot_id": rid, "op": op}))
        self._lock = threading.Lock()

    def __call__(self, robot_id: str, op: str, body: bytes) -> Reply:
        if robot_id in self.gated:
            self.started.set()
            assert self.gate.wait(60), "the test never opened the gate"
        with self._lock:
            self.ran.append((robot_id, op, body))
        return self.reply(robot_id, op, body)


@pytest.fixture
def hub() -> Iterator[InMemoryBus]:
    bus = InMemoryBus()
    yield bus
    bus.close()


def fleet(hub: InMemoryBus, name: str, execute: Recorder, **kw: object) -> BusFleet:
    kw.setdefault("timeout_s", 5.0)
    kw.setdefault("retry_s", 0.0)
    return BusFleet(hub.peer(), KEYS, Members(name), execute, **kw)  # type: ignore[arg-type]


def in_thread(fn: Callable[[], Reply]) -> tuple[threading.Thread, list[Reply]]:
    out: list[Reply] = []
    t = threading.Thread(target=lambda: out.append(fn()), daemon=True)
    t.start()
    return t, out


def test_a_command_whose_caller_gave_up_is_refused_not_run(hub: InMemoryBus) -> None:
    rec = Recorder()
    b = fleet(hub, "b", rec, workers=1)
    a = fleet(hub, "a", Recorder(), timeout_s=0.3)
    slow, fast = ROBOTS_OF_B[0], ROBOTS_OF_B[1]
    rec.gated.add(slow)
    try:
        t, first = in_thread(
            lambda: fleet(hub, "c", Recorder()).forward(slow, "cancel_mapping", b"null")
        )
        assert rec.started.wait(60)
        # b's only worker is held: this command waits in its backlog past a's timeout.
        gave_up = a.forward(fast, "cancel_mapping", b"null")
        assert gave_up.status == 504 and "did not answer" in gave_up.body["detail"], gave_up
    finally:
        rec.gate.set()
    t.join(60)
    assert first and first[0].status == 200
    wait_for(lambda: b.expired == 1, what="the queued command to reach its turn")
    assert [r for r, _op, _b in rec.ran] == [slow]  # the late one never ran
    assert b.executed == 1 and b.metrics()["forwarded_commands_expired"] == 1


def test_an_expired_or_far_future_deadline_is_refused_saying_so(hub: InMemoryBus) -> None:
    rec = Recorder()
    fleet(hub, "b", rec)
    peer = hub.peer()
    rid = ROBOTS_OF_B[0]

    def ask(deadline: float) -> Reply:
        cmd = FleetCommand(robot_id=rid, op="cancel_mapping", body=b"null", deadline=deadline)
        samples = peer.get(command_key(KEYS, "default", "b"), payload=encode_command(cmd))
        return decode_reply(samples[0].payload)[0]

    late = ask(time.time() - 1)
    assert late.status == EXPIRED and "expired before it ran" in late.body["detail"]
    ahead = ask(time.time() + 3600)
    assert ahead.status == 422 and "'deadline'" in ahead.body["detail"]
    assert rec.ran == []
    assert ask(time.time() + 30).status == 200 and len(rec.ran) == 1


def test_commands_run_concurrently_and_a_full_pool_answers_503(hub: InMemoryBus) -> None:
    rec = Recorder()
    b = fleet(hub, "b", rec, workers=2, backlog=0)
    slow, fast, third = ROBOTS_OF_B[:3]
    rec.gated.add(slow)
    callers = [fleet(hub, n, Recorder()) for n in ("c", "d", "e")]
    try:
        t_slow, _ = in_thread(lambda: callers[0].forward(slow, "finish_mapping", b"{}"))
        assert rec.started.wait(60)
        # The slow command holds one worker; another command runs beside it.
        t_fast, fast_out = in_thread(lambda: callers[1].forward(fast, "mapping_status", b"null"))
        wait_for(lambda: bool(fast_out), what="the fast command's reply")
        assert fast_out[0] == Reply(200, {"robot_id": fast, "op": "mapping_status"})
        assert not rec.gate.is_set() and t_slow.is_alive()
        # Both workers taken, no backlog: 503 at once, nothing run.
        rec.gated.add(third)
        rec.started.clear()
        t_third, _ = in_thread(lambda: callers[2].forward(third, "mapping_status", b"null"))
        assert rec.started.wait(60)
        busy = callers[1].forward(fast, "mapping_status", b"null")
        assert busy.status == 503 and "busy" in busy.body["detail"], busy
        assert b.busy == 1
    finally:
        rec.gate.set()
    for t in (t_slow, t_fast, t_third):
        t.join(60)
    assert sorted(r for r, _op, _b in rec.ran) == sorted([slow, fast, third])


def test_an_owner_error_reply_is_a_502_with_its_text(hub: InMemoryBus) -> None:
    # A reply the owner cannot encode (NaN in its JSON) makes its handler raise: the bus
    # sends an error reply instead of a FleetReply.
    fleet(hub, "b", Recorder(lambda rid, op, body: Reply(200, {"x": float("nan")})))
    a = fleet(hub, "a", Recorder())
    reply = a.forward(ROBOTS_OF_B[0], "mapping_status", b"null")
    assert reply.status == 502 and "'b' failed the command" in reply.body["detail"], reply
    assert "ValueError" in reply.body["detail"] and "JSON" in reply.body["detail"]


def test_a_command_over_the_owner_bus_cap_is_a_502(hub: InMemoryBus) -> None:
    BusFleet(InMemoryBus(hub.hub, max_payload_bytes=64), KEYS, Members("b"), Recorder())  # type: ignore[arg-type]
    a = fleet(hub, "a", Recorder())
    reply = a.forward(ROBOTS_OF_B[0], "set_map", json.dumps({"map_id": "m" * 40}).encode())
    assert reply.status == 502 and "over 64" in reply.body["detail"], reply


KEY = ClusterKey("s3cret-cluster-key-0123")
OTHER_KEY = ClusterKey("a-guessed-cluster-key-0")


def test_with_a_cluster_key_only_commands_signed_with_it_run(hub: InMemoryBus) -> None:
    rec = Recorder()
    b = fleet(hub, "b", rec, auth=KEY)
    rid = ROBOTS_OF_B[0]
    unsigned = fleet(hub, "a", Recorder()).forward(rid, "cancel_mapping", b"null")
    assert unsigned.status == UNAUTHORIZED and "unsigned" in unsigned.body["detail"]
    forged = fleet(hub, "c", Recorder(), auth=OTHER_KEY).forward(rid, "cancel_mapping", b"null")
    # the owner's 401 is signed with the real key, not the caller's: no authentic reply
    assert forged.status == 502 and "cluster signature" in forged.body["detail"], forged
    assert rec.ran == [] and b.rejected == 2
    ok = fleet(hub, "d", Recorder(), auth=KEY).forward(rid, "cancel_mapping", b"null")
    assert ok == Reply(200, {"robot_id": rid, "op": "cancel_mapping"})
    assert len(rec.ran) == 1


def test_the_mac_covers_every_field() -> None:
    cmd = KEY.sign(
        FleetCommand(
            robot_id="r1",
            op="relocalize",
            body=b'{"mode":"global"}',
            deadline=1e9,
            nonce=b"n" * 16,
        )
    )
    assert len(cmd.mac) == 32 and KEY.verify(cmd)
    import msgspec

    for change in (
        {"robot_id": "r2"},
        {"op": "set_map"},
        {"body": b'{"mode":"pose"}'},
        {"origin": "x"},
        {"deadline": 1e9 + 1},
        {"nonce": b"m" * 16},
        {"mac": cmd.mac[:-1] + bytes([cmd.mac[-1] ^ 1])},
    ):
        assert not KEY.verify(msgspec.structs.replace(cmd, **change)), change
    assert not OTHER_KEY.verify(cmd)


def test_a_replayed_command_runs_once(hub: InMemoryBus) -> None:
    """A bus client that overheard a signed command (a query reaches every matching
    queryable) sends it again before its deadline: refused, not run."""
    rec = Recorder()
    b = fleet(hub, "b", rec, auth=KEY)
    key = command_key(KEYS, "default", "b")
    heard: list[bytes] = []
    spy = hub.peer()
    spy.queryable_with_payload(key, lambda _k, p: heard.append(p) or [])
    rid = ROBOTS_OF_B[0]
    ok = fleet(hub, "a", Recorder(), auth=KEY).forward(rid, "cancel_mapping", b"null")
    assert ok.status == 200 and len(heard) == 1
    for _ in range(3):
        (answer,) = spy.get(key, payload=heard[0])
        reply, who = decode_reply(answer.payload)
        assert reply.status == REPLAYED and who == "b", reply
    assert len(rec.ran) == 1 and b.replayed == 3


def test_a_forged_reply_is_never_returned(hub: InMemoryBus) -> None:
    """A bus client answering the owner's command key: its unsigned (or wrongly signed)
    reply is refused; beside the owner's own, the owner's is taken; alone, 502."""
    key = command_key(KEYS, "default", "b")
    forger = hub.peer()
    forged = forger.queryable_with_payload(
        key,
        lambda _k, _p: [
            Sample(key, encode_reply(Reply(200, {"forged": 1}), "b"), REPLY_ENCODING),
            Sample(key, encode_reply(Reply(200, {"forged": 2}), "b", auth=KEY), REPLY_ENCODING),
        ],
    )
    rid = ROBOTS_OF_B[0]
    a = fleet(hub, "a", Recorder(), auth=KEY)
    alone = a.forward(rid, "cancel_mapping", b"null")
    assert alone.status == 502 and "forged" not in alone.body, alone
    rec = Recorder()
    fleet(hub, "b", rec, auth=KEY)  # declared after the forger: its reply comes last
    real = a.forward(rid, "cancel_mapping", b"null")
    assert real == Reply(200, {"robot_id": rid, "op": "cancel_mapping"}) and len(rec.ran) == 1
    assert a.bad_replies == 4
    forged.close()


def test_without_a_cluster_key_unsigned_commands_run(hub: InMemoryBus) -> None:
    rec = Recorder()
    fleet(hub, "b", rec)
    reply = fleet(hub, "a", Recorder()).forward(ROBOTS_OF_B[0], "cancel_mapping", b"null")
    assert reply.status == 200 and len(rec.ran) == 1


def test_a_reply_from_another_instance_than_the_one_asked_is_refused(hub: InMemoryBus) -> None:
    key = command_key(KEYS, "default", "b")
    impostor = hub.peer()
    impostor.queryable_with_payload(
        key,
        lambda _k, _p: [
            Sample(key, encode_reply(Reply(200, {"ok": 1}), "mallory"), REPLY_ENCODING)
        ],
    )
    reply = fleet(hub, "a", Recorder()).forward(ROBOTS_OF_B[0], "cancel_mapping", b"null")
    assert reply.status == 502 and "'mallory' answered" in reply.body["detail"], reply


def test_no_pause_after_the_last_misdirected_try(hub: InMemoryBus, monkeypatch) -> None:
    key = command_key(KEYS, "default", "b")
    hub.peer().queryable_with_payload(
        key, lambda _k, _p: [Sample(key, encode_reply(Reply(421, {"detail": "not mine"}), "b"), "")]
    )
    sleeps: list[float] = []
    monkeypatch.setattr("server.bus.forward.time.sleep", sleeps.append)
    reply = fleet(hub, "a", Recorder(), retry_s=1.0).forward(
        ROBOTS_OF_B[0], "cancel_mapping", b"null"
    )
    assert reply.status == 503 and "'b', 'b', 'b'" in reply.body["detail"]
    assert sleeps == [1.0, 2.0]  # between the three tries, none after the last
