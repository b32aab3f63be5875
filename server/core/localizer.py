"""Monte Carlo localization with beacon strategy control: the filter loop.

One :class:`Localizer` is one robot's particle filter on one map. Each call to
:meth:`Localizer.step` consumes one time step's gyro-odometry increment, landmark
readings and beacon detections and returns a :class:`StepResult`. The parts that the
paper describes and the parts beyond it are switched by :class:`LocalizerConfig`; the
presets of :func:`config_for_strategy` are the ones the experiments compare:

``none``   plain MCL (Table 1): uniform start over the room, beacons ignored.
``paper``  the paper's strategy control (§4.3, Figs. 9-10):
           (a) initialization uniform over the room when no beacon is detected, uniform
               inside the detected beacon's disc when one is;
           (b) consistency control: when the position spread exceeds a threshold (half the
               beacon radius) and a beacon is detected, the particles are re-spread
               uniformly inside that beacon's scope.
``full``   the most accurate combination the project has: (a); (b) only when the cloud
           contradicts the detection on two steps in a row and does not explain that
           step's landmark readings, and then for half the particles; beacon detections
           and non-detections as a likelihood; sensor resetting and augmented-MCL
           injection, for a trusted cloud only after three surprising frames in a row;
           a tempered likelihood that never leaves the ESS below 5 %; and a mode-seeking
           estimate for multi-modal clouds (not for diffuse ones) that keeps its cluster
           unless another is twice as heavy; sensor resetting that draws nothing from a
           single reading the detected beacons contradict. KLD-adaptive sampling
           (``kld=KldConfig()``) is a switch of its own: measured on the Table 2 world it
           saves time at 2000 particles but costs accuracy, so ``full`` leaves it off.

Surprise and trust (issue 12: what may overrule a cloud that was tracking). A frame with
readings is *surprising* when the cloud explains fewer than half of them
(:func:`~server.core.recovery.explained_by_pose` of its best particle, or
:func:`~server.core.recovery.explained_by_gaussian` of its moment-matched Gaussian), or
when one landmark has gone unexplained in ``reset_after_frames`` frames in a row. A cloud
is *trusted* once a particle has explained a frame. A trusted cloud is reset only after
``reset_after_frames`` surprising frames in a row; a fresh one (seeded, re-seeded or
reset) as soon as the fit is poor.

Reading of the paper's ambiguous sentence. §4.3 says that after the re-spread "its new
mean position is the same as the last mean position". We read it as: the particles are
re-drawn uniformly inside the detected beacon's scope, each keeping the heading of a
particle drawn from the previous set (so the heading belief survives), and the pose
*reported for that step* is the last (pre-spread) mean; the re-spread particles take
over from the next step on. ``StepResult.respread`` marks such steps.

Laser scans. A map may hold an occupancy grid beside its landmarks and beacons (the
``grid`` of :class:`Localizer`; its distance field is computed once, when it is given).
With ``LocalizerConfig.laser`` set, a step's scan (:class:`~.laser_model.LaserScan`, None
on steps without one) is scored by the likelihood field (:mod:`.laser_map`) and its
log-likelihood is added to the step's, exactly where a landmark frame's goes: the same
tempering, resampling and injection follow. The scan counts as a frame of readings, each
used beam one reading: its fit is the best particle's per-beam likelihood over the
largest a beam can have (joined with the landmark readings' fit as a per-reading
geometric mean when both come in one step), and the frame is explained (no surprise; trust
earned) when that particle puts at least half of the beams within the 99.9 % gate of
``sigma_hit`` of a wall. With a grid, a uniform start (and injection where it draws
uniformly) covers the grid's free cells instead of the room's box; the beacon strategy
(seeding in a detected beacon's disc, re-spreading past r/2) is unchanged.

Position spread is ``PoseEstimate.position_std``: the standard deviation along the
cloud's major axis, which is exactly r/2 for particles uniform in a disc of radius r.

A cloud that cannot be used — no particles, a NaN or infinite coordinate or one past
``LocalizerConfig.max_coordinate``, a NaN or infinite log-weight, or every weight zero
(log-weight −inf) — is never reported: the step that finds it re-seeds the particles at
once (in a detected beacon's disc as the strategy says, else over the room, see
:meth:`Localizer.seed_region`), reports the fresh cloud as ``lost`` and names the reason in
``StepResult.reseeded``. So every estimate a step returns is finite. Non-finite odometry
increments and landmark readings are dropped before they reach the particles.

The filter is plain data, :class:`~.filter_state.FilterState` (``Localizer.state``): the
particles (a :class:`~.filter_state.Cloud` once seeded, None before), the generator, the
recovery streaks and trust, the estimate's anchor, the covariance floor's counts, the
agreement tallies. The step is :func:`.batch.step_batch` (one step for many robots) on a
batch of one: there is one filter path. It reads and writes the state through the
strategy parts, each a few public functions over the state or narrower arguments, chosen
by :class:`LocalizerConfig`: :mod:`.beacon_strategy` (seeding (a) and consistency control
(b)), :mod:`.injection` (surprise, augmented MCL, sensor resetting), :mod:`.tempering`,
:mod:`.modes` (the mode estimate) and :mod:`.clusters` (a belief of several hypotheses),
:mod:`.info_floor` (the covariance floor) and :mod:`.agreement` (the readings' agreement
with the belief). :mod:`.localizer_config` holds LocalizerConfig and the presets,
:mod:`.localizer_io` what a step takes and returns.

Which parts run is chosen by the configuration, each switch read in one place:

========================================  ================================================
``beacon_init``                           seeding in a detected beacon's disc
                                          (:func:`.beacon_strategy.seed`)
``beacon_respread``, ``respread_*``       consistency control
                                          (:func:`.beacon_strategy.consistency_control`)
``augmented_mcl``, ``sensor_resetting``   injection (:func:`.injection.injection_count`,
                                          :func:`.injection.injection_poses`)
``temper_ess_fraction``                   tempering (:func:`.tempering.tempered`)
``mode_estimate``                         the mode-seeking estimate (:func:`.modes.report`)
``clusters``                              several hypotheses (:mod:`.clusters`,
                                          :func:`.modes.report_modes`)
``kld``                                   KLD-adaptive resampling (:mod:`.kld`)
``floor``                                 the covariance floor (:mod:`.info_floor`)
``agreement``                             the agreement tallies
                                          (:func:`.agreement.judge_frame`)
========================================  ================================================
"""

from __future__ import annotations

import numpy as np

from . import beacon_strategy
from . import filter_state as filter_state_
from .agreement import AgreementState
from .batch import predict_batch, step_batch
from .filter_state import KEEP_GRID as KEEP_GRID
from .filter_state import SEED_MARGIN_M as SEED_MARGIN_M
from .filter_state import FilterState as FilterState
from .filter_state import KeepGrid as KeepGrid
from .grid import OccupancyGrid
from .laser_map import LaserMap as LaserMap
from .laser_model import LaserScan
from .localizer_config import STRATEGIES as STRATEGIES
from .localizer_config import LocalizerConfig as LocalizerConfig
from .localizer_config import Strategy as Strategy
from .localizer_config import config_for_strategy as config_for_strategy
from .localizer_io import BeaconReadings as BeaconReadings
from .localizer_io import LandmarkReadings as LandmarkReadings
from .localizer_io import StepResult as StepResult
from .maps import BeaconMap, LandmarkMap
from .modes import mode_estimate as mode_estimate
from .tempering import tempering as tempering
from .types import FloatArray, Room


class Localizer:
    """One robot's particle filter. Mutable; not thread-safe; every draw uses ``rng``.

    Particles are created on the first :meth:`step` (so the paper's beacon initialization
    can see that step's detections) or by :meth:`reset`. The filter's data is ``state``
    (:class:`~.filter_state.FilterState`); the properties below are views of it.

    Args:
        config: Every tunable of the filter (:func:`config_for_strategy` gives the presets).
        landmarks: The map's point landmarks: ids (L,) and positions (L, 2), world frame.
        beacons: The map's beacons: ids (B,), mount positions (B, 2) on the floor, world
            frame, and scope radii (B,) in metres. Each step's detections are in its order.
        room: Axis-aligned bounds ``(xmin, ymin, xmax, ymax)`` of the uniform start, metres,
            world frame.
        rng: The generator of every draw (the filter never uses the global RNG).
        grid: The map's occupancy grid, or None. Its distance field is computed once,
            here (a :class:`~.laser_map.LaserMap`, the grid with its field, is used as
            given: the filters of one map may share it); with ``config.laser`` set,
            each step's scan is weighed on it, and a uniform start draws from its free
            cells instead of the room.
    """

    def __init__(
        self,
        config: LocalizerConfig,
        *,
        landmarks: LandmarkMap,
        beacons: BeaconMap,
        room: Room,
        rng: np.random.Generator,
        grid: OccupancyGrid | LaserMap | None = None,
    ) -> None:
        self.state = filter_state_.new_state(
            config, landmarks=landmarks, beacons=beacons, room=room, rng=rng, grid=grid
        )

    # ------------------------------------------------------------------ views of the state
    @property
    def config(self) -> LocalizerConfig:
        return self.state.config

    @config.setter
    def config(self, config: LocalizerConfig) -> None:
        self.state.config = config

    @property
    def rng(self) -> np.random.Generator:
        return self.state.rng

    @rng.setter
    def rng(self, rng: np.random.Generator) -> None:
        self.state.rng = rng

    @property
    def landmarks(self) -> LandmarkMap:
        return self.state.landmarks

    @landmarks.setter
    def landmarks(self, landmarks: LandmarkMap) -> None:
        # (as given: :meth:`set_maps` also re-derives the seed areas)
        self.state.landmarks = landmarks

    @property
    def beacons(self) -> BeaconMap:
        return self.state.beacons

    @beacons.setter
    def beacons(self, beacons: BeaconMap) -> None:
        self.state.beacons = beacons  # (as given: :meth:`set_maps` also re-derives the seed areas)

    @property
    def room(self) -> Room:
        return self.state.room

    @room.setter
    def room(self, room: Room) -> None:
        self.state.room = room  # (as given: :meth:`set_maps` also re-derives the seed areas)

    @property
    def agreement(self) -> AgreementState | None:
        """The tallies of the readings' agreement with the belief (:mod:`.agreement`)."""
        return self.state.agreement

    @property
    def poses(self) -> FloatArray | None:
        """The particles (N, 3), world frame; None before they are seeded."""
        cloud = self.state.cloud
        return None if cloud is None else cloud.poses

    @property
    def log_w(self) -> FloatArray:
        """The particles' log-weights (N,); empty before they are seeded."""
        cloud = self.state.cloud
        return np.zeros(0) if cloud is None else cloud.log_w

    @log_w.setter
    def log_w(self, log_w: FloatArray) -> None:
        cloud = self.state.cloud
        if cloud is None:
            raise ValueError("Localizer.log_w: the particles are not seeded yet")
        cloud.log_w = log_w

    @property
    def initialized(self) -> bool:
        """Whether the particles exist (they are seeded on the first :meth:`step`)."""
        return self.state.cloud is not None

    # ------------------------------------------------------------------ control
    def reset(self, poses: FloatArray | None = None) -> None:
        """Start over: seed with ``poses`` (N, 3), world frame (a region or an initial pose,
        drawn by the caller), or with None forget the particles, which the next
        :meth:`step` seeds from scratch (uniform over the room, or in a detected beacon's
        disc, as the strategy says). The recovery streaks, the trust and the mode
        estimate's anchor start over too (:func:`~.filter_state.reset`).

        Headings outside (-π, π] are wrapped; poses that are unusable anyway (non-finite,
        too far) are kept as given and re-seeded by the next :meth:`step`."""
        filter_state_.reset(self.state, poses)

    def relocalize(self, poses: FloatArray | None) -> None:
        """:meth:`reset`, under the name the service calls it by."""
        self.reset(poses)

    def set_maps(
        self,
        *,
        landmarks: LandmarkMap | None = None,
        beacons: BeaconMap | None = None,
        room: Room | None = None,
        grid: OccupancyGrid | LaserMap | KeepGrid | None = KEEP_GRID,
    ) -> None:
        """Swap the map under a running filter (a beacon registered, a map edited); an
        argument left out keeps what the filter has (``grid=None`` removes the grid)."""
        filter_state_.set_maps(
            self.state, landmarks=landmarks, beacons=beacons, room=room, grid=grid
        )

    def seed_region(self, n: int) -> tuple[FloatArray, str]:
        """n poses (n, 3) uniform over where the robot can be, with where that was
        (:func:`~.beacon_strategy.seed_region`)."""
        return beacon_strategy.seed_region(self.state, n)

    def unusable(self) -> str | None:
        """Why the current particle set cannot be used, or None if it can (see the module
        docstring; :func:`~.filter_state.unusable`)."""
        return filter_state_.unusable(self.state.cloud, self.state.config)

    # ------------------------------------------------------------------ the step
    def predict(self, odometry: FloatArray) -> bool:
        """Motion update alone (for odometry that arrives between observations).

        ``odometry``: (3,) increment (dx, dy, dθ) in the robot frame. Before the particles
        exist there is nothing to move, and the increment is dropped; so is a non-finite
        one. Returns whether the increment was applied
        (:func:`~server.core.batch.predict_batch` on a batch of one).
        """
        return predict_batch([self], [odometry])[0]

    def step(
        self,
        odometry: FloatArray | None,
        readings: LandmarkReadings,
        detections: BeaconReadings,
        scan: LaserScan | None = None,
    ) -> StepResult:
        """Predict, weight, recover, resample: one time step of the filter
        (:func:`~server.core.batch.step_batch` on a batch of one).

        Args:
            odometry: Increment (dx, dy, dθ) since the last step, in the robot frame of the
                previous pose, metres and radians. Shape (3,); None for no motion. A
                non-finite increment is dropped.
            readings: This step's landmark readings: ``index`` (K,) rows of the landmark
                map, ``z`` (K, 2) range (m) and bearing (rad, robot frame). Rows < 0 and
                non-finite readings are ignored; ``readings.reading`` (K,) groups the rows
                of ambiguous readings (see :class:`LandmarkReadings`).
            detections: This step's beacon detections: ``detected`` (B,) bool and ``rssi``
                (B,) dBm, NaN where none; one entry per beacon of the map, in its order.
            scan: This step's laser scan (sensor frame), or None on a step without one.
                Used when the filter has a grid and ``config.laser``.

        Returns:
            What the step produced (:class:`StepResult`): the reported pose estimate
            (``mean`` (3,) and ``cov`` (3, 3), world frame), its health, and what the step
            did (seeded, re-spread, re-seeded, injected, resampled). The estimate is
            always finite: an unusable cloud is re-seeded first (see the module docstring
            and ``StepResult.reseeded``).
        """
        return step_batch([self], [odometry], [readings], [detections], [scan])[0]
