"""Authentication of what the servers of one cluster say to each other.

The servers of a cluster share a secret, the *cluster key* (setting ``cluster_key``). It is
its own secret, not the API token: the robots' REST clients hold the API token, and a
holder of the token must not be able to speak for a server on the bus. Everything a
server tells the others is authenticated with it, here and only here:

- membership: a member is counted only after it answers a challenge (:func:`challenge`,
  :meth:`ClusterKey.answer`) on its ``<prefix>/cluster/<c>/<instance>/auth`` queryable;
  a liveliness token alone proves nothing;
- pose reports, map announcements, forwarded commands and their replies carry ``mac``:
  an HMAC-SHA256 over the message's MessagePack encoding with ``mac`` empty
  (:meth:`ClusterKey.sign`, :meth:`ClusterKey.verify`), under a context string of its
  own type, so that a MAC made for one kind of message never verifies as another;
- commands carry a nonce that the owner refuses to see twice (:class:`NonceCache`);
- epochs and times from the future are refused (:func:`check_epoch`).

The MAC key is ``HMAC-SHA256(secret, b"beaconloc-cluster-key/1")`` (the secret itself is
never used as a key, so the same secret cannot be confused with another use of it). Every
comparison is :func:`hmac.compare_digest`. Standard library and msgspec only.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import secrets
import threading
import time
from collections import OrderedDict
from typing import Any, TypeVar

import msgspec

from . import bounds

__all__ = [
    "CHALLENGE_NONCE_BYTES",
    "MAC_BYTES",
    "MAX_CLOCK_SKEW_S",
    "MIN_SECRET_CHARS",
    "ClusterKey",
    "NonceCache",
    "challenge",
    "check_epoch",
    "decode_challenge",
]

MAC_BYTES = 32
"""An HMAC-SHA256."""
MIN_SECRET_CHARS = 16
"""The shortest cluster key accepted (``secrets.token_urlsafe(32)`` makes 43)."""
CHALLENGE_NONCE_BYTES = 32
MAX_CLOCK_SKEW_S = 30.0
"""How far another server's clock may run ahead of this one's: a pose report whose
``server_time`` or ``epoch`` (ms) is further in the future is refused."""
MAX_CHALLENGE_BYTES = 256

CONTEXTS: dict[str, bytes] = {
    "PoseReport": b"beaconloc-pose-report/1",
    "MapChanged": b"beaconloc-map-changed/1",
    "FleetCommand": b"beaconloc-fleet-command/2",
    "FleetReply": b"beaconloc-fleet-reply/2",
}
"""The context of each signed message type (its class name)."""
MEMBER_CONTEXT = b"beaconloc-cluster-member/1"
KEY_CONTEXT = b"beaconloc-cluster-key/1"

_encoder = msgspec.msgpack.Encoder()
_challenge_decoder = msgspec.msgpack.Decoder(tuple[str, bytes])

M = TypeVar("M", bound=msgspec.Struct)


class ClusterKey:
    """The MAC key of a cluster, made from its shared secret (never printed).

    Args:
        secret: the cluster key setting (at least :data:`MIN_SECRET_CHARS` characters).
    """

    __slots__ = ("_key",)

    def __init__(self, secret: str) -> None:
        if len(secret) < MIN_SECRET_CHARS:
            raise ValueError(
                f"the cluster key must have at least {MIN_SECRET_CHARS} characters "
                f"(e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')"
            )
        self._key = hmac.new(secret.encode(), KEY_CONTEXT, hashlib.sha256).digest()

    def __repr__(self) -> str:
        return "ClusterKey(**********)"

    def _mac(self, context: bytes, data: bytes) -> bytes:
        return hmac.new(self._key, context + b"\x00" + data, hashlib.sha256).digest()

    # ------------------------------------------------------------------ messages
    def sign(self, msg: M) -> M:
        """``msg`` (a struct with a ``mac`` field) with its MAC set."""
        return msgspec.structs.replace(msg, mac=self._mac(_context(msg), _signed_bytes(msg)))

    def verify(self, msg: msgspec.Struct) -> bool:
        """Whether ``msg``'s ``mac`` is this key's MAC of it (constant time)."""
        mac = getattr(msg, "mac", b"")
        if len(mac) != MAC_BYTES:
            return False
        return hmac.compare_digest(mac, self._mac(_context(msg), _signed_bytes(msg)))

    # ------------------------------------------------------------------ membership
    def answer(self, cluster: str, member: str, payload: bytes) -> bytes:
        """The member ``member``'s answer to a challenge payload (:func:`challenge`);
        ``ValueError`` if the payload is not one."""
        challenger, nonce = decode_challenge(payload)
        return self._member_mac(cluster, member, challenger, nonce)

    def check_answer(
        self, cluster: str, member: str, challenger: str, nonce: bytes, answer: bytes
    ) -> bool:
        """Whether ``answer`` proves that ``member`` holds the key (constant time)."""
        expected = self._member_mac(cluster, member, challenger, nonce)
        return len(answer) == MAC_BYTES and hmac.compare_digest(answer, expected)

    def _member_mac(self, cluster: str, member: str, challenger: str, nonce: bytes) -> bytes:
        return self._mac(MEMBER_CONTEXT, _encoder.encode([cluster, member, challenger, nonce]))


def challenge(challenger: str) -> tuple[bytes, bytes]:
    """A fresh challenge from ``challenger``: ``(nonce, payload)``, the payload being the
    MessagePack array ``[challenger, nonce]`` (nonce: :data:`CHALLENGE_NONCE_BYTES` random
    bytes)."""
    nonce = secrets.token_bytes(CHALLENGE_NONCE_BYTES)
    return nonce, _encoder.encode([challenger, nonce])


def decode_challenge(payload: bytes) -> tuple[str, bytes]:
    """``(challenger, nonce)`` of a challenge payload; ``ValueError`` if it is not one."""
    if len(payload) > MAX_CHALLENGE_BYTES:
        raise ValueError(f"a challenge of {len(payload)} bytes (at most {MAX_CHALLENGE_BYTES})")
    try:
        challenger, nonce = _challenge_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as err:
        raise ValueError(f"not a challenge: {err}") from None
    if len(nonce) != CHALLENGE_NONCE_BYTES:
        raise ValueError(f"a challenge nonce of {len(nonce)} bytes")
    return challenger, nonce


def _context(msg: msgspec.Struct) -> bytes:
    try:
        return CONTEXTS[type(msg).__name__]
    except KeyError:
        raise TypeError(f"{type(msg).__name__} is not a signed message type") from None


def _signed_bytes(msg: msgspec.Struct) -> bytes:
    """What a message's MAC covers: its MessagePack map (every field, in declaration
    order, as msgspec encodes it) with ``mac`` empty."""
    return _encoder.encode(msgspec.structs.replace(msg, mac=b""))


def check_epoch(epoch: int, server_time: float, now: float) -> str | None:
    """Why a pose report's ``epoch`` and ``server_time`` cannot be taken at wall clock
    ``now`` (Unix s), or None. An epoch is a clock in milliseconds (plus the few steps a
    hand-over adds): one past ``now`` by more than :data:`MAX_CLOCK_SKEW_S` is refused,
    as is a ``server_time`` that far ahead, so that no report can push an owner's epoch
    towards the int64 limit."""
    if not (isinstance(epoch, int) and 0 <= epoch <= bounds.INT64_MAX):
        return f"epoch {epoch!r} is outside 0..2**63-1"
    if not math.isfinite(server_time):
        return "server_time is not finite"
    ahead_s = server_time - now
    if ahead_s > MAX_CLOCK_SKEW_S:
        return f"server_time is {ahead_s:.0f} s ahead of this clock (at most {MAX_CLOCK_SKEW_S:g})"
    limit = int((now + MAX_CLOCK_SKEW_S) * 1000)
    if epoch > limit:
        return f"epoch {epoch} is past this clock's {limit} ms (+{MAX_CLOCK_SKEW_S:g} s skew)"
    return None


def next_epoch(seen: int) -> int:
    """One past ``seen``, never past the int64 limit (:func:`check_epoch` keeps ``seen``
    far below it; this is the last guard)."""
    return min(seen + 1, bounds.INT64_MAX)


class NonceCache:
    """The nonces of commands run recently, each kept until its deadline (thread-safe).

    Memory is bounded: at most ``capacity`` nonces (only commands whose MAC verified
    reach it, so only key holders fill it); when it is full of unexpired nonces,
    :meth:`add` refuses (the caller answers "busy") rather than forget one early.

    Args:
        capacity: the nonces kept at most.
        clock: the wall clock (Unix s) that deadlines are compared with.
    """

    def __init__(self, capacity: int = 65536, clock: Any = time.time) -> None:
        self.capacity = capacity
        self.clock = clock
        self._lock = threading.Lock()
        self._seen: OrderedDict[bytes, float] = OrderedDict()

    def add(self, nonce: bytes, deadline: float) -> bool | None:
        """Record ``nonce`` until ``deadline``: True if new, False if seen before (a
        replay), None if the cache is full."""
        with self._lock:
            self._prune(self.clock())
            if nonce in self._seen:
                return False
            if len(self._seen) >= self.capacity:
                return None
            self._seen[nonce] = deadline
            return True

    def _prune(self, now: float) -> None:
        # Entries are not in deadline order (deadlines are the callers' clocks): scan the
        # oldest-inserted first and stop at the first one alive, then, when full, all.
        while self._seen:
            nonce, deadline = next(iter(self._seen.items()))
            if deadline >= now:
                break
            del self._seen[nonce]
        if len(self._seen) >= self.capacity:
            for nonce in [n for n, d in self._seen.items() if d < now]:
                del self._seen[nonce]

    def __len__(self) -> int:
        with self._lock:
            return len(self._seen)
