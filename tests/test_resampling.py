"""Resamplers are unbiased, low-variance where promised, and ESS/normalization are right."""

import numpy as np
import pytest

from server.core.kld import KldConfig, kld_resample, kld_sample_count
from server.core.particles import estimate, uniform_in_disc
from server.core.resampling import (
    effective_sample_size,
    multinomial_resample,
    normalize_log_weights,
    stratified_resample,
    systematic_resample,
)

RESAMPLERS = [systematic_resample, stratified_resample, multinomial_resample]


@pytest.mark.parametrize("resample", RESAMPLERS)
def test_resampler_is_unbiased(resample) -> None:
    rng = np.random.default_rng(1)
    w = rng.random(50) ** 3
    w /= w.sum()
    n, trials = 200, 4000
    counts = np.zeros(50)
    for _ in range(trials):
        counts += np.bincount(resample(w, n, rng), minlength=50)
    expected = w * n
    mean = counts / trials
    # Multinomial is the noisiest: var ≤ n w (1-w); 5 sigma of the mean over trials.
    tol = 5 * np.sqrt(n * w * (1 - w) / trials) + 1e-9
    assert np.all(np.abs(mean - expected) <= tol)


def test_systematic_resampler_has_low_variance() -> None:
    rng = np.random.default_rng(2)
    w = rng.random(40)
    w /= w.sum()
    n = 400
    counts = np.array(
        [np.bincount(systematic_resample(w, n, rng), minlength=40) for _ in range(500)]
    )
    # Systematic resampling keeps each count within one of its expectation.
    assert np.all(np.abs(counts - w * n) < 1.0 + 1e-9)


def test_resampler_never_picks_zero_weight() -> None:
    rng = np.random.default_rng(3)
    w = np.array([0.0, 0.5, 0.0, 0.5, 0.0])
    for resample in RESAMPLERS:
        idx = resample(w, 1000, rng)
        assert set(np.unique(idx)) <= {1, 3}


def test_normalize_and_ess() -> None:
    log_w = np.log(np.array([1.0, 1.0, 2.0]))
    assert np.isclose(np.exp(normalize_log_weights(log_w)).sum(), 1.0)
    assert np.isclose(effective_sample_size(np.zeros(10)), 10.0)
    assert np.isclose(effective_sample_size(np.array([0.0, -np.inf, -np.inf])), 1.0)
    big = np.array([1000.0, 1000.0])
    assert np.isclose(effective_sample_size(big), 2.0)


def test_estimate_of_uniform_disc_has_half_radius_spread() -> None:
    rng = np.random.default_rng(4)
    xy = uniform_in_disc(np.array([3.0, -2.0]), 2.0, 200_000, rng)
    poses = np.column_stack([xy, np.zeros(len(xy))])
    est = estimate(poses, np.zeros(len(xy)))
    assert np.allclose(est.mean[:2], [3.0, -2.0], atol=0.01)
    assert est.position_std == pytest.approx(1.0, rel=0.01)
    assert np.all(np.hypot(xy[:, 0] - 3.0, xy[:, 1] + 2.0) <= 2.0)


def test_estimate_heading_is_circular() -> None:
    poses = np.array([[0, 0, np.pi - 0.05], [0, 0, -np.pi + 0.05]], dtype=float)
    est = estimate(poses, np.zeros(2))
    assert abs(abs(est.mean[2]) - np.pi) < 1e-9
    assert est.cov[2, 2] == pytest.approx(0.05**2, rel=1e-6)


def test_kld_count_grows_with_bins_and_adapts() -> None:
    n = kld_sample_count(np.array([1, 2, 10, 100, 1000]), 0.05, 2.326)
    assert n[0] == 1 and np.all(np.diff(n) > 0)
    rng = np.random.default_rng(5)
    cfg = KldConfig(n_min=50)
    tight = np.column_stack([rng.normal(0, 0.01, (5000, 2)), rng.normal(0, 0.01, 5000)])
    wide = np.column_stack([rng.uniform(0, 20, (5000, 2)), rng.uniform(-3, 3, 5000)])
    w = np.full(5000, 1 / 5000)
    n_tight = len(kld_resample(tight, w, 5000, cfg, rng))
    n_wide = len(kld_resample(wide, w, 5000, cfg, rng))
    assert n_tight < 200 and n_wide == 5000


def test_a_clouds_box_bounds_its_spread_and_its_distances() -> None:
    """The bounding box's bounds (:func:`~server.core.particles.box_spread_bound`,
    :func:`~server.core.particles.box_distances`) hold for any weighting of the particles
    in it: the tempering and the beacon tests skip work by them."""
    from server.core.particles import bounding_box, box_distances, box_spread_bound
    from server.core.tempering import prior_position_spread

    rng = np.random.default_rng(4)
    for _ in range(200):
        poses = rng.normal(rng.uniform(-5, 5, 3), rng.uniform(0.01, 2.0, 3), (300, 3))
        log_w = rng.normal(0.0, rng.choice([0.0, 1.0, 10.0]), 300)
        log_w -= np.log(np.exp(log_w).sum())
        box = bounding_box(poses[:, :2])
        assert prior_position_spread(poses, log_w) <= box_spread_bound(box)
        xy = rng.uniform(-8, 8, 2)
        near, far = box_distances(box, xy)
        d = np.hypot(*(poses[:, :2] - xy).T)
        assert near <= d.min() + 1e-12 and d.max() <= far + 1e-12
    assert np.isnan(box_distances(bounding_box(np.zeros((0, 2))), np.zeros(2))[1])
