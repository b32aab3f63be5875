"""Calibration of the reported belief.

The joint gate (:func:`~server.core.recovery.jointly_explained_by_gaussian`): readings that
a wide belief explains one by one, each by a different shift of the pose, are not explained
together; readings drawn from the belief are, at the gate's rate. The odometry's inflation
(``LocalizerConfig.odometry_inflation``): the particles move with the covariance it scales.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from server.core.landmark_model import RangeBearingSensor, measure
from server.core.localizer import Localizer, config_for_strategy
from server.core.localizer_io import BeaconReadings, LandmarkReadings
from server.core.maps import BeaconMap, LandmarkMap
from server.core.recovery import explained_by_gaussian, jointly_explained_by_gaussian
from server.core.se2 import wrap_angle

SENSOR = RangeBearingSensor(sigma_range=0.008, sigma_bearing=float(np.deg2rad(1.0)))
LANDMARKS = np.array([[6.0, 1.0], [5.0, -2.0], [7.0, 3.0], [4.0, 4.0], [8.0, -1.0]])


def _wide_cov(std_m: float, std_deg: float) -> np.ndarray:
    return np.diag([std_m**2, std_m**2, float(np.deg2rad(std_deg)) ** 2])


def test_readings_each_explained_by_a_wide_belief_are_not_explained_together() -> None:
    truth = np.array([0.0, 0.0, 0.3])
    z = measure(truth, LANDMARKS)
    # a belief 3 m off along x, a metre wide and 20 degrees in heading (a stretch
    # without landmarks): every reading alone is within its gate...
    mean = np.array([-3.0, 0.0, 0.3])
    cov = _wide_cov(1.0, 20.0)
    assert explained_by_gaussian(mean, cov, LANDMARKS, z, SENSOR).all()
    # ...but no one pose of it explains them all
    assert not jointly_explained_by_gaussian(mean, cov, LANDMARKS, z, SENSOR)
    # the same belief about the truth does
    assert jointly_explained_by_gaussian(truth, cov, LANDMARKS, z, SENSOR)
    # one reading alone is the per-reading gate (χ²(2) at 0.999 is explained_by_*'s gate)
    for k in range(LANDMARKS.shape[0]):
        one = slice(k, k + 1)
        assert jointly_explained_by_gaussian(mean, cov, LANDMARKS[one], z[one], SENSOR) == bool(
            explained_by_gaussian(mean, cov, LANDMARKS[one], z[one], SENSOR)[0]
        )


def test_readings_drawn_from_the_belief_pass_the_joint_gate_at_its_rate() -> None:
    rng = np.random.default_rng(7)
    mean = np.array([0.0, 0.0, 0.3])
    cov = _wide_cov(0.05, 1.0)  # small enough for the linearization to hold
    chol = np.linalg.cholesky(cov)
    n, passed = 4000, 0
    for _ in range(n):
        pose = mean + chol @ rng.standard_normal(3)
        z = measure(pose, LANDMARKS)
        z[:, 0] += SENSOR.sigma_range * rng.standard_normal(z.shape[0])
        z[:, 1] = wrap_angle(z[:, 1] + SENSOR.sigma_bearing * rng.standard_normal(z.shape[0]))
        passed += jointly_explained_by_gaussian(mean, cov, LANDMARKS, z, SENSOR, mass=0.99)
    # 99 % nominal; binomial sd over 4000 draws is 0.16 %: allow 0.6 % either way
    assert 0.984 <= passed / n <= 0.996, passed / n


def test_a_collapsed_heading_is_still_a_gaussian() -> None:
    """A cloud whose heading variance is 0 (every particle copied from one) still gets an
    answer, not a singular matrix."""
    truth = np.array([1.0, 0.5, -0.2])
    z = measure(truth, LANDMARKS)
    cov = np.diag([0.01, 0.01, 0.0])
    assert jointly_explained_by_gaussian(truth, cov, LANDMARKS, z, SENSOR)
    assert not jointly_explained_by_gaussian(
        truth + np.array([1.0, 0.0, 0.0]), cov, LANDMARKS, z, SENSOR
    )


# -- the odometry's inflation ---------------------------------------------------------------


def _dead_reckoned_spread(inflation: float, seed: int) -> np.ndarray:
    """Per-axis std (x, y, θ) of 4000 particles started at one pose and moved 100 steps of
    (0.04 m, 0, 0.01 rad) with no readings."""
    cfg = replace(config_for_strategy("none", 4000), odometry_inflation=inflation)
    loc = Localizer(
        cfg,
        landmarks=LandmarkMap.from_arrays(np.zeros(0, dtype=np.int64), np.zeros((0, 2))),
        beacons=BeaconMap.empty(),
        room=(-100.0, -100.0, 100.0, 100.0),
        rng=np.random.default_rng(seed),
    )
    loc.reset(np.zeros((4000, 3)))
    u = np.array([0.04, 0.0, 0.01])
    for _ in range(100):
        loc.step(u, LandmarkReadings.empty(), BeaconReadings.none_detected(0))
    poses = loc.poses
    assert poses is not None
    return np.asarray(poses.std(axis=0))


def test_the_odometry_inflation_scales_the_dead_reckoned_spread_by_its_square_root() -> None:
    one = _dead_reckoned_spread(1.0, seed=3)
    two = _dead_reckoned_spread(2.0, seed=4)
    # the heading's spread is a random walk of the sigma: exactly sqrt(2) in expectation;
    # position's is nearly so (the heading's part dominates). 4000 particles: the std of a
    # std estimate is about 1.1 %, the ratio's about 1.6 %; allow 6 %
    ratio = two / one
    assert np.all(np.abs(ratio / np.sqrt(2.0) - 1.0) < 0.06), ratio


def test_full_moves_its_particles_with_more_spread_than_declared_and_the_paper_does_not() -> None:
    assert config_for_strategy("full", 1000).odometry_inflation > 1.0
    assert config_for_strategy("paper", 1000).odometry_inflation == 1.0
    assert config_for_strategy("none", 1000).odometry_inflation == 1.0
