"""The robots this server holds a session for: created on a robot's worker when it first
shows up (on the map the catalogue gives it), read from any thread, forgotten after a
long silence."""

from __future__ import annotations

import logging
import threading
import zlib
from dataclasses import dataclass, replace

import numpy as np

from server.core.localizer import Localizer, config_for_strategy
from server.service.catalogue import MapCatalogue
from server.service.config import ServiceConfig
from server.service.maps import MapModel
from server.service.ordering import RobotClock
from server.service.session import RobotSession, Snapshot
from server.service.workers import Worker
from server.store.base import NotFound

log = logging.getLogger("beaconloc.service")

UNBOUND = "unbound"
"""The health of a robot whose map was deleted under it (it has no map and no pose)."""


class UnknownRobot(LookupError):
    """No robot with that id has been seen (or it has no mapping session)."""


@dataclass(frozen=True, kw_only=True)
class RobotStatus:
    """``map_id`` None and ``health`` :data:`UNBOUND` (with ``unbound_reason``) for a
    robot whose map was deleted: it is fed nothing until it is given a map again."""

    robot_id: str
    online: bool
    map_id: str | None
    health: str | None
    last_seen: float
    counters: dict[str, int]
    pose: Snapshot | None
    unbound_reason: str | None = None


class RobotRegistry:
    """Every robot's session by id (each session also lives on its robot's worker)."""

    def __init__(self, config: ServiceConfig, catalogue: MapCatalogue) -> None:
        self.config = config
        self.catalogue = catalogue
        self._lock = threading.Lock()
        self._sessions: dict[str, RobotSession] = {}
        self.forgotten = 0
        """Robots dropped after a long silence."""

    def create(self, worker: Worker, robot_id: str) -> RobotSession | None:
        """A new session for ``robot_id`` on ``worker`` (its own), on the robot's map;
        None when it has no map to localize on."""
        map_id = self.catalogue.map_for(robot_id)
        if map_id is None:
            return None
        try:
            model = self.catalogue.map_model(map_id)
        except NotFound:
            return None
        cfg = self.config
        session = RobotSession(
            robot_id,
            localizer=self._new_localizer(robot_id, model),
            map_model=model,
            steps=worker.batch,
            hold_s=cfg.hold_s,
            trajectory_length=cfg.trajectory_length,
            particle_sample=cfg.particle_sample,
            clock=RobotClock(max_jump_s=cfg.max_clock_jump_s, adopt_after=cfg.clock_reset_after),
        )
        worker.sessions[robot_id] = session
        with self._lock:
            self._sessions[robot_id] = session
        log.info("robot %s appeared; localizing on map %s", robot_id, map_id)
        return session

    def _new_localizer(self, robot_id: str, model: MapModel) -> Localizer:
        cfg = config_for_strategy(
            self.config.strategy,
            self.config.n_particles,
            base=replace(self.config.base, laser=self.config.laser),
        )
        if self.config.seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng([self.config.seed, zlib.crc32(robot_id.encode())])
        return Localizer(
            cfg,
            landmarks=model.landmarks,
            beacons=model.beacons,
            room=model.room,
            rng=rng,
            grid=model.laser,
        )

    def forget(self, robot_id: str) -> None:
        """Drop a session its worker forgot."""
        with self._lock:
            self._sessions.pop(robot_id, None)
            self.forgotten += 1
        log.info("robot %s forgotten after %.0f s offline", robot_id, self.config.forget_after_s)

    def drop(self, robot_id: str) -> None:
        """Drop a session its worker removed (the robot moved to another instance)."""
        with self._lock:
            self._sessions.pop(robot_id, None)

    def session(self, robot_id: str) -> RobotSession:
        """The robot's session (``UnknownRobot`` if it has not been seen)."""
        with self._lock:
            session = self._sessions.get(robot_id)
        if session is None:
            raise UnknownRobot(f"robot {robot_id!r} has not been seen")
        return session

    def sessions(self) -> list[RobotSession]:
        with self._lock:
            return list(self._sessions.values())

    def ids(self) -> list[str]:
        with self._lock:
            return sorted(self._sessions)

    def on_map(self, map_id: str) -> list[str]:
        """The robots localizing on ``map_id`` (bound to it), sorted."""
        return sorted(
            s.robot_id for s in self.sessions() if s.unbound is None and s.map.map_id == map_id
        )

    def status(self, robot_id: str) -> RobotStatus:
        """The robot's :class:`RobotStatus` now (``UnknownRobot`` if not seen)."""
        s = self.session(robot_id)
        unbound = s.unbound
        if unbound is not None:
            health: str | None = UNBOUND
        else:
            health = None if s.latest is None else s.latest.health
        return RobotStatus(
            robot_id=robot_id,
            online=s.online,
            map_id=None if unbound is not None else s.map.map_id,
            health=health,
            last_seen=s.last_seen,
            counters=s.counters.as_dict(),
            pose=None if unbound is not None else s.latest,
            unbound_reason=unbound,
        )
