"""``beaconloc bench laser``: the likelihood-field model's time per scan against the
particle count and the beams used.

The map is ``--map`` (a map_server YAML, e.g. from ``beaconloc map grid``) or, by default,
a generated 40 m × 40 m floor at 5 cm with a wall every 4 m; its distance field is built
once (timed apart). Each call scores one scan of 180 beams (ranges uniform in 0.5–8 m, a
fixed seed) for N particles spread 0.5 m and 0.2 rad around a free cell near the map's
centre. The process is pinned to one core, as in ``bench pf``; figures are medians over
the timed calls.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from beaconloc.bench.common import pin_one_core
from server.core.grid import OccupancyGrid, distance_field
from server.core.laser_model import LaserScan, LikelihoodFieldConfig, log_likelihood
from server.protocol.gridfile import GridFileError, read_grid_file


def generated_floor() -> OccupancyGrid:
    """40 m × 40 m at 5 cm, free, with wall lines every 4 m (doorways cut in them)."""
    cells = np.zeros((800, 800), dtype=np.int8)
    cells[::80, :] = 100
    cells[:, ::80] = 100
    for k in range(40, 800, 80):
        cells[k - 10 : k + 10, ::80] = 0
    return OccupancyGrid(cells=cells, resolution=0.05, origin=(-20.0, -20.0, 0.0))


def time_scans(
    grid: OccupancyGrid, *, particles: int, beams: int, calls: int, combine: str, seed: int = 0
) -> np.ndarray:
    """Wall times (ms) of ``calls`` likelihood evaluations."""
    rng = np.random.default_rng(seed)
    field = distance_field(grid)
    free = np.argwhere(grid.free)
    centre = np.array(grid.shape) / 2.0
    row, col = free[np.argmin(np.sum((free - centre) ** 2, axis=1))]
    x, y = grid.cell_centers(np.array(row), np.array(col))
    cloud = np.column_stack(
        [
            x + rng.normal(0.0, 0.5, particles),
            y + rng.normal(0.0, 0.5, particles),
            rng.normal(0.0, 0.2, particles),
        ]
    )
    scan = LaserScan.regular(
        rng.uniform(0.5, 8.0, 180),
        angle_min=-np.pi / 2,
        angle_increment=np.pi / 180,
        range_min=0.0,
        range_max=30.0,
    )
    config = LikelihoodFieldConfig(max_beams=beams, combine="amcl" if combine == "amcl" else "prob")
    out = np.empty(calls)
    for k in range(calls):
        t0 = time.perf_counter()
        log_likelihood(field, cloud, scan, config)
        out[k] = (time.perf_counter() - t0) * 1e3
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", default=None, metavar="MAP.yaml", help="a map_server map")
    p.add_argument(
        "--particles", type=int, nargs="+", default=[100, 1000, 2000, 5000], help="cloud sizes"
    )
    p.add_argument("--beams", type=int, nargs="+", default=[60, 180], help="max_beams values")
    p.add_argument("--calls", type=int, default=200, help="timed calls per row")
    p.add_argument("--combine", choices=("prob", "amcl"), default="prob")


def run(args: argparse.Namespace) -> int:
    if min(args.particles) < 1 or min(args.beams) < 1 or args.calls < 1:
        print("error: --particles, --beams and --calls must be >= 1", file=sys.stderr)
        return 2
    if args.map is None:
        grid, where = generated_floor(), "generated 40 m floor"
    else:
        try:
            g = read_grid_file(args.map)
        except GridFileError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        grid = OccupancyGrid(cells=g.cells, resolution=g.resolution, origin=g.origin)
        where = args.map
    pinned = pin_one_core()
    t0 = time.perf_counter()
    distance_field(grid)
    field_ms = (time.perf_counter() - t0) * 1e3
    h, w = grid.shape
    print(
        f"bench laser: likelihood field ({args.combine}) on {where} ({w} x {h} cells; "
        f"distance field {field_ms:.1f} ms), one 180-beam scan, {pinned}"
    )
    print("| particles | beams | ms per scan (median) | ns per particle-beam |")
    print("|---|---|---|---|")
    for beams in args.beams:
        for n in args.particles:
            t = time_scans(
                grid, particles=n, beams=beams, calls=args.calls + 5, combine=args.combine
            )[5:]
            used = min(beams, 180)
            ms = float(np.median(t))
            print(f"| {n:,} | {used} | {ms:.3f} | {ms * 1e6 / (n * used):.1f} |")
    return 0
