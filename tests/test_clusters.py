"""The clustered belief (server/core/clusters.py): clusters, their weights, their
resampling, their report and their Gaussian evidence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from server.core.clusters import (
    ClusterConfig,
    cluster_labels,
    cluster_weights,
    clustered_resample,
    comparison_sensor,
    modes_of,
    reweigh_clusters,
    within_cluster_ess,
)
from server.core.health import Health
from server.core.landmark_model import RangeBearingSensor, log_likelihood, measure
from server.core.localizer import BeaconReadings, LandmarkReadings, Localizer, config_for_strategy
from server.core.localizer_config import with_clusters
from server.core.maps import BeaconMap, LandmarkMap
from server.core.modes import Mode, covering_cov, is_ambiguous

CC = ClusterConfig()


def blob(rng: np.random.Generator, centre: tuple[float, float, float], n: int) -> np.ndarray:
    return np.asarray(centre) + rng.normal(0.0, [0.1, 0.1, 0.05], (n, 3))


def test_a_tight_cloud_is_one_cluster() -> None:
    poses = blob(np.random.default_rng(0), (1.0, 2.0, 0.3), 500)
    labels, n = cluster_labels(poses, CC)
    assert n == 1 and (labels == 0).all()


def test_separated_blobs_are_separate_clusters_and_touching_cells_join() -> None:
    rng = np.random.default_rng(1)
    a, b = blob(rng, (0.0, 0.0, 0.0), 300), blob(rng, (5.0, 1.0, 0.0), 200)
    labels, n = cluster_labels(np.concatenate([a, b]), CC)
    assert n == 2
    assert len(set(labels[:300])) == 1 and len(set(labels[300:])) == 1
    assert labels[0] != labels[300]
    # a line of particles 0.2 m apart is one chain of touching cells
    line = np.column_stack([np.arange(0.0, 6.0, 0.2), np.zeros(30), np.zeros(30)])
    assert cluster_labels(line, CC)[1] == 1
    # the same line with a 2 m gap is two
    gap = line.copy()
    gap[15:, 0] += 2.0
    assert cluster_labels(gap, CC)[1] == 2


def test_headings_apart_at_one_place_are_two_clusters_and_the_heading_wraps() -> None:
    rng = np.random.default_rng(2)
    facing = blob(rng, (0.0, 0.0, 0.0), 200)
    opposite = blob(rng, (0.0, 0.0, np.pi), 200)
    assert cluster_labels(np.concatenate([facing, opposite]), CC)[1] == 2
    across = np.zeros((100, 3))
    across[:, 2] = np.where(np.arange(100) % 2 == 0, np.pi - 0.05, -np.pi + 0.05)
    across[:, :2] = rng.normal(0.0, 0.1, (100, 2))
    assert cluster_labels(across, CC)[1] == 1  # either side of ±π is one heading


def test_clustered_resampling_keeps_each_clusters_weight_and_gives_equal_budgets() -> None:
    rng = np.random.default_rng(3)
    poses = np.concatenate([blob(rng, (0, 0, 0), 600), blob(rng, (6, 0, 0), 400)])
    w = np.concatenate([np.full(600, 0.9 / 600), np.full(400, 0.1 / 400)])
    w[:600] *= rng.uniform(0.5, 1.5, 600)
    w[:600] *= 0.9 / w[:600].sum()
    labels, n = cluster_labels(poses, CC)
    idx, log_w, new_labels = clustered_resample(w, labels, n, 1000, rng, CC)
    assert idx.shape == (1000,) and np.isclose(np.exp(log_w).sum(), 1.0)
    before = cluster_weights(w, labels, n)
    after = cluster_weights(np.exp(log_w), new_labels, n)
    assert np.allclose(before, after)
    assert sorted(np.bincount(new_labels).tolist()) == [500, 500]  # α = 0: equal shares
    # with α = 1 the budgets follow the weights, as ordinary resampling's do
    prop = replace(CC, budget_exponent=1.0)
    _, _, lab = clustered_resample(w, labels, n, 1000, rng, prop)
    assert sorted(np.bincount(lab).tolist()) == [100, 900]


def test_a_cluster_below_the_pruning_weight_is_dropped() -> None:
    rng = np.random.default_rng(4)
    poses = np.concatenate([blob(rng, (0, 0, 0), 500), blob(rng, (6, 0, 0), 500)])
    w = np.concatenate([np.full(500, (1 - 1e-5) / 500), np.full(500, 1e-5 / 500)])
    labels, n = cluster_labels(poses, CC)
    idx, log_w, _ = clustered_resample(w, labels, n, 1000, rng, CC)
    assert (idx < 500).all() and np.allclose(log_w, -np.log(1000))


def test_within_cluster_ess_ignores_the_imbalance_between_clusters() -> None:
    labels = np.repeat([0, 1], 100)
    w = np.concatenate([np.full(100, 0.99 / 100), np.full(100, 0.01 / 100)])
    assert within_cluster_ess(w, labels, 2) == pytest.approx(200.0)
    assert 1.0 / np.dot(w, w) < 110.0  # the ordinary ESS would call for resampling


def test_modes_partition_the_particles_and_the_covering_cov_covers_them() -> None:
    rng = np.random.default_rng(5)
    poses = np.concatenate(
        [blob(rng, (0, 0, 0), 500), blob(rng, (8, 0, 0), 400), blob(rng, (0, 9, 1), 10)]
    )
    w = np.concatenate([np.full(500, 0.6 / 500), np.full(400, 0.39 / 400), np.full(10, 0.001)])
    labels, n = cluster_labels(poses, CC)
    modes = modes_of(poses, w, labels, n, CC)
    assert [round(m.weight, 3) for m in modes] == [0.6, 0.39]  # the light blob joins no mode
    assert np.isclose(sum(m.weight for m in modes), 0.99)
    assert np.allclose(modes[0].mean[:2], [0, 0], atol=0.05)
    assert np.allclose(modes[1].mean[:2], [8, 0], atol=0.05)
    assert is_ambiguous(modes)
    cov = covering_cov(modes, modes[0].mean)
    # the second mode, 8 m away with 39 % of the weight, widens x to about sqrt(0.39) * 8
    assert np.sqrt(cov[0, 0]) == pytest.approx(np.sqrt(0.39 / 0.99 * 64 + 0.01), rel=0.05)
    assert modes[0].position_std < 0.2


def test_one_mode_is_not_ambiguous_and_a_light_second_one_is_not_either() -> None:
    one = Mode(mean=np.zeros(3), cov=np.eye(3) * 0.01, weight=1.0)
    assert not is_ambiguous([one])
    light = Mode(mean=np.ones(3), cov=np.eye(3) * 0.01, weight=0.05)
    assert not is_ambiguous([replace(one, weight=0.95), light])


def test_the_comparison_sensor_blurs_the_sensor_to_the_resolution() -> None:
    sensor = RangeBearingSensor()
    blurred = comparison_sensor(sensor, CC)
    assert blurred.sigma_range == pytest.approx(np.hypot(sensor.sigma_range, CC.evidence_sigma_m))
    assert blurred.sigma_bearing > sensor.sigma_bearing
    assert blurred.outlier_prob == sensor.outlier_prob


def test_clusters_that_both_explain_the_readings_keep_their_weights() -> None:
    # Two hypotheses whose best particles fit equally: the particle evidence (here 3 : 1,
    # as from a tighter cloud or a luckier draw) does not move their totals.
    labels = np.repeat([0, 1], 100)
    prior = np.full(200, 1.0 / 200)
    post = np.concatenate([np.full(100, 0.75 / 100), np.full(100, 0.25 / 100)])
    post[:100] *= np.linspace(0.5, 1.5, 100)
    post[:100] *= 0.75 / post[:100].sum()
    score = np.zeros(200)
    score[[3, 150]] = 5.0
    new = reweigh_clusters(prior, post, labels, 2, score)
    assert np.isclose(new[:100].sum(), 0.5) and np.isclose(new[100:].sum(), 0.5)
    # inside a cluster the particles keep their own relative weights
    assert np.allclose(new[:100] / post[:100], new[0] / post[0])


def test_a_cluster_whose_best_particle_fails_the_readings_loses_its_weight() -> None:
    sensor = RangeBearingSensor()
    rng = np.random.default_rng(7)
    lm = np.array([[3.0, 0.0]])
    a, b = blob(rng, (0, 0, 0), 300), blob(rng, (0, 6, 0), 300)
    poses = np.concatenate([a, b])
    labels, n = cluster_labels(poses, CC)
    z = measure(np.array([0.0, 0.0, 0.0]), lm)  # read from the first blob's centre
    score = log_likelihood(poses, lm, z, comparison_sensor(sensor, CC))
    even = np.full(600, 1.0 / 600)
    new = reweigh_clusters(even, even, labels, n, score)
    assert float(new[labels == labels[0]].sum()) > 0.99 and np.isclose(new.sum(), 1.0)
    # one cluster: nothing to compare, the weights are the particles' own
    assert reweigh_clusters(even, even, np.zeros(600, dtype=np.int64), 1, score) is even


def test_a_clustered_filter_keeps_two_separated_hypotheses_and_says_ambiguous() -> None:
    # Two landmarks whose readings are the same from two poses (a mirror image): a belief
    # seeded on both keeps both, reports both and calls itself ambiguous.
    landmarks = LandmarkMap(ids=np.array([0, 1]), xy=np.array([[5.0, 0.0], [-5.0, 0.0]]))
    cfg = with_clusters(config_for_strategy("full", 1000), CC)
    rng = np.random.default_rng(8)
    loc = Localizer(
        cfg, landmarks=landmarks, beacons=BeaconMap.empty(), room=(-6, -3, 6, 3), rng=rng
    )
    left = blob(rng, (-2.0, 0.0, 0.0), 500)  # facing +x, landmark 0 at 7 m ahead
    right = blob(rng, (2.0, 0.0, np.pi), 500)  # facing -x, landmark 1 at 7 m ahead
    loc.reset(np.concatenate([left, right]))
    sensor = replace(cfg.sensor, max_range=10.0)
    loc.config = replace(cfg, sensor=sensor)
    results = []
    for _ in range(30):
        # the robot at (-2, 0, 0) reads landmark 0; from (2, 0, π) it would read landmark 1
        # the same: the reading names both (one ambiguous reading, two candidate rows)
        z = measure(np.array([-2.0, 0.0, 0.0]), landmarks.xy[:1])
        readings = LandmarkReadings(
            index=np.array([0, 1]), z=np.repeat(z, 2, axis=0), reading=np.array([0, 0])
        )
        results.append(loc.step(np.zeros(3), readings, BeaconReadings.none_detected(0)))
    last = results[-1]
    assert len(last.modes) == 2
    assert all(0.2 < m.weight < 0.8 for m in last.modes)
    assert last.health is Health.AMBIGUOUS
    # the reported covariance covers both: the modes are 4 m apart
    assert last.estimate.position_std > 1.5
    assert {round(float(m.mean[0])) for m in last.modes} == {-2, 2}


def test_every_step_of_a_clustered_run_makes_a_pose_report_that_decodes() -> None:
    # The modes a real run reports pass the bus's checks (a weight that rounded to
    # 1.0000000000000002 was refused as bad_pose_report on every step of every robot).
    from server.bus.bridge import pose_report
    from server.protocol.messages import PoseReport, decode, encode
    from server.service.session import Snapshot, snapshot_modes

    landmarks = LandmarkMap(ids=np.arange(4), xy=np.array([[4, 0], [-4, 0], [0, 4], [0, -4.0]]))
    cfg = with_clusters(config_for_strategy("full", 500))
    rng = np.random.default_rng(9)
    loc = Localizer(
        cfg, landmarks=landmarks, beacons=BeaconMap.empty(), room=(-5, -5, 5, 5), rng=rng
    )
    truth = np.array([1.0, 0.5, 0.3])
    multi = 0
    for k in range(60):
        z = measure(truth, landmarks.xy)
        seen = np.abs(z[:, 1]) < np.pi / 4
        readings = LandmarkReadings(index=np.flatnonzero(seen), z=z[seen])
        res = loc.step(np.zeros(3), readings, BeaconReadings.none_detected(0))
        multi += len(res.modes) > 1
        snap = Snapshot(
            robot_id="r1", seq=k + 1, t=0.1 * k, server_time=1.0, mean=res.estimate.mean,
            cov=res.estimate.cov, position_std=res.estimate.position_std,
            heading_std=res.estimate.heading_std, health=res.health.value,
            n_particles=res.n_particles, map_id="m", particles=np.zeros((0, 3)),
            modes=snapshot_modes(res),
        )  # fmt: skip
        back = decode(PoseReport, encode(pose_report(snap)))
        assert len(back.modes) == len(res.modes)
    assert multi > 0  # (the run did report several modes at some steps)
