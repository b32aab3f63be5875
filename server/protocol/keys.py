"""Zenoh key expressions of BeaconLoc, under a configurable prefix (default ``beaconloc``).

====================================  =========================  ==========================
key                                   direction                  payload (``messages``)
====================================  =========================  ==========================
``<prefix>/robot/<id>/odom``          robot → server             :class:`Odometry`
``<prefix>/robot/<id>/landmarks``     robot → server             :class:`LandmarkObservations`
``<prefix>/robot/<id>/beacons``       robot → server             :class:`BeaconObservations`
``<prefix>/robot/<id>/features``      robot → server             :class:`VisualFeatures`
``<prefix>/robot/<id>/scan``          robot → server             :class:`LaserScan`
``<prefix>/robot/<id>/truth``         simulator → anyone         :class:`Truth` (never fed
                                                                 to the filter)
``<prefix>/robot/<id>/pose``          server → anyone; also a    :class:`PoseReport`
                                      queryable (latest pose)
``<prefix>/robot/<id>/cmd``           anyone → simulated robot   :class:`RobotCommand`
``<prefix>/robot/<id>/alive``         liveliness token           (none)
``<prefix>/server/<instance>/alive``  liveliness token           (none)
``<prefix>/cluster/<c>/<instance>``   liveliness token; also a   (none; the queryable
                                      queryable (membership)     replies with an empty
                                                                 sample on its own key)
``<prefix>/cluster/<c>/events/maps``  server → the cluster's     :class:`~server.protocol.
                                      other instances            map_events.MapChanged`
====================================  =========================  ==========================

Cluster ids follow the id rule too; the instances holding a ``cluster/<c>/*`` token are
the live members among which robots are shared (:mod:`server.protocol.rendezvous`).

Robot ids and instance names match ``[A-Za-z0-9_-]{1,64}`` (the one id rule,
:mod:`server.protocol.ids`): no ``/``, ``*``, ``$`` or ``?``, which would change a key
expression's meaning. The topics and their message types are :mod:`server.protocol.topics`.
"""

from __future__ import annotations

from dataclasses import dataclass

from .ids import ID_PATTERN, check_id, is_valid_id
from .topics import ROBOT_TOPICS

__all__ = ["DEFAULT_PREFIX", "ID_PATTERN", "ROBOT_TOPICS", "Keys", "check_id", "is_valid_id"]

DEFAULT_PREFIX = "beaconloc"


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

    def cluster_member(self, cluster: str, instance: str) -> str:
        """The membership key of ``instance`` in ``cluster``."""
        return (
            f"{self.prefix}/cluster/{check_id(cluster, 'cluster id')}/"
            f"{check_id(instance, 'server instance')}"
        )

    def cluster_members(self, cluster: str) -> str:
        """Key expression matching every member of ``cluster``."""
        return f"{self.prefix}/cluster/{check_id(cluster, 'cluster id')}/*"

    def cluster_map_events(self, cluster: str) -> str:
        """The key of ``cluster``'s map change announcements (two chunks after the cluster
        id, so that it never matches a member key ``cluster/<c>/*``)."""
        return f"{self.prefix}/cluster/{check_id(cluster, 'cluster id')}/events/maps"

    def parse_cluster_member(self, cluster: str, key: str) -> str | None:
        """The instance of a membership key of ``cluster`` under this prefix, or None."""
        head = f"{self.prefix}/cluster/{cluster}/"
        if not key.startswith(head):
            return None
        instance = key[len(head) :]
        return instance if is_valid_id(instance) else None

    def parse_robot(self, key: str) -> tuple[str, str] | None:
        """``(robot_id, topic)`` of a robot key under this prefix, or None."""
        head = f"{self.prefix}/robot/"
        if not key.startswith(head):
            return None
        rest = key[len(head) :].split("/")
        if len(rest) != 2 or rest[1] not in ROBOT_TOPICS or not is_valid_id(rest[0]):
            return None
        return rest[0], rest[1]
