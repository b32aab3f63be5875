"""Mapping sessions: EKF-SLAM on a live robot's stream into a new or an existing map.

Started on the robot's worker (the session feeds the mapper from the same messages as
its filter), read there, and finished by detaching the mapper on the worker and storing
its confirmed landmarks: into a new or empty map directly, into a map that has landmarks
only when told to ``replace`` them or ``merge`` with them (:func:`merge_records`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from server.core.ekf_slam import EkfSlam, EkfSlamConfig
from server.core.localizer import LocalizerConfig
from server.core.map_merge import MapLandmarks, MergeResult, merge_landmarks
from server.core.stats import chi2_quantile
from server.core.visual import visual_sensor
from server.protocol import bounds
from server.protocol.ids import check_id
from server.service.catalogue import MapCatalogue
from server.service.maps import sift_descriptor
from server.service.robots import UnknownRobot
from server.service.session import RobotSession
from server.service.workers import Worker, WorkerPool
from server.store.base import Conflict, LandmarkRecord, NotFound

log = logging.getLogger("beaconloc.service")

ExistingLandmarks = Literal["replace", "merge"]
"""What finishing a mapping session does to a map that already has landmarks."""


@dataclass(frozen=True, kw_only=True)
class MappingStatus:
    """A mapping session: its robot, target map, frames fed, landmarks so far.

    ``map_existed``: whether the target map was there when the session started;
    ``map_landmarks``: landmarks the map holds now (after a save, what was stored);
    after a save, ``existing`` says what was done to the map's landmarks ("new" when it
    had none) and ``matched`` / ``added`` / ``kept`` count a merge's outcome."""

    robot_id: str
    map_id: str
    frames: int
    landmarks: int
    confirmed: int
    pose: tuple[float, float, float]
    saved: bool = False
    map_existed: bool = False
    map_landmarks: int = 0
    existing: Literal["new", "replace", "merge"] | None = None
    matched: int = 0
    added: int = 0
    kept: int = 0


def _mapping_status(session: RobotSession) -> MappingStatus:
    assert session.mapper is not None and session.mapping_map_id is not None
    lms = session.mapper.landmarks()
    pose = session.mapper.pose
    return MappingStatus(
        robot_id=session.robot_id,
        map_id=session.mapping_map_id,
        frames=session.mapping_frames,
        landmarks=len(lms.ids),
        confirmed=int(np.count_nonzero(lms.confirmed)),
        pose=(float(pose[0]), float(pose[1]), float(pose[2])),
        map_existed=session.mapping_map_existed,
    )


def _session_records(mapper: EkfSlam) -> list[LandmarkRecord]:
    """The mapping session's confirmed landmarks as records (descriptors as float32)."""
    lms = mapper.landmarks()
    return [
        LandmarkRecord(
            id=int(i),
            x=float(xy[0]),
            y=float(xy[1]),
            cov=tuple(float(v) for v in c.reshape(4)),  # type: ignore[arg-type]
            observations=int(n),
            descriptor=None if d is None else np.asarray(d, dtype="<f4").tobytes(),
        )
        for i, xy, c, n, d, k in zip(
            lms.ids,
            lms.xy,
            lms.cov,
            lms.observations,
            lms.descriptors or (None,) * len(lms),
            lms.confirmed,
            strict=True,
        )
        if k
    ]


def _as_map_landmarks(records: Sequence[LandmarkRecord]) -> MapLandmarks:
    nan4 = (np.nan,) * 4
    return MapLandmarks.build(
        ids=[r.id for r in records],
        xy=[(r.x, r.y) for r in records],
        cov=[nan4 if r.cov is None else r.cov for r in records],
        observations=[r.observations for r in records],
        descriptors=tuple(sift_descriptor(r.descriptor) for r in records),
    )


def merge_records(
    current: Sequence[LandmarkRecord], session: Sequence[LandmarkRecord]
) -> tuple[list[LandmarkRecord], MergeResult]:
    """The map's landmarks ``current`` with a mapping session's merged in (see
    :mod:`server.core.map_merge`): matched ones fused (keeping the map's id, height and
    descriptor, or the session's descriptor where the map had none), the map's unseen
    ones unchanged, the session's new ones appended with ids the map does not use."""
    merged = merge_landmarks(_as_map_landmarks(current), _as_map_landmarks(session))
    out: list[LandmarkRecord] = []
    for m in range(len(merged)):
        e, k = int(merged.map_row[m]), int(merged.session_row[m])
        if k < 0:
            out.append(current[e])
            continue
        src = session[k]
        base = current[e] if e >= 0 else src
        out.append(
            LandmarkRecord(
                id=int(merged.ids[m]),
                x=float(merged.xy[m, 0]),
                y=float(merged.xy[m, 1]),
                z=base.z,
                cov=tuple(float(v) for v in merged.cov[m].reshape(4)),  # type: ignore[arg-type]
                observations=int(merged.observations[m]),
                descriptor=base.descriptor if base.descriptor is not None else src.descriptor,
            )
        )
    return out, merged


SessionFactory = Callable[[Worker, str], RobotSession | None]
"""``create(worker, robot_id)``: a new session for the robot on its worker (None: no map)."""


class MappingSessions:
    """The running mapping sessions (robot id → map id) and their start/status/finish.

    Args:
        pool: the worker pool (sessions live on their robot's worker).
        catalogue: the maps (created, counted and written here).
        base: the localizer configuration whose odometry and sensor models the EKF uses.
        create_session: makes a robot's session when it has none yet.
    """

    def __init__(
        self,
        pool: WorkerPool,
        catalogue: MapCatalogue,
        base: LocalizerConfig,
        create_session: SessionFactory,
    ) -> None:
        self.pool = pool
        self.catalogue = catalogue
        self.base = base
        self.create_session = create_session
        self._lock = threading.Lock()
        self._running: dict[str, str] = {}

    def running(self) -> dict[str, str]:
        """Robot id → map id of each running session, in order of start (a copy)."""
        with self._lock:
            return dict(self._running)

    def builders(self, map_id: str) -> list[str]:
        """The robots whose mapping session builds ``map_id``, sorted."""
        with self._lock:
            return sorted(r for r, m in self._running.items() if m == map_id)

    def drop(self, robot_id: str) -> None:
        """Forget ``robot_id``'s session (its mapper was detached on its worker)."""
        with self._lock:
            self._running.pop(robot_id, None)

    def start(
        self,
        robot_id: str,
        map_id: str,
        *,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        name: str = "",
    ) -> MappingStatus:
        """See :meth:`LocalizationService.start_mapping`."""
        check_id(robot_id)
        start_pose = bounds.check_pose("start_pose", start_pose)
        bounds.check_text("name", name, bounds.MAX_NAME_CHARS)
        existed = self.catalogue.ensure_map(map_id, name or f"mapped by {robot_id}")
        model = self.catalogue.map_model(map_id)
        self.catalogue.assign(robot_id, map_id)
        base = self.base

        def apply(worker: Worker) -> MappingStatus:
            session = worker.sessions.get(robot_id) or self.create_session(worker, robot_id)
            if session is None:
                raise NotFound(f"map {map_id!r} not found")
            if session.mapper is not None:
                raise Conflict(f"robot {robot_id!r} already has a mapping session")
            session.rebind(model)
            # a robot that sends camera features is mapped with the visual reading noise
            sensor = visual_sensor(base.sensor) if session.visual else base.sensor
            session.start_mapping(
                EkfSlam(
                    odometry=base.odometry,
                    sensor=sensor,
                    start_pose=np.asarray(start_pose),
                    config=EkfSlamConfig(id_gate=chi2_quantile(0.999, 2))
                    if session.visual
                    else None,
                ),
                map_id=map_id,
                map_existed=existed,
            )
            with self._lock:
                self._running[robot_id] = map_id
            return _mapping_status(session)

        return self._with_map_count(self.pool.call(robot_id, apply))

    def _with_map_count(self, status: MappingStatus) -> MappingStatus:
        try:
            return replace(status, map_landmarks=self.catalogue.count_landmarks(status.map_id))
        except NotFound:
            return status

    def status(self, robot_id: str) -> MappingStatus:
        """See :meth:`LocalizationService.mapping_status`."""

        def apply(worker: Worker) -> MappingStatus:
            session = worker.sessions.get(robot_id)
            if session is None or session.mapper is None:
                raise UnknownRobot(f"robot {robot_id!r} has no mapping session")
            return _mapping_status(session)

        return self._with_map_count(self.pool.call(robot_id, apply))

    def finish(
        self,
        robot_id: str,
        *,
        save: bool = True,
        existing: ExistingLandmarks | None = None,
    ) -> MappingStatus:
        """See :meth:`LocalizationService.finish_mapping`."""
        catalogue = self.catalogue

        def detach(worker: Worker) -> tuple[MappingStatus, EkfSlam, int]:
            session = worker.sessions.get(robot_id)
            if session is None or session.mapper is None:
                raise UnknownRobot(f"robot {robot_id!r} has no mapping session")
            status, mapper = _mapping_status(session), session.mapper
            have = catalogue.count_landmarks(status.map_id) if save else 0
            if have and existing is None:
                raise Conflict(
                    f"map {status.map_id!r} already has {have} landmarks; this mapping "
                    f"session has {status.confirmed} confirmed ones. Say existing='merge' "
                    "to keep the map's landmarks, fuse those the session saw again and add "
                    "its new ones, or existing='replace' to store only the session's (the "
                    f"map's {have} are then lost). The session keeps running meanwhile."
                )
            session.mapper = None
            session.mapping_map_id = None
            self.drop(robot_id)
            return status, mapper, have

        status, mapper, have = self.pool.call(robot_id, detach)
        if not save:
            return self._with_map_count(replace(status, saved=False))
        records = _session_records(mapper)
        if have and existing == "merge":
            merged, result = merge_records(catalogue.landmarks(status.map_id), records)
            stored = catalogue.replace_landmarks(status.map_id, merged)
            log.info(
                "mapping session of %s merged into map %s: %d matched, %d added, %d kept",
                robot_id,
                status.map_id,
                result.matched,
                result.added,
                result.kept,
            )
            return replace(
                status,
                saved=True,
                map_landmarks=stored,
                existing="merge",
                matched=result.matched,
                added=result.added,
                kept=result.kept,
            )
        stored = catalogue.replace_landmarks(status.map_id, records)
        if have:
            log.warning(
                "mapping session of %s replaced the %d landmarks of map %s with %d",
                robot_id,
                have,
                status.map_id,
                stored,
            )
        return replace(
            status,
            saved=True,
            map_landmarks=stored,
            existing="replace" if have else "new",
            added=stored,
        )
