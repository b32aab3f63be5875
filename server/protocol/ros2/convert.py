"""ROS 2 messages ↔ BeaconLoc's: stamps, planar poses, covariances, and the messages the
adapter reads and writes. Frames follow REP-103/105: x forward, y left, z up, angles
counter-clockwise; ``map`` is BeaconLoc's world frame."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.protocol.angles import wrap_scalar
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    LaserScan,
    f32,
    f64,
    i64,
)
from server.protocol.types import FloatArray

from . import interfaces as it
from .cdr import msg_class

# 6×6 covariance rows/columns of (x, y, z, roll, pitch, yaw) that hold (x, y, θ).
PLANAR_INDEX = (0, 1, 5)


# --------------------------------------------------------------------------- time


def stamp_seconds(stamp: Any) -> float:
    """A ``builtin_interfaces/msg/Time`` as seconds."""
    return float(stamp.sec) + float(stamp.nanosec) * 1e-9


def time_msg(t: float) -> Any:
    """``builtin_interfaces/msg/Time`` of ``t`` seconds (nanoseconds rounded)."""
    ns = round(t * 1e9)
    sec, nanosec = divmod(ns, 1_000_000_000)
    return msg_class("builtin_interfaces/msg/Time")(sec=int(sec), nanosec=int(nanosec))


def header(t: float, frame_id: str) -> Any:
    return msg_class("std_msgs/msg/Header")(stamp=time_msg(t), frame_id=frame_id)


# --------------------------------------------------------------------------- geometry


def yaw_of(q: Any) -> float:
    """The heading (rad, about z) of a ``geometry_msgs/msg/Quaternion``."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def quaternion(yaw: float) -> Any:
    """The ``geometry_msgs/msg/Quaternion`` of a rotation by ``yaw`` about z."""
    return msg_class("geometry_msgs/msg/Quaternion")(
        x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)
    )


def pose_msg(x: float, y: float, theta: float) -> Any:
    """A planar ``geometry_msgs/msg/Pose`` (z 0)."""
    point = msg_class("geometry_msgs/msg/Point")(x=float(x), y=float(y), z=0.0)
    return msg_class("geometry_msgs/msg/Pose")(position=point, orientation=quaternion(theta))


def planar(pose: Any) -> tuple[float, float, float]:
    """``(x, y, θ)`` of a ``geometry_msgs/msg/Pose`` (z, roll and pitch dropped)."""
    return float(pose.position.x), float(pose.position.y), yaw_of(pose.orientation)


def cov6_from_cov3(cov3: FloatArray) -> FloatArray:
    """The row-major 36 covariance of (x, y, z, roll, pitch, yaw) with (x, y, θ) from the
    3×3 ``cov3`` and zeros elsewhere (as nav2's AMCL fills it)."""
    c3 = np.asarray(cov3, dtype=np.float64).reshape(3, 3)
    c6 = np.zeros((6, 6))
    idx = np.array(PLANAR_INDEX)
    c6[np.ix_(idx, idx)] = c3
    return c6.reshape(36)


def cov3_from_cov6(cov6: Sequence[float] | FloatArray) -> FloatArray:
    """The 3×3 (x, y, θ) block of a row-major 36 covariance."""
    c6 = np.asarray(cov6, dtype=np.float64).reshape(6, 6)
    idx = np.array(PLANAR_INDEX)
    return c6[np.ix_(idx, idx)].copy()


def compose(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """SE(2) ``a ⊕ b``: pose ``b`` (given in the frame of ``a``) in ``a``'s parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return (
        a[0] + c * b[0] - s * b[1],
        a[1] + s * b[0] + c * b[1],
        wrap_scalar(a[2] + b[2]),
    )


def between(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """SE(2) ``a⁻¹ ⊕ b``: pose ``b`` in the frame of pose ``a`` (the increment from a to b)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return (c * dx + s * dy, -s * dx + c * dy, wrap_scalar(b[2] - a[2]))


def inverse(a: Sequence[float]) -> tuple[float, float, float]:
    return between(a, (0.0, 0.0, 0.0))


def interpolate(
    a: Sequence[float], b: Sequence[float], fraction: float
) -> tuple[float, float, float]:
    """The pose ``fraction`` of the way from ``a`` to ``b`` (positions linearly, the
    heading along the shorter turn)."""
    f = min(max(fraction, 0.0), 1.0)
    return (
        a[0] + f * (b[0] - a[0]),
        a[1] + f * (b[1] - a[1]),
        wrap_scalar(a[2] + f * wrap_scalar(b[2] - a[2])),
    )


# --------------------------------------------------------------------------- inbound


def landmark_observations(msg: Any, robot_id: str, seq: int) -> LandmarkObservations:
    """The service's message of a ``beaconloc_msgs/msg/LandmarkReadings``."""
    readings = msg.readings
    return LandmarkObservations(
        robot_id=robot_id,
        seq=seq,
        t=stamp_seconds(msg.header.stamp),
        ids=i64([r.id for r in readings]),
        ranges=f64([r.range for r in readings]),
        bearings=f64([r.bearing for r in readings]),
    )


def beacon_observations(msg: Any, robot_id: str, seq: int) -> BeaconObservations:
    """The service's message of a ``beaconloc_msgs/msg/BeaconDetections``."""
    detections = msg.detections
    return BeaconObservations(
        robot_id=robot_id,
        seq=seq,
        t=stamp_seconds(msg.header.stamp),
        ids=[str(d.id) for d in detections],
        rssi=f64([d.rssi for d in detections]),
    )


def laser_scan(
    msg: Any,
    robot_id: str,
    seq: int,
    sensor_pose: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    mirrored: bool = False,
) -> LaserScan:
    """The service's ``scan`` message of a ``sensor_msgs/msg/LaserScan``, unchecked: the
    bus decoder (:func:`~server.protocol.messages.decode_scan`) validates it, as it does a
    native robot's.

    ROS's conventions become the bus's where they differ (REP 117): a NaN range (an
    erroneous reading) becomes +inf, "no return", which a likelihood field skips as
    nav2_amcl skips both; -inf ("too close to measure") becomes 0.0, below any
    ``range_min`` > 0. ``angle_max`` is not carried: the beams are at ``angle_min + i *
    angle_increment``, as nav2_amcl reads them. ``intensities``, ``time_increment`` and
    ``scan_time`` are dropped. ``sensor_pose``: ``(x, y, theta)`` of the laser in the
    robot's base frame (m, m, rad); the message does not carry it (tf does).
    ``mirrored``: the laser is upside down (its z axis down): beam ``i``, at ``angle_min
    + i * angle_increment`` in the laser's frame, is at minus that about the sensor's
    heading, so both angles are negated (nav2_amcl's inverted laser).
    """
    ranges = np.asarray(msg.ranges, dtype=np.float32).copy()
    ranges[np.isnan(ranges)] = np.inf
    ranges[np.isneginf(ranges)] = 0.0
    x, y, theta = (float(v) for v in sensor_pose)
    sign = -1.0 if mirrored else 1.0
    return LaserScan(
        robot_id=robot_id,
        seq=seq,
        t=stamp_seconds(msg.header.stamp),
        ranges=f32(ranges),
        angle_min=sign * float(msg.angle_min),
        angle_increment=sign * float(msg.angle_increment),
        range_min=float(msg.range_min),
        range_max=float(msg.range_max),
        sensor_x=x,
        sensor_y=y,
        sensor_theta=theta,
    )


@dataclass(frozen=True)
class InitialPose:
    """An ``initialpose``: planar pose (m, rad) in ``frame_id``, its 3×3 covariance."""

    frame_id: str
    t: float
    pose: tuple[float, float, float]
    cov: FloatArray


def initial_pose(msg: Any) -> InitialPose:
    """The planar part of a ``geometry_msgs/msg/PoseWithCovarianceStamped``."""
    return InitialPose(
        frame_id=str(msg.header.frame_id),
        t=stamp_seconds(msg.header.stamp),
        pose=planar(msg.pose.pose),
        cov=cov3_from_cov6(msg.pose.covariance),
    )


# --------------------------------------------------------------------------- outbound


def pose_with_covariance_stamped(
    t: float, frame_id: str, mean: Sequence[float], cov3: FloatArray
) -> Any:
    """``geometry_msgs/msg/PoseWithCovarianceStamped`` of an estimate (6×6 from 3×3)."""
    cls = msg_class("geometry_msgs/msg/PoseWithCovariance")
    inner = cls(pose=pose_msg(*mean[:3]), covariance=cov6_from_cov3(cov3))
    return msg_class(it.POSE_WITH_COVARIANCE_STAMPED)(header=header(t, frame_id), pose=inner)


def particle_cloud(t: float, frame_id: str, particles: FloatArray) -> Any:
    """``nav2_msgs/msg/ParticleCloud`` of (M, 3) particles, equal weights 1/M."""
    pts = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    weight = 1.0 / len(pts) if len(pts) else 0.0
    particle = msg_class("nav2_msgs/msg/Particle")
    return msg_class(it.PARTICLE_CLOUD)(
        header=header(t, frame_id),
        particles=[particle(pose=pose_msg(*p), weight=weight) for p in pts],
    )


def transform_stamped(t: float, parent: str, child: str, pose: Sequence[float]) -> Any:
    """``geometry_msgs/msg/TransformStamped`` placing ``child`` at planar ``pose`` in
    ``parent``."""
    vec = msg_class("geometry_msgs/msg/Vector3")(x=float(pose[0]), y=float(pose[1]), z=0.0)
    tf = msg_class("geometry_msgs/msg/Transform")(translation=vec, rotation=quaternion(pose[2]))
    return msg_class("geometry_msgs/msg/TransformStamped")(
        header=header(t, parent), child_frame_id=child, transform=tf
    )


def tf_message(transforms: Sequence[Any]) -> Any:
    return msg_class(it.TF_MESSAGE)(transforms=list(transforms))


def map_to_odom(
    map_pose: Sequence[float], odom_pose: Sequence[float]
) -> tuple[float, float, float]:
    """The ``map → odom`` transform (REP-105) that puts the robot, at ``odom_pose`` in
    ``odom``, at its estimate ``map_pose`` in ``map``: ``map_pose ⊕ odom_pose⁻¹``."""
    return compose(map_pose, inverse(odom_pose))


def odometry_msg(t: float, odom_frame: str, base_frame: str, pose: Sequence[float]) -> Any:
    """A ``nav_msgs/msg/Odometry`` at planar ``pose`` (zero twist and covariances): what
    a robot's odometry driver publishes (the tests' simulated robots use it)."""
    pwc = msg_class("geometry_msgs/msg/PoseWithCovariance")(
        pose=pose_msg(*pose), covariance=np.zeros(36)
    )
    zero = msg_class("geometry_msgs/msg/Vector3")(x=0.0, y=0.0, z=0.0)
    twist = msg_class("geometry_msgs/msg/Twist")(linear=zero, angular=zero)
    twc = msg_class("geometry_msgs/msg/TwistWithCovariance")(twist=twist, covariance=np.zeros(36))
    return msg_class(it.ODOMETRY)(
        header=header(t, odom_frame), child_frame_id=base_frame, pose=pwc, twist=twc
    )


def landmark_readings_msg(
    t: float, frame_id: str, ids: Sequence[int], ranges: Sequence[float], bearings: Sequence[float]
) -> Any:
    """A ``beaconloc_msgs/msg/LandmarkReadings``."""
    reading = msg_class("beaconloc_msgs/msg/LandmarkReading")
    return msg_class(it.LANDMARK_READINGS)(
        header=header(t, frame_id),
        readings=[
            reading(id=int(i), range=float(r), bearing=float(b))
            for i, r, b in zip(ids, ranges, bearings, strict=True)
        ],
    )


def beacon_detections_msg(
    t: float, frame_id: str, ids: Sequence[str], rssi: Sequence[float]
) -> Any:
    """A ``beaconloc_msgs/msg/BeaconDetections``."""
    det = msg_class("beaconloc_msgs/msg/BeaconDetection")
    return msg_class(it.BEACON_DETECTIONS)(
        header=header(t, frame_id),
        detections=[det(id=str(i), rssi=float(r)) for i, r in zip(ids, rssi, strict=True)],
    )
