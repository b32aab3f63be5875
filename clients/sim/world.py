"""The simulated world: landmark and beacon layout, and :func:`simulate` (see ``clients.sim``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from clients.sim.config import SimConfig
from clients.sim.geometry import arc_length
from clients.sim.sensors import beacon_detections, landmark_readings, noisy_odometry
from clients.sim.trajectory import drive, first_lap
from server.protocol.scenario import (
    Beacons,
    GroundTruth,
    Landmarks,
    OdometrySpec,
    Scenario,
    SensorSpec,
)

GENERATOR = "beaconloc simulate"
MAX_REJECTIONS = 20_000
"""Consecutive rejected landmark candidates before giving up (room too full)."""


def landmark_layout(config: SimConfig) -> Landmarks:
    """The first ``config.n_landmarks`` landmarks of the ``layout_seed`` sequence.

    The sequence, from ``default_rng(layout_seed)``: candidates (x, y) uniform in the room
    inset by ``landmark_inset``, rejected if closer than ``landmark_min_spacing`` to an
    accepted one; each accepted one then draws z uniform in ``landmark_z_range``. Being
    sequential, a smaller world is a prefix of a larger one. ids 0..N-1; ``xyz``: (N, 3).
    Raises ValueError if the room cannot take that many landmarks.
    """
    rng = np.random.default_rng(config.layout_seed)
    xmin, ymin, xmax, ymax = config.room
    inset = config.landmark_inset
    spacing2 = config.landmark_min_spacing**2
    n = config.n_landmarks
    xyz = np.empty((n, 3), dtype=np.float64)
    count = 0
    rejections = 0
    while count < n:
        x = float(rng.uniform(xmin + inset, xmax - inset))
        y = float(rng.uniform(ymin + inset, ymax - inset))
        if count:
            d2 = (xyz[:count, 0] - x) ** 2 + (xyz[:count, 1] - y) ** 2
            if float(d2.min()) < spacing2:
                rejections += 1
                if rejections > MAX_REJECTIONS:
                    raise ValueError(
                        f"cannot place {n} landmarks {config.landmark_min_spacing} m apart "
                        f"(placed {count})"
                    )
                continue
        rejections = 0
        z = float(rng.uniform(*config.landmark_z_range))
        xyz[count] = (x, y, z)
        count += 1
    return Landmarks(ids=np.arange(n, dtype=np.int64), xyz=xyz)


def beacon_layout(config: SimConfig) -> Beacons:
    """``n_beacons`` beacons at equal arc-length intervals along the first lap of the nominal
    trajectory, the first at the start position; ids "b0", "b1", ...; radius and kind from
    the config. ``xy``: (B, 2) world frame."""
    b = config.n_beacons
    if b == 0:
        xy = np.zeros((0, 2), dtype=np.float64)
    else:
        lap = first_lap(config)
        s = arc_length(lap)
        at = np.arange(b, dtype=np.float64) * (s[-1] / b)
        xy = np.column_stack([np.interp(at, s, lap[:, 0]), np.interp(at, s, lap[:, 1])])
    return Beacons(
        ids=tuple(f"b{i}" for i in range(b)),
        xy=xy,
        radius=np.full(b, config.beacon_radius, dtype=np.float64),
        kind=(config.beacon_kind,) * b,
    )


def sensor_spec(config: SimConfig) -> SensorSpec:
    """The landmark sensor a scenario of ``config`` declares."""
    return SensorSpec(
        max_range=config.max_range,
        min_range=config.min_range,
        fov_deg=config.fov_deg,
        sigma_range=config.sigma_range,
        sigma_bearing_deg=config.sigma_bearing_deg,
    )


def odometry_spec(config: SimConfig) -> OdometrySpec:
    """The per-step odometry noise a scenario of ``config`` declares."""
    return OdometrySpec(sigma_xy=config.sigma_xy, sigma_theta_deg=config.sigma_theta_deg)


def scenario_meta(config: SimConfig, seed: int) -> dict[str, Any]:
    """The extra ``scenario.json`` keys describing how the scenario was generated."""
    return {
        "layout": "paper" if config.is_paper_layout else "custom",
        "seed": seed,
        "layout_seed": config.layout_seed,
        "kidnap_steps": list(config.kidnap_steps),
        "beacon_model": {
            "ir": {"miss_rate": config.miss_rate, "false_rate": config.false_rate},
            "radio": {
                "tx_power_dbm": config.tx_power_dbm,
                "path_loss_exponent": config.path_loss_exponent,
                "sigma_db": config.sigma_db,
                "threshold_dbm": config.radio_threshold_dbm,
            },
        },
        "sensor_faults": {
            "outlier_rate": config.outlier_rate,
            "dropout_rate": config.dropout_rate,
        },
        "generator": GENERATOR,
    }


def simulate(config: SimConfig, seed: int) -> Scenario:
    """Simulate ``config.n_steps`` steps of the robot in the world of ``config``.

    Deterministic in (config, seed). The layout (landmarks, beacons, nominal trajectory)
    depends on ``config`` only; ``seed`` (>= 0) drives the noise through independent streams
    spawned from ``SeedSequence(seed)``: kidnap poses, odometry, landmark sensor, beacons.
    Readings and detections are taken at every pose 0..n_steps-1.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    kidnap_rng, odometry_rng, sensor_rng, beacon_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)
    )
    xmin, ymin, xmax, ymax = (float(v) for v in config.room)
    landmarks = landmark_layout(config)
    beacons = beacon_layout(config)
    poses, increments = drive(config, kidnap_rng)
    return Scenario(
        dt=config.dt,
        n_steps=config.n_steps,
        room=(xmin, ymin, xmax, ymax),
        sensor=sensor_spec(config),
        odometry_noise=odometry_spec(config),
        landmarks=landmarks,
        beacons=beacons,
        odometry=noisy_odometry(increments, config, odometry_rng),
        observations=landmark_readings(
            poses, landmarks.ids, landmarks.xyz[:, :2], config, sensor_rng
        ),
        detections=beacon_detections(poses, beacons, config, beacon_rng),
        groundtruth=GroundTruth(
            t=np.arange(config.n_steps, dtype=np.float64) * config.dt, poses=poses
        ),
        meta=scenario_meta(config, seed),
    )


__all__ = [
    "beacon_layout",
    "landmark_layout",
    "odometry_spec",
    "scenario_meta",
    "sensor_spec",
    "simulate",
]
