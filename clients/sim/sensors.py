"""Noisy sensors of the simulated robot: odometry, landmark range-bearing sensor, beacons.

Every function takes the true poses, shape (n_steps, 3) in the world frame, and its own
``numpy.random.Generator``. Random numbers are drawn for every candidate reading whatever the
fault rates, so changing a rate changes which readings are affected, not the noise of others.
"""

from __future__ import annotations

import math

import numpy as np

from clients.sim.config import SimConfig
from clients.sim.geometry import FloatArray
from server.protocol.angles import wrap_angle
from server.protocol.scenario import BeaconDetections, Beacons, Observations
from server.protocol.types import IntArray

CHUNK_STEPS = 2048
"""Landmark readings are computed for this many steps at a time (bounded memory)."""

MIN_RADIO_DISTANCE = 0.1
"""Distances below this (m) are clamped in the path-loss model."""


def noisy_odometry(
    increments: FloatArray, config: SimConfig, rng: np.random.Generator
) -> FloatArray:
    """Reported odometry: true increments plus N(0, sigma_xy) on dx, dy and N(0, sigma_theta)
    on dtheta (wrapped). ``increments``: shape (n, 3) robot frame. Row 0 stays zeros."""
    n = len(increments)
    noise = rng.standard_normal((n, 3))
    sigma = np.array([config.sigma_xy, config.sigma_xy, math.radians(config.sigma_theta_deg)])
    out = increments + noise * sigma
    out[:, 2] = wrap_angle(out[:, 2])
    out[0] = 0.0
    return out


def landmark_readings(
    poses: FloatArray,
    landmark_ids: IntArray,
    landmark_xy: FloatArray,
    config: SimConfig,
    rng: np.random.Generator,
) -> Observations:
    """Range-bearing readings of the landmarks, sorted by step then landmark order.

    A landmark is visible from pose k iff ``min_range <= r <= max_range`` and
    ``|b| <= fov/2`` for its true planar range r and bearing b (robot frame, from +x of the
    robot, counter-clockwise). Each visible one is dropped with probability ``dropout_rate``;
    otherwise it is reported as (r + N(0, sigma_range), wrap(b + N(0, sigma_bearing))), range
    clipped at 0, or with probability ``outlier_rate`` as a uniform range in
    [min_range, max_range] and a uniform bearing in [-fov/2, fov/2], under the same id.
    ``landmark_ids``: (L,); ``landmark_xy``: (L, 2) world frame.
    """
    half_fov = math.radians(config.fov_deg) / 2.0
    sigma_bearing = math.radians(config.sigma_bearing_deg)
    steps: list[IntArray] = []
    ids: list[IntArray] = []
    ranges: list[FloatArray] = []
    bearings: list[FloatArray] = []
    lx = landmark_xy[:, 0][None, :]
    ly = landmark_xy[:, 1][None, :]
    for start in range(0, len(poses), CHUNK_STEPS):
        chunk = poses[start : start + CHUNK_STEPS]
        gx = lx - chunk[:, 0:1]
        gy = ly - chunk[:, 1:2]
        true_range = np.hypot(gx, gy)
        true_bearing = wrap_angle(np.arctan2(gy, gx) - chunk[:, 2:3])
        visible = (
            (true_range >= config.min_range)
            & (true_range <= config.max_range)
            & (np.abs(true_bearing) <= half_fov)
        )
        row, col = np.nonzero(visible)
        m = len(row)
        u_drop = rng.random(m)
        u_outlier = rng.random(m)
        noise = rng.standard_normal((m, 2))
        fake_range = rng.uniform(config.min_range, config.max_range, m)
        fake_bearing = rng.uniform(-half_fov, half_fov, m)
        r = np.maximum(true_range[row, col] + config.sigma_range * noise[:, 0], 0.0)
        b = wrap_angle(true_bearing[row, col] + sigma_bearing * noise[:, 1])
        outlier = u_outlier < config.outlier_rate
        r = np.where(outlier, fake_range, r)
        b = np.where(outlier, fake_bearing, b)
        keep = u_drop >= config.dropout_rate
        steps.append((row[keep] + start).astype(np.int64))
        ids.append(landmark_ids[col[keep]].astype(np.int64))
        ranges.append(r[keep])
        bearings.append(b[keep])
    return Observations(
        step=np.concatenate(steps) if steps else np.zeros(0, dtype=np.int64),
        landmark_id=np.concatenate(ids) if ids else np.zeros(0, dtype=np.int64),
        range=np.concatenate(ranges) if ranges else np.zeros(0),
        bearing=np.concatenate(bearings) if bearings else np.zeros(0),
    )


def beacon_detections(
    poses: FloatArray, beacons: Beacons, config: SimConfig, rng: np.random.Generator
) -> BeaconDetections:
    """Beacon detections at every pose, sorted by step then beacon order.

    With d the true planar distance to a beacon of radius R: an IR beacon is detected with
    probability 1 - ``miss_rate`` if d <= R, else with probability ``false_rate`` (rssi NaN).
    A radio beacon reports RSSI = tx_power_dbm - 10 n log10(max(d, 0.1)) + N(0, sigma_db) and
    is detected iff RSSI >= tx_power_dbm - 10 n log10(R) (rssi recorded).
    """
    n, b = len(poses), len(beacons.ids)
    gx = beacons.xy[:, 0][None, :] - poses[:, 0:1]
    gy = beacons.xy[:, 1][None, :] - poses[:, 1:2]
    distance = np.hypot(gx, gy)  # (n, B)
    u = rng.random((n, b))
    noise = rng.standard_normal((n, b))
    radio = np.array([kind == "radio" for kind in beacons.kind], dtype=bool)[None, :]
    in_scope = distance <= beacons.radius[None, :]
    ir_detected = np.where(in_scope, u >= config.miss_rate, u < config.false_rate)
    ten_n = 10.0 * config.path_loss_exponent
    rssi = (
        config.tx_power_dbm
        - ten_n * np.log10(np.maximum(distance, MIN_RADIO_DISTANCE))
        + config.sigma_db * noise
    )
    threshold = config.tx_power_dbm - ten_n * np.log10(beacons.radius)[None, :]
    radio_detected = rssi >= threshold
    detected = np.where(radio, radio_detected, ir_detected)
    row, col = np.nonzero(detected)
    return BeaconDetections(
        step=row.astype(np.int64),
        beacon_id=tuple(beacons.ids[i] for i in col.tolist()),
        rssi=np.where(radio[0, col], rssi[row, col], np.nan),
    )
