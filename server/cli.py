"""beaconloc: indoor localization with landmarks, artificial beacons and a particle filter.

Strategies: none = plain MCL (Table 1 of the paper); paper = the paper's beacon strategy
control; full = the project's best (beacon likelihood, sensor resetting, recovery)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module with add_arguments/run, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("clients.sim.cli", "simulate a robot in the paper's world and write a scenario"),
    "evaluate": ("server.experiments.evaluate_cmd", "run the filter over a scenario and score it"),
    "reproduce": (
        "server.experiments.reproduce",
        "reproduce the paper's Table 2 and Figs. 11, 13, 14 over many seeds",
    ),
}
BENCH: dict[str, tuple[str, str]] = {
    "pf": ("server.experiments.bench", "particle-filter step time against particle count"),
}


def build_parser() -> argparse.ArgumentParser:
    fmt = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(prog="beaconloc", description=__doc__, formatter_class=fmt)
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=fmt)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    bench = sub.add_parser("bench", help="benchmarks", description="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, (module, help_text) in BENCH.items():
        p = bench_sub.add_parser(name, help=help_text, description=help_text, formatter_class=fmt)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("beaconloc")
    except PackageNotFoundError:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        return 130
    except OSError as err:  # unwritable output, missing input: say which, no traceback
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
