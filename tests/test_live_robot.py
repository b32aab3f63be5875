"""clients.sim.live.LiveRobot: determinism, agreement with simulate(), kidnapping, sensor limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim import SimConfig, beacon_layout, landmark_layout, simulate
from clients.sim.live import LiveRobot, LiveStep


def run(robot: LiveRobot, n: int) -> list[LiveStep]:
    return [robot.step() for _ in range(n)]


def wrap(a: np.ndarray) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(a)))


def test_same_seed_same_steps_other_seed_other_noise() -> None:
    config = SimConfig(n_landmarks=30, beacon_kind="radio")
    a, b, c = (run(LiveRobot(config, s), 300) for s in (3, 3, 4))
    for x, y in zip(a, b, strict=True):
        assert x.k == y.k and x.t_sim == y.t_sim
        for name in ("odometry", "landmark_ids", "ranges", "bearings", "rssi", "true_pose"):
            np.testing.assert_array_equal(getattr(x, name), getattr(y, name))
        assert x.beacon_ids == y.beacon_ids
    odo_a = np.array([s.odometry for s in a])
    odo_c = np.array([s.odometry for s in c])
    assert np.abs(odo_a[1:] - odo_c[1:]).min() > 0.0
    # the true motion does not depend on the noise seed
    np.testing.assert_array_equal([s.true_pose for s in a], [s.true_pose for s in c])


@pytest.mark.parametrize(
    "config",
    [
        SimConfig(n_steps=2500),  # 2.6 laps: the loop repeats
        SimConfig(n_steps=900, kidnap_steps=(200, 650), n_landmarks=40, beacon_kind="radio"),
    ],
    ids=["paper", "kidnaps-radio"],
)
def test_first_steps_match_simulate(config: SimConfig) -> None:
    """Ground truth and odometry are identical to simulate(); readings share visibility."""
    seed = 11
    scenario = simulate(config, seed)
    assert scenario.groundtruth is not None
    steps = run(LiveRobot(config, seed), config.n_steps)
    assert [s.k for s in steps] == list(range(config.n_steps))
    np.testing.assert_array_equal([s.t_sim for s in steps], scenario.groundtruth.t)
    np.testing.assert_array_equal(
        np.array([s.true_pose for s in steps]), scenario.groundtruth.poses
    )
    np.testing.assert_array_equal(np.array([s.odometry for s in steps]), scenario.odometry)
    # Landmark noise is drawn per step here, per block in simulate(): same landmarks, close
    # but not identical numbers.
    obs = scenario.observations
    np.testing.assert_array_equal(np.concatenate([s.landmark_ids for s in steps]), obs.landmark_id)
    ranges = np.concatenate([s.ranges for s in steps])
    bearings = np.concatenate([s.bearings for s in steps])
    assert np.abs(ranges - obs.range).max() < 12 * config.sigma_range
    assert np.abs(wrap(bearings - obs.bearing)).max() < 12 * math.radians(config.sigma_bearing_deg)


def test_layout_properties_are_the_simulators() -> None:
    config = SimConfig(n_landmarks=25, n_beacons=4)
    robot = LiveRobot(config, 0)
    np.testing.assert_array_equal(robot.landmarks.xyz, landmark_layout(config).xyz)
    np.testing.assert_array_equal(robot.landmarks.ids, np.arange(25))
    assert robot.beacons.ids == beacon_layout(config).ids == ("b0", "b1", "b2", "b3")
    np.testing.assert_array_equal(robot.beacons.xy, beacon_layout(config).xy)


def test_kidnap_to_a_pose_moves_the_truth_and_keeps_the_odometry() -> None:
    config = SimConfig()
    robot, twin = LiveRobot(config, 5), LiveRobot(config, 5)
    run(robot, 120)
    run(twin, 120)
    robot.kidnap((4.0, 7.0, 3.5))  # theta is wrapped
    s, t = robot.step(), twin.step()
    np.testing.assert_array_equal(s.true_pose, [4.0, 7.0, 3.5 - 2 * math.pi])
    # the odometry of the kidnap step is the increment the robot drove
    np.testing.assert_array_equal(s.odometry, t.odometry)
    after = robot.step()
    moved = math.hypot(after.true_pose[0] - 4.0, after.true_pose[1] - 7.0)
    assert 0.99 * config.speed * config.dt <= moved <= config.speed * config.dt + 1e-12


def test_random_kidnap_lands_on_a_free_pose() -> None:
    config = SimConfig()
    robot, twin = LiveRobot(config, 8), LiveRobot(config, 8)
    run(robot, 50)
    twin_steps = run(twin, 51)
    robot.kidnap()
    pose = robot.step().true_pose
    xmin, ymin, xmax, ymax = config.room
    m = config.kidnap_wall_margin
    assert xmin + m <= pose[0] <= xmax - m and ymin + m <= pose[1] <= ymax - m
    assert math.hypot(*(pose[:2] - twin_steps[-1].true_pose[:2])) > 0.1
    # kidnapped once only
    nxt = robot.step().true_pose
    step_length = math.hypot(*(nxt[:2] - pose[:2]))  # a chord of the arc driven
    assert 0.99 * config.speed * config.dt <= step_length <= config.speed * config.dt + 1e-12


def test_kidnap_rejects_bad_poses() -> None:
    robot = LiveRobot(SimConfig(), 0)
    with pytest.raises(ValueError, match="outside the room"):
        robot.kidnap((20.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="finite"):
        robot.kidnap((1.0, math.nan, 0.0))
    with pytest.raises(ValueError, match="seed"):
        LiveRobot(SimConfig(), -1)


@pytest.mark.parametrize("kind", ["ir", "radio"])
def test_readings_within_range_and_field_of_view(kind: str) -> None:
    config = SimConfig(n_landmarks=60, beacon_kind=kind)
    robot = LiveRobot(config, 2)
    half_fov = math.radians(config.fov_deg) / 2
    xy = robot.landmarks.xyz[:, :2]
    n_readings = n_detections = 0
    for s in run(robot, 1200):
        x, y, theta = s.true_pose
        assert s.t_sim == s.k * config.dt
        assert s.landmark_ids.dtype == np.int64
        assert s.landmark_ids.shape == s.ranges.shape == s.bearings.shape
        gx, gy = xy[s.landmark_ids, 0] - x, xy[s.landmark_ids, 1] - y
        true_range = np.hypot(gx, gy)
        true_bearing = wrap(np.arctan2(gy, gx) - theta)
        assert ((true_range >= config.min_range) & (true_range <= config.max_range)).all()
        assert (np.abs(true_bearing) <= half_fov + 1e-12).all()
        assert (np.abs(s.ranges - true_range) < 8 * config.sigma_range).all()
        assert (np.abs(wrap(s.bearings - true_bearing)) < 8 * math.radians(1.0)).all()
        n_readings += len(s.ranges)
        assert len(s.rssi) == len(s.beacon_ids)
        index = [robot.beacons.ids.index(b) for b in s.beacon_ids]
        d = np.hypot(robot.beacons.xy[index, 0] - x, robot.beacons.xy[index, 1] - y)
        if kind == "ir":
            assert np.isnan(s.rssi).all()
            assert (d <= config.beacon_radius).all()  # false_rate is 0
        else:
            assert (s.rssi >= config.radio_threshold_dbm).all()
        n_detections += len(s.beacon_ids)
    assert n_readings > 1000 and n_detections > 20


def test_the_demo_routes_stay_in_the_room_start_apart_and_one_passes_under_beacons() -> None:
    """Three laps of each demo route, as the controller drives it (corners overshoot):
    every pose at least 1 m inside the walls; the starts at least 4 m apart; the first
    route under every beacon, and the world the same whatever the route."""
    from clients.sim.config import DEMO_ROUTES

    config = SimConfig()
    xmin, ymin, xmax, ymax = config.room
    beacons = beacon_layout(config)
    starts = []
    under: list[set[str]] = []
    for route in DEMO_ROUTES:
        robot = LiveRobot(config, 0, route=route)
        np.testing.assert_array_equal(robot.beacons.xy, beacons.xy)
        np.testing.assert_array_equal(robot.landmarks.xyz, landmark_layout(config).xyz)
        steps = run(robot, 3 * 1100)  # a lap is at most 44 m at 0.04 m per step
        poses = np.array([s.true_pose for s in steps])
        assert poses[:, 0].min() >= xmin + 1.0 and poses[:, 0].max() <= xmax - 1.0, route
        assert poses[:, 1].min() >= ymin + 1.0 and poses[:, 1].max() <= ymax - 1.0, route
        # every waypoint is reached (the route is driven, not cut short)
        for wx, wy in route:
            assert np.hypot(poses[:, 0] - wx, poses[:, 1] - wy).min() < 0.35, (route, wx, wy)
        starts.append(poses[0, :2])
        d = np.hypot(poses[:, None, 0] - beacons.xy[:, 0], poses[:, None, 1] - beacons.xy[:, 1])
        under.append(
            {
                bid
                for bid, hit in zip(beacons.ids, (d <= beacons.radius).any(axis=0), strict=True)
                if hit
            }
        )
    assert (
        min(float(np.hypot(*(a - b))) for i, a in enumerate(starts) for b in starts[i + 1 :]) >= 4.0
    )
    assert under[0] == set(beacons.ids)
