"""Motion and measurement models: analytic Jacobians against finite differences, noise."""

import numpy as np
import pytest

from server.core.landmark_model import (
    RangeBearingSensor,
    inverse_measure,
    jacobian_inverse_measurement,
    jacobian_measurement,
    log_likelihood,
    log_likelihood_matrix,
    measure,
    visible,
)
from server.core.motion import OdometryNoise, jacobian_motion, motion_model, sample_motion_model
from server.core.se2 import wrap_angle

EPS = 1e-6


def numeric_jacobian(f, x: np.ndarray, wrap_rows: tuple[int, ...] = ()) -> np.ndarray:
    cols = []
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = EPS
        d = (f(x + dx) - f(x - dx)) / (2 * EPS)
        for r in wrap_rows:
            d[r] = wrap_angle(f(x + dx)[r] - f(x - dx)[r]) / (2 * EPS)
        cols.append(d)
    return np.column_stack(cols)


@pytest.mark.parametrize("seed", range(5))
def test_motion_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)])
    u = np.array([*rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3)])
    F_x, F_u = jacobian_motion(x, u)
    assert np.allclose(F_x, numeric_jacobian(lambda v: motion_model(v, u), x, (2,)), atol=1e-6)
    assert np.allclose(F_u, numeric_jacobian(lambda v: motion_model(x, v), u, (2,)), atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_measurement_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)])
    lm = x[:2] + rng.uniform(1, 4, 2) * rng.choice([-1, 1], 2)
    H_x, H_l = jacobian_measurement(x, lm)
    h_x = lambda v: measure(v, lm[None])[0]  # noqa: E731
    h_l = lambda v: measure(x, v[None])[0]  # noqa: E731
    assert np.allclose(H_x, numeric_jacobian(h_x, x, (1,)), atol=1e-6)
    assert np.allclose(H_l, numeric_jacobian(h_l, lm, (1,)), atol=1e-6)


@pytest.mark.parametrize("seed", range(5))
def test_inverse_measurement_inverts_and_its_jacobians(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-3, 3)])
    z = np.array([rng.uniform(0.5, 6), rng.uniform(-0.7, 0.7)])
    lm = inverse_measure(x, z)
    assert np.allclose(measure(x, lm[None])[0], z)
    G_x, G_z = jacobian_inverse_measurement(x, z)
    assert np.allclose(G_x, numeric_jacobian(lambda v: inverse_measure(v, z), x), atol=1e-6)
    assert np.allclose(G_z, numeric_jacobian(lambda v: inverse_measure(x, v), z), atol=1e-6)


def test_sample_motion_model_moments() -> None:
    rng = np.random.default_rng(7)
    noise = OdometryNoise()
    start = np.tile([1.0, 2.0, 0.0], (200_000, 1))
    u = np.array([0.04, 0.0, 0.01])
    out = sample_motion_model(start, u, noise, rng)
    assert np.allclose(out.mean(axis=0), motion_model(start[0], u), atol=2e-4)
    # At heading 0 the robot frame is the world frame: the sigmas appear directly.
    assert out[:, 0].std() == pytest.approx(noise.sigma_xy, rel=0.02)
    assert out[:, 1].std() == pytest.approx(noise.sigma_xy, rel=0.02)
    assert out[:, 2].std() == pytest.approx(noise.sigma_theta, rel=0.02)


def test_sample_motion_model_rotates_increment_into_world_frame() -> None:
    rng = np.random.default_rng(0)
    zero = OdometryNoise(sigma_xy=0.0, sigma_theta=0.0)
    start = np.array([[0.0, 0.0, np.pi / 2]])
    out = sample_motion_model(start, np.array([1.0, 0.0, 0.0]), zero, rng)
    assert np.allclose(out[0], [0.0, 1.0, np.pi / 2])


def test_sample_motion_model_wraps_heading() -> None:
    rng = np.random.default_rng(0)
    start = np.array([[0.0, 0.0, np.pi - 0.01]] * 1000)
    out = sample_motion_model(start, np.array([0.0, 0.0, 0.05]), OdometryNoise(), rng)
    assert np.all(out[:, 2] > -np.pi) and np.all(out[:, 2] <= np.pi)


def test_visibility_respects_range_and_field_of_view() -> None:
    sensor = RangeBearingSensor()
    pose = np.array([0.0, 0.0, 0.0])
    lms = np.array([[3.0, 0.0], [7.0, 0.0], [1.0, 1.2], [-2.0, 0.0], [2.0, 1.9]])
    assert visible(pose, lms, sensor).tolist() == [True, False, False, False, True]


def test_log_likelihood_peaks_at_truth_and_is_vectorized() -> None:
    sensor = RangeBearingSensor()
    truth = np.array([1.0, 1.0, 0.2])
    lms = np.array([[4.0, 2.0], [3.0, -0.5], [5.0, 1.0]])
    z = measure(truth, lms)
    offsets = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.02, 0], [0, 0, 0.02]])
    ll = log_likelihood(truth + offsets, lms, z, sensor)
    assert ll.shape == (4,)
    assert np.argmax(ll) == 0
    matrix = log_likelihood_matrix(truth + offsets, lms, z, sensor)
    assert matrix.shape == (4, 3) and np.allclose(matrix.sum(axis=1), ll)


def test_log_likelihood_has_uniform_floor() -> None:
    sensor = RangeBearingSensor(outlier_prob=0.05)
    lms = np.array([[4.0, 0.0]])
    z = np.array([[3.0, 0.0]])
    far = np.array([[-20.0, 7.0, 2.0], [40.0, 40.0, -1.0]])
    ll = log_likelihood(far, lms, z, sensor)
    floor = np.log(0.05) + sensor.uniform_log_density()
    assert np.allclose(ll, floor, atol=1e-6)
    strict = RangeBearingSensor(outlier_prob=0.0)
    assert np.all(log_likelihood(far, lms, z, strict) < floor - 1000)


def test_log_likelihood_matches_gaussian_density_near_truth() -> None:
    sensor = RangeBearingSensor(outlier_prob=0.0)
    pose = np.array([[0.0, 0.0, 0.0]])
    lm = np.array([[3.0, 0.0]])
    z = np.array([[3.0 + sensor.sigma_range, sensor.sigma_bearing]])
    expected = -1.0 - np.log(2 * np.pi * sensor.sigma_range * sensor.sigma_bearing)
    # von Mises bearing term and float32 evaluation: within 1e-3 nats of the Gaussian.
    assert log_likelihood(pose, lm, z, sensor)[0] == pytest.approx(expected, abs=1e-3)


def test_log_likelihood_matches_exact_gaussian_over_random_poses() -> None:
    rng = np.random.default_rng(11)
    sensor = RangeBearingSensor(outlier_prob=0.0, sigma_range=0.05, sigma_bearing=np.deg2rad(3))
    lms = rng.uniform(-5, 5, (4, 2))
    truth = np.array([0.3, -0.2, 0.4])
    z = measure(truth, lms)
    poses = truth + rng.normal(0, [0.05, 0.05, 0.03], (200, 3))
    pred = measure(poses, lms)
    e_r = (pred[..., 0] - z[:, 0]) / sensor.sigma_range
    e_b = wrap_angle(pred[..., 1] - z[:, 1]) / sensor.sigma_bearing
    exact = (-0.5 * (e_r**2 + e_b**2)).sum(axis=1) - 4 * np.log(
        2 * np.pi * sensor.sigma_range * sensor.sigma_bearing
    )
    got = log_likelihood(poses, lms, z, sensor)
    # The von Mises term differs from the Gaussian by (Δb/σ)² · Δb²/12: tiny near the truth.
    assert np.allclose(got, exact, rtol=2e-3, atol=0.05)
