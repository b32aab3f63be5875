"""Ingestion: a raw bus payload decoded, checked, and fed to its robot's session on the
robot's worker, or rejected and counted.

Rejections are counted by ``reason`` and by ``(reason, kind)``, both from fixed sets
(they label ``/metrics``), and logged at most once per kind every 10 s. Messages that
pass are counted by topic once their robot's session takes them.

Laser scans (topic ``scan``) take the same path (one decoder, the bus's
:func:`~server.protocol.topics.decode_inbound`). A valid scan of a robot whose map has an
occupancy grid is a reading of its frame and counted received, as landmarks are; one of
a robot whose map has none is only held by its session (the viewer draws it) and counted
apart, :attr:`IngestCounts.scans_unused`, never as a received message.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np

from server.logs import RateLimitedLog
from server.protocol.messages import (
    LandmarkFrame,
    Odometry,
    ProtocolError,
    ScanFrame,
    VisualFeatures,
)
from server.protocol.topics import INBOUND, Inbound, decode_inbound
from server.service.config import ServiceConfig
from server.service.robots import RobotRegistry
from server.service.session import RobotSession
from server.service.workers import Payload, Worker

log = logging.getLogger("beaconloc.service")


class IngestCounts:
    """Messages received (by topic) and rejected (by reason, and by reason and kind)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._warn = RateLimitedLog(log)
        self.received: dict[str, int] = {t: 0 for t in INBOUND}
        """Messages handed to a session, by topic (each written by one worker at a time)."""
        self.rejected: dict[str, int] = {}
        """Messages refused before reaching a filter, by reason."""
        self.rejected_kinds: dict[tuple[str, str], int] = {}
        """The same, by (reason, kind)."""
        self.scans_unused = 0
        """Laser scans that passed every check and were only held by their robot's
        session, not used by its filter: its map has no occupancy grid (each written by
        one worker at a time)."""

    def reject(self, reason: str, kind: str, detail: str) -> None:
        """Count a refused message by ``reason`` and ``kind`` and log ``detail``, at most
        once per kind every 10 s."""
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.rejected_kinds[reason, kind] = self.rejected_kinds.get((reason, kind), 0) + 1
        self._warn.warning("rejected %s/%s: %s", reason, kind, detail[:300], key=f"{reason}/{kind}")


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


class Ingest:
    """Handles the payloads on a robot's worker: decode (:func:`decode_payload`), find or
    create the robot's session (within each worker's share of ``max_robots``), vet the
    robot's clock and feed the session (whose steps its worker's batch takes and publishes).

    Args:
        config: the service's limits.
        registry: the robots' sessions.
        per_worker: sessions each worker holds at most.
    """

    def __init__(
        self,
        config: ServiceConfig,
        registry: RobotRegistry,
        per_worker: int,
    ) -> None:
        self.config = config
        self.registry = registry
        self.per_worker = per_worker
        self.counts = IngestCounts()
        self.limits = Plausibility(
            max_odometry_step_m=config.max_odometry_step_m, max_range_m=config.max_range_m
        )

    def process(self, worker: Worker, item: Payload) -> None:
        """Handle one payload (on ``worker``, the robot's own)."""
        robot_id, topic, received = item.robot_id, item.topic, item.received
        reject = self.counts.reject
        msg = decode_payload(self.counts, self.limits, robot_id, topic, item.payload)
        if msg is None:
            return
        session = worker.sessions.get(robot_id)
        if session is None:
            if len(worker.sessions) >= self.per_worker:
                reject(
                    "robot_limit",
                    topic,
                    f"robot {robot_id!r}: {self.config.max_robots} robots already",
                )
                return
            session = self.registry.create(worker, robot_id)
        if session is None:
            reject("no_map", topic, f"robot {robot_id!r}: no map to localize on")
            return
        if session.unbound is not None:  # its map was deleted: seen, but fed nothing
            session.last_seen = received
            reject("no_map", topic, f"robot {robot_id!r}: {session.unbound}")
            return
        jump = session.check_clock(msg.t, received)
        if jump is not None:
            reject(
                "clock_jump",
                jump,
                f"robot {robot_id!r} {topic}: t={msg.t} is over {self.config.max_clock_jump_s} s "
                f"from its latest {session.clock.last_t}",
            )
            return
        session.online = True
        if isinstance(msg, ScanFrame) and not session.uses_scans:  # held for the viewer
            self.counts.scans_unused += 1
            session.on_scan(msg, received)
            return
        self.counts.received[topic] += 1
        _feed(session, msg, received)


def _feed(session: RobotSession, msg: Inbound, received: float) -> None:
    """Hand a decoded message to the session method of its type."""
    if isinstance(msg, Odometry):
        session.on_odometry(msg, received)
    elif isinstance(msg, LandmarkFrame):
        session.on_landmarks(msg, received)
    elif isinstance(msg, VisualFeatures):
        session.on_features(msg, received)
    elif isinstance(msg, ScanFrame):
        session.on_scan(msg, received)
    else:
        session.on_beacons(msg, received)
