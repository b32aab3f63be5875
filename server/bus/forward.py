"""Robot commands forwarded to the robot's owner over a Zenoh query, and the fleet
directory of a sharded instance (:class:`BusFleet`).

Each instance of cluster ``c`` answers queries on ``<prefix>/cluster/<c>/<instance>/command``
(one chunk below its membership key, so membership queries never reach it). A query
carries a :class:`FleetCommand` (MessagePack map); the reply is a :class:`FleetReply`
with the HTTP status and JSON body the command's REST route answers on the owner.

The owner treats a command like any bus input: the payload is bounded
(:data:`MAX_COMMAND_BYTES`, before decoding), decoded into the struct (unknown fields,
wrong types, another version refused), the robot id checked by the id rule, the op
checked against :data:`~server.service.fleet.COMMAND_OPS`, and its JSON body validated by
the op's REST schema before the service method runs (:func:`server.api.fleet.execute`,
injected as ``execute``). A refused command gets a 422 saying what is wrong. A command for
a robot the instance does not own gets :data:`NOT_OWNER` (the caller asks the new owner,
after a hand-over). The caller (:meth:`BusFleet.forward`) turns no answer into 504 while
the owner is a live member, 503 once it is not; it retries on :data:`NOT_OWNER`.

The REST entry authenticated the caller; the bus itself is the trust boundary of the
cluster (as for every other topic: deploy the router with TLS and access control).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec

from server.bus.base import Bus, Closeable, Sample
from server.bus.shards import Shards
from server.protocol.ids import is_valid_id
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, ProtocolError
from server.protocol.rendezvous import owner
from server.service.fleet import COMMAND_OPS, Owner, Reply

log = logging.getLogger("beaconloc.forward")

FORWARD_VERSION = 1
MAX_COMMAND_BYTES = 256 * 1024
"""A forwarded command's payload cap (the largest REST body of a robot command, a
1000-point polygon, is about 50 KB of JSON)."""
MAX_REPLY_BYTES = 64 * 1024 * 1024
"""A reply's cap (a 100,000-point trajectory is about 8 MB of JSON)."""
NOT_OWNER = 421
"""The reply status of an instance asked about a robot it does not own (HTTP's
"Misdirected Request"; never passed on to a REST caller)."""
FORWARD_TIMEOUT_S = 15.0
"""How long a caller waits for the owner (the owner's own calls wait up to 10 s for the
robot's worker)."""
ENCODING = "application/msgpack;beaconloc.FleetCommand/1"
REPLY_ENCODING = "application/msgpack;beaconloc.FleetReply/1"


class FleetCommand(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A robot command forwarded to its owner. ``body``: the JSON arguments of the
    command's REST route (``null``: none); ``origin``: the forwarding instance."""

    v: int = FORWARD_VERSION
    robot_id: str
    op: str
    body: bytes
    origin: str = ""


class FleetReply(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The owner's answer: the HTTP ``status`` and JSON ``body`` of the command."""

    v: int = FORWARD_VERSION
    status: int
    body: bytes
    owner: str = ""


_command_decoder = msgspec.msgpack.Decoder(FleetCommand)
_reply_decoder = msgspec.msgpack.Decoder(FleetReply)
_encoder = msgspec.msgpack.Encoder()


def command_key(keys: Keys, cluster: str, instance: str) -> str:
    """The key of ``instance``'s command queryable."""
    return keys.cluster_member(cluster, instance) + "/command"


def encode_command(cmd: FleetCommand) -> bytes:
    return _encoder.encode(cmd)


def decode_command(payload: bytes) -> FleetCommand:
    """A forwarded command, checked (``ProtocolError`` saying which field and why)."""
    if len(payload) > MAX_COMMAND_BYTES:
        raise ProtocolError(
            f"command of {len(payload)} bytes exceeds {MAX_COMMAND_BYTES}", "too_many_readings"
        )
    try:
        cmd = _command_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as err:
        raise ProtocolError(f"not a FleetCommand: {err}", "undecodable") from err
    if cmd.v != FORWARD_VERSION:
        raise ProtocolError(f"field 'v': version {cmd.v} is not {FORWARD_VERSION}", "bad_version")
    if not is_valid_id(cmd.robot_id):
        raise ProtocolError(
            f"field 'robot_id': {cmd.robot_id[:80]!r} must match [A-Za-z0-9_-]{{1,64}}",
            "bad_robot_id",
        )
    if cmd.op not in COMMAND_OPS:
        raise ProtocolError(f"field 'op': {cmd.op[:64]!r} is not a known command")
    if cmd.origin and not is_valid_id(cmd.origin):
        raise ProtocolError(f"field 'origin': {cmd.origin[:80]!r} is not an instance name")
    return cmd


def encode_reply(reply: Reply, owner_name: str) -> bytes:
    body = json.dumps(reply.body, separators=(",", ":"), allow_nan=False).encode()
    return _encoder.encode(FleetReply(status=reply.status, body=body, owner=owner_name))


def decode_reply(payload: bytes) -> tuple[Reply, str]:
    """An owner's reply and its name (``ProtocolError`` if it is not a valid one)."""
    if len(payload) > MAX_REPLY_BYTES:
        raise ProtocolError(f"reply of {len(payload)} bytes exceeds {MAX_REPLY_BYTES}")
    try:
        rep = _reply_decoder.decode(payload)
        body = json.loads(rep.body)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError) as err:
        raise ProtocolError(f"not a FleetReply: {err}", "undecodable") from err
    if rep.v != FORWARD_VERSION or not 100 <= rep.status <= 599:
        raise ProtocolError(f"FleetReply: version {rep.v}, status {rep.status}")
    return Reply(rep.status, body), rep.owner


Execute = Callable[[str, str, bytes], Reply]
"""Runs command ``op`` of ``robot_id`` with JSON ``body`` on this instance."""


class BusFleet:
    """The fleet directory of a sharded instance, and its command queryable.

    Args:
        bus: the bus.
        keys: the key expressions.
        shards: this instance's membership view (the bridge's).
        execute: runs a command here (:func:`server.api.robots.execute_command` over the
            service), for commands forwarded to this instance.
        timeout_s: how long :meth:`forward` waits for the owner.
        retry_s: the pause before asking again after a :data:`NOT_OWNER` reply.
        forget_after_s: a remote robot whose newest report is older than this (by its
            ``server_time``, Unix s) is no longer listed or read, as its owner forgets a
            silent robot (None: never).
        clock: the wall clock (Unix s).
    """

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        shards: Shards,
        execute: Execute,
        *,
        timeout_s: float = FORWARD_TIMEOUT_S,
        retry_s: float = 0.2,
        forget_after_s: float | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.forget_after_s = forget_after_s
        self.clock = clock
        self.bus = bus
        self.keys = keys
        self.shards = shards
        self.instance = shards.instance
        self.cluster = shards.cluster
        self.execute = execute
        self.timeout_s = timeout_s
        self.retry_s = retry_s
        self._lock = threading.Lock()
        self.rejected = 0
        """Forwarded commands refused by the codec (bad payloads on the bus)."""
        self.misdirected = 0
        """Commands for robots this instance does not own."""
        self.executed = 0
        """Commands run here for another instance."""
        self._decl: Closeable | None = bus.queryable_with_payload(
            command_key(keys, self.cluster, self.instance), self._on_command
        )

    def close(self) -> None:
        decl, self._decl = self._decl, None
        if decl is not None:
            decl.close()

    # ------------------------------------------------------------------ directory
    def owner(self, robot_id: str) -> Owner:
        """The robot's owner under the live members (an id that breaks the id rule is
        left to this instance, whose service refuses it). Pure: the robot does not become
        known to :class:`Shards` by being asked about."""
        if not is_valid_id(robot_id):
            return Owner(local=True, instance=self.instance)
        who = owner(robot_id, self.shards.members())
        return Owner(local=who == self.instance, instance=who)

    def report(self, robot_id: str) -> PoseReport | None:
        rep = self.shards.report(robot_id)
        if rep is None or self._forgotten(rep):
            return None
        return rep

    def remote_robots(self) -> list[str]:
        members = self.shards.members()
        return [
            r
            for r in self.shards.reported()
            if owner(r, members) != self.instance and self.report(r) is not None
        ]

    def _forgotten(self, rep: PoseReport) -> bool:
        limit = self.forget_after_s
        return limit is not None and self.clock() - rep.server_time > limit

    def alive(self, instance: str) -> bool:
        return instance in self.shards.members()

    def forward(self, robot_id: str, op: str, body: bytes) -> Reply:
        """Run ``op`` on the robot's owner (see :meth:`FleetDirectory.forward
        <server.service.fleet.FleetDirectory.forward>`); three tries across hand-overs."""
        asked: list[str] = []
        for attempt in range(3):
            own = self.owner(robot_id)
            if own.local:
                return self.execute(robot_id, op, body)
            target = str(own.instance)
            asked.append(target)
            cmd = FleetCommand(robot_id=robot_id, op=op, body=body, origin=self.instance)
            try:
                samples = self.bus.get(
                    command_key(self.keys, self.cluster, target),
                    timeout=self.timeout_s,
                    payload=encode_command(cmd),
                )
            except Exception as err:
                return Reply(503, {"detail": f"robot {robot_id!r}: the bus is unavailable: {err}"})
            if not samples:
                if self.alive(target):
                    return Reply(
                        504,
                        {
                            "detail": f"instance {target!r}, the owner of robot {robot_id!r}, "
                            f"did not answer within {self.timeout_s:g} s"
                        },
                    )
                continue  # it left meanwhile: ask the new owner
            try:
                reply, _ = decode_reply(samples[0].payload)
            except ProtocolError as err:
                return Reply(502, {"detail": f"instance {target!r} answered badly: {err}"})
            if reply.status != NOT_OWNER:
                return reply
            time.sleep(self.retry_s * (attempt + 1))  # a hand-over under way
        return Reply(
            503,
            {
                "detail": f"robot {robot_id!r}: no live owner answered (asked "
                f"{', '.join(repr(a) for a in asked)}); retry"
            },
        )

    # ------------------------------------------------------------------ queryable
    def _on_command(self, key: str, payload: bytes) -> list[Sample]:
        me = command_key(self.keys, self.cluster, self.instance)
        try:
            cmd = decode_command(payload)
        except ProtocolError as err:
            with self._lock:
                self.rejected += 1
            log.warning("refused a forwarded command (%d bytes): %s", len(payload), err)
            return [self._sample(me, Reply(422, {"detail": f"forwarded command: {err}"}))]
        who = owner(cmd.robot_id, self.shards.members())
        if who != self.instance:
            with self._lock:
                self.misdirected += 1
            detail = (
                f"instance {self.instance!r} does not own robot {cmd.robot_id!r} ({who!r} does)"
            )
            return [self._sample(me, Reply(NOT_OWNER, {"detail": detail}))]
        with self._lock:
            self.executed += 1
        log.info("running %s of robot %s for instance %r", cmd.op, cmd.robot_id, cmd.origin)
        return [self._sample(me, self.execute(cmd.robot_id, cmd.op, cmd.body))]

    def _sample(self, key: str, reply: Reply) -> Sample:
        return Sample(key, encode_reply(reply, self.instance), REPLY_ENCODING)

    def metrics(self) -> dict[str, Any]:
        """Counters for ``/metrics``: commands run for others, refused, misdirected."""
        with self._lock:
            return {
                "forwarded_commands_executed": self.executed,
                "forwarded_commands_rejected": self.rejected,
                "forwarded_commands_misdirected": self.misdirected,
            }
