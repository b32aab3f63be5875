"""The ``beaconloc`` command. Subcommands import their modules lazily, so that
``beaconloc --help`` stays fast and each command loads only what it needs."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module with add_arguments/run, help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("clients.sim.cli", "simulate a robot in the paper's world and write a scenario"),
    "evaluate": ("server.experiments.evaluate_cmd", "run the filter over a scenario and score it"),
    "reproduce": ("server.experiments.reproduce", "reproduce the paper's Table 2 and Fig. 11"),
}
BENCH: dict[str, tuple[str, str]] = {
    "pf": ("server.experiments.bench", "particle-filter step time against particle count"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="beaconloc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    bench = sub.add_parser("bench", help="benchmarks", description="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, (module, help_text) in BENCH.items():
        p = bench_sub.add_parser(name, help=help_text, description=help_text)
        mod = importlib.import_module(module)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
