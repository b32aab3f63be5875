"""Connects a :class:`~server.bus.base.Bus` to the localization service.

Subscribes to every robot's inbound topics (:data:`server.protocol.topics.INPUT_TOPICS`:
``odom``, ``landmarks``, ``beacons`` and ``features``; raw
payloads go to the service's worker queues: the bus thread only enqueues; a payload over
the bus's ``max_payload_bytes`` is dropped by the bus and counted as rejected
``oversize``), watches robot liveliness,
publishes each new estimate on ``robot/<id>/pose``, answers pose queries, and holds this
server's liveliness token.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from server.bus.base import Bus, Closeable, Sample
from server.bus.keyexpr import intersects
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, encode, encoding_of, f64
from server.protocol.topics import INPUT_TOPICS
from server.service.service import LocalizationService
from server.service.session import Snapshot

log = logging.getLogger("beaconloc.bridge")
POSE_ENCODING = encoding_of(PoseReport)


def pose_report(snap: Snapshot) -> PoseReport:
    """The bus message of an estimate."""
    return PoseReport(
        robot_id=snap.robot_id,
        seq=snap.seq,
        t=snap.t,
        mean=f64(snap.mean),
        cov=f64(np.asarray(snap.cov).reshape(9)),
        position_std=snap.position_std,
        heading_std=snap.heading_std,
        health=snap.health,
        n_particles=snap.n_particles,
        map_id=snap.map_id,
        server_time=snap.server_time,
    )


class BusBridge:
    """Wires ``bus`` and ``service`` together until :meth:`close`."""

    def __init__(
        self, bus: Bus, service: LocalizationService, *, keys: Keys, instance: str
    ) -> None:
        self.bus = bus
        self.service = service
        self.keys = keys
        self.unparsable_keys = 0
        self._decls: list[Closeable] = []
        self._lock = threading.Lock()
        for topic in INPUT_TOPICS:
            self._decls.append(
                bus.subscribe(
                    keys.all_robots(topic), self._on_sample, on_oversize=self._oversize_of(topic)
                )
            )
        self._decls.append(bus.watch_liveliness(keys.all_robots("alive"), self._on_alive))
        self._decls.append(bus.queryable(keys.all_robots("pose"), self._on_query))
        self._decls.append(bus.liveliness_token(keys.server_alive(instance)))
        service.add_listener(self._on_snapshot)
        self._closed = False

    def _on_sample(self, sample: Sample) -> None:
        parsed = self.keys.parse_robot(sample.key)
        if parsed is None:
            with self._lock:
                self.unparsable_keys += 1
            self.service.reject("bad_key", "robot_key", f"key {sample.key[:200]!r}")
            return
        robot_id, topic = parsed
        self.service.ingest(robot_id, topic, sample.payload)

    def _oversize_of(self, topic: str) -> Callable[[str, int], None]:
        def on_oversize(key: str, size: int) -> None:
            # The bus dropped the payload, over its cap: never copied, never queued.
            self.service.reject("oversize", topic, f"key {key[:200]!r}: payload of {size} bytes")

        return on_oversize

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_robot(key)
        if parsed is not None:
            self.service.robot_liveliness(parsed[0], alive)

    def _on_snapshot(self, snap: Snapshot) -> None:
        if self._closed:
            return
        try:
            self.bus.publish(
                self.keys.robot(snap.robot_id, "pose"),
                encode(pose_report(snap)),
                encoding=POSE_ENCODING,
            )
        except Exception:
            log.exception("publishing the pose of %s failed", snap.robot_id)

    def _on_query(self, key_expr: str) -> list[Sample]:
        out = []
        for robot_id in self.service.robot_ids():
            key = self.keys.robot(robot_id, "pose")
            if not intersects(key_expr, key):
                continue
            snap = self.service.pose(robot_id)
            if snap is not None:
                out.append(Sample(key, encode(pose_report(snap)), POSE_ENCODING))
        return out

    def close(self) -> None:
        self._closed = True
        for d in reversed(self._decls):
            try:
                d.close()
            except Exception:
                log.exception("undeclaring failed")
        self._decls.clear()
