"""Negative information (:mod:`server.core.unseen`): a landmark a particle expects in view
and the frame did not read weighs that particle down; a frame that reads it, a landmark
near the edge of the view, and a tracking cloud whose particles all expect the same
landmarks are not changed by it."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from server.core.landmark_model import RangeBearingSensor
from server.core.localizer import Localizer, config_for_strategy
from server.core.localizer_io import BeaconReadings, LandmarkReadings
from server.core.maps import BeaconMap, LandmarkMap
from server.core.unseen import UnseenConfig, expected_counts, unseen_log_likelihood

SENSOR = RangeBearingSensor(max_range=6.0, fov=float(np.deg2rad(90.0)))
CFG = UnseenConfig()


def _counts(poses: np.ndarray, lm: np.ndarray, sensor: RangeBearingSensor = SENSOR) -> list[int]:
    cs = (np.cos(poses[:, 2]), np.sin(poses[:, 2]))
    return expected_counts(poses, cs, lm, sensor, CFG).astype(int).tolist()


def test_a_landmark_well_inside_the_view_is_expected_and_one_outside_it_is_not() -> None:
    lm = np.array([[3.0, 0.0]])
    poses = np.array(
        [
            [0.0, 0.0, 0.0],  # facing it, 3 m: expected
            [0.0, 0.0, np.pi],  # facing away
            [-3.0, 0.0, 0.0],  # 6 m: past 0.85 of the range
            [0.0, 0.0, np.deg2rad(40.0)],  # at 40 deg: past 0.8 of the 45 deg half view
            [0.0, 0.0, np.deg2rad(-30.0)],  # at 30 deg: inside
            [-1.9, 0.0, 0.0],  # 4.9 m: inside 5.1 m
        ]
    )
    assert _counts(poses, lm) == [1, 0, 0, 0, 1, 1]


def test_a_wide_view_is_checked_by_angle() -> None:
    wide = replace(SENSOR, fov=float(np.deg2rad(300.0)))  # half view 150 deg, 120 with margin
    lm = np.array([[-2.0, 0.5]])  # behind the robot, at about 166 deg
    side = np.array([[0.0, 2.0]])  # at 90 deg
    pose = np.array([[0.0, 0.0, 0.0]])
    assert _counts(pose, lm, wide) == [0]
    assert _counts(pose, side, wide) == [1]
    full = replace(SENSOR, fov=float(2 * np.pi))
    assert _counts(pose, np.vstack([lm, side]), full) == [2]


def test_the_minimum_range_is_kept_with_its_margin() -> None:
    near = replace(SENSOR, min_range=0.5)
    pose = np.array([[0.0, 0.0, 0.0]])
    assert _counts(pose, np.array([[0.55, 0.0]]), near) == [0]  # inside 0.5 / 0.85
    assert _counts(pose, np.array([[0.7, 0.0]]), near) == [1]


def test_read_landmarks_are_not_expected_and_misses_are_capped() -> None:
    lm = np.array([[2.0, 0.0], [3.0, 0.5], [4.0, -0.5], [2.5, 1.0]])
    poses = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi]])
    cs = (np.cos(poses[:, 2]), np.sin(poses[:, 2]))
    none_read = np.zeros(4, dtype=bool)
    ll = unseen_log_likelihood(poses, cs, lm, none_read, SENSOR, CFG)
    assert ll is not None
    # four expected, two count
    assert ll[0] == pytest.approx(CFG.max_missing * math.log(0.5))
    assert ll[1] == 0.0
    # three read: one left to miss
    read = np.array([True, True, True, False])
    ll = unseen_log_likelihood(poses, cs, lm, read, SENSOR, CFG)
    assert ll is not None and ll[0] == pytest.approx(math.log(0.5))
    # all read: no term at all
    assert unseen_log_likelihood(poses, cs, lm, np.ones(4, dtype=bool), SENSOR, CFG) is None


def test_a_tight_cloud_that_agrees_on_what_is_in_view_gets_one_value() -> None:
    rng = np.random.default_rng(0)
    poses = np.array([1.0, 1.0, 0.2]) + rng.normal(0.0, [0.05, 0.05, 0.01], (500, 3))
    lm = np.array([[4.0, 1.5], [3.0, 2.0], [-4.0, 0.0], [10.0, 10.0]])
    cs = (np.cos(poses[:, 2]), np.sin(poses[:, 2]))
    ll = unseen_log_likelihood(poses, cs, lm, np.zeros(4, dtype=bool), SENSOR, CFG)
    assert ll is not None and np.ptp(ll) == 0.0


def test_a_large_map_is_evaluated_in_chunks_with_the_same_result() -> None:
    rng = np.random.default_rng(1)
    poses = np.column_stack(
        [rng.uniform(0, 50, 3000), rng.uniform(0, 50, 3000), rng.uniform(-3, 3, 3000)]
    )
    lm = rng.uniform(0, 50, (600, 2))
    cs = (np.cos(poses[:, 2]), np.sin(poses[:, 2]))
    got = expected_counts(poses, cs, lm, SENSOR, CFG)
    # one landmark at a time
    want = sum(expected_counts(poses, cs, lm[j : j + 1], SENSOR, CFG) for j in range(600))
    assert np.array_equal(got, want)
    assert got.max() > 0


@pytest.mark.parametrize(
    "kwargs",
    [
        {"detection_prob": 0.0},
        {"detection_prob": 1.0},
        {"range_margin": 0.0},
        {"fov_margin": 1.5},
        {"max_missing": 0},
    ],
)
def test_absurd_settings_are_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        UnseenConfig(**kwargs)  # type: ignore[arg-type]


def test_no_preset_uses_negative_information_yet() -> None:
    """A switch (see the README: it reads a camera blackout as evidence, so not yet on)."""
    assert config_for_strategy("full", 1000).unseen is None
    assert config_for_strategy("paper", 1000).unseen is None
    assert config_for_strategy("none", 1000).unseen is None


# -- in the filter --------------------------------------------------------------------------

ROOM = (0.0, 0.0, 20.0, 20.0)
LANDMARKS = LandmarkMap.from_arrays(
    np.array([0, 1, 2], dtype=np.int64), np.array([[15.0, 15.0], [16.0, 4.0], [4.0, 16.0]])
)


def _weight_near_the_clutter(unseen: UnseenConfig | None, seed: int) -> float:
    """A robot at (3, 3) facing the room's empty corner reads, once, a clutter reading that
    names landmark 0 at 1.5 m dead ahead; then it drives on 3 s reading nothing. The
    weight left within 2 m of landmark 0 (where the clutter put the cloud)."""
    cfg = replace(config_for_strategy("full", 2000), unseen=unseen, floor=None)
    loc = Localizer(
        cfg,
        landmarks=LANDMARKS,
        beacons=BeaconMap.empty(),
        room=ROOM,
        rng=np.random.default_rng(seed),
    )
    nothing = BeaconReadings.none_detected(0)
    clutter = LandmarkReadings(index=np.array([0]), z=np.array([[1.5, 0.0]]))
    loc.step(None, clutter, nothing)
    for _ in range(30):
        loc.step(np.array([0.03, 0.0, 0.0]), LandmarkReadings.empty(), nothing)
    poses = loc.poses
    assert poses is not None
    w = np.exp(loc.log_w - loc.log_w.max())
    w /= w.sum()
    near = np.hypot(poses[:, 0] - 15.0, poses[:, 1] - 15.0) < 2.0
    return float(w[near].sum())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_frames_that_read_nothing_refute_the_ring_a_clutter_reading_drew(seed: int) -> None:
    held = _weight_near_the_clutter(None, seed)
    refuted = _weight_near_the_clutter(UnseenConfig(), seed)
    # without the term the ring keeps the cloud (nothing contradicts it); with it, 30 frames
    # that miss landmark 0 from every pose of the ring leave it next to nothing
    assert held > 0.5, held
    assert refuted < 0.05, refuted


def test_a_step_without_a_frame_of_the_landmark_sensor_is_not_a_frame_that_read_nothing() -> None:
    """Beacons alone (no camera frame on that step): the expected landmarks weigh nothing;
    the same step as a frame that read nothing does."""

    def log_w(unseen: UnseenConfig | None, readings: LandmarkReadings) -> np.ndarray:
        cfg = replace(config_for_strategy("full", 500), unseen=unseen, floor=None)
        loc = Localizer(
            cfg,
            landmarks=LANDMARKS,
            beacons=BeaconMap.empty(),
            room=ROOM,
            rng=np.random.default_rng(5),
        )
        # half the particles face landmark 1 from 3 m, half face away from it
        poses = np.tile([13.0, 4.0, 0.0], (500, 1))
        poses[250:, 2] = np.pi
        loc.reset(poses)
        loc.step(None, readings, BeaconReadings.none_detected(0))
        return np.asarray(loc.log_w)

    without = log_w(None, LandmarkReadings.empty())
    assert np.array_equal(log_w(UnseenConfig(), LandmarkReadings.no_frame()), without)
    read_nothing = log_w(UnseenConfig(), LandmarkReadings.empty())
    # the particles facing landmark 1 lose log 2 against those facing away
    gap = read_nothing[250:].mean() - read_nothing[:250].mean()
    assert gap == pytest.approx(math.log(2.0), abs=1e-9)
