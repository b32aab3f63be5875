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
the owner is a live member, 503 once it is not; it retries on :data:`NOT_OWNER`; an error
reply (the owner's handler raised, the payload over its cap) or a reply signed by another
instance than the one asked becomes 502 with the owner's text.

Every command carries a ``deadline`` (Unix s, the caller's clock: now + its timeout): the
owner refuses one whose deadline has passed when it is about to run (:data:`EXPIRED`), so
nothing runs after its caller gave up. The owner runs commands on a pool of
:data:`COMMAND_WORKERS` threads (a slow command does not hold up the others); one that
finds the pool and its backlog full is answered 503 at once.

The REST entry authenticated the caller; between servers, the cluster key does
(:mod:`server.protocol.cluster_auth`, the one place of it). With a key (``auth``), every
command carries a fresh random ``nonce`` and ``mac``, the key's HMAC of the command, which
the owner checks before anything else (refused with :data:`UNAUTHORIZED`); the owner runs a
nonce at most once (one seen before its deadline is refused with :data:`REPLAYED`, not run;
the nonces are kept until their deadlines, at most :data:`MAX_NONCES`), so a command that a
bus client overheard (a query reaches every matching queryable) cannot be run again. Each
reply echoes the command's nonce and is signed too: the caller takes only a reply that
verifies, for its own nonce, from the instance it asked; if none does (a reply forged by a
bus client, unsigned or for another command), the REST caller gets 502. Without a key
(a bus declared trusted), commands and replies are neither signed nor checked.
"""

from __future__ import annotations

import json
import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any

import msgspec

from server.bus.base import Bus, Closeable, Sample
from server.bus.shards import Shards
from server.protocol.cluster_auth import ClusterKey, NonceCache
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
EXPIRED = 504
"""The reply status of a command whose ``deadline`` passed before it ran (not run; its
caller has already answered 504)."""
UNAUTHORIZED = 401
"""The reply status of a command without a valid ``mac`` on an instance with a key."""
REPLAYED = 409
"""The reply status of a command whose nonce the owner has seen before (not run)."""
NONCE_BYTES = 16
MAX_NONCES = 65536
"""The nonces an owner keeps at most (each until its command's deadline); past it, a
command is answered 503 rather than a nonce forgotten early."""
MAX_DEADLINE_AHEAD_S = 120.0
"""A command's deadline may be at most this far past the owner's clock (a larger one, a
skewed clock or a forged one, is refused: the deadline bounds replays)."""
COMMAND_WORKERS = 8
"""The owner's threads for forwarded commands (each may wait up to 10 s for a worker)."""
ENCODING = "application/msgpack;beaconloc.FleetCommand/1"
REPLY_ENCODING = "application/msgpack;beaconloc.FleetReply/1"


class FleetCommand(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """A robot command forwarded to its owner. ``body``: the JSON arguments of the
    command's REST route (``null``: none); ``origin``: the forwarding instance;
    ``deadline``: when the caller stops waiting (Unix s); ``nonce``: random bytes the
    owner runs at most once; ``mac``: its HMAC-SHA256 under the cluster key (``b""``:
    unsigned, a cluster without a key)."""

    v: int = FORWARD_VERSION
    robot_id: str
    op: str
    body: bytes
    origin: str = ""
    deadline: float
    nonce: bytes = b""
    mac: bytes = b""


class FleetReply(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """The owner's answer: the HTTP ``status`` and JSON ``body`` of the command;
    ``nonce``: the command's; ``mac``: its HMAC-SHA256 under the cluster key."""

    v: int = FORWARD_VERSION
    status: int
    body: bytes
    owner: str = ""
    nonce: bytes = b""
    mac: bytes = b""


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
            f"command of {len(payload)} bytes exceeds {MAX_COMMAND_BYTES}", "oversize"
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
    if not (math.isfinite(cmd.deadline) and cmd.deadline > 0):
        kind = "bad_value" if math.isfinite(cmd.deadline) else "non_finite"
        raise ProtocolError(f"field 'deadline': {cmd.deadline!r} is not a Unix time", kind)
    if len(cmd.mac) > 64:
        raise ProtocolError(f"field 'mac': {len(cmd.mac)} bytes (an HMAC-SHA256 has 32)")
    if len(cmd.nonce) > 64:
        raise ProtocolError(f"field 'nonce': {len(cmd.nonce)} bytes (at most 64)")
    return cmd


def encode_reply(
    reply: Reply, owner_name: str, *, nonce: bytes = b"", auth: ClusterKey | None = None
) -> bytes:
    """An owner's reply to the command of ``nonce``, signed with ``auth`` (if given)."""
    body = json.dumps(reply.body, separators=(",", ":"), allow_nan=False).encode()
    rep = FleetReply(status=reply.status, body=body, owner=owner_name, nonce=nonce)
    return _encoder.encode(rep if auth is None else auth.sign(rep))


def decode_signed_reply(payload: bytes) -> FleetReply:
    """An owner's reply as sent, its MAC unchecked (``ProtocolError`` if it is not one)."""
    if len(payload) > MAX_REPLY_BYTES:
        raise ProtocolError(f"reply of {len(payload)} bytes exceeds {MAX_REPLY_BYTES}")
    try:
        return _reply_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as err:
        raise ProtocolError(f"not a FleetReply: {err}", "undecodable") from err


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
        clock: the wall clock (Unix s): commands' deadlines.
        auth: the cluster key (None: commands and replies are neither signed nor
            checked).
        workers: the threads that run forwarded commands here (:data:`COMMAND_WORKERS`).
        backlog: the commands that may wait for one of them (None: ``4 * workers``); a
            command beyond is answered 503 at once.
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
        auth: ClusterKey | None = None,
        workers: int = COMMAND_WORKERS,
        backlog: int | None = None,
    ) -> None:
        self.auth = auth
        self._nonces = NonceCache(MAX_NONCES, clock)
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
        self.expired = 0
        """Commands refused here because their deadline had passed."""
        self.busy = 0
        """Commands answered 503 because every worker was taken."""
        self.replayed = 0
        """Commands refused for a nonce seen before (replays)."""
        self.bad_replies = 0
        """Replies to this instance's commands refused (unsigned, forged, another's)."""
        self._decl: Closeable | None = bus.queryable_with_payload(
            command_key(keys, self.cluster, self.instance),
            self._on_command,
            workers=workers,
            backlog=backlog,
            busy=self._on_busy,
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
            deadline = self.clock() + self.timeout_s
            cmd = FleetCommand(
                robot_id=robot_id,
                op=op,
                body=body,
                origin=self.instance,
                deadline=deadline,
                nonce=secrets.token_bytes(NONCE_BYTES) if self.auth is not None else b"",
            )
            if self.auth is not None:
                cmd = self.auth.sign(cmd)
            try:
                samples = self.bus.get(
                    command_key(self.keys, self.cluster, target),
                    timeout=self.timeout_s,
                    payload=encode_command(cmd),
                    with_errors=True,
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
            if self.auth is not None:
                samples = self._authentic(samples, target, cmd.nonce)
                if not samples:
                    log.warning("no authentic reply to a command for %r from %r", robot_id, target)
                    return Reply(
                        502,
                        {
                            "detail": f"instance {target!r} was asked, but no reply carried "
                            "its cluster signature for this command"
                        },
                    )
            if samples[0].error:
                text = samples[0].payload[:500].decode("utf-8", "replace")
                return Reply(502, {"detail": f"instance {target!r} failed the command: {text}"})
            try:
                reply, who = decode_reply(samples[0].payload)
            except ProtocolError as err:
                return Reply(502, {"detail": f"instance {target!r} answered badly: {err}"})
            if who != target:
                log.warning("a reply to a command for %r signed %r, not %r", robot_id, who, target)
                return Reply(
                    502,
                    {"detail": f"instance {target!r} was asked, but {who[:80]!r} answered"},
                )
            if reply.status != NOT_OWNER:
                return reply
            if attempt < 2:
                time.sleep(self.retry_s * (attempt + 1))  # a hand-over under way
        return Reply(
            503,
            {
                "detail": f"robot {robot_id!r}: no live owner answered (asked "
                f"{', '.join(repr(a) for a in asked)}); retry"
            },
        )

    def _authentic(self, samples: list[Sample], target: str, nonce: bytes) -> list[Sample]:
        """The replies that ``target`` signed for the command of ``nonce`` (the first
        one only), counting the others."""
        assert self.auth is not None
        good: list[tuple[bool, Sample]] = []
        for s in samples:
            if s.error:
                continue
            try:
                rep = decode_signed_reply(s.payload)
            except ProtocolError:
                continue
            if rep.owner == target and rep.nonce == nonce and self.auth.verify(rep):
                # the owner's "replayed" answer to a copy a bus client sent it, passed on
                # by that client, is authentic too: the answer to our own query goes first
                good.append((rep.status == REPLAYED, s))
        with self._lock:
            self.bad_replies += len(samples) - len(good)
        good.sort(key=lambda g: g[0])
        return [s for _, s in good[:1]]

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
        nonce = cmd.nonce
        if self.auth is not None and not self.auth.verify(cmd):
            with self._lock:
                self.rejected += 1
            log.warning("refused a forwarded command of %r from %r: bad MAC", cmd.op, cmd.origin)
            what = "is unsigned" if not cmd.mac else "has a MAC that does not verify"
            detail = f"forwarded command: it {what} (this cluster has a key)"
            return [self._sample(me, Reply(UNAUTHORIZED, {"detail": detail}))]  # no nonce
        now = self.clock()
        if cmd.deadline - now > MAX_DEADLINE_AHEAD_S:
            with self._lock:
                self.rejected += 1
            detail = (
                f"forwarded command: field 'deadline' is {cmd.deadline - now:.0f} s ahead of "
                f"this instance's clock (at most {MAX_DEADLINE_AHEAD_S:g})"
            )
            return [self._sample(me, Reply(422, {"detail": detail}), nonce)]
        who = owner(cmd.robot_id, self.shards.members())
        if who != self.instance:
            with self._lock:
                self.misdirected += 1
            detail = (
                f"instance {self.instance!r} does not own robot {cmd.robot_id!r} ({who!r} does)"
            )
            return [self._sample(me, Reply(NOT_OWNER, {"detail": detail}), nonce)]
        late = now - cmd.deadline
        if late >= 0:
            with self._lock:
                self.expired += 1
            log.warning("%s of robot %s expired %.1f s before it ran", cmd.op, cmd.robot_id, late)
            detail = f"{cmd.op} of robot {cmd.robot_id!r} expired before it ran (not run)"
            return [self._sample(me, Reply(EXPIRED, {"detail": detail}), nonce)]
        if self.auth is not None:
            fresh = self._nonces.add(nonce, cmd.deadline) if len(nonce) >= NONCE_BYTES else False
            if not fresh:
                with self._lock:
                    self.replayed += fresh is False
                    self.busy += fresh is None
                if fresh is None:
                    detail = f"instance {self.instance!r} holds too many recent commands; retry"
                    return [self._sample(me, Reply(503, {"detail": detail}), nonce)]
                log.warning(
                    "refused %s of robot %s from %r: its nonce was seen before (a replay)",
                    cmd.op,
                    cmd.robot_id,
                    cmd.origin,
                )
                detail = f"{cmd.op} of robot {cmd.robot_id!r}: a replayed command (not run)"
                return [self._sample(me, Reply(REPLAYED, {"detail": detail}), nonce)]
        with self._lock:
            self.executed += 1
        log.info("running %s of robot %s for instance %r", cmd.op, cmd.robot_id, cmd.origin)
        return [self._sample(me, self.execute(cmd.robot_id, cmd.op, cmd.body), nonce)]

    def _on_busy(self, key: str, payload: bytes) -> list[Sample]:
        with self._lock:
            self.busy += 1
        me = command_key(self.keys, self.cluster, self.instance)
        detail = f"instance {self.instance!r} is busy with other forwarded commands; retry"
        try:
            nonce = decode_command(payload).nonce
        except ProtocolError:
            nonce = b""
        return [self._sample(me, Reply(503, {"detail": detail}), nonce)]

    def _sample(self, key: str, reply: Reply, nonce: bytes = b"") -> Sample:
        data = encode_reply(reply, self.instance, nonce=nonce, auth=self.auth)
        return Sample(key, data, REPLY_ENCODING)

    def metrics(self) -> dict[str, Any]:
        """Counters for ``/metrics``: commands run for others, refused (codec, MAC,
        deadline too far ahead), misdirected, expired, refused for want of a worker."""
        with self._lock:
            return {
                "forwarded_commands_executed": self.executed,
                "forwarded_commands_rejected": self.rejected,
                "forwarded_commands_misdirected": self.misdirected,
                "forwarded_commands_expired": self.expired,
                "forwarded_commands_busy": self.busy,
                "forwarded_commands_replayed": self.replayed,
                "forwarded_replies_refused": self.bad_replies,
            }
