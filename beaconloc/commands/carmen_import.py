"""``beaconloc import carmen LOG OUT_DIR``: a CARMEN laser log as a scenario with scans.

One step per scan (the FLASER lines), at the scan's time: the step's odometry is the raw
odometry's motion from the previous scan to this one, in the robot frame of the previous
one (:mod:`server.protocol.carmen` rebuilds the raw odometry of a corrected log from its
ODOM lines; a raw log's is its ``odom_*`` fields). A corrected log's scan-matched poses are
the ground truth (``groundtruth.csv``), and the occupancy grid is built from them
(:func:`server.core.grid_mapping.build_grid`, the map ``beaconloc map grid`` writes): the
map a filter is then given comes from the same log it localizes on. A raw log has no
ground truth and no grid (a map built from its drifting odometry would be smeared); give
it one with ``--grid MAP.yaml``.

The scenario has no landmarks and no beacons; ``scenario.json``'s ``laser`` block is the
log's front laser, ``room`` the grid's bounds (else the odometry's, plus 2 m), ``dt`` the
median time between scans, ``odometry`` the nominal per-step noise ``--sigma-xy`` and
``--sigma-theta-deg`` (constant per step, whatever the motion).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from beaconloc.commands.outdir import add_force, holds_scenario
from server.core.grid_mapping import GridMappingConfig, build_grid
from server.protocol.angles import wrap_angle
from server.protocol.carmen import CarmenError, CarmenLog, read_carmen
from server.protocol.gridfile import MAX_CELLS_SIDE, GridFileError, GridMap, read_grid_file
from server.protocol.scenario import (
    BeaconDetections,
    Beacons,
    GroundTruth,
    Landmarks,
    LaserSpec,
    Observations,
    OdometrySpec,
    Scans,
    Scenario,
    SensorSpec,
    write_scenario,
)

DEFAULT_SIGMA_XY_M = 0.05
DEFAULT_SIGMA_THETA_DEG = 3.0
ROOM_MARGIN_M = 2.0


def increments(poses: np.ndarray) -> np.ndarray:
    """(S, 3) robot-frame increments from pose k-1 to pose k of ``poses`` (S, 3); row 0
    zeros."""
    d = np.diff(poses, axis=0)
    c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    u = np.column_stack(
        [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle(d[:, 2])]
    )
    return np.vstack([np.zeros((1, 3)), u])


def scenario_from_log(
    log: CarmenLog,
    *,
    grid: GridMap | None,
    sigma_xy: float = DEFAULT_SIGMA_XY_M,
    sigma_theta_deg: float = DEFAULT_SIGMA_THETA_DEG,
    source: str = "",
) -> Scenario:
    """The scenario of ``log`` (module docstring), with ``grid`` as its map (or None)."""
    n = log.n_scans
    t = log.times - log.times[0]
    dt = float(np.median(np.diff(t))) if n > 1 else 1.0
    if not (math.isfinite(dt) and dt > 0):
        dt = 1.0
    if grid is not None:
        h, w = grid.shape
        x0, y0, _ = grid.origin
        room = (x0, y0, x0 + w * grid.resolution, y0 + h * grid.resolution)
    else:
        xy = log.odometry[:, :2] if log.reference is None else log.reference[:, :2]
        lo, hi = xy.min(axis=0) - ROOM_MARGIN_M, xy.max(axis=0) + ROOM_MARGIN_M
        room = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    odometry = increments(log.odometry)
    truth = None
    if log.reference is not None:
        truth = log.reference.copy()
        truth[:, 2] = wrap_angle(truth[:, 2])
    meta: dict[str, Any] = {
        "source": "carmen",
        "log": source,
        "kind": log.kind,
        "t0": float(log.times[0]),
        "noise": "nominal",
    }
    return Scenario(
        dt=dt,
        n_steps=n,
        room=room,
        sensor=SensorSpec(),
        odometry_noise=OdometrySpec(sigma_xy=sigma_xy, sigma_theta_deg=sigma_theta_deg),
        landmarks=Landmarks(ids=np.zeros(0, dtype=np.int64), xyz=np.zeros((0, 3))),
        beacons=Beacons(ids=(), xy=np.zeros((0, 2)), radius=np.zeros(0), kind=()),
        odometry=odometry,
        observations=Observations(
            step=np.zeros(0, dtype=np.int64),
            landmark_id=np.zeros(0, dtype=np.int64),
            range=np.zeros(0),
            bearing=np.zeros(0),
        ),
        detections=BeaconDetections(
            step=np.zeros(0, dtype=np.int64), beacon_id=(), rssi=np.zeros(0)
        ),
        groundtruth=None if truth is None else GroundTruth(t=t, poses=truth),
        meta=meta,
        laser=LaserSpec(
            angle_min=log.angle_min,
            angle_increment=log.angle_increment,
            range_min=0.0,
            range_max=log.range_max,
            n_beams=int(log.ranges.shape[1]),
            sensor_pose=log.sensor_pose,
        ),
        scans=Scans(step=np.arange(n, dtype=np.int64), ranges=np.asarray(log.ranges, np.float32)),
        grid=grid,
    )


def grid_of(log: CarmenLog, *, resolution: float = 0.05) -> GridMap:
    """The grid built from a corrected log's scan-matched poses (``map grid``'s)."""
    assert log.reference is not None
    config = GridMappingConfig(
        resolution=resolution, no_return_range=log.range_max, max_cells_side=MAX_CELLS_SIDE
    )
    built = build_grid(
        log.reference, log.ranges, log.angles, sensor_pose=log.sensor_pose, config=config
    )
    g = built.grid
    return GridMap(cells=g.cells, resolution=g.resolution, origin=g.origin)


def add_import_parser(sub: Any) -> None:
    c = sub.add_parser(
        "carmen",
        help="a CARMEN laser log (corrected .log or raw .clf, gzipped or not) with its scans",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    c.add_argument("log", metavar="LOG", help="a CARMEN log")
    c.add_argument("out_dir", metavar="OUT_DIR", help="the scenario directory to write")
    c.add_argument(
        "--kind", choices=("auto", "corrected", "raw"), default="auto", help="the log's kind"
    )
    c.add_argument("--grid", metavar="MAP.yaml", help="use this map instead of building one")
    c.add_argument("--resolution", type=float, default=0.05, help="built grid's m per cell")
    c.add_argument(
        "--sigma-xy", type=float, default=DEFAULT_SIGMA_XY_M, help="nominal odometry sigma (m)"
    )
    c.add_argument(
        "--sigma-theta-deg",
        type=float,
        default=DEFAULT_SIGMA_THETA_DEG,
        help="nominal odometry heading sigma (deg)",
    )
    add_force(c)


def run_import(args: argparse.Namespace) -> int:
    out = Path(args.out_dir)
    if holds_scenario(out, args.force):
        return 2
    for name in ("resolution", "sigma_xy", "sigma_theta_deg"):
        value = getattr(args, name)
        if not (math.isfinite(value) and value > 0):
            print(f"error: --{name.replace('_', '-')} must be positive", file=sys.stderr)
            return 2
    try:
        log = read_carmen(args.log, kind=args.kind)
        if args.grid is not None:
            grid: GridMap | None = read_grid_file(args.grid)
        elif log.reference is not None:
            grid = grid_of(log, resolution=args.resolution)
        else:
            grid = None
        scenario = scenario_from_log(
            log,
            grid=grid,
            sigma_xy=args.sigma_xy,
            sigma_theta_deg=args.sigma_theta_deg,
            source=Path(args.log).name,
        )
    except (CarmenError, GridFileError, OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    write_scenario(out, scenario)
    what = "ground truth from the corrected poses" if log.reference is not None else "no truth"
    grid_note = "no grid" if grid is None else f"grid {grid.shape[1]}x{grid.shape[0]}"
    print(f"wrote {out} ({log.kind} log, {log.n_scans} scans, {what}, {grid_note})")
    return 0
