"""The forwarded-command codec (server.bus.forward) and what an owner does with commands
that arrive on the bus without REST: bounded, decoded into the struct, op and id checked,
the body validated by the REST schema; refused with a 422 that says why."""

from __future__ import annotations

import json
import time

import msgspec
import numpy as np
import pytest

from server.bus.forward import (
    MAX_COMMAND_BYTES,
    NOT_OWNER,
    FleetCommand,
    FleetReply,
    command_key,
    decode_command,
    decode_reply,
    encode_command,
    encode_reply,
)
from server.protocol.keys import Keys
from server.protocol.messages import ProtocolError
from server.protocol.rendezvous import owner
from server.protocol.scenario import Scenario
from server.service.fleet import COMMAND_OPS, Reply
from tests.fleet_support import Instance, instances, make_world, robot_owned_by

KEYS = Keys()


@pytest.fixture(scope="module")
def world() -> Scenario:
    return make_world()


def cmd(**fields: object) -> bytes:
    base: dict[str, object] = {
        "v": 1,
        "robot_id": "r1",
        "op": "relocalize",
        "body": b"{}",
        "deadline": time.time() + 30,
    }
    return msgspec.msgpack.encode({**base, **fields})


def test_a_command_round_trips() -> None:
    c = FleetCommand(
        robot_id="r1", op="relocalize", body=b'{"mode":"global"}', origin="a", deadline=1e9
    )
    assert decode_command(encode_command(c)) == c
    assert command_key(KEYS, "c1", "a") == "beaconloc/cluster/c1/a/command"
    # One chunk below the membership key: membership queries (cluster/<c>/*) miss it.
    assert not command_key(KEYS, "c1", "a").startswith(KEYS.cluster_members("c1"))


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\xc1garbage", "not a FleetCommand"),
        (cmd(op="self_destruct"), "'op': 'self_destruct' is not a known command"),
        (cmd(robot_id="r1/../*"), "'robot_id'"),
        (cmd(v=2), "version 2"),
        (cmd(extra=1), "not a FleetCommand"),
        (cmd(body="text, not bytes"), "not a FleetCommand"),
        (cmd(origin="a b"), "'origin'"),
        (cmd(body=b"x" * MAX_COMMAND_BYTES), "exceeds"),
        (cmd(deadline=float("nan")), "'deadline'"),
        (cmd(deadline=-1.0), "'deadline'"),
        ({"v": 1, "robot_id": "r1", "op": "relocalize", "body": b"{}"}, "deadline"),
    ],
)
def test_a_bad_command_is_refused_saying_why(
    payload: bytes | dict[str, object], match: str
) -> None:
    if isinstance(payload, dict):
        payload = msgspec.msgpack.encode(payload)
    with pytest.raises(ProtocolError, match=match):
        decode_command(payload)


def test_every_rest_command_is_known_to_the_codec() -> None:
    from server.api.robots import COMMANDS

    assert set(COMMANDS) == set(COMMAND_OPS)


def test_a_reply_round_trips_and_a_bad_one_is_refused() -> None:
    reply, who = decode_reply(encode_reply(Reply(422, {"detail": "circle: too far"}), "b"))
    assert reply == Reply(422, {"detail": "circle: too far"}) and who == "b"
    bad = msgspec.msgpack.encode(FleetReply(status=999, body=b"{}"))
    with pytest.raises(ProtocolError, match="status 999"):
        decode_reply(bad)
    with pytest.raises(ProtocolError, match="not a FleetReply"):
        decode_reply(msgspec.msgpack.encode(FleetReply(status=200, body=b"{not json")))


def ask(inst: Instance, payload: bytes) -> tuple[Reply, str]:
    """Query ``inst``'s command queryable straight on the bus (no REST in between)."""
    samples = inst.bus.peer().get(command_key(KEYS, "default", inst.name), payload=payload)
    assert len(samples) == 1
    return decode_reply(samples[0].payload)


def test_forged_commands_on_the_bus_are_refused_and_leave_the_robot_alone(tmp_path, world) -> None:
    with instances(tmp_path, world) as (_hub, (a, b)):
        rid = robot_owned_by(a, ["a", "b"])
        a.feed(rid, 5)
        a.service.wait_idle()
        before = np.array(a.service._worker_of(rid).sessions[rid].localizer.poses, copy=True)
        absurd = [
            {"mode": "circle", "circle": {"x": 1e300, "y": 0.0, "radius": 1.0}},
            {"mode": "circle", "circle": {"x": 1.0, "y": 1.0, "radius": -5.0}},
            {"mode": "pose", "pose": [1.0, 1.0, 0.0], "cov": [[1e9, 0, 0], [0, 1, 0], [0, 0, 1]]},
            {"mode": "polygon", "polygon": [[0, 0], [1, 1], [2, 2]]},  # no area
            {"mode": "global", "circle": {"x": 1.0, "y": 1.0, "radius": 1.0}},
            {"mode": "teleport"},
        ]
        for body in absurd:
            payload = encode_command(
                FleetCommand(
                    robot_id=rid,
                    op="relocalize",
                    body=json.dumps(body).encode(),
                    deadline=time.time() + 30,
                )
            )
            reply, who = ask(a, payload)
            assert reply.status == 422 and who == "a", (body, reply)
            assert reply.body["detail"].startswith("body"), reply.body
        reply, _ = ask(a, b"\x93\x01\x02")  # msgpack, but not a map
        assert reply.status == 422 and "forwarded command" in reply.body["detail"]
        reply, _ = ask(a, cmd(robot_id=rid, op="shutdown"))
        assert reply.status == 422 and "'shutdown' is not a known command" in reply.body["detail"]
        assert a.fleet.rejected == 2
        a.service.wait_idle()
        after = a.service._worker_of(rid).sessions[rid].localizer.poses
        assert np.array_equal(after, before)  # never relocalized
        # The same path runs a valid command (so the refusals above were the values').
        ok = {"mode": "circle", "circle": {"x": 5.0, "y": 4.0, "radius": 0.3}}
        payload = encode_command(
            FleetCommand(
                robot_id=rid,
                op="relocalize",
                body=json.dumps(ok).encode(),
                deadline=time.time() + 30,
            )
        )
        assert ask(a, payload)[0] == Reply(202, {"status": "relocalizing", "mode": "circle"})
        a.service.wait_idle()
        moved = a.service._worker_of(rid).sessions[rid].localizer.poses
        assert np.all(np.hypot(moved[:, 0] - 5.0, moved[:, 1] - 4.0) <= 0.3 + 1e-9)
        # A command for a robot the instance does not own: "not owner", nothing run.
        assert a.fleet.executed == len(absurd) + 1  # each reached the REST schema
        other = robot_owned_by(b, ["a", "b"])
        payload = encode_command(
            FleetCommand(
                robot_id=other, op="mapping_status", body=b"null", deadline=time.time() + 30
            )
        )
        reply, _ = ask(a, payload)
        assert reply.status == NOT_OWNER and repr("b") in reply.body["detail"]
        assert a.fleet.misdirected == 1 and a.fleet.executed == len(absurd) + 1
        assert owner(other, ["a", "b"]) == "b"
