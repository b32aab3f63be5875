"""Robots moving between server instances (shards): a robot this instance comes to own
starts its filter from the pose its previous owner last published, and a robot that
moves away has its session dropped here.

Both run on the robot's worker (queued, never waited for: the bus thread that learns of
the move must not block). The seeding goes through the relocalize path: the report's
mean and covariance are checked like a REST ``pose`` relocalize
(:func:`~server.service.relocalize.relocalize_region`: bounds, the map's room) and drawn
by :func:`server.core.seeding.seed_poses`; a report that fails the checks (a lost
robot's huge covariance, a pose outside the room) leaves the new session's global spread.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from concurrent.futures import Future

import numpy as np

from server.core.seeding import seed_poses
from server.service.mapping import MappingSessions
from server.service.relocalize import relocalize_region
from server.service.robots import RobotRegistry
from server.service.workers import Worker, WorkerPool
from server.store.base import NotFound

log = logging.getLogger("beaconloc.service")


def adopt(
    pool: WorkerPool,
    registry: RobotRegistry,
    robot_id: str,
    mean: Sequence[float],
    cov: Sequence[Sequence[float]],
    *,
    clock: Callable[[], float],
    per_worker: int,
    map_id: str | None = None,
) -> Future[object]:
    """Queue the adoption of ``robot_id`` from a published pose (see the module doc).

    Args:
        pool: the service's workers.
        registry: the robots' sessions (a new one is created on the robot's map).
        robot_id: the robot that moved to this instance.
        mean: (3,) the last published (x, y, θ), world frame (m, rad): the best mode's.
        cov: (3, 3) the published covariance about it (m², rad²), which covers every
            mode. The filter resumes from this one Gaussian: a hand-over keeps the best
            mode and the spread of the others, not the others as clusters of their own.
        clock: the service clock (the session's ``last_seen``).
        per_worker: the sessions a worker holds at most.
        map_id: the map the previous owner localized it on: a new session starts on it
            when it is stored (else on the map this instance would give the robot).

    Returns:
        The future of the worker call: True when the filter was seeded from the pose,
        False when the robot kept a global spread (no map, no room on its worker, or a
        pose the checks refused).
    """
    pose = (float(mean[0]), float(mean[1]), float(mean[2]))
    rows = [[float(v) for v in row] for row in np.asarray(cov, dtype=float).reshape(3, 3)]

    def apply(worker: Worker) -> bool:
        session = worker.sessions.get(robot_id)
        if session is None:
            if len(worker.sessions) >= per_worker:
                return False
            catalogue = registry.catalogue
            if map_id and map_id != catalogue.map_for(robot_id):
                try:
                    catalogue.map_model(map_id)
                except NotFound:
                    pass
                else:
                    catalogue.assign(robot_id, map_id)
            session = registry.create(worker, robot_id)
        if session is None or session.unbound is not None:
            return False
        session.online = True
        session.last_seen = clock()
        try:
            region = relocalize_region("pose", session.map.declared_room, pose=pose, cov=rows)
        except ValueError as err:
            log.warning("robot %s moved here; its published pose is not used: %s", robot_id, err)
            return False
        loc = session.localizer
        loc.relocalize(seed_poses(region, loc.config.n_particles, loc.rng))
        log.info("robot %s moved here; its filter starts from its published pose", robot_id)
        return True

    fut = pool.post(robot_id, apply)
    fut.add_done_callback(_log_failure(robot_id, "adopting"))
    return fut


def drop(
    pool: WorkerPool, registry: RobotRegistry, mapping: MappingSessions, robot_id: str
) -> Future[object]:
    """Queue the removal of ``robot_id``'s session (it moved to another instance); the
    payloads queued before it are handled first. The future's result: whether there was
    a session. A mapping session of the robot ends with it, unsaved."""

    def apply(worker: Worker) -> bool:
        session = worker.sessions.pop(robot_id, None)
        if session is None:
            return False
        registry.drop(robot_id)
        mapping.drop(robot_id)
        log.info("robot %s moved to another instance; its session here is dropped", robot_id)
        return True

    fut = pool.post(robot_id, apply)
    fut.add_done_callback(_log_failure(robot_id, "dropping"))
    return fut


def _log_failure(robot_id: str, what: str) -> Callable[[Future[object]], None]:
    def done(fut: Future[object]) -> None:
        err = fut.exception()
        if err is not None:
            log.error("%s robot %s failed: %s", what, robot_id, err)

    return done
