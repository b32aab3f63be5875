"""``beaconloc map grid LOG --out MAP.yaml``: an occupancy grid from a laser log with known
poses, written in nav2 map_server's format (YAML + PGM, or PNG with ``--png``).

The log is a CARMEN log (:mod:`server.protocol.carmen`). A corrected log's poses (its
FLASER pose, scan-matched) are what the map is built from; a raw log's are odometry, so a
map from one is smeared by its drift (the command says so). The grid is built by log-odds
ray casting (:mod:`server.core.grid_mapping`) and written as map_saver writes trinary
maps (:mod:`server.protocol.gridfile`)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from server.core.grid_mapping import GridMappingConfig, build_grid
from server.protocol.carmen import CarmenError, read_carmen
from server.protocol.gridfile import MAX_CELLS_SIDE, RESOLUTION_M, GridMap, write_grid_file


def add_grid_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``map grid``."""
    defaults = GridMappingConfig()
    p.add_argument("log", metavar="LOG", help="a CARMEN log (.log, .clf, gzipped or not)")
    p.add_argument("--out", required=True, metavar="MAP.yaml", help="map YAML to write")
    p.add_argument(
        "--resolution",
        type=float,
        default=defaults.resolution,
        help="metres per cell (default: %(default)s)",
    )
    p.add_argument(
        "--kind",
        choices=("auto", "corrected", "raw"),
        default="auto",
        help="corrected: FLASER poses are scan-matched; raw (.clf): they are odometry; "
        "auto: told from the ODOM lines (default: %(default)s)",
    )
    p.add_argument(
        "--max-usable-range",
        type=float,
        default=defaults.max_usable_range,
        help="returns beyond this (m) only clear free space, as no-return beams do "
        "(default: %(default)s)",
    )
    p.add_argument(
        "--clear-range",
        type=float,
        default=defaults.clear_range,
        help="how far (m) a beam without a return clears free space (default: %(default)s)",
    )
    p.add_argument("--png", action="store_true", help="write the image as PNG instead of PGM")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def run_grid(args: argparse.Namespace) -> int:
    """Run ``map grid``."""
    out = Path(args.out)
    if out.suffix not in (".yaml", ".yml"):
        return _fail(f"--out must name a .yaml file, got {out}")
    if not out.parent.is_dir():
        return _fail(f"cannot write {out}: directory {out.parent} does not exist")
    lo, hi = RESOLUTION_M
    if not (math.isfinite(args.resolution) and lo <= args.resolution <= hi):
        return _fail(f"--resolution must be in [{lo:g}, {hi:g}] m, got {args.resolution}")
    for name in ("max_usable_range", "clear_range"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            return _fail(f"--{name.replace('_', '-')} must be a positive number, got {value}")
    t0 = time.perf_counter()
    try:
        log = read_carmen(args.log, kind=args.kind)
    except CarmenError as err:
        return _fail(str(err))
    t_read = time.perf_counter() - t0
    poses = log.reference if log.reference is not None else log.poses
    try:
        config = GridMappingConfig(
            resolution=args.resolution,
            no_return_range=log.range_max,
            max_usable_range=args.max_usable_range,
            clear_range=min(args.clear_range, args.max_usable_range),
            max_cells_side=MAX_CELLS_SIDE,
        )
        t1 = time.perf_counter()
        built = build_grid(
            poses, log.ranges, log.angles, sensor_pose=log.sensor_pose, config=config
        )
    except ValueError as err:
        return _fail(str(err))
    t_build = time.perf_counter() - t1
    grid = built.grid
    image = write_grid_file(
        out,
        GridMap(cells=grid.cells, resolution=grid.resolution, origin=grid.origin),
        image_format="png" if args.png else "pgm",
    )
    cells = grid.cells
    report = {
        "map": str(out),
        "image": str(image),
        "log": str(args.log),
        "kind": log.kind,
        "poses": "corrected" if log.reference is not None else "odometry (raw log: smeared)",
        "scans": log.n_scans,
        "beams": int(log.ranges.shape[1]),
        "hits": built.hits,
        "clearing_rays": built.clearing_rays,
        "width": int(cells.shape[1]),
        "height": int(cells.shape[0]),
        "resolution_m": grid.resolution,
        "origin": list(grid.origin),
        "occupied_fraction": float(np.mean(cells == 100)),
        "free_fraction": float(np.mean(cells == 0)),
        "unknown_fraction": float(np.mean(cells < 0)),
        "read_s": t_read,
        "build_s": t_build,
    }
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        width = max(len(k) for k in report)
        for key, value in report.items():
            shown = f"{value:.4f}" if isinstance(value, float) else value
            print(f"{key:<{width}}  {shown}")
    return 0
