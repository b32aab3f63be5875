"""ROS 2 robots on the bus: the rmw_zenoh adapter of the localization service (issue 16).

A ROS 2 robot whose ``rmw_zenoh_cpp`` connects to the same Zenoh router as this server
is served without a bridge process. Per configured robot namespace ``<ns>`` (robot id:
the namespace without its ``/``, e.g. ``/robot1`` → ``robot1``; the root namespace ``/``,
nav2's single-robot layout with ``/amcl_pose`` and ``/tf``, is robot ``root``):

===========================  =============================================  ==========
topic                        type                                           direction
===========================  =============================================  ==========
``<ns>/odom``                ``nav_msgs/msg/Odometry``                      in
``<ns>/landmarks``           ``beaconloc_msgs/msg/LandmarkReadings``        in
``<ns>/beacons``             ``beaconloc_msgs/msg/BeaconDetections``        in
``<ns>/initialpose``         ``geometry_msgs/msg/PoseWithCovarianceStamped``  in
``<ns>/scan``                ``sensor_msgs/msg/LaserScan``                  in
``<ns>/tf_static``, ``tf``   ``tf2_msgs/msg/TFMessage``: the robot's frames  in
``<ns>/amcl_pose``           ``geometry_msgs/msg/PoseWithCovarianceStamped``  out
``<ns>/particle_cloud``      ``nav2_msgs/msg/ParticleCloud``                out
``<ns>/tf`` (``tf_topic``)   ``tf2_msgs/msg/TFMessage``: ``map → odom``     out
===========================  =============================================  ==========

* Inbound messages are turned into the service's own messages and go through
  :meth:`LocalizationService.ingest` — the native path's decoding, bounds, plausibility
  checks and rejection counting. Odometry poses become increments aligned with the
  readings' stamps (:mod:`server.protocol.ros2.odometry`). A payload that is no CDR of its
  type is rejected ``malformed/undecodable``; a key whose type hash is not this server's
  ``bad_key/ros2_type_hash``.
* ``initialpose`` (RViz's "2D Pose Estimate") relocalizes through
  :meth:`LocalizationService.relocalize` in mode ``pose`` — the same checks as REST; a
  refused one is counted ``refused/initialpose``. It is a write: restrict who may publish
  on ``<domain>/<ns>/initialpose/**`` with the router's ACL.
* Outbound, after each estimate: ``amcl_pose`` (the 6×6 covariance filled from the 3×3
  of (x, y, yaw)), ``particle_cloud`` (at most ``max_particles``, equal weights) and the
  ``map → odom`` transform (REP-105: the estimate composed with the inverse of the odometry
  pose at the estimate's time) on ``<ns>/tf``. As nav2_amcl's, the transform is post-dated by
  ``transform_tolerance``, and the latest one is republished between estimates: on every
  odometry message (stamped at it) and ``tf_rate_hz`` times a second (stamped at the
  robot's clock, its last stamp advanced by the time since), so tf2 lookups up to
  ``transform_tolerance`` past the robot's latest message succeed. Per robot, the stamps
  only increase (tf2 ignores a repeated stamp).
* nav2_amcl's services, over queryables as rmw_zenoh serves them: ``<ns>/amcl/get_state``
  and ``amcl/change_state`` (lifecycle), ``reinitialize_global_localization``,
  ``request_nomotion_update`` and ``set_initial_pose`` (REST's relocalize checks).
  A ``LaserScan`` on ``<ns>/scan`` becomes the bus's ``scan`` message
  (:func:`~server.protocol.ros2.convert.laser_scan`) and goes to
  :meth:`LocalizationService.ingest` like a native robot's, validated there by the bus
  decoder; on a map with an occupancy grid the robot's filter uses it, on one without
  the service holds it for the viewer and counts it unused
  (``beaconloc_laser_scans_unused_total``). The laser's pose on the robot is tf's
  ``base_frame`` → the scan's ``header.frame_id``, from the robot's ``tf_static``
  (``tf_topic`` + ``_static``, transient local: a late joiner gets the static transforms)
  and ``tf`` (:mod:`server.protocol.ros2.tf`); until they join the two frames, the
  ``scan_sensor_pose`` setting (counted :attr:`Ros2Adapter.scan_pose_from_setting`).
  Peers of
  an older rmw_zenoh than :data:`SUPPORTED_RMW_ZENOH` are warned about
  (:attr:`Ros2Adapter.older_peers`).
* Namespaces can be added and removed while the adapter runs (:meth:`Ros2Adapter.add_namespace`,
  :meth:`Ros2Adapter.remove_namespace`; REST ``/api/v1/ros2/namespaces``): a robot's
  subscriptions and graph tokens are declared and undeclared with it.
* Liveliness tokens declare one node (``node_name``, namespace ``/``) with a subscription
  or publisher token per topic, so ``ros2 node list`` / ``ros2 topic list`` on the robot
  see it. A robot counts as online while a publisher token of its ``<ns>/odom`` is alive.
* Shards (``ownership``: the :class:`~server.bus.bridge.BusBridge`): every shard may be
  configured with the same namespaces; each serves (subscribes, publishes, declares the
  graph tokens of) only the robots its instance owns, and follows ownership changes on a
  thread of its own: a robot gained is declared (its filter already started from its last
  published pose by the bridge), one lost undeclared. Each shard shows as its own node
  (:func:`node_name_of`).

Samples carry rmw_zenoh's attachment (per-publisher sequence number, source timestamp
and a 16-byte gid). QoS, as nav2_amcl's: ``amcl_pose`` reliable, transient local, keep-last
1 (a late subscriber gets the last pose at once: the publisher keeps it in a cache that
answers transient-local subscriptions' queries, as rmw_zenoh's advanced publisher does);
``particle_cloud`` best effort, keep-last 5 (``SensorDataQoS``); ``tf`` reliable,
keep-last 100 (tf2's broadcaster); subscriptions reliable, volatile, keep-last 10. As in
rmw_zenoh, a publisher blocks on a full link only if it is reliable and keep-all (none of
these): otherwise a subscriber that cannot keep up loses samples and slows no one.

(Over 500 lines: the robots' declarations, their runtime add/remove, the following of
shard ownership and the inbound and outbound handlers share one set of robots, publishers
and locks; split across files, the lock order that keeps add/remove safe against the
bus's threads would be too.)
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np

from server.bus.base import (
    BoundedPool,
    Bus,
    Closeable,
    Publisher,
    PublisherOptions,
    Sample,
    close_all,
)
from server.protocol.ids import check_id
from server.protocol.messages import Odometry, encode
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2 import tf as tfs
from server.protocol.ros2.odometry import OdometryAligner
from server.protocol.ros2.typehash import type_hash
from server.service.service import LocalizationService
from server.service.session import Snapshot

log = logging.getLogger("beaconloc.ros2")

SUB_QOS = wire.Qos(depth=10)
SCAN_QOS = wire.Qos(reliability=wire.BEST_EFFORT, depth=5)
"""nav2_amcl's scan subscription: ``SensorDataQoS()``."""
SUPPORTED_RMW_ZENOH: Final = "rmw_zenoh_cpp >= 0.2.4 (Jazzy), >= 0.6.0 (Rolling)"
"""The releases whose attachment (33 bytes: sequence number, timestamp, gid) this server
speaks. Jazzy 0.2.0-0.2.3 sent a labelled attachment and throw on this one."""
SERVICE_QOS = wire.Qos(depth=10)
"""rmw's ``rmw_qos_profile_services_default``: reliable, volatile, keep-last 10."""
PRIMARY_STATE_INACTIVE, PRIMARY_STATE_ACTIVE = 2, 3
TRANSITION_ACTIVATE, TRANSITION_DEACTIVATE = 3, 4
"""lifecycle_msgs' ids (``State.msg``, ``Transition.msg``)."""
AMCL_POSE_QOS = wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=1)
"""nav2_amcl's ``amcl_pose``: ``QoS(KeepLast(1)).transient_local().reliable()``."""
PARTICLE_CLOUD_QOS = wire.Qos(reliability=wire.BEST_EFFORT, depth=5)
"""nav2_amcl's ``particle_cloud``: ``SensorDataQoS()``."""
TF_QOS = wire.Qos(depth=100)
"""tf2_ros's ``TransformBroadcaster``: reliable, volatile, keep-last 100."""
TF_SUB_QOS = wire.Qos(depth=100)
"""tf2_ros's ``TransformListener`` on ``tf``: ``DynamicListenerQoS``, reliable, volatile,
keep-last 100."""
TF_STATIC_SUB_QOS = wire.Qos(durability=wire.TRANSIENT_LOCAL, depth=100)
"""tf2_ros's ``TransformListener`` on ``tf_static``: ``StaticListenerQoS``, reliable,
transient local, keep-last 100 (a late joiner gets the static transforms published before
it: rmw_zenoh's advanced subscriber queries the publishers' caches)."""
HEARTBEAT_S = 0.5
"""rmw_zenoh's sporadic heartbeat of a reliable transient-local publisher (500 ms)."""


def publisher_options(qos: wire.Qos) -> PublisherOptions:
    """How rmw_zenoh declares a publisher of ``qos`` (``PublisherData::make``): congestion
    control BLOCK only for reliable + keep-all, DROP otherwise; a transient-local one keeps
    its last ``depth`` samples for late joiners, and, reliable, sends a sporadic heartbeat
    so that they detect a missed last sample."""
    reliable = qos.reliability == wire.RELIABLE
    transient = qos.durability == wire.TRANSIENT_LOCAL
    return PublisherOptions(
        reliable=reliable,
        block=reliable and qos.history == wire.KEEP_ALL,
        cache=qos.depth if transient else 0,
        heartbeat_s=HEARTBEAT_S if transient and reliable else None,
    )


@dataclass(frozen=True)
class Ros2Config:
    """What the adapter serves. The defaults are nav2 bringup's: frames ``map`` and
    ``odom``, and ``tf`` relative to the robot's namespace (``/tf`` for the root robot of
    a single-robot launch, ``<ns>/tf`` for a namespaced one, as nav2's multi-robot
    launch remaps ``/tf`` to ``tf``). Frame ids are templates: ``{robot}`` (the robot id)
    and ``{namespace}`` (the namespace without its leading ``/``; empty for the root),
    e.g. ``{namespace}/odom`` when several robots share one absolute ``/tf``; the
    result is stripped of leading and doubled ``/`` (tf2 frame ids have none)."""

    namespaces: tuple[str, ...]
    domain_id: int = 0
    node_name: str = "beaconloc"
    map_frame: str = "map"
    odom_frame: str = "odom"
    tf_topic: str = "tf"
    max_particles: int = 500
    max_namespaces: int = 1000
    """Robot namespaces served at most (settings and runtime additions together)."""
    transform_tolerance: float = 1.0
    """Seconds the ``map → odom`` transform is post-dated by (nav2_amcl's
    ``transform_tolerance``, default 1.0)."""
    tf_rate_hz: float = 10.0
    """Republications of the latest ``map → odom`` per second between estimates (0: only
    at estimates and odometry messages)."""
    base_frame: str = "base_link"
    """The robot's base frame (nav2_amcl's ``base_frame_id``; a template as the others):
    the frame a laser's pose on the robot is taken in, from tf."""
    scan_sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """The fallback pose ``(x, y, theta)`` of the laser in the robot's base frame (m, m,
    rad), for a ``<ns>/scan`` whose frame tf does not join to ``base_frame`` (yet): a
    ``LaserScan`` does not carry its pose; ``tf_static`` and ``tf`` do."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.transform_tolerance) and self.transform_tolerance >= 0):
            raise ValueError(f"transform_tolerance {self.transform_tolerance} must be >= 0")
        if not (math.isfinite(self.tf_rate_hz) and 0 <= self.tf_rate_hz <= 1000):
            raise ValueError(f"tf_rate_hz {self.tf_rate_hz} must be in [0, 1000]")


class NamespaceConflict(ValueError):
    """The namespace, or another with the same robot id, is served already."""


class NamespaceNotServed(KeyError):
    """The namespace is not served."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class Ownership(Protocol):
    """Which robots this instance serves, and news of changes (the bus bridge's shards)."""

    def owns(self, robot_id: str) -> bool:
        """Whether this instance owns ``robot_id`` now (thread-safe)."""

    def add_ownership_listener(self, listener: Callable[[str, bool], None]) -> None:
        """Call ``listener(robot_id, owned)`` when a robot is gained or lost. It runs
        under the ownership's lock, on any thread: it must only queue work."""


def node_name_of(instance: str | None, configured: str | None = None) -> str:
    """The ROS node name of a server: ``configured`` if given; else ``beaconloc`` for a
    server alone (``instance`` None) and ``beaconloc_<instance>`` for a shard, the
    instance's characters outside ``[A-Za-z0-9_]`` replaced by ``_`` (``s-1`` →
    ``beaconloc_s_1``)."""
    if configured:
        return wire.check_name(configured, "node name")
    if instance is None:
        return "beaconloc"
    return wire.check_name("beaconloc_" + re.sub(r"[^A-Za-z0-9_]", "_", instance), "node name")


def robot_id_of(namespace: str) -> str:
    """The robot id of a namespace: ``/robot1`` → ``robot1``, ``/fleet/r1`` → ``fleet_r1``,
    ``/`` → ``root`` (ValueError for one :func:`wire.check_robot_namespace` refuses)."""
    ns = wire.check_robot_namespace(namespace)
    return check_id(wire.namespace_robot_id(ns), f"robot id of namespace {ns!r}")


@dataclass
class _Endpoint:
    """One publisher: its topic, type, data key, token and bus publisher; ``lock`` orders
    its sequence numbers (one robot's, never shared by robots)."""

    fq_name: str
    type_name: str
    key: str
    token: wire.Token
    gid: bytes
    publisher: Publisher
    seq: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Robot:
    """One ROS robot's state in the adapter (touched on the bus thread, the worker's
    listener thread and the initial-pose thread: guarded by ``lock``)."""

    def __init__(self, robot_id: str, namespace: str) -> None:
        self.id = robot_id
        self.namespace = namespace
        self.lock = threading.Lock()
        self.odometry = OdometryAligner()
        self.seq = {"odom": 0, "landmarks": 0, "beacons": 0, "scan": 0}
        self.odom_publishers: set[str] = set()
        self.decls: list[Closeable] = []
        """Its subscriptions and its publishers' tokens (undeclared when it is removed)."""
        self.removed = False
        self.active = True
        """Its lifecycle state (``amcl/change_state``): inactive, its inputs are dropped
        and no output is published."""
        self.correction: tuple[float, float, float] | None = None
        """The latest ``map → odom`` (x, y, yaw), None before the first estimate."""
        self.clock_at: tuple[float, float] | None = None
        """(the robot's latest stamp, this process's monotonic clock then)."""
        self.tf_stamp = -math.inf
        """The stamp of the latest ``map → odom`` published (the robot's clock)."""
        self.tf = tfs.TfTree()
        """Its own frames' latest transforms, from ``tf_static`` and ``tf``."""
        self.scan_pose_source: str | None = None
        """Where its laser's pose came from at its latest scan (``tf``, ``setting``),
        logged when it changes."""

    def next_seq(self, topic: str) -> int:
        self.seq[topic] += 1
        return self.seq[topic]


class Ros2Adapter:
    """Serves ROS 2 robots (rmw_zenoh) on ``bus`` until :meth:`close`.

    Args:
        bus: a bus whose publish takes attachments (:class:`~server.bus.zenoh_bus.ZenohBus`,
            :class:`~server.bus.memory.InMemoryBus`).
        service: the localization service (its ingest, relocalize and listeners).
        config: namespaces, domain, node name, frames.
        zid: this session's Zenoh id (hex), named in the liveliness tokens.
        clock: the wall clock (Unix s) of the attachments' source timestamps.
        monotonic: the clock (s) that advances a robot's latest stamp for the
            ``map → odom`` republished between its messages.
        ownership: with shards, which robots this instance owns (the bus bridge): only
            those of the namespaces are served, and ownership changes are followed.
            None: every namespace is served.
    """

    def __init__(
        self,
        bus: Bus,
        service: LocalizationService,
        config: Ros2Config,
        *,
        zid: str,
        clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
        ownership: Ownership | None = None,
    ) -> None:
        self.bus = bus
        self.service = service
        self.config = config
        self.clock = clock
        self.monotonic = monotonic
        self.zid = zid
        self._decls: list[Closeable] = []
        self._ownership = ownership
        self._configured: dict[str, str] = {}
        """Every namespace configured, robot id → namespace (owned here or not)."""
        self._robots: dict[str, _Robot] = {}
        """The robots served here now (their namespaces' robots this instance owns)."""
        self.not_owned = 0
        """Inbound samples dropped for being of a robot another instance owns."""
        self._by_odom_topic: dict[str, _Robot] = {}
        self._pubs: dict[tuple[str, str], _Endpoint] = {}
        self._entity_ids = iter(range(1, 1 << 62))
        self._closed = False
        self.initial_poses = 0
        """Initial poses applied (relocalizations)."""
        self.older_peers: dict[str, str] = {}
        """Peers seen speaking an older rmw_zenoh than :data:`SUPPORTED_RMW_ZENOH`: their
        zid (or publisher key) → why (warned once each)."""
        self.laser_scans = 0
        """``LaserScan`` messages received and handed to the service (which validates
        them, and uses them on a map with a grid or holds them unused)."""
        self.scan_pose_from_tf = 0
        """Scans whose laser pose on the robot came from tf (base frame → scan frame)."""
        self.scan_pose_from_setting = 0
        """Scans whose laser pose was the ``scan_sensor_pose`` fallback: tf did not (yet)
        join their frame to the base frame."""
        self.tf_messages = 0
        """``TFMessage`` samples kept (``tf_static`` and ``tf``; refused ones are counted
        rejected ``malformed/tf`` or ``refused/tf``)."""
        self._own_gids: set[bytes] = set()
        """The gids of this adapter's publishers (its own ``map → odom`` is not read back)."""
        self.service_calls: dict[str, int] = {}
        """Service requests answered, by service (``amcl/get_state``, ...)."""
        self._service_pool = BoundedPool(2, 64, name="beaconloc-ros2-srv")
        """The threads of the services that relocalize (they wait for a worker)."""
        self._initial: queue.Queue[tuple[_Robot, Any] | None] = queue.Queue(maxsize=64)
        self._node = wire.Token(
            domain_id=config.domain_id,
            zid=zid,
            node_id="0",
            entity_id="0",
            kind=wire.NODE,
            namespace="/",
            node_name=wire.check_name(config.node_name, "node name"),
        )
        self._handlers: dict[str, tuple[str, Callable[[_Robot, Any], None]]] = {
            "odom": (it.ODOMETRY, self._on_odometry),
            "landmarks": (it.LANDMARK_READINGS, self._on_landmarks),
            "beacons": (it.BEACON_DETECTIONS, self._on_beacons),
            "initialpose": (it.POSE_WITH_COVARIANCE_STAMPED, self._on_initial_pose),
            "scan": (it.LASER_SCAN, self._on_scan),
        }
        # nav2_amcl's services (its node's lifecycle ones under amcl/): name, type, handler,
        # whether it waits for the robot's worker (then on the services' pool)
        self._services: tuple[tuple[str, str, Callable[[_Robot, Any], Any], bool], ...] = (
            ("amcl/get_state", it.GET_STATE, self._get_state, False),
            ("amcl/change_state", it.CHANGE_STATE, self._change_state, False),
            ("reinitialize_global_localization", it.EMPTY_SRV, self._global_localization, True),
            ("request_nomotion_update", it.EMPTY_SRV, self._nomotion_update, False),
            ("set_initial_pose", it.SET_INITIAL_POSE, self._set_initial_pose, True),
        )
        self._ns_lock = threading.RLock()  # add/remove (REST threads) against each other
        # the odom topics' tokens and robots, against the bus's liveliness thread: held
        # briefly, never across a bus call (a declaration may call back on another thread)
        self._tokens_lock = threading.Lock()
        self._odom_tokens: dict[str, set[str]] = {}  # alive foreign publishers, by odom topic
        self._moves: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._mover: threading.Thread | None = None
        self._thread: threading.Thread | None = None
        self._tf_stop = threading.Event()
        self._tf_thread: threading.Thread | None = None
        try:
            self._start(ownership)
        except BaseException:
            # a namespace refused (NamespaceConflict, a bad one) or a bus call failed:
            # nothing declared so far stays live or keeps feeding the service
            self.close()
            raise

    def _start(self, ownership: Ownership | None) -> None:
        """Declare the node, the configured namespaces and the liveliness watch, start the
        threads and listen to the service (:meth:`close` undoes what was done)."""
        bus, config = self.bus, self.config
        self._decls.append(bus.liveliness_token(self._node.key()))
        if ownership is not None:  # before the namespaces: no gain between check and hook
            ownership.add_ownership_listener(self._on_ownership)
            self._mover = threading.Thread(
                target=self._follow_ownership, name="beaconloc-ros2-ownership", daemon=True
            )
            self._mover.start()
        for namespace in config.namespaces:
            self.add_namespace(namespace)
        self._decls.append(
            bus.watch_liveliness(wire.domain_tokens(config.domain_id), self._on_token)
        )
        self._thread = threading.Thread(
            target=self._initial_poses, name="beaconloc-ros2-initialpose", daemon=True
        )
        self._thread.start()
        if config.tf_rate_hz > 0:
            self._tf_thread = threading.Thread(
                target=self._republish_tf, name="beaconloc-ros2-tf", daemon=True
            )
            self._tf_thread.start()
        self.service.add_listener(self._on_snapshot)

    # ------------------------------------------------------------------ namespaces
    def add_namespace(self, namespace: str) -> str:
        """Start serving the robot of ``namespace``: declare its subscriptions and its
        publishers' graph tokens (its ``tf`` publisher and services among them).
        With shards, only if this instance owns the robot; otherwise the namespace is
        kept, and served once the robot comes here.

        Args:
            namespace: a ROS namespace, e.g. ``/robot1`` or ``fleet/r1/`` (normalized by
                :func:`~server.protocol.ros2.wire.check_robot_namespace`).

        Returns:
            The robot id (``/robot1`` → ``robot1``). ValueError for a namespace that is
            not a robot's; :class:`NamespaceConflict` (a ValueError) if it is served
            already or another namespace has the same robot id.
        """
        ns = wire.check_robot_namespace(namespace)
        rid = robot_id_of(ns)
        with self._ns_lock:
            if self._closed:
                raise RuntimeError("the ROS 2 adapter is closed")
            if rid in self._configured:
                served = self._configured[rid]
                raise NamespaceConflict(
                    f"namespace {ns!r} is served already"
                    if served == ns
                    else f"namespace {ns!r}: robot {rid!r} is served already as {served!r}"
                )
            if len(self._configured) >= self.config.max_namespaces:
                raise NamespaceConflict(
                    f"namespace {ns!r}: {self.config.max_namespaces} namespaces are served "
                    "already (the most this adapter serves)"
                )
            if self._owns(rid):
                self._activate(ns, rid)
            self._configured[rid] = ns
        log.info(
            "ROS 2: serving %s (robot %s)%s",
            ns,
            rid,
            "" if rid in self._robots else " once this instance owns it",
        )
        return rid

    def remove_namespace(self, namespace: str) -> str:
        """Stop serving the robot of ``namespace``: undeclare its subscriptions and its
        graph tokens (its ``tf`` publisher's and services' too). The service keeps the
        robot (its map, its last estimate); it is offline unless native messages come.

        Args:
            namespace: as given to :meth:`add_namespace` (normalized the same way).

        Returns:
            The robot id. ValueError for a bad namespace; :class:`NamespaceNotServed`
            (a KeyError) if it is not served.
        """
        ns = wire.check_robot_namespace(namespace)
        rid = robot_id_of(ns)
        with self._ns_lock:
            if self._configured.get(rid) != ns:
                raise NamespaceNotServed(f"namespace {ns!r} is not served")
            del self._configured[rid]
            was_online = self._deactivate(rid)
        if was_online:
            self.service.robot_liveliness(rid, False)
        log.info("ROS 2: no longer serving %s (robot %s)", ns, rid)
        return rid

    @property
    def namespaces(self) -> dict[str, str]:
        """The namespaces configured, ``{namespace: robot id}``, in the order they were
        added (with shards: every shard's, served here or by another)."""
        with self._ns_lock:
            return {ns: rid for rid, ns in self._configured.items()}

    @property
    def served(self) -> dict[str, str]:
        """The namespaces served here now, ``{namespace: robot id}`` (alone: all of them;
        with shards: those whose robots this instance owns)."""
        with self._tokens_lock:
            return {r.namespace: r.id for r in self._robots.values()}

    def _owns(self, robot_id: str) -> bool:
        return self._ownership is None or self._ownership.owns(robot_id)

    def _activate(self, ns: str, rid: str) -> None:
        """Declare the robot's subscriptions and publishers (under ``_ns_lock``)."""
        robot = _Robot(rid, ns)
        cfg = self.config
        try:
            for topic, (type_name, handler) in self._handlers.items():
                self._subscribe(robot, topic, type_name, handler)
            # the robot's own frames (where its laser is), as tf2's listener subscribes
            self._subscribe(robot, cfg.tf_topic, it.TF_MESSAGE, self._on_tf, qos=TF_SUB_QOS)
            self._subscribe(
                robot,
                cfg.tf_topic + "_static",
                it.TF_MESSAGE,
                self._on_tf,
                qos=TF_STATIC_SUB_QOS,
            )
            self._publisher(robot, "amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED, AMCL_POSE_QOS)
            self._publisher(robot, "particle_cloud", it.PARTICLE_CLOUD, PARTICLE_CLOUD_QOS)
            # a /tf publisher of its own, even on a /tf shared by robots: no publisher (and
            # no lock) is shared by two robots (rclcpp allows several per topic and node)
            self._publisher(robot, cfg.tf_topic, it.TF_MESSAGE, TF_QOS)
            for name, srv, handler, slow in self._services:
                self._serve(robot, name, srv, handler, slow=slow)
        except Exception:
            robot.removed = True
            self._drop_publishers(rid)
            self._undeclare(robot.decls)
            raise
        odom_topic = wire.fully_qualified(ns, "odom")
        with self._tokens_lock, robot.lock:
            robot.odom_publishers = set(self._odom_tokens.get(odom_topic, ()))
            self._robots[rid] = robot
            self._by_odom_topic[odom_topic] = robot
            online = bool(robot.odom_publishers)
        if online:  # its driver was up before it was added (or came here)
            self.service.robot_liveliness(rid, True)

    def _drop_publishers(self, rid: str) -> None:
        """Forget the robot's publishers (and their gids)."""
        for k in [k for k in self._pubs if k[0] == rid]:
            endpoint = self._pubs.pop(k)
            with self._tokens_lock:
                self._own_gids.discard(endpoint.gid)

    def _deactivate(self, rid: str) -> bool:
        """Undeclare the robot's subscriptions and publishers if it is served here (under
        ``_ns_lock``); whether its odometry publisher had made it online."""
        with self._tokens_lock:
            robot = self._robots.pop(rid, None)
            if robot is None:
                return False
            self._by_odom_topic.pop(wire.fully_qualified(robot.namespace, "odom"), None)
        with robot.lock:
            robot.removed = True
            was_online = bool(robot.odom_publishers)
            robot.odom_publishers.clear()
        self._drop_publishers(rid)
        self._undeclare(robot.decls)
        return was_online

    # ------------------------------------------------------------------ shards
    def _on_ownership(self, robot_id: str, owned: bool) -> None:
        # under the shards' lock: only queue (the thread reads the ownership itself)
        if not self._closed:
            self._moves.put(robot_id)

    def _follow_ownership(self) -> None:
        """Bring each robot whose ownership changed to its current state: declared if
        it is configured and owned here, undeclared otherwise."""
        while True:
            rid = self._moves.get()
            if rid is None:
                return
            try:
                with self._ns_lock:
                    if self._closed:
                        return
                    ns = self._configured.get(rid)
                    owned = ns is not None and self._owns(rid)
                    if ns is not None and owned and rid not in self._robots:
                        self._activate(ns, rid)
                        log.info("ROS 2: robot %s came here; serving %s", rid, ns)
                    elif not owned and rid in self._robots:
                        # the bridge dropped its session: no offline news for the service
                        self._deactivate(rid)
                        log.info("ROS 2: robot %s moved to another instance", rid)
            except Exception:  # a closed bus, say: the robot stays as it was
                log.exception("following the ownership of %s failed", rid)

    def settled(self) -> bool:
        """Whether every configured namespace is served exactly when its robot is owned
        here (no ownership change waits to be applied)."""
        with self._ns_lock:
            return all(
                (rid in self._robots) == self._owns(rid) for rid in self._configured
            ) and all(rid in self._configured for rid in self._robots)

    def _undeclare(self, decls: list[Closeable]) -> None:
        """Close ``decls`` (data declarations first, tokens last) and empty the list."""
        ordered = sorted(decls, key=lambda d: "token" not in repr(d))  # closed last to first
        decls.clear()
        close_all(ordered, log)

    # ------------------------------------------------------------------ declarations
    def _endpoint(
        self, kind: str, fq_name: str, type_name: str, qos: wire.Qos
    ) -> tuple[wire.Token, str]:
        """The graph token and the data key of an endpoint (nothing declared)."""
        token = wire.Token(
            domain_id=self.config.domain_id,
            zid=self.zid,
            node_id=self._node.node_id,
            entity_id=str(next(self._entity_ids)),
            kind=kind,
            namespace="/",
            node_name=self._node.node_name,
            topic=fq_name,
            type_name=type_name,
            type_hash=type_hash(type_name),
            qos=qos,
        )
        key = wire.topic_key(self.config.domain_id, fq_name, type_name, type_hash(type_name))
        return token, key

    def _subscribe(
        self,
        robot: _Robot,
        topic: str,
        type_name: str,
        handler: Callable[[_Robot, Any], None],
        *,
        qos: wire.Qos | None = None,
    ) -> None:
        """Subscribe ``robot`` to ``topic`` as rmw_zenoh does (``qos``: by default
        ``SUB_QOS``, ``SCAN_QOS`` for ``scan``): ``handler(robot, msg)`` gets each decoded
        message. A transient-local ``qos`` is an advanced subscription that queries the
        publishers' caches for their last ``depth`` samples (late joiners). ``tf``
        topics (type ``TFMessage``) are kept while the robot is inactive (they are its
        shape, not inputs), and this adapter's own samples on them are dropped."""
        fq = wire.fully_qualified(robot.namespace, topic)
        if qos is None:
            qos = SCAN_QOS if topic == "scan" else SUB_QOS
        is_tf = type_name == it.TF_MESSAGE
        kind = "tf" if is_tf else topic
        history = qos.depth if qos.durability == wire.TRANSIENT_LOCAL else 0
        token, key = self._endpoint(wire.SUBSCRIPTION, fq, type_name, qos)
        any_hash = key.rsplit("/", 1)[0] + "/*"
        expected = type_hash(type_name)

        def on_sample(sample: Sample) -> None:
            if self._closed or robot.removed or not (robot.active or is_tf):
                return
            if is_tf and self._from_self(sample):
                return
            if not self._owns(robot.id):  # lost, its undeclaration still queued
                with self._tokens_lock:
                    self.not_owned += 1
                return
            if sample.attachment is not None and len(sample.attachment) != wire.ATTACHMENT_SIZE:
                self._older_peer(sample.key, "a labelled attachment (rmw_zenoh < 0.2.4)")
            got = sample.key.rsplit("/", 1)[-1]
            if got != expected:
                self.service.reject(
                    "bad_key", "ros2_type_hash", f"{sample.key[:200]!r}: expected {expected}"
                )
                return
            try:
                msg = cdr.decode(sample.payload, type_name)
            except cdr.CdrError as err:
                self.service.reject("malformed", "undecodable", f"robot {robot.id!r} {fq}: {err}")
                return
            handler(robot, msg)

        def on_oversize(key: str, size: int) -> None:
            self.service.reject("oversize", kind, f"key {key[:200]!r}: payload of {size} bytes")

        robot.decls.append(
            self.bus.subscribe(any_hash, on_sample, on_oversize=on_oversize, history=history)
        )
        robot.decls.append(self.bus.liveliness_token(token.key()))

    def _from_self(self, sample: Sample) -> bool:
        """Whether ``sample`` was sent by one of this adapter's publishers (its gid)."""
        if sample.attachment is None or len(sample.attachment) != wire.ATTACHMENT_SIZE:
            return False
        try:
            gid = wire.Attachment.decode(sample.attachment).gid
        except wire.WireError:
            return False
        with self._tokens_lock:
            return gid in self._own_gids

    def _publisher(self, robot: _Robot, topic: str, type_name: str, qos: wire.Qos) -> None:
        fq = wire.fully_qualified(robot.namespace, topic)
        decls = robot.decls
        token, key = self._endpoint(wire.PUBLISHER, fq, type_name, qos)
        # as rmw_zenoh: the publisher (and its cache) first, then its graph token
        publisher = self.bus.declare_publisher(key, publisher_options(qos))
        decls.append(publisher)
        decls.append(self.bus.liveliness_token(token.key()))
        endpoint = _Endpoint(fq, type_name, key, token, wire.gid_of(token.key()), publisher)
        self._pubs[robot.id, topic] = endpoint
        with self._tokens_lock:
            self._own_gids.add(endpoint.gid)

    def _serve(
        self,
        robot: _Robot,
        name: str,
        srv: str,
        handler: Callable[[_Robot, Any], Any],
        *,
        slow: bool,
    ) -> None:
        """Declare the service ``name`` of ``robot`` (rmw_zenoh's layout: a queryable on
        the service's data key, an ``SS`` token): a request's CDR is decoded as
        ``<srv>_Request``, ``handler(robot, request)`` gives the ``<srv>_Response``, and
        the reply's attachment is the request's (its sequence number and client gid,
        with a new source timestamp), as rmw_zenoh's service server answers. A request
        that is no CDR of its type, or that ``handler`` refuses (ValueError, as REST
        refuses it), gets an error reply and is counted rejected."""
        fq = wire.fully_qualified(robot.namespace, name)
        token, key = self._endpoint(wire.SERVICE, fq, srv, SERVICE_QOS)

        def answer(payload: bytes, attachment: bytes | None) -> tuple[bytes, bytes | None]:
            if self._closed or robot.removed:
                raise RuntimeError(f"{fq}: not served")
            try:
                request = cdr.decode(payload, f"{srv}_Request")
                asked = wire.Attachment.decode(attachment or b"")
            except (cdr.CdrError, wire.WireError) as err:
                self.service.reject("malformed", "undecodable", f"{fq}: {err}")
                raise
            try:
                response = handler(robot, request)
            except Exception as err:
                self.service.reject("refused", "service", f"robot {robot.id!r} {fq}: {err}")
                raise
            with self._tokens_lock:
                self.service_calls[name] = self.service_calls.get(name, 0) + 1
            reply = wire.Attachment(asked.sequence_number, int(self.clock() * 1e9), asked.gid)
            return cdr.encode(response, f"{srv}_Response"), reply.encode()

        pool = self._service_pool if slow else None
        robot.decls.append(self.bus.service(key, answer, pool=pool))
        robot.decls.append(self.bus.liveliness_token(token.key()))

    def _get_state(self, robot: _Robot, _request: Any) -> Any:
        """lifecycle_msgs/srv/GetState: ``active`` (amcl's state once brought up), or
        ``inactive`` after a deactivate transition."""
        state = cdr.msg_class("lifecycle_msgs/msg/State")
        if robot.active:
            current = state(id=PRIMARY_STATE_ACTIVE, label="active")
        else:
            current = state(id=PRIMARY_STATE_INACTIVE, label="inactive")
        return cdr.msg_class(f"{it.GET_STATE}_Response")(current_state=current)

    def _change_state(self, robot: _Robot, request: Any) -> Any:
        """lifecycle_msgs/srv/ChangeState, as far as it makes sense here: ``activate``
        and ``deactivate`` start and stop serving the robot's inputs and outputs (its
        filter keeps its belief); any other transition fails (``success`` false)."""
        transition = int(request.transition.id)
        ok = transition in (TRANSITION_ACTIVATE, TRANSITION_DEACTIVATE)
        if ok:
            robot.active = transition == TRANSITION_ACTIVATE
            log.info("ROS 2: robot %s %sactivated", robot.id, "" if robot.active else "de")
        return cdr.msg_class(f"{it.CHANGE_STATE}_Response")(success=ok)

    def _empty_response(self) -> Any:
        return cdr.msg_class(f"{it.EMPTY_SRV}_Response")(structure_needs_at_least_one_member=0)

    def _global_localization(self, robot: _Robot, _request: Any) -> Any:
        """std_srvs/srv/Empty ``reinitialize_global_localization``: the particles spread
        uniformly over the map (REST's relocalize mode ``global``)."""
        self.service.relocalize(robot.id, "global")
        return self._empty_response()

    def _nomotion_update(self, robot: _Robot, _request: Any) -> Any:
        """std_srvs/srv/Empty ``request_nomotion_update``: amcl updates its filter at the
        next scan even without motion; this filter updates at every reading anyway, so
        there is nothing to force: answered (and counted) at once."""
        return self._empty_response()

    def _set_initial_pose(self, robot: _Robot, request: Any) -> Any:
        """nav2_msgs/srv/SetInitialPose: :meth:`relocalize`, the path of ``initialpose``
        and of REST's relocalize (mode ``pose``), so a NaN or an out-of-bounds pose or
        covariance is refused exactly as there."""
        self.relocalize(robot.id, request.pose)
        self.initial_poses += 1
        return cdr.msg_class(f"{it.SET_INITIAL_POSE}_Response")(
            structure_needs_at_least_one_member=0
        )

    def _publish(self, endpoint: _Endpoint, message: Any) -> None:
        """Send ``message`` on one robot's ``endpoint``. Its lock orders the sequence
        numbers of that endpoint only; no lock shared by robots is held while writing,
        and the publisher drops rather than waits for a subscriber that cannot keep up
        (:func:`publisher_options`)."""
        payload = cdr.encode(message, endpoint.type_name)
        with endpoint.lock:  # one robot's endpoint: its estimates, in order
            endpoint.seq += 1
            stamp = int(self.clock() * 1e9)
            attachment = wire.Attachment(endpoint.seq, stamp, endpoint.gid).encode()
            endpoint.publisher.put(payload, attachment=attachment)

    # ------------------------------------------------------------------ inbound
    def _on_odometry(self, robot: _Robot, msg: Any) -> None:
        t = convert.stamp_seconds(msg.header.stamp)
        pose = convert.planar(msg.pose.pose)
        with robot.lock:
            robot.clock_at = (t, self.monotonic())
            steps = robot.odometry.odometry(t, pose)
            payloads = [
                encode(
                    Odometry(
                        robot_id=robot.id,
                        seq=robot.next_seq("odom"),
                        t=s.t,
                        dx=s.dx,
                        dy=s.dy,
                        dtheta=s.dtheta,
                    )
                )
                for s in steps
            ]
        for payload in payloads:
            self.service.ingest(robot.id, "odom", payload)
        self._publish_tf(robot, t, advance=False)

    def _on_landmarks(self, robot: _Robot, msg: Any) -> None:
        with robot.lock:
            out = convert.landmark_observations(msg, robot.id, robot.next_seq("landmarks"))
            robot.odometry.reading(out.t)
        self.service.ingest(robot.id, "landmarks", encode(out))

    def _on_beacons(self, robot: _Robot, msg: Any) -> None:
        with robot.lock:
            out = convert.beacon_observations(msg, robot.id, robot.next_seq("beacons"))
            robot.odometry.reading(out.t)
        self.service.ingest(robot.id, "beacons", encode(out))

    def _on_initial_pose(self, robot: _Robot, msg: Any) -> None:
        # relocalize waits for the robot's worker: not on the bus's thread
        try:
            self._initial.put_nowait((robot, msg))
        except queue.Full:
            self.service.reject("refused", "initialpose", f"robot {robot.id!r}: too many queued")

    def _initial_poses(self) -> None:
        while True:
            item = self._initial.get()
            if item is None:
                return
            robot, msg = item
            try:
                self.relocalize(robot.id, msg)
                self.initial_poses += 1
            except Exception as err:
                self.service.reject("refused", "initialpose", f"robot {robot.id!r}: {err}")

    def relocalize(self, robot_id: str, msg: Any) -> None:
        """Relocalize ``robot_id`` at a ``PoseWithCovarianceStamped`` (in the map frame),
        through the service's validated path. ValueError (a bad pose, covariance or
        frame) or UnknownRobot (a robot not seen yet)."""
        initial = convert.initial_pose(msg)
        frame = self._frame(self.config.map_frame, robot_id)
        if initial.frame_id not in ("", frame):
            raise ValueError(f"initialpose in frame {initial.frame_id!r}, expected {frame!r}")
        self.service.relocalize(
            robot_id,
            "pose",
            pose=initial.pose,
            cov=[[float(v) for v in row] for row in initial.cov],
        )

    def _older_peer(self, who: str, why: str) -> None:
        """Warn once about a peer that speaks an older rmw_zenoh (its samples still go
        through; its subscribers may fail on this server's attachments)."""
        with self._tokens_lock:
            if who in self.older_peers or len(self.older_peers) >= 100:
                return
            self.older_peers[who] = why
        log.warning(
            "ROS 2: %s speaks %s; this server speaks %s: update it (its subscriptions "
            "throw on this server's samples)",
            who[:200],
            why,
            SUPPORTED_RMW_ZENOH,
        )

    def _on_tf(self, robot: _Robot, msg: Any) -> None:
        """A ``TFMessage`` of ``tf_static`` or ``tf``: its transforms, validated
        (:func:`~server.protocol.ros2.tf.edges_of`; a bad message is refused whole and
        counted ``malformed/tf``), become the robot's latest of each child frame; those
        placing its map or odometry frame (``map → odom``, the localization's own
        output) are not kept. Frames past the robot's cap: ``refused/tf``."""
        try:
            edges = tfs.edges_of(msg)
        except Exception as err:  # TfError, or a field rosbags decoded oddly
            self.service.reject("malformed", "tf", f"robot {robot.id!r}: TFMessage: {err}")
            return
        skip = {self._frame(self.config.map_frame, robot.id)}
        skip.add(self._frame(self.config.odom_frame, robot.id))
        edges = [e for e in edges if e.child not in skip]
        if not edges:
            return
        try:
            with robot.lock:
                robot.tf.update(edges)
        except tfs.TfError as err:
            self.service.reject("refused", "tf", f"robot {robot.id!r}: TFMessage: {err}")
            return
        with self._tokens_lock:
            self.tf_messages += 1

    def _scan_mount(self, robot: _Robot, frame: str) -> tuple[tfs.Mount, str | None]:
        """The laser's mount on the robot for a scan in ``frame`` (under its lock): from
        tf, ``(mount, None)``; else the ``scan_sensor_pose`` fallback and why tf did not
        give it. :class:`~server.protocol.ros2.tf.Tilted` if tf puts the laser tilted."""
        base = self._frame(self.config.base_frame, robot.id)
        try:
            name = tfs.frame_id(frame, "the scan's header.frame_id")
            return tfs.planar_mount(robot.tf.lookup(base, name)), None
        except (tfs.TfError, tfs.NoChain) as err:
            x, y, yaw = (float(v) for v in self.config.scan_sensor_pose)
            return tfs.Mount(x, y, yaw), f"{err} (base frame {base!r})"

    def _on_scan(self, robot: _Robot, msg: Any) -> None:
        """A ``sensor_msgs/LaserScan``: the bus's ``scan`` message to the service's ingest,
        which validates it with the bus decoder (a bad one is rejected and counted there,
        as a native robot's) and feeds it to the robot's filter when its map has a grid
        (else holds it for the viewer, counted unused). Its stamp splits the odometry
        as a reading's does, so the stream is the one a native laser robot sends.

        The laser's pose on the robot is the planar projection of tf's base frame →
        ``header.frame_id`` (:meth:`_scan_mount`); upside down, the beam angles are
        mirrored; tilted, the scan is refused (``refused/scan_tilted``). Until tf joins
        the two frames, ``scan_sensor_pose`` (counted ``scan_pose_from_setting``)."""
        frame = str(msg.header.frame_id)
        with robot.lock:
            try:
                mount, why = self._scan_mount(robot, frame)
            except tfs.Tilted as err:
                tilted: str | None = str(err)
            else:
                tilted = None
                out = convert.laser_scan(
                    msg,
                    robot.id,
                    robot.next_seq("scan"),
                    (mount.x, mount.y, mount.yaw),
                    mirrored=mount.inverted,
                )
                robot.odometry.reading(out.t)
                source = "tf" if why is None else "setting"
                changed = source != robot.scan_pose_source
                robot.scan_pose_source = source
        if tilted is not None:
            self.service.reject(
                "refused", "scan_tilted", f"robot {robot.id!r}: laser {frame[:80]!r}: {tilted}"
            )
            return
        with self._tokens_lock:
            self.laser_scans += 1
            if why is None:
                self.scan_pose_from_tf += 1
            else:
                self.scan_pose_from_setting += 1
        if changed and why is not None:
            log.warning(
                "ROS 2: robot %s: the laser's pose on the robot is scan_sensor_pose %s "
                "until tf joins its frame to the base frame: %s",
                robot.id,
                tuple(self.config.scan_sensor_pose),
                why[:300],
            )
        elif changed:
            log.info(
                "ROS 2: robot %s: the laser's pose on the robot from tf (%s): x %.3f m, "
                "y %.3f m, yaw %.3f rad%s",
                robot.id,
                frame[:80],
                mount.x,
                mount.y,
                mount.yaw,
                ", upside down (beam angles mirrored)" if mount.inverted else "",
            )
        self.service.ingest(robot.id, "scan", encode(out))

    def _on_token(self, key: str, alive: bool) -> None:
        try:
            token = wire.parse_token(key)
        except wire.WireError:
            return
        if alive and token.type_hash == "TypeHashNotSupported" and token.zid != self.zid:
            self._older_peer(f"zid {token.zid}", "no type hashes (Humble's rmw_zenoh)")
        if token.kind != wire.PUBLISHER or token.zid == self.zid or token.topic is None:
            return
        if not token.topic.endswith("/odom"):
            return
        with self._tokens_lock:  # kept for every odom topic: a robot added later is online
            alive_keys = self._odom_tokens.setdefault(token.topic, set())
            if alive:
                alive_keys.add(key)
            else:
                alive_keys.discard(key)
                if not alive_keys:
                    del self._odom_tokens[token.topic]
            robot = self._by_odom_topic.get(token.topic)
        if robot is None:
            return
        with robot.lock:
            if robot.removed:
                return
            before = bool(robot.odom_publishers)
            if alive:
                robot.odom_publishers.add(key)
            else:
                robot.odom_publishers.discard(key)
            now = bool(robot.odom_publishers)
        if now != before:
            self.service.robot_liveliness(robot.id, now)

    # ------------------------------------------------------------------ outbound
    def _frame(self, template: str, robot_id: str) -> str:
        """A frame id of ``robot_id`` from a template (see :class:`Ros2Config`)."""
        ns = self._configured.get(robot_id, "/")
        text = template.replace("{robot}", robot_id).replace("{namespace}", ns.strip("/"))
        return "/".join(c for c in text.split("/") if c)

    def _on_snapshot(self, snap: Snapshot) -> None:
        if self._closed:
            return
        robot = self._robots.get(snap.robot_id)
        if robot is None or not robot.active or not self._owns(robot.id):
            return
        with robot.lock:  # the robot's clock, for the republished transform
            if robot.clock_at is None or snap.t > robot.clock_at[0]:
                robot.clock_at = (snap.t, self.monotonic())
        try:
            self._publish_estimate(robot, snap)
        except Exception:
            if robot.removed or self._closed:  # its publishers undeclared meanwhile
                return
            log.exception("publishing the ROS estimate of %s failed", snap.robot_id)

    def _publish_estimate(self, robot: _Robot, snap: Snapshot) -> None:
        cfg = self.config
        map_frame = self._frame(cfg.map_frame, robot.id)
        mean = [float(v) for v in np.asarray(snap.mean)[:3]]
        amcl = self._pubs.get((robot.id, "amcl_pose"))
        if amcl is None or robot.removed:  # removed meanwhile
            return
        self._publish(amcl, convert.pose_with_covariance_stamped(snap.t, map_frame, mean, snap.cov))
        particles = np.asarray(snap.particles).reshape(-1, 3)
        if len(particles) > cfg.max_particles:
            particles = particles[np.linspace(0, len(particles) - 1, cfg.max_particles).astype(int)]
        self._publish(
            self._pubs[robot.id, "particle_cloud"],
            convert.particle_cloud(snap.t, map_frame, particles),
        )
        with robot.lock:
            odom_pose = robot.odometry.pose_at(snap.t)
            if odom_pose is not None:
                robot.correction = convert.map_to_odom(mean, odom_pose)
        if odom_pose is not None:
            self._publish_tf(robot, snap.t, advance=True)

    def _publish_tf(self, robot: _Robot, t: float, *, advance: bool) -> bool:
        """Publish the robot's latest ``map → odom`` stamped ``t + transform_tolerance``
        (the robot's clock). ``advance``: a new correction, published even if that stamp
        is not past the last one (then 1 ns after it); otherwise only if it is. Whether
        it was published."""
        cfg = self.config
        with robot.lock:
            correction = robot.correction
            if correction is None or robot.removed:
                return False
            stamp = t + cfg.transform_tolerance
            if stamp <= robot.tf_stamp:
                if not advance:
                    return False
                stamp = robot.tf_stamp + 1e-9
            robot.tf_stamp = stamp
        tf = self._pubs.get((robot.id, cfg.tf_topic))
        if tf is None:  # the robot was removed meanwhile
            return False
        transform = convert.transform_stamped(
            stamp,
            self._frame(cfg.map_frame, robot.id),
            self._frame(cfg.odom_frame, robot.id),
            correction,
        )
        self._publish(tf, convert.tf_message([transform]))
        return True

    def republish_tf(self) -> int:
        """Republish every robot's latest ``map → odom``, stamped at its clock now (its
        latest stamp advanced by the ``monotonic`` time since) plus the tolerance; what
        the ``tf_rate_hz`` thread calls. Returns how many were published."""
        n = 0
        for robot in list(self._robots.values()):
            with robot.lock:
                at = robot.clock_at
            if at is None or not self._owns(robot.id):
                continue
            try:
                n += self._publish_tf(robot, at[0] + (self.monotonic() - at[1]), advance=False)
            except Exception:
                if not (robot.removed or self._closed):
                    log.exception("republishing map -> odom of %s failed", robot.id)
        return n

    def _republish_tf(self) -> None:
        period = 1.0 / self.config.tf_rate_hz
        while not self._tf_stop.wait(period):  # a steady rate, not a synchronization
            self.republish_tf()

    # ------------------------------------------------------------------ lifecycle
    @property
    def robot_ids(self) -> Sequence[str]:
        """The robots served here now (with shards: those owned here)."""
        return tuple(self._robots)

    def close(self) -> None:
        """Undeclare everything (tokens last) and stop the adapter's threads."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(queue.Full):
            self._initial.put_nowait(None)
        self._moves.put(None)
        self._tf_stop.set()
        if self._tf_thread is not None:
            self._tf_thread.join(5)
        if self._thread is not None:
            self._thread.join(5)
        if self._mover is not None:
            self._mover.join(5)
        self._service_pool.shutdown()
        with self._ns_lock:
            decls = [d for r in self._robots.values() for d in r.decls]
            decls += self._decls
            for r in self._robots.values():
                with r.lock:  # no estimate published on what is being undeclared
                    r.removed = True
                r.decls.clear()
            self._decls.clear()
            self._undeclare(decls)
