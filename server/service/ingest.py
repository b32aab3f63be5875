"""Ingestion: a raw bus payload decoded, checked for plausibility, or rejected and counted.

Rejections are counted by ``reason`` and by ``(reason, kind)``, both from fixed sets
(they label ``/metrics``), and logged at most once per kind every 10 s. Messages that
pass are counted by topic once their robot's session takes them.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from server.protocol.messages import LandmarkFrame, Odometry, ProtocolError
from server.protocol.topics import INBOUND, Inbound, decode_inbound

log = logging.getLogger("beaconloc.service")


class _RateLimitedLog:
    """Logs each kind of problem at most once per ``period`` seconds, with the number of
    the same kind left unlogged since its previous line."""

    def __init__(self, period: float = 10.0) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, kind: str, message: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -1e9) < self.period:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            self._last[kind] = now
            suppressed = self._suppressed.pop(kind, 0)
        more = f" (and {suppressed} more of this kind since the last report)" if suppressed else ""
        log.warning("rejected %s: %s%s", kind, message[:300], more)


class IngestCounts:
    """Messages received (by topic) and rejected (by reason, and by reason and kind)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._warn = _RateLimitedLog()
        self.received: dict[str, int] = {t: 0 for t in INBOUND}
        """Messages handed to a session, by topic (each written by one worker at a time)."""
        self.rejected: dict[str, int] = {}
        """Messages refused before reaching a filter, by reason."""
        self.rejected_kinds: dict[tuple[str, str], int] = {}
        """The same, by (reason, kind)."""

    def reject(self, reason: str, kind: str, detail: str) -> None:
        """Count a refused message by ``reason`` and ``kind`` and log ``detail``, at most
        once per kind every 10 s."""
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.rejected_kinds[reason, kind] = self.rejected_kinds.get((reason, kind), 0) + 1
        self._warn.warn(f"{reason}/{kind}", detail)


@dataclass(frozen=True, kw_only=True)
class Plausibility:
    """Limits beyond the protocol's caps: an odometry increment over ``max_odometry_step_m``
    (m) or π rad, a landmark range over ``max_range_m`` (m)."""

    max_odometry_step_m: float
    max_range_m: float

    def problem(self, msg: Inbound) -> str | None:
        """The kind of implausibility of ``msg`` (``odometry_step``, ``landmark_range``),
        or None."""
        if isinstance(msg, Odometry):
            if max(abs(msg.dx), abs(msg.dy)) > self.max_odometry_step_m or abs(msg.dtheta) > np.pi:
                return "odometry_step"
        elif (
            isinstance(msg, LandmarkFrame)
            and len(msg.ranges)
            and float(msg.ranges.max()) > self.max_range_m
        ):
            return "landmark_range"
        return None


def decode_payload(
    counts: IngestCounts, limits: Plausibility, robot_id: str, topic: str, payload: bytes
) -> Inbound | None:
    """The decoded message of ``payload``, which ``robot_id`` sent on ``topic``; None
    (counted in ``counts`` as rejected ``unknown_topic``, ``malformed``,
    ``robot_id_mismatch`` or ``implausible``) if it must not reach the filter."""
    if topic not in INBOUND:
        counts.reject("unknown_topic", "topic", f"robot {robot_id!r}: topic {topic[:64]!r}")
        return None
    try:
        msg = decode_inbound(topic, payload)
    except ProtocolError as err:
        counts.reject("malformed", err.kind, f"robot {robot_id!r} {topic}: {err}")
        return None
    if msg.robot_id != robot_id:
        counts.reject(
            "robot_id_mismatch",
            topic,
            f"key says {robot_id!r}, message says {msg.robot_id!r}",
        )
        return None
    implausible = limits.problem(msg)
    if implausible is not None:
        counts.reject("implausible", implausible, f"robot {robot_id!r} {topic} at t={msg.t}")
        return None
    return msg
