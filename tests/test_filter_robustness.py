"""The filter never reports a non-finite pose (issue 11, item 6), whatever reaches it.

A relocalize at 1e308, a room of ±1e308, NaN odometry or readings, an empty or NaN
particle set, weights that all went to zero: the step that meets such a cloud re-seeds it
at once, reports ``lost`` with a finite estimate, and the filter then recovers on the
readings that follow. These are core tests (pure numpy, a seeded simulated world); the
service and REST side is in tests/test_destructive_writes.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from beaconloc.evaluate import PreparedScenario, base_config, prepare
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.core.health import Health, HealthConfig, classify_health
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    StepResult,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.particles import gaussian_poses, uniform_in_disc
from server.core.types import Room

HUGE = 1e308


@pytest.fixture(scope="module")
def world() -> PreparedScenario:
    return prepare(simulate(SimConfig(n_landmarks=60, n_beacons=6, n_steps=300), 21))


def make_localizer(
    world: PreparedScenario,
    *,
    strategy: str = "full",
    room: Room | None = None,
    landmarks: LandmarkMap | None = None,
    beacons: BeaconMap | None = None,
    seed: int = 0,
) -> Localizer:
    cfg = config_for_strategy(strategy, 600, base=base_config(world.scenario))  # type: ignore[arg-type]
    return Localizer(
        cfg,
        landmarks=world.landmarks if landmarks is None else landmarks,
        beacons=world.beacons if beacons is None else beacons,
        room=world.scenario.room if room is None else room,
        rng=np.random.default_rng(seed),
    )


def step(loc: Localizer, world: PreparedScenario, k: int, odometry: object = "world") -> StepResult:
    u = world.scenario.odometry[k] if isinstance(odometry, str) else odometry
    det = world.detections[k] if len(loc.beacons) else BeaconReadings.none_detected(0)
    return loc.step(u, world.readings[k], det)  # type: ignore[arg-type]


def error(world: PreparedScenario, res: StepResult, k: int) -> float:
    truth = world.scenario.groundtruth
    assert truth is not None
    return float(np.hypot(*(res.estimate.mean[:2] - truth.poses[k, :2])))


def assert_finite(res: StepResult) -> None:
    est = res.estimate
    assert np.isfinite(est.mean).all(), est.mean
    assert np.isfinite(est.cov).all(), est.cov
    assert math.isfinite(est.position_std) and math.isfinite(est.heading_std)
    assert math.isfinite(est.ess)


def track(loc: Localizer, world: PreparedScenario, steps: range) -> list[StepResult]:
    out = []
    for k in steps:
        res = step(loc, world, k)
        assert_finite(res)
        out.append(res)
    return out


def recovers(world: PreparedScenario, results: list[StepResult], steps: range) -> bool:
    """Whether the last 10 steps track with an error under 0.2 m."""
    tail = list(zip(results, steps, strict=True))[-10:]
    return all(r.health is Health.TRACKING and error(world, r, k) < 0.2 for r, k in tail)


def tracking_localizer(world: PreparedScenario, **kw: object) -> Localizer:
    loc = make_localizer(world, **kw)  # type: ignore[arg-type]
    results = track(loc, world, range(60))
    assert recovers(world, results, range(60))  # a healthy start to break
    return loc


# -- a relocalize far outside the world -----------------------------------------------------


def _pose_at_huge(loc: Localizer) -> np.ndarray:
    cov = np.diag([0.01, 0.01, 0.01])
    return gaussian_poses(np.array([HUGE, -HUGE, 0.0]), cov, 600, loc.rng)


def _circle_of_huge_radius(loc: Localizer) -> np.ndarray:
    xy = uniform_in_disc(np.array([5.0, 5.0]), HUGE, 600, loc.rng)
    return np.column_stack([xy, np.zeros(600)])


def _circle_at_huge(loc: Localizer) -> np.ndarray:
    xy = uniform_in_disc(np.array([HUGE, HUGE]), 1.0, 600, loc.rng)
    return np.column_stack([xy, np.zeros(600)])


@pytest.mark.parametrize("strategy", ["paper", "full"])
@pytest.mark.parametrize(
    "region", [_pose_at_huge, _circle_of_huge_radius, _circle_at_huge], ids=lambda f: f.__name__
)
def test_a_relocalize_at_1e308_is_lost_then_recovers(world, strategy, region) -> None:
    loc = tracking_localizer(world, strategy=strategy)
    with np.errstate(all="ignore"):  # the draws themselves overflow; that is the point
        loc.relocalize(region(loc))
    first = step(loc, world, 60)
    assert_finite(first)
    assert first.health is Health.LOST
    assert first.reseeded is not None and first.initialized in {"room"} | {
        f"beacon:{b}" for b in world.beacons.ids
    }
    later = track(loc, world, range(61, 200))  # finite all along, whatever the strategy
    if strategy == "full":  # plain MCL may settle on a wrong mode; recovery is full's part
        assert recovers(world, later, range(61, 200))


def test_a_room_of_1e308_seeds_over_the_landmarks_and_localizes(world) -> None:
    loc = make_localizer(world, room=(-HUGE, -HUGE, HUGE, HUGE), beacons=BeaconMap.empty())
    first = step(loc, world, 0, odometry=None)
    assert_finite(first)
    assert first.initialized == "landmarks"
    xy = loc.poses[:, :2]  # type: ignore[index]
    lo, hi = world.landmarks.xy.min(axis=0) - 1.0, world.landmarks.xy.max(axis=0) + 1.0
    assert (xy >= lo - 1e-9).all() and (xy <= hi + 1e-9).all()
    results = track(loc, world, range(1, 200))
    assert recovers(world, results, range(1, 200))


def test_a_room_of_1e308_under_a_running_filter_never_yields_a_nan(world) -> None:
    loc = tracking_localizer(world)
    loc.set_maps(room=(-HUGE, -HUGE, HUGE, HUGE))
    loc.relocalize(None)  # global: seeded over the (now unusable) room's stand-in
    results = track(loc, world, range(60, 200))
    assert results[0].initialized == "landmarks"
    assert recovers(world, results, range(60, 200))


# -- bad inputs on the way in -----------------------------------------------------------------


def test_non_finite_odometry_is_dropped_and_the_track_goes_on(world) -> None:
    loc = tracking_localizer(world)
    before = loc.poses.copy()  # type: ignore[union-attr]
    assert loc.predict(np.array([np.nan, 0.0, 0.0])) is False
    assert loc.predict(np.array([0.0, np.inf, 0.0])) is False
    np.testing.assert_array_equal(loc.poses, before)
    res = step(loc, world, 60, odometry=np.array([0.1, np.nan, 0.0]))
    assert_finite(res)
    assert res.reseeded is None
    assert error(world, res, 60) < 0.3
    results = track(loc, world, range(61, 100))
    assert recovers(world, results, range(61, 100))


def test_odometry_of_1e308_throws_the_cloud_away_and_it_is_reseeded(world) -> None:
    loc = tracking_localizer(world)
    with np.errstate(all="ignore"):
        res = step(loc, world, 60, odometry=np.array([HUGE, 0.0, 0.0]))
    assert_finite(res)
    assert res.health is Health.LOST and res.reseeded is not None
    results = track(loc, world, range(61, 200))
    assert recovers(world, results, range(61, 200))


def test_non_finite_readings_are_ignored(world) -> None:
    loc = tracking_localizer(world)
    r = world.readings[60]
    z = r.z.copy()
    z[0] = [np.nan, 0.1]
    z[1] = [np.inf, 0.1]
    res = loc.step(
        world.scenario.odometry[60], LandmarkReadings(index=r.index, z=z), world.detections[60]
    )
    assert_finite(res)
    assert res.reseeded is None and res.health is not Health.LOST


# -- the particle set itself gone bad ---------------------------------------------------------


@pytest.mark.parametrize(
    "poison",
    ["nan_particle", "inf_heading", "empty", "nan_weight", "inf_weight", "all_weights_zero"],
)
def test_an_unusable_cloud_is_lost_and_reseeded_at_once(world, poison) -> None:
    loc = tracking_localizer(world)
    assert loc.poses is not None
    if poison == "nan_particle":
        loc.poses[17, 0] = np.nan
    elif poison == "inf_heading":
        loc.poses[3, 2] = np.inf
    elif poison == "empty":
        loc.relocalize(np.zeros((0, 3)))
    elif poison == "nan_weight":
        loc.log_w[5] = np.nan
    elif poison == "inf_weight":
        loc.log_w[5] = np.inf
    else:
        loc.log_w[:] = -np.inf
    with np.errstate(all="ignore"):
        res = step(loc, world, 60)
    assert_finite(res)
    assert res.health is Health.LOST
    assert res.reseeded is not None
    assert loc.unusable() is None
    assert res.n_particles == loc.config.n_particles
    results = track(loc, world, range(61, 200))
    assert recovers(world, results, range(61, 200))


def test_readings_that_rule_out_every_particle_reseed(world) -> None:
    """A likelihood that is -inf (or NaN) for every particle leaves no cloud to report."""
    loc = tracking_localizer(world)
    loc.landmarks = LandmarkMap.from_arrays(
        world.landmarks.ids, np.full((len(world.landmarks), 2), np.nan)
    )
    with np.errstate(all="ignore"):
        res = step(loc, world, 60)
    assert_finite(res)
    assert res.health is Health.LOST and res.reseeded is not None


# -- where a cloud is re-seeded when the map offers little -------------------------------------


def test_reseeding_falls_back_to_the_last_beacon_disc_then_the_origin(world) -> None:
    no_landmarks = LandmarkMap.from_arrays(np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    beacons = BeaconMap.from_arrays(
        ("far", "b1"), [[HUGE, 0.0], [3.0, 4.0]], [1.0, 0.5], ("ir", "ir")
    )
    loc = make_localizer(
        world, strategy="none", room=(0.0, 0.0, HUGE, 1.0), landmarks=no_landmarks, beacons=beacons
    )
    none = BeaconReadings.none_detected(2)
    res = loc.step(None, LandmarkReadings.empty(), none)
    assert res.initialized == "origin"
    assert (np.abs(loc.poses[:, :2]) <= 1.0).all()  # type: ignore[index]
    both = BeaconReadings(detected=np.array([True, True]), rssi=np.full(2, np.nan))
    loc.step(None, LandmarkReadings.empty(), both)  # b1 seen (the far one is unusable)
    loc.relocalize(np.full((10, 3), np.nan))
    res = loc.step(None, LandmarkReadings.empty(), none)
    assert res.reseeded is not None and res.initialized == "beacon:b1"
    assert (np.hypot(*(loc.poses[:, :2] - [3.0, 4.0]).T) <= 0.5 + 1e-9).all()  # type: ignore[index]
    assert_finite(res)


def test_a_beacon_of_absurd_radius_is_never_a_seed_region(world) -> None:
    beacons = BeaconMap.from_arrays(("huge",), [[5.0, 5.0]], [1e299], ("ir",))
    loc = make_localizer(world, strategy="paper", beacons=beacons)
    detected = BeaconReadings(detected=np.array([True]), rssi=np.array([np.nan]))
    with np.errstate(all="ignore"):
        res = loc.step(None, world.readings[0], detected)
    assert res.initialized == "room"
    assert_finite(res)


def test_a_heading_far_outside_pi_is_wrapped_on_reset(world) -> None:
    loc = make_localizer(world)
    poses = np.array([[1.0, 2.0, 1e5], [1.0, 2.0, -7.0], [1.0, 2.0, 0.5]])
    loc.reset(poses)
    assert loc.poses is not None
    assert (np.abs(loc.poses[:, 2]) <= np.pi).all()
    assert loc.poses[2, 2] == 0.5
    np.testing.assert_allclose(np.cos(loc.poses[:, 2]), np.cos(poses[:, 2]), atol=1e-9)


# -- health ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "values",
    [
        {"position_std": math.nan, "fit": None, "ess_fraction": 0.5},
        {"position_std": math.inf, "fit": 0.5, "ess_fraction": 0.5},
        {"position_std": 0.05, "fit": math.nan, "ess_fraction": 0.5},
        {"position_std": 0.05, "fit": 0.5, "ess_fraction": math.nan},
    ],
)
def test_non_finite_numbers_are_lost_not_uncertain(values) -> None:
    assert classify_health(**values, config=HealthConfig()) is Health.LOST
