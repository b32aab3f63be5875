"""Connects a :class:`~server.bus.base.Bus` to the localization service.

Subscribes to every robot's inbound topics (:data:`server.protocol.topics.INPUT_TOPICS`:
``odom``, ``landmarks``, ``beacons``, ``features`` and ``scan``; raw
payloads go to the service's worker queues: the bus thread only enqueues; a payload over
the bus's ``max_payload_bytes`` is dropped by the bus and counted as rejected
``oversize``), watches robot liveliness,
publishes each new estimate on ``robot/<id>/pose``, answers pose queries, and holds this
server's liveliness token.

Shards (:mod:`server.bus.shards`): the instances of one ``cluster`` share the robots by
rendezvous hashing; this bridge handles only the robots its instance owns. Alone, it owns
them all, exactly as a server without shards. Starting, it reads every robot's latest
pose (the pose subscription, and a query of the owners' pose queryables *before* its own
membership token is declared), so that a robot it comes to own starts from its last
published pose and covariance (:meth:`LocalizationService.adopt`); a robot that moves
away has its session dropped here (:meth:`LocalizationService.drop`). Poses carry the
shard and its ownership epoch; the pose queryable answers only for owned robots.

Subscriptions, two modes. The default (``per_robot=False``): the inbound wildcards
``robot/*/<topic>`` stay, and a sample of a robot owned elsewhere is dropped on its key
before any decoding (counted in :attr:`BusBridge.not_owned`). It is the default because
robots without a liveliness token (replayers, foreign clients) keep working and a lone
server receives what it always did; the price is that every instance receives the whole
fleet's inbound traffic (a copy out of zenoh and a key check per sample, no decode).
``per_robot=True`` (setting ``shard_subscriptions=per_robot``): no wildcards; each owned
robot that holds a liveliness token gets subscriptions of its own
(:mod:`server.bus.robot_subs`), declared when it becomes owned or its token appears and
undeclared when it moves away or its token goes; a robot without a token is served by
no instance in this mode.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

import numpy as np

from server.bus.base import Bus, Closeable, Sample, close_all
from server.bus.keyexpr import intersects
from server.bus.robot_subs import RobotSubscriptions
from server.bus.shards import Shards
from server.protocol.cluster_auth import ClusterKey
from server.protocol.keys import Keys
from server.protocol.messages import (
    PoseMode,
    PoseReport,
    ProtocolError,
    decode,
    encode,
    encoding_of,
    f64,
)
from server.protocol.topics import INPUT_TOPICS
from server.service.fleet import remote_pose
from server.service.service import LocalizationService
from server.service.session import Snapshot

log = logging.getLogger("beaconloc.bridge")
POSE_ENCODING = encoding_of(PoseReport)


def pose_report(snap: Snapshot, *, shard: str = "", epoch: int = 0) -> PoseReport:
    """The bus message of an estimate, made by ``shard`` at ownership ``epoch``: the best
    mode's mean, the covariance covering the belief, and every mode of the snapshot."""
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
        shard=shard,
        epoch=epoch,
        modes=tuple(
            PoseMode(mean=f64(m.mean), cov=f64(np.asarray(m.cov).reshape(9)), weight=m.weight)
            for m in snap.modes
        ),
    )


class BusBridge:
    """Wires ``bus`` and ``service`` together until :meth:`close`.

    Args:
        bus: the bus.
        service: the localization service.
        keys: the key expressions.
        instance: this server's name (its liveliness tokens, the ``shard`` of its poses).
        cluster: the cluster id its instances share (default "default").
        clock: the wall clock (Unix s), for ownership epochs.
        per_robot: subscribe per owned robot with a token instead of the wildcards (see
            the module doc).
        auth: the cluster key: members are challenged, pose reports signed and only
            signed ones taken (:mod:`server.bus.shards`; None: neither).
        trusted: without ``auth``, whether other instances' tokens are believed.
    """

    def __init__(
        self,
        bus: Bus,
        service: LocalizationService,
        *,
        keys: Keys,
        instance: str,
        cluster: str = "default",
        clock: Callable[[], float] = time.time,
        per_robot: bool = False,
        auth: ClusterKey | None = None,
        trusted: bool = True,
    ) -> None:
        self.bus = bus
        self.service = service
        self.keys = keys
        self.instance = instance
        self.unparsable_keys = 0
        self.not_owned = 0
        """Inbound samples dropped for being of a robot another instance owns."""
        self._decls: list[Closeable] = []
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._closed = False
        self._ownership_listeners: list[Callable[[str, bool], None]] = []
        self.robot_subs: RobotSubscriptions | None = None
        if per_robot:
            self.robot_subs = RobotSubscriptions(bus, keys, self._on_sample, self._oversize_of)
        self.shards = Shards(
            bus,
            keys,
            cluster=cluster,
            instance=instance,
            on_gained=self._gained,
            on_lost=self._lost,
            clock=clock,
            auth=auth,
            trusted=trusted,
        )
        self._decls.append(bus.subscribe(keys.all_robots("pose"), self._on_pose))
        for sample in bus.get(keys.all_robots("pose")):
            self._on_pose(sample)
        self._decls.append(bus.watch_liveliness(keys.all_robots("alive"), self._on_alive))
        self.shards.start()
        for topic in () if per_robot else INPUT_TOPICS:
            self._decls.append(
                bus.subscribe(
                    keys.all_robots(topic), self._on_sample, on_oversize=self._oversize_of(topic)
                )
            )
        self._decls.append(bus.queryable(keys.all_robots("pose"), self._on_query))
        self._decls.append(bus.liveliness_token(keys.server_alive(instance)))
        service.add_listener(self._on_snapshot)

    def _on_sample(self, sample: Sample) -> None:
        parsed = self.keys.parse_robot(sample.key)
        if parsed is None:
            with self._lock:
                self.unparsable_keys += 1
            self.service.reject("bad_key", "robot_key", f"key {sample.key[:200]!r}")
            return
        robot_id, topic = parsed
        if not self.shards.owns(robot_id):
            with self._lock:
                self.not_owned += 1
            return
        self.service.ingest(robot_id, topic, sample.payload)

    def _oversize_of(self, topic: str) -> Callable[[str, int], None]:
        def on_oversize(key: str, size: int) -> None:
            # The bus dropped the payload, over its cap: never copied, never queued.
            self.service.reject("oversize", topic, f"key {key[:200]!r}: payload of {size} bytes")

        return on_oversize

    def _on_alive(self, key: str, alive: bool) -> None:
        parsed = self.keys.parse_robot(key)
        if parsed is None:
            return
        robot_id = parsed[0]
        with self._lock:
            if alive:
                self._alive.add(robot_id)
            else:
                self._alive.discard(robot_id)
        if self.shards.owns(robot_id):
            self.service.robot_liveliness(robot_id, alive)
            if self.robot_subs is not None:
                self.robot_subs.want(robot_id, alive)

    def _on_pose(self, sample: Sample) -> None:
        try:
            report = decode(PoseReport, sample.payload)
        except ProtocolError as err:  # dropped: never a fleet read's or a hand-over's
            self.service.reject(
                "bad_pose_report", err.kind, f"key {sample.key[:200]!r}: {str(err)[:200]}"
            )
            return
        if self.keys.parse_robot(sample.key) != (report.robot_id, "pose"):
            return
        why = self.shards.on_pose(report)
        if why is not None:  # unsigned, forged, or from the future: never served
            kind = why if why in ("unsigned", "forged") else "bad_value"
            self.service.reject(
                "bad_pose_report", kind, f"key {sample.key[:200]!r}: {why} (shard {report.shard!r})"
            )

    def owns(self, robot_id: str) -> bool:
        """Whether this instance owns ``robot_id`` (alone: every robot; thread-safe)."""
        return self.shards.owns(robot_id)

    def add_ownership_listener(self, listener: Callable[[str, bool], None]) -> None:
        """Call ``listener(robot_id, owned)`` after a robot is gained (its hand-over
        queued) or lost (its session dropped), e.g. the ROS 2 adapter's. It runs under the
        shards' lock: it must only queue work."""
        self._ownership_listeners.append(listener)

    def _tell(self, robot_id: str, owned: bool) -> None:
        for listener in self._ownership_listeners:
            try:
                listener(robot_id, owned)
            except Exception:
                log.exception("ownership listener failed")

    def _gained(self, robot_id: str, report: PoseReport | None) -> None:
        """A robot became this instance's (under the shards' lock: only queue work). A
        report of a robot its owner had lost is no start: the robot spreads globally.

        The filter resumes from one Gaussian: the report's ``mean`` (the best mode's) and
        ``cov`` (the covariance covering every mode). The other modes are not seeded as
        clusters of their own; their spread is inside that covariance, so an ambiguous
        robot resumes wide rather than sure of its best hypothesis."""
        if report is not None and report.health != "lost":
            pose = remote_pose(report)
            self.service.adopt(robot_id, pose.mean.tolist(), pose.cov.tolist(), map_id=pose.map_id)
        with self._lock:
            alive = robot_id in self._alive
        if alive:
            self.service.robot_liveliness(robot_id, True)
            if self.robot_subs is not None:
                self.robot_subs.want(robot_id, True)
        self._tell(robot_id, True)

    def _lost(self, robot_id: str) -> None:
        if self.robot_subs is not None:
            self.robot_subs.want(robot_id, False)
        self.service.drop(robot_id)
        self._tell(robot_id, False)

    def _report(self, snap: Snapshot) -> PoseReport:
        return self.shards.sign(
            pose_report(snap, shard=self.instance, epoch=self.shards.epoch(snap.robot_id))
        )

    def _on_snapshot(self, snap: Snapshot) -> None:
        if self._closed or not self.shards.owns(snap.robot_id):
            return
        try:
            self.bus.publish(
                self.keys.robot(snap.robot_id, "pose"),
                encode(self._report(snap)),
                encoding=POSE_ENCODING,
            )
        except Exception:
            log.exception("publishing the pose of %s failed", snap.robot_id)

    def _on_query(self, key_expr: str) -> list[Sample]:
        out = []
        for robot_id in self.service.robot_ids():
            key = self.keys.robot(robot_id, "pose")
            if not intersects(key_expr, key) or not self.shards.owns(robot_id):
                continue
            snap = self.service.pose(robot_id)
            if snap is not None:
                out.append(Sample(key, encode(self._report(snap)), POSE_ENCODING))
        return out

    def close(self) -> None:
        self._closed = True
        close_all(self._decls, log)
        if self.robot_subs is not None:
            self.robot_subs.close()
        self.shards.close()
