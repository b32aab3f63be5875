"""``beaconloc evaluate SCENARIO_DIR``: run one strategy over a scenario, print metrics."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from server.core.localizer import STRATEGIES
from server.core.maps import LandmarkMap
from server.protocol.mapfile import MapFileError, read_map_file
from server.protocol.scenario import Scenario, ScenarioError, read_scenario
from server.service.baseline import evaluate_ekf
from server.service.evaluate import evaluate, prepare


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", metavar="SCENARIO_DIR", help="a scenario directory")
    p.add_argument("--particles", type=int, default=1000, help="particle count")
    p.add_argument(
        "--strategy",
        choices=(*STRATEGIES, "ekf"),
        default="full",
        help="none: plain MCL; paper: the paper's strategy control; full: the project's best; "
        "ekf: the textbook EKF baseline, started at the true pose with the readings' true ids "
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
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.particles < 1:
        print("error: --particles must be at least 1", file=sys.stderr)
        return 2
    if not args.sensor_sigma_scale > 0:
        print("error: --sensor-sigma-scale must be positive", file=sys.stderr)
        return 2
    try:
        scenario = read_scenario(args.scenario)
    except (ScenarioError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if scenario.groundtruth is None:
        print(f"error: {args.scenario} has no groundtruth.csv to score against", file=sys.stderr)
        return 2
    if args.pipeline == "visual":
        if args.strategy == "ekf":
            print("error: --strategy ekf runs on --pipeline ideal only", file=sys.stderr)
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
        metrics, _ = evaluate_ekf(prepared, sensor_sigma_scale=args.sensor_sigma_scale)
        if args.map is not None:
            metrics["map_file"] = str(args.map)
        return _print(metrics, args.json)
    metrics, _ = evaluate(
        prepared,
        strategy=args.strategy,
        n_particles=args.particles,
        seed=args.seed,
        use_beacons=False if args.no_beacons else None,
        sensor_sigma_scale=args.sensor_sigma_scale,
    )
    if args.map is not None:
        metrics["map_file"] = str(args.map)
    return _print(metrics, args.json)


def _evaluate_visual(args: argparse.Namespace, scenario: Scenario) -> dict[str, Any]:
    from server.experiments.visual import (
        build_visual_map,
        extract_frames,
        localize_visual,
        map_score,
        run_metrics,
        visual_map_from_file,
        visual_map_of,
    )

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
