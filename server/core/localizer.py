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

Position spread is ``PoseEstimate.position_std``: the standard deviation along the
cloud's major axis, which is exactly r/2 for particles uniform in a disc of radius r.

A cloud that cannot be used — no particles, a NaN or infinite coordinate or one past
``LocalizerConfig.max_coordinate``, a NaN or infinite log-weight, or every weight zero
(log-weight −inf) — is never reported: the step that finds it re-seeds the particles at
once (in a detected beacon's disc as the strategy says, else over the room, see
:meth:`Localizer.seed_region`), reports the fresh cloud as ``lost`` and names the reason in
``StepResult.reseeded``. So every estimate a step returns is finite. Non-finite odometry
increments and landmark readings are dropped before they reach the particles.

The parts live beside this module, which re-exports their public names:
:mod:`.localizer_config` (LocalizerConfig, the presets), :mod:`.localizer_io` (what a step
takes and returns), :mod:`.localizer_state` (the constructor, reset and the seeding) and
:mod:`.modes` (the mode estimate). The step itself is :func:`.batch.step_batch` (one step
for many robots, issue 15) on a batch of one: there is one filter path.
"""

from __future__ import annotations

import numpy as np

from .batch import predict_batch, step_batch
from .batch_kernels import tempering as tempering
from .beacon_model import beacon_log_likelihood
from .landmark_model import mixture_log_likelihood
from .localizer_config import STRATEGIES as STRATEGIES
from .localizer_config import LocalizerConfig as LocalizerConfig
from .localizer_config import Strategy as Strategy
from .localizer_config import config_for_strategy as config_for_strategy
from .localizer_io import BeaconReadings as BeaconReadings
from .localizer_io import LandmarkReadings as LandmarkReadings
from .localizer_io import StepResult as StepResult
from .localizer_state import SEED_MARGIN_M as SEED_MARGIN_M
from .localizer_state import LocalizerState
from .modes import mode_estimate as mode_estimate
from .particles import (
    PoseEstimate,
    as_particles,
    estimate_weighted,
    in_room,
)
from .recovery import (
    sample_poses_from_readings,
)
from .resampling import systematic_resample
from .types import BoolArray, FloatArray, IntArray


class Localizer(LocalizerState):
    """One robot's particle filter. Mutable; not thread-safe; every draw uses ``rng``.

    Particles are created on the first :meth:`step` (so the paper's beacon initialization
    can see that step's detections) or by :meth:`reset`.

    Args:
        config: Every tunable of the filter (:func:`config_for_strategy` gives the presets).
        landmarks: The map's point landmarks: ids (L,) and positions (L, 2), world frame.
        beacons: The map's beacons: ids (B,), mount positions (B, 2) on the floor, world
            frame, and scope radii (B,) in metres. Each step's detections are in its order.
        room: Axis-aligned bounds ``(xmin, ymin, xmax, ymax)`` of the uniform start, metres,
            world frame.
        rng: The generator of every draw (the filter never uses the global RNG).
    """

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

        Returns:
            What the step produced (:class:`StepResult`): the reported pose estimate
            (``mean`` (3,) and ``cov`` (3, 3), world frame), its health, and what the step
            did (seeded, re-spread, re-seeded, injected, resampled). The estimate is
            always finite: an unusable cloud is re-seeded first (see the module docstring
            and ``StepResult.reseeded``).
        """
        return step_batch([self], [odometry], [readings], [detections])[0]

    # ------------------------------------------------------------------ parts
    def _track_unexplained(
        self,
        index: IntArray,
        explained: BoolArray,
        reading: IntArray | None,
        min_landmarks: int = 1,
    ) -> bool:
        """Count, per landmark, the consecutive frames in which its reading went
        unexplained; True if ``min_landmarks`` of them have reached ``reset_after_frames``
        (a landmark the cloud keeps failing to explain is evidence, where one clutter
        reading is not; with :mod:`.agreement`, evidence about that landmark first).

        With ambiguous readings a reading counts as explained if any of its hypotheses is,
        under the key of its first row."""
        if explained.all():  # (the usual frame: every streak ends)
            self._unexplained = {}
            return False
        if reading is None:
            keys, ok = index, explained
        else:
            order = np.argsort(reading, kind="stable")
            r = reading[order]
            first = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
            keys = index[order][first]
            ok = np.logical_or.reduceat(explained[order], first)
        streaks = self._unexplained
        fresh = {}
        for key, good in zip(keys.tolist(), ok.tolist(), strict=True):
            if not good:
                fresh[key] = streaks.get(key, 0) + 1
        self._unexplained = fresh
        due = sum(v >= self.config.reset_after_frames for v in fresh.values())
        return due >= max(min_landmarks, 1)

    def _contradicts(self, k: int, n_inject: int) -> bool:
        """Whether the cloud contradicts beacon k's detection enough to re-spread."""
        limit = self.config.respread_max_inside
        if limit is None:
            return True
        if n_inject > 0:
            return False
        assert self.poses is not None
        inside = np.hypot(*(self.poses[:, :2] - self.beacons.xy[k]).T) <= self.beacons.radius[k]
        return float(np.exp(self.log_w)[inside].sum()) <= limit

    def _respread(self, k: int, fraction: float = 1.0) -> None:
        """Re-draw ``fraction`` of the particles uniformly in beacon k's scope, headings from
        the old set; the others are resampled from the old set (all of them re-drawn at 1.0,
        the paper's rule)."""
        assert self.poses is not None
        n = self.config.n_particles
        w = np.exp(self.log_w)
        m = n if fraction >= 1.0 else max(1, round(fraction * n))
        idx = systematic_resample(w, n, self.rng)
        heading_idx = idx[self.rng.permutation(n)[:m]]
        drawn = self._in_beacon_disc(k, m, headings=self.poses[heading_idx, 2])
        kept = self.poses[idx[: n - m]] if m < n else np.zeros((0, 3))
        self.poses = as_particles(np.concatenate([kept, drawn]))
        self.log_w = np.full(n, -np.log(n))

    def _ambiguous_log_likelihood(
        self,
        poses: FloatArray,
        lm_xy: FloatArray,
        z: FloatArray,
        reading: IntArray,
        cos_sin: tuple[FloatArray, FloatArray] | None,
    ) -> tuple[FloatArray, int]:
        """Joint log-likelihood (N,) of readings whose rows are grouped by ``reading``
        (see :class:`LandmarkReadings`), and how many readings there are."""
        return mixture_log_likelihood(poses, lm_xy, z, reading, self.config.sensor, cos_sin=cos_sin)

    def _injection_poses(
        self,
        n: int,
        lm_xy: FloatArray,
        z: FloatArray,
        detections: BeaconReadings,
        *,
        reading: IntArray | None = None,
    ) -> FloatArray:
        """Poses for recovery: from the readings (sensor resetting) when there are any,
        else uniform in a detected beacon's scope, else uniform over the room. ``reading``
        groups ambiguous readings' rows (see :class:`LandmarkReadings`)."""
        cfg = self.config
        if cfg.sensor_resetting and z.shape[0] > 0:
            region = self._region

            n_readings = z.shape[0] if reading is None else np.unique(reading).size

            def cues(candidates: FloatArray) -> FloatArray:
                extra = (
                    np.zeros(candidates.shape[0])
                    if region is None
                    else np.where(in_room(candidates[:, :2], region[0]), 0.0, -np.inf)
                )
                if cfg.beacon_likelihood and len(self.beacons) > 0:
                    # beacon_log_likelihood is exact up to a constant over the positions
                    # it is given; evaluated beside the cloud's own positions and made
                    # relative to the best of them, a candidate's cue says how much worse
                    # the beacons find it than the poses the filter holds now (about 0
                    # where it is as good), which is what min_support compares
                    assert self.poses is not None
                    ref = self.poses[:: max(1, self.poses.shape[0] // 256), :2]
                    m = candidates.shape[0]
                    ll = beacon_log_likelihood(
                        np.concatenate([candidates[:, :2], ref]),
                        self.beacons,
                        detections.detected,
                        detections.rssi,
                        ir=cfg.ir,
                        radio=cfg.radio,
                    )
                    extra = extra + (ll[:m] - ll[m:].max())
                return extra

            sensor = cfg.sensor if cfg.reset_blur is None else cfg.sensor.blurred(*cfg.reset_blur)
            return sample_poses_from_readings(
                lm_xy,
                z,
                sensor,
                n,
                self.rng,
                extra_log_weight=cues,
                reading=reading,
                # one reading fits a circle of poses and cannot overrule a detection;
                # two or more that agree on a pose can (a false detection)
                min_support=cfg.injection_min_support if n_readings < 2 else 0.0,
            )
        return self._seed(detections, n)[0]

    def _estimate(
        self, cos_sin: tuple[FloatArray, FloatArray] | None, w: FloatArray | None
    ) -> PoseEstimate:
        """Estimate of the current set; ``w`` its normalized weights (None: uniform)."""
        assert self.poses is not None
        if w is None:
            n = self.log_w.shape[0]
            w = np.full(n, 1.0 / n)
        return self._report(estimate_weighted(self.poses, w, cos_sin=cos_sin))

    def _report(self, est: PoseEstimate) -> PoseEstimate:
        """The pose to report from the current set's estimate ``est``: the mean of its
        densest mode where the strategy asks for it and the cloud is spread, else ``est``;
        it becomes the mode estimate's anchor."""
        assert self.poses is not None
        if not self.config.mode_estimate or est.position_std < 0.3:
            self._anchor = est.mean
            return est
        est = mode_estimate(self.poses, self.log_w, full=est, anchor=self._anchor)
        self._anchor = est.mean
        return est
