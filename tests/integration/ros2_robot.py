"""ROS-only robots over a real Zenoh session, for the integration tests: each publishes
its scenario as rmw_zenoh samples (``nav_msgs/Odometry`` poses, ``beaconloc_msgs``
readings; :class:`tests.test_ros2_adapter.RosRobot`) and holds its odometry publisher's
graph token; a :class:`RosGraph` records the ROS graph's tokens and every ``amcl_pose``
with the node that sent it (by the attachment's publisher gid)."""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np

from server.bus.base import Closeable, Sample
from server.bus.zenoh_bus import ZenohBus
from server.protocol.ros2 import cdr, convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.typehash import type_hash
from server.protocol.scenario import Scenario
from tests.test_ros2_adapter import RosRobot, key


def odom_token(bus: ZenohBus, ns: str, entity: int) -> Closeable:
    """The liveliness token of a driver node's ``<ns>/odom`` publisher (the robot online)."""
    token = wire.Token(
        0,
        bus.zid,
        "0",
        str(entity),
        wire.PUBLISHER,
        ns,
        "driver",
        topic=f"{ns}/odom",
        type_name=it.ODOMETRY,
        type_hash=type_hash(it.ODOMETRY),
        qos=wire.Qos(depth=10),
    )
    return bus.liveliness_token(token.key())


class Driver:
    """Steps ``robots`` together at ``rate`` Hz (wall clock) on a thread, until the end of
    their scenario or :meth:`stop`; :attr:`k` is the next step."""

    def __init__(self, robots: list[RosRobot], rate: float) -> None:
        self.robots, self.period = robots, 1.0 / rate
        self.k = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ros-robots", daemon=True)

    def start(self) -> Driver:
        self._thread.start()
        return self

    def _run(self) -> None:
        n = min(len(r.world.odometry) for r in self.robots)
        while self.k < n and not self._stop.is_set():
            for r in self.robots:
                r.step()
            self.k += 1
            self._stop.wait(self.period)

    def stop(self) -> None:
        self._stop.set()
        if self._thread.ident is not None:  # started
            self._thread.join(10)


class RosGraph:
    """The ROS graph's alive tokens (domain 0) and each robot's ``amcl_pose`` messages,
    ``(node name, received at time.monotonic(), message)``, on ``bus``."""

    def __init__(self, bus: ZenohBus, namespaces: list[str]) -> None:
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self.node_of_gid: dict[bytes, str] = {}
        self.poses: dict[str, list[tuple[bytes, float, Any]]] = {ns: [] for ns in namespaces}
        self._decls = [bus.watch_liveliness(wire.domain_tokens(0), self._on_token)]
        for ns in namespaces:
            self._decls.append(
                bus.subscribe(
                    key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED, ns=ns),
                    lambda s, ns=ns: self._on_pose(ns, s),
                )
            )

    def _on_token(self, k: str, alive: bool) -> None:
        try:
            token = wire.parse_token(k)
        except wire.WireError:
            return
        with self._lock:
            (self.alive.add if alive else self.alive.discard)(k)
            if token.kind == wire.PUBLISHER:
                self.node_of_gid[wire.gid_of(k)] = token.node_name

    def _on_pose(self, ns: str, s: Sample) -> None:
        gid = wire.Attachment.decode(s.attachment or b"").gid
        msg = cdr.decode(s.payload, it.POSE_WITH_COVARIANCE_STAMPED)
        with self._lock:
            self.poses[ns].append((gid, time.monotonic(), msg))

    def nodes(self) -> list[str]:
        """The node names alive, sorted."""
        with self._lock:
            tokens = [wire.parse_token(k) for k in self.alive]
        return sorted(t.node_name for t in tokens if t.kind == wire.NODE)

    def endpoint_nodes(self, ns: str) -> dict[str, set[str]]:
        """The nodes declaring each of ``ns``'s topics (robot drivers' excluded)."""
        with self._lock:
            tokens = [wire.parse_token(k) for k in self.alive]
        out: dict[str, set[str]] = {}
        for t in tokens:
            if t.topic is not None and t.topic.startswith(f"{ns}/") and t.node_name != "driver":
                out.setdefault(t.topic, set()).add(t.node_name)
        return out

    def of(self, ns: str) -> list[tuple[str, float, Any]]:
        """``ns``'s ``amcl_pose`` messages so far, ``(sender's node name, received at,
        message)`` (the node by the gid's token, which may come after the first sample;
        "?" if none has come yet)."""
        with self._lock:
            return [(self.node_of_gid.get(g, "?"), at, m) for g, at, m in self.poses[ns]]

    def close(self) -> None:
        for d in self._decls:
            d.close()


def stamp(msg: Any) -> float:
    return convert.stamp_seconds(msg.header.stamp)


def xy(msg: Any) -> np.ndarray:
    return np.asarray(convert.planar(msg.pose.pose)[:2])


def world_error(world: Scenario, t0: float, msg: Any) -> float:
    """The position error (m) of an ``amcl_pose`` against ``world``'s truth at its stamp."""
    assert world.groundtruth is not None
    k = round((stamp(msg) - t0) / world.dt)
    return float(np.hypot(*(xy(msg) - world.groundtruth.poses[k, :2])))


def sdk_publish_step(
    world: Scenario,
    k: int,
    t: float,
    pose: tuple[float, float, float],
    odom: Any,
    landmarks: Any,
    beacons: Any,
) -> tuple[float, float, float]:
    """Publish step ``k`` of ``world`` at stamp ``t`` through zenoh-ros2-sdk publishers:
    the odometry pose advanced by the step's increment from ``pose`` (returned), then the
    step's landmark readings and beacon detections, in frame ``base_link``."""
    pose = convert.compose(pose, tuple(world.odometry[k]))
    m = convert.odometry_msg(t, "odom", "base_link", pose)
    odom.publish(header=m.header, child_frame_id=m.child_frame_id, pose=m.pose, twist=m.twist)
    o = world.observations
    sel = o.step == k
    r = convert.landmark_readings_msg(
        t, "base_link", o.landmark_id[sel], o.range[sel], o.bearing[sel]
    )
    landmarks.publish(header=r.header, readings=r.readings)
    d = world.detections
    ids = [b for s, b in zip(d.step, d.beacon_id, strict=True) if s == k]
    b = convert.beacon_detections_msg(t, "base_link", ids, [math.nan] * len(ids))
    beacons.publish(header=b.header, detections=b.detections)
    return pose
