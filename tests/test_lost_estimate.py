"""A filter that says it is lost says so in its covariance (LocalizerConfig.lost_prior).

The reported covariance of a ``lost`` step is that of the mixture of the cloud with the
uniform prior over the seeding region, never narrower than the cloud
(server.core.health.lost_estimate): checked against the moments of samples drawn from
that mixture, and, on a simulated robot whose cloud is moved
8 m away, shown to change only the report -- the particles, the poses and the healths are
those of the same run without it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from beaconloc.evaluate import PreparedScenario, base_config, prepare
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.core.health import Health, lost_estimate
from server.core.localizer import BeaconReadings, Localizer, config_for_strategy
from server.core.particles import PoseEstimate, estimate_weighted, position_spread
from server.core.se2 import wrap_angle


def _estimate(poses: np.ndarray) -> PoseEstimate:
    return estimate_weighted(poses, np.full(poses.shape[0], 1.0 / poses.shape[0]))


def test_the_covariance_is_the_mixtures_second_moment_about_the_pose() -> None:
    rng = np.random.default_rng(3)
    cloud = np.column_stack(
        [rng.normal(7.0, 0.05, 4000), rng.normal(-1.0, 0.1, 4000), rng.normal(0.5, 0.05, 4000)]
    )
    est = _estimate(cloud)
    region = (-2.0, -4.0, 18.0, 6.0)
    eps = 0.2
    out = lost_estimate(est, region, eps)
    # draw the mixture: the cloud with weight 1 - eps, the region uniform with weight eps
    n = 400_000
    from_prior = rng.random(n) < eps
    pick = cloud[rng.integers(0, cloud.shape[0], n)]
    uniform = np.column_stack(
        [
            rng.uniform(region[0], region[2], n),
            rng.uniform(region[1], region[3], n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )
    x = np.where(from_prior[:, None], uniform, pick)
    r = x - est.mean
    r[:, 2] = wrap_angle(r[:, 2])
    moment = r.T @ r / n
    # the report is the moment plus eps C (never narrower than the cloud); the sampling
    # noise of the off-diagonal terms is about 0.004
    np.testing.assert_allclose(out.cov - eps * est.cov, moment, rtol=0.03, atol=0.02)
    np.testing.assert_array_equal(out.mean, est.mean)  # the same pose, reported wider
    assert out.position_std == pytest.approx(position_spread(out.cov))
    # the circular spread of the mixture's headings
    resultant = abs(np.mean(np.exp(1j * x[:, 2])))
    assert out.heading_std == pytest.approx(math.sqrt(-2.0 * math.log(resultant)), rel=0.02)
    assert out.ess == est.ess


@pytest.mark.parametrize("eps", [0.0, 1.0, -0.1, float("nan")])
def test_a_weight_outside_the_open_unit_interval_is_refused(eps: float) -> None:
    est = _estimate(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="eps must be in"):
        lost_estimate(est, (0.0, 0.0, 10.0, 10.0), eps)


@pytest.fixture(scope="module")
def world() -> PreparedScenario:
    return prepare(simulate(SimConfig(n_landmarks=60, n_beacons=6, n_steps=300), 21))


def _run(world: PreparedScenario, lost_prior: float | None) -> tuple[list, list[np.ndarray]]:
    cfg = config_for_strategy("full", 600, base=base_config(world.scenario))
    loc = Localizer(
        replace(cfg, lost_prior=lost_prior),
        landmarks=world.landmarks,
        beacons=world.beacons,
        room=world.scenario.room,
        rng=np.random.default_rng(5),
    )
    results, clouds = [], []
    for k in range(200):
        if k == 60:  # the robot is carried away: its cloud is now 8 m from it
            assert loc.poses is not None
            loc.relocalize(loc.poses + np.array([8.0, 0.0, 0.0]))
        det = world.detections[k] if len(loc.beacons) else BeaconReadings.none_detected(0)
        results.append(loc.step(world.scenario.odometry[k], world.readings[k], det))
        assert loc.poses is not None
        clouds.append(loc.poses.copy())
    return results, clouds


def test_only_the_report_of_a_lost_step_changes(world: PreparedScenario) -> None:
    plain, plain_clouds = _run(world, None)
    wide, wide_clouds = _run(world, 0.5)
    lost = [k for k, r in enumerate(plain) if r.health is Health.LOST]
    assert lost, "the moved cloud was never reported lost: the test says nothing"
    for k, (a, b) in enumerate(zip(plain, wide, strict=True)):
        np.testing.assert_array_equal(plain_clouds[k], wide_clouds[k])
        np.testing.assert_array_equal(a.estimate.mean, b.estimate.mean)
        assert a.health is b.health
        if a.health is Health.LOST:
            # a 20 m-wide room at eps = 0.5: the spread is metres, and the one mode says it
            assert b.estimate.position_std > 4.0
            assert b.estimate.position_std >= a.estimate.position_std
            assert np.linalg.eigvalsh(b.estimate.cov - a.estimate.cov).min() > 0.0
            assert len(b.modes) == 1
            np.testing.assert_array_equal(b.modes[0].cov, b.estimate.cov)
        else:
            np.testing.assert_array_equal(a.estimate.cov, b.estimate.cov)


def test_full_reports_a_lost_step_wider_and_the_other_presets_do_not() -> None:
    assert config_for_strategy("full", 100).lost_prior == 0.5
    assert config_for_strategy("paper", 100).lost_prior is None
    assert config_for_strategy("none", 100).lost_prior is None


@pytest.mark.parametrize("eps", [0.0, 1.0, 1.5, -0.1, float("nan")])
def test_a_lost_prior_outside_the_open_unit_interval_is_refused_at_once(eps: float) -> None:
    with pytest.raises(ValueError, match="lost_prior must be in"):
        replace(config_for_strategy("full", 100), lost_prior=eps)
