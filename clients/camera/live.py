"""The camera of a live simulated robot: render + extract at a camera rate.

A :class:`LiveCamera` is given to :class:`clients.sim.live.LiveRobot`; at every step k
with ``(k - phase) % frame_every == 0`` the robot renders its camera at its true pose and
runs the front end, and the step carries the :class:`Features` (published as
:class:`server.protocol.messages.VisualFeatures` by ``clients.robot``). The noise stream
is the one ``beaconloc simulate --camera`` uses for the same seed (the 5th child of
``SeedSequence(seed)``), so a live robot's frames follow the same model as a scenario's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from clients.camera.frontend import DEFAULT_OPTIONS, Features, SiftOptions, extract
from clients.camera.render import DEFAULT_CAMERA, CameraModel, Lighting, render
from clients.camera.scene import Scene
from server.protocol.messages import MAX_FEATURES, VisualFeatures, visual_fields

DEFAULT_RATE_HZ = 2.0


def camera_rng(seed: int) -> np.random.Generator:
    """The camera noise stream of noise seed ``seed``: the 5th child of
    ``SeedSequence(seed)``, independent of the simulator's four (kidnaps, odometry,
    landmark sensor, beacons)."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])


def frame_period(rate_hz: float, dt: float) -> int:
    """Steps of ``dt`` s between frames at ``rate_hz`` (at least 1; ValueError if the rate
    is not positive)."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"camera rate must be a positive number of Hz, got {rate_hz!r}")
    return max(1, round(1.0 / (rate_hz * dt)))


class LiveCamera:
    """A robot's camera: ``scene`` (shared by robots; read only), ``lighting``, a frame
    every ``frame_every`` steps starting at step ``phase``, at most ``max_features``
    features per frame. Noise from ``rng``. Not thread-safe (one robot, one thread)."""

    def __init__(
        self,
        scene: Scene,
        rng: np.random.Generator,
        *,
        frame_every: int,
        phase: int = 0,
        lighting: Lighting | None = None,
        camera: CameraModel = DEFAULT_CAMERA,
        max_features: int = 150,
        options: SiftOptions = DEFAULT_OPTIONS,
    ) -> None:
        if frame_every < 1:
            raise ValueError(f"frame_every must be >= 1, got {frame_every}")
        if not 0 <= max_features <= MAX_FEATURES:
            raise ValueError(f"max_features must be in [0, {MAX_FEATURES}], got {max_features}")
        self.scene = scene
        self.camera = camera
        self.lighting = lighting if lighting is not None else Lighting()
        self.frame_every = frame_every
        self.phase = phase % frame_every
        self.max_features = max_features
        self.options = options
        self._rng = rng

    def due(self, k: int) -> bool:
        """Whether step ``k`` takes a frame."""
        return (k - self.phase) % self.frame_every == 0

    def capture(self, true_pose: Sequence[float] | np.ndarray) -> Features:
        """Render at ``true_pose`` (x, y, theta, world frame) and extract the features."""
        rgb, depth = render(self.scene, true_pose, self._rng, self.lighting, camera=self.camera)
        return extract(
            rgb, depth, self.camera, max_features=self.max_features, options=self.options
        )


def features_message(features: Features, *, robot_id: str, seq: int, t: float) -> VisualFeatures:
    """The bus message of ``features``: points float32 robot frame, descriptors uint8."""
    fields: dict[str, Any] = visual_fields(features.points, features.descriptors_uint8())
    return VisualFeatures(robot_id=robot_id, seq=seq, t=t, **fields)
