"""Zenoh key expressions of BeaconLoc, under a configurable prefix (default ``beaconloc``).

====================================  =========================  ==========================
key                                   direction                  payload (``messages``)
====================================  =========================  ==========================
``<prefix>/robot/<id>/odom``          robot → server             :class:`Odometry`
``<prefix>/robot/<id>/landmarks``     robot → server             :class:`LandmarkObservations`
``<prefix>/robot/<id>/beacons``       robot → server             :class:`BeaconObservations`
``<prefix>/robot/<id>/features``      robot → server             :class:`VisualFeatures`
``<prefix>/robot/<id>/truth``         simulator → anyone         :class:`Truth` (never fed
                                                                 to the filter)
``<prefix>/robot/<id>/pose``          server → anyone; also a    :class:`PoseReport`
                                      queryable (latest pose)
``<prefix>/robot/<id>/cmd``           anyone → simulated robot   :class:`RobotCommand`
``<prefix>/robot/<id>/alive``         liveliness token           (none)
``<prefix>/server/<instance>/alive``  liveliness token           (none)
====================================  =========================  ==========================

Robot ids and instance names match ``[A-Za-z0-9_-]{1,64}``: no ``/``, ``*``, ``$`` or
``?``, which would change a key expression's meaning.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""Robot, server, map and beacon ids: 1–64 characters from ``A–Z a–z 0–9 _ -``, the
whole string (use :func:`is_valid_id`: ``re.match`` with ``$`` would let a trailing
newline through)."""
DEFAULT_PREFIX = "beaconloc"
ROBOT_TOPICS = ("odom", "landmarks", "beacons", "features", "truth", "pose", "cmd", "alive")


def is_valid_id(value: object) -> bool:
    """Whether ``value`` is a string made entirely of 1–64 of ``[A-Za-z0-9_-]`` (the one
    id rule of BeaconLoc: key chunks, message ``robot_id``, stored map and beacon ids)."""
    return isinstance(value, str) and ID_PATTERN.fullmatch(value) is not None


def check_id(value: str, what: str = "robot id") -> str:
    """Return ``value`` if it is a valid id (:func:`is_valid_id`), else raise ValueError
    saying why (``what`` names the id in the message)."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, got {type(value).__name__}")
    if not is_valid_id(value):
        raise ValueError(f"{what} {value[:80]!r} must match [A-Za-z0-9_-]{{1,64}}")
    return value


@dataclass(frozen=True)
class Keys:
    """Builds and parses the key expressions for one prefix."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        parts = self.prefix.split("/")
        if not self.prefix or any(not p or any(c in p for c in "*$?#") for p in parts):
            raise ValueError(f"key prefix {self.prefix!r} must be non-empty chunks without * $ ? #")

    def robot(self, robot_id: str, topic: str) -> str:
        """The key of ``topic`` (one of :data:`ROBOT_TOPICS`) for one robot."""
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown topic {topic!r}; expected one of {ROBOT_TOPICS}")
        return f"{self.prefix}/robot/{check_id(robot_id)}/{topic}"

    def all_robots(self, topic: str) -> str:
        """Key expression matching ``topic`` of every robot, e.g. ``beaconloc/robot/*/odom``."""
        if topic not in ROBOT_TOPICS:
            raise ValueError(f"unknown topic {topic!r}; expected one of {ROBOT_TOPICS}")
        return f"{self.prefix}/robot/*/{topic}"

    def server_alive(self, instance: str) -> str:
        return f"{self.prefix}/server/{check_id(instance, 'server instance')}/alive"

    def all_servers_alive(self) -> str:
        return f"{self.prefix}/server/*/alive"

    def parse_robot(self, key: str) -> tuple[str, str] | None:
        """``(robot_id, topic)`` of a robot key under this prefix, or None."""
        head = f"{self.prefix}/robot/"
        if not key.startswith(head):
            return None
        rest = key[len(head) :].split("/")
        if len(rest) != 2 or rest[1] not in ROBOT_TOPICS or not is_valid_id(rest[0]):
            return None
        return rest[0], rest[1]
