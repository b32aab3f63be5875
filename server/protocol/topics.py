"""The topics of a robot's keys and the message type each one carries: one table.

=============  ===============================  ============================
topic          message type                     direction
=============  ===============================  ============================
``odom``       :class:`Odometry`                robot → server (inbound)
``landmarks``  :class:`LandmarkObservations`    robot → server (inbound)
``beacons``    :class:`BeaconObservations`      robot → server (inbound)
``features``   :class:`VisualFeatures`          robot → server (inbound)
``scan``       :class:`LaserScan`               robot → server (inbound)
``truth``      :class:`Truth`                   simulator → anyone
``pose``       :class:`PoseReport`              server → anyone
``cmd``        :class:`RobotCommand`            anyone → simulated robot
``alive``      (a liveliness token, no message)
=============  ===============================  ============================

:data:`INBOUND` is what the server subscribes to and feeds its filters
(``server.bus.bridge``, the service's decoder, :func:`decode_inbound`); :func:`topic_of`
names a message's topic
(the robot session files a frame's parts by it). ``server.protocol.keys`` builds the key
expressions of :data:`ROBOT_TOPICS`.
"""

from __future__ import annotations

from typing import Final

from .messages import (
    BeaconFrame,
    BeaconObservations,
    LandmarkFrame,
    LandmarkObservations,
    LaserScan,
    Message,
    Odometry,
    PoseReport,
    RobotCommand,
    ScanFrame,
    Truth,
    VisualFeatures,
    decode_beacons,
    decode_landmarks,
    decode_message,
    decode_scan,
)

InboundMessage = Odometry | LandmarkObservations | BeaconObservations | VisualFeatures | LaserScan
"""A message the server takes from a robot."""

Inbound = Odometry | LandmarkFrame | BeaconFrame | VisualFeatures | ScanFrame
"""An inbound message as the service handles it (landmark arrays, RSSI and beams decoded
once)."""

INBOUND: Final[dict[str, type[InboundMessage]]] = {
    "odom": Odometry,
    "landmarks": LandmarkObservations,
    "beacons": BeaconObservations,
    "features": VisualFeatures,
    "scan": LaserScan,
}
"""Inbound topic → message type, in the order the server subscribes."""

OUTBOUND: Final[dict[str, type[Message]]] = {
    "truth": Truth,
    "pose": PoseReport,
    "cmd": RobotCommand,
}
"""The other topics that carry a message, → its type."""

INPUT_TOPICS: Final = tuple(INBOUND)
"""The inbound topics: ``("odom", "landmarks", "beacons", "features", "scan")``."""

ROBOT_TOPICS: Final = (*INBOUND, *OUTBOUND, "alive")
"""Every topic under ``<prefix>/robot/<id>/``."""

_TOPIC_OF: Final[dict[type, str]] = {
    **{t: name for name, t in INBOUND.items()},
    **{t: name for name, t in OUTBOUND.items()},
    LandmarkFrame: "landmarks",
    BeaconFrame: "beacons",
    ScanFrame: "scan",
}


def topic_of(msg: Message | LandmarkFrame | BeaconFrame | ScanFrame) -> str:
    """The topic that carries ``msg`` (``LandmarkFrame`` → ``"landmarks"``, ``BeaconFrame``
    → ``"beacons"``, ``ScanFrame`` → ``"scan"``)."""
    return _TOPIC_OF[type(msg)]


def decode_inbound(topic: str, payload: bytes) -> Inbound:
    """Decode and validate the payload of an inbound ``topic``; landmarks come back as a
    :class:`LandmarkFrame`, beacons as a :class:`BeaconFrame` and scans as a
    :class:`ScanFrame` (arrays parsed once).
    ``KeyError`` for a topic not in :data:`INBOUND`;
    :class:`~server.protocol.messages.ProtocolError` for a bad payload."""
    message_type = INBOUND[topic]
    if message_type is LandmarkObservations:
        return decode_landmarks(payload)
    if message_type is BeaconObservations:
        return decode_beacons(payload)
    if message_type is LaserScan:
        return decode_scan(payload)
    msg = decode_message(message_type, payload)
    assert isinstance(msg, Odometry | VisualFeatures)
    return msg
