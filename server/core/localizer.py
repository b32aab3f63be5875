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
:mod:`.modes` (the mode estimate).
"""

from __future__ import annotations

import numpy as np

from .beacon_model import beacon_log_likelihood
from .health import Health, classify_health
from .kld import kld_resample
from .landmark_model import log_likelihood, mixture_log_likelihood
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
from .motion import sample_motion_model
from .particles import (
    PoseEstimate,
    as_particles,
    estimate_weighted,
    gather,
    in_room,
)
from .recovery import (
    explained_by_gaussian,
    explained_by_pose,
    observation_fit,
    sample_poses_from_readings,
)
from .resampling import normalize_log_weights, systematic_resample
from .se2 import compose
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
        one. Returns whether the increment was applied.
        """
        if self.poses is None or not np.isfinite(odometry).all():
            return False
        self.poses = sample_motion_model(
            self.poses, odometry, self.config.odometry, self.rng, cos_sin=self._cos_sin
        )
        self._cos_sin = None
        if self._anchor is not None:
            self._anchor = compose(self._anchor, odometry)
        return True

    def step(
        self,
        odometry: FloatArray | None,
        readings: LandmarkReadings,
        detections: BeaconReadings,
    ) -> StepResult:
        """Predict, weight, recover, resample: one time step of the filter.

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
        cfg = self.config
        initialized = None
        reseeded = None
        if detections.detected.any():
            k = self._detected_beacon(detections, near=None)
            if k >= 0:
                self._last_beacon = self.beacons.ids[k]
        if self.poses is None:
            initialized = self._initialize(detections)
        else:
            if odometry is not None:
                self.predict(odometry)
            reseeded = self.unusable()
            if reseeded is not None:
                initialized = self._initialize(detections)
        poses = self.poses
        assert poses is not None
        n = poses.shape[0]
        cos_sin: tuple[FloatArray, FloatArray] | None = (np.cos(poses[:, 2]), np.sin(poses[:, 2]))

        # --- weight (Table 1, step 2)
        keep = (readings.index >= 0) & np.isfinite(readings.z).all(axis=1)
        index, z = readings.index[keep], readings.z[keep]
        reading = None if readings.reading is None else readings.reading[keep]
        lm_xy = self.landmarks.xy[index]
        ll = np.zeros(n)
        fit = None
        explained = True
        if z.shape[0] > 0:
            if reading is None:
                ll = log_likelihood(poses, lm_xy, z, cfg.sensor, cos_sin=cos_sin)
                n_readings = z.shape[0]
            else:
                ll, n_readings = self._ambiguous_log_likelihood(poses, lm_xy, z, reading, cos_sin)
            fit = observation_fit(
                ll, n_readings, cfg.sensor, measured_range=z[:, 0], reading=reading
            )
            self._fit_ema = fit if self._fit_ema is None else 0.7 * self._fit_ema + 0.3 * fit
            if cfg.reset_after_frames > 1 or cfg.respread_yields_to_landmarks:
                tight = explained_by_pose(poses[int(np.argmax(ll))], lm_xy, z, cfg.sensor)
                either = tight
                if (
                    not tight.all()
                ):  # the cloud's Gaussian may explain what its best particle does not
                    prior = estimate_weighted(poses, np.exp(self.log_w), cos_sin=cos_sin)
                    either = tight.copy()
                    either[~tight] = explained_by_gaussian(
                        prior.mean, prior.cov, lm_xy[~tight], z[~tight], cfg.sensor
                    )
                # (with ambiguous readings a row is one hypothesis: count per reading)
                n_either = min(int(either.sum()), n_readings)
                explained = 2 * n_either >= n_readings
                # trust is earned by a particle that explains the frame, not by a belief
                # so wide that it explains anything
                self._trusted = self._trusted or 2 * min(int(tight.sum()), n_readings) >= n_readings
                persistent = self._track_unexplained(index, either, reading)
                explained = explained and not persistent
            self._surprise_streak = 0 if explained else self._surprise_streak + 1
        detected_any = bool(detections.detected.any())
        if cfg.beacon_likelihood and len(self.beacons) > 0:
            ll = ll + beacon_log_likelihood(
                poses[:, :2],
                self.beacons,
                detections.detected,
                detections.rssi,
                ir=cfg.ir,
                radio=cfg.radio,
            )
        if cfg.temper_ess_fraction is not None and fit is not None:
            ll = ll * tempering(self.log_w, ll, cfg.temper_ess_fraction)
        log_w = self.log_w + ll
        if np.isfinite(log_w.max()):
            self.log_w = normalize_log_weights(log_w)
        else:  # a NaN or +inf weight, or every particle ruled out: start over
            reseeded = reseeded or "non-finite or all-zero weights"
            initialized = self._initialize(detections)
            assert self.poses is not None
            poses, n, cos_sin, fit = self.poses, self.poses.shape[0], None, None

        # --- recovery: how many particles to replace
        inject_fraction = 0.0
        if fit is not None:
            if cfg.augmented_mcl:
                inject_fraction = self._mcl.update(fit)
            if cfg.sensor_resetting and fit < cfg.reset_fit_threshold:
                srl = cfg.max_reset_fraction * (1.0 - fit / cfg.reset_fit_threshold)
                inject_fraction = max(inject_fraction, srl)
        if self._trusted and self._surprise_streak < cfg.reset_after_frames:
            # a cloud that has explained readings before is kept until the readings have
            # contradicted it for a while (a fresh cloud has nothing to keep)
            inject_fraction = 0.0
        n_target = cfg.n_particles
        n_inject = round(min(inject_fraction, cfg.max_reset_fraction) * n_target)

        # --- resample (Table 1, second loop), with injection where asked
        resampled = False
        w = np.exp(self.log_w)
        ess = 1.0 / float(np.dot(w, w))
        if n_inject > 0:  # fewer (none) when the readings contradict the beacons
            new = self._injection_poses(n_inject, lm_xy, z, detections, reading=reading)
            n_inject = new.shape[0]
        if n_inject > 0:
            keep_idx = systematic_resample(w, n_target - n_inject, self.rng)
            self.poses = as_particles(np.concatenate([poses[keep_idx], new]))
            self.log_w = np.full(n_target, -np.log(n_target))
            cos_sin = None
            resampled = True
        elif ess < cfg.resample_ess_fraction * n:
            if cfg.kld is not None:
                idx = kld_resample(poses, w, n_target, cfg.kld, self.rng)
            else:
                idx = systematic_resample(w, n_target, self.rng)
            self.poses = gather(poses, idx)
            self.log_w = np.full(idx.shape[0], -np.log(idx.shape[0]))
            assert cos_sin is not None
            cos_sin = (cos_sin[0][idx], cos_sin[1][idx])
            resampled = True

        est = self._estimate(cos_sin, None if resampled else w)
        if not _finite_estimate(est):  # a last guard: never report a non-finite pose
            reseeded = reseeded or "non-finite estimate"
            initialized = self._initialize(detections)
            cos_sin = None
            est = self._estimate(None, None)
        self._cos_sin = cos_sin
        # --- (b) consistency control
        respread = None
        wants_respread = False
        k = -1
        if cfg.beacon_respread and detected_any and reseeded is None:
            k = self._detected_beacon(detections, near=est.mean)
            wants_respread = (
                est.position_std > cfg.respread_threshold * float(self.beacons.radius[k])
                and self._contradicts(k, n_inject)
                and not (cfg.respread_yields_to_landmarks and fit is not None and explained)
            )
        self._respread_streak = self._respread_streak + 1 if wants_respread else 0
        if wants_respread and self._respread_streak >= cfg.respread_after:
            self._respread(k, cfg.respread_fraction)
            self._cos_sin = None
            self._respread_streak = 0
            respread = self.beacons.ids[k]

        health = (
            Health.LOST
            if reseeded is not None
            else classify_health(
                position_std=est.position_std,
                fit=self._fit_ema,
                ess_fraction=est.ess / max(self.log_w.shape[0], 1),
                config=cfg.health,
            )
        )
        if self._surprise_streak >= max(cfg.reset_after_frames, 1):
            health = Health.LOST  # the readings have contradicted the cloud for a while
        elif not explained and health is Health.TRACKING:
            health = Health.UNCERTAIN
        return StepResult(
            estimate=est,
            health=health,
            n_particles=int(self.log_w.shape[0]),
            fit=fit,
            initialized=initialized,
            respread=respread,
            reseeded=reseeded,
            injected=n_inject,
            resampled=resampled,
        )

    # ------------------------------------------------------------------ parts
    def _track_unexplained(
        self, index: IntArray, explained: BoolArray, reading: IntArray | None
    ) -> bool:
        """Count, per landmark, the consecutive frames in which its reading went
        unexplained; True if one has reached ``reset_after_frames`` (a landmark the cloud
        keeps failing to explain is evidence, where one clutter reading is not).

        With ambiguous readings a reading counts as explained if any of its hypotheses is,
        under the key of its first row."""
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
        return any(v >= self.config.reset_after_frames for v in fresh.values())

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

            return sample_poses_from_readings(
                lm_xy,
                z,
                cfg.sensor,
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
        est = estimate_weighted(self.poses, w, cos_sin=cos_sin)
        if not self.config.mode_estimate or est.position_std < 0.3:
            self._anchor = est.mean
            return est
        est = mode_estimate(self.poses, self.log_w, full=est, anchor=self._anchor)
        self._anchor = est.mean
        return est


def tempering(log_w: FloatArray, ll: FloatArray, ess_fraction: float) -> float:
    """The largest β in (0, 1] with ESS(log_w + β ll) >= ``ess_fraction`` × N, to 1/64 in
    log2 β (β = 1 when the full likelihood keeps the ESS there). Non-finite weights give
    1: the caller's own guard handles them."""
    n = log_w.shape[0]
    target = ess_fraction * n

    def ess(beta: float) -> float:
        lw = log_w + beta * ll
        lw = lw - lw.max()
        w = np.exp(lw)
        return float(w.sum() ** 2 / np.dot(w, w))

    if n == 0 or not (np.isfinite(ll).all() and np.isfinite(log_w).all()) or ess(1.0) >= target:
        return 1.0
    lo, hi = -20.0, 0.0  # log2 β: the ESS at β = 2^-20 is that of the prior, about N
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        if ess(2.0**mid) >= target:
            lo = mid
        else:
            hi = mid
    return float(2.0**lo)


def _finite_estimate(est: PoseEstimate) -> bool:
    return bool(
        np.isfinite(est.mean).all()
        and np.isfinite(est.cov).all()
        and np.isfinite(est.position_std)
        and np.isfinite(est.heading_std)
    )
