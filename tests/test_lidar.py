"""clients.sim.lidar: the ray caster against analytic cases, the scanner's geometry and mount,
its noise statistics (fixed seeds), clutter the map does not hold, and the bus message."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.lidar import Clutter, Lidar, LidarSpec, cast_rays, draw_clutter, lidar_rng
from clients.sim.walls import (
    FREE,
    OCCUPIED,
    box_world,
    distance_to_walls,
    rasterize,
    twin_rooms_layout,
)
from server.protocol.messages import LaserScan, decode, decode_scan, encode

SQUARE = box_world((0.0, 0.0, 10.0, 10.0))
"""A 10 m square room; its centre is (5, 5)."""


def person(x: float, y: float, radius: float) -> Clutter:
    """One person standing still at (x, y)."""
    return Clutter(
        start=np.array([[x, y]]),
        end=np.array([[x, y]]),
        speed=np.zeros(1),
        radius=np.array([radius]),
        phase=np.zeros(1),
        boxes=np.zeros((0, 4)),
    )


# -- the ray caster -------------------------------------------------------------------------


def test_from_the_centre_of_a_square_room() -> None:
    angles = np.array([0.0, math.pi / 2, math.pi, -math.pi / 2, math.pi / 6, -2.0])
    got = cast_rays((5.0, 5.0), angles, SQUARE.segments)
    expected = 5.0 / np.maximum(np.abs(np.cos(angles)), np.abs(np.sin(angles)))
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    np.testing.assert_allclose(got[:4], 5.0)
    assert got[4] == pytest.approx(5.0 / math.cos(math.pi / 6))


@pytest.mark.parametrize("k", range(4))
def test_into_a_corner(k: int) -> None:
    angle = math.pi / 4 + k * math.pi / 2
    assert cast_rays((5.0, 5.0), np.array([angle]), SQUARE.segments)[0] == pytest.approx(
        5.0 * math.sqrt(2.0), rel=1e-12
    )
    # From near a corner, looking into it and along its walls.
    got = cast_rays((9.0, 9.5), np.array([0.0, math.pi / 2, math.atan2(1.0, 2.0)]), SQUARE.segments)
    np.testing.assert_allclose(got, [1.0, 0.5, math.hypot(1.0, 0.5)])


def test_from_anywhere_the_nearest_wall_along_the_beam() -> None:
    """Random origins and angles against the closed form of a rectangle's inside."""
    rng = np.random.default_rng(0)
    room = box_world((-2.0, 1.0, 7.0, 4.0))
    for x, y in rng.uniform((-2.0, 1.0), (7.0, 4.0), (50, 2)):
        a = rng.uniform(-math.pi, math.pi, 64)
        c, s = np.cos(a), np.sin(a)
        with np.errstate(divide="ignore"):
            tx = np.where(c > 0, (7.0 - x) / c, np.where(c < 0, (-2.0 - x) / c, np.inf))
            ty = np.where(s > 0, (4.0 - y) / s, np.where(s < 0, (1.0 - y) / s, np.inf))
        np.testing.assert_allclose(
            cast_rays((x, y), a, room.segments), np.minimum(tx, ty), rtol=1e-9
        )


def test_a_circle_obstacle() -> None:
    centre, radius = np.array([[8.0, 5.0]]), np.array([1.0])
    tangent = math.asin(1.0 / 3.0)
    angles = np.array([0.0, 0.2, tangent - 1e-9, 0.5, math.pi, tangent + 1e-9])
    got = cast_rays((5.0, 5.0), angles, SQUARE.segments, (centre, radius))
    d = 3.0
    near = d * np.cos(angles[:2]) - np.sqrt(radius**2 - (d * np.sin(angles[:2])) ** 2)
    np.testing.assert_allclose(got[:2], near, rtol=1e-12)
    assert got[0] == pytest.approx(2.0)
    assert got[2] == pytest.approx(d * math.cos(tangent), abs=1e-3)  # just inside the tangent
    assert got[5] == pytest.approx(5.0 / math.cos(tangent + 1e-9))  # just outside: the wall
    assert got[3] == pytest.approx(5.0 / math.cos(0.5))  # misses it: the wall
    assert got[4] == pytest.approx(5.0)  # behind the origin: not seen
    inside = cast_rays((8.2, 5.0), np.array([0.0, 2.0]), SQUARE.segments, (centre, radius))
    np.testing.assert_array_equal(inside, [0.0, 0.0])


def test_nothing_within_range_is_no_hit() -> None:
    angles = np.linspace(-math.pi, math.pi, 16, endpoint=False)
    assert np.isinf(cast_rays((5.0, 5.0), angles, np.zeros((0, 4)))).all()
    assert np.isinf(cast_rays((5.0, 5.0), angles, SQUARE.segments, max_range=4.9)).all()
    open_wall = np.array([[0.0, 0.0, 1.0, 0.0]])
    got = cast_rays((0.5, 1.0), np.array([-math.pi / 2, math.pi / 2, 0.0]), open_wall)
    assert got[0] == pytest.approx(1.0) and np.isinf(got[1:]).all()


def test_a_beam_along_a_wall_meets_its_end() -> None:
    wall = np.array([[0.0, 0.0, 4.0, 0.0]])
    got = cast_rays((6.0, 0.0), np.array([math.pi, 0.0]), wall)
    assert got[0] == pytest.approx(2.0) and np.isinf(got[1])
    assert cast_rays((2.0, 0.0), np.array([0.0]), wall)[0] == 0.0
    # Through a segment's end point: a hit (closed segments).
    assert cast_rays((2.0, -1.0), np.array([math.pi / 4]), np.array([[3.0, 0.0, 3.0, 2.0]]))[
        0
    ] == pytest.approx(math.sqrt(2.0))


def test_turning_the_world_turns_nothing() -> None:
    """The distances do not change when world, origin and beams turn and move together."""
    w = twin_rooms_layout(np.random.default_rng(4))
    rng = np.random.default_rng(1)
    origin = np.array([1.3, 1.1])
    angles = rng.uniform(-math.pi, math.pi, 200)
    phi, shift = 0.7, np.array([-3.0, 12.0])
    rot = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    seg = w.segments.reshape(-1, 2) @ rot.T + shift
    np.testing.assert_allclose(
        cast_rays(rot @ origin + shift, angles + phi, seg.reshape(-1, 4)),
        cast_rays(origin, angles, w.segments),
        rtol=1e-9,
    )


# -- the scanner ----------------------------------------------------------------------------


def test_beam_angles_of_a_full_turn_and_of_a_fan() -> None:
    full = LidarSpec(n_beams=4)
    np.testing.assert_allclose(full.angles(), [-math.pi, -math.pi / 2, 0.0, math.pi / 2])
    fan = LidarSpec(n_beams=3, fov_deg=180.0)
    np.testing.assert_allclose(fan.angles(), [-math.pi / 2, 0.0, math.pi / 2])
    assert LidarSpec(n_beams=1).angles().tolist() == [0.0]


def test_the_sensor_mount_offset() -> None:
    """A robot at the centre facing +y; its sensor 0.5 m ahead and 0.2 m to its left."""
    exact = {"sigma_floor": 0.0, "sigma_per_m": 0.0, "dropout_rate": 0.0}
    spec = LidarSpec(n_beams=4, mount=(0.5, 0.2, 0.0), **exact)
    pose = (5.0, 5.0, math.pi / 2)
    sx, sy, st = spec.sensor_pose(pose)
    assert (sx, sy, st) == pytest.approx((4.8, 5.5, math.pi / 2))
    # Beams at -π, -π/2, 0, π/2 in the sensor frame point -y, +x, +y, -x in the world.
    np.testing.assert_allclose(Lidar(spec, SQUARE).true_ranges(pose), [5.5, 5.2, 4.5, 4.8])
    backwards = LidarSpec(n_beams=4, mount=(0.5, 0.2, math.pi), **exact)
    np.testing.assert_allclose(Lidar(backwards, SQUARE).true_ranges(pose), [4.5, 4.8, 5.5, 5.2])
    scan = Lidar(spec, SQUARE).scan(pose, np.random.default_rng(0))
    np.testing.assert_allclose(scan.ranges, [5.5, 5.2, 4.5, 4.8], rtol=1e-6)


def test_max_range_readings_are_inf_or_range_max() -> None:
    pose = (5.0, 5.0, 0.0)
    for mode, value in (("inf", math.inf), ("range_max", 3.0)):
        spec = LidarSpec(n_beams=32, range_max=3.0, no_return=mode)
        scan = Lidar(spec, SQUARE).scan(pose, np.random.default_rng(0))
        assert np.isinf(scan.true_ranges).all()
        assert (scan.ranges == np.float32(value)).all()


def test_the_spec_is_validated() -> None:
    for bad in (
        {"n_beams": 0},
        {"n_beams": 5000},
        {"fov_deg": 0.0},
        {"fov_deg": 400.0},
        {"range_min": 2.0, "range_max": 1.0},
        {"range_max": 2000.0},
        {"mount": (11.0, 0.0, 0.0)},
        {"mount": (0.0, math.nan, 0.0)},
        {"dropout_rate": 1.5},
        {"sigma_floor": -0.1},
        {"no_return": "nan"},
    ):
        with pytest.raises(ValueError):
            LidarSpec(**bad)  # type: ignore[arg-type]


# -- noise ----------------------------------------------------------------------------------


def scans(spec: LidarSpec, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` scans from the centre of the square room: (noisy (n, B), true (B,))."""
    lidar = Lidar(spec, SQUARE)
    rng = np.random.default_rng(seed)
    noisy = np.array([lidar.scan((5.0, 5.0, 0.1), rng).ranges for _ in range(n)], np.float64)
    return noisy, lidar.true_ranges((5.0, 5.0, 0.1))


def test_range_noise_is_gaussian_with_the_stated_sigma() -> None:
    """σ(r) = 0.02 + 0.01 r: standardized residuals are N(0, 1), near and far alike.
    200 scans of 360 beams: 72,000 residuals, so the mean's standard error is 0.0037 and the
    standard deviation's 0.0026; the bounds are five of them."""
    spec = LidarSpec(sigma_floor=0.02, sigma_per_m=0.01, dropout_rate=0.0)
    noisy, true = scans(spec, 200)
    z = (noisy - true) / spec.sigma(true)
    assert abs(z.mean()) < 0.019
    assert abs(z.std() - 1.0) < 0.013
    # Proportional to range: beams near the walls' middles (r ≈ 5 m) against beams near
    # the corners (r ≈ 7 m), each with its own σ (4,000+ residuals each: 5 % bounds).
    resid = noisy - true
    for sel in (true < 5.2, true > 6.8):
        assert resid[:, sel].std() == pytest.approx(float(spec.sigma(true[sel]).mean()), rel=0.05)
    assert resid[:, true > 6.8].std() > 1.2 * resid[:, true < 5.2].std()
    # Fourth moment of a Gaussian: 3 (a heavy tail or a clipped one would miss it).
    assert (z**4).mean() == pytest.approx(3.0, abs=0.15)


def test_dropouts_happen_at_their_rate() -> None:
    """p = 0.05 over 72,000 beams: standard error 0.0008, bound five of them."""
    noisy, true = scans(LidarSpec(dropout_rate=0.05), 200, seed=3)
    assert np.isfinite(true).all()
    assert np.isinf(noisy).mean() == pytest.approx(0.05, abs=0.004)
    assert (noisy[np.isfinite(noisy)] <= 12.0).all()


def test_same_seed_same_scan_other_seed_other_noise() -> None:
    spec = LidarSpec()
    a, _ = scans(spec, 3, seed=5)
    b, _ = scans(spec, 3, seed=5)
    c, _ = scans(spec, 3, seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(lidar_rng(0).random(4), lidar_rng(1).random(4))


def test_a_rate_changes_which_beams_not_the_noise_of_others() -> None:
    a, _ = scans(LidarSpec(dropout_rate=0.0), 5, seed=9)
    b, _ = scans(LidarSpec(dropout_rate=0.3), 5, seed=9)
    kept = np.isfinite(b)
    np.testing.assert_array_equal(a[kept], b[kept])


def test_noise_past_range_max_is_no_return_and_never_negative() -> None:
    """σ = 0.05 m throughout. A wall 0.02 m ahead: P(N < -0.4σ) = 0.345 of the readings
    would be negative and read 0. A wall 5 m ahead with range_max 5.01 m: P(N > 0.2σ) =
    0.421 of them pass range_max, no return. A wall past range_max: never seen. (2000 and
    4000 draws: standard errors 0.011 and 0.008; bounds four and five of them.)"""
    rng = np.random.default_rng(2)
    exact = {"n_beams": 1, "sigma_floor": 0.05, "sigma_per_m": 0.0, "dropout_rate": 0.0}

    def readings(range_max: float, x: float, n: int) -> np.ndarray:
        lidar = Lidar(LidarSpec(range_max=range_max, **exact), SQUARE)
        return np.array([lidar.scan((x, 5.0, 0.0), rng).ranges[0] for _ in range(n)])

    near = readings(4.99, 9.98, 2000)
    assert near.min() >= 0.0 and (near == 0.0).mean() == pytest.approx(0.345, abs=0.045)
    edge = readings(5.01, 5.0, 4000)
    assert np.isinf(edge).mean() == pytest.approx(0.421, abs=0.04)
    assert (edge[np.isfinite(edge)] <= 5.01).all()
    assert np.isinf(readings(4.99, 5.0, 100)).all()


# -- what the map does not hold -------------------------------------------------------------


def test_a_person_in_front_reads_short_and_is_not_on_the_map() -> None:
    spec = LidarSpec(n_beams=4, sigma_floor=0.0, sigma_per_m=0.0, dropout_rate=0.0)
    lidar = Lidar(spec, SQUARE, person(7.0, 5.0, 0.25))
    r = lidar.true_ranges((5.0, 5.0, 0.0))
    np.testing.assert_allclose(r, [5.0, 5.0, 1.75, 5.0])
    grid = rasterize(SQUARE)
    rows, cols = grid.cell_of(np.array([[5.0 + r[2], 5.0], [5.0 + r[0] * -1, 5.0]]))
    assert grid.data[rows[0], cols[0]] == FREE  # the person: not in the map
    assert grid.data[rows[1], cols[1]] == OCCUPIED  # the wall behind the robot: in it


def test_a_moved_box_reads_short() -> None:
    box = Clutter(
        start=np.zeros((0, 2)),
        end=np.zeros((0, 2)),
        speed=np.zeros(0),
        radius=np.zeros(0),
        phase=np.zeros(0),
        boxes=np.array([[6.0, 4.0, 7.0, 6.0]]),
    )
    lidar = Lidar(LidarSpec(n_beams=4), SQUARE, box)
    np.testing.assert_allclose(lidar.true_ranges((5.0, 5.0, 0.0)), [5.0, 5.0, 1.0, 5.0])


def test_people_walk_back_and_forth_along_their_leg() -> None:
    walker = Clutter(
        start=np.array([[1.0, 1.0]]),
        end=np.array([[5.0, 1.0]]),
        speed=np.array([1.0]),
        radius=np.array([0.25]),
        phase=np.array([0.0]),
        boxes=np.zeros((0, 4)),
    )
    xs = [float(walker.people_at(t)[0][0, 0]) for t in (0.0, 1.0, 4.0, 6.0, 8.0, 9.0)]
    np.testing.assert_allclose(xs, [1.0, 2.0, 5.0, 3.0, 1.0, 2.0])
    lidar = Lidar(
        LidarSpec(n_beams=4, sigma_floor=0, sigma_per_m=0, dropout_rate=0), SQUARE, walker
    )
    assert lidar.true_ranges((5.0, 5.0, 0.0))[0] == pytest.approx(5.0)  # t = 0: away
    assert lidar.true_ranges((3.0, 5.0, 0.0), t=6.0)[1] == pytest.approx(3.75)  # -y: below


def test_drawn_clutter_stays_clear_of_the_walls() -> None:
    w = twin_rooms_layout(np.random.default_rng(0))
    a = draw_clutter(w, np.random.default_rng(1), n_people=4, n_boxes=3)
    b = draw_clutter(w, np.random.default_rng(1), n_people=4, n_boxes=3)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.start, b.start)
    assert a.start.shape == (4, 2) and a.boxes.shape == (3, 4)
    for t in np.linspace(0.0, 60.0, 61):
        centres, radii = a.people_at(float(t))
        assert (distance_to_walls(w.segments, centres) >= 0.6 - 1e-9).all()
        assert ((radii >= 0.2) & (radii <= 0.3)).all()
    centres = (a.boxes[:, :2] + a.boxes[:, 2:]) / 2
    assert (distance_to_walls(w.segments, centres) >= 1.2).all()
    corners = a.boxes[:, [0, 1, 2, 3, 0, 3, 2, 1]].reshape(-1, 2)
    assert (distance_to_walls(w.segments, corners) > 0.0).all()


# -- the bus message ------------------------------------------------------------------------


def test_a_scan_makes_a_valid_message() -> None:
    spec = LidarSpec(n_beams=90, fov_deg=270.0, range_max=4.0, mount=(0.2, -0.1, 0.05))
    scan = Lidar(spec, SQUARE, person(6.0, 5.5, 0.3)).scan((5.0, 5.0, 0.4), lidar_rng(3))
    msg = scan.message(robot_id="r1", seq=4, t=10.0)
    assert isinstance(msg, LaserScan)
    assert decode(LaserScan, encode(msg)) == msg
    frame = decode_scan(encode(msg))
    np.testing.assert_array_equal(frame.ranges, scan.ranges)
    np.testing.assert_allclose(frame.angles, spec.angles(), atol=1e-6)
    assert frame.sensor_pose == (0.2, -0.1, 0.05)
    assert (frame.range_min, frame.range_max) == (0.05, 4.0)
    assert np.isinf(frame.ranges).any() and np.isfinite(frame.ranges).any()
    full = LidarSpec(n_beams=4096).angles()
    assert full[-1] - full[0] < 2 * math.pi
