"""The viewer's command port: the writes the viewer makes to the service, the cluster and
the robots, in one narrow interface (:class:`Commands`) handed to the write actions.

:class:`ServiceCommands` is the one implementation: a relocalize goes to this instance's
service (what the REST relocalize call does) or, for a robot another instance owns, as
the REST body to its owner through the fleet directory; a kidnap is a
:class:`RobotCommand` to the robot itself on ``robot/<id>/cmd``, over the bus once one is
connected; a beacon goes through ``service.create_beacon`` (what ``POST
/maps/{id}/beacons`` does). The service and the store check every value.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any, Protocol

from server.bus.base import Bus
from server.protocol.keys import Keys
from server.protocol.messages import RobotCommand, encode, encoding_of
from server.service.fleet import FleetDirectory
from server.service.service import LocalizationService, UnknownRobot
from server.store.base import BeaconRecord


class CommandFailed(Exception):
    """A command the service or the robot's owner refused; the message says why.

    Args:
        message: The refusal, as the service or the owner gave it.
        owner: The instance that refused (None: this one).
    """

    def __init__(self, message: str, owner: str | None = None) -> None:
        super().__init__(message)
        self.owner = owner


class NoBus(CommandFailed):
    """A command that needs the bus, sent while none is connected."""


class Commands(Protocol):
    """The viewer's writes (any thread)."""

    def relocalize(
        self, robot_id: str, center: tuple[float, float] | None, radius: float
    ) -> str | None:
        """Relocalize a robot globally (``center`` None) or uniformly in the circle of
        ``radius`` around ``center`` (x, y; world frame, metres), wherever it is localized.

        Returns:
            The instance that took the command (None: this one).

        Raises:
            CommandFailed: Refused (an unknown robot, bad values, no owner answering).
        """
        ...

    def kidnap(self, robot_id: str) -> None:
        """Tell a simulated robot to jump to a random free pose.

        Raises:
            NoBus: No bus is connected.
            Exception: Publishing failed (the bus's own error).
        """
        ...

    def create_beacon(self, map_id: str, record: BeaconRecord) -> None:
        """Store a beacon on a map.

        Raises:
            StoreError: The store refused the record (a taken id, outside the room).
            ValueError: A value out of range.
        """
        ...

    def beacon_ids(self, map_id: str) -> set[str]:
        """The ids the map's beacons have (to choose a free one).

        Raises:
            StoreError: The map could not be read.
        """
        ...


class ServiceCommands:
    """The viewer's writes through the service, the fleet directory and the bus.

    Args:
        service: This instance's service (relocalize, beacons).
        fleet: The cluster's directory: who owns a robot, and the forwarding of a
            relocalize to its owner.
        keys: The bus key layout (for ``robot/<id>/cmd``).
    """

    def __init__(self, service: LocalizationService, fleet: FleetDirectory, keys: Keys) -> None:
        self.service = service
        self.fleet = fleet
        self.keys = keys
        self._bus: Bus | None = None
        self._seq = 0
        self._lock = threading.Lock()

    def connect(self, bus: Bus | None, keys: Keys | None = None) -> None:
        """Send robot commands on ``bus`` (None: on none, e.g. once the viewer stops)."""
        if keys is not None:
            self.keys = keys
        self._bus = bus

    def relocalize(
        self, robot_id: str, center: tuple[float, float] | None, radius: float
    ) -> str | None:
        owner = self.fleet.owner(robot_id)
        if not owner.local:
            return self._relocalize_remote(robot_id, str(owner.instance), center, radius)
        try:
            if center is None:
                self.service.relocalize(robot_id, "global")
            else:
                self.service.relocalize(robot_id, "circle", center=center, radius=radius)
        except (UnknownRobot, TimeoutError, ValueError) as err:
            raise CommandFailed(str(err)) from err
        return None

    def _relocalize_remote(
        self, robot_id: str, owner: str, center: tuple[float, float] | None, radius: float
    ) -> str:
        """The REST relocalize body, forwarded to the owner (which checks it with the REST
        schema and runs ``service.relocalize``)."""
        body: dict[str, Any] = {"mode": "global"}
        if center is not None:
            body = {"mode": "circle", "circle": {"x": center[0], "y": center[1], "radius": radius}}
        try:
            raw = json.dumps(body, allow_nan=False).encode()
        except ValueError as err:
            raise CommandFailed(str(err)) from err
        reply = self.fleet.forward(robot_id, "relocalize", raw)
        if reply.status != 202:
            detail = reply.body.get("detail") if isinstance(reply.body, dict) else reply.body
            raise CommandFailed(f"{detail}", owner=owner)
        return owner

    def kidnap(self, robot_id: str) -> None:
        bus = self._bus
        if bus is None:
            raise NoBus("kidnap needs the bus, which is not connected")
        with self._lock:
            seq = self._seq
            self._seq += 1
        cmd = RobotCommand(robot_id=robot_id, seq=seq, t=time.time(), kind="kidnap")
        bus.publish(
            self.keys.robot(robot_id, "cmd"), encode(cmd), encoding=encoding_of(RobotCommand)
        )

    def create_beacon(self, map_id: str, record: BeaconRecord) -> None:
        self.service.create_beacon(map_id, record)

    def beacon_ids(self, map_id: str) -> set[str]:
        return {b.id for b in self.service.catalogue.beacons(map_id, limit=100_000)}
