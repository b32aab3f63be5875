"""Merging a mapping session's landmarks into an existing map (server.core.map_merge):
χ²-gated one-to-one association on both covariances (and descriptors), information-
weighted fusion, new landmarks under free ids, and the map's unseen landmarks kept."""

from __future__ import annotations

import numpy as np
import pytest

from server.core.map_merge import (
    MapLandmarks,
    MergeConfig,
    associate,
    fresh_ids,
    fuse,
    merge_landmarks,
    usable_cov,
)
from server.core.stats import chi2_quantile


def grid_map(n: int = 20, sigma: float = 0.05) -> MapLandmarks:
    rng = np.random.default_rng(0)
    xy = rng.uniform(0.0, 16.0, (n, 2))
    cov = np.tile(sigma**2 * np.eye(2), (n, 1, 1))
    return MapLandmarks.build(np.arange(n), xy, cov, np.full(n, 10))


def session_of(
    m: MapLandmarks, rows: list[int], *, ids: list[int] | None = None, offset: float = 0.03
) -> MapLandmarks:
    xy = m.xy[rows] + offset
    cov = np.tile(0.04**2 * np.eye(2), (len(rows), 1, 1))
    return MapLandmarks.build(m.ids[rows] if ids is None else ids, xy, cov, np.full(len(rows), 4))


def test_a_session_that_saw_4_of_20_keeps_all_20_and_fuses_the_4() -> None:
    m = grid_map()
    s = session_of(m, [2, 5, 11, 17])
    out = merge_landmarks(m, s)
    assert len(out) == 20 and out.matched == 4 and out.added == 0 and out.kept == 16
    np.testing.assert_array_equal(out.ids, m.ids)
    unseen = np.setdiff1d(np.arange(20), [2, 5, 11, 17])
    np.testing.assert_array_equal(out.xy[unseen], m.xy[unseen])  # untouched
    np.testing.assert_array_equal(out.observations[[2, 5, 11, 17]], 14)
    # Information weighting: the fused point lies between, nearer the tighter estimate.
    w_map = 1 / 0.05**2 / (1 / 0.05**2 + 1 / 0.04**2)
    expected = w_map * m.xy[[2, 5, 11, 17]] + (1 - w_map) * s.xy
    np.testing.assert_allclose(out.xy[[2, 5, 11, 17]], expected, atol=1e-12)
    var = 1 / (1 / 0.05**2 + 1 / 0.04**2)
    np.testing.assert_allclose(out.cov[2], var * np.eye(2), atol=1e-15)


def test_new_landmarks_are_appended_under_ids_the_map_does_not_use() -> None:
    m = grid_map()
    far = MapLandmarks.build(
        [3, 7, 55],  # 3 and 7 are taken by map landmarks far from these; 55 is free
        [[40.0, 40.0], [41.0, 40.0], [42.0, 40.0]],
        np.tile(0.04**2 * np.eye(2), (3, 1, 1)),
        [5, 6, 7],
    )
    out = merge_landmarks(m, far)
    assert out.matched == 0 and out.added == 3 and out.kept == 20 and len(out) == 23
    new = out.ids[20:]
    assert 55 in new.tolist()  # a free session id is kept (a robot reads ids by name)
    assert len(set(out.ids.tolist())) == 23  # no id given twice
    assert set(new.tolist()).isdisjoint(set(range(20)))
    np.testing.assert_array_equal(out.map_row[20:], -1)
    np.testing.assert_array_equal(out.session_row[20:], [0, 1, 2])


def test_the_gate_uses_both_covariances() -> None:
    m = MapLandmarks.build([0], [[0.0, 0.0]], [[[0.01, 0], [0, 0.01]]], [1])
    gate = chi2_quantile(0.99, 2)
    inside = np.sqrt(gate * 0.02) * 0.95  # d² just under the gate with S = 0.01 + 0.01
    outside = np.sqrt(gate * 0.02) * 1.05
    for d, matched in [(inside, 1), (outside, 0)]:
        s = MapLandmarks.build([9], [[d, 0.0]], [[[0.01, 0], [0, 0.01]]], [1])
        assert merge_landmarks(m, s).matched == matched
    # a wider session covariance widens the gate
    s = MapLandmarks.build([9], [[outside, 0.0]], [[[0.05, 0], [0, 0.05]]], [1])
    assert merge_landmarks(m, s).matched == 1


def test_association_is_one_to_one_and_prefers_the_same_id_then_the_nearest() -> None:
    cov = np.tile(0.1**2 * np.eye(2), (2, 1, 1))
    m = MapLandmarks.build([1, 2], [[0.0, 0.0], [0.1, 0.0]], cov, [1, 1])
    s = MapLandmarks.build([2, 8], [[0.01, 0.0], [0.09, 0.0]], cov, [1, 1])
    s_rows, m_rows = associate(m, s)
    pairs = dict(zip(s_rows.tolist(), m_rows.tolist(), strict=True))
    assert pairs == {0: 1, 1: 0}  # id 2 takes map id 2 though map id 1 is nearer
    s = MapLandmarks.build([5, 6], [[0.01, 0.0], [0.02, 0.0]], cov, [1, 1])
    s_rows, m_rows = associate(m, s)
    assert sorted(m_rows.tolist()) == [0, 1]  # never two session landmarks on one


def test_descriptors_that_disagree_are_not_matched() -> None:
    rng = np.random.default_rng(1)
    d_map = rng.random(128).astype(np.float32)
    d_other = rng.random(128).astype(np.float32)
    cov = [[[0.01, 0], [0, 0.01]]]
    m = MapLandmarks.build([0], [[0.0, 0.0]], cov, [1], descriptors=(d_map,))
    same = MapLandmarks.build([4], [[0.02, 0.0]], cov, [1], descriptors=(d_map * 3.0,))
    other = MapLandmarks.build([4], [[0.02, 0.0]], cov, [1], descriptors=(d_other - 0.5,))
    assert merge_landmarks(m, same).matched == 1
    assert merge_landmarks(m, other).matched == 0
    assert merge_landmarks(m, other, MergeConfig(max_descriptor_distance=2.0)).matched == 1


def test_a_map_landmark_without_covariance_takes_the_default_sigma() -> None:
    m = MapLandmarks.build([0, 1], [[0.0, 0.0], [5.0, 5.0]])  # no covariances stored
    s = MapLandmarks.build([0], [[0.05, 0.0]], [[[0.1**2, 0], [0, 0.1**2]]], [3])
    out = merge_landmarks(m, s, MergeConfig(default_sigma=0.1))
    assert out.matched == 1
    np.testing.assert_allclose(out.xy[0], [0.025, 0.0], atol=1e-12)  # equal weights
    assert np.isnan(out.cov[1]).all()  # the unseen one keeps "unknown"


def test_bad_covariances_and_positions_never_poison_the_merge() -> None:
    bad = np.array([[[np.nan, 0], [0, 1]], [[1, 0], [0, -1]], [[1, 2], [2, 1]], [[1, 0], [0, 1]]])
    np.testing.assert_array_equal(usable_cov(bad, 0.5)[:3], np.tile(0.25 * np.eye(2), (3, 1, 1)))
    np.testing.assert_array_equal(usable_cov(bad, 0.5)[3], np.eye(2))
    m = MapLandmarks.build([0, 1], [[np.nan, 0.0], [1.0, 1.0]], bad[:2], [1, 1])
    s = MapLandmarks.build([7, 8], [[1.0, 1.0], [np.inf, 0.0]], bad[2:], [1, 1])
    out = merge_landmarks(m, s)
    assert out.matched == 1 and out.added == 0  # the infinite session point is dropped
    assert np.isfinite(out.xy[1]).all() and np.isfinite(out.cov[1]).all()


def test_merging_into_an_empty_map_or_an_empty_session() -> None:
    m = grid_map(5)
    empty = MapLandmarks.build(np.zeros(0, np.int64), np.zeros((0, 2)))
    assert len(merge_landmarks(empty, m)) == 5 and merge_landmarks(empty, m).added == 5
    out = merge_landmarks(m, empty)
    assert out.kept == 5 and out.matched == 0
    np.testing.assert_array_equal(out.xy, m.xy)


def test_fuse_is_the_information_form() -> None:
    rng = np.random.default_rng(2)
    a = rng.normal(size=(4, 2, 2))
    b = rng.normal(size=(4, 2, 2))
    pa = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(2)
    pb = b @ np.swapaxes(b, 1, 2) + 0.1 * np.eye(2)
    xa, xb = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    x, p = fuse(xa, pa, xb, pb)
    for k in range(4):
        info = np.linalg.inv(pa[k]) + np.linalg.inv(pb[k])
        np.testing.assert_allclose(p[k], np.linalg.inv(info), rtol=1e-9)
        want = np.linalg.solve(info, np.linalg.solve(pa[k], xa[k]) + np.linalg.solve(pb[k], xb[k]))
        np.testing.assert_allclose(x[k], want, rtol=1e-9, atol=1e-12)
    # fusing a point with itself halves its covariance and keeps it
    x, p = fuse(xa, pa, xa, pa)
    np.testing.assert_allclose(x, xa, atol=1e-12)
    np.testing.assert_allclose(p, pa / 2, rtol=1e-9)


@pytest.mark.parametrize(
    ("taken", "wanted", "expected"),
    [
        ({0, 1, 2}, [1, 9, 2], [3, 9, 10]),
        (set(), [5, 5], [5, 6]),
        ({2**62}, [2**62, -1], [0, 1]),
    ],
)
def test_fresh_ids(taken: set[int], wanted: list[int], expected: list[int]) -> None:
    assert fresh_ids(taken, np.array(wanted, dtype=np.int64)).tolist() == expected
