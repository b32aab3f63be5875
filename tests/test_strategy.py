"""Each branch of the beacon strategy control and of the recovery parts, one test each."""

from dataclasses import replace

import numpy as np
import pytest

from server.core.beacon_model import IrBeaconModel, RadioBeaconModel, beacon_log_likelihood
from server.core.health import Health, HealthConfig, classify_health
from server.core.kld import KldConfig
from server.core.landmark_model import RangeBearingSensor, measure
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.particles import uniform_in_disc
from server.core.recovery import AugmentedMcl, sample_poses_from_readings

ROOM = (0.0, 0.0, 16.0, 12.0)
BEACONS = BeaconMap.from_arrays(
    ("b0", "b1"), np.array([[4.0, 4.0], [12.0, 8.0]]), np.array([1.0, 1.5]), ("ir", "ir")
)
LANDMARKS = LandmarkMap.from_arrays(np.arange(3), np.array([[8.0, 6.0], [10.0, 3.0], [6.0, 9.0]]))
NO_READINGS = LandmarkReadings.empty()


def detect(*rows: int) -> BeaconReadings:
    mask = np.zeros(len(BEACONS), dtype=bool)
    mask[list(rows)] = True
    return BeaconReadings(detected=mask, rssi=np.full(len(BEACONS), np.nan))


def make(strategy: str = "paper", n: int = 2000, seed: int = 0, **kw: object) -> Localizer:
    cfg = replace(config_for_strategy(strategy, n), **kw)  # type: ignore[arg-type]
    return Localizer(
        cfg, landmarks=LANDMARKS, beacons=BEACONS, room=ROOM, rng=np.random.default_rng(seed)
    )


def cross_cloud(center: tuple[float, float], a: float, n: int = 2000) -> np.ndarray:
    """Particles at centre ± a along x and y: position_std is exactly a / sqrt(2)."""
    offsets = np.array([[a, 0.0], [-a, 0.0], [0.0, a], [0.0, -a]])
    xy = np.asarray(center) + np.tile(offsets, (n // 4, 1))
    return np.column_stack([xy, np.full(len(xy), 0.3)])


def test_initialization_without_beacon_is_uniform_over_room() -> None:
    loc = make()
    res = loc.step(None, NO_READINGS, detect())
    assert res.initialized == "room"
    p = loc.poses
    assert p is not None
    assert p[:, 0].min() < 1.0 and p[:, 0].max() > 15.0
    assert p[:, 1].min() < 1.0 and p[:, 1].max() > 11.0
    assert res.estimate.position_std > 3.0


def test_initialization_with_beacon_is_inside_its_disc() -> None:
    loc = make()
    res = loc.step(None, NO_READINGS, detect(1))
    assert res.initialized == "beacon:b1"
    p = loc.poses
    assert p is not None
    d = np.hypot(p[:, 0] - 12.0, p[:, 1] - 8.0)
    assert np.all(d <= 1.5)
    assert d.max() > 1.4  # the whole disc, not a point


def test_none_strategy_ignores_detected_beacon_at_start() -> None:
    res = make("none").step(None, NO_READINGS, detect(0))
    assert res.initialized == "room"


@pytest.mark.parametrize(("std", "fires"), [(0.49, False), (0.51, True)])
def test_consistency_respread_fires_past_half_radius_and_not_before(
    std: float, fires: bool
) -> None:
    loc = make()
    cloud = cross_cloud((4.2, 4.1), std * np.sqrt(2))
    loc.reset(cloud)
    res = loc.step(None, NO_READINGS, detect(0))
    assert res.estimate.position_std == pytest.approx(std)
    assert (res.respread == "b0") is fires
    p = loc.poses
    assert p is not None
    if fires:
        assert not np.array_equal(p, cloud)
        assert np.all(np.hypot(p[:, 0] - 4.0, p[:, 1] - 4.0) <= 1.0)
    else:
        assert np.array_equal(p, cloud)


def test_respread_places_all_particles_in_scope_and_reports_last_mean() -> None:
    loc = make()
    loc.reset(cross_cloud((4.6, 3.2), 2.0))
    res = loc.step(None, NO_READINGS, detect(0))
    assert res.respread == "b0"
    p = loc.poses
    assert p is not None
    assert np.all(np.hypot(p[:, 0] - 4.0, p[:, 1] - 4.0) <= 1.0)
    # The paper's reading: the pose reported for this step is the last (pre-spread) mean.
    assert np.allclose(res.estimate.mean[:2], [4.6, 3.2])
    # Headings are kept from the previous set (all were 0.3).
    assert np.allclose(p[:, 2], 0.3)


def test_no_respread_without_detection_or_when_disabled() -> None:
    loc = make()
    loc.reset(cross_cloud((4.0, 4.0), 3.0))
    assert loc.step(None, NO_READINGS, detect()).respread is None
    off = make(beacon_respread=False)
    off.reset(cross_cloud((4.0, 4.0), 3.0))
    assert off.step(None, NO_READINGS, detect(0)).respread is None


def test_respread_uses_detected_beacon_nearest_the_estimate() -> None:
    loc = make()
    loc.reset(cross_cloud((11.0, 8.0), 3.0))
    assert loc.step(None, NO_READINGS, detect(0, 1)).respread == "b1"


def test_full_respreads_only_when_the_cloud_contradicts_the_detection() -> None:
    # Spread wider than half the radius but centred on the detected beacon: consistent.
    consistent = make("full")
    consistent.reset(cross_cloud((4.0, 4.0), 0.9))
    assert consistent.step(None, NO_READINGS, detect(0)).respread is None
    # The same spread far from the detected beacon: the detection contradicts the cloud --
    # on two consecutive steps (one detection may be false), and then half the particles
    # are re-drawn in the scope; the rest of the cloud stays, to be weighed by what follows.
    wrong = make("full")
    wrong.reset(cross_cloud((9.0, 6.0), 0.9))
    assert wrong.step(None, NO_READINGS, detect(0)).respread is None
    assert wrong.step(None, NO_READINGS, detect(0)).respread == "b0"
    p = wrong.poses
    assert p is not None
    inside = np.hypot(p[:, 0] - 4.0, p[:, 1] - 4.0) <= 1.0
    assert inside.sum() == len(p) // 2


def test_full_keeps_a_trusted_cloud_until_three_frames_contradict_it() -> None:
    truth = np.array([7.0, 4.0, 0.6])
    readings = LandmarkReadings(index=np.arange(3), z=measure(truth, LANDMARKS.xy))
    loc = make("full", n=1000)
    loc.reset(np.tile(truth, (1000, 1)))
    assert loc.step(np.zeros(3), readings, detect()).injected == 0  # explained: trusted
    moved = np.array([12.0, 9.0, -2.0])  # kidnapped: the readings now contradict the cloud
    kidnapped = LandmarkReadings(index=np.arange(3), z=measure(moved, LANDMARKS.xy))
    injected = [loc.step(np.zeros(3), kidnapped, detect()).injected > 0 for _ in range(3)]
    assert injected == [False, False, True]


def test_full_does_not_respread_a_cloud_that_explains_the_landmark_readings() -> None:
    # A detection of a beacon the cloud is far from, while the cloud explains what the
    # landmark sensor sees: the detection is the odd one out (a false detection).
    truth = np.array([9.0, 6.0, 0.3])
    readings = LandmarkReadings(index=np.arange(3), z=measure(truth, LANDMARKS.xy))
    cloud = cross_cloud((9.0, 6.0), 1.5)
    cloud[::4] = truth  # the cloud is wide (std > r/2) but holds the true pose
    loc = make("full")
    loc.reset(cloud)
    for _ in range(4):
        assert loc.step(None, readings, detect(0)).respread is None


def test_kld_switch_adapts_the_particle_count() -> None:
    loc = make("paper", n=2000, kld=KldConfig(n_min=100))
    truth = np.array([7.0, 4.0, 0.6])
    z = measure(truth, LANDMARKS.xy)
    loc.reset(np.tile(truth, (2000, 1)) + np.random.default_rng(0).normal(0, 0.01, (2000, 3)))
    for _ in range(3):
        res = loc.step(np.zeros(3), LandmarkReadings(index=np.arange(3), z=z), detect())
    assert res.resampled and res.n_particles < 500


def test_beacon_likelihood_detection_pulls_in_and_absence_pushes_out() -> None:
    pos = np.array([[4.0, 4.0], [4.5, 4.0], [6.0, 4.0], [12.0, 8.0]])
    ir, radio = IrBeaconModel(), RadioBeaconModel()
    seen = beacon_log_likelihood(
        pos, BEACONS, np.array([True, False]), np.full(2, np.nan), ir=ir, radio=radio
    )
    assert seen[0] > seen[2] + 3 and seen[1] > seen[2] + 3
    assert seen[3] < seen[2]  # inside b1 but b1 not detected
    unseen = beacon_log_likelihood(
        pos, BEACONS, np.array([False, False]), np.full(2, np.nan), ir=ir, radio=radio
    )
    assert unseen[2] > unseen[0] + 2


def test_radio_rssi_likelihood_peaks_at_the_matching_distance() -> None:
    radio = RadioBeaconModel()
    beacons = BeaconMap.from_arrays(("r",), np.array([[0.0, 0.0]]), np.array([5.0]), ("radio",))
    d = np.linspace(0.5, 8.0, 200)
    pos = np.column_stack([d, np.zeros_like(d)])
    rssi = float(radio.mean_rssi(np.array([3.0]))[0])
    ll = beacon_log_likelihood(
        pos, beacons, np.array([True]), np.array([rssi]), ir=IrBeaconModel(), radio=radio
    )
    assert abs(d[np.argmax(ll)] - 3.0) < 0.1
    miss = beacon_log_likelihood(
        pos, beacons, np.array([False]), np.array([np.nan]), ir=IrBeaconModel(), radio=radio
    )
    assert miss[-1] > miss[0]  # not hearing it is likelier far away


def test_sensor_resetting_draws_poses_that_explain_two_readings() -> None:
    rng = np.random.default_rng(3)
    truth = np.array([7.0, 4.0, 0.6])
    lms = LANDMARKS.xy[:2]
    sensor = RangeBearingSensor()
    z = measure(truth, lms)
    poses = sample_poses_from_readings(lms, z, sensor, 500, rng)
    err = np.hypot(poses[:, 0] - truth[0], poses[:, 1] - truth[1])
    assert np.median(err) < 0.1
    one = sample_poses_from_readings(lms[:1], z[:1], sensor, 500, rng)
    r = np.hypot(one[:, 0] - lms[0, 0], one[:, 1] - lms[0, 1])
    assert np.allclose(r, z[0, 0], atol=0.05)  # one reading: a circle around the landmark
    assert np.hypot(*(one[:, :2] - truth[:2]).T).max() > 2.0


def test_full_strategy_recovers_a_lost_filter_from_readings() -> None:
    truth = np.array([7.0, 4.0, 0.6])
    z = measure(truth, LANDMARKS.xy)
    loc = make("full", n=1000)
    loc.reset(np.tile([14.0, 10.0, -2.0], (1000, 1)))  # confidently wrong
    readings = LandmarkReadings(index=np.arange(3), z=z)
    # A cloud that has never explained a reading has nothing to keep: injection at once.
    first = loc.step(np.zeros(3), readings, detect())
    assert first.injected > 0
    for _ in range(5):
        res = loc.step(np.zeros(3), readings, detect())
    assert np.hypot(*(res.estimate.mean[:2] - truth[:2])) < 0.1
    paper = make("paper", n=1000)
    paper.reset(np.tile([14.0, 10.0, -2.0], (1000, 1)))
    for _ in range(5):
        stuck = paper.step(np.zeros(3), readings, detect())
    assert stuck.injected == 0 and np.hypot(*(stuck.estimate.mean[:2] - truth[:2])) > 5.0


def test_augmented_mcl_injects_only_after_a_drop() -> None:
    mcl = AugmentedMcl(alpha_slow=0.01, alpha_fast=0.3)
    # A fit that fluctuates by a factor of 3 step to step is noise, not a kidnap.
    assert all(mcl.update(0.15 if k % 2 else 0.45) == 0.0 for k in range(200))
    fractions = [mcl.update(1e-5) for _ in range(6)]
    assert fractions[0] == 0.0  # one bad step is not enough
    assert fractions[-1] > 0.5 and np.all(np.diff(fractions[1:]) > 0)
    thrun = AugmentedMcl(alpha_slow=0.01, alpha_fast=0.3, ratio_threshold=1.0)
    thrun.update(0.3)
    assert thrun.update(0.1) > 0.0  # Thrun's rule reacts to any dip


def test_health_states() -> None:
    cfg = HealthConfig()
    assert (
        classify_health(position_std=0.05, fit=0.3, ess_fraction=0.5, config=cfg) is Health.TRACKING
    )
    assert (
        classify_health(position_std=0.8, fit=0.3, ess_fraction=0.5, config=cfg) is Health.UNCERTAIN
    )
    assert classify_health(position_std=5.0, fit=None, ess_fraction=0.5, config=cfg) is Health.LOST
    assert classify_health(position_std=0.05, fit=1e-6, ess_fraction=0.5, config=cfg) is Health.LOST


def test_unknown_strategy_is_rejected() -> None:
    with pytest.raises(ValueError, match="unknown strategy"):
        config_for_strategy("magic", 10)  # type: ignore[arg-type]


def test_same_seed_same_result() -> None:
    def run(seed: int) -> np.ndarray:
        loc = make("full", n=500, seed=seed)
        z = measure(np.array([7.0, 4.0, 0.6]), LANDMARKS.xy)
        for _ in range(3):
            res = loc.step(
                np.array([0.01, 0.0, 0.0]), LandmarkReadings(index=np.arange(3), z=z), detect()
            )
        return res.estimate.mean

    assert np.array_equal(run(1), run(1))
    assert not np.array_equal(run(1), run(2))


def test_radio_beacon_uses_its_own_rssi_model_from_the_map() -> None:
    default = RadioBeaconModel()  # tx -40 dBm at 1 m
    params = np.array([[-60.0, 2.0, 3.0]])  # this beacon is 20 dB weaker
    own = BeaconMap.from_arrays(("r",), np.array([[0.0, 0.0]]), np.array([5.0]), ("radio",), params)
    d = np.linspace(0.3, 6.0, 300)
    pos = np.column_stack([d, np.zeros_like(d)])
    rssi = -60.0 - 20.0 * np.log10(2.0)  # what this beacon reads at 2 m
    ll = beacon_log_likelihood(
        pos, own, np.array([True]), np.array([rssi]), ir=IrBeaconModel(), radio=default
    )
    assert abs(d[np.argmax(ll)] - 2.0) < 0.1


def test_radio_likelihood_stays_finite_for_any_parameters() -> None:
    """Issue 11 item 2: within the bounds (tx −100…30 dBm, exponent 1…6, σ 0.1…20 dB,
    radius ≤ 100 m, ±10 km) and far outside them (tx −1e308, exponent 1e308, σ 1e-300)
    the log-likelihood is finite for every particle: no NaN reaches the weights."""
    rng = np.random.default_rng(0)
    positions = np.vstack([rng.uniform(-10, 10, (200, 2)), [[3.0, 4.0], [1e4, -1e4]]])
    corners = [
        (tx, n, s, r)
        for tx in (-100.0, 30.0)
        for n in (1.0, 6.0)
        for s in (0.1, 20.0)
        for r in (0.01, 100.0)
    ]
    absurd = [(-1e308, 1e308, 1e-300, 5.0), (1e308, 1e-308, 1e308, 1e-300), (0.0, 0.0, 0.0, 1.0)]
    for tx, n, sigma, radius in corners + absurd:
        beacons = BeaconMap.from_arrays(
            ("b",), [[3.0, 4.0]], [radius], ("radio",), [[tx, n, sigma]]
        )
        for detected, rssi in ((False, np.nan), (True, np.nan), (True, -200.0), (True, 50.0)):
            out = beacon_log_likelihood(
                positions,
                beacons,
                np.array([detected]),
                np.array([rssi]),
                ir=IrBeaconModel(),
                radio=RadioBeaconModel(),
            )
            assert np.isfinite(out).all(), (tx, n, sigma, radius, detected, rssi)


def test_mode_estimate_reports_the_mean_of_a_diffuse_cloud_and_a_mode_of_two() -> None:
    """Issue 12: a cloud spread over a beacon's disc has a densest cell that wanders from
    step to step; the estimate must not wander with it. Two compact clusters still give
    the heavier one, not the empty middle."""
    rng = np.random.default_rng(5)
    n = 4000
    loc = make("full", n=n)
    centre = np.array([8.0, 6.0])
    disc = np.column_stack([uniform_in_disc(centre, 1.7, n, rng), rng.uniform(-3, 3, n)])
    estimates = []
    for seed in range(5):
        loc.reset(disc)
        loc.rng = np.random.default_rng(seed)
        estimates.append(loc.step(np.zeros(3), NO_READINGS, detect()).estimate.mean[:2])
    assert np.hypot(*(np.array(estimates) - centre).T).max() < 0.15

    left = np.column_stack([rng.normal(3.0, 0.1, 2400), rng.normal(6.0, 0.1, 2400)])
    right = np.column_stack([rng.normal(12.0, 0.1, 1600), rng.normal(6.0, 0.1, 1600)])
    two = np.column_stack([np.concatenate([left, right]), np.zeros(n)])
    loc.reset(two)
    est = loc.step(np.zeros(3), NO_READINGS, detect()).estimate
    assert np.hypot(*(est.mean[:2] - [3.0, 6.0])) < 0.1  # the heavier cluster
    assert est.position_std > 2.0  # while the spread still describes the whole belief


def test_a_mode_is_reported_with_the_second_moment_of_the_belief_about_it() -> None:
    """Issue 23: the mode estimate reports a point that is not the cloud's mean, so the
    covariance it reports is the belief's spread about that point, C + d dᵀ, not about the
    mean (a robot dead-reckoning on a curved cloud was 9.4 m off its reported mode with a
    spread of 3.0 m about the mean; 3.9 m about the mode)."""
    rng = np.random.default_rng(6)
    # (a belief 6 m wide is lost, and full reports a lost step wider still, with the room's
    # prior: tests/test_lost_estimate.py; here the mode's own moment is the subject)
    loc = make("full", n=4000, lost_prior=None)
    left = np.column_stack([rng.normal(3.0, 0.2, 3000), rng.normal(6.0, 0.2, 3000)])
    right = np.column_stack([rng.normal(9.0, 0.2, 1000), rng.normal(6.0, 0.2, 1000)])
    loc.reset(np.column_stack([np.concatenate([left, right]), rng.normal(0.0, 0.05, 4000)]))
    est = loc.step(np.zeros(3), NO_READINGS, detect()).estimate
    assert np.hypot(*(est.mean[:2] - [3.0, 6.0])) < 0.1  # the heavier cluster
    poses = loc.poses
    assert poses is not None
    d = poses[:, :2] - est.mean[:2]
    about_mode = d.T @ d / d.shape[0]  # (uniform weights: the step did not resample)
    np.testing.assert_allclose(est.cov[:2, :2], about_mode, rtol=1e-6, atol=1e-9)
    # 0.75 / 0.25 at 6 m: about the mean the spread is sqrt(0.1875) 6 = 2.6 m, about the
    # reported mode sqrt(0.25) 6 = 3.0 m, so the minor mode is within 2 of its sigmas
    assert est.position_std == pytest.approx(3.0, abs=0.1)


def test_sensor_resetting_draws_nothing_from_a_reading_that_contradicts_the_beacon() -> None:
    """A clutter reading that no pose inside the detected beacon's scope explains does not
    re-seed an untrusted cloud (issue 12: it threw the cloud 8 m away); a reading that
    fits the scope still does."""
    rng = np.random.default_rng(2)
    inside = np.array([4.0, 4.0, 0.0])
    n = 1000
    # headings all wrong by 1.5 rad, so that no particle explains either reading
    start = np.column_stack([uniform_in_disc(inside[:2], 1.0, n, rng), np.full(n, -1.5)])
    lm = LANDMARKS.xy[0:1]  # (8, 6): 4.5 m from the beacon b0 at (4, 4)
    for r, expect_inject in ((1.0, False), (float(measure(inside, lm)[0, 0]), True)):
        loc = make("full", n=n)
        loc.reset(start.copy())
        z = np.array([[r, 0.0]])
        res = loc.step(np.zeros(3), LandmarkReadings(index=np.array([0]), z=z), detect(0))
        assert (res.injected > 0) is expect_inject
        p = loc.poses
        assert p is not None
        in_scope = np.hypot(*(p[:, :2] - BEACONS.xy[0]).T) <= 1.0 + 0.2
        assert in_scope.mean() > 0.9


def test_min_support_draws_nothing_when_the_cues_rule_out_the_readings() -> None:
    """The share is of the readings' own candidates: cues of e^-8 everywhere leave none."""
    rng = np.random.default_rng(4)
    sensor = RangeBearingSensor()
    lm = np.array([[10.0, 3.0]])
    z = np.array([[2.0, 0.0]])
    far = sample_poses_from_readings(
        lm, z, sensor, 100, rng, extra_log_weight=lambda c: np.full(len(c), -8.0), min_support=0.05
    )
    assert far.shape == (0, 3)
    near = sample_poses_from_readings(
        lm, z, sensor, 100, rng, extra_log_weight=lambda c: np.zeros(len(c)), min_support=0.05
    )
    assert near.shape == (100, 3)


def test_the_beacons_weighed_are_found_alike_in_floats_and_by_numpy() -> None:
    """:func:`~server.core.beacon_model._relevant_rows` answers a few beacons in Python
    floats: the same rows as NumPy's test of every beacon (a map of more takes that)."""
    from server.core import beacon_model as bm

    rng = np.random.default_rng(7)
    ir = bm.IrBeaconModel()
    for _ in range(300):
        n = int(rng.integers(1, 6))
        kinds = tuple(str(k) for k in rng.choice(["ir", "radio"], n, p=[0.8, 0.2]))
        beacons = BeaconMap.from_arrays(
            tuple(f"b{i}" for i in range(n)),
            rng.uniform(-5, 5, (n, 2)),
            rng.uniform(0.3, 3, n),
            kinds,
        )
        lo_x, lo_y = rng.uniform(-6, 4, 2)
        box = (
            float(lo_x),
            float(lo_x + rng.uniform(0, 2)),
            float(lo_y),
            float(lo_y + rng.uniform(0, 2)),
        )
        many = BeaconMap.from_arrays(
            beacons.ids * 9, np.tile(beacons.xy, (9, 1)), np.tile(beacons.radius, 9), kinds * 9
        )
        assert len(many) > bm._FEW_BEACONS
        by_numpy = [r for r in bm._relevant_rows(many, *box, ir) if r < n]
        assert bm._relevant_rows(beacons, *box, ir) == by_numpy
