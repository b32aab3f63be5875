"""The ``beaconloc simulate`` subcommand: simulate a scenario and write it to a directory."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from clients.sim.config import BEACON_KINDS, SimConfig
from clients.sim.world import simulate
from server.protocol.scenario import write_scenario


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``simulate`` options to ``parser``."""
    defaults = SimConfig()
    parser.add_argument("out_dir", metavar="OUT_DIR", help="directory to write the scenario to")
    parser.add_argument(
        "--landmarks",
        type=int,
        default=defaults.n_landmarks,
        metavar="N",
        help="number of point landmarks",
    )
    parser.add_argument(
        "--beacons",
        type=int,
        default=defaults.n_beacons,
        metavar="B",
        help="number of beacons along the loop",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="noise seed")
    parser.add_argument(
        "--steps", type=int, default=defaults.n_steps, metavar="N", help="time steps of dt s"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing scenario")
    parser.add_argument(
        "--layout-seed",
        type=int,
        default=defaults.layout_seed,
        metavar="L",
        help="landmark layout seed (the paper layout uses %(default)s)",
    )
    parser.add_argument("--beacon-kind", choices=BEACON_KINDS, default=defaults.beacon_kind)
    parser.add_argument(
        "--beacon-radius",
        type=float,
        default=defaults.beacon_radius,
        metavar="R",
        help="beacon scope radius, m",
    )
    parser.add_argument(
        "--miss-rate",
        type=float,
        default=defaults.miss_rate,
        metavar="P",
        help="probability a beacon is not detected inside its scope",
    )
    parser.add_argument(
        "--false-rate",
        type=float,
        default=defaults.false_rate,
        metavar="P",
        help="probability per step of a false detection of each out-of-scope beacon",
    )
    parser.add_argument(
        "--outlier-rate",
        type=float,
        default=defaults.outlier_rate,
        metavar="P",
        help="probability a landmark reading is replaced by clutter",
    )
    parser.add_argument(
        "--dropout-rate",
        type=float,
        default=defaults.dropout_rate,
        metavar="P",
        help="probability a visible landmark is not reported",
    )
    parser.add_argument(
        "--kidnap-step",
        type=int,
        action="append",
        default=[],
        metavar="K",
        help="kidnap the robot at step K (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """The :class:`SimConfig` the parsed options ask for (ValueError if invalid)."""
    return SimConfig(
        n_landmarks=args.landmarks,
        n_beacons=args.beacons,
        n_steps=args.steps,
        layout_seed=args.layout_seed,
        beacon_kind=args.beacon_kind,
        beacon_radius=args.beacon_radius,
        miss_rate=args.miss_rate,
        false_rate=args.false_rate,
        outlier_rate=args.outlier_rate,
        dropout_rate=args.dropout_rate,
        kidnap_steps=tuple(sorted(set(args.kidnap_step))),
    )


def run(args: argparse.Namespace) -> int:
    """Simulate, write the scenario to ``args.out_dir`` and print a one-line summary.

    Returns 0, or 2 (message on stderr) if the options are invalid.
    """
    try:
        config = config_from_args(args)
        scenario = simulate(config, args.seed)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    if (out / "scenario.json").exists() and not args.force:
        print(f"error: {out} already holds a scenario; pass --force to overwrite", file=sys.stderr)
        return 2
    write_scenario(out, scenario)
    print(
        f"wrote {args.out_dir}: {scenario.n_steps} steps, {len(scenario.landmarks.ids)} "
        f"landmarks, {len(scenario.beacons.ids)} beacons, "
        f"{len(scenario.observations.step)} readings, {len(scenario.detections.step)} detections"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m clients.sim OUT_DIR ...``."""
    parser = argparse.ArgumentParser(prog="beaconloc simulate", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))
