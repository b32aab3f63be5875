"""Recovery over a :class:`~.filter_state.FilterState`: whether the cloud explains a
frame (and so whether it is surprised, and trusted), how many particles to replace
(augmented MCL and sensor resetting, :mod:`.recovery`), and where the replacements come
from.

Reads the state's config, maps and cloud; writes its ``unexplained`` and surprise
streaks, its trust, its smoothed fit and its ``mcl`` averages. Every draw uses the
state's ``rng``.
"""

from __future__ import annotations

import numpy as np

from .beacon_model import beacon_log_likelihood
from .beacon_strategy import seed
from .filter_state import Cloud, FilterState
from .localizer_io import BeaconReadings
from .particles import in_room
from .recovery import sample_poses_from_readings
from .types import BoolArray, FloatArray, IntArray


def track_unexplained(
    state: FilterState,
    index: IntArray,
    explained: BoolArray,
    reading: IntArray | None,
    min_landmarks: int = 1,
) -> bool:
    """Count, per landmark, the consecutive frames in which its reading went unexplained;
    True if ``min_landmarks`` of them have reached ``reset_after_frames`` (a landmark the
    cloud keeps failing to explain is evidence, where one clutter reading is not; with
    :mod:`.agreement`, evidence about that landmark first).

    Args:
        index: (K,) the map rows read; explained: (K,) whether the cloud explains each;
        reading: (K,) or None, the rows of ambiguous readings (a reading counts as
            explained if any of its hypotheses is, under the key of its first row).
    """
    if explained.all():  # (the usual frame: every streak ends)
        state.unexplained = {}
        return False
    if reading is None:
        keys, ok = index, explained
    else:
        order = np.argsort(reading, kind="stable")
        r = reading[order]
        first = np.flatnonzero(np.r_[True, r[1:] != r[:-1]])
        keys = index[order][first]
        ok = np.logical_or.reduceat(explained[order], first)
    streaks = state.unexplained
    fresh = {}
    for key, good in zip(keys.tolist(), ok.tolist(), strict=True):
        if not good:
            fresh[key] = streaks.get(key, 0) + 1
    state.unexplained = fresh
    due = sum(v >= state.config.reset_after_frames for v in fresh.values())
    return due >= max(min_landmarks, 1)


def frame_explained(
    state: FilterState,
    index: IntArray,
    tight: BoolArray,
    either: BoolArray,
    reading: IntArray | None,
    *,
    n_readings: int,
) -> bool:
    """Whether the cloud explains a frame of ``n_readings`` readings: at least half of them
    explained (``either`` (K,): by its best particle or by its Gaussian) and no landmark
    unexplained ``reset_after_frames`` frames in a row (:func:`track_unexplained`; with
    agreement tallies and a trusted cloud, ``reset_min_landmarks`` landmarks). Updates
    the state's streaks and its trust, which a particle that explains the frame
    (``tight`` (K,): by the best particle) earns.

    Args:
        index: (K,) the map rows read; reading: (K,) or None, the rows of ambiguous
            readings (a row is one hypothesis: counted per reading).
    """
    # (with ambiguous readings a row is one hypothesis: count per reading)
    n_either = min(int(either.sum()), n_readings)
    explained = 2 * n_either >= n_readings
    trusted = state.trusted
    # trust is earned by a particle that explains the frame, not by a belief
    # so wide that it explains anything
    state.trusted = state.trusted or 2 * min(int(tight.sum()), n_readings) >= n_readings
    ag = state.agreement
    # (readings of look-alike landmarks pin no pose down: beside them, one
    # landmark that the cloud cannot explain is the cue that tells the twins apart)
    alike = reading is not None
    min_landmarks = 1 if ag is None or not trusted or alike else ag.config.reset_min_landmarks
    persistent = track_unexplained(state, index, either, reading, min_landmarks)
    return explained and not persistent


def note_fit(state: FilterState, fit: float, *, surprising: bool) -> None:
    """Count a frame's per-reading ``fit`` into the smoothed fit (health) and a
    ``surprising`` frame into the surprise streak (a non-surprising one ends it)."""
    state.fit_ema = fit if state.fit_ema is None else 0.7 * state.fit_ema + 0.3 * fit
    state.surprise_streak = state.surprise_streak + 1 if surprising else 0


def injection_count(state: FilterState, fit: float | None) -> int:
    """How many particles to replace on a step whose readings fit ``fit`` (None without
    readings: none): augmented MCL's fraction and sensor resetting's, for a trusted cloud
    only once it has been surprised ``reset_after_frames`` times in a row."""
    cfg = state.config
    inject_fraction = 0.0
    if fit is not None:
        if cfg.augmented_mcl:
            inject_fraction = state.mcl.update(fit)
        if cfg.sensor_resetting and fit < cfg.reset_fit_threshold:
            srl = cfg.max_reset_fraction * (1.0 - fit / cfg.reset_fit_threshold)
            inject_fraction = max(inject_fraction, srl)
    if state.trusted and state.surprise_streak < cfg.reset_after_frames:
        # a cloud that has explained readings before is kept until the readings have
        # contradicted it for a while (a fresh cloud has nothing to keep)
        inject_fraction = 0.0
    return round(min(inject_fraction, cfg.max_reset_fraction) * cfg.n_particles)


def injection_poses(
    state: FilterState,
    cloud: Cloud,
    n: int,
    lm_xy: FloatArray,
    z: FloatArray,
    detections: BeaconReadings,
    *,
    reading: IntArray | None = None,
) -> FloatArray:
    """Poses (M, 3), M <= n, for recovery: from the readings (sensor resetting) when there
    are any, else uniform in a detected beacon's scope, else uniform over the room.

    Args:
        lm_xy: (K, 2) the landmarks read, world frame; z: (K, 2) the readings (range m,
            bearing rad, robot frame); reading: (K,) or None, the rows of ambiguous
            readings (see :class:`~.localizer_io.LandmarkReadings`). Sensor resetting from
            one reading that the detected beacons contradict draws nothing (M = 0).
    """
    cfg = state.config
    if cfg.sensor_resetting and z.shape[0] > 0:
        region = state.seeding.region
        beacons = state.beacons

        n_readings = z.shape[0] if reading is None else np.unique(reading).size

        def cues(candidates: FloatArray) -> FloatArray:
            extra = (
                np.zeros(candidates.shape[0])
                if region is None
                else np.where(in_room(candidates[:, :2], region[0]), 0.0, -np.inf)
            )
            if cfg.beacon_likelihood and len(beacons) > 0:
                # beacon_log_likelihood is exact up to a constant over the positions
                # it is given; evaluated beside the cloud's own positions and made
                # relative to the best of them, a candidate's cue says how much worse
                # the beacons find it than the poses the filter holds now (about 0
                # where it is as good), which is what min_support compares
                ref = cloud.poses[:: max(1, cloud.poses.shape[0] // 256), :2]
                m = candidates.shape[0]
                ll = beacon_log_likelihood(
                    np.concatenate([candidates[:, :2], ref]),
                    beacons,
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
            state.rng,
            extra_log_weight=cues,
            reading=reading,
            # one reading fits a circle of poses and cannot overrule a detection;
            # two or more that agree on a pose can (a false detection)
            min_support=cfg.injection_min_support if n_readings < 2 else 0.0,
        )
    return seed(state, detections, n)[0]
