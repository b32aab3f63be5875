"""``beaconloc import mrclam DATASET_DIR --robot N OUT_DIR``: a recorded dataset as a scenario
(``beaconloc import rosbag BAG OUT_DIR``: :mod:`beaconloc.commands.rosbag_cmd`; ``beaconloc
import carmen LOG OUT_DIR``: :mod:`beaconloc.commands.carmen_import`)."""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

from beaconloc.commands import carmen_import, rosbag_cmd
from beaconloc.commands.outdir import add_force, holds_scenario
from server.protocol.mrclam import MrclamError, read_mrclam
from server.protocol.scenario import write_scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    m = sub.add_parser(
        "mrclam",
        help="one robot of a UTIAS MRCLAM dataset directory (Leung et al., IJRR 2011)",
        description="Import one robot of a UTIAS MRCLAM dataset directory (Barcodes.dat, "
        "Landmark_Groundtruth.dat, RobotN_{Odometry,Measurement,Groundtruth}.dat) as a "
        "scenario: commanded velocities integrated exactly, readings of robots dropped, "
        "ground truth interpolated at the steps. The noise written is nominal unless "
        "--estimate-noise.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    m.add_argument("dataset", metavar="DATASET_DIR", help="an MRCLAM dataset directory")
    m.add_argument("--robot", type=int, required=True, help="robot number (1-5)")
    m.add_argument("out_dir", metavar="OUT_DIR", help="the scenario directory to write")
    m.add_argument("--dt", type=float, default=0.1, help="step period (s)")
    m.add_argument(
        "--estimate-noise",
        action="store_true",
        help="estimate the sensor and odometry sigmas against the ground truth (an analysis "
        "option; scenario.json says so) instead of writing the nominal ones",
    )
    add_force(m)
    rosbag_cmd.add_import_parser(sub)
    carmen_import.add_import_parser(sub)


def run(args: argparse.Namespace) -> int:
    if args.format == "rosbag":
        return rosbag_cmd.run_import(args)
    if args.format == "carmen":
        return carmen_import.run_import(args)
    if not (math.isfinite(args.dt) and args.dt > 0):
        print(f"error: --dt must be a positive number of seconds, got {args.dt}", file=sys.stderr)
        return 2
    if not 1 <= args.robot <= 5:
        print(f"error: --robot must be 1-5 (MRCLAM's robots), got {args.robot}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    if holds_scenario(out, args.force):
        return 2
    try:
        scenario, report = read_mrclam(
            args.dataset, args.robot, dt=args.dt, estimate_noise=args.estimate_noise
        )
    except (MrclamError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    write_scenario(out, scenario)
    stale = out / "camera"
    if (stale / "camera.json").exists():
        shutil.rmtree(stale)  # frames of an overwritten scenario would no longer match
    print(f"wrote {out} (robot {args.robot}, noise {scenario.meta['noise']}): {report.summary()}")
    return 0
