"""The occupancy grid's distance field and the likelihood-field laser model: hand-computed
values on a 5 × 5 grid with one wall cell, a brute-force check of the distance transform
and of the endpoint projection (rotated grid, offset sensor), skipped readings, the
off-map floor, nav2_amcl's combination and beam skipping."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from server.core.grid import OccupancyGrid, distance_field
from server.core.laser_model import (
    LaserScan,
    LikelihoodFieldConfig,
    beam_indices,
    endpoint_distances,
    log_likelihood,
    used_beams,
)

CONFIG = LikelihoodFieldConfig(z_hit=0.8, z_rand=0.2, sigma_hit=1.0, max_beams=60)
RANGE_MAX = 10.0


def one_wall_grid() -> OccupancyGrid:
    """5 × 5 cells of 1 m, free, with cell (row 2, col 2) occupied: its centre is (2.5, 2.5)."""
    cells = np.zeros((5, 5), dtype=np.int8)
    cells[2, 2] = 100
    return OccupancyGrid(cells=cells, resolution=1.0, origin=(0.0, 0.0, 0.0))


def scan(ranges: list[float], angles: list[float], **kw: object) -> LaserScan:
    return LaserScan(
        ranges=np.array(ranges, dtype=np.float32),
        angles=np.array(angles, dtype=np.float64),
        range_min=float(kw.get("range_min", 0.0)),  # type: ignore[arg-type]
        range_max=RANGE_MAX,
        sensor_pose=kw.get("sensor_pose", (0.0, 0.0, 0.0)),  # type: ignore[arg-type]
    )


def pz(d: float) -> float:
    return 0.8 * math.exp(-d * d / 2.0) + 0.2 / RANGE_MAX


def test_distance_field_on_the_one_wall_grid() -> None:
    f = distance_field(one_wall_grid(), max_distance=2.0)
    d = f.distance[1:-1, 1:-1]
    assert f.distance.dtype == np.float32 and f.distance.shape == (7, 7)
    assert d[2, 2] == 0.0 and d[2, 3] == 1.0 and d[3, 3] == pytest.approx(math.sqrt(2.0))
    assert d[2, 4] == 2.0 and d[0, 4] == 2.0  # 2 and sqrt(8), capped at 2
    assert (f.distance[0] == 2.0).all() and (f.distance[:, -1] == 2.0).all()  # the border


def test_log_likelihood_by_hand_on_the_one_wall_grid() -> None:
    f = distance_field(one_wall_grid(), max_distance=2.0)
    # The robot at the centre of cell (0, 2), facing +y (towards the wall cell).
    robot = np.array([[2.5, 0.5, math.pi / 2]])
    cases = [
        ([2.0], [0.0], pz(0.0)),  # ends in the wall cell
        ([1.0], [0.0], pz(1.0)),  # one cell short of it
        ([1.0], [-math.pi / 2], pz(2.0)),  # to (3.5, 0.5): sqrt(5) from the wall, capped at 2
        ([5.0], [math.pi], pz(2.0)),  # to (2.5, -4.5): off the map, the cap
    ]
    for ranges, angles, p in cases:
        ll = log_likelihood(f, robot, scan(ranges, angles), CONFIG)
        assert ll.dtype == np.float64 and ll.shape == (1,)
        assert ll[0] == pytest.approx(math.log(p), rel=1e-5)
    both = log_likelihood(f, robot, scan([2.0, 1.0], [0.0, 0.0]), CONFIG)
    assert both[0] == pytest.approx(math.log(pz(0.0)) + math.log(pz(1.0)), rel=1e-5)
    amcl = log_likelihood(f, robot, scan([2.0, 1.0], [0.0, 0.0]), replace(CONFIG, combine="amcl"))
    assert amcl[0] == pytest.approx(math.log(1.0 + pz(0.0) ** 3 + pz(1.0) ** 3), rel=1e-5)


def test_unusable_readings_are_skipped() -> None:
    f = distance_field(one_wall_grid(), max_distance=2.0)
    robot = np.array([[2.5, 0.5, math.pi / 2]])
    bad = [RANGE_MAX, 50.0, float("inf"), float("nan"), 0.05, 2.0]
    ll = log_likelihood(f, robot, scan(bad, [0.0] * 6, range_min=0.1), CONFIG)
    assert ll[0] == pytest.approx(math.log(pz(0.0)), rel=1e-5)  # only the last one counts
    r, _ = used_beams(scan(bad, [0.0] * 6, range_min=0.1), CONFIG)
    assert r.tolist() == [2.0]
    # laser_max_range below the scan's: 2.0 is now a max-range reading, and z_rand / 1.5
    capped = replace(CONFIG, laser_max_range=1.5)
    assert log_likelihood(f, robot, scan([2.0], [0.0]), capped)[0] == 0.0
    ll = log_likelihood(f, robot, scan([2.0, 1.0], [0.0, 0.0]), capped)
    assert ll[0] == pytest.approx(math.log(0.8 * math.exp(-0.5) + 0.2 / 1.5), rel=1e-5)


def test_sensor_pose_on_the_robot_is_applied() -> None:
    f = distance_field(one_wall_grid(), max_distance=2.0)
    # The robot at (0.5, 1.5) facing +x; the sensor 1 m ahead and 1 m to the left, turned
    # by +90° less 90° (facing +x): a 1 m beam ends at (2.5, 2.5).
    s = scan([1.0], [0.0], sensor_pose=(1.0, 1.0, 0.0))
    ll = log_likelihood(f, np.array([[0.5, 1.5, 0.0]]), s, CONFIG)
    assert ll[0] == pytest.approx(math.log(pz(0.0)), rel=1e-5)


def test_endpoints_match_a_brute_force_projection_on_a_rotated_grid() -> None:
    rng = np.random.default_rng(5)
    cells = rng.choice(np.array([-1, 0, 100], dtype=np.int8), size=(23, 31), p=[0.2, 0.75, 0.05])
    grid = OccupancyGrid(cells=cells, resolution=0.1, origin=(1.0, -2.0, 0.7))
    f = distance_field(grid, max_distance=0.8)
    occ = np.argwhere(grid.occupied)
    rows, cols = np.indices(cells.shape)
    brute = np.sqrt(
        ((rows[..., None] - occ[:, 0]) ** 2 + (cols[..., None] - occ[:, 1]) ** 2).min(axis=-1)
    )
    brute = np.minimum(brute * 0.1, 0.8)
    np.testing.assert_allclose(f.distance[1:-1, 1:-1], brute, atol=1e-5)

    centre = grid.cell_centers(np.array(11), np.array(15))
    n = 50
    particles = np.column_stack(
        [
            centre[0] + rng.normal(0, 0.5, n),
            centre[1] + rng.normal(0, 0.5, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )
    sensor = (0.2, -0.1, 0.3)
    s = LaserScan.regular(
        rng.uniform(0.1, 1.5, 40),
        angle_min=-2.0,
        angle_increment=0.1,
        range_min=0.0,
        range_max=5.0,
        sensor_pose=sensor,
    )
    got = endpoint_distances(f, particles, s, CONFIG)
    # float64 reference: compose the poses, project, floor, look up (off-map: the cap)
    th = particles[:, 2]
    sx = particles[:, 0] + np.cos(th) * sensor[0] - np.sin(th) * sensor[1]
    sy = particles[:, 1] + np.sin(th) * sensor[0] + np.cos(th) * sensor[1]
    ang = th[:, None] + sensor[2] + s.angles[None, :]
    ex = sx[:, None] + s.ranges[None, :] * np.cos(ang)
    ey = sy[:, None] + s.ranges[None, :] * np.sin(ang)
    uv = np.floor(grid.world_to_grid(np.stack([ex, ey], axis=-1))).astype(int)
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < 31) & (uv[..., 1] >= 0) & (uv[..., 1] < 23)
    want = np.full(ex.shape, 0.8)
    want[inside] = brute[uv[..., 1][inside], uv[..., 0][inside]]
    # float32 projection may put an endpoint within ~1e-5 cells of a border in the next cell
    agree = np.isclose(got, want, atol=1e-5)
    assert agree.mean() > 0.995 and 0.5 < inside.mean() < 1.0


def test_unknown_cells_can_be_made_far() -> None:
    cells = np.array([[100, -1, -1, 0]], dtype=np.int8)
    grid = OccupancyGrid(cells=cells, resolution=1.0)
    np.testing.assert_allclose(distance_field(grid).distance[1, 1:-1], [0, 1, 2, 2])
    far = distance_field(grid, unknown_is_far=True)
    np.testing.assert_allclose(far.distance[1, 1:-1], [0, 2, 2, 2])
    empty = distance_field(OccupancyGrid(cells=np.zeros((3, 3), np.int8), resolution=1.0))
    assert (empty.distance == 2.0).all()


def test_beam_indices_are_even_and_keep_both_ends() -> None:
    idx = beam_indices(180, 60)
    assert idx.shape == (60,) and idx[0] == 0 and idx[-1] == 179
    assert set(np.diff(idx).tolist()) <= {3, 4}
    np.testing.assert_array_equal(beam_indices(30, 60), np.arange(30))


def test_beam_skipping_leaves_out_a_beam_the_particles_disagree_on() -> None:
    f = distance_field(one_wall_grid(), max_distance=2.0)
    rng = np.random.default_rng(3)
    particles = np.column_stack(
        [2.5 + rng.normal(0, 0.05, 20), 0.5 + rng.normal(0, 0.05, 20), np.full(20, math.pi / 2)]
    )
    # beam 0 ends on the wall for every particle; beam 1 ends in open space (a person)
    s = scan([2.0, 1.0], [0.0, -math.pi / 2])
    skip = replace(CONFIG, beam_skip=True, beam_skip_distance=0.5, beam_skip_threshold=0.3)
    only_wall = log_likelihood(f, particles, scan([2.0], [0.0]), CONFIG)
    np.testing.assert_allclose(log_likelihood(f, particles, s, skip), only_wall)
    # not converged: every beam counts
    full = log_likelihood(f, particles, s, CONFIG)
    np.testing.assert_allclose(log_likelihood(f, particles, s, skip, converged=False), full)
    assert (full < only_wall).all()
    # every beam disagrees: skipping would leave nothing, so all are used
    off = scan([1.0, 1.0], [-math.pi / 2, math.pi / 2])
    np.testing.assert_allclose(
        log_likelihood(f, particles, off, skip), log_likelihood(f, particles, off, CONFIG)
    )


def test_the_true_pose_scores_best_on_a_room() -> None:
    """A 4 m × 3 m room seen by a 90-beam scan cast by hand: the true pose outscores
    poses 0.3 m or 5° away."""
    res = 0.05
    cells = np.zeros((70, 90), dtype=np.int8)
    cells[5, 5:86] = cells[65, 5:86] = 100
    cells[5:66, 5] = cells[5:66, 85] = 100
    grid = OccupancyGrid(cells=cells, resolution=res, origin=(-0.25, -0.25, 0.0))
    f = distance_field(grid)
    # walls at x = 0 and 4 (cell centres at 0.025 past the cell edge), y = 0 and 3
    x0, x1, y0, y1 = 0.025, 4.025, 0.025, 3.025
    pose = np.array([1.3, 1.1, 0.4])
    angles = np.linspace(-math.pi, math.pi, 90, endpoint=False)
    ang = pose[2] + angles
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore"):
        tx = np.where(c > 0, (x1 - pose[0]) / c, (x0 - pose[0]) / c)
        ty = np.where(s > 0, (y1 - pose[1]) / s, (y0 - pose[1]) / s)
    ranges = np.minimum(np.abs(tx), np.abs(ty))
    sc = LaserScan(ranges=ranges.astype(np.float32), angles=angles, range_min=0.0, range_max=8.0)
    offsets = np.array([[0, 0, 0], [0.3, 0, 0], [-0.3, 0, 0], [0, 0.3, 0], [0, 0, 0.087]])
    ll = log_likelihood(f, pose + offsets, sc, LikelihoodFieldConfig(max_beams=90))
    assert np.argmax(ll) == 0 and (ll[1:] < ll[0] - 5.0).all()


def test_bench_laser_prints_a_row_per_size(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from beaconloc.bench import laser as bench_laser
    from beaconloc.cli import main
    from server.protocol.gridfile import GridMap, write_grid_file

    monkeypatch.setattr(bench_laser, "pin_one_core", lambda: "not pinned")
    argv = ["bench", "laser", "--particles", "10", "20", "--beams", "5", "--calls", "2"]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "generated 40 m floor (800 x 800 cells" in out
    assert "| 10 | 5 |" in out and "| 20 | 5 |" in out
    g = one_wall_grid()
    write_grid_file(
        tmp_path / "m.yaml", GridMap(cells=g.cells, resolution=g.resolution, origin=g.origin)
    )
    assert main([*argv, "--map", str(tmp_path / "m.yaml")]) == 0
    assert "(5 x 5 cells" in capsys.readouterr().out
    assert main([*argv, "--map", str(tmp_path / "missing.yaml")]) == 1  # OSError: exit 1


def test_moving_map_and_particles_together_leaves_the_likelihood_unchanged() -> None:
    """The model depends on where the particles are relative to the map, not on the world
    frame: a rigid motion applied to the grid's origin and to every particle changes no
    log-likelihood (up to endpoints that float32 puts across a cell border), and a batch
    scores each particle as it scores it alone."""
    rng = np.random.default_rng(11)
    cells = rng.choice(np.array([-1, 0, 100], dtype=np.int8), size=(40, 50), p=[0.1, 0.8, 0.1])
    base = OccupancyGrid(cells=cells, resolution=0.1, origin=(0.0, 0.0, 0.0))
    particles = np.column_stack(
        [rng.uniform(1, 4, 200), rng.uniform(1, 3, 200), rng.uniform(-3, 3, 200)]
    )
    s = LaserScan.regular(
        rng.uniform(0.2, 2.0, 90),
        angle_min=-math.pi,
        angle_increment=2 * math.pi / 90,
        range_min=0.0,
        range_max=5.0,
        sensor_pose=(0.1, 0.05, 0.2),
    )
    ll = log_likelihood(distance_field(base), particles, s, CONFIG)
    alone = [log_likelihood(distance_field(base), p[None], s, CONFIG)[0] for p in particles[:10]]
    np.testing.assert_allclose(ll[:10], alone)
    for tx, ty, yaw in [(3.0, -7.0, 0.0), (-120.0, 45.5, 1.1), (0.5, 0.25, -2.9)]:
        c, sn = math.cos(yaw), math.sin(yaw)
        moved = OccupancyGrid(cells=cells, resolution=0.1, origin=(tx, ty, yaw))
        x, y = particles[:, 0], particles[:, 1]
        moved_particles = np.column_stack(
            [tx + c * x - sn * y, ty + sn * x + c * y, particles[:, 2] + yaw]
        )
        got = log_likelihood(distance_field(moved), moved_particles, s, CONFIG)
        assert np.mean(np.isclose(got, ll, rtol=0, atol=1e-3)) > 0.97


def test_bad_config_and_grid_are_refused() -> None:
    with pytest.raises(ValueError, match="sigma_hit"):
        LikelihoodFieldConfig(sigma_hit=0.0)
    with pytest.raises(ValueError, match="not both 0"):
        LikelihoodFieldConfig(z_hit=0.0, z_rand=0.0)
    with pytest.raises(ValueError, match="max_beams"):
        LikelihoodFieldConfig(max_beams=0)
    with pytest.raises(ValueError, match="int8"):
        OccupancyGrid(cells=np.zeros((2, 2), dtype=np.int16), resolution=0.1)
    with pytest.raises(ValueError, match="resolution"):
        OccupancyGrid(cells=np.zeros((2, 2), dtype=np.int8), resolution=float("nan"))
    with pytest.raises(ValueError, match="max_distance"):
        distance_field(one_wall_grid(), max_distance=0.0)
    no_beams = log_likelihood(
        distance_field(one_wall_grid()), np.zeros((3, 3)), scan([float("inf")], [0.0]), CONFIG
    )
    np.testing.assert_array_equal(no_beams, np.zeros(3))
