"""One robot's localization session: its filter, fed in time order from bus messages.

Ordering rules (per robot, on the robot's clock ``t``):

* Odometry is applied as soon as it arrives (a motion update; within a batch window it
  waits in the worker's batch to be the next frame's batched motion update, see
  :mod:`server.service.batching`, which gives the same poses). Odometry older than the
  last applied observation is *late*: it is still integrated (increments nearly commute)
  and counted.
* Landmark and beacon messages with the same ``t`` form one observation *frame*, applied
  as one filter update once the odometry has reached ``t`` and the frame is complete
  (landmarks, plus beacons unless this robot's first frame came without them). A frame
  that stays incomplete is applied anyway after ``hold_s`` of wall time, so a lost
  message costs latency, not the update.
* A laser scan is a reading of its frame, as landmarks are, when the robot's map has an
  occupancy grid (and the service a laser model): a frame of landmarks, features or a
  scan is complete with its beacons (a robot that sends both sends its scan before its
  beacons, as the simulator does). A scan of a robot whose map has no grid is only held
  for the viewer (:attr:`RobotSession.latest_scan`) and counted ``laser_scans_unused``
  (logged once, saying why, until the robot's map or its grid changes).
* An observation older than the last applied frame is *late* and dropped (counted).
* A message whose ``seq`` was already seen on its topic is a *duplicate* and dropped; one
  whose ``seq`` is lower than the last seen is *out of order* (counted, then handled by
  its ``t`` as above).

* A message whose ``t`` is more than ``max_jump_s`` (30 s) from the robot's latest, either
  way, is a *clock jump* and is dropped before any of the above (counted); a new clock
  that holds for ``adopt_after`` messages in a row resets the session's time base
  (:class:`RobotClock`).
* An odometry increment that is not finite moves nothing (counted as
  ``nonfinite_odometry``); a step whose particle set had become unusable is re-seeded by
  the filter and counted as ``reseeded_clouds`` (it reports ``lost``, never a NaN).
* A session whose map was deleted is *unbound* (:meth:`RobotSession.unbind`): it holds no
  estimate and is fed nothing until :meth:`RobotSession.rebind` gives it a map.

A session never steps its filter itself: it hands each update's inputs to its worker's
batch (the :class:`~server.service.batching.StepPort` it is given), which steps them, at
once with a window of 0, and the worker hands the result back (:meth:`RobotSession.finish`),
which makes the snapshot. A session is not thread-safe: the service gives each robot to
one worker thread.

One file over 500 lines on purpose: one robot's state machine (ordering, clocks, binding,
the filter, mapping), whose transitions read one another's fields.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from server.core.ekf_slam import EkfSlam, LandmarkEstimates, SlamReadings
from server.core.laser_model import LaserScan
from server.core.localizer import BeaconReadings, LandmarkReadings, Localizer, StepResult
from server.core.modes import MAX_MODES, Mode
from server.core.types import FloatArray
from server.core.visual import mapping_readings, visual_sensor
from server.protocol.messages import (
    BeaconFrame,
    LandmarkFrame,
    Odometry,
    ScanFrame,
    VisualFeatures,
    visual_arrays,
)
from server.protocol.topics import topic_of
from server.service.batching import StepInputs, StepPort
from server.service.map_health import AgreementRecord, Key, record_step
from server.service.maps import MapModel
from server.service.ordering import RobotClock, SeqTracker

log = logging.getLogger("beaconloc.service")

T_EPS = 1e-6
"""Two message times closer than this (s) are the same time."""


@dataclass(frozen=True, kw_only=True)
class MappingSnapshot:
    """An immutable view of a running EKF-SLAM mapping session after one frame.

    ``pose`` (3,) and ``pose_cov`` (3, 3): the EKF's robot pose; ``landmarks``: copies of
    every landmark in the state (tentative ones too, see ``confirmed``), world frame.
    ``session`` numbers the robot's mapping sessions (a new one starts a new path).
    Costs O(landmarks) per frame on the worker, small beside the EKF update's O(n²).
    """

    map_id: str
    session: int
    frames: int
    pose: FloatArray
    pose_cov: FloatArray
    landmarks: LandmarkEstimates


@dataclass(frozen=True, kw_only=True)
class Snapshot:
    """An immutable view of one robot's estimate after one update (safe to share).

    mean: (3,) world frame, the best hypothesis's mean; cov: (3, 3) about ``mean``,
    covering every hypothesis; particles: (M, 3) a subsample of the set. ``modes``: the
    belief's hypotheses (:class:`~server.core.modes.Mode`, world frame), the reported one
    first, then the others heaviest first, at most :data:`~server.core.modes.MAX_MODES`
    (empty only for a snapshot built from a report that carried none). ``t`` is the robot
    time of the update, ``server_time`` the wall clock (Unix s).
    """

    robot_id: str
    seq: int
    t: float
    server_time: float
    mean: FloatArray
    cov: FloatArray
    position_std: float
    heading_std: float
    health: str
    n_particles: int
    map_id: str
    particles: FloatArray
    respread: str | None = None
    injected: int = 0
    mapping: MappingSnapshot | None = None
    """The robot's mapping session after this update, while one runs."""
    modes: tuple[Mode, ...] = ()
    scan: ScanFrame | None = None
    """The robot's latest laser scan when this update was made (sensor frame; its own
    ``t`` may be older than the update's), for the viewer. Whether the filter used it is
    the session's business (:attr:`Counters.laser_scans_used`)."""


def snapshot_modes(result: StepResult) -> tuple[Mode, ...]:
    """The hypotheses of a step, copied (a snapshot owns its arrays), in their order and
    at most :data:`~server.core.modes.MAX_MODES`; a result without modes is its estimate
    alone (one mode of weight 1)."""
    modes = result.modes or (Mode(mean=result.estimate.mean, cov=result.estimate.cov, weight=1.0),)
    return tuple(
        Mode(
            mean=np.array(m.mean, dtype=np.float64),
            cov=np.array(m.cov, dtype=np.float64),
            weight=float(m.weight),
        )
        for m in modes[:MAX_MODES]
    )


@dataclass
class Counters:
    """Message accounting of one session (all monotone)."""

    received: int = 0
    applied_odometry: int = 0
    applied_frames: int = 0
    late_odometry: int = 0
    late_observations: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    incomplete_frames: int = 0
    unknown_landmark_readings: int = 0
    unknown_beacon_detections: int = 0
    beacon_detections_used: int = 0
    mapping_rejected_frames: int = 0
    visual_frames: int = 0
    visual_features: int = 0
    visual_matches: int = 0
    visual_inliers: int = 0
    visual_frames_without_map: int = 0
    clock_jumps: int = 0
    clock_resets: int = 0
    nonfinite_odometry: int = 0
    reseeded_clouds: int = 0
    laser_scans_used: int = 0
    """Laser scans taken as readings of a frame (also counted in ``received``): the
    robot's map has an occupancy grid."""
    laser_scans_unused: int = 0
    """Laser scans held for the viewer (:attr:`RobotSession.latest_scan`) only: the
    robot's map has no occupancy grid (or the service no laser model)."""

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


Observation = LandmarkFrame | BeaconFrame | VisualFeatures | ScanFrame
"""A part of an observation frame."""


def core_scan(frame: ScanFrame) -> LaserScan:
    """The filter's form of a bus scan (sensor frame; beam angles recomputed in float64)."""
    m = frame.message
    return LaserScan.regular(
        frame.ranges,
        angle_min=m.angle_min,
        angle_increment=m.angle_increment,
        range_min=m.range_min,
        range_max=m.range_max,
        sensor_pose=frame.sensor_pose,
    )


@dataclass
class _Frame:
    """One observation frame's parts, each field named after the topic that carries it."""

    t: float
    first_seen: float
    landmarks: LandmarkFrame | None = None
    beacons: BeaconFrame | None = None
    features: VisualFeatures | None = None
    scan: ScanFrame | None = None

    @property
    def has_readings(self) -> bool:
        return self.landmarks is not None or self.features is not None or self.scan is not None

    def put(self, msg: Observation) -> None:
        """File ``msg`` as this frame's part of its kind (a later one replaces it)."""
        if isinstance(msg, LandmarkFrame):
            self.landmarks = msg
        elif isinstance(msg, BeaconFrame):
            self.beacons = msg
        elif isinstance(msg, ScanFrame):
            self.scan = msg
        else:
            self.features = msg


class RobotSession:
    """Feeds one robot's messages to its :class:`Localizer` in time order."""

    def __init__(
        self,
        robot_id: str,
        *,
        localizer: Localizer,
        map_model: MapModel,
        steps: StepPort,
        hold_s: float = 0.05,
        trajectory_length: int = 3000,
        particle_sample: int = 500,
        clock: RobotClock | None = None,
    ) -> None:
        self.robot_id = robot_id
        self.clock = clock if clock is not None else RobotClock()
        self.localizer = localizer
        self.map = map_model
        self.hold_s = hold_s
        self.particle_sample = particle_sample
        self.counters = Counters()
        self.latest: Snapshot | None = None
        self.trajectory: deque[tuple[float, float, float, float]] = deque(maxlen=trajectory_length)
        """(t, x, y, theta) of each update, oldest first."""
        self.online = True
        self.last_seen = 0.0
        self._seq: dict[str, SeqTracker] = {}
        self._frames: dict[float, _Frame] = {}
        self._odom_t = -math.inf
        self._applied_t = -math.inf
        self._sends_beacons: bool | None = None
        """Whether this robot sends beacon messages (None until its first frame tells)."""
        self._sends_odometry = False
        self._steps = 0
        self._visual_model = False
        self._mapping_next_id = 0
        self._match_rng = localizer.rng.spawn(1)[0]
        """RANSAC's draws: a stream of their own, so features do not shift the filter's."""
        self.mapper: EkfSlam | None = None
        """An EKF-SLAM mapping session fed by the same stream, when one runs (set it
        with :meth:`start_mapping`)."""
        self.mapping_frames = 0
        self._mapping_session = 0
        self.mapping_map_id: str | None = None
        """The map the running mapping session builds (None without one)."""
        self.mapping_map_existed = False
        """Whether the running mapping session's target map existed when it started."""
        self.unbound: str | None = None
        """Why this session has no map (its map was deleted), or None while it has one."""
        self.agreement: dict[Key, AgreementRecord] = {}
        """This robot's tallies of its map's landmarks and beacons (:mod:`.map_health`),
        replaced, never resized, while another thread may read them."""
        self._port = steps
        """Where this session's filter updates are stepped (its worker's batch)."""
        self.latest_scan: ScanFrame | None = None
        """The newest laser scan received (by robot time), held for the snapshots and the
        viewer (used by the filter or not)."""
        self._told_no_grid = False
        """Whether the log said, since the robot's map or its grid last changed, why its
        scans go unused."""

    # ----------------------------------------------------------------- messages
    def check_clock(self, t: float, now: float) -> str | None:
        """Vet a message's robot time before it is handled: None to go on, or the kind of
        clock jump ("forward"/"backward") for which the message must be dropped. When the
        robot's clock was reset, the session's time state starts over (the pose stays)."""
        verdict = self.clock.check(t, now)
        if verdict == "reset":
            self.counters.clock_resets += 1
            self._seq.clear()
            self._frames.clear()
            self._odom_t = -math.inf
            self._applied_t = -math.inf
            return None
        if verdict is not None:
            self.counters.clock_jumps += 1
            self.last_seen = now
        return verdict

    def _check_seq(self, topic: str, seq: int) -> bool:
        kind = self._seq.setdefault(topic, SeqTracker()).classify(seq)
        if kind == "duplicate":
            self.counters.duplicates += 1
            return False
        if kind == "out_of_order":
            self.counters.out_of_order += 1
        return True

    def on_odometry(self, msg: Odometry, now: float) -> None:
        self.counters.received += 1
        self.last_seen = now
        if not self._check_seq("odom", msg.seq):
            return
        self._sends_odometry = True
        if msg.t < self._applied_t - T_EPS:
            self.counters.late_odometry += 1
        # Frames older than this increment are taken at a pose it moves away from: apply
        # them first (complete or not), so that readings never meet a later pose.
        self.release(now, before=msg.t - T_EPS)
        u = np.array([msg.dx, msg.dy, msg.dtheta])
        if np.isfinite(u).all():  # the motion update of its next frame's step
            self._port.add_odometry(self.robot_id, self.localizer, u)
            if self.mapper is not None:
                self.mapper.predict(u)
            self.counters.applied_odometry += 1
        else:  # it moves nothing, but its time still releases the frames it was awaited by
            self.counters.nonfinite_odometry += 1
        self._odom_t = max(self._odom_t, msg.t)
        self.release(now)

    def on_landmarks(self, msg: LandmarkFrame, now: float) -> None:
        self._on_observation(msg, now)

    @property
    def uses_scans(self) -> bool:
        """Whether this robot's laser scans are readings of its filter: its map has an
        occupancy grid and its filter a laser model."""
        return self.map.laser is not None and self.localizer.config.laser is not None

    def on_scan(self, msg: ScanFrame, now: float) -> bool:
        """A laser scan (decoded and validated), kept as :attr:`latest_scan` if it is the
        newest (for the snapshots and the viewer). With :attr:`uses_scans` it is a reading
        of the frame at its time, ordered as landmarks are; otherwise it is only held and
        counted ``laser_scans_unused`` (logged once until the map or its grid changes).
        Returns whether the filter takes it."""
        if not self.uses_scans:
            self.last_seen = now
            if not self._check_seq("scan", msg.seq):
                return False
            self.counters.laser_scans_unused += 1
            self._hold_scan(msg)
            if not self._told_no_grid:
                self._told_no_grid = True
                log.warning(
                    "robot %s sends laser scans, but its map %s has no occupancy grid: they "
                    "are held for the viewer and counted unused (PUT /api/v1/maps/%s/grid "
                    "to localize with them)",
                    self.robot_id,
                    self.map.map_id,
                    self.map.map_id,
                )
            return False
        if self._on_observation(msg, now):
            self.counters.laser_scans_used += 1
            self._hold_scan(msg)
        return True

    def _hold_scan(self, msg: ScanFrame) -> None:
        if self.latest_scan is None or msg.t >= self.latest_scan.t:
            self.latest_scan = msg

    def on_features(self, msg: VisualFeatures, now: float) -> None:
        """A camera frame's SIFT features: matched to the map's descriptors when applied."""
        if not self._visual_model:
            self._use_visual_model()
        self._on_observation(msg, now)

    def _use_visual_model(self) -> None:
        """A robot that sends features is localized with the visual reading model (depth
        noise and keypoint jitter, not the ideal range-bearing sensor's sigmas)."""
        self.settle()
        self._visual_model = True
        cfg = self.localizer.config
        self.localizer.config = replace(cfg, sensor=visual_sensor(cfg.sensor))

    def on_beacons(self, msg: BeaconFrame, now: float) -> None:
        self._sends_beacons = True
        self._on_observation(msg, now)

    def _on_observation(self, msg: Observation, now: float) -> bool:
        """File ``msg`` in the frame of its time and release what is ready; False if it
        was dropped (a duplicate, or late)."""
        self.counters.received += 1
        self.last_seen = now
        topic = topic_of(msg)
        if not self._check_seq(topic, msg.seq):
            return False
        if msg.t <= self._applied_t + T_EPS:  # its frame's time has been applied already
            self.counters.late_observations += 1
            return False
        self._frame(msg.t, now).put(msg)
        self.release(now)
        return True

    def _frame(self, t: float, now: float) -> _Frame:
        for key, frame in self._frames.items():
            if abs(key - t) <= T_EPS:
                return frame
        frame = self._frames[t] = _Frame(t=t, first_seen=now)
        return frame

    # ----------------------------------------------------------------- frames
    def release(self, now: float, *, before: float = -math.inf) -> None:
        """Apply every frame that is ready (or has waited ``hold_s``, or is older than
        ``before``), oldest first: hand its step to the batch."""
        for t in sorted(self._frames):
            frame = self._frames[t]
            # a camera robot's steps without a frame carry beacons only (its features
            # come before its beacons: see docs/protocol.md)
            complete = (frame.has_readings or self._visual_model) and (
                frame.beacons is not None or self._sends_beacons is False
            )
            moved = self._odom_t >= t - T_EPS or not self._sends_odometry
            expired = now - frame.first_seen >= self.hold_s or t < before
            if not ((complete and moved) or expired):
                break  # later frames wait for this one: time order
            del self._frames[t]
            if not complete:
                if self._sends_beacons is None and frame.beacons is None:
                    self._sends_beacons = False  # its first frame came without beacons
                else:
                    self.counters.incomplete_frames += 1
            self._apply(frame, now)

    def _apply(self, frame: _Frame, now: float) -> None:
        # a frame of this robot still waiting in the batch goes first
        self._port.settle(self.robot_id, frame_only=True)
        readings = LandmarkReadings.no_frame()  # (beacons alone: no frame of the camera)
        z = np.zeros((0, 2))
        if frame.landmarks is not None:
            rows = self.map.landmarks.indices(frame.landmarks.ids)
            self.counters.unknown_landmark_readings += int((rows < 0).sum())
            z = frame.landmarks.z
            readings = LandmarkReadings(index=rows, z=z)
        features = None if frame.features is None else visual_arrays(frame.features)
        if features is not None:
            readings = self._match(*features, readings)
        beacons = BeaconReadings.none_detected(len(self.map.beacons))
        if frame.beacons is not None:
            detected = beacons.detected.copy()
            rssi = beacons.rssi.copy()
            for bid, value in zip(frame.beacons.ids, frame.beacons.rssi, strict=True):
                k = self.map.beacons.index(bid)
                if k < 0:
                    self.counters.unknown_beacon_detections += 1
                    continue
                detected[k] = True
                rssi[k] = value
                self.counters.beacon_detections_used += 1
            beacons = BeaconReadings(detected=detected, rssi=rssi)
        if self.mapper is not None and frame.landmarks is not None:
            try:
                self.mapper.update(SlamReadings(z, frame.landmarks.ids))
                self.mapping_frames += 1
            except ValueError:  # a frame the mapper refuses costs that frame only
                self.counters.mapping_rejected_frames += 1
        if self.mapper is not None and features is not None:
            self._map_features(self.mapper, *features)
        self._applied_t = max(self._applied_t, frame.t)
        scan = None if frame.scan is None or not self.uses_scans else core_scan(frame.scan)
        step = StepInputs(readings=readings, beacons=beacons, t=frame.t, now=now, scan=scan)
        self._port.add(self.robot_id, self.localizer, step)

    def finish(self, result: StepResult, t: float, now: float) -> Snapshot:
        """The snapshot of the step the batch took for this session's frame of robot time
        ``t``, released at service time ``now``."""
        return self._snapshot(result, t, now)

    def settle(self) -> None:
        """Step the batch if this session has a frame or an odometry increment waiting in
        it (before anything else touches the filter, so that its updates keep their time
        order)."""
        self._port.settle(self.robot_id)

    @property
    def visual(self) -> bool:
        """Whether this robot sends camera features (and so uses the visual noise model)."""
        return self._visual_model

    def _map_features(self, mapper: EkfSlam, points: FloatArray, desc: NDArray[np.uint8]) -> None:
        """Feed a frame's features to the mapping session: associated by gate and
        descriptor, in the message's order (the front end sends its strongest first)."""
        try:
            readings, self._mapping_next_id = mapping_readings(
                mapper, points, desc, self._mapping_next_id
            )
            mapper.update(readings)
            self.mapping_frames += 1
        except ValueError:
            self.counters.mapping_rejected_frames += 1

    def _match(
        self, points: FloatArray, desc: NDArray[np.uint8], readings: LandmarkReadings
    ) -> LandmarkReadings:
        """Readings of the map landmarks that a frame's features match (RANSAC inliers),
        appended to ``readings``; the candidates come from around the current estimate."""
        self.counters.visual_frames += 1
        self.counters.visual_features += int(points.shape[0])
        matcher = self.map.visual
        if matcher is None:
            self.counters.visual_frames_without_map += 1
            return readings
        prior = self.latest
        m = matcher.match(
            points,
            desc,
            self._match_rng,
            prior_xy=None if prior is None else prior.mean[:2],
            prior_std=np.inf if prior is None else prior.position_std,
        )
        self.counters.visual_matches += m.n_matches
        self.counters.visual_inliers += m.n_inliers
        rows = self.map.landmarks.indices(matcher.index.ids[m.landmark[m.inlier]])
        return LandmarkReadings(
            index=np.concatenate([readings.index, rows]),
            z=np.concatenate([readings.z, m.z[m.inlier]]),
        )

    def start_mapping(
        self, mapper: EkfSlam, *, map_id: str | None = None, map_existed: bool = False
    ) -> None:
        """Feed ``mapper`` from this stream from now on (a new mapping session) into
        ``map_id`` (default: the map this session localizes on); ``map_existed`` says
        whether that map was there before the session."""
        self.mapper = mapper
        self.mapping_map_id = self.map.map_id if map_id is None else map_id
        self.mapping_map_existed = map_existed
        self.mapping_frames = 0
        self._mapping_next_id = 0
        self._mapping_session += 1

    def mapping_snapshot(self) -> MappingSnapshot | None:
        """The mapping session's state now (None without one), O(landmarks)."""
        mapper = self.mapper
        if mapper is None:
            return None
        return MappingSnapshot(
            map_id=self.mapping_map_id or self.map.map_id,
            session=self._mapping_session,
            frames=self.mapping_frames,
            pose=mapper.pose,
            pose_cov=mapper.pose_cov,
            landmarks=mapper.landmarks(),
        )

    def _snapshot(self, result: StepResult, t: float, now: float) -> Snapshot:
        self._steps += 1
        if result.reseeded is not None:
            self.counters.reseeded_clouds += 1
        est = result.estimate
        poses = self.localizer.poses
        assert poses is not None
        step = max(1, poses.shape[0] // self.particle_sample)
        snap = Snapshot(
            robot_id=self.robot_id,
            seq=self._steps,
            t=t,
            server_time=now,
            mean=est.mean.copy(),
            cov=est.cov.copy(),
            position_std=est.position_std,
            heading_std=est.heading_std,
            health=result.health.value,
            n_particles=result.n_particles,
            map_id=self.map.map_id,
            particles=np.array(poses[::step]),
            respread=result.respread,
            injected=result.injected,
            mapping=self.mapping_snapshot(),
            modes=snapshot_modes(result),
            scan=self.latest_scan,
        )
        self.latest = snap
        if result.agreement is not None:
            self.agreement = record_step(self.agreement, result.agreement, now)
        self.trajectory.append((t, float(est.mean[0]), float(est.mean[1]), float(est.mean[2])))
        # Counted once the pose is out, so that whoever sees the count sees the pose too.
        self.counters.applied_frames += 1
        return snap

    # ----------------------------------------------------------------- control
    def pending_frames(self) -> int:
        return len(self._frames)

    def rebind(self, map_model: MapModel) -> None:
        """Localize on another map (or a new revision of this one) from now on. An unbound
        session is bound again and starts over (globally), even on a map of the same id."""
        self.settle()
        same_map = map_model.map_id == self.map.map_id and self.unbound is None
        if not same_map or map_model.laser is not self.map.laser:
            self._told_no_grid = False  # (another map, or its grid written or deleted)
        self.map = map_model
        self.unbound = None
        self.localizer.set_maps(
            landmarks=map_model.landmarks,
            beacons=map_model.beacons,
            room=map_model.room,
            grid=map_model.laser,  # (the same object while the grid is unchanged: kept)
        )
        if not same_map:
            self.agreement = {}
            self.localizer.relocalize(None)
        elif (ag := self.localizer.agreement) is not None:  # (what moved starts over)
            self.agreement = {
                k: v
                for k, v in self.agreement.items()
                if (int(k[1]) in ag.landmarks if k[0] == "landmark" else k[1] in ag.beacons)
            }

    def unbind(self, reason: str) -> None:
        """The session's map is gone: drop its estimate, its pending frames and any mapping
        session, and take no message until :meth:`rebind` (``reason`` says why)."""
        self.settle()
        self.unbound = reason
        self.latest = None
        self.mapper = None
        self.mapping_map_id = None
        self._frames.clear()
        self.agreement = {}
        self.localizer.relocalize(None)
