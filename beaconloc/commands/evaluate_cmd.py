"""``beaconloc evaluate SCENARIO_DIR``: run one strategy over a scenario, print metrics."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import TYPE_CHECKING, Any

# Only what the arguments need at the top: `beaconloc evaluate --help` loads no numpy.
from beaconloc import overrides
from beaconloc.defaults import (
    DEFAULT_START_SIGMA_THETA_RAD,
    DEFAULT_START_SIGMA_XY_M,
    STRATEGY_NAMES,
)

if TYPE_CHECKING:
    from server.protocol.scenario import Scenario


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO_DIR", help="a scenario directory")
    p.add_argument("--particles", type=int, default=1000, help="particle count")
    p.add_argument(
        "--strategy",
        choices=(*STRATEGY_NAMES, "ekf"),
        default="full",
        help="none: plain MCL; paper: the paper's strategy control; full: the project's best; "
        "ekf: the textbook EKF baseline with the readings' true ids, started at the true "
        "pose (1 cm, 1 deg) or at --start-pose/--start-truth with --start-sigma "
        "(ignores --particles, --seed and --no-beacons)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the filter's random draws")
    p.add_argument(
        "--no-beacons", action="store_true", help="withhold the beacons (strategy none always does)"
    )
    p.add_argument(
        "--sensor-sigma-scale",
        type=float,
        default=1.0,
        help="multiply the filter's range and bearing sigmas (the scenario's are the truth)",
    )
    p.add_argument(
        "--odometry-sigma-scale",
        type=float,
        default=1.0,
        help="multiply the filter's odometry sigmas (dx, dy and dtheta per step)",
    )
    start = p.add_mutually_exclusive_group()
    start.add_argument(
        "--start-pose",
        metavar="X,Y,THETA_DEG",
        help="start the filter around this known pose (m, m, degrees; write "
        "--start-pose=-1,2,90 for a negative x) instead of its uniform or beacon start; "
        "for ekf, instead of the true step-0 pose",
    )
    start.add_argument(
        "--start-truth",
        action="store_true",
        help="start around the scenario's step-0 ground-truth pose (shorthand for --start-pose)",
    )
    p.add_argument(
        "--start-sigma",
        metavar="SXY,STHETA_DEG",
        help="spread of a known start: sigma of x and y (m) and of the heading (degrees) "
        f"[default: {DEFAULT_START_SIGMA_XY_M:g},{math.degrees(DEFAULT_START_SIGMA_THETA_RAD):g}]",
    )
    p.add_argument(
        "--map",
        metavar="MAP_FILE",
        help="localize on this beaconloc.map/1 file (e.g. from `map build`) instead of the "
        "scenario's true landmarks",
    )
    p.add_argument(
        "--pipeline",
        choices=("ideal", "visual"),
        default="ideal",
        help="ideal: the scenario's range-bearing readings with ids; visual: its camera frames "
        "through the SIFT front end, matched to a visual map (--map, or one built from this "
        "scenario first)",
    )
    overrides.add_argument(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--trace",
        metavar="FILE",
        help="also write the run step by step to this CSV: time, true and reported pose, the "
        "reported covariance, health, and the modes as JSON (to recompute coverage95 and "
        "overconfident_s elsewhere); --pipeline ideal only",
    )


def run(args: argparse.Namespace) -> int:
    if args.particles < 1:
        print("error: --particles must be at least 1", file=sys.stderr)
        return 2
    for flag, value in (
        ("--sensor-sigma-scale", args.sensor_sigma_scale),
        ("--odometry-sigma-scale", args.odometry_sigma_scale),
    ):
        if not (math.isfinite(value) and value > 0):
            print(f"error: {flag} must be a finite positive number, got {value}", file=sys.stderr)
            return 2
    problem = overrides.check(args.overrides)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    if args.overrides and args.strategy == "ekf":
        print("error: --set changes a particle filter's preset, not the ekf", file=sys.stderr)
        return 2
    if args.start_sigma is not None and args.start_pose is None and not args.start_truth:
        print("error: --start-sigma needs --start-pose or --start-truth", file=sys.stderr)
        return 2
    try:
        sigma_xy, sigma_theta = (
            (DEFAULT_START_SIGMA_XY_M, DEFAULT_START_SIGMA_THETA_RAD)
            if args.start_sigma is None
            else _start_sigma(args.start_sigma)
        )
        start_pose = None if args.start_pose is None else _start_pose(args.start_pose)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    from beaconloc.baseline import evaluate_ekf, true_id_informative
    from beaconloc.evaluate import StartPose, evaluate, prepare
    from server.core.maps import LandmarkMap
    from server.protocol.mapfile import MapFileError, read_map_file
    from server.protocol.scenario import ScenarioError, read_scenario

    try:
        scenario = read_scenario(args.scenario)
    except (ScenarioError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if scenario.groundtruth is None:
        print(f"error: {args.scenario} has no groundtruth.csv to score against", file=sys.stderr)
        return 2
    if args.start_truth:
        start_pose = [float(v) for v in scenario.groundtruth.poses[0]]
    start = None if start_pose is None else StartPose.of(start_pose, sigma_xy, sigma_theta)
    if args.pipeline == "visual":
        if args.trace is not None:
            print("error: --trace runs on --pipeline ideal only", file=sys.stderr)
            return 2
        if args.strategy == "ekf":
            print("error: --strategy ekf runs on --pipeline ideal only", file=sys.stderr)
            return 2
        if start is not None or args.odometry_sigma_scale != 1.0:
            print(
                "error: --start-pose, --start-truth and --odometry-sigma-scale run on "
                "--pipeline ideal only",
                file=sys.stderr,
            )
            return 2
        try:
            metrics = _evaluate_visual(args, scenario)
        except (ValueError, MapFileError, OSError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return _print(metrics, args.json)
    landmarks = None
    if args.map is not None:
        try:
            ids, xy, _ = read_map_file(args.map).arrays()
        except (MapFileError, OSError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        landmarks = LandmarkMap.from_arrays(ids, xy)
    prepared = prepare(scenario, landmarks=landmarks)
    if args.strategy == "ekf":
        metrics, ekf = evaluate_ekf(
            prepared,
            start_pose=None if start is None else start.pose,
            start_cov=None if start is None else start.covariance(),
            sensor_sigma_scale=args.sensor_sigma_scale,
            odometry_sigma_scale=args.odometry_sigma_scale,
        )
        if args.map is not None:
            metrics["map_file"] = str(args.map)
        if args.trace is not None and not _write_trace(
            args.trace,
            scenario,
            mean=ekf.mean,
            cov=ekf.cov,
            modes=ekf.modes,
            informative=true_id_informative(prepared),
        ):
            return 2
        return _print(metrics, args.json)
    metrics, trace = evaluate(
        prepared,
        strategy=args.strategy,
        n_particles=args.particles,
        seed=args.seed,
        use_beacons=False if args.no_beacons else None,
        sensor_sigma_scale=args.sensor_sigma_scale,
        odometry_sigma_scale=args.odometry_sigma_scale,
        start=start,
        overrides=args.overrides,
    )
    if args.map is not None:
        metrics["map_file"] = str(args.map)
    if args.trace is not None:
        assert trace.cov is not None and trace.informative is not None
        if not _write_trace(
            args.trace,
            scenario,
            mean=trace.mean,
            cov=trace.cov,
            modes=trace.modes,
            informative=trace.informative,
            health=trace.health,
        ):
            return 2
    return _print(metrics, args.json)


def _write_trace(path: str, scenario: Scenario, **run: Any) -> bool:
    """:func:`beaconloc.evaluate.write_trace` of a run of ``scenario`` (its ground truth
    beside the run's arrays ``run``); False, with the error printed, if it cannot be
    written."""
    from beaconloc.evaluate import write_trace

    assert scenario.groundtruth is not None
    try:
        write_trace(path, t=scenario.groundtruth.t, truth=scenario.groundtruth.poses, **run)
    except OSError as err:
        print(f"error: --trace: {err}", file=sys.stderr)
        return False
    return True


def _numbers(text: str, count: int, flag: str, what: str) -> list[float]:
    parts = text.split(",")
    if len(parts) != count:
        raise ValueError(f"{flag} takes {what}, got {text!r}")
    try:
        values = [float(part) for part in parts]
    except ValueError:
        raise ValueError(f"{flag} takes {what}, got {text!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{flag} must be finite numbers, got {text!r}")
    return values


def _start_pose(text: str) -> list[float]:
    """``X,Y,THETA_DEG`` as (x, y, theta rad)."""
    x, y, theta_deg = _numbers(text, 3, "--start-pose", "X,Y,THETA_DEG (m, m, degrees)")
    return [x, y, math.radians(theta_deg)]


def _start_sigma(text: str) -> tuple[float, float]:
    """``SXY,STHETA_DEG`` as (sigma_xy m, sigma_theta rad), both positive."""
    sxy, stheta_deg = _numbers(text, 2, "--start-sigma", "SXY,STHETA_DEG (m, degrees)")
    if not (sxy > 0 and stheta_deg > 0):
        raise ValueError(f"--start-sigma must be positive, got {text!r}")
    return sxy, math.radians(stheta_deg)


def _evaluate_visual(args: argparse.Namespace, scenario: Scenario) -> dict[str, Any]:
    from beaconloc.visual import (
        build_visual_map,
        extract_frames,
        localize_visual,
        map_score,
        run_metrics,
        visual_map_from_file,
        visual_map_of,
    )
    from server.protocol.mapfile import read_map_file

    frames = extract_frames(args.scenario)
    extra: dict[str, Any] = {}
    if args.map is not None:
        vmap = visual_map_from_file(read_map_file(args.map))
        extra["map_file"] = str(args.map)
    else:  # map this very run first (optimistic: the same trajectory twice)
        build = build_visual_map(scenario, frames)
        vmap = visual_map_of(build.ekf, build.origins)
        extra.update(map_score(vmap, build, scenario), map_file=None)
    res = localize_visual(
        scenario,
        frames,
        vmap,
        strategy=args.strategy,
        n_particles=args.particles,
        seed=args.seed,
        use_beacons=not args.no_beacons and args.strategy != "none",
    )
    regions = [list(r[:4]) for r in frames.dark_regions]
    metrics = run_metrics(scenario, res, dark_regions=regions or None)
    metrics.update(extra)
    metrics.update(
        pipeline="visual",
        strategy=args.strategy,
        particles=args.particles,
        seed=args.seed,
        map_landmarks=len(vmap),
    )
    return metrics


def _print(metrics: dict[str, Any], as_json: bool) -> int:
    if as_json:
        print(json.dumps(metrics, sort_keys=True))
        return 0
    width = max(len(k) for k in metrics)
    for key, value in metrics.items():
        shown = f"{value:.4f}" if isinstance(value, float) else value
        print(f"{key:<{width}}  {shown}")
    return 0
