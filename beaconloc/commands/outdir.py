"""The output directory of the import commands (``beaconloc import mrclam``, ``carmen``,
``rosbag``): one ``--force`` flag and one refusal, so that no import silently replaces a
scenario already there."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_force(parser: argparse.ArgumentParser) -> None:
    """The ``--force`` flag of an import command."""
    parser.add_argument("--force", action="store_true", help="overwrite an existing scenario")


def holds_scenario(out: Path, force: bool) -> bool:
    """True (after saying so on stderr) if ``out`` already holds a scenario and ``force``
    is not given: the command must then stop (exit status 2) before writing anything."""
    from server.protocol.scenario import SCENARIO_JSON

    if (out / SCENARIO_JSON).exists() and not force:
        print(f"error: {out} already holds a scenario; pass --force to overwrite", file=sys.stderr)
        return True
    return False
