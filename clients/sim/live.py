"""A simulated robot that steps forever: the world and noise model of :func:`simulate`, live.

:class:`LiveRobot` drives the same waypoint loop (repeated forever) in the same world as
``simulate(config, seed)`` and reports, one step at a time, what the robot's sensors give:
the noisy odometry increment, the landmark readings and the beacon detections, plus the
true pose. Units are metres, seconds and radians; poses are (x, y, theta) in the world
frame (x right, y up, theta counter-clockwise from +x, wrapped to (-pi, pi]).

Agreement with :func:`clients.sim.simulate` for the same ``config`` and ``seed``:

- the true poses are *identical* (same controller; kidnap poses, including those of
  ``config.kidnap_steps``, come from the same stream in the same order), as long as no
  :meth:`LiveRobot.kidnap` is requested;
- the odometry increments are identical too (the odometry stream is drawn three normals per
  step, in the order ``simulate`` draws its (n, 3) block);
- the landmark readings and beacon detections follow the same model from the same
  streams, but are *not* the same numbers: ``simulate`` draws each kind of random number
  for a whole block of steps at once, which a step-by-step robot cannot reproduce. Which
  landmarks are visible is the same (it depends on the true pose only).

With a :class:`clients.camera.live.LiveCamera`, the robot also renders its RGB-D camera at
the true pose on the camera's steps and runs the SIFT front end; the step then carries the
features (``LiveStep.features``; None on the other steps and without a camera). With a
:class:`clients.sim.lidar.LiveLidar`, the robot scans its world's walls (and the people and
boxes the map lacks) at the true pose on the lidar's steps (``LiveStep.scan``; None on the
other steps and without a lidar). The lidar draws from a stream of its own: adding it
changes none of the other readings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from clients.sim.config import SimConfig
from clients.sim.geometry import FloatArray, relative_pose
from clients.sim.sensors import beacon_detections, landmark_readings
from clients.sim.trajectory import Pose, advance, kidnap_pose, start_pose
from clients.sim.world import beacon_layout, landmark_layout
from server.protocol.angles import wrap_angle, wrap_scalar
from server.protocol.scenario import Beacons, Landmarks
from server.protocol.types import IntArray

if TYPE_CHECKING:  # OpenCV is loaded only by robots that have a camera
    from clients.camera.frontend import Features
    from clients.camera.live import LiveCamera
    from clients.sim.lidar import LiveLidar, Scan

_RANDOM = "random"
"""Marker of a pending kidnap to a random free pose."""


@dataclass(frozen=True)
class LiveStep:
    """What the robot reports at step ``k`` (time ``t_sim = k * dt`` s since its start).

    ``odometry``: shape (3,), the noisy increment (dx m, dy m, dtheta rad) from pose k-1 to
    pose k in the robot frame of pose k-1 (zeros at k = 0; at a kidnap step, the motion the
    robot drove, not the jump). ``landmark_ids`` (int64), ``ranges`` (m) and ``bearings``
    (rad, robot frame, counter-clockwise from the robot's +x): shape (K,) each, in landmark
    order. ``beacon_ids``: the B' detected beacons in beacon order; ``rssi``: shape (B',)
    dBm, NaN for IR beacons. ``true_pose``: shape (3,), (x, y, theta) world frame.
    ``features``: the camera's features at this step's true pose (robot frame), or None.
    ``scan``: the lidar's scan at this step's true pose, or None.
    """

    k: int
    t_sim: float
    odometry: FloatArray
    landmark_ids: IntArray
    ranges: FloatArray
    bearings: FloatArray
    beacon_ids: tuple[str, ...]
    rssi: FloatArray
    true_pose: FloatArray
    features: Features | None = None
    scan: Scan | None = None


class LiveRobot:
    """A simulated robot in the world of ``config``, noise seeded by ``seed`` (>= 0).

    ``config.n_steps`` is ignored (the robot runs forever); ``config.kidnap_steps`` are
    honoured. ``route``: the closed loop of waypoints (x, y; m, world frame) the robot
    drives, from the first facing the second (default ``config.waypoints``); the world
    (landmarks, beacons, laid along ``config.waypoints``) is ``config``'s either way.
    ``camera``: an optional :class:`~clients.camera.live.LiveCamera` (its steps
    then carry features); ``lidar``: an optional :class:`~clients.sim.lidar.LiveLidar` (its
    steps then carry a scan). Not thread-safe: call :meth:`step` and :meth:`kidnap` from one
    thread (or under one lock).
    """

    def __init__(
        self,
        config: SimConfig,
        seed: int,
        camera: LiveCamera | None = None,
        *,
        route: Sequence[tuple[float, float]] | None = None,
        lidar: LiveLidar | None = None,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self._config = config
        self._drive = config if route is None else replace(config, waypoints=tuple(route))
        """``config`` with the robot's route as its waypoints: what the controller drives."""
        self._seed = seed
        # The same four streams, in the same order, as simulate().
        self._kidnap_rng, self._odometry_rng, self._sensor_rng, self._beacon_rng = (
            np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
        )
        self._landmarks = landmark_layout(config)
        self._landmark_xy = np.ascontiguousarray(self._landmarks.xyz[:, :2])
        self._beacons = beacon_layout(config)
        self._sigma = np.array(
            [config.sigma_xy, config.sigma_xy, math.radians(config.sigma_theta_deg)]
        )
        self._kidnap_steps = frozenset(config.kidnap_steps)
        self._pose: Pose = start_pose(self._drive)
        self._target = 1
        self._k = -1
        self._pending: Pose | str | None = None
        self._camera = camera
        self._lidar = lidar

    @property
    def camera(self) -> LiveCamera | None:
        """The robot's camera, or None; settable (e.g. after fast-forwarding without it)."""
        return self._camera

    @camera.setter
    def camera(self, camera: LiveCamera | None) -> None:
        self._camera = camera

    @property
    def lidar(self) -> LiveLidar | None:
        """The robot's lidar, or None; settable (e.g. after fast-forwarding without it)."""
        return self._lidar

    @lidar.setter
    def lidar(self, lidar: LiveLidar | None) -> None:
        self._lidar = lidar

    @property
    def config(self) -> SimConfig:
        return self._config

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def landmarks(self) -> Landmarks:
        """The landmark map: ids (L,) int64 and xyz (L, 3) world frame, m."""
        return self._landmarks

    @property
    def beacons(self) -> Beacons:
        """The beacons: ids, xy (B, 2) world frame m, radius (B,) m, kind."""
        return self._beacons

    @property
    def k(self) -> int:
        """Index of the last step taken (-1 before the first :meth:`step`)."""
        return self._k

    @property
    def pose(self) -> Pose:
        """The true pose at step :attr:`k` (the start pose before the first step)."""
        return self._pose

    def kidnap(self, pose: tuple[float, float, float] | None = None) -> None:
        """Teleport the robot at the next step: to ``pose`` (x m, y m, theta rad, world frame),
        or to a random free pose (as ``simulate``'s kidnap steps) when None.

        The odometry of that step reports the motion driven, not the jump. A later call
        before the next step replaces an earlier one. Raises ValueError if ``pose`` is not
        finite or lies outside the room.
        """
        if pose is None:
            self._pending = _RANDOM
            return
        x, y, theta = (float(v) for v in pose)
        if not all(math.isfinite(v) for v in (x, y, theta)):
            raise ValueError(f"kidnap pose {pose!r} must be finite")
        xmin, ymin, xmax, ymax = self._config.room
        if not (xmin <= x <= xmax and ymin <= y <= ymax):
            raise ValueError(f"kidnap position ({x}, {y}) is outside the room {self._config.room}")
        self._pending = (x, y, wrap_scalar(theta))

    def step(self) -> LiveStep:
        """Advance one step of ``dt`` and return what the robot senses there."""
        config, drive = self._config, self._drive
        k = self._k + 1
        # Drawn at every step, including 0 (whose noise simulate() draws and discards).
        noise = self._odometry_rng.standard_normal(3)
        if k == 0:
            pose = self._pose
            odometry = np.zeros(3)
        else:
            previous = self._pose
            driven, self._target = advance(drive, previous, self._target)
            pose = driven
            if k in self._kidnap_steps:
                pose = kidnap_pose(drive, self._kidnap_rng, drive.waypoints[self._target])
            increment = relative_pose(np.array([previous]), np.array([driven]))[0]
            odometry = increment + noise * self._sigma
            odometry[2] = wrap_angle(odometry[2:3])[0]
        pending, self._pending = self._pending, None
        if pending == _RANDOM:
            pose = kidnap_pose(drive, self._kidnap_rng, drive.waypoints[self._target])
        elif isinstance(pending, tuple):
            pose = pending
        self._pose = pose
        self._k = k
        poses = np.array([pose], dtype=np.float64)
        readings = landmark_readings(
            poses, self._landmarks.ids, self._landmark_xy, config, self._sensor_rng
        )
        detections = beacon_detections(poses, self._beacons, config, self._beacon_rng)
        camera = self._camera
        features = camera.capture(poses[0]) if camera is not None and camera.due(k) else None
        lidar = self._lidar
        scan = (
            lidar.capture(poses[0], k * config.dt) if lidar is not None and lidar.due(k) else None
        )
        return LiveStep(
            k=k,
            t_sim=k * config.dt,
            odometry=odometry,
            landmark_ids=readings.landmark_id,
            ranges=readings.range,
            bearings=readings.bearing,
            beacon_ids=detections.beacon_id,
            rssi=detections.rssi,
            true_pose=poses[0].copy(),
            features=features,
            scan=scan,
        )


__all__ = ["LiveRobot", "LiveStep"]
