"""The localization service: robot sessions, maps and beacons, and the worker threads.

Knows nothing of HTTP or Zenoh: the bus adapter calls :meth:`LocalizationService.ingest`
with raw payloads and subscribes to snapshots; the REST API calls the other methods.

Threads. Every robot belongs to one worker thread (by a hash of its id); only that
thread touches the robot's session, so a filter step needs no lock, and one robot's
burst or bad data delays only the robots sharing its worker. Reads (poses, trajectories)
take immutable snapshots. Control calls (bind a map, relocalize) are queued to the
robot's worker and waited for.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from server.core.ekf_slam import EkfSlam, EkfSlamConfig, chi2_quantile
from server.core.localizer import Localizer, LocalizerConfig, Strategy, config_for_strategy
from server.core.map_merge import MapLandmarks, MergeResult, merge_landmarks
from server.core.particles import gaussian_poses, uniform_in_disc, uniform_in_polygon
from server.core.visual import visual_sensor
from server.protocol import bounds
from server.protocol.keys import check_id
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    ProtocolError,
    VisualFeatures,
    decode,
)
from server.service.maps import MapModel, sift_descriptor
from server.service.session import RobotClock, RobotSession, Snapshot
from server.store.base import (
    BeaconRecord,
    Conflict,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    Store,
    StoreError,
    check_room,
    record_problem,
)

log = logging.getLogger("beaconloc.service")
FloatArray = NDArray[np.float64]

TOPIC_TYPES: dict[str, type] = {
    "odom": Odometry,
    "landmarks": LandmarkObservations,
    "beacons": BeaconObservations,
    "features": VisualFeatures,
}


class UnknownRobot(LookupError):
    """No robot with that id has been seen."""


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    """Service tunables (the server's settings fill these in)."""

    strategy: Strategy = "full"
    n_particles: int = 1000
    default_map: str | None = None
    """Map new robots localize on; None: the only map if exactly one exists."""
    workers: int = 1
    hold_s: float = 0.05
    trajectory_length: int = 3000
    particle_sample: int = 500
    offline_after_s: float = 5.0
    """A robot silent this long is marked offline (liveliness may say so sooner)."""
    seed: int | None = None
    """Seed of every filter's RNG (with the robot id); None: fresh entropy."""
    max_robots: int = 1000
    """Sessions this server holds at most; messages of further robots are rejected."""
    forget_after_s: float = 3600.0
    """An offline robot silent this long is forgotten (its session and memory freed)."""
    max_clock_jump_s: float = 30.0
    """A message this far (s, robot time) from the robot's latest is a clock jump."""
    clock_reset_after: int = 20
    """Consecutive messages on a new robot clock (and 1 s of wall time) that reset it."""
    max_odometry_step_m: float = 5.0
    """Odometry increments larger than this (m, or π rad in heading) are rejected."""
    max_range_m: float = 1000.0
    """Landmark ranges beyond this (m) are rejected as implausible."""
    base: LocalizerConfig = field(default_factory=LocalizerConfig)


UNBOUND = "unbound"
"""The health of a robot whose map was deleted under it (it has no map and no pose)."""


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


RelocalizeMode = Literal["global", "circle", "polygon", "pose"]
ExistingLandmarks = Literal["replace", "merge"]
"""What finishing a mapping session does to a map that already has landmarks."""


_RELOCALIZE_ARGS: dict[str, tuple[str, ...]] = {
    "global": (),
    "circle": ("center", "radius"),
    "polygon": ("polygon",),
    "pose": ("pose", "cov"),
}


@dataclass(frozen=True, kw_only=True)
class StoredProblem:
    """A stored record that breaks today's bounds (written by an older version, or by
    hand): reported, and kept out of the map models the filters use."""

    map_id: str
    kind: Literal["map", "landmark", "beacon"]
    record_id: str
    field: str | None
    why: str

    def __str__(self) -> str:
        field = self.field or "record"
        if self.kind == "map":
            return (
                f"stored map {self.map_id!r} breaks the bounds: {field}: {self.why[:300]}; "
                "the filters do not use that field"
            )
        return (
            f"stored {self.kind} {self.record_id!r} of map {self.map_id!r} breaks the bounds: "
            f"{field}: {self.why[:300]}; it is left out of the filters"
        )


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


class _RateLimitedLog:
    """Logs each kind of problem at most once per ``period`` seconds, with the number of
    the same kind left unlogged since its previous line."""

    def __init__(self, period: float = 10.0) -> None:
        self.period = period
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, kind: str, message: str) -> None:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -1e9) < self.period:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            self._last[kind] = now
            suppressed = self._suppressed.pop(kind, 0)
        more = f" (and {suppressed} more of this kind since the last report)" if suppressed else ""
        log.warning("rejected %s: %s%s", kind, message[:300], more)


class _Worker(threading.Thread):
    def __init__(self, service: LocalizationService, index: int) -> None:
        super().__init__(name=f"beaconloc-worker-{index}", daemon=True)
        self.service = service
        self.inbox: queue.SimpleQueue[tuple[Any, ...]] = queue.SimpleQueue()
        self.sessions: dict[str, RobotSession] = {}
        self.busy_s = 0.0

    def run(self) -> None:
        svc = self.service
        tick = svc.config.hold_s
        next_tick = time.monotonic() + tick
        while True:
            timeout = max(0.0, next_tick - time.monotonic())
            try:
                item = self.inbox.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is not None and item[0] == "stop":
                return
            t0 = time.perf_counter()
            if item is not None:
                try:
                    self._handle(item)
                except Exception:  # one robot's failure must not stop the others
                    log.exception("worker failed on %s", item[:2])
            if time.monotonic() >= next_tick:
                self._tick()
                next_tick = time.monotonic() + tick
            self.busy_s += time.perf_counter() - t0

    def _handle(self, item: tuple[Any, ...]) -> None:
        svc = self.service
        if item[0] == "msg":
            _, robot_id, topic, payload, received = item
            svc._process(self, robot_id, topic, payload, received)
        elif item[0] == "call":
            _, fn, fut = item
            try:
                fut.set_result(fn(self))
            except Exception as err:
                fut.set_exception(err)

    def _tick(self) -> None:
        now = self.service.clock()
        # A frame's missing part may be among the messages still queued (a busy machine
        # falls behind by more than hold_s): frames wait until the inbox is empty.
        release = self.inbox.empty()
        for session in self.sessions.values():
            if release and session.pending_frames():
                t0 = time.perf_counter()
                self.service._applied(session.release(now), t0)
            if session.online and now - session.last_seen > self.service.config.offline_after_s:
                session.online = False
                log.info(
                    "robot %s is offline (silent for %.1f s)",
                    session.robot_id,
                    now - session.last_seen,
                )
        forget = self.service.config.forget_after_s
        stale = [
            rid
            for rid, session in self.sessions.items()
            if not session.online and now - session.last_seen > forget and session.mapper is None
        ]
        for rid in stale:
            del self.sessions[rid]
            self.service._forget(rid)


class LocalizationService:
    """Maps, beacons and one particle filter per robot."""

    def __init__(
        self, store: Store, config: ServiceConfig, *, clock: Callable[[], float] = time.time
    ) -> None:
        self.store = store
        self.config = config
        self.clock = clock
        self._listeners: list[Callable[[Snapshot], None]] = []
        self._workers = [_Worker(self, i) for i in range(max(1, config.workers))]
        self._sessions: dict[str, RobotSession] = {}
        self._robot_maps: dict[str, str] = {}
        self._models: dict[str, MapModel] = {}
        self._mapping: dict[str, str] = {}
        """Robots with a running mapping session, and the map each one builds."""
        self._lock = threading.Lock()
        self._warn = _RateLimitedLog()
        self.rejected: dict[str, int] = {}
        """Messages refused before reaching a filter, by reason."""
        self.rejected_kinds: dict[tuple[str, str], int] = {}
        """The same, by (reason, kind)."""
        self.forgotten = 0
        self.received: dict[str, int] = {t: 0 for t in TOPIC_TYPES}
        self.step_s_sum = 0.0
        self.steps = 0
        self.latency_s: list[float] = []
        self._started = False
        self._invalid_stored: dict[str, int] = {}
        self._reported: set[StoredProblem] = set()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Check the stored maps (:meth:`check_stored`), then start the workers."""
        if not self._started:
            try:
                self.check_stored()
            except StoreError as err:  # the store may come back; readiness reports it
                log.warning("stored maps not checked on start: %s", err)
            for w in self._workers:
                w.start()
            self._started = True

    def stop(self) -> None:
        if self._started:
            for w in self._workers:
                w.inbox.put(("stop",))
            for w in self._workers:
                w.join(timeout=5.0)
            self._started = False

    def add_listener(self, callback: Callable[[Snapshot], None]) -> None:
        """Call ``callback(snapshot)`` after every update (on a worker thread; be quick)."""
        self._listeners.append(callback)

    # ------------------------------------------------------------------ ingestion
    def _worker_of(self, robot_id: str) -> _Worker:
        return self._workers[zlib.crc32(robot_id.encode()) % len(self._workers)]

    def ingest(self, robot_id: str, topic: str, payload: bytes) -> None:
        """Queue one raw bus payload (thread-safe, returns at once)."""
        self._worker_of(robot_id).inbox.put(("msg", robot_id, topic, payload, self.clock()))

    def reject(self, reason: str, kind: str, detail: str) -> None:
        """Count a refused message by ``reason`` and ``kind`` (both from fixed sets: they
        label metrics) and log it, at most once per kind every 10 s."""
        with self._lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1
            self.rejected_kinds[reason, kind] = self.rejected_kinds.get((reason, kind), 0) + 1
        self._warn.warn(f"{reason}/{kind}", detail)

    def _forget(self, robot_id: str) -> None:
        with self._lock:
            self._sessions.pop(robot_id, None)
            self.forgotten += 1
        log.info("robot %s forgotten after %.0f s offline", robot_id, self.config.forget_after_s)

    def _implausible(self, msg: Any) -> str | None:
        cfg = self.config
        if isinstance(msg, Odometry):
            if max(abs(msg.dx), abs(msg.dy)) > cfg.max_odometry_step_m or abs(msg.dtheta) > np.pi:
                return "odometry_step"
        elif (
            isinstance(msg, LandmarkObservations)
            and msg.ranges
            and float(np.frombuffer(msg.ranges, dtype="<f8").max()) > cfg.max_range_m
        ):
            return "landmark_range"
        return None

    def _process(
        self, worker: _Worker, robot_id: str, topic: str, payload: bytes, received: float
    ) -> None:
        message_type = TOPIC_TYPES.get(topic)
        if message_type is None:
            self.reject("unknown_topic", "topic", f"robot {robot_id!r}: topic {topic[:64]!r}")
            return
        try:
            msg = decode(message_type, payload)
        except ProtocolError as err:
            self.reject("malformed", err.kind, f"robot {robot_id!r} {topic}: {err}")
            return
        if msg.robot_id != robot_id:
            self.reject(
                "robot_id_mismatch",
                topic,
                f"key says {robot_id!r}, message says {msg.robot_id!r}",
            )
            return
        implausible = self._implausible(msg)
        if implausible is not None:
            self.reject("implausible", implausible, f"robot {robot_id!r} {topic} at t={msg.t}")
            return
        session = worker.sessions.get(robot_id)
        if session is None:
            if len(worker.sessions) >= self._per_worker_limit():
                self.reject(
                    "robot_limit",
                    topic,
                    f"robot {robot_id!r}: {self.config.max_robots} robots already",
                )
                return
            session = self._create_session(worker, robot_id)
        if session is None:
            self.reject("no_map", topic, f"robot {robot_id!r}: no map to localize on")
            return
        if session.unbound is not None:  # its map was deleted: seen, but fed nothing
            session.last_seen = received
            self.reject("no_map", topic, f"robot {robot_id!r}: {session.unbound}")
            return
        jump = session.check_clock(msg.t, received)
        if jump is not None:
            self.reject(
                "clock_jump",
                jump,
                f"robot {robot_id!r} {topic}: t={msg.t} is over {self.config.max_clock_jump_s} s "
                f"from its latest {session.clock.last_t}",
            )
            return
        self.received[topic] += 1
        session.online = True
        t0 = time.perf_counter()
        if isinstance(msg, Odometry):
            snaps = session.on_odometry(msg, received)
        elif isinstance(msg, LandmarkObservations):
            snaps = session.on_landmarks(msg, received)
        elif isinstance(msg, VisualFeatures):
            snaps = session.on_features(msg, received)
        else:
            snaps = session.on_beacons(msg, received)
        self._applied(snaps, t0)

    def _applied(self, snaps: Sequence[Snapshot], t0: float) -> None:
        """Count the filter updates ``snaps`` (begun at ``perf_counter()`` ``t0``), then
        publish them; frames released by the hold timer are counted like the others."""
        if snaps:
            with self._lock:
                self.step_s_sum += time.perf_counter() - t0
                self.steps += len(snaps)
        self._publish(snaps)

    def _publish(self, snaps: Sequence[Snapshot]) -> None:
        for snap in snaps:
            for cb in self._listeners:
                try:
                    cb(snap)
                except Exception:
                    log.exception("snapshot listener failed")

    def _per_worker_limit(self) -> int:
        """Each worker holds its share of ``max_robots`` (sessions are per worker)."""
        return -(-self.config.max_robots // len(self._workers))

    def _create_session(self, worker: _Worker, robot_id: str) -> RobotSession | None:
        map_id = self._robot_maps.get(robot_id) or self._default_map()
        if map_id is None:
            return None
        try:
            model = self.map_model(map_id)
        except NotFound:
            return None
        session = RobotSession(
            robot_id,
            localizer=self._new_localizer(robot_id, model),
            map_model=model,
            hold_s=self.config.hold_s,
            trajectory_length=self.config.trajectory_length,
            particle_sample=self.config.particle_sample,
            clock=RobotClock(
                max_jump_s=self.config.max_clock_jump_s, adopt_after=self.config.clock_reset_after
            ),
        )
        worker.sessions[robot_id] = session
        with self._lock:
            self._sessions[robot_id] = session
        log.info("robot %s appeared; localizing on map %s", robot_id, map_id)
        return session

    def _new_localizer(self, robot_id: str, model: MapModel) -> Localizer:
        cfg = config_for_strategy(
            self.config.strategy, self.config.n_particles, base=self.config.base
        )
        if self.config.seed is None:
            rng = np.random.default_rng()
        else:
            rng = np.random.default_rng([self.config.seed, zlib.crc32(robot_id.encode())])
        return Localizer(
            cfg, landmarks=model.landmarks, beacons=model.beacons, room=model.room, rng=rng
        )

    def _default_map(self) -> str | None:
        if self.config.default_map is not None:
            return self.config.default_map
        maps = self.store.list_maps(limit=2)
        return maps[0].id if len(maps) == 1 else None

    def robot_liveliness(self, robot_id: str, alive: bool) -> None:
        """A robot's liveliness token appeared or vanished."""
        try:
            check_id(robot_id)
        except ValueError:
            self.reject("bad_key", "liveliness", f"liveliness key with robot id {robot_id!r}")
            return

        def apply(worker: _Worker) -> None:
            session = worker.sessions.get(robot_id)
            if session is None and alive and len(worker.sessions) < self._per_worker_limit():
                session = self._create_session(worker, robot_id)
            if session is not None:
                session.online = alive
                session.last_seen = self.clock()

        self._worker_of(robot_id).inbox.put(("call", apply, Future()))

    def wait_idle(self, timeout: float = 60.0) -> None:
        """Return once every worker has handled everything queued before this call (a
        no-op queued to each worker, waited for): the counters, poses and metrics then
        include all of that work. TimeoutError after ``timeout`` s."""
        self._on_every_worker(lambda worker: None, wait=True, timeout=timeout)

    def _on_every_worker(
        self, fn: Callable[[_Worker], None], *, wait: bool, timeout: float = 10.0
    ) -> None:
        """Queue ``fn(worker)`` to every worker; with ``wait``, return once all have run it
        (re-raising the first error; TimeoutError after ``timeout`` s in all)."""
        futures: list[Future[Any]] = []
        for w in self._workers:
            fut: Future[Any] = Future()
            w.inbox.put(("call", fn, fut))
            futures.append(fut)
        if wait:
            end = time.monotonic() + timeout
            for fut in futures:
                fut.result(timeout=max(0.0, end - time.monotonic()))

    # ------------------------------------------------------------------ control
    def _call(self, robot_id: str, fn: Callable[[_Worker], Any], timeout: float = 10.0) -> Any:
        fut: Future[Any] = Future()
        self._worker_of(robot_id).inbox.put(("call", fn, fut))
        return fut.result(timeout=timeout)

    def _session(self, robot_id: str) -> RobotSession:
        with self._lock:
            session = self._sessions.get(robot_id)
        if session is None:
            raise UnknownRobot(f"robot {robot_id!r} has not been seen")
        return session

    def set_robot_map(self, robot_id: str, map_id: str) -> None:
        """Localize ``robot_id`` on ``map_id`` from now on (relocalizing globally)."""
        check_id(robot_id)
        model = self.map_model(map_id)
        self._robot_maps[robot_id] = map_id

        def apply(worker: _Worker) -> None:
            session = worker.sessions.get(robot_id)
            if session is not None:
                session.rebind(model)

        self._call(robot_id, apply)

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
            mode: which of the regions below; an argument of another mode is refused.
            center, radius: the circle (m, world frame); 0 < radius ≤ 10 km.
            polygon: ≥ 3 (x, y) vertices (m) enclosing a positive area.
            pose, cov: (x, y, θ) and its 3×3 covariance (m², rad²; symmetric, positive
                semi-definite, bounded).

        Every value is checked against ``server.protocol.bounds`` (the REST schema and
        the viewer come through here), and the region must overlap the map's declared
        room plus its margin: ``ValueError`` saying which argument and why.
        """
        session = self._session(robot_id)
        given = {
            "center": center,
            "radius": radius,
            "polygon": polygon,
            "pose": pose,
            "cov": cov,
        }
        if mode not in _RELOCALIZE_ARGS:
            raise ValueError(f"mode: must be one of {', '.join(_RELOCALIZE_ARGS)}, got {mode!r}")
        for name, value in given.items():
            if value is not None and name not in _RELOCALIZE_ARGS[mode]:
                raise ValueError(f"{name}: does not belong to mode {mode!r}")
            if value is None and name in _RELOCALIZE_ARGS[mode]:
                raise ValueError(f"{name}: mode {mode!r} needs it")
        room = session.map.declared_room
        if mode == "circle":
            center = bounds.check_point("center", center)
            radius = bounds.check_radius("radius", radius, bounds.MAX_REGION_RADIUS_M)
            if room is not None:
                bounds.check_disc_overlaps_room("circle", center, radius, room)
        elif mode == "polygon":
            polygon = bounds.check_polygon("polygon", polygon)
            if room is not None:
                bounds.check_polygon_overlaps_room("polygon", polygon, room)
        elif mode == "pose":
            pose = bounds.check_pose("pose", pose)
            flat = bounds.check_cov("cov", cov, bounds.POSE_VARIANCE_CAPS)
            cov = [list(flat[0:3]), list(flat[3:6]), list(flat[6:9])]
            if room is not None:
                bounds.check_in_room("pose", pose, room)

        def apply(worker: _Worker) -> None:
            session = worker.sessions[robot_id]
            loc = session.localizer
            n = loc.config.n_particles
            rng = loc.rng
            headings = np.pi - 2.0 * np.pi * rng.random(n)
            if mode == "global":
                loc.relocalize(None)
            elif mode == "circle":
                assert center is not None and radius is not None
                xy = uniform_in_disc(np.asarray(center, dtype=float), radius, n, rng)
                loc.relocalize(np.column_stack([xy, headings]))
            elif mode == "polygon":
                assert polygon is not None
                xy = uniform_in_polygon(np.asarray(polygon, dtype=float), n, rng)
                loc.relocalize(np.column_stack([xy, headings]))
            else:
                assert pose is not None and cov is not None
                loc.relocalize(gaussian_poses(np.asarray(pose), np.asarray(cov), n, rng))

        self._call(robot_id, apply)

    # ------------------------------------------------------------------ mapping
    def start_mapping(
        self,
        robot_id: str,
        map_id: str,
        *,
        start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
        name: str = "",
    ) -> MappingStatus:
        """Run EKF-SLAM on ``robot_id``'s stream into ``map_id`` (created empty if new;
        the status's ``map_existed`` and ``map_landmarks`` say which it was).

        The robot localizes on that map meanwhile; :meth:`finish_mapping` stores the
        confirmed landmarks, and every filter on the map picks them up at once.
        """
        check_id(robot_id)
        start_pose = bounds.check_pose("start_pose", start_pose)
        bounds.check_text("name", name, bounds.MAX_NAME_CHARS)
        try:
            self.store.get_map(map_id)
            existed = True
        except NotFound:
            self.store.create_map(MapRecord(id=map_id, name=name or f"mapped by {robot_id}"))
            existed = False
        model = self.map_model(map_id)
        self._robot_maps[robot_id] = map_id
        base = self.config.base

        def apply(worker: _Worker) -> MappingStatus:
            session = worker.sessions.get(robot_id) or self._create_session(worker, robot_id)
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
                self._mapping[robot_id] = map_id
            return _mapping_status(session)

        result: MappingStatus = self._call(robot_id, apply)
        return self._with_map_count(result)

    def _with_map_count(self, status: MappingStatus) -> MappingStatus:
        try:
            return replace(status, map_landmarks=self.store.count_landmarks(status.map_id))
        except NotFound:
            return status

    def mapping_status(self, robot_id: str) -> MappingStatus:
        def apply(worker: _Worker) -> MappingStatus:
            session = worker.sessions.get(robot_id)
            if session is None or session.mapper is None:
                raise UnknownRobot(f"robot {robot_id!r} has no mapping session")
            return _mapping_status(session)

        result: MappingStatus = self._call(robot_id, apply)
        return self._with_map_count(result)

    def mapping_sessions(self) -> dict[str, str]:
        """The running mapping sessions: robot id → map id, in order of start (a cheap
        read under a short lock, never waits for a worker: for the viewer)."""
        with self._lock:
            return dict(self._mapping)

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
        session keeps running. ``existing="replace"`` stores the session's landmarks in
        place of the map's; ``existing="merge"`` keeps the map's, fuses those the session
        saw again and appends its new ones (:func:`merge_records`), stored in one
        atomic replace. Without ``save`` (a cancel) the map is left as it is.
        """

        def detach(worker: _Worker) -> tuple[MappingStatus, EkfSlam, int]:
            session = worker.sessions.get(robot_id)
            if session is None or session.mapper is None:
                raise UnknownRobot(f"robot {robot_id!r} has no mapping session")
            status, mapper = _mapping_status(session), session.mapper
            have = self.store.count_landmarks(status.map_id) if save else 0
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
            with self._lock:
                self._mapping.pop(robot_id, None)
            return status, mapper, have

        status, mapper, have = self._call(robot_id, detach)
        if not save:
            return self._with_map_count(replace(status, saved=False))
        records = _session_records(mapper)
        if have and existing == "merge":
            merged, result = merge_records(self.store.get_landmarks(status.map_id), records)
            stored = self.replace_landmarks(status.map_id, merged)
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
        stored = self.replace_landmarks(status.map_id, records)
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

    # ------------------------------------------------------------------ reads
    def robot_ids(self) -> list[str]:
        with self._lock:
            return sorted(self._sessions)

    def robot(self, robot_id: str) -> RobotStatus:
        s = self._session(robot_id)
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

    def robots(self) -> list[RobotStatus]:
        return [self.robot(r) for r in self.robot_ids()]

    def pose(self, robot_id: str) -> Snapshot | None:
        return self._session(robot_id).latest

    def trajectory(
        self, robot_id: str, since: float = -np.inf
    ) -> list[tuple[float, float, float, float]]:
        points = list(self._session(robot_id).trajectory)
        return [p for p in points if p[0] >= since]

    # ------------------------------------------------------------------ maps
    def map_model(self, map_id: str) -> MapModel:
        """The current revision of a stored map (cached until the store's revision moves)."""
        revision = self.store.revision(map_id)  # NotFound for an unknown map
        with self._lock:
            cached = self._models.get(map_id)
        if cached is not None and cached.revision == revision:
            return cached
        record = self.store.get_map(map_id)
        room, landmarks, beacons, problems = _screen(
            record,
            self.store.get_landmarks(map_id),
            self.store.list_beacons(map_id, limit=100_000),
        )
        self._report_stored(map_id, problems)
        model = MapModel.build(
            map_id,
            revision=revision,
            landmark_ids=[lm.id for lm in landmarks],
            landmark_xy=[(lm.x, lm.y) for lm in landmarks],
            landmark_descriptors=[lm.descriptor for lm in landmarks],
            beacon_ids=[b.id for b in beacons],
            beacon_xy=[(b.x, b.y) for b in beacons],
            beacon_radius=[b.radius for b in beacons],
            beacon_kind=[b.kind for b in beacons],
            room=room,
            beacon_radio_params=[
                (_or_nan(b.tx_power_dbm), _or_nan(b.path_loss_exponent), _or_nan(b.sigma_db))
                for b in beacons
            ],
        )
        with self._lock:
            self._models[map_id] = model
        return model

    def _report_stored(self, map_id: str, problems: list[StoredProblem]) -> None:
        """Log each invalid stored record once (per problem), and keep the per-map count
        that ``/metrics`` shows as ``beaconloc_stored_records_invalid``."""
        with self._lock:
            self._invalid_stored[map_id] = len(problems)
            new = [p for p in problems if p not in self._reported]
            self._reported.update(new)
        for p in new:
            log.warning("%s", p)

    def check_stored(self) -> list[StoredProblem]:
        """Check every stored map (metadata, landmarks, beacons) against today's bounds,
        log each bad record, and build the map models without them. Run on start."""
        problems: list[StoredProblem] = []
        offset = 0
        while True:
            page = self.store.list_maps(limit=100, offset=offset)
            if not page:
                break
            offset += len(page)
            for m in page:
                try:
                    self.map_model(m.id)
                except NotFound:  # deleted meanwhile
                    continue
                with self._lock:
                    problems += [p for p in self._reported if p.map_id == m.id]
        return problems

    def stored_records_invalid(self) -> int:
        """Stored records of the current maps that break the bounds (kept out of filters)."""
        with self._lock:
            return sum(n for m, n in self._invalid_stored.items() if m in self._models)

    def map_changed(self, map_id: str) -> None:
        """Push the stored map's new revision to every running filter on it, at once."""
        try:
            model = self.map_model(map_id)
        except NotFound:
            return

        def apply(worker: _Worker) -> None:
            for session in worker.sessions.values():
                if session.map.map_id == model.map_id and session.unbound is None:
                    session.rebind(model)

        self._on_every_worker(apply, wait=self._started)

    # Write-through helpers used by the API: the store commits first (acknowledged =
    # durable), then running filters see the change.
    def create_beacon(self, map_id: str, record: BeaconRecord) -> BeaconRecord:
        """Store a beacon (the record checked its own bounds) after checking that it stands
        within the map's declared room plus its margin (``InvalidRecord`` if not)."""
        self._check_beacon_in_room(map_id, record.x, record.y)
        out = self.store.create_beacon(map_id, record)
        self.map_changed(map_id)
        return out

    def update_beacon(self, map_id: str, beacon_id: str, **changes: object) -> BeaconRecord:
        """Change a beacon; its new position is held to the map's room as on creation."""
        if "x" in changes or "y" in changes:
            current = self.store.get_beacon(map_id, beacon_id)
            x, y = changes.get("x", current.x), changes.get("y", current.y)
            if isinstance(x, int | float) and isinstance(y, int | float):  # else the store says
                self._check_beacon_in_room(map_id, float(x), float(y))
        out = self.store.update_beacon(map_id, beacon_id, **changes)
        self.map_changed(map_id)
        return out

    def _check_beacon_in_room(self, map_id: str, x: float, y: float) -> None:
        room = _valid_room(self.store.get_map(map_id))
        if room is not None:
            try:
                bounds.check_in_room("beacon.position", (x, y), room)
            except bounds.BoundsError as err:
                raise InvalidRecord(str(err), field=err.field) from None

    def delete_beacon(self, map_id: str, beacon_id: str) -> None:
        self.store.delete_beacon(map_id, beacon_id)
        self.map_changed(map_id)

    def replace_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        n = self.store.replace_landmarks(map_id, landmarks)
        self.map_changed(map_id)
        return n

    def create_map(self, record: MapRecord, landmarks: Sequence[LandmarkRecord] = ()) -> MapRecord:
        return self.store.create_map(record, landmarks)  # one transaction: all or nothing

    def map_users(self, map_id: str) -> tuple[list[str], list[str]]:
        """``(robots, mappers)``: the robots localizing on ``map_id`` and those whose
        mapping session builds it, each sorted (a cheap read; never waits for a worker)."""
        with self._lock:
            sessions = list(self._sessions.values())
            mappers = sorted(r for r, m in self._mapping.items() if m == map_id)
        robots = sorted(
            s.robot_id for s in sessions if s.unbound is None and s.map.map_id == map_id
        )
        return robots, mappers

    def delete_map(self, map_id: str, *, force: bool = False) -> list[str]:
        """Delete the map with its landmarks and beacons; returns the robots unbound.

        While robots localize on it or mapping sessions build it, the call raises
        ``Conflict`` naming them, unless ``force``: then, once the store has deleted it,
        its mapping sessions are cancelled and its robots *unbound* — they hold no pose,
        report ``map_id`` None and health :data:`UNBOUND`, their messages are rejected as
        ``no_map``, and :meth:`set_robot_map` binds them again. ``NotFound`` for an
        unknown map.
        """
        robots, mappers = self.map_users(map_id)
        if (robots or mappers) and not force:
            self.store.get_map(map_id)  # an unknown map is a 404, not a conflict
            raise Conflict(_in_use(map_id, robots, mappers))
        self.store.delete_map(map_id)
        with self._lock:
            self._models.pop(map_id, None)
            for rid in [r for r, m in self._robot_maps.items() if m == map_id]:
                del self._robot_maps[rid]
        unbound = self._unbind(map_id)
        if unbound:
            log.warning("map %s deleted (forced); robots %s unbound", map_id, unbound)
        return unbound

    def _unbind(self, map_id: str) -> list[str]:
        """Unbind every session on ``map_id`` and cancel every mapping session into it,
        on each robot's worker; returns the robots unbound, sorted."""
        reason = f"its map {map_id!r} was deleted; give it a map to localize again"
        out: list[str] = []

        def apply(worker: _Worker) -> None:
            for session in worker.sessions.values():
                if session.unbound is None and session.map.map_id == map_id:
                    session.unbind(reason)  # which also ends any mapping session
                    out.append(session.robot_id)
                elif session.mapper is not None and session.mapping_map_id == map_id:
                    session.mapper = None  # a session mapping into it from another map
                    session.mapping_map_id = None
                else:
                    continue
                with self._lock:
                    self._mapping.pop(session.robot_id, None)

        self._on_every_worker(apply, wait=self._started)
        return sorted(out)

    # ------------------------------------------------------------------ metrics
    def metrics(self) -> dict[str, Any]:
        robots = list(self._sessions.values())
        return {
            "messages_received": dict(self.received),
            "messages_rejected": dict(self.rejected),
            "messages_rejected_by_kind": dict(self.rejected_kinds),
            "robots_forgotten": self.forgotten,
            "robots_online": sum(1 for s in robots if s.online),
            "robots_offline": sum(1 for s in robots if not s.online),
            "filter_updates": self.steps,
            "filter_update_seconds_sum": self.step_s_sum,
            "queue_depth": sum(w.inbox.qsize() for w in self._workers),
            "worker_busy_seconds": [w.busy_s for w in self._workers],
            "session_counters": _sum_counters(robots),
            "stored_records_invalid": self.stored_records_invalid(),
        }


def _in_use(map_id: str, robots: list[str], mappers: list[str]) -> str:
    def names(ids: list[str]) -> str:
        shown = ", ".join(repr(r) for r in ids[:20])
        return shown + (f" and {len(ids) - 20} more" if len(ids) > 20 else "")

    parts = []
    if robots:
        parts.append(f"robots {names(robots)} localize on it")
    if mappers:
        parts.append(f"mapping sessions of {names(mappers)} build it")
    return (
        f"map {map_id!r} is in use: {'; '.join(parts)}. Give those robots another map and "
        "finish or cancel the mapping sessions first, or force the deletion (force=true), "
        "which cancels the mapping sessions and leaves the robots unbound (no map, no pose) "
        "until they are given a map."
    )


def _valid_room(record: MapRecord) -> bounds.Room | None:
    """The map's declared room if it is within today's bounds, else None."""
    try:
        return check_room("map.room", record.room)
    except InvalidRecord:
        return None


def _screen(
    record: MapRecord, landmarks: list[LandmarkRecord], beacons: list[BeaconRecord]
) -> tuple[bounds.Room | None, list[LandmarkRecord], list[BeaconRecord], list[StoredProblem]]:
    """Split a stored map into what the filters may use and what breaks the bounds: the
    declared room (None if absent or invalid), the valid landmarks and beacons (beacons
    also within the room plus its margin), and one problem per bad record."""
    problems: list[StoredProblem] = []

    def problem(kind: Any, rid: object, err: InvalidRecord) -> None:
        why = str(err)
        if err.field is not None:
            why = why.removeprefix(f"{err.field}: ")
        problems.append(
            StoredProblem(
                map_id=record.id, kind=kind, record_id=str(rid)[:64], field=err.field, why=why
            )
        )

    room = _valid_room(record)
    err = record_problem(record)
    if err is not None:
        problem("map", record.id, err)
    room_reported = err is not None and (err.field or "").startswith("map.room")
    if record.room is not None and room is None and not room_reported:
        try:  # a bad name hides a bad room from record_problem: report the room too
            check_room("map.room", record.room)
        except InvalidRecord as room_err:
            problem("map", record.id, room_err)
    good_landmarks = []
    for lm in landmarks:
        err = record_problem(lm)
        if err is None:
            good_landmarks.append(lm)
        else:
            problem("landmark", lm.id, err)
    good_beacons = []
    for b in beacons:
        err = record_problem(b)
        if err is None and room is not None:
            try:
                bounds.check_in_room("beacon.position", (b.x, b.y), room)
            except bounds.BoundsError as out:
                err = InvalidRecord(str(out), field=out.field)
        if err is None:
            good_beacons.append(b)
        else:
            problem("beacon", b.id, err)
    return room, good_landmarks, good_beacons, problems


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def _sum_counters(sessions: list[RobotSession]) -> dict[str, int]:
    total: dict[str, int] = {}
    for s in sessions:
        for k, v in s.counters.as_dict().items():
            total[k] = total.get(k, 0) + v
    return total


__all__ = ["LocalizationService", "RobotStatus", "ServiceConfig", "UnknownRobot", "replace"]
