"""``beaconloc bench laser-twins``: global localization with a lidar in two identical rooms,
without beacons and with one IR beacon per room.

The world is the simulator's twin-rooms layout (:func:`clients.sim.walls.twin_rooms_layout`:
two rooms that a half turn maps onto each other, so two poses, one per room, explain every
scan), its grid the simulator's rasterization, its scans the simulator's lidar
(:class:`clients.sim.lidar.Lidar`, 360 beams, 12 m, range noise and dropouts). The robot
drives a rectangular loop 0.6 m inside the left room at 0.4 m/s (dt 0.1 s, a scan per
step, odometry with 1 cm and 0.5° of noise per step). Each seed draws a layout, a run and a
filter; the filter (``full``, odometry inflation 2, or with ``--clusters`` its belief of
several hypotheses) starts uniform over the grid's free space.

Without beacons, no estimator can tell the rooms apart: the figure is how often the filter
is **confidently wrong** (error > 1 m while its reported spread is under 0.3 m), as a share
of the steps after the first 5 s, and how many runs end so. With beacons (IR discs of 1 m,
one at a corner of the loop in the left room and its half-turn image in the right one;
detection when within the disc, 5 % misses), the figure is the seconds from the first
detection until the error is under 0.3 m for good (to the end of the run).
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from typing import Any

import numpy as np

from clients.sim.lidar import Lidar, LidarSpec
from clients.sim.walls import WallWorld, rasterize, twin_rooms_layout
from server.core.grid import OccupancyGrid
from server.core.laser_model import LaserScan, LikelihoodFieldConfig
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    LocalizerConfig,
    config_for_strategy,
)
from server.core.localizer_config import with_clusters
from server.core.maps import BeaconMap, LandmarkMap
from server.core.motion import OdometryNoise

DT = 0.1
SPEED = 0.4
INSET = 0.6
BEACON_RADIUS = 1.0
MISS_RATE = 0.05
WRONG_M = 1.0
SURE_M = 0.3
SETTLE_S = 5.0


def loop_path(world: WallWorld, n: int) -> np.ndarray:
    """(n, 3) poses along a rectangle ``INSET`` inside the left room, counter-clockwise."""
    x0, y0, x1, y1 = world.spaces[0]
    corners = np.array(
        [
            [x0 + INSET, y0 + INSET],
            [x1 - INSET, y0 + INSET],
            [x1 - INSET, y1 - INSET],
            [x0 + INSET, y1 - INSET],
        ]
    )
    seg = np.roll(corners, -1, axis=0) - corners
    lengths = np.hypot(*seg.T)
    s = (np.arange(n) * SPEED * DT) % lengths.sum()
    edges = np.concatenate(([0.0], np.cumsum(lengths)))
    k = np.searchsorted(edges, s, side="right") - 1
    frac = (s - edges[k]) / lengths[k]
    xy = corners[k] + seg[k] * frac[:, None]
    theta = np.arctan2(seg[k, 1], seg[k, 0])
    return np.column_stack([xy, theta])


def increments(poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Robot-frame increments between consecutive poses, with noise; row 0 zeros."""
    d = np.diff(poses, axis=0)
    c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    dth = np.mod(d[:, 2] + np.pi, 2 * np.pi) - np.pi
    u = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth])
    u += rng.normal(0.0, 1.0, u.shape) * np.array([0.01, 0.01, math.radians(0.5)])
    return np.vstack([np.zeros(3), u])


def run_seed(
    seed: int, *, beacons: bool, particles: int, seconds: float, clusters: bool = False
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    world = twin_rooms_layout(rng)
    g = rasterize(world, resolution=0.05)
    grid = OccupancyGrid(cells=g.data, resolution=g.resolution, origin=g.origin)
    spec = LidarSpec(n_beams=360, range_max=12.0)
    lidar = Lidar(spec, world)
    n = round(seconds / DT)
    truth = loop_path(world, n)
    odo = increments(truth, rng)
    _, y0, x1, y1 = world.spaces[0]
    a = np.array([x1 - INSET, y1 - INSET])  # a corner of the loop
    cx, cy = x1, (y0 + y1) / 2.0  # the half turn's centre
    b = np.array([2 * cx - a[0], 2 * cy - a[1]])
    bmap = (
        BeaconMap.from_arrays(("A", "B"), [a, b], [BEACON_RADIUS] * 2, ("ir", "ir"))
        if beacons
        else BeaconMap.empty()
    )
    base = LocalizerConfig(
        odometry=OdometryNoise(sigma_xy=0.01, sigma_theta=math.radians(0.5)),
        laser=LikelihoodFieldConfig(),
    )
    config = replace(config_for_strategy("full", particles, base=base), odometry_inflation=2.0)
    if clusters:
        config = with_clusters(config)
    loc = Localizer(
        config,
        landmarks=LandmarkMap.from_arrays(np.zeros(0, dtype=np.int64), np.zeros((0, 2))),
        beacons=bmap,
        room=world.outline,
        rng=np.random.default_rng(1000 + seed),
        grid=grid,
    )
    sense = np.random.default_rng(2000 + seed)
    err = np.zeros(n)
    spread = np.zeros(n)
    n_modes = np.zeros(n, dtype=np.int64)
    first_detection = None
    for k in range(n):
        scan = lidar.scan(truth[k], sense)
        det = np.zeros(len(bmap), dtype=bool)
        if beacons:
            d = np.hypot(*(bmap.xy - truth[k, :2]).T)
            det = (d <= bmap.radius) & (sense.random(len(bmap)) >= MISS_RATE)
            if det.any() and first_detection is None:
                first_detection = k
        res = loc.step(
            odo[k] if k else None,
            LandmarkReadings.no_frame(),
            BeaconReadings(detected=det, rssi=np.full(len(bmap), np.nan)),
            LaserScan.regular(
                scan.ranges,
                angle_min=spec.angle_min,
                angle_increment=spec.angle_increment,
                range_min=spec.range_min,
                range_max=spec.range_max,
            ),
        )
        err[k] = math.hypot(*(res.estimate.mean[:2] - truth[k, :2]))
        spread[k] = res.estimate.position_std
        n_modes[k] = len(res.modes)
    settled = np.arange(n) * DT >= SETTLE_S
    wrong = (err > WRONG_M) & (spread < SURE_M)
    out: dict[str, Any] = {
        "seed": seed,
        "confidently_wrong_fraction": float(wrong[settled].mean()),
        "ends_confidently_wrong": bool(wrong[-1]),
        "final_error_m": float(err[-1]),
        "final_spread_m": float(spread[-1]),
        "multimodal_fraction": float((n_modes[settled] >= 2).mean()),
    }
    if beacons:
        bad = np.flatnonzero(err >= SURE_M)
        good_from = 0 if bad.size == 0 else int(bad[-1]) + 1
        out["first_detection_s"] = None if first_detection is None else first_detection * DT
        out["resolved_after_detection_s"] = (
            None
            if first_detection is None or good_from >= n
            else max(0.0, (good_from - first_detection) * DT)
        )
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seeds", type=int, default=10, help="layouts and runs")
    p.add_argument("--particles", type=int, default=2000, help="particle count")
    p.add_argument("--seconds", type=float, default=60.0, help="run length (s)")
    p.add_argument(
        "--clusters", action="store_true", help="the belief of several hypotheses (with_clusters)"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.particles < 1 or not args.seconds > SETTLE_S:
        print("error: --seeds, --particles >= 1 and --seconds > 5 needed")
        return 2
    doc: dict[str, Any] = {}
    for beacons in (False, True):
        rows = [
            run_seed(
                s,
                beacons=beacons,
                particles=args.particles,
                seconds=args.seconds,
                clusters=args.clusters,
            )
            for s in range(args.seeds)
        ]
        key = "one beacon per room" if beacons else "no beacons"
        summary: dict[str, Any] = {
            "runs": len(rows),
            "confidently_wrong_fraction_mean": float(
                np.mean([r["confidently_wrong_fraction"] for r in rows])
            ),
            "runs_ending_confidently_wrong": sum(r["ends_confidently_wrong"] for r in rows),
        }
        if beacons:
            resolved = [r["resolved_after_detection_s"] for r in rows]
            ok = [v for v in resolved if v is not None]
            summary["resolved_runs"] = len(ok)
            summary["resolved_after_detection_s_max"] = max(ok) if ok else None
            summary["resolved_after_detection_s_median"] = float(np.median(ok)) if ok else None
        doc[key] = {"summary": summary, "runs": rows}
    if args.json:
        print(json.dumps(doc))
    else:
        for key, part in doc.items():
            print(f"{key}: {json.dumps(part['summary'])}")
            for r in part["runs"]:
                print("   ", json.dumps(r))
    return 0
