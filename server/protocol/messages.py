"""Bus messages: typed, versioned structs encoded as MessagePack.

Every message is a MessagePack *map* (field name → value), so a client in any language
can build it with a stock MessagePack library. Every message has ``v`` (the protocol
version, :data:`PROTOCOL_VERSION`), ``robot_id``, ``seq`` (a per-robot, per-topic
counter that starts anywhere and increases by one per message) and ``t`` (seconds on the
robot's clock, the time the reading was taken). Arrays travel as raw little-endian
bytes (``bin``): ``float64`` ("<f8") or ``int64`` ("<i8"), K elements each, all of one
message's arrays of the same K (a :class:`LaserScan`'s ranges and a :class:`VisualFeatures`'
points are ``float32``, "<f4"). The Zenoh encoding of each sample is
``application/msgpack;beaconloc.<Type>/<v>`` (see :func:`encoding_of`).

Units and frames are those of ``docs/conventions.md``: metres, radians, world frame.
``docs/protocol.md`` is the full reference for client authors.

One file over 500 lines on purpose: the wire messages and their validation side by side,
so that a field and its check are read and changed together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

import msgspec
import numpy as np
from numpy.typing import NDArray

from . import bounds
from .ids import is_valid_id
from .types import FloatArray, IntArray

PROTOCOL_VERSION = 1
MAX_READINGS = 4096
"""Upper bound on K in one message (larger messages are rejected)."""
MAX_FEATURES = 2048
"""Upper bound on K in one :class:`VisualFeatures` message."""
DESCRIPTOR_SIZE = 128
"""Bytes per SIFT descriptor in :class:`VisualFeatures`."""


POSE_HEALTH = ("tracking", "uncertain", "ambiguous", "lost")
"""The health a :class:`PoseReport` may carry (the filter's ``Health`` values)."""
MAX_POSE_MODES = 8
"""Upper bound on the hypotheses one :class:`PoseReport` carries (the filter's
``MAX_MODES``)."""
MODE_WEIGHT_SUM_TOLERANCE = 1e-6
"""The weights of one report's modes sum to at most 1 plus this (rounding)."""

PROBLEM_KINDS = (
    "undecodable",
    "invalid_field",
    "bad_version",
    "bad_robot_id",
    "bad_seq",
    "non_finite",
    "bad_array",
    "length_mismatch",
    "too_many_readings",
    "oversize",
    "bad_value",
)
"""The kinds of :class:`ProtocolError` (a fixed set: metrics label them by kind)."""


class ProtocolError(ValueError):
    """A payload is not a valid message. The text says which field is wrong and why;
    ``kind`` (one of :data:`PROBLEM_KINDS`) says what sort of problem it is."""

    def __init__(self, message: str, kind: str = "bad_value") -> None:
        super().__init__(message)
        self.kind = kind


class Odometry(msgspec.Struct, frozen=True, kw_only=True):
    """Gyro-odometry increment from the previous odometry message's pose to the pose at t,
    in the robot frame of the previous pose (dx, dy in m; dtheta in rad)."""

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    dx: float
    dy: float
    dtheta: float


class LandmarkObservations(msgspec.Struct, frozen=True, kw_only=True):
    """Landmark readings taken at t. ``ids``: "<i8" × K map landmark ids (-1: unknown);
    ``ranges``: "<f8" × K metres; ``bearings``: "<f8" × K radians in the robot frame."""

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    ids: bytes
    ranges: bytes
    bearings: bytes


class BeaconObservations(msgspec.Struct, frozen=True, kw_only=True):
    """Beacons detected at t (an empty list: none detected, which is information too).
    ``rssi``: "<f8" × len(ids) in dBm, NaN where the beacon reports no signal strength."""

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    ids: list[str]
    rssi: bytes


class VisualFeatures(msgspec.Struct, frozen=True, kw_only=True):
    """SIFT features of one RGB-D frame, from the robot's front end (``robot/<id>/features``).

    ``points``: K × 3 float32 ("<f4"), row-major, each feature's 3-D point in the robot
    frame (x forward, y left, z up; metres; origin on the floor under the robot's centre).
    ``descriptors``: K × 128 uint8, row-major, SIFT descriptors as OpenCV scales them
    (each component min(512·v, 255) of the unit-norm vector, rounded). The server matches
    them against the map's descriptors; K ≤ :data:`MAX_FEATURES`.
    """

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    points: bytes
    descriptors: bytes


class LaserScan(msgspec.Struct, frozen=True, kw_only=True):
    """One 2-D laser scan taken at t (``robot/<id>/scan``), the fields of ROS's
    ``sensor_msgs/LaserScan`` that a localizer reads, plus where the sensor sits.

    ``ranges``: "<f4" × B (1 ≤ B ≤ :data:`~server.protocol.bounds.MAX_SCAN_BEAMS`), metres
    from the sensor along beam i, each finite and ≥ 0 or +inf; a value above
    ``range_max`` (+inf by convention) is "no return", one below ``range_min`` is a reading
    the sensor itself calls invalid. Beam i points at ``angle_min + i * angle_increment``
    (rad, sensor frame, counter-clockwise from the sensor's +x; a negative increment scans
    clockwise); the span ``|angle_increment| * (B - 1)`` is at most 2π.
    ``range_min`` < ``range_max`` (m) are the sensor's limits. ``sensor_x``, ``sensor_y``
    (m) and ``sensor_theta`` (rad) are the sensor's pose in the robot frame (x forward,
    y left): a beam's end in the robot frame is
    ``(sensor_x + r cos(sensor_theta + a), sensor_y + r sin(sensor_theta + a))``.
    """

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    ranges: bytes
    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    sensor_x: float
    sensor_y: float
    sensor_theta: float


class Truth(msgspec.Struct, frozen=True, kw_only=True):
    """The simulator's true pose at t (for evaluation and the viewer, never the filter)."""

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    x: float
    y: float
    theta: float


class PoseMode(msgspec.Struct, frozen=True, kw_only=True):
    """One hypothesis of a :class:`PoseReport`'s belief (a MessagePack map).

    ``mean``: "<f8" × 3 (x, y, theta; m, rad, world frame); ``cov``: "<f8" × 9, the
    row-major 3×3 covariance of the hypothesis about its mean (symmetric, variances ≥ 0);
    ``weight``: its share of the belief, in [0, 1].
    """

    mean: bytes
    cov: bytes
    weight: float


class PoseReport(msgspec.Struct, frozen=True, kw_only=True):
    """The server's estimate after the last message it applied (robot time t).

    ``mean``: "<f8" × 3 (x, y, theta), the best hypothesis's mean; ``cov``: "<f8" × 9, the
    row-major 3×3 covariance of the whole belief about ``mean`` (it covers every mode);
    ``health``: "tracking" | "uncertain" | "ambiguous" | "lost"; ``map_id``: the map
    localized on; ``server_time``: the server's wall clock (Unix s) when the estimate was
    made. ``shard``: the server instance that made it ("" from a server without shards);
    ``epoch``: that instance's ownership epoch of the robot (0: none). Both optional
    (added compatibly in version 1); a consumer keeps the report of the highest epoch.
    ``modes``: the belief's hypotheses, the reported one first, then the others heaviest
    first, at most :data:`MAX_POSE_MODES`, weights summing to at most 1; optional (added
    compatibly in version 1; a report without it has none). ``mac``: the HMAC-SHA256 of
    the report under the cluster key (:mod:`server.protocol.cluster_auth`; empty from a
    server without one); optional (added compatibly in version 1; clients may ignore it).
    """

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    mean: bytes
    cov: bytes
    position_std: float
    heading_std: float
    health: str
    n_particles: int
    map_id: str
    server_time: float
    shard: str = ""
    epoch: int = 0
    modes: Annotated[tuple[PoseMode, ...], msgspec.Meta(max_length=MAX_POSE_MODES)] = ()
    mac: Annotated[bytes, msgspec.Meta(max_length=64)] = b""


class RobotCommand(msgspec.Struct, frozen=True, kw_only=True):
    """A command to a simulated robot. ``kind``: "kidnap" (teleport to (x, y, theta), or
    to a random free pose when they are omitted)."""

    v: int = PROTOCOL_VERSION
    robot_id: str
    seq: int
    t: float
    kind: str
    x: float | None = None
    y: float | None = None
    theta: float | None = None


Message = (
    Odometry
    | LandmarkObservations
    | BeaconObservations
    | VisualFeatures
    | LaserScan
    | Truth
    | PoseReport
    | RobotCommand
)
M = TypeVar(
    "M",
    Odometry,
    LandmarkObservations,
    BeaconObservations,
    VisualFeatures,
    LaserScan,
    Truth,
    PoseReport,
    RobotCommand,
)


def _enc_hook(value: Any) -> Any:
    """numpy scalars (np.float64 is a float subclass msgspec will not take) → Python."""
    if isinstance(value, np.generic):
        return value.item()
    raise NotImplementedError(f"cannot encode {type(value).__name__}")


_encoder = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_decoders: dict[type, msgspec.msgpack.Decoder[Any]] = {}


def encoding_of(message_type: type) -> str:
    """The Zenoh encoding of a type, e.g. ``application/msgpack;beaconloc.Odometry/1``."""
    return f"application/msgpack;beaconloc.{message_type.__name__}/{PROTOCOL_VERSION}"


def encode(message: Message) -> bytes:
    """MessagePack bytes of ``message``."""
    return _encoder.encode(message)


def _decode_struct(message_type: type[M], payload: bytes) -> M:
    dec = _decoders.get(message_type)
    if dec is None:
        dec = _decoders[message_type] = msgspec.msgpack.Decoder(message_type)
    try:
        msg: M = dec.decode(payload)
    except msgspec.ValidationError as err:  # well-formed MessagePack, wrong fields
        raise ProtocolError(f"{message_type.__name__}: {err}", "invalid_field") from None
    except msgspec.DecodeError as err:
        raise ProtocolError(f"{message_type.__name__}: {err}", "undecodable") from None
    return msg


def decode(message_type: type[M], payload: bytes) -> M:
    """Decode and validate ``payload`` as ``message_type``; raise :class:`ProtocolError`."""
    msg = _decode_struct(message_type, payload)
    _validate(msg)
    return msg


def decode_message(message_type: type[Message], payload: bytes) -> Message:
    """:func:`decode` for a type known only at run time (e.g. from a topic table)."""
    msg: Message = _decode_struct(message_type, payload)  # type: ignore[type-var]
    _validate(msg)
    return msg


class _Decoded:
    """A validated message with its arrays decoded once: its header read through."""

    message: LandmarkObservations | BeaconObservations | LaserScan

    @property
    def robot_id(self) -> str:
        return self.message.robot_id

    @property
    def seq(self) -> int:
        return self.message.seq

    @property
    def t(self) -> float:
        return self.message.t


@dataclass(frozen=True, eq=False)
class LandmarkFrame(_Decoded):
    """A validated :class:`LandmarkObservations` with its arrays decoded once.

    ``ids``: (K,) int64 map landmark ids (-1: unknown); ``ranges``: (K,) float64 metres;
    ``bearings``: (K,) float64 radians in the robot frame; ``z``: (K, 2) the same range and
    bearing as the rows of the filter's readings. The arrays are read-only views of one
    decoded block, safe to share between the plausibility check, the filter and the mapper.
    """

    message: LandmarkObservations
    ids: NDArray[np.int64]
    ranges: NDArray[np.float64]
    bearings: NDArray[np.float64]
    z: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.ids)


def decode_landmarks(payload: bytes) -> LandmarkFrame:
    """Decode and validate a :class:`LandmarkObservations` payload into its
    :class:`LandmarkFrame` (the arrays parsed once); raise :class:`ProtocolError`."""
    msg = _decode_struct(LandmarkObservations, payload)
    _validate_header(msg)
    return landmark_frame(msg)


def landmark_frame(msg: LandmarkObservations) -> LandmarkFrame:
    """The arrays of ``msg``, validated (lengths, count, finite, ranges ≥ 0, the global
    caps of :mod:`server.protocol.bounds`); :class:`ProtocolError` saying which is wrong.

    The ranges and bearings are decoded as one (2, K) block and checked by three
    reductions over it, whatever K (no per-reading Python work); a frame that fails is
    checked again field by field for the error's text."""
    ids = _array("ids", msg.ids, "<i8", "int64")
    n_r, n_b = len(msg.ranges), len(msg.bearings)
    if n_r % 8 or n_b % 8:
        name, raw = ("ranges", msg.ranges) if n_r % 8 else ("bearings", msg.bearings)
        _array(name, raw, "<f8", "float64")  # raises
    if not (len(ids) == n_r // 8 == n_b // 8):
        raise ProtocolError(
            f"fields 'ids', 'ranges', 'bearings' have {len(ids)}, {n_r // 8}, "
            f"{n_b // 8} elements; they must be equal",
            "length_mismatch",
        )
    k = len(ids)
    if k > MAX_READINGS:
        raise ProtocolError(f"{k} readings exceed the limit of {MAX_READINGS}", "too_many_readings")
    rb = np.frombuffer(msg.ranges + msg.bearings, dtype="<f8").reshape(2, k)
    if k:
        # One reduction: |range - R/2| ≤ R/2 and |bearing| ≤ A hold, with a margin for the
        # subtraction's rounding, for every valid frame but one with a value within 1e-9
        # of a cap; the max is NaN if a value is NaN and inf if one is infinite, and fails.
        half = 0.5 * bounds.MAX_RANGE_M
        r_dev, b_max = np.abs(rb - _RANGE_CENTRE).max(axis=1).tolist()
        if not (r_dev < half * (1 - 1e-9) and b_max < bounds.MAX_ANGLE_RAD * (1 - 1e-9)):
            _check_readings(rb[0], rb[1])  # the exact checks (raise if one fails)
    return LandmarkFrame(message=msg, ids=ids, ranges=rb[0], bearings=rb[1], z=rb.T)


_RANGE_CENTRE = np.array([[0.5 * bounds.MAX_RANGE_M], [0.0]])


def _check_readings(ranges: FloatArray, bearings: FloatArray) -> None:
    """The checks of a frame's readings one by one, in order (the first failing raises)."""
    if not (np.isfinite(ranges).all() and np.isfinite(bearings).all()):
        raise ProtocolError("fields 'ranges'/'bearings' contain NaN or infinity", "non_finite")
    if (ranges < 0).any():
        raise ProtocolError("field 'ranges' has a negative range")
    _capped_array("ranges", ranges, bounds.MAX_RANGE_M, "m")
    _capped_array("bearings", bearings, bounds.MAX_ANGLE_RAD, "rad")


def f64(values: Any) -> bytes:
    """Little-endian float64 bytes of a 1-D sequence."""
    return np.ascontiguousarray(values, dtype="<f8").tobytes()


def i64(values: Any) -> bytes:
    """Little-endian int64 bytes of a 1-D sequence."""
    return np.ascontiguousarray(values, dtype="<i8").tobytes()


def visual_arrays(
    msg: VisualFeatures,
) -> tuple[FloatArray, NDArray[np.uint8]]:
    """``(points (K, 3) float64, descriptors (K, 128) uint8)`` of a validated message."""
    points = np.frombuffer(msg.points, dtype="<f4").reshape(-1, 3).astype(np.float64)
    desc = np.frombuffer(msg.descriptors, dtype=np.uint8).reshape(-1, DESCRIPTOR_SIZE).copy()
    return points, desc


def visual_fields(points: Any, descriptors: Any) -> dict[str, bytes]:
    """``points``/``descriptors`` bytes for :class:`VisualFeatures` from arrays."""
    pts = np.ascontiguousarray(points, dtype="<f4").reshape(-1, 3)
    desc = np.ascontiguousarray(descriptors, dtype=np.uint8).reshape(-1, DESCRIPTOR_SIZE)
    return {"points": pts.tobytes(), "descriptors": desc.tobytes()}


@dataclass(frozen=True, eq=False)
class BeaconFrame(_Decoded):
    """A validated :class:`BeaconObservations` with its RSSI decoded once.

    ``ids``: the K detected beacons' ids; ``rssi``: (K,) float64 dBm, NaN where a beacon
    reports no signal strength (a read-only view of the message's bytes).
    """

    message: BeaconObservations
    rssi: NDArray[np.float64]

    @property
    def ids(self) -> list[str]:
        return self.message.ids

    def __len__(self) -> int:
        return len(self.message.ids)


def decode_beacons(payload: bytes) -> BeaconFrame:
    """Decode and validate a :class:`BeaconObservations` payload into its
    :class:`BeaconFrame` (the RSSI parsed once); raise :class:`ProtocolError`."""
    msg = _decode_struct(BeaconObservations, payload)
    _validate_header(msg)
    return beacon_frame(msg)


def beacon_frame(msg: BeaconObservations) -> BeaconFrame:
    """The RSSI of ``msg``, validated (one value per id, the count, no infinity, the dBm
    bounds of :mod:`server.protocol.bounds`, id lengths); :class:`ProtocolError` saying
    which is wrong."""
    rssi = _array("rssi", msg.rssi, "<f8", "float64")
    if len(rssi) != len(msg.ids):
        raise ProtocolError(
            f"field 'rssi' has {len(rssi)} values for {len(msg.ids)} ids", "length_mismatch"
        )
    if len(msg.ids) > MAX_READINGS:
        raise ProtocolError(
            f"{len(msg.ids)} detections exceed the limit of {MAX_READINGS}",
            "too_many_readings",
        )
    if len(rssi) and not np.isnan(rssi).all():  # (IR detections carry NaN only)
        if np.isinf(rssi).any():
            raise ProtocolError(
                "field 'rssi' contains infinity (use NaN for 'not measured')", "non_finite"
            )
        lo, hi = bounds.RSSI_DBM
        measured = rssi[~np.isnan(rssi)]
        if measured.min() < lo or measured.max() > hi:
            raise ProtocolError(f"field 'rssi': a value outside {lo:g}..{hi:g} dBm")
    if msg.ids and max(map(len, msg.ids)) > 64:
        k, bid = next((k, b) for k, b in enumerate(msg.ids) if len(b) > 64)
        raise ProtocolError(f"field 'ids[{k}]': {len(bid)} characters exceed 64")
    return BeaconFrame(message=msg, rssi=rssi)


@dataclass(frozen=True, eq=False)
class ScanFrame(_Decoded):
    """A validated :class:`LaserScan` with its beams decoded once.

    ``ranges``: (B,) float32 metres (a read-only view of the message's bytes; +inf or any
    value above ``range_max``: no return); ``angles``: (B,) float32 radians, beam i's
    direction ``angle_min + i * angle_increment`` in the **sensor** frame (add
    ``sensor_theta`` for the robot frame).
    """

    message: LaserScan
    ranges: NDArray[np.float32]
    angles: NDArray[np.float32]

    @property
    def range_min(self) -> float:
        return self.message.range_min

    @property
    def range_max(self) -> float:
        return self.message.range_max

    @property
    def sensor_pose(self) -> tuple[float, float, float]:
        """``(x, y, theta)`` of the sensor in the robot frame (m, m, rad)."""
        m = self.message
        return (m.sensor_x, m.sensor_y, m.sensor_theta)

    def __len__(self) -> int:
        return len(self.ranges)


def decode_scan(payload: bytes) -> ScanFrame:
    """Decode and validate a :class:`LaserScan` payload into its :class:`ScanFrame` (the
    beams parsed once); raise :class:`ProtocolError`."""
    msg = _decode_struct(LaserScan, payload)
    _validate_header(msg)
    return scan_frame(msg)


def scan_frame(msg: LaserScan) -> ScanFrame:
    """The beams of ``msg``, validated: the beam count (1..``MAX_SCAN_BEAMS``), every range
    finite and ≥ 0 or +inf (NaN and negative values refused), ``angle_min`` within ±2π,
    ``angle_increment`` finite, non-zero and spanning at most 2π, 0 ≤ ``range_min`` <
    ``range_max`` ≤ ``MAX_SCAN_RANGE_M``, the sensor's pose within ``MAX_SENSOR_OFFSET_M``
    and ±2π (:mod:`server.protocol.bounds`); :class:`ProtocolError` naming the field.

    The ranges are checked by one reduction (their minimum: NaN if one is NaN), whatever B;
    a scan that fails is searched beam by beam for the error's text."""
    if len(msg.ranges) % 4:
        raise ProtocolError(
            f"field 'ranges': {len(msg.ranges)} bytes is not a whole number of float32",
            "bad_array",
        )
    b = len(msg.ranges) // 4
    if b == 0:
        raise ProtocolError("field 'ranges': a scan needs at least one beam", "bad_array")
    if b > bounds.MAX_SCAN_BEAMS:
        raise ProtocolError(
            f"{b} beams exceed the limit of {bounds.MAX_SCAN_BEAMS}", "too_many_readings"
        )
    ranges = np.frombuffer(msg.ranges, dtype="<f4")
    if not float(ranges.min()) >= 0.0:
        _check_scan_ranges(ranges)  # raises
    A = bounds.MAX_SCAN_ANGLE_RAD
    _capped("angle_min", msg.angle_min, A, "rad")
    _capped("angle_increment", msg.angle_increment, A, "rad")
    if msg.angle_increment == 0.0:
        raise ProtocolError("field 'angle_increment': must not be 0")
    span = abs(msg.angle_increment) * (b - 1)
    if span > 2.0 * math.pi + bounds.SCAN_SPAN_TOLERANCE_RAD:
        raise ProtocolError(
            f"field 'angle_increment': {b} beams {msg.angle_increment:g} rad apart span "
            f"{span:.9g} rad, more than 2π"
        )
    _finite("range_min", msg.range_min)
    _finite("range_max", msg.range_max)
    if msg.range_min < 0.0:
        raise ProtocolError(f"field 'range_min': {msg.range_min:g} is negative")
    if not msg.range_min < msg.range_max:
        raise ProtocolError(
            f"field 'range_max': {msg.range_max:g} must exceed range_min {msg.range_min:g}"
        )
    if msg.range_max > bounds.MAX_SCAN_RANGE_M:
        raise ProtocolError(
            f"field 'range_max': {msg.range_max:g} exceeds {bounds.MAX_SCAN_RANGE_M:g} m"
        )
    _capped("sensor_x", msg.sensor_x, bounds.MAX_SENSOR_OFFSET_M, "m")
    _capped("sensor_y", msg.sensor_y, bounds.MAX_SENSOR_OFFSET_M, "m")
    _capped("sensor_theta", msg.sensor_theta, A, "rad")
    angles = (msg.angle_min + msg.angle_increment * np.arange(b)).astype(np.float32)
    angles.flags.writeable = False
    return ScanFrame(message=msg, ranges=ranges, angles=angles)


def _check_scan_ranges(ranges: NDArray[np.float32]) -> None:
    """Raise for the first bad beam: NaN (``non_finite``), or negative, -inf included."""
    nan = np.isnan(ranges)
    if nan.any():
        i = int(np.argmax(nan))
        raise ProtocolError(
            f"field 'ranges': beam {i} is NaN (send +inf for 'no return')", "non_finite"
        )
    i = int(np.argmax(ranges < 0))
    raise ProtocolError(f"field 'ranges': beam {i} is negative ({float(ranges[i]):g} m)")


def f32(values: Any) -> bytes:
    """Little-endian float32 bytes of a 1-D sequence (a :class:`LaserScan`'s ranges)."""
    return np.ascontiguousarray(values, dtype="<f4").tobytes()


def f64_array(name: str, raw: bytes) -> FloatArray:
    """A writable float64 copy of the "<f8" bytes of field ``name``."""
    return _array(name, raw, "<f8", "float64").astype(np.float64)


def i64_array(name: str, raw: bytes) -> IntArray:
    """A writable int64 copy of the "<i8" bytes of field ``name``."""
    return _array(name, raw, "<i8", "int64").astype(np.int64)


def _array(name: str, raw: bytes, dtype: str, what: str) -> NDArray[Any]:
    """A read-only view of the bytes of field ``name`` as ``dtype`` (8 bytes each)."""
    if len(raw) % 8:
        raise ProtocolError(
            f"field {name!r}: {len(raw)} bytes is not a whole number of {what}", "bad_array"
        )
    return np.frombuffer(raw, dtype=dtype)


def _finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ProtocolError(f"field {name!r}: {value} is not finite", "non_finite")


def _capped(name: str, value: float | None, cap: float, unit: str) -> None:
    """Finite and ``|value| ≤ cap`` (None passes: an optional field left out)."""
    if value is None:
        return
    _finite(name, value)
    if abs(value) > cap:
        raise ProtocolError(f"field {name!r}: |{value:g}| exceeds {cap:g} {unit}")


def _capped_array(name: str, values: FloatArray, cap: float, unit: str) -> None:
    if len(values) and float(np.abs(values).max()) > cap:
        raise ProtocolError(f"field {name!r}: a value beyond ±{cap:g} {unit}")


def _validate_header(msg: Message) -> None:
    if msg.v != PROTOCOL_VERSION:
        raise ProtocolError(
            f"{type(msg).__name__}: protocol version {msg.v} is not supported "
            f"(expected {PROTOCOL_VERSION})",
            "bad_version",
        )
    if not is_valid_id(msg.robot_id):
        raise ProtocolError(
            f"field 'robot_id': {msg.robot_id!r} must match [A-Za-z0-9_-]{{1,64}}", "bad_robot_id"
        )
    if msg.seq < 0:
        raise ProtocolError(f"field 'seq': {msg.seq} is negative", "bad_seq")
    if msg.seq > bounds.INT64_MAX:
        raise ProtocolError(f"field 'seq': {msg.seq} exceeds 2**63-1", "bad_seq")
    _finite("t", msg.t)


def _validate(msg: Message) -> None:
    _validate_header(msg)
    # Global caps from server.protocol.bounds (the decoder knows no map).
    C, A = bounds.MAX_COORDINATE_M, bounds.MAX_ANGLE_RAD
    if isinstance(msg, Odometry):
        _capped("dx", msg.dx, C, "m")
        _capped("dy", msg.dy, C, "m")
        _capped("dtheta", msg.dtheta, A, "rad")
    elif isinstance(msg, LandmarkObservations):
        landmark_frame(msg)
    elif isinstance(msg, BeaconObservations):
        beacon_frame(msg)
    elif isinstance(msg, VisualFeatures):
        if len(msg.points) % 12:
            raise ProtocolError(
                f"field 'points': {len(msg.points)} bytes is not a whole number of 3 float32",
                "bad_array",
            )
        k = len(msg.points) // 12
        if k > MAX_FEATURES:
            raise ProtocolError(
                f"{k} features exceed the limit of {MAX_FEATURES}", "too_many_readings"
            )
        if len(msg.descriptors) != k * DESCRIPTOR_SIZE:
            raise ProtocolError(
                f"field 'descriptors': {len(msg.descriptors)} bytes for {k} points; "
                f"expected {k * DESCRIPTOR_SIZE} ({DESCRIPTOR_SIZE} per feature)",
                "length_mismatch",
            )
        points = np.frombuffer(msg.points, dtype="<f4")
        if not np.isfinite(points).all():
            raise ProtocolError("field 'points' contains NaN or infinity", "non_finite")
        _capped_array("points", points.astype(np.float64), C, "m")
    elif isinstance(msg, LaserScan):
        scan_frame(msg)
    elif isinstance(msg, Truth):
        _capped("x", msg.x, C, "m")
        _capped("y", msg.y, C, "m")
        _capped("theta", msg.theta, A, "rad")
    elif isinstance(msg, PoseReport):
        _validate_pose_report(msg)
    elif isinstance(msg, RobotCommand):
        if msg.kind not in ("kidnap",):
            raise ProtocolError(f"field 'kind': {msg.kind[:64]!r} is not a known command")
        _capped("x", msg.x, C, "m")
        _capped("y", msg.y, C, "m")
        _capped("theta", msg.theta, A, "rad")


def _validate_pose_report(msg: PoseReport) -> None:
    """Another instance's estimate, checked like a robot's input: it becomes REST answers
    and the viewer's drawing on every instance."""
    if len(msg.mean) != 24 or len(msg.cov) != 72:
        raise ProtocolError("fields 'mean'/'cov' must hold 3 and 9 float64", "bad_array")
    mean = np.frombuffer(msg.mean, dtype="<f8")
    if not np.isfinite(mean).all() or not np.isfinite(np.frombuffer(msg.cov, "<f8")).all():
        raise ProtocolError("fields 'mean'/'cov' contain NaN or infinity", "non_finite")
    _capped_array("mean", mean[:2], bounds.MAX_COORDINATE_M, "m")
    _capped("mean[2]", float(mean[2]), bounds.MAX_ANGLE_RAD, "rad")
    for name, value in (("position_std", msg.position_std), ("heading_std", msg.heading_std)):
        _finite(name, value)
        if value < 0:
            raise ProtocolError(f"field {name!r}: {value:g} is negative")
    _finite("server_time", msg.server_time)
    if msg.health not in POSE_HEALTH:
        raise ProtocolError(
            f"field 'health': {msg.health[:64]!r} is not one of {', '.join(POSE_HEALTH)}"
        )
    if not 0 <= msg.n_particles <= bounds.MAX_PARTICLES:
        raise ProtocolError(
            f"field 'n_particles': {msg.n_particles} is outside 0..{bounds.MAX_PARTICLES}"
        )
    if not is_valid_id(msg.map_id):
        raise ProtocolError(f"field 'map_id': {msg.map_id[:80]!r} must match [A-Za-z0-9_-]{{1,64}}")
    if msg.shard and not is_valid_id(msg.shard):
        raise ProtocolError(
            f"field 'shard': {msg.shard[:80]!r} must be empty or match [A-Za-z0-9_-]{{1,64}}"
        )
    if not 0 <= msg.epoch <= bounds.INT64_MAX:
        raise ProtocolError(f"field 'epoch': {msg.epoch} is outside 0..2**63-1")
    _validate_modes(msg.modes)


def _validate_modes(modes: tuple[PoseMode, ...]) -> None:
    """A report's hypotheses: at most :data:`MAX_POSE_MODES`, each mean like the report's,
    each cov finite, symmetric (:data:`~server.protocol.bounds.COV_SYMMETRY_TOLERANCE`)
    with variances ≥ 0, each weight in [0, 1], the weights summing to at most 1."""
    if len(modes) > MAX_POSE_MODES:  # (the decoder's bound; kept for a built report)
        raise ProtocolError(
            f"field 'modes': {len(modes)} modes exceed the limit of {MAX_POSE_MODES}",
            "too_many_readings",
        )
    total = 0.0
    for k, mode in enumerate(modes):
        where = f"modes[{k}]"
        if len(mode.mean) != 24 or len(mode.cov) != 72:
            raise ProtocolError(
                f"fields '{where}.mean'/'{where}.cov' must hold 3 and 9 float64", "bad_array"
            )
        mean = np.frombuffer(mode.mean, dtype="<f8")
        cov = np.frombuffer(mode.cov, dtype="<f8").reshape(3, 3)
        if not np.isfinite(mean).all() or not np.isfinite(cov).all():
            raise ProtocolError(
                f"fields '{where}.mean'/'{where}.cov' contain NaN or infinity", "non_finite"
            )
        _capped_array(f"{where}.mean", mean[:2], bounds.MAX_COORDINATE_M, "m")
        _capped(f"{where}.mean[2]", float(mean[2]), bounds.MAX_ANGLE_RAD, "rad")
        diag = np.diag(cov)
        if (diag < 0).any():
            i = int(np.argmax(diag < 0))
            raise ProtocolError(
                f"field '{where}.cov': variance [{i}][{i}] = {diag[i]:g} is negative"
            )
        scale = max(1.0, float(np.abs(diag).max()))
        if float(np.abs(cov - cov.T).max()) > bounds.COV_SYMMETRY_TOLERANCE * scale:
            raise ProtocolError(f"field '{where}.cov' is not symmetric")
        _finite(f"{where}.weight", mode.weight)
        if not 0.0 <= mode.weight <= 1.0 + MODE_WEIGHT_SUM_TOLERANCE:  # (rounding)
            raise ProtocolError(f"field '{where}.weight': {mode.weight:g} is outside 0..1")
        total += mode.weight
    if total > 1.0 + MODE_WEIGHT_SUM_TOLERANCE:
        raise ProtocolError(f"field 'modes': the weights sum to {total:.9g}, more than 1")
