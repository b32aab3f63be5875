"""The textbook EKF localization baseline: its algebra, its guards, its accuracy and
consistency on the paper world, and ``evaluate --strategy ekf``."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from beaconloc.baseline import EkfTrace, evaluate_ekf, run_ekf
from beaconloc.cli import main
from beaconloc.evaluate import PreparedScenario, prepare
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.core.ekf_localizer import CHI2_2DOF_999, EkfConfig, EkfLocalizer
from server.core.landmark_model import RangeBearingSensor, measure
from server.core.localizer import LandmarkReadings
from server.core.maps import LandmarkMap
from server.core.motion import OdometryNoise
from server.core.se2 import compose, wrap_angle

LANDMARKS = LandmarkMap.from_arrays([10, 11, 12], [[3.0, 0.5], [4.0, -1.0], [2.0, 2.0]])
START_COV = np.diag([0.05**2, 0.05**2, np.deg2rad(3.0) ** 2])


def _ekf(**config: Any) -> EkfLocalizer:
    ekf = EkfLocalizer(EkfConfig(**config), LANDMARKS)
    ekf.reset([0.1, -0.1, 0.05], START_COV)
    return ekf


def _readings(rows: list[int], z: Any) -> LandmarkReadings:
    return LandmarkReadings(
        index=np.asarray(rows, dtype=np.int64), z=np.asarray(z, dtype=np.float64).reshape(-1, 2)
    )


# --------------------------------------------------------------------------- algebra


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_noise_free_predict_composes_like_se2_and_carries_the_chain_jacobian(seed: int) -> None:
    rng = np.random.default_rng(seed)
    start = np.array([1.0, -2.0, 3.0])
    increments = rng.normal([0.04, 0.0, 0.0], [0.02, 0.01, 0.3], (40, 3))
    P0 = np.diag([0.01, 0.02, 0.03])
    ekf = EkfLocalizer(
        EkfConfig(odometry=OdometryNoise(sigma_xy=0.0, sigma_theta=0.0), min_cov=0.0), LANDMARKS
    )
    ekf.reset(start, P0)
    pose = start
    for u in increments:
        assert ekf.predict(u)
        pose = compose(pose, u)
    np.testing.assert_array_equal(ekf.state().mean, pose)

    # With Q = 0 the covariance is J P0 Jᵀ, J the Jacobian of the composed chain.
    def chain(x0: np.ndarray) -> np.ndarray:
        p = x0
        for u in increments:
            p = compose(p, u)
        return p

    eps = 1e-6
    J = np.empty((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = eps
        diff = chain(start + d) - chain(start - d)
        diff[2] = wrap_angle(diff[2])
        J[:, i] = diff / (2 * eps)
    np.testing.assert_allclose(ekf.state().cov, J @ P0 @ J.T, rtol=1e-6, atol=1e-9)


def test_predict_adds_the_increment_noise_in_the_robot_frame() -> None:
    noise = OdometryNoise(sigma_xy=0.1, sigma_theta=0.2)
    ekf = EkfLocalizer(EkfConfig(odometry=noise, min_cov=0.0), LANDMARKS)
    ekf.reset([0.0, 0.0, np.pi / 2], np.zeros((3, 3)))
    ekf.predict([1.0, 0.0, 0.0])
    np.testing.assert_allclose(ekf.state().mean, [0.0, 1.0, np.pi / 2], atol=1e-15)
    # Rotation by 90°: x and y swap; dθ noise is the heading's only source.
    np.testing.assert_allclose(ekf.state().cov, np.diag([0.01, 0.01, 0.04]), atol=1e-15)


def test_update_pulls_toward_the_truth_and_shrinks_the_covariance() -> None:
    truth = np.array([0.0, 0.0, 0.0])
    ekf = _ekf()
    before = ekf.state()
    z = measure(truth, LANDMARKS.xy)
    assert ekf.update(_readings([0, 1, 2], z)) == 3
    after = ekf.state()
    assert np.hypot(*after.mean[:2]) < 0.2 * np.hypot(*before.mean[:2])
    assert after.position_std < 0.5 * before.position_std
    assert after.heading_std < before.heading_std
    np.testing.assert_array_equal(after.cov, after.cov.T)
    assert np.linalg.eigvalsh(after.cov).min() > 0


def test_a_bearing_across_pi_is_a_small_innovation() -> None:
    # A landmark straight behind: predicted bearing just under +π, read just past −π.
    lm = LandmarkMap.from_arrays([1], [[-3.0, 0.003]])
    ekf = EkfLocalizer(EkfConfig(), lm)
    ekf.reset([0.0, 0.0, 0.0], START_COV)
    z_hat = measure(np.zeros(3), lm.xy)[0]
    assert z_hat[1] > np.pi - 0.002
    z = np.array([[z_hat[0], float(wrap_angle(z_hat[1] + 0.002))]])
    assert z[0, 1] < -np.pi + 0.002
    assert ekf.update(_readings([0], z)) == 1
    assert abs(float(wrap_angle(ekf.state().mean[2]))) < 0.01


def test_nees_normalizes_the_error_and_wraps_the_heading() -> None:
    ekf = EkfLocalizer(EkfConfig(), LANDMARKS)
    ekf.reset([1.0, 0.0, np.pi - 0.1], np.diag([1.0, 4.0, 0.25]))
    assert ekf.nees([0.0, 2.0, -np.pi + 0.1]) == pytest.approx(1.0 + 1.0 + 0.04 / 0.25)


def test_state_reports_the_spread_along_the_major_axis() -> None:
    ekf = EkfLocalizer(EkfConfig(), LANDMARKS)
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s], [s, c]])
    P = np.zeros((3, 3))
    P[:2, :2] = rot @ np.diag([0.09, 0.01]) @ rot.T
    P[2, 2] = 0.04
    ekf.reset([0.0, 0.0, 0.0], P)
    est = ekf.state()
    assert est.position_std == pytest.approx(0.3)
    assert est.heading_std == pytest.approx(0.2)


# --------------------------------------------------------------------------- guards


def test_an_outlier_reading_is_gated_out_and_moves_nothing() -> None:
    ekf = _ekf()
    ekf.update(_readings([0, 1, 2], measure(np.zeros(3), LANDMARKS.xy)))
    before = ekf.state()
    z = measure(np.zeros(3), LANDMARKS.xy[:1])
    z[0, 0] += 2.0
    assert ekf.update(_readings([0], z)) == 0
    assert ekf.last_rejected == 1 and ekf.rejected == 1
    after = ekf.state()
    np.testing.assert_array_equal(after.mean, before.mean)
    np.testing.assert_array_equal(after.cov, before.cov)
    # The same reading with the gate open drags the estimate away: the gate did the work.
    ungated = _ekf(gate_chi2=np.inf)
    ungated.update(_readings([0, 1, 2], measure(np.zeros(3), LANDMARKS.xy)))
    assert ungated.update(_readings([0], z)) == 1
    assert np.hypot(*(ungated.state().mean[:2] - before.mean[:2])) > 0.01


def test_a_good_reading_beside_an_outlier_is_still_used() -> None:
    ekf = _ekf()
    z = measure(np.zeros(3), LANDMARKS.xy[:2])
    z[1, 0] += 2.0
    assert ekf.update(_readings([0, 1], z)) == 1
    assert ekf.last_rejected == 1


def test_non_finite_and_unmatched_inputs_are_dropped() -> None:
    ekf = _ekf()
    before = ekf.state()
    for bad in ([np.nan, 0.0, 0.0], [0.1, np.inf, 0.0], [0.0, 0.0, -np.inf]):
        assert ekf.predict(bad) is False
    z = measure(np.zeros(3), LANDMARKS.xy)
    z[0, 1] = np.nan
    z[1, 0] = np.inf
    readings = _readings([0, 1, -1, 3], np.vstack([z[:2], z[2], z[2]]))
    assert ekf.update(readings) == 0
    assert ekf.last_rejected == 0
    after = ekf.state()
    np.testing.assert_array_equal(after.mean, before.mean)
    np.testing.assert_array_equal(after.cov, before.cov)
    assert np.all(np.isfinite(after.cov))


def test_bad_starts_and_configs_are_clear_errors() -> None:
    ekf = EkfLocalizer(EkfConfig(), LANDMARKS)
    with pytest.raises(ValueError, match="mean"):
        ekf.reset([0.0, np.nan, 0.0], np.eye(3))
    with pytest.raises(ValueError, match="cov"):
        ekf.reset([0.0, 0.0, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="positive semi-definite"):
        ekf.reset([0.0, 0.0, 0.0], np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="symmetric"):
        ekf.reset([0.0, 0.0, 0.0], np.triu(np.ones((3, 3))))
    with pytest.raises(ValueError, match="gate_chi2"):
        EkfConfig(gate_chi2=0.0)
    with pytest.raises(ValueError, match="sigma"):
        EkfConfig(sensor=RangeBearingSensor(sigma_range=0.0))
    with pytest.raises(ValueError, match="indices"):
        ekf.update(LandmarkReadings(index=np.zeros(2, dtype=np.int64), z=np.zeros((3, 2))))


def test_the_covariance_floor_keeps_p_positive_definite() -> None:
    ekf = EkfLocalizer(EkfConfig(min_cov=1e-8), LANDMARKS)
    ekf.reset([0.0, 0.0, 0.0], np.zeros((3, 3)))
    assert np.linalg.eigvalsh(ekf.state().cov).min() >= 1e-8 * (1 - 1e-9)


def test_the_default_gate_is_the_0999_quantile_of_chi2_2() -> None:
    # χ²(2) survival function is exp(-x/2).
    assert np.exp(-CHI2_2DOF_999 / 2) == pytest.approx(1e-3)
    assert EkfConfig().gate_chi2 == CHI2_2DOF_999


# --------------------------------------------------------------------------- the paper world

SEEDS = range(5)


@pytest.fixture(scope="module")
def paper_runs() -> list[tuple[dict[str, Any], EkfTrace, PreparedScenario]]:
    out = []
    for seed in SEEDS:
        prepared = prepare(simulate(SimConfig(n_steps=2500), seed))
        metrics, trace = evaluate_ekf(prepared)
        out.append((metrics, trace, prepared))
    return out


@pytest.mark.slow
def test_tracks_the_paper_world_from_the_true_start(
    paper_runs: list[tuple[dict[str, Any], EkfTrace, PreparedScenario]],
) -> None:
    # Measured over seeds 0-4: mean 0.020-0.024 m, p95 0.060-0.071 m, max 0.48-0.91 m (the
    # max falls in the stretches with no landmark in view, ~300 of 2500 steps). Halving
    # the filter's odometry sigmas takes the mean to 0.03-0.10 m.
    for metrics, trace, _ in paper_runs:
        assert metrics["steps"] == 2500
        assert metrics["mean_position_error_m"] < 0.035, metrics
        assert metrics["p95_position_error_m"] < 0.1, metrics
        assert metrics["max_position_error_m"] < 1.5, metrics
        assert metrics["mean_heading_error_deg"] < 2.5, metrics
        assert metrics["converged_step"] == 0
        assert np.all(np.isfinite(trace.mean)) and np.all(np.isfinite(trace.cov))
        np.testing.assert_array_equal(trace.cov, np.swapaxes(trace.cov, 1, 2))
        assert np.linalg.eigvalsh(trace.cov).min() > 0


@pytest.mark.slow
def test_the_ekf_is_consistent_on_the_paper_world(
    paper_runs: list[tuple[dict[str, Any], EkfTrace, PreparedScenario]],
) -> None:
    # NEES of a consistent 3-dof estimate is χ²(3): mean 3, median 2.37. Measured over seeds
    # 0-4: mean 2.90-3.14, median 2.30-2.45. The band catches a filter whose odometry sigmas
    # are 0.7× (mean 4.5-4.8) or whose sensor sigmas are 0.5× (9.7-10.1) or 2× (1.75-1.93)
    # the truth.
    for metrics, _, _ in paper_runs:
        assert 2.5 <= metrics["nees"] <= 3.6, metrics["nees"]
        assert 2.0 <= metrics["nees_median"] <= 2.8, metrics["nees_median"]
        # A 0.999 gate on a consistent filter rejects ~0.1% of ~6,500 readings.
        assert metrics["rejected_readings"] <= 30
        assert metrics["accepted_readings"] > 6000


@pytest.mark.slow
def test_the_baseline_keeps_the_true_ids_whatever_prepare_associated(
    paper_runs: list[tuple[dict[str, Any], EkfTrace, PreparedScenario]],
) -> None:
    _, trace, prepared = paper_runs[0]
    # An aliasing world may give the particle filter ambiguous rows; the EKF must not use them.
    scrambled = replace(
        prepared,
        readings=[
            LandmarkReadings(index=np.full_like(r.index, -1), z=r.z[::-1].copy())
            for r in prepared.readings
        ],
    )
    again = run_ekf(scrambled)
    np.testing.assert_array_equal(again.mean, trace.mean)


def test_run_ekf_needs_a_start(tmp_path: Path) -> None:
    sc = replace(simulate(SimConfig(n_steps=20), 0), groundtruth=None)
    with pytest.raises(ValueError, match="start_pose"):
        run_ekf(prepare(sc))
    trace = run_ekf(prepare(sc), start_pose=[2.5, 2.5, 0.0])
    assert trace.mean.shape == (20, 3)


# --------------------------------------------------------------------------- the CLI


def test_evaluate_strategy_ekf_prints_its_metrics(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    assert main(["simulate", str(out), "--seed", "1", "--steps", "300"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(out), "--strategy", "ekf", "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["strategy"] == "ekf" and metrics["steps"] == 300
    for key in (
        "mean_position_error_m",
        "median_position_error_m",
        "p95_position_error_m",
        "max_position_error_m",
        "mean_heading_error_deg",
        "nees",
        "rejected_readings",
        "step_ms_median",
        "wall_s",
    ):
        assert isinstance(metrics[key], int | float), key
    assert metrics["mean_position_error_m"] < 0.1
    assert 1.0 < metrics["nees"] < 6.0
    assert main(["evaluate", str(out), "--strategy", "ekf"]) == 0
    assert "nees" in capsys.readouterr().out
    assert main(["evaluate", str(out), "--strategy", "ekf", "--pipeline", "visual"]) == 2
    assert "ideal only" in capsys.readouterr().err
