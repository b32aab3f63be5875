"""``beaconloc map grid``: log-odds grid mapping from known poses on a synthetic square room
(walls reproduced, inside free, outside unknown, no-return beams clear without walls), the
command end to end on a hand-written CARMEN log, its refusals, and the Intel log: the map
built from the corrected poses, read back from its files, scores each scan's corrected
pose above poses 0.3 m or 5° away."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from beaconloc.commands.map_build import add_map_arguments, run
from server.core.grid import OccupancyGrid, distance_field
from server.core.grid_mapping import GridMappingConfig, build_grid
from server.core.laser_model import LaserScan, LikelihoodFieldConfig, log_likelihood
from server.protocol.carmen import beam_geometry
from server.protocol.gridfile import read_grid_file
from tests.support import INTEL_LOG, needs_intel

ROOM = (0.0, 0.0, 4.0, 3.0)  # xmin, ymin, xmax, ymax: the walls' lines


def room_ranges(pose: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Exact ranges from ``pose`` to the walls of :data:`ROOM` (robot inside it)."""
    x0, y0, x1, y1 = ROOM
    ang = pose[2] + angles
    c, s = np.cos(ang), np.sin(ang)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (x1 - pose[0]) / c, (x0 - pose[0]) / c)
        ty = np.where(s > 0, (y1 - pose[1]) / s, (y0 - pose[1]) / s)
    return np.minimum(np.where(c == 0, np.inf, tx), np.where(s == 0, np.inf, ty))


POSES = np.array(
    [
        [0.8, 0.8, 0.0],
        [2.0, 0.9, 1.5],
        [3.2, 0.8, 3.0],
        [0.8, 2.2, -1.0],
        [2.1, 2.1, 2.0],
        [3.2, 2.2, -2.5],
    ]
)


def room_scans() -> tuple[np.ndarray, np.ndarray]:
    lo, inc = beam_geometry(361)
    angles = lo + inc * np.arange(361)
    ranges = np.stack([room_ranges(p, angles) for p in POSES]).astype(np.float32)
    return ranges, angles


def wall_distance(grid: OccupancyGrid) -> tuple[np.ndarray, np.ndarray]:
    """Per cell, the signed distance of its centre inside the room (negative outside) and
    its distance to the nearest wall line."""
    rows, cols = np.indices(grid.shape)
    xy = grid.cell_centers(rows, cols)
    x, y = xy[..., 0], xy[..., 1]
    x0, y0, x1, y1 = ROOM
    inside = np.minimum.reduce([x - x0, x1 - x, y - y0, y1 - y])
    return inside, np.abs(inside)


def test_square_room_walls_are_reproduced() -> None:
    ranges, angles = room_scans()
    built = build_grid(POSES, ranges, angles, config=GridMappingConfig(resolution=0.05))
    grid = built.grid
    assert built.hits == ranges.size and built.clearing_rays == 0
    inside, to_wall = wall_distance(grid)
    cells = grid.cells
    interior = inside > 0.15
    outside = inside < -0.15
    # nothing occupied away from the walls, and the walls covered: every point of them (a
    # cell from the corners) has an occupied cell centre within 6 cm
    rows, cols = np.nonzero(cells == 100)
    assert (to_wall[rows, cols] < 0.08).all()
    occupied = grid.cell_centers(rows, cols)
    t_x, t_y = np.arange(0.05, 3.96, 0.05), np.arange(0.05, 2.96, 0.05)
    wall_points = np.concatenate(
        [
            np.column_stack([t_x, np.zeros_like(t_x)]),
            np.column_stack([t_x, np.full_like(t_x, 3.0)]),
            np.column_stack([np.zeros_like(t_y), t_y]),
            np.column_stack([np.full_like(t_y, 4.0), t_y]),
        ]
    )
    gap = np.linalg.norm(wall_points[:, None, :] - occupied[None, :, :], axis=2).min(axis=1)
    assert (gap < 0.06).mean() > 0.97
    # inside free, outside never seen
    assert np.mean(cells[interior] == 0) > 0.98
    assert (cells[outside] == -1).all()
    # the grid covers the room plus the margin
    x0, y0, _ = grid.origin
    assert -1.1 <= x0 <= -0.95 and -1.1 <= y0 <= -0.95


def test_wall_cells_count_once_per_scan_and_no_return_beams_only_clear() -> None:
    ranges, angles = room_scans()
    one = build_grid(POSES[:1], ranges[:1], angles)
    # one scan: every hit cell has exactly one l_occupied, however many beams end in it
    hit_values = one.log_odds[one.grid.cells == 100]
    np.testing.assert_allclose(hit_values, GridMappingConfig().l_occupied, rtol=1e-6)
    # every beam without a return: nothing occupied, free out to clear_range (2 m here)
    blind = np.full_like(ranges[:1], 81.83)
    config = GridMappingConfig(clear_range=2.0)
    built = build_grid(POSES[:1], blind, angles, config=config)
    assert built.hits == 0 and built.clearing_rays == 361
    assert not (built.grid.cells == 100).any()
    assert (built.log_odds <= 0).all() and (built.log_odds < 0).sum() > 0
    rows, cols = np.nonzero(built.log_odds < 0)
    d = np.hypot(*(built.grid.cell_centers(rows, cols) - POSES[0, :2]).T)
    assert d.max() < 2.0 + 0.05
    # NaN readings are no readings at all
    nothing = build_grid(POSES[:1], np.full_like(ranges[:1], np.nan), angles)
    assert (nothing.log_odds == 0).all()


def test_bad_inputs_are_refused() -> None:
    ranges, angles = room_scans()
    with pytest.raises(ValueError, match="use a coarser resolution"):
        build_grid(POSES, ranges, angles, config=GridMappingConfig(max_cells_side=50))
    with pytest.raises(ValueError, match="ranges must be"):
        build_grid(POSES, ranges[:, :10], angles)
    bad = POSES.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="poses must be finite"):
        build_grid(bad, ranges, angles)
    with pytest.raises(ValueError, match="free_p < occupied_p"):
        GridMappingConfig(free_p=0.7)


def carmen_room_log(path: Path) -> None:
    ranges, _ = room_scans()
    lines = ["# a square room, corrected poses", "PARAM robot_frontlaser_offset 0.0 nohost 0"]
    for k, (pose, r) in enumerate(zip(POSES, ranges, strict=True)):
        p = " ".join(f"{v:.6f}" for v in pose)
        rr = " ".join(f"{v:.3f}" for v in r)
        lines.append(f"FLASER 361 {rr} {p} {p} {k:.1f} nohost {k:.1f}")
        lines.append(f"ODOM {p} 0 0 0 0 nohost 0")
    path.write_text("\n".join(lines) + "\n")


def map_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="beaconloc map")
    add_map_arguments(parser)
    return run(parser.parse_args(argv))


def test_map_grid_command_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = tmp_path / "room.log"
    carmen_room_log(log)
    out = tmp_path / "room.yaml"
    assert map_cli(["grid", str(log), "--out", str(out), "--resolution", "0.05", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert (
        report["kind"] == "corrected" and report["scans"] == len(POSES) and report["beams"] == 361
    )
    assert (tmp_path / "room.pgm").is_file() and report["image"] == str(tmp_path / "room.pgm")
    total = report["occupied_fraction"] + report["free_fraction"] + report["unknown_fraction"]
    assert total == pytest.approx(1.0)
    g = read_grid_file(out)
    grid = OccupancyGrid(cells=g.cells, resolution=g.resolution, origin=g.origin)
    inside, to_wall = wall_distance(grid)
    assert np.mean(g.cells[inside > 0.15] == 0) > 0.98
    rows, cols = np.nonzero(g.cells == 100)
    assert rows.size > 200 and to_wall[rows, cols].max() < 0.08
    assert report["occupied_fraction"] == pytest.approx(rows.size / g.cells.size)
    # PNG on request
    assert map_cli(["grid", str(log), "--out", str(tmp_path / "p.yaml"), "--png"]) == 0
    np.testing.assert_array_equal(read_grid_file(tmp_path / "p.yaml").cells, g.cells)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--out", "m.json"], "--out must name a .yaml file"),
        (["--out", "nowhere/m.yaml"], "does not exist"),
        (["--out", "m.yaml", "--resolution", "0"], "--resolution must be in [0.001, 10] m"),
        (["--out", "m.yaml", "--clear-range", "nan"], "--clear-range must be a positive"),
    ],
)
def test_map_grid_refuses_bad_options(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    extra: list[str],
    message: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    log = tmp_path / "room.log"
    carmen_room_log(log)
    assert map_cli(["grid", str(log), *extra]) == 2
    assert message in capsys.readouterr().err


def test_map_grid_names_the_bad_line_of_a_log(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "bad.log"
    log.write_text("FLASER 2 1 1 0 0 0 0 0 0 0 h 0\nFLASER 2 1\n")
    assert map_cli(["grid", str(log), "--out", str(tmp_path / "m.yaml")]) == 2
    assert f"{log} line 2:" in capsys.readouterr().err


@needs_intel
def test_intel_map_scores_the_corrected_poses_above_offset_ones(tmp_path: Path) -> None:
    from server.protocol.carmen import read_carmen

    out = tmp_path / "intel.yaml"
    assert map_cli(["grid", str(INTEL_LOG), "--out", str(out)]) == 0
    g = read_grid_file(out)
    field = distance_field(OccupancyGrid(cells=g.cells, resolution=g.resolution, origin=g.origin))
    log = read_carmen(INTEL_LOG)
    assert log.reference is not None
    config = LikelihoodFieldConfig(max_beams=60)
    d, a = 0.3, math.radians(5.0)
    offsets = np.array(
        [[0, 0, 0], [d, 0, 0], [-d, 0, 0], [0, d, 0], [0, -d, 0], [0, 0, a], [0, 0, -a]]
    )
    best = 0
    for k in range(log.n_scans):
        p = log.reference[k]
        c, s = math.cos(p[2]), math.sin(p[2])
        candidates = np.column_stack(
            [
                p[0] + c * offsets[:, 0] - s * offsets[:, 1],
                p[1] + s * offsets[:, 0] + c * offsets[:, 1],
                p[2] + offsets[:, 2],
            ]
        )
        scan = LaserScan.regular(
            log.ranges[k],
            angle_min=log.angle_min,
            angle_increment=log.angle_increment,
            range_min=0.0,
            range_max=log.range_max,
            sensor_pose=log.sensor_pose,
        )
        ll = log_likelihood(field, candidates, scan, config)
        best += bool((ll[1:] < ll[0]).all())
    assert best >= 0.95 * log.n_scans, f"{best} of {log.n_scans} scans"
