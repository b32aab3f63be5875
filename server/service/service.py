"""The localization service: a facade over the workers, ingestion, maps and mapping.

Knows nothing of HTTP or Zenoh: the bus adapter calls :meth:`LocalizationService.ingest`
with raw payloads and subscribes to snapshots; the REST API calls the other methods and
reads maps through :attr:`LocalizationService.catalogue`.

Threads. Every robot belongs to one worker thread (:mod:`server.service.workers`); only
that thread touches the robot's session, so a filter step needs no lock. Reads (poses,
trajectories) take immutable snapshots. Control calls (bind a map, relocalize) are
queued to the robot's worker and waited for. Parts: :mod:`~server.service.ingest`
(decode, plausibility, rejections), :mod:`~server.service.catalogue` (maps, beacons,
landmarks and their rules), :mod:`~server.service.mapping` (mapping sessions),
:mod:`~server.service.relocalize` with :mod:`server.core.seeding` (relocalizing).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import replace

import numpy as np

from server.core.seeding import seed_poses
from server.protocol.ids import check_id
from server.service import handover
from server.service.catalogue import MapCatalogue, StoredProblem
from server.service.config import ServiceConfig
from server.service.ingest import Ingest
from server.service.map_health import EntryHealth, map_health
from server.service.mapping import ExistingLandmarks, MappingSessions, MappingStatus
from server.service.maps import MapModel
from server.service.metrics import ServiceMetrics, sum_counters
from server.service.relocalize import RelocalizeMode, relocalize_region
from server.service.robots import UNBOUND, RobotRegistry, RobotStatus, UnknownRobot
from server.service.session import RobotSession, Snapshot
from server.service.workers import (
    Payload,
    Worker,
    WorkerHooks,
    WorkerPool,
    WorkerTiming,
    per_worker_limit,
)
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord, Store, StoreError

log = logging.getLogger("beaconloc.service")


class LocalizationService:
    """Maps, beacons and one particle filter per robot.

    Args:
        store: where maps, landmarks and beacons persist.
        config: the tunables.
        clock: the wall clock (Unix s) stamped on messages and snapshots.
    """

    def __init__(
        self, store: Store, config: ServiceConfig, *, clock: Callable[[], float] = time.time
    ) -> None:
        self.store = store
        self.config = config
        self.clock = clock
        self._listeners: list[Callable[[Snapshot], None]] = []
        self.catalogue = MapCatalogue(
            store,
            default_map=config.default_map,
            users=self.map_users,
            changed=self._push_model,
            deleted=self._unbind,
        )
        """The maps, beacons and landmarks (the API's and the viewer's way to them)."""
        self.registry = RobotRegistry(config, self.catalogue)
        """The robots' sessions by id."""
        self._per_worker = per_worker_limit(config.max_robots, config.workers)
        self._ingest = Ingest(config, self.registry, self._per_worker)
        self.counts = self._ingest.counts
        """Messages received and rejected."""
        hooks = WorkerHooks(
            process=self._ingest.process,
            applied=self._applied,
            forget=self.registry.forget,
            clock=self._now,
        )
        timing = WorkerTiming(
            hold_s=config.hold_s,
            offline_after_s=config.offline_after_s,
            forget_after_s=config.forget_after_s,
            batch_window_s=config.batch_window_ms / 1000.0,
        )
        self._pool = WorkerPool(config.workers, hooks, timing)
        self._workers = self._pool.workers
        self.mapping = MappingSessions(
            self._pool, self.catalogue, config.base, self.registry.create
        )
        """The running mapping sessions."""
        self._lock = threading.Lock()
        self.step_s_sum = 0.0
        self.steps = 0
        self._started = False

    @property
    def rejected(self) -> dict[str, int]:
        """Messages refused before reaching a filter, by reason (live)."""
        return self.counts.rejected

    def _now(self) -> float:
        return self.clock()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Check the stored maps (:meth:`MapCatalogue.check_stored`), start the workers."""
        if not self._started:
            try:
                self.catalogue.check_stored()
            except StoreError as err:  # the store may come back; readiness reports it
                log.warning("stored maps not checked on start: %s", err)
            self._pool.start()
            self._started = True

    def stop(self) -> None:
        """Stop the workers, once each has handled what was queued before (≤ 5 s each)."""
        if self._started:
            self._pool.stop()
            self._started = False

    def add_listener(self, callback: Callable[[Snapshot], None]) -> None:
        """Call ``callback(snapshot)`` after every filter update.

        Args:
            callback: takes the update's :class:`~server.service.session.Snapshot`
                (immutable; mean (3,) and particles (M, 3) in the world frame). It runs on
                the robot's worker thread: be quick; an exception is logged, not raised.
        """
        self._listeners.append(callback)

    # ------------------------------------------------------------------ ingestion
    def _worker_of(self, robot_id: str) -> Worker:
        return self._pool.of(robot_id)

    def ingest(self, robot_id: str, topic: str, payload: bytes) -> None:
        """Queue one raw bus payload to the robot's worker (thread-safe, returns at once).

        Args:
            robot_id: the robot of the key the payload came on.
            topic: the key's topic (one of :data:`server.protocol.topics.INBOUND`; a
                ``"scan"`` is used by the filter when the robot's map has an occupancy
                grid, else only held for the viewer: :mod:`server.service.ingest`).
            payload: the MessagePack bytes, decoded and checked on the worker.
        """
        self._pool.put(Payload(robot_id, topic, payload, self.clock()))

    def reject(self, reason: str, kind: str, detail: str) -> None:
        """Count a refused message and log it, at most once per kind every 10 s.

        Args:
            reason: why (``oversize``, ``bad_key``, ...; a fixed set: it labels metrics).
            kind: what (a topic, a protocol problem kind; a fixed set too).
            detail: the log line's text (cut to 300 characters).
        """
        self.counts.reject(reason, kind, detail)

    def _applied(self, snaps: Sequence[Snapshot], t0: float) -> None:
        """Count the filter updates ``snaps`` (begun at ``perf_counter()`` ``t0``), then
        publish them; frames released by the hold timer are counted like the others."""
        if snaps:
            with self._lock:
                self.step_s_sum += time.perf_counter() - t0
                self.steps += len(snaps)
        for snap in snaps:
            for cb in self._listeners:
                try:
                    cb(snap)
                except Exception:
                    log.exception("snapshot listener failed")

    def robot_liveliness(self, robot_id: str, alive: bool) -> None:
        """A robot's liveliness token appeared or vanished (queued to its worker).

        Args:
            robot_id: the token's robot; a bad id is counted as rejected ``bad_key``.
            alive: True: online (a new robot gets a session); False: offline.
        """
        try:
            check_id(robot_id)
        except ValueError:
            self.reject("bad_key", "liveliness", f"liveliness key with robot id {robot_id!r}")
            return

        def apply(worker: Worker) -> None:
            session = worker.sessions.get(robot_id)
            if session is None and alive and len(worker.sessions) < self._per_worker:
                session = self.registry.create(worker, robot_id)
            if session is not None:
                session.online = alive
                session.last_seen = self.clock()

        self._pool.post(robot_id, apply)

    def wait_idle(self, timeout: float = 60.0) -> None:
        """Return once every worker has handled everything queued before this call (a
        no-op queued to each worker, waited for): the counters, poses and metrics then
        include all of that work.

        Args:
            timeout: seconds to wait in all (TimeoutError after).
        """
        self._pool.on_every(lambda worker: None, wait=True, timeout=timeout)

    # ------------------------------------------------------------------ control
    def _call(self, robot_id: str, fn: Callable[[Worker], object], timeout: float = 10.0) -> object:
        return self._pool.call(robot_id, fn, timeout)

    def _session(self, robot_id: str) -> RobotSession:
        return self.registry.session(robot_id)

    def set_robot_map(self, robot_id: str, map_id: str) -> None:
        """Localize ``robot_id`` on ``map_id`` from now on (relocalizing globally).

        Args:
            robot_id: the robot (need not have been seen yet: it starts on this map).
            map_id: a stored map (``NotFound`` if not).
        """
        check_id(robot_id)
        model = self.catalogue.map_model(map_id)
        self.catalogue.assign(robot_id, map_id)

        def apply(worker: Worker) -> None:
            session = worker.sessions.get(robot_id)
            if session is not None:
                session.rebind(model)

        self._pool.call(robot_id, apply)

    def relocalize(
        self,
        robot_id: str,
        mode: RelocalizeMode,
        *,
        center: tuple[float, float] | None = None,
        radius: float | None = None,
        polygon: Sequence[tuple[float, float]] | None = None,
        pose: tuple[float, float, float] | None = None,
        cov: Sequence[Sequence[float]] | None = None,
    ) -> None:
        """Start the robot's filter over: globally, in a circle or polygon (uniform
        headings), or around a pose with a 3×3 covariance (nav2's initial pose).

        Args:
            robot_id: a robot that has been seen (``UnknownRobot`` if not).
            mode: which of the regions below; an argument of another mode is refused.
            center, radius: the circle (m, world frame); 0 < radius ≤ 10 km.
            polygon: ≥ 3 (x, y) vertices (m, world frame) enclosing a positive area.
            pose, cov: (x, y, θ) (m, rad, world frame) and its (3, 3) covariance (m²,
                rad²; symmetric, positive semi-definite, bounded).

        Every value is checked against ``server.protocol.bounds`` (the REST schema and
        the viewer come through here), and the region must overlap the map's declared
        room plus its margin: ``ValueError`` saying which argument and why. The particles
        are drawn by :func:`server.core.seeding.seed_poses` from the filter's RNG.
        """
        session = self._session(robot_id)
        region = relocalize_region(
            mode,
            session.map.declared_room,
            center=center,
            radius=radius,
            polygon=polygon,
            pose=pose,
            cov=cov,
        )

        def apply(worker: Worker) -> None:
            loc = worker.sessions[robot_id].localizer
            loc.relocalize(seed_poses(region, loc.config.n_particles, loc.rng))

        self._pool.call(robot_id, apply)

    def adopt(self, robot_id: str, mean: Sequence[float], cov: Sequence[Sequence[float]],
              map_id: str | None = None) -> Future[object]:  # fmt: skip
        """A robot moved here: start its filter from its published ``mean`` (3,) and ``cov``
        (3, 3) on ``map_id`` (world frame; :func:`server.service.handover.adopt`, queued)."""
        return handover.adopt(
            self._pool, self.registry, check_id(robot_id), mean, cov,
            clock=self.clock, per_worker=self._per_worker, map_id=map_id,
        )  # fmt: skip

    def drop(self, robot_id: str) -> Future[object]:
        """A robot moved to another instance: drop its session here (queued)."""
        return handover.drop(self._pool, self.registry, self.mapping, check_id(robot_id))

    # ------------------------------------------------------------------ mapping
    def start_mapping(
        self,
        robot_id: str,
        map_id: str,
        *,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        name: str = "",
    ) -> MappingStatus:
        """Run EKF-SLAM on ``robot_id``'s stream into ``map_id``.

        The robot localizes on that map meanwhile; :meth:`finish_mapping` stores the
        confirmed landmarks, and every filter on the map picks them up at once.

        Args:
            robot_id: the robot whose stream feeds the mapper.
            map_id: the target map, created empty (named ``name``) if it is new.
            start_pose: the EKF's initial pose (x, y, θ) in the map's world frame.
            name: the new map's name (default ``"mapped by <robot_id>"``).

        Returns:
            The session's status; ``map_existed`` and ``map_landmarks`` say whether the
            map was there and how many landmarks it holds. ``Conflict`` if the robot
            already maps.
        """
        return self.mapping.start(robot_id, map_id, start_pose=start_pose, name=name)

    def mapping_status(self, robot_id: str) -> MappingStatus:
        """The robot's running mapping session (``UnknownRobot`` without one).

        Returns:
            Its frames, landmarks (all and confirmed), EKF pose and target map.
        """
        return self.mapping.status(robot_id)

    def mapping_sessions(self) -> dict[str, str]:
        """The running mapping sessions (a cheap read, never waits for a worker).

        Returns:
            Robot id → map id, in order of start.
        """
        return self.mapping.running()

    def finish_mapping(
        self,
        robot_id: str,
        *,
        save: bool = True,
        existing: ExistingLandmarks | None = None,
    ) -> MappingStatus:
        """End the mapping session; with ``save`` store its confirmed landmarks.

        A map that already has landmarks is never overwritten silently: without
        ``existing`` the call raises ``Conflict`` (saying how many the map has) and the
        session keeps running.

        Args:
            robot_id: the robot whose session ends (``UnknownRobot`` without one).
            save: store the landmarks; False cancels, leaving the map as it is.
            existing: for a map with landmarks, ``"replace"`` them with the session's
                or ``"merge"`` (keep the map's, fuse those seen again, append the new;
                :func:`~server.service.mapping.merge_records`, one atomic replace).

        Returns:
            The final status: ``saved``, ``existing`` ("new", "replace" or "merge"),
            ``matched`` / ``added`` / ``kept`` and ``map_landmarks`` as stored.
        """
        return self.mapping.finish(robot_id, save=save, existing=existing)

    # ------------------------------------------------------------------ reads
    def robot_ids(self) -> list[str]:
        """The ids of the robots this server holds a session for, sorted."""
        return self.registry.ids()

    def robot(self, robot_id: str) -> RobotStatus:
        """A robot's state now (``UnknownRobot`` if it has not been seen).

        Returns:
            Its status: online, map, health (:data:`UNBOUND` while its map is deleted),
            last seen (Unix s), session counters and latest pose (None before its first
            update or while unbound).
        """
        return self.registry.status(robot_id)

    def robots(self) -> list[RobotStatus]:
        """:meth:`robot` of every robot, by id."""
        return [self.robot(r) for r in self.robot_ids()]

    def pose(self, robot_id: str) -> Snapshot | None:
        """The robot's latest estimate (None before its first update; ``UnknownRobot``)."""
        return self._session(robot_id).latest

    def trajectory(
        self, robot_id: str, since: float = -np.inf
    ) -> list[tuple[float, float, float, float]]:
        """The robot's estimated path.

        Args:
            robot_id: a robot that has been seen (``UnknownRobot`` if not).
            since: robot time (s); only points at or after it.

        Returns:
            ``(t, x, y, θ)`` per update, oldest first (world frame, m, rad).
        """
        points = list(self._session(robot_id).trajectory)
        return [p for p in points if p[0] >= since]

    # ------------------------------------------------------------------ maps
    def map_health(self, map_id: str) -> tuple[list[EntryHealth], list[str]]:
        """How the readings of the robots this instance localizes on ``map_id`` agree with
        their beliefs, per landmark and beacon (:mod:`.map_health`; ``NotFound`` if the
        map is not stored). A cheap read; never waits for a worker.

        Returns:
            ``(entries, robots)``: the tallied landmarks and beacons, the disagreeing ones
            first, and the robots whose tallies they merge, sorted.
        """
        self.catalogue.get_map(map_id)
        sessions = {
            s.robot_id: s.agreement
            for s in self.registry.sessions()
            if s.unbound is None and s.map.map_id == map_id
        }
        return map_health(sessions), sorted(sessions)

    def map_model(self, map_id: str) -> MapModel:
        """The filters' model of a stored map (:meth:`MapCatalogue.map_model`)."""
        return self.catalogue.map_model(map_id)

    def check_stored(self) -> list[StoredProblem]:
        """Check every stored map against today's bounds (run on :meth:`start`).

        Returns:
            One problem per stored record that breaks them (kept out of the filters).
        """
        return self.catalogue.check_stored()

    def create_beacon(self, map_id: str, record: BeaconRecord) -> BeaconRecord:
        """Store a beacon within the map's room (:meth:`MapCatalogue.create_beacon`).

        Returns:
            The stored record (with the store's timestamps).
        """
        return self.catalogue.create_beacon(map_id, record)

    def create_map(self, record: MapRecord, landmarks: Sequence[LandmarkRecord] = ()) -> MapRecord:
        """Store a map with its landmarks, in one transaction.

        Returns:
            The stored map record.
        """
        return self.catalogue.create_map(record, landmarks)

    def map_users(self, map_id: str) -> tuple[list[str], list[str]]:
        """Who uses ``map_id`` (a cheap read; never waits for a worker).

        Returns:
            ``(robots, mappers)``: the robots localizing on it and those whose mapping
            session builds it, each sorted.
        """
        robots, mappers = self.registry.on_map(map_id), self.mapping.builders(map_id)
        return robots, mappers

    def _push_model(self, model: MapModel) -> None:
        def apply(worker: Worker) -> None:
            for session in worker.sessions.values():
                if session.map.map_id == model.map_id and session.unbound is None:
                    session.rebind(model)

        self._pool.on_every(apply, wait=self._started)

    def _unbind(self, map_id: str) -> list[str]:
        """Unbind every session on ``map_id`` and cancel every mapping session into it,
        on each robot's worker; returns the robots unbound, sorted."""
        reason = f"its map {map_id!r} was deleted; give it a map to localize again"
        out: list[str] = []

        def apply(worker: Worker) -> None:
            for session in worker.sessions.values():
                if session.unbound is None and session.map.map_id == map_id:
                    session.unbind(reason)  # which also ends any mapping session
                    out.append(session.robot_id)
                elif session.mapper is not None and session.mapping_map_id == map_id:
                    session.mapper = None  # a session mapping into it from another map
                    session.mapping_map_id = None
                else:
                    continue
                self.mapping.drop(session.robot_id)

        self._pool.on_every(apply, wait=self._started)
        return sorted(out)

    # ------------------------------------------------------------------ metrics
    def metrics(self) -> ServiceMetrics:
        """The service's counters now (``/metrics``).

        Returns:
            A :class:`~server.service.metrics.ServiceMetrics` of copies.
        """
        robots = self.registry.sessions()
        counts = self.counts
        return ServiceMetrics(
            messages_received=dict(counts.received),
            messages_rejected=dict(counts.rejected),
            messages_rejected_by_kind=dict(counts.rejected_kinds),
            robots_forgotten=self.registry.forgotten,
            robots_online=sum(1 for s in robots if s.online),
            robots_offline=sum(1 for s in robots if not s.online),
            filter_updates=self.steps,
            filter_update_seconds_sum=self.step_s_sum,
            queue_depth=self._pool.queue_depth(),
            worker_busy_seconds=self._pool.busy_seconds(),
            session_counters=sum_counters(robots),
            stored_records_invalid=self.catalogue.stored_records_invalid(),
            laser_scans_unused=counts.scans_unused,
        )


__all__ = [
    "UNBOUND",
    "LocalizationService",
    "RobotStatus",
    "ServiceConfig",
    "UnknownRobot",
    "replace",
]
