"""A range sigma that grows with the measured range (``sigma_range_per_m``): the likelihood,
the per-reading fit, the explained-by gates, sensor resetting's range draw, the EKF's R,
and bit-identity with the fixed sigma when the term is 0."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from beaconloc.cli import main
from beaconloc.evaluate import base_config, scaled_config
from server.core.ekf_localizer import EkfConfig, EkfLocalizer
from server.core.ekf_slam import EkfSlam
from server.core.landmark_model import (
    RangeBearingSensor,
    log_likelihood,
    log_likelihood_matrix,
    measure,
    mixture_log_likelihood,
    peak_log_likelihood,
    peak_log_likelihoods,
)
from server.core.localizer import LandmarkReadings
from server.core.maps import LandmarkMap
from server.core.motion import OdometryNoise
from server.core.recovery import (
    explained_by_gaussian,
    explained_by_pose,
    observation_fit,
    reading_candidates,
)
from server.core.se2 import wrap_angle
from server.protocol.scenario import read_scenario

FIXED = RangeBearingSensor(sigma_range=0.10, sigma_bearing=np.deg2rad(2.5))
GROWING = replace(FIXED, sigma_range_per_m=0.05)
TINY = replace(FIXED, sigma_range_per_m=1e-300)
"""hypot(0.10, 1e-300 r) is exactly 0.10: the per-reading code path with the fixed sigma."""


def _scene(seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = rng.uniform(-3.0, 3.0, (400, 3))
    lms = rng.uniform(-6.0, 6.0, (7, 2))
    z = np.column_stack([rng.uniform(0.5, 7.0, 7), rng.uniform(-0.7, 0.7, 7)])
    return poses, lms, z


def test_range_sigmas_is_the_hypot_of_the_two_terms() -> None:
    r = np.array([0.0, 1.0, 2.0, 6.0])
    np.testing.assert_allclose(GROWING.range_sigmas(r), np.hypot(0.10, 0.05 * r))
    assert (FIXED.range_sigmas(r) == 0.10).all()
    cov = GROWING.reading_covariances(r)
    assert cov.shape == (4, 2, 2)
    np.testing.assert_allclose(cov[:, 0, 0], 0.10**2 + (0.05 * r) ** 2)
    assert (cov[:, 1, 1] == GROWING.sigma_bearing**2).all() and (cov[:, 0, 1] == 0).all()


def test_a_far_reading_weighs_less_than_a_near_one_at_the_same_residual() -> None:
    pose = np.array([[0.0, 0.0, 0.0]])
    near, far = np.array([[1.0, 0.0]]), np.array([[6.0, 0.0]])
    residual = 0.2

    def drop(sensor: RangeBearingSensor, lm: np.ndarray) -> float:
        """How much a range residual lowers the log-likelihood (the weight it carries)."""
        r = float(lm[0, 0])
        at = log_likelihood(pose, lm, np.array([[r, 0.0]]), sensor)[0]
        off = log_likelihood(pose, lm, np.array([[r + residual, 0.0]]), sensor)[0]
        return float(at - off)

    assert drop(GROWING, far) < 0.5 * drop(GROWING, near)
    assert drop(FIXED, far) == pytest.approx(drop(FIXED, near), abs=1e-3)
    # and its peak is lower (a wider Gaussian), so the fit must use the reading's own peak
    peaks = peak_log_likelihoods(GROWING, [1.0, 6.0])
    assert peaks[1] < peaks[0] < peak_log_likelihood(GROWING)


def test_the_likelihood_is_the_gaussian_with_the_reading_s_own_sigma() -> None:
    sensor = replace(GROWING, outlier_prob=0.0)
    rng = np.random.default_rng(5)
    lms = rng.uniform(-6, 6, (5, 2))
    truth = np.array([0.2, -0.1, 0.3])
    z = measure(truth, lms) + rng.normal(0, [0.05, 0.01], (5, 2))
    poses = truth + rng.normal(0, [0.05, 0.05, 0.02], (100, 3))
    pred = measure(poses, lms)
    sr = np.hypot(0.10, 0.05 * z[:, 0])
    e_r = (pred[..., 0] - z[:, 0]) / sr
    e_b = wrap_angle(pred[..., 1] - z[:, 1]) / sensor.sigma_bearing
    exact = (-0.5 * (e_r**2 + e_b**2) - np.log(2 * np.pi * sr * sensor.sigma_bearing)).sum(1)
    np.testing.assert_allclose(log_likelihood(poses, lms, z, sensor), exact, rtol=2e-3, atol=0.05)


def test_zero_per_metre_is_bit_identical_to_the_per_reading_path() -> None:
    """The fixed-sigma path (0) and the per-reading one at the same sigma agree exactly."""
    poses, lms, z = _scene()
    reading = np.array([0, 0, 1, 2, 3, 3, 4])
    for f in (log_likelihood, log_likelihood_matrix):
        np.testing.assert_array_equal(f(poses, lms, z, FIXED), f(poses, lms, z, TINY))
    np.testing.assert_array_equal(
        mixture_log_likelihood(poses, lms, z, reading, FIXED)[0],
        mixture_log_likelihood(poses, lms, z, reading, TINY)[0],
    )
    ll = log_likelihood(poses, lms, z, FIXED)
    assert observation_fit(ll, 7, FIXED) == observation_fit(ll, 7, FIXED, measured_range=z[:, 0])
    np.testing.assert_array_equal(
        explained_by_pose(poses[0], lms, z, FIXED), explained_by_pose(poses[0], lms, z, TINY)
    )
    cov = np.diag([0.3, 0.3, 0.1])
    np.testing.assert_array_equal(
        explained_by_gaussian(poses[0], cov, lms, z, FIXED),
        explained_by_gaussian(poses[0], cov, lms, z, TINY),
    )
    a = reading_candidates(lms, z, FIXED, 500, np.random.default_rng(2))
    b = reading_candidates(lms, z, TINY, 500, np.random.default_rng(2))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_the_fit_is_one_at_zero_residual_with_each_reading_s_own_peak() -> None:
    sensor = replace(GROWING, outlier_prob=0.0)
    pose = np.array([[0.5, 0.5, 0.1]])
    lms = np.array([[1.5, 0.7], [4.0, 2.0], [6.5, -1.0]])
    z = measure(pose[0], lms)
    ll = log_likelihood(pose, lms, z, sensor)
    # von Mises and float32: within 1e-3 of 1
    assert observation_fit(ll, 3, sensor, measured_range=z[:, 0]) == pytest.approx(1.0, abs=1e-3)
    # the peak at zero range instead would call a perfect fit poor
    assert observation_fit(ll, 3, sensor) < 0.7
    # ambiguous rows: reading 0 has two candidate landmarks (rows share its z)
    lm2 = np.vstack([lms, [[-3.0, -3.0]]])
    z2 = np.vstack([z, z[:1]])
    reading = np.array([0, 1, 2, 0])
    ll2, g = mixture_log_likelihood(pose, lm2, z2, reading, sensor)
    fit = observation_fit(ll2, g, sensor, measured_range=z2[:, 0], reading=reading)
    # the mixture halves reading 0's likelihood: fit = (1/2)^(1/3)
    assert fit == pytest.approx(0.5 ** (1 / 3), rel=2e-3)


def test_the_gates_widen_with_range() -> None:
    pose = np.array([0.0, 0.0, 0.0])
    lms = np.array([[1.0, 0.0], [6.0, 0.0]])
    z = measure(pose, lms)
    z[:, 0] += 0.6  # 6 sigma at 1 m (0.11 m), 2 sigma at 6 m (0.32 m)
    assert explained_by_pose(pose, lms, z, GROWING).tolist() == [False, True]
    assert explained_by_pose(pose, lms, z, FIXED).tolist() == [False, False]
    cov = np.eye(3) * 1e-6
    assert explained_by_gaussian(pose, cov, lms, z, GROWING).tolist() == [False, True]


def test_sensor_resetting_draws_ranges_with_the_reading_s_sigma() -> None:
    lms = np.array([[0.0, 0.0]])
    for r in (1.0, 6.0):
        z = np.array([[r, 0.2]])
        poses, _ = reading_candidates(lms, z, GROWING, 20000, np.random.default_rng(4))
        spread = np.hypot(poses[:, 0], poses[:, 1]).std()
        assert spread == pytest.approx(np.hypot(0.10, 0.05 * r), rel=0.05)


def test_the_ekf_trusts_a_far_reading_less() -> None:
    lm = LandmarkMap(ids=np.array([0, 1]), xy=np.array([[1.0, 0.0], [6.0, 0.0]]))

    def range_variance_after(sensor: RangeBearingSensor, row: int) -> float:
        ekf = EkfLocalizer(EkfConfig(sensor=sensor), lm)
        ekf.reset(np.zeros(3), np.diag([0.25, 0.25, 0.01]))
        z = measure(np.zeros(3), lm.xy[row : row + 1])
        ekf.update(LandmarkReadings(index=np.array([row]), z=z))
        return float(ekf.P[0, 0])  # x is along the range to both landmarks

    sr_near, sr_far = np.hypot(0.10, 0.05), np.hypot(0.10, 0.30)
    # a range reading of variance s² on a prior of 0.25 leaves 0.25 s² / (0.25 + s²)
    assert range_variance_after(GROWING, 0) == pytest.approx(
        0.25 * sr_near**2 / (0.25 + sr_near**2), rel=1e-6
    )
    assert range_variance_after(GROWING, 1) == pytest.approx(
        0.25 * sr_far**2 / (0.25 + sr_far**2), rel=1e-6
    )
    assert range_variance_after(FIXED, 1) == pytest.approx(0.25 * 0.01 / 0.26, rel=1e-6)


@pytest.mark.parametrize("value", [-0.01, float("nan"), float("inf")])
def test_the_ekf_rejects_a_bad_per_metre_term(value: float) -> None:
    with pytest.raises(ValueError, match="sigma_range_per_m must be finite and >= 0"):
        EkfConfig(sensor=replace(FIXED, sigma_range_per_m=value))


def test_ekf_slam_takes_each_reading_s_own_R() -> None:
    slam = EkfSlam(odometry=OdometryNoise(), sensor=GROWING)
    z = np.array([[1.0, 0.1], [6.0, -0.2]])
    R = slam._stacked_R(z)
    bearing_var = GROWING.sigma_bearing**2
    np.testing.assert_allclose(
        np.diag(R), [0.10**2 + 0.05**2, bearing_var, 0.10**2 + 0.30**2, bearing_var]
    )
    assert np.count_nonzero(R - np.diag(np.diag(R))) == 0
    fixed = EkfSlam(odometry=OdometryNoise(), sensor=FIXED)
    np.testing.assert_array_equal(fixed._stacked_R(z), np.kron(np.eye(2), fixed.R))


def test_base_config_reads_the_scenario_s_term_and_scaled_config_scales_it(
    tmp_path: Path,
) -> None:
    out = tmp_path / "s"
    assert main(["simulate", str(out), "--landmarks", "10", "--beacons", "0", "--seed", "1"]) == 0
    scenario = read_scenario(out)
    assert scenario.sensor.sigma_range_per_m == 0.0  # the simulator's worlds: a fixed sigma
    assert base_config(scenario).sensor.sigma_range_per_m == 0.0
    growing = replace(scenario, sensor=replace(scenario.sensor, sigma_range_per_m=0.03))
    config = base_config(growing)
    assert config.sensor.sigma_range_per_m == 0.03
    assert scaled_config(config, sensor_sigma_scale=2.0).sensor.sigma_range_per_m == 0.06
