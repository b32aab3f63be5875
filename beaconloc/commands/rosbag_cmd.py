"""``beaconloc export rosbag SCENARIO BAG`` and ``beaconloc import rosbag BAG OUT_DIR``:
scenarios as rosbag2 bags and back (:mod:`server.protocol.ros2.bag`), so a ROS user
brings a recorded robot to ``evaluate``, ``map build`` and ``bench real``."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

from beaconloc.commands.outdir import add_force, holds_scenario
from server.protocol.scenario import ScenarioError, read_scenario, write_scenario


def add_export_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="format", required=True, metavar="FORMAT")
    r = sub.add_parser(
        "rosbag",
        help="a scenario as a rosbag2 bag (/odom, /landmarks, /beacons, /truth)",
        description="Write a scenario as a rosbag2 bag: nav_msgs/Odometry on /odom (the "
        "increments integrated in the odom frame), beaconloc_msgs LandmarkReadings on "
        "/landmarks and BeaconDetections on /beacons, geometry_msgs/PoseStamped on /truth, "
        "and the static parts (room, sensor, landmarks, beacons) on /beaconloc/scenario.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    r.add_argument("scenario", metavar="SCENARIO_DIR", help="the scenario to export")
    r.add_argument("bag", metavar="BAG", help="the bag directory to create")
    r.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="bag storage")
    r.add_argument("--force", action="store_true", help="replace an existing bag directory")


def run_export(args: argparse.Namespace) -> int:
    from server.protocol.ros2.bag import write_bag

    try:
        scenario = read_scenario(args.scenario)
    except (ScenarioError, OSError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    bag = Path(args.bag)
    if bag.exists():
        if not args.force:
            print(f"error: {bag} exists; pass --force to replace it", file=sys.stderr)
            return 2
        shutil.rmtree(bag)
    count = write_bag(scenario, bag, storage=args.storage)
    print(f"wrote {bag} ({args.storage}): {scenario.n_steps} steps, {count} messages")
    return 0


def add_import_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The ``rosbag`` format of ``beaconloc import``."""
    r = sub.add_parser(
        "rosbag",
        help="a recorded rosbag2 bag (MCAP or SQLite) as a scenario",
        description="Import a rosbag2 bag as a scenario: one step per message of the "
        "landmarks topic (its stamp), the odometry pose interpolated at each step and "
        "differenced into increments, beacon detections at the nearest step, the truth "
        "pose interpolated at the steps. The room, sensor, landmarks and beacons come from "
        "the bag's /beaconloc/scenario message (bags written by `export rosbag`) or --like.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    r.add_argument("bag", metavar="BAG", help="the bag directory")
    r.add_argument("out_dir", metavar="OUT_DIR", help="the scenario directory to write")
    r.add_argument("--odom-topic", default="/odom", help="nav_msgs/msg/Odometry topic")
    r.add_argument(
        "--landmarks-topic", default="/landmarks", help="beaconloc_msgs/msg/LandmarkReadings"
    )
    r.add_argument(
        "--beacons-topic", default="/beacons", help="beaconloc_msgs/msg/BeaconDetections"
    )
    r.add_argument(
        "--truth-topic",
        default="/truth",
        help="ground truth: PoseStamped, PoseWithCovarianceStamped or Odometry",
    )
    r.add_argument(
        "--like",
        metavar="SCENARIO_DIR",
        help="take the room, sensor, noise, landmarks and beacons from this scenario",
    )
    add_force(r)


def run_import(args: argparse.Namespace) -> int:
    from server.protocol.ros2.bag import BagError, read_bag

    out = Path(args.out_dir)
    if holds_scenario(out, args.force):
        return 2
    try:
        like = read_scenario(args.like) if args.like else None
        scenario, report = read_bag(
            args.bag,
            odom_topic=args.odom_topic,
            landmarks_topic=args.landmarks_topic,
            beacons_topic=args.beacons_topic or None,
            truth_topic=args.truth_topic or None,
            like=like,
        )
    except (BagError, ScenarioError, OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    write_scenario(out, scenario)
    print(f"wrote {out}: {report.summary()}")
    return 0
