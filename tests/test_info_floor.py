"""The covariance floor (server/core/info_floor.py): the information of the recent readings,
the deficit of a collapsed cloud, and the arc that two close landmarks far away leave."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from server.core.info_floor import (
    FloorConfig,
    deficit,
    disc_information,
    floor_covariance,
    information,
    normalized_innovations,
    seed_information,
)
from server.core.landmark_model import RangeBearingSensor, jacobian_measurement, measure
from server.core.localizer import BeaconReadings, LandmarkReadings, Localizer
from server.core.localizer_config import config_for_strategy
from server.core.maps import BeaconMap, LandmarkMap

FC = FloorConfig()


def test_information_is_the_sum_of_each_readings_fisher_information() -> None:
    sensor = RangeBearingSensor(sigma_range_per_m=0.01)
    pose = np.array([1.0, -0.5, 0.3])
    lm = np.array([[4.0, 1.0], [2.0, 3.0], [-1.0, 2.0]])
    counts = np.array([3.0, 1.0, 0.5])
    expected = np.zeros((3, 3))
    for n, xy in zip(counts, lm, strict=True):
        H, _ = jacobian_measurement(pose, xy)
        R = sensor.reading_covariances(measure(pose, xy[None, :])[0, :1])[0]
        expected += n * H.T @ np.linalg.inv(R) @ H
    np.testing.assert_allclose(information(pose, lm, counts, sensor), expected, rtol=1e-12)


def test_two_close_landmarks_far_away_leave_one_direction_unknown() -> None:
    sensor = RangeBearingSensor(sigma_range=0.05, sigma_bearing=np.deg2rad(2.0), max_range=8)
    lm = np.array([[6.5, 0.0], [6.5, 0.18]])
    J = information(np.zeros(3), lm, np.array([1.0, 1.0]), sensor)
    stds = np.sqrt(np.linalg.eigvalsh(np.linalg.inv(J)))
    assert stds[-1] > 2.0 > 0.1 > stds[1]  # one frame: metres along the arc, cm across
    # along the arc: sideways with the heading turned to keep the bearings
    _, vecs = np.linalg.eigh(np.linalg.inv(J))
    along = vecs[:, -1] / vecs[1, -1]
    assert along[2] == pytest.approx(-1.0 / 6.5, rel=0.05)


def test_the_deficit_fills_a_collapsed_direction_up_to_the_floor() -> None:
    P = np.diag([1.0, 0.01, 0.001])
    C = np.diag([0.0004, 0.01, 0.001])  # 2 cm along x where the readings allow 1 m
    D = deficit(P, C, FC)
    assert D is not None
    np.testing.assert_allclose(C + D, P, atol=1e-9)
    assert deficit(P, np.diag([0.5, 0.01, 0.001]), FC) is None  # wider than P / ratio
    assert deficit(P, P, FC) is None
    # a singular cloud (every particle the same) is collapsed everywhere the floor is not
    D0 = deficit(P, np.zeros((3, 3)), FC)
    assert D0 is not None and np.allclose(D0, P, atol=1e-6)


def test_a_seeded_cloud_knows_what_it_was_seeded_with() -> None:
    tight = np.diag([0.01, 0.01, 0.001])
    P = floor_covariance(seed_information(tight, FC), FC)
    np.testing.assert_allclose(P, tight, rtol=1e-6)  # no jitter for a cloud seeded at a pose
    wide = np.diag([FC.prior_std_m**2] * 2 + [FC.prior_std_rad**2])
    assert np.allclose(seed_information(wide * 4.0, FC), 0.0)  # over the room: nothing


def test_a_disc_is_a_position_reading_of_half_its_radius() -> None:
    J = disc_information(2.0)
    assert np.allclose(np.linalg.inv(J[:2, :2]), np.eye(2) * 1.0)
    assert not disc_information(0.0).any()


def test_normalized_innovations_are_chi2_under_a_right_model() -> None:
    rng = np.random.default_rng(0)
    sensor = RangeBearingSensor()
    pose = np.array([0.0, 0.0, 0.2])
    lm = rng.uniform(-5, 5, (4000, 2))
    z = measure(pose, lm) + rng.normal(0.0, [sensor.sigma_range, sensor.sigma_bearing], (4000, 2))
    d2 = normalized_innovations(pose, np.zeros((3, 3)), lm, z, sensor)
    assert np.mean(d2) == pytest.approx(2.0, rel=0.1)  # χ²(2)
    assert np.isinf(normalized_innovations(pose, np.zeros((3, 3)), pose[None, :2], z[:1], sensor))


def arc_run(seed: int, *, floor: bool, diffuse: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A robot driving at two landmarks 0.18 m apart, 6.5 m ahead, from a uniform start:
    per step the error and the reported spread. ``diffuse`` False: without full's stronger
    tempering of a diffuse cloud (``temper_ess_fraction_diffuse``)."""
    lm = LandmarkMap(ids=np.array([14, 15]), xy=np.array([[6.5, 0.0], [6.5, 0.18]]))
    cfg = config_for_strategy("full", 1000)
    sigma = np.array([0.05, np.deg2rad(2.0)])
    cfg = replace(
        cfg, sensor=replace(cfg.sensor, max_range=8.0, sigma_range=sigma[0], sigma_bearing=sigma[1])
    )
    if not floor:
        cfg = replace(cfg, floor=None)
    if not diffuse:
        cfg = replace(cfg, temper_ess_fraction_diffuse=None)
    rng, noise = np.random.default_rng(seed), np.random.default_rng(100 + seed)
    loc = Localizer(cfg, landmarks=lm, beacons=BeaconMap.empty(), room=(-4, -4, 4, 4), rng=rng)
    truth = np.zeros(3)
    err, std = np.zeros(160), np.zeros(160)
    for k in range(160):
        if k:
            truth = truth + np.array([0.02, 0.0, 0.0])
        z = measure(truth, lm.xy) + noise.normal(0.0, sigma, (2, 2))
        res = loc.step(
            np.array([0.02, 0.0, 0.0]) if k else None,
            LandmarkReadings(index=np.array([0, 1]), z=z),
            BeaconReadings.none_detected(0),
        )
        err[k] = np.hypot(*(res.estimate.mean[:2] - truth[:2]))
        std[k] = res.estimate.position_std
    return err, std


def _arc_figures(**kw: bool) -> tuple[int, float]:
    """(over-confident steps, median over seeds of the median reported spread) of
    :func:`arc_run` over seeds 0-4, after the first 20 steps."""
    over, spread = 0, []
    for seed in range(5):
        err, std = arc_run(seed, **kw)
        over += int(((err[20:] > 1.0) & (err[20:] > 3.0 * std[20:])).sum())
        spread.append(float(np.median(std[20:])))
    return over, float(np.median(spread))


def test_the_floor_keeps_the_arcs_spread_in_the_reported_covariance() -> None:
    # The floor's own effect (without full's tempering of diffuse clouds): without the
    # floor the cloud collapses to 2-4 cm at a point of the arc, metres off on 3 of these 5
    # seeds (measured: 349 over-confident steps of 800, reported spread 0.04 m); with it,
    # the reported spread stays near what the readings allow (0.13 m) and the
    # over-confident steps are 143.
    over_off, spread_off = _arc_figures(floor=False, diffuse=False)
    over_on, spread_on = _arc_figures(floor=True, diffuse=False)
    assert over_off > 200
    assert over_on < 0.5 * over_off
    assert spread_on > 2.0 * spread_off


def test_full_keeps_the_arcs_spread_in_the_reported_covariance() -> None:
    # full as configured (the floor and the stronger tempering of a diffuse cloud):
    # measured 200 over-confident steps of 800 (seeds 1 and 3, 91 and 109; the floor alone
    # had 143, tempering alone 224) and a median reported spread of 0.54 m. The two
    # together do worse here than the floor alone; on generated worlds they do far better
    # (see the README).
    over_before, spread_before = _arc_figures(floor=False, diffuse=False)
    over, spread = _arc_figures(floor=True)
    assert over < 0.65 * over_before
    assert spread > 3.0 * spread_before


def test_the_floats_first_answers_are_numpys_where_they_answer() -> None:
    """The floor's answers in Python floats (:data:`~server.core.info_floor.FAST_MAX_ROWS`)
    are taken only where rounding cannot change them: the gate's verdicts are
    :func:`counted`'s, and a cloud called surely not collapsed has no deficit; a collapsed
    one is left to NumPy."""
    from server.core import info_floor as F

    rng = np.random.default_rng(3)
    sensor = RangeBearingSensor(sigma_range_per_m=0.01)
    answered = 0
    for _ in range(300):
        pose = rng.uniform(-2.0, 2.0, 3)
        a = rng.normal(0.0, rng.choice([0.01, 0.1, 1.0]), (3, 3))
        cov = a @ a.T
        lm = rng.uniform(-6.0, 6.0, (int(rng.integers(1, 9)), 2))
        z = measure(pose, lm) + rng.normal(0.0, 3.0 * np.array([0.02, 0.02]), (lm.shape[0], 2))
        fast = F._counted_fast(pose, cov, lm, z, sensor, FC)
        if fast is not None:
            answered += 1
            np.testing.assert_array_equal(fast, F.counted(pose, cov, lm, z, sensor, FC))
        counts = rng.uniform(0.0, 50.0, lm.shape[0])
        J = information(pose, lm, counts, sensor)
        rough = F._information_fast(pose, lm, counts, sensor, np.zeros((3, 3)))
        np.testing.assert_allclose(rough, J, rtol=1e-9, atol=1e-9)
        for C in (cov, cov * 1e-6):
            if F._surely_not_collapsed(rough, C, FC):
                assert deficit(floor_covariance(J, FC), C, FC) is None
    assert answered > 250
    P = np.diag([1.0, 0.01, 0.001])
    assert not F._surely_not_collapsed(np.linalg.inv(P).tolist(), np.diag([4e-4, 0.01, 0.001]), FC)
