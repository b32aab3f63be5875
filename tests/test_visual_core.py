"""Descriptor matching, the spatial index and RANSAC of server.core.visual."""

from __future__ import annotations

import numpy as np
import pytest

from server.core.se2 import wrap_angle
from server.core.visual import (
    DescriptorIndex,
    MatcherConfig,
    VisualMatcher,
    match_descriptors,
    ransac_rigid,
    readings_from_points,
    unit_rows,
)


def random_descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    # SIFT-like: non-negative, unit norm
    return unit_rows(np.abs(rng.normal(size=(n, 128))))


def perturb(rng: np.random.Generator, d: np.ndarray, noise: float = 0.03) -> np.ndarray:
    return unit_rows(np.abs(d + rng.normal(scale=noise, size=d.shape)))


def to_robot(pose: np.ndarray, world_xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    d = world_xy - pose[:2]
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]])


def test_unit_rows_and_readings() -> None:
    u = unit_rows([[3.0, 4.0], [0.0, 0.0]])
    np.testing.assert_allclose(u, [[0.6, 0.8], [0.0, 0.0]], atol=1e-7)
    z = readings_from_points([[3.0, 4.0, 1.0], [0.0, -2.0, 0.5]])
    np.testing.assert_allclose(z, [[5.0, np.arctan2(4, 3)], [2.0, -np.pi / 2]])
    with pytest.raises(ValueError, match="shape"):
        unit_rows(np.zeros(5))


def test_index_near_equals_brute_force() -> None:
    rng = np.random.default_rng(1)
    xy = rng.uniform(-5, 25, size=(700, 2))
    index = DescriptorIndex(np.arange(700), xy, random_descriptors(rng, 700), cell=1.5)
    for _ in range(50):
        c = rng.uniform(-8, 28, size=2)
        r = float(rng.uniform(0.1, 12))
        expect = np.flatnonzero(((xy - c) ** 2).sum(axis=1) <= r * r)
        np.testing.assert_array_equal(index.near(c, r), expect)
    np.testing.assert_array_equal(index.near([0, 0], 1e6), np.arange(700))


def test_index_rejects_mismatched_rows() -> None:
    with pytest.raises(ValueError, match="one row per landmark"):
        DescriptorIndex([1, 2], [[0, 0], [1, 1]], np.zeros((3, 128)))
    with pytest.raises(ValueError, match="finite"):
        DescriptorIndex([1], [[np.nan, 0]], np.ones((1, 128)))


def test_matching_finds_noisy_copies_and_uses_each_landmark_once() -> None:
    rng = np.random.default_rng(2)
    table = random_descriptors(rng, 300)
    truth = rng.choice(300, size=60, replace=False)
    query = perturb(rng, table[truth])
    qi, ti, dist = match_descriptors(query, table)
    assert qi.size >= 58
    np.testing.assert_array_equal(ti, truth[qi])
    assert (dist <= 0.7).all()
    # two queries of one landmark: only the closer one keeps it
    dup = np.vstack([table[5], perturb(rng, table[5:6], 0.1)[0]])
    qi, ti, _ = match_descriptors(dup, table)
    np.testing.assert_array_equal(qi, [0])
    np.testing.assert_array_equal(ti, [5])


def test_ratio_test_rejects_an_ambiguous_match() -> None:
    rng = np.random.default_rng(3)
    base = random_descriptors(rng, 1)[0]
    table = np.vstack([perturb(rng, base[None], 0.02), perturb(rng, base[None], 0.02)])
    table = np.vstack([table, random_descriptors(rng, 20)])
    qi, _, _ = match_descriptors(base[None], table, ratio=0.8)
    assert qi.size == 0
    qi, ti, _ = match_descriptors(base[None], table, ratio=1.0)
    assert qi.size == 1 and ti[0] in (0, 1)


def test_ransac_recovers_the_pose_among_outliers() -> None:
    rng = np.random.default_rng(4)
    pose = np.array([4.0, -2.0, 2.5])
    world = rng.uniform(0, 10, size=(30, 2))
    robot = to_robot(pose, world) + rng.normal(scale=0.02, size=(30, 2))
    bad = rng.choice(30, size=10, replace=False)
    world_obs = world.copy()
    world_obs[bad] = rng.uniform(0, 10, size=(10, 2))
    fit = ransac_rigid(robot, world_obs, rng, threshold=0.2, iterations=64)
    assert fit.pose is not None
    np.testing.assert_allclose(fit.pose[:2], pose[:2], atol=0.05)
    assert abs(float(wrap_angle(fit.pose[2] - pose[2]))) < 0.02
    moved = np.linalg.norm(world_obs[bad] - world[bad], axis=1) > 0.2
    assert not fit.inliers[bad[moved]].any()
    assert fit.inliers.sum() >= 20 - 1


def test_ransac_without_enough_points_has_no_fit() -> None:
    rng = np.random.default_rng(5)
    fit = ransac_rigid(np.zeros((1, 2)), np.zeros((1, 2)), rng)
    assert fit.pose is None and fit.inliers.tolist() == [False]


def frame(rng: np.random.Generator, pose: np.ndarray, xy: np.ndarray, desc: np.ndarray):
    """Features of the landmarks visible from pose (6 m, +-45 deg), plus 25 % clutter."""
    rel = to_robot(pose, xy)
    z = readings_from_points(np.column_stack([rel, np.ones(len(rel))]))
    seen = np.flatnonzero((z[:, 0] < 6.0) & (np.abs(z[:, 1]) < np.pi / 4))
    pts = np.column_stack(
        [rel[seen] + rng.normal(scale=0.02, size=(seen.size, 2)), np.ones(seen.size)]
    )
    d = perturb(rng, desc[seen])
    n_clutter = max(seen.size // 4, 1)
    clutter_pts = np.column_stack(
        [rng.uniform(0.5, 6, n_clutter), rng.uniform(-2, 2, n_clutter), np.ones(n_clutter)]
    )
    # clutter that looks like real landmarks elsewhere in the map: a wrong match
    far = rng.choice(np.setdiff1d(np.arange(len(xy)), seen), size=n_clutter, replace=False)
    return (
        np.vstack([pts, clutter_pts]),
        np.vstack([d, perturb(rng, desc[far])]),
        seen,
    )


def test_matcher_keeps_true_matches_and_rejects_wrong_ones() -> None:
    rng = np.random.default_rng(6)
    n = 2000
    xy = rng.uniform(0, 40, size=(n, 2))
    desc = random_descriptors(rng, n)
    matcher = VisualMatcher(DescriptorIndex(np.arange(n) + 100, xy, desc))
    pose = np.array([20.0, 20.0, 0.7])
    pts, d, seen = frame(rng, pose, xy, desc)
    assert seen.size >= 10
    global_m = matcher.match(pts, d, rng)
    local_m = matcher.match(pts, d, rng, prior_xy=pose[:2] + 0.3, prior_std=0.3)
    assert global_m.candidates == n
    assert local_m.candidates < n / 5  # the index, not a scan of the map
    for m in (global_m, local_m):
        assert m.fit.pose is not None
        np.testing.assert_allclose(m.fit.pose[:2], pose[:2], atol=0.1)
        good = m.feature < seen.size
        correct = good & (m.landmark == seen[np.minimum(m.feature, seen.size - 1)])
        assert (m.inlier & ~correct).sum() == 0  # no wrong match survives
        assert m.n_inliers >= 0.9 * seen.size
        np.testing.assert_allclose(m.z[:, 0], np.hypot(pts[m.feature, 0], pts[m.feature, 1]))


def test_matcher_validates_its_input() -> None:
    rng = np.random.default_rng(7)
    matcher = VisualMatcher(DescriptorIndex([1], [[0, 0]], random_descriptors(rng, 1)))
    with pytest.raises(ValueError, match="one descriptor row per point"):
        matcher.match(np.zeros((2, 3)), np.zeros((3, 128)), rng)
    with pytest.raises(ValueError, match="components"):
        matcher.match(np.zeros((2, 3)), np.zeros((2, 64)), rng)
    empty = matcher.match(np.zeros((0, 3)), np.zeros((0, 128)), rng)
    assert empty.n_matches == 0 and empty.fit.pose is None
    with pytest.raises(ValueError, match="ratio"):
        MatcherConfig(ratio=0.0)


def test_matching_within_allowed_candidates_only() -> None:
    rng = np.random.default_rng(8)
    table = random_descriptors(rng, 30)
    query = perturb(rng, table[[3, 7]])
    allowed = np.zeros((2, 30), dtype=bool)
    allowed[0, [3, 4]] = True  # its true match is a candidate
    allowed[1, [0, 1]] = True  # its true match is not: nothing close enough
    qi, ti, _ = match_descriptors(query, table, allowed=allowed)
    np.testing.assert_array_equal(qi, [0])
    np.testing.assert_array_equal(ti, [3])
