"""clients.sim.walls: the generated layouts and their occupancy grid, which must agree with
the lidar's ray caster (the map a server is given is the world the robot senses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from clients.sim.lidar import Lidar, LidarSpec
from clients.sim.walls import (
    FREE,
    LAYOUTS,
    OCCUPIED,
    UNKNOWN,
    WallWorld,
    box_world,
    corridor_layout,
    distance_to_walls,
    draw_layout,
    rasterize,
    rooms_layout,
    sample_free_points,
    twin_rooms_layout,
    wall_with_doors,
)

SEEDS = range(5)


def world(name: str, seed: int) -> WallWorld:
    return draw_layout(name, np.random.default_rng(seed))


def half_turn(segments: np.ndarray, centre: tuple[float, float]) -> np.ndarray:
    cx, cy = centre
    return np.column_stack(
        [
            2 * cx - segments[:, 0],
            2 * cy - segments[:, 1],
            2 * cx - segments[:, 2],
            2 * cy - segments[:, 3],
        ]
    )


def canonical(segments: np.ndarray) -> np.ndarray:
    """Segments as a sorted set: each with its lesser end first, rows sorted."""
    a, b = segments[:, :2], segments[:, 2:]
    swap = (a[:, 0] > b[:, 0] + 1e-9) | ((np.abs(a[:, 0] - b[:, 0]) <= 1e-9) & (a[:, 1] > b[:, 1]))
    rows = np.where(swap[:, None], np.hstack([b, a]), segments)
    rows = np.round(rows, 6)
    return rows[np.lexsort(rows.T[::-1])]


# -- layouts --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", LAYOUTS)
def test_a_layout_is_its_seeds(name: str) -> None:
    a, b, c = world(name, 7), world(name, 7), world(name, 8)
    np.testing.assert_array_equal(a.segments, b.segments)
    assert a.outline == b.outline and a.spaces == b.spaces
    assert a.segments.shape != c.segments.shape or not np.array_equal(a.segments, c.segments)


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("seed", SEEDS)
def test_a_layout_is_closed_and_its_spaces_tile_the_outline(name: str, seed: int) -> None:
    w = world(name, seed)
    xmin, ymin, xmax, ymax = w.outline
    s = w.segments
    assert (s[:, [0, 2]] >= xmin - 1e-9).all() and (s[:, [0, 2]] <= xmax + 1e-9).all()
    assert (s[:, [1, 3]] >= ymin - 1e-9).all() and (s[:, [1, 3]] <= ymax + 1e-9).all()
    area = sum((x1 - x0) * (y1 - y0) for x0, y0, x1, y1 in w.spaces)
    assert area == pytest.approx((xmax - xmin) * (ymax - ymin))
    # Closed: a beam from anywhere inside meets a wall within the outline's diagonal.
    diagonal = math.hypot(xmax - xmin, ymax - ymin)
    lidar = Lidar(LidarSpec(n_beams=90, range_max=min(diagonal + 1, 1000.0)), w)
    for xy in sample_free_points(w, np.random.default_rng(seed), 10, clearance=0.3):
        assert np.isfinite(lidar.true_ranges((*xy, 0.0))).all()


@pytest.mark.parametrize("seed", SEEDS)
def test_every_wall_between_two_rooms_has_a_door(seed: int) -> None:
    w = rooms_layout(np.random.default_rng(seed), columns=3, rows=2)
    assert len(w.spaces) == 6
    # 4 outline walls, then 2 x 2 column walls and 3 row walls, each cut in two by its door.
    assert len(w.segments) == 4 + 2 * (2 * 2 + 3)
    lengths = np.hypot(w.segments[:, 2] - w.segments[:, 0], w.segments[:, 3] - w.segments[:, 1])
    assert (lengths[4:] >= 0.4 - 1e-9).all()  # the door keeps a jamb at either end


def test_a_wall_with_doors_leaves_the_openings_out() -> None:
    pieces = wall_with_doors((0.0, 2.0), (10.0, 2.0), [(7.0, 1.0), (3.0, 2.0)])
    np.testing.assert_allclose(pieces, [[0, 2, 2, 2], [4, 2, 6.5, 2], [7.5, 2, 10, 2]])
    with pytest.raises(ValueError, match="does not fit"):
        wall_with_doors((0.0, 0.0), (2.0, 0.0), [(1.8, 1.0)])


@pytest.mark.parametrize("seed", SEEDS)
def test_the_twin_rooms_are_unchanged_by_a_half_turn(seed: int) -> None:
    w = twin_rooms_layout(np.random.default_rng(seed))
    xmin, ymin, xmax, ymax = w.outline
    centre = ((xmin + xmax) / 2, (ymin + ymax) / 2)
    np.testing.assert_allclose(
        canonical(half_turn(w.segments, centre)), canonical(w.segments), atol=1e-9
    )
    # ... and by no mirror: the door sits on one side of each room, the pillars off-centre.
    mirrored = w.segments.copy()
    mirrored[:, [0, 2]] = 2 * centre[0] - mirrored[:, [0, 2]]
    assert not np.allclose(canonical(mirrored), canonical(w.segments), atol=1e-6)
    grid = rasterize(w)
    np.testing.assert_array_equal(grid.data, grid.data[::-1, ::-1])
    # A robot in the left room sees exactly what it would see at the turned pose in the right.
    lidar = Lidar(LidarSpec(n_beams=180), w)
    rng = np.random.default_rng(seed)
    for x, y in sample_free_points(w, rng, 20, clearance=0.3):
        theta = float(rng.uniform(-math.pi, math.pi))
        turned = (2 * centre[0] - x, 2 * centre[1] - y, theta + math.pi)
        np.testing.assert_allclose(
            lidar.true_ranges(turned), lidar.true_ranges((x, y, theta)), rtol=1e-9, atol=1e-9
        )


@pytest.mark.parametrize("seed", SEEDS)
def test_the_corridor_doors_look_the_same(seed: int) -> None:
    """Two poses one office apart in the corridor, a short-range scanner: the same scan."""
    w = corridor_layout(np.random.default_rng(seed), n_doors=6)
    office = w.spaces[1][2] - w.spaces[1][0]
    corridor = w.spaces[0]
    lidar = Lidar(LidarSpec(n_beams=360, range_max=office), w)
    rng = np.random.default_rng(seed)
    for _ in range(10):
        x = float(rng.uniform(2 * office, 3 * office))
        y = float(rng.uniform(corridor[1] + 0.3, corridor[3] - 0.3))
        theta = float(rng.uniform(-math.pi, math.pi))
        np.testing.assert_allclose(
            lidar.true_ranges((x + office, y, theta)), lidar.true_ranges((x, y, theta)), atol=1e-9
        )


def test_free_points_keep_their_clearance() -> None:
    w = twin_rooms_layout(np.random.default_rng(2))
    xy = sample_free_points(w, np.random.default_rng(0), 500, clearance=0.4)
    assert xy.shape == (500, 2)
    assert distance_to_walls(w.segments, xy).min() >= 0.4
    with pytest.raises(ValueError, match="wider"):
        sample_free_points(box_world((0, 0, 1, 1)), np.random.default_rng(0), 1, clearance=0.6)


def test_distance_to_walls() -> None:
    w = box_world((0.0, 0.0, 4.0, 2.0))
    np.testing.assert_allclose(
        distance_to_walls(w.segments, np.array([[1.0, 1.0], [3.5, 0.25], [5.0, 3.0]])),
        [1.0, 0.25, math.hypot(1.0, 1.0)],
    )


# -- the grid -------------------------------------------------------------------------------


def test_the_grid_of_a_box_room() -> None:
    """Row 0 at y-min; the walls one cell thick along cell centres; free inside, unknown
    outside."""
    grid = rasterize(box_world((0.0, 0.0, 4.0, 2.0)), resolution=0.1, pad_cells=2)
    assert grid.data.dtype == np.int8 and grid.shape == (2 * 2 + 20 + 1, 2 * 2 + 40 + 1)
    assert grid.resolution == 0.1
    np.testing.assert_allclose(grid.origin, (-0.25, -0.25, 0.0))
    assert set(np.unique(grid.data).tolist()) == {UNKNOWN, FREE, OCCUPIED}
    rows, cols = grid.cell_of(np.array([[0.0, 1.0], [4.0, 1.0], [2.0, 0.0], [2.0, 2.0]]))
    assert rows.tolist() == [12, 12, 2, 22] and cols.tolist() == [2, 42, 22, 22]
    assert (grid.data[rows, cols] == OCCUPIED).all()
    # One cell thick: the cells beside the bottom wall are free inside and unknown outside.
    assert grid.data[3, 22] == FREE and grid.data[1, 22] == UNKNOWN
    assert (grid.data[2, 2:43] == OCCUPIED).all() and (grid.data[3:22, 3:42] == FREE).all()
    assert (grid.data[:2] == UNKNOWN).all() and (grid.data[:, -2:] == UNKNOWN).all()
    assert not grid.data.flags.writeable


def test_a_sloped_wall_is_drawn_without_gaps() -> None:
    w = WallWorld(
        name="slope",
        segments=np.array([[0.0, 0.0, 3.0, 1.3]]),
        outline=(0.0, 0.0, 3.0, 1.3),
        spaces=((0.0, 0.0, 3.0, 1.3),),
    )
    grid = rasterize(w, resolution=0.1)
    t = np.linspace(0.0, 1.0, 2001)[:, None]
    rows, cols = grid.cell_of(t * np.array([[3.0, 1.3]]))
    assert (grid.data[rows, cols] == OCCUPIED).all()
    # ... and 4-connected cells at most 2 per column (no smearing).
    assert (np.count_nonzero(grid.data == OCCUPIED, axis=0) <= 2).all()


@pytest.mark.parametrize("name", LAYOUTS)
@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("resolution", [0.05, 0.1])
def test_the_grid_agrees_with_the_ray_caster(name: str, seed: int, resolution: float) -> None:
    """Every beam's end is in an occupied cell; on its way, every cell whose points are all
    clear of the walls (the sample point more than a cell's diagonal from them) is free."""
    w = world(name, seed)
    grid = rasterize(w, resolution=resolution)
    lidar = Lidar(LidarSpec(n_beams=181, range_max=30.0), w)
    rng = np.random.default_rng(100 + seed)
    angles = LidarSpec(n_beams=181).angles()
    steps = np.arange(0.0, 30.0, resolution)
    checked = 0
    for x, y in sample_free_points(w, rng, 8, clearance=0.3):
        theta = float(rng.uniform(-math.pi, math.pi))
        r = lidar.true_ranges((x, y, theta))
        assert np.isfinite(r).all()
        u = np.column_stack([np.cos(theta + angles), np.sin(theta + angles)])
        end = np.array([x, y]) + r[:, None] * u
        rows, cols = grid.cell_of(end)
        assert (grid.data[rows, cols] == OCCUPIED).all()
        pts = np.array([x, y]) + (steps[None, :, None] * u[:, None, :])[steps[None, :] < r[:, None]]
        clear = distance_to_walls(w.segments, pts) > resolution * math.sqrt(2)
        prow, pcol = grid.cell_of(pts[clear])
        assert (grid.data[prow, pcol] == FREE).all()
        checked += int(clear.sum())
    assert checked > 5_000
