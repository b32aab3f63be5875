"""Readings whose landmark is ambiguous (look-alike landmarks) and worlds built to alias.

A reading of a landmark that looks like several landmarks of the map is one reading with
one hypothesis row per candidate (``LandmarkReadings.reading``); its likelihood is the
equal-weight mixture over the rows. The symmetric world here has 8 landmarks in 4
look-alike pairs, 180° symmetric about the room centre, and a loop symmetric the same way:
from the mirror pose every reading is the same, so only an asymmetric cue tells the truth.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from beaconloc.evaluate import base_config, prepare
from clients.sim import SimConfig, simulate
from clients.sim.sensors import landmark_readings
from server.core.health import Health
from server.core.landmark_model import (
    RangeBearingSensor,
    group_log_mean_exp,
    group_rows,
    log_likelihood,
    log_likelihood_matrix,
    mixture_log_likelihood,
    peak_log_likelihood,
)
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    LocalizerConfig,
    StepResult,
    config_for_strategy,
)
from server.core.localizer_config import with_clusters
from server.core.maps import BeaconMap, LandmarkMap
from server.core.recovery import reading_candidates, sample_poses_from_readings
from server.protocol.scenario import Landmarks, Observations, Scenario

SENSOR = RangeBearingSensor(min_range=0.1)
NO_BEACONS = BeaconReadings.none_detected(0)

# --------------------------------------------------------------------------- the world

ROOM = (0.0, 0.0, 12.0, 8.0)
CENTRE = np.array([6.0, 4.0])
LOOP = ((2.0, 2.0), (10.0, 2.0), (10.0, 6.0), (2.0, 6.0))
"""Symmetric about CENTRE under a 180° turn: the mirror of the robot is on it too."""
BASE = np.array([[3.5, 0.6], [7.2, 0.9], [11.4, 2.6], [8.6, 3.9]])
CUE = np.array([1.2, 7.4])
"""A landmark without a twin (appearance of its own)."""


def symmetric_world(n_steps: int, seed: int, *, cue_from: int | None = None) -> Scenario:
    """The aliasing world; with ``cue_from``, the unique landmark at CUE, seen from that
    step on (before it, as if covered). Landmarks 0-3 and 4-7 are twins (4+i mirrors i)."""
    config = SimConfig(
        room=ROOM,
        waypoints=LOOP,
        n_steps=n_steps,
        n_landmarks=1,
        n_beacons=0,
        landmark_min_spacing=0.1,
    )
    sc = simulate(config, seed)
    xy = np.vstack([BASE, 2.0 * CENTRE - BASE])
    appearance = np.concatenate([np.arange(4), np.arange(4)])
    if cue_from is not None:
        xy = np.vstack([xy, CUE])
        appearance = np.append(appearance, 8)
    n = xy.shape[0]
    ids = np.arange(n, dtype=np.int64)
    landmarks = Landmarks(
        ids=ids,
        xyz=np.column_stack([xy, np.full(n, np.nan)]),
        appearance=appearance.astype(np.int64),
    )
    assert sc.groundtruth is not None
    obs = landmark_readings(
        sc.groundtruth.poses, ids, xy, config, np.random.default_rng(seed + 1000)
    )
    if cue_from is not None:
        keep = (obs.landmark_id != 8) | (obs.step >= cue_from)
        obs = Observations(
            step=obs.step[keep],
            landmark_id=obs.landmark_id[keep],
            range=obs.range[keep],
            bearing=obs.bearing[keep],
        )
    return replace(sc, landmarks=landmarks, observations=obs)


def mode_masses(loc: Localizer, truth_xy: np.ndarray, radius: float = 1.0) -> tuple[float, float]:
    """Weight within ``radius`` of the truth and of its mirror image."""
    assert loc.poses is not None
    w = np.exp(loc.log_w)
    near_truth = np.hypot(*(loc.poses[:, :2] - truth_xy).T) < radius
    near_mirror = np.hypot(*(loc.poses[:, :2] - (2.0 * CENTRE - truth_xy)).T) < radius
    return float(w[near_truth].sum()), float(w[near_mirror].sum())


# --------------------------------------------------------------------------- API


def test_reading_must_have_one_value_per_row() -> None:
    with pytest.raises(ValueError, match="reading has shape"):
        LandmarkReadings(index=np.arange(3), z=np.ones((3, 2)), reading=np.arange(2))


def test_group_rows_orders_rows_by_reading() -> None:
    order, starts, counts = group_rows(np.array([5, 2, 5, 9, 2, 5]))
    np.testing.assert_array_equal(order, [1, 4, 0, 2, 5, 3])
    np.testing.assert_array_equal(starts, [0, 2, 5])
    np.testing.assert_array_equal(counts, [2, 3, 1])
    empty = group_rows(np.zeros(0, dtype=np.int64))
    assert [a.shape for a in empty] == [(0,), (0,), (0,)]


def test_group_log_mean_exp_is_stable_far_from_zero() -> None:
    ll = np.array([[-1000.0, -1000.0 + math.log(3.0), 5.0], [800.0, 800.0, -np.inf]])
    out = group_log_mean_exp(ll, np.array([0, 2]), np.array([2, 1]))
    np.testing.assert_allclose(out[:, 0], [-1000.0 + math.log(2.0), 800.0], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(out[:, 1], [5.0, -np.inf])


def hand_log_p(pose: np.ndarray, lm: np.ndarray, z: np.ndarray, s: RangeBearingSensor) -> float:
    """log((1-ε) N + ε U) of one reading, in float64, from the model's definition."""
    dx, dy = lm[0] - pose[0], lm[1] - pose[1]
    r = math.hypot(dx, dy)
    db = math.atan2(dy, dx) - pose[2] - z[1]
    d2 = ((r - z[0]) / s.sigma_range) ** 2 + 2.0 * (1.0 - math.cos(db)) / s.sigma_bearing**2
    gauss = (1.0 - s.outlier_prob) / (2.0 * math.pi * s.sigma_range * s.sigma_bearing)
    floor = s.outlier_prob / ((s.max_range - s.min_range) * s.fov)
    return math.log(gauss * math.exp(-0.5 * d2) + floor)


def test_mixture_likelihood_and_fit_equal_the_hand_computed_values() -> None:
    # A poster at (3, 0) and its twin at (3, 2); a unique landmark at (4, -1).
    lm = np.array([[3.0, 0.0], [3.0, 2.0], [4.0, -1.0]])
    truth = np.array([0.0, 0.0, 0.0])
    z_poster = np.array([3.0, 0.0])
    z_unique = np.array([math.hypot(4.0, 1.0), math.atan2(-1.0, 4.0)])
    poses = np.array([truth, [0.0, 2.0, 0.0], [0.01, 1.0, 0.3], [0.004, -0.003, 0.01]])
    index = np.array([0, 1, 2])
    z = np.vstack([z_poster, z_poster, z_unique])
    reading = np.array([7, 7, 3])
    ll, n_readings = mixture_log_likelihood(poses, lm[index], z, reading, SENSOR)
    assert n_readings == 2
    hand = [
        math.log(
            0.5 * math.exp(hand_log_p(x, lm[0], z_poster, SENSOR))
            + 0.5 * math.exp(hand_log_p(x, lm[1], z_poster, SENSOR))
        )
        + hand_log_p(x, lm[2], z_unique, SENSOR)
        for x in poses
    ]
    np.testing.assert_allclose(ll, hand, rtol=0, atol=2e-3)  # float32 inside
    # The twin's pose explains the poster as well as the truth does (mixture), not the
    # unique landmark; so its likelihood is the truth's less about one reading's worth.
    assert ll[0] - ll[1] > 10.0

    loc = Localizer(
        LocalizerConfig(
            n_particles=4,
            sensor=SENSOR,
            beacon_init=False,
            beacon_respread=False,
            resample_ess_fraction=0.0,  # keep the weights to look at them
        ),
        landmarks=LandmarkMap.from_arrays([10, 11, 12], lm),
        beacons=BeaconMap.empty(),
        room=(-5.0, -5.0, 5.0, 5.0),
        rng=np.random.default_rng(0),
    )
    loc.reset(poses)
    res = loc.step(None, LandmarkReadings(index=index, z=z, reading=reading), NO_BEACONS)
    expected_fit = math.exp((max(hand) - 2 * peak_log_likelihood(SENSOR)) / 2)
    assert res.fit == pytest.approx(expected_fit, rel=5e-3)  # two readings, not three rows
    np.testing.assert_allclose(
        loc.log_w, np.array(hand) - np.logaddexp.reduce(hand), rtol=0, atol=4e-3
    )


def test_mixture_of_single_rows_is_the_plain_likelihood() -> None:
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.uniform(0, 5, (50, 2)), rng.uniform(-3, 3, 50)])
    lm = rng.uniform(0, 5, (4, 2))
    z = np.column_stack([rng.uniform(0.5, 4, 4), rng.uniform(-0.7, 0.7, 4)])
    plain = log_likelihood(poses, lm, z, SENSOR)
    ll, n_readings = mixture_log_likelihood(poses, lm, z, np.array([3, 1, 2, 0]), SENSOR)
    assert n_readings == 4
    np.testing.assert_array_equal(ll, plain)
    # the grouped arithmetic itself, on one row per group, agrees to float precision
    llm = log_likelihood_matrix(poses, lm, z, SENSOR)
    grouped = group_log_mean_exp(llm, np.arange(4), np.ones(4, dtype=np.int64)).sum(axis=1)
    np.testing.assert_allclose(grouped, plain, rtol=0, atol=1e-4)


def make_plain_run(
    reading_of: np.ndarray | None,
) -> list[tuple[np.ndarray, np.ndarray, float | None, int]]:
    sc = simulate(SimConfig(n_steps=250, n_beacons=0), seed=5)
    prepared = prepare(sc)
    cfg = config_for_strategy("full", 500, base=base_config(sc))
    loc = Localizer(
        cfg,
        landmarks=prepared.landmarks,
        beacons=BeaconMap.empty(),
        room=sc.room,
        rng=np.random.default_rng(3),
    )
    out = []
    for k in range(sc.n_steps):
        r = prepared.readings[k]
        if reading_of is not None:
            r = LandmarkReadings(index=r.index, z=r.z, reading=reading_of[: r.index.shape[0]])
        res = loc.step(sc.odometry[k] if k else None, r, NO_BEACONS)
        assert loc.poses is not None
        out.append((loc.poses.copy(), loc.log_w.copy(), res.fit, res.injected))
    return out


def test_all_distinct_readings_step_bit_identically_to_plain_readings() -> None:
    plain = make_plain_run(None)
    distinct = make_plain_run(np.arange(100, 0, -1))  # distinct, not in row order
    assert sum(injected for *_, injected in plain) > 0  # the injection path ran too
    for (p0, w0, f0, i0), (p1, w1, f1, i1) in zip(plain, distinct, strict=True):
        np.testing.assert_array_equal(p0, p1)
        np.testing.assert_array_equal(w0, w1)
        assert (f0, i0) == (f1, i1)


# --------------------------------------------------------------------------- recovery


def twin_readings() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two readings from (2, 2, 0) in the symmetric world, each of a look-alike pair:
    rows (landmark xy, z, reading), and the true pose."""
    truth = np.array([2.0, 2.0, 0.0])
    seen = BASE[[0, 3]]  # (3.5, 0.6) and (8.6, 3.9): both in view facing +x
    z = np.column_stack([np.hypot(*(seen - truth[:2]).T), np.arctan2(*(seen - truth[:2]).T[::-1])])
    lm = np.vstack([seen[0], 2 * CENTRE - seen[0], seen[1], 2 * CENTRE - seen[1]])
    return lm, np.repeat(z, 2, axis=0), np.array([0, 0, 1, 1]), truth


def test_candidate_weights_are_target_over_proposal() -> None:
    lm, z, reading, _ = twin_readings()
    poses, log_w = reading_candidates(lm, z, SENSOR, 300, np.random.default_rng(2), reading=reading)
    llm = log_likelihood_matrix(poses, lm, z, SENSOR)
    counts = np.array([2, 2, 2, 2])
    target = np.zeros(poses.shape[0])
    proposal = np.zeros(poses.shape[0])
    for g in (0, 1):
        rows = np.flatnonzero(reading == g)
        target += np.log(np.mean(np.exp(llm[:, rows]), axis=1))
    for row in range(4):  # (1/G) Σ_g (1/C_g) Σ_c p(z_c | x, l_c) / (2π r_c)
        proposal += 0.5 / counts[row] * np.exp(llm[:, row]) / (2 * math.pi * z[row, 0])
    diff = log_w - (target - np.log(proposal))
    assert np.ptp(diff) < 1e-9  # equal up to one constant


def test_reset_from_twin_readings_covers_both_modes_and_a_unique_reading_picks_one() -> None:
    lm, z, reading, truth = twin_readings()
    rng = np.random.default_rng(4)
    # Many candidates: the target is sharp (8 mm, 1°), and with the default 4096 only a
    # handful land near each mode, which leaves the split to chance (0.2-0.7 over seeds).
    poses = sample_poses_from_readings(
        lm, z, SENSOR, 2000, rng, reading=reading, n_candidates=65536
    )
    near_truth = np.hypot(*(poses[:, :2] - truth[:2]).T) < 0.2
    near_mirror = np.hypot(*(poses[:, :2] - (2 * CENTRE - truth[:2])).T) < 0.2
    assert near_truth.mean() + near_mirror.mean() > 0.95
    assert 0.4 < near_truth.mean() < 0.6  # equally good explanations; 0.41-0.52 measured
    # A third, unique landmark (no twin) is seen too: only the truth explains it.
    unique = np.array([[4.0, 3.5]])
    dz = unique[0] - truth[:2]
    z3 = np.vstack([z, [math.hypot(*dz), math.atan2(dz[1], dz[0])]])
    poses = sample_poses_from_readings(
        np.vstack([lm, unique]), z3, SENSOR, 2000, rng, reading=np.array([0, 0, 1, 1, 2])
    )
    assert (np.hypot(*(poses[:, :2] - truth[:2]).T) < 0.2).mean() > 0.95


# --------------------------------------------------------------------------- prepare


def test_prepare_gives_the_filter_the_appearance_not_the_landmark() -> None:
    sc = symmetric_world(300, 3)
    prepared = prepare(sc)
    obs = sc.observations
    assert prepared.ambiguous_readings == len(obs.step) > 100
    assert prepared.unknown_landmark_readings == 0
    for k in (0, 100, 250):
        r = prepared.readings[k]
        seen = obs.landmark_id[obs.step == k]
        assert r.reading is not None and np.unique(r.reading).shape[0] == seen.shape[0]
        # each reading lists the seen landmark and its twin, in map order
        expected = np.concatenate([np.sort([i, (i + 4) % 8]) for i in seen.tolist()])
        np.testing.assert_array_equal(r.index, expected)
        np.testing.assert_array_equal(r.z[::2], r.z[1::2])
    unique = replace(sc, landmarks=replace(sc.landmarks, appearance=None))
    plain = prepare(unique)
    assert plain.ambiguous_readings == 0
    assert all(r.reading is None for r in plain.readings)
    np.testing.assert_array_equal(plain.readings[100].index, obs.landmark_id[obs.step == 100])


# --------------------------------------------------------------------------- the world


def run_world(
    sc: Scenario,
    seed: int,
    *,
    start_at_truth: bool,
    n_particles: int = 2000,
    blackouts: tuple[int, ...] = (),
    results: list[StepResult] | None = None,
    clustered: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run ``full`` without beacons (holding several hypotheses if ``clustered``); per step:
    error of the estimate, position_std, weight near the truth and near its mirror (and
    each step's result into ``results``)."""
    prepared = prepare(sc)
    assert sc.groundtruth is not None
    gt = sc.groundtruth.poses
    cfg = config_for_strategy("full", n_particles, base=base_config(sc))
    if clustered:
        cfg = with_clusters(cfg)
    rng = np.random.default_rng(seed)
    loc = Localizer(
        cfg, landmarks=prepared.landmarks, beacons=BeaconMap.empty(), room=sc.room, rng=rng
    )
    if start_at_truth:
        loc.reset(gt[0] + rng.normal(0.0, [0.05, 0.05, 0.02], (n_particles, 3)))
    n = sc.n_steps
    err, std, truth_mass, mirror_mass = (np.zeros(n) for _ in range(4))
    for k in range(n):
        readings = prepared.readings[k]
        if any(a <= k < a + 80 for a in blackouts):  # 8 s with nothing in view
            readings = LandmarkReadings.empty()
        res = loc.step(sc.odometry[k] if k else None, readings, NO_BEACONS)
        err[k] = np.hypot(*(res.estimate.mean[:2] - gt[k, :2]))
        std[k] = res.estimate.position_std
        truth_mass[k], mirror_mass[k] = mode_masses(loc, gt[k, :2])
        if results is not None:
            results.append(res)
    return err, std, truth_mass, mirror_mass


@pytest.mark.parametrize("world_seed", [3, 4])
def test_symmetric_world_tracked_from_the_true_start_stays_on_the_true_mode(
    world_seed: int,
) -> None:
    sc = symmetric_world(1500, world_seed)
    err, std, _, mirror = run_world(sc, seed=0, start_at_truth=True)
    assert err.max() < 0.3  # measured 0.058-0.096 m
    assert mirror.max() < 0.01  # measured 0
    assert std.max() < 0.3


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_uniform_start_splits_over_both_modes_until_a_unique_landmark_resolves(
    seed: int,
) -> None:
    cue_from = 900  # the robot passes the cue once a lap, at steps ~950-1080 here
    sc = symmetric_world(1200, 3, cue_from=cue_from)
    err, std, truth, mirror = run_world(sc, seed=seed, start_at_truth=False)
    # Sensor resetting draws from every hypothesis: within the first 10 s both explanations
    # hold weight at once (how the weight splits, and when, is left to chance: a fresh
    # cloud injects at its first readings, which may be a single landmark's ring).
    both = np.minimum(truth[:101], mirror[:101])
    assert both.max() > 0.02 and std[: int(np.argmax(both)) + 1].max() > 3.0
    # Once the unique landmark is in view, only the truth survives (on every seed,
    # including those that had settled on the mirror).
    assert err[cue_from + 200 :].max() < 0.2
    assert truth[cue_from + 200 :].min() > 0.95


@pytest.mark.xfail(
    strict=True,
    reason="known failure mode of one cloud (issue 12): full cannot hold two equally good "
    "modes; within 5-10 s one wins at random, so the cloud looks confident before any cue "
    "(on the mirror with position_std 0.03 m at step 850 on 3 of seeds 0-5). The clustered "
    "belief holds both (the test below); full keeps one cloud until it is as good everywhere",
)
def test_one_cloud_stays_bimodal_until_the_cue() -> None:
    cue_from = 600
    sc = symmetric_world(cue_from, 3, cue_from=cue_from)
    for seed in (0, 1, 2):
        _, std, _, _ = run_world(sc, seed=seed, start_at_truth=False)
        assert std[100:cue_from].min() > 1.0


def test_uniform_start_stays_bimodal_until_the_cue() -> None:
    # The clustered belief keeps both modes, reports both, and says it is ambiguous.
    cue_from = 600
    sc = symmetric_world(cue_from, 3, cue_from=cue_from)
    for seed in (0, 1, 2):
        results: list[StepResult] = []
        _, std, truth, mirror = run_world(
            sc, seed=seed, start_at_truth=False, results=results, clustered=True
        )
        assert std[100:cue_from].min() > 1.0
        assert np.minimum(truth, mirror)[100:cue_from].min() > 0.1  # measured 0.2-0.5
        held = results[100:cue_from]
        assert all(len(r.modes) >= 2 for r in held)
        assert sum(r.health is Health.AMBIGUOUS for r in held) >= 0.9 * len(held)


def test_the_cue_resolves_a_bimodal_belief_onto_the_truth() -> None:
    cue_from = 900  # the robot passes the cue once a lap, at steps ~950-1080 here
    sc = symmetric_world(1200, 3, cue_from=cue_from)
    for seed in (0, 2):  # (both stay bimodal until the cue)
        results: list[StepResult] = []
        err, _, truth, _ = run_world(
            sc, seed=seed, start_at_truth=False, results=results, clustered=True
        )
        assert min(len(r.modes) for r in results[100:cue_from]) >= 2
        assert err[cue_from + 200 :].max() < 0.2
        assert truth[cue_from + 200 :].min() > 0.95
        assert all(len(r.modes) == 1 for r in results[cue_from + 200 :])


def test_tracking_through_blackouts_stays_on_the_true_mode() -> None:
    # Was a failure mode (issue 12): after 8 s without readings the first readings
    # collapsed the wide cloud onto a few offset particles (0.2 m off at a 3 cm spread);
    # the next readings then went unexplained, sensor resetting drew half its particles
    # at the mirror, and the mirror won (max error 9 m on seed 0). Fixed by tempering
    # the likelihood (LocalizerConfig.temper_ess_fraction) and by keeping a trusted cloud
    # until three frames contradict it.
    sc = symmetric_world(1500, 3)
    for seed in (0, 1, 2):
        err, _, _, _ = run_world(sc, seed=seed, start_at_truth=True, blackouts=(400, 900))
        assert err.max() < 1.0
