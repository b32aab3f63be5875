"""beaconloc: indoor localization with landmarks, artificial beacons and a particle filter.

Strategies: none = plain MCL (Table 1 of the paper); paper = the paper's beacon strategy
control; full = the project's best (beacon likelihood, sensor resetting, recovery)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

# name -> (module, its add-arguments function, its run function, help)
COMMANDS: dict[str, tuple[str, str, str, str]] = {
    "demo": (
        "beaconloc.demo",
        "add_arguments",
        "run",
        "router, server and three robots; Ctrl-C stops",
    ),
    "router": ("server.bus.router", "add_arguments", "run", "a Zenoh router (local stand-in)"),
    "server": ("beaconloc.runner", "add_arguments", "run", "the localization server (REST + bus)"),
    "robot": ("clients.robot", "add_robot_arguments", "run_robot", "one simulated robot, live"),
    "robots": ("clients.robot", "add_robots_arguments", "run_robots_cmd", "N simulated robots"),
    "kidnap": ("clients.robot", "add_kidnap_arguments", "run_kidnap", "teleport a simulated robot"),
    "replay": ("clients.replay", "add_arguments", "run", "publish a recorded scenario live"),
    "record": (
        "clients.record",
        "add_arguments",
        "run",
        "record a robot from the bus to a scenario",
    ),
    "simulate": (
        "clients.sim.cli",
        "add_arguments",
        "run",
        "simulate a robot in the paper's world and write a scenario",
    ),
    "map": (
        "beaconloc.commands.map_build",
        "add_map_arguments",
        "run",
        "maps: a landmark map from a scenario (EKF-SLAM), an occupancy grid from a laser log",
    ),
    "import": (
        "beaconloc.commands.import_cmd",
        "add_arguments",
        "run",
        "import a recorded dataset (UTIAS MRCLAM, rosbag2, CARMEN laser log) as a scenario",
    ),
    "export": (
        "beaconloc.commands.rosbag_cmd",
        "add_export_arguments",
        "run_export",
        "export a scenario (as a rosbag2 bag)",
    ),
    "evaluate": (
        "beaconloc.commands.evaluate_cmd",
        "add_arguments",
        "run",
        "run the filter over a scenario and score it",
    ),
    "reproduce": (
        "beaconloc.commands.reproduce",
        "add_arguments",
        "run",
        "reproduce the paper's Table 2 and Figs. 11, 13, 14 over many seeds",
    ),
    "reproduce-visual": (
        "beaconloc.commands.reproduce_visual",
        "add_arguments",
        "run",
        "the visual pipeline end to end: camera, SIFT, EKF-SLAM map, localization, lit vs dark",
    ),
}
BENCH: dict[str, tuple[str, str, str, str]] = {
    "frontend": (
        "beaconloc.bench.frontend",
        "add_arguments",
        "run",
        "visual front end per frame: SIFT extract + matching against a built map (one core)",
    ),
    "pf": (
        "beaconloc.bench.pf",
        "add_arguments",
        "run",
        "particle-filter step time against particle count",
    ),
    "laser": (
        "beaconloc.bench.laser",
        "add_arguments",
        "run",
        "likelihood-field laser model time per scan against particles and beams (one core)",
    ),
    "laser-twins": (
        "beaconloc.bench.laser_twins",
        "add_arguments",
        "run",
        "global localization with a lidar in two identical rooms, without and with beacons",
    ),
    "batch": (
        "beaconloc.bench.batch",
        "add_arguments",
        "run",
        "filter CPU per robot-frame: K robots stepped one by one against one batched call",
    ),
    "worker": (
        "beaconloc.bench.worker",
        "add_arguments",
        "run",
        "the service's worker path (decode, session, filter, pose report) per robot-frame, "
        "batched against unbatched, without the bus",
    ),
    "service": (
        "beaconloc.bench.service",
        "add_arguments",
        "run",
        "sensor→pose latency, drops and CPU of router + server + N robots",
    ),
    "soak": (
        "beaconloc.bench.soak",
        "add_arguments",
        "run",
        "router + server + N robots at 10 Hz for a long run: latency, drops, memory, errors",
    ),
    "rest": (
        "beaconloc.bench.rest",
        "add_arguments",
        "run",
        "REST under load (wrk) on GET /robots/{id}/pose: requests/s and p99",
    ),
    "worlds": (
        "beaconloc.bench.worlds",
        "add_arguments",
        "run",
        "every strategy on N generated worlds against an achievable floor: errors, false locks",
    ),
    "real": (
        "beaconloc.bench.real",
        "add_arguments",
        "run",
        "a recorded MRCLAM dataset: full, none and the textbook EKF on every robot, one table",
    ),
    "ekf": (
        "beaconloc.bench.ekf",
        "add_arguments",
        "run",
        "EKF-SLAM update and predict time against landmark count",
    ),
    "store": (
        "beaconloc.bench.store",
        "add_arguments",
        "run",
        "replace and delete a 100k-landmark map while another map is read: times, worst read",
    ),
    "merge": (
        "beaconloc.bench.merge",
        "add_arguments",
        "run",
        "merging a mapping session's landmarks into a stored map, against their sizes",
    ),
    "mrpt": (
        "beaconloc.bench.mrpt",
        "add_arguments",
        "run",
        "landmark RMSE of our EKF-SLAM beside MRPT's kf-slam on the same scenarios",
    ),
    "viewer": (
        "web.bench",
        "add_arguments",
        "run",
        "the viewer's cost per render pass (3 × 2000 and 1 × 20,000 particles)",
    ),
    "camera": (
        "clients.camera.bench",
        "add_arguments",
        "run",
        "RGB-D rendering and SIFT front-end time per 640 × 480 frame, features per frame",
    ),
}


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The whole parser; given ``argv``, only the command that ``argv`` names is wired.

    Wiring a command imports its module (zenoh, OpenCV, viser...), so ``main`` wires just
    the chosen one and ``beaconloc --help`` imports none: the other commands are listed
    with their help line and parse nothing."""
    fmt = argparse.ArgumentDefaultsHelpFormatter
    parser = argparse.ArgumentParser(prog="beaconloc", description=__doc__, formatter_class=fmt)
    parser.add_argument("--version", action=_VersionAction, help="show the version and exit")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    words = None if argv is None else [a for a in argv if not a.startswith("-")]
    for name, spec in COMMANDS.items():
        _add(sub, name, spec, fmt, wire=words is None or words[:1] == [name])
    bench = sub.add_parser("bench", help="benchmarks", description="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, spec in BENCH.items():
        _add(bench_sub, name, spec, fmt, wire=words is None or words[:2] == ["bench", name])
    return parser


def _add(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    spec: tuple[str, str, str, str],
    fmt: type[argparse.HelpFormatter],
    *,
    wire: bool,
) -> None:
    module, add_fn, run_fn, help_text = spec
    p = sub.add_parser(name, help=help_text, description=help_text, formatter_class=fmt)
    if wire:
        mod = importlib.import_module(module)
        getattr(mod, add_fn)(p)
        p.set_defaults(_run=getattr(mod, run_fn))


class _VersionAction(argparse.Action):
    """``--version``, looked up only when asked for (importlib.metadata costs ~30 ms)."""

    def __init__(self, option_strings: Sequence[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help=str(kwargs.get("help", "")))

    def __call__(self, parser: argparse.ArgumentParser, *args: object) -> None:
        print(f"{parser.prog} {_version()}")
        parser.exit()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("beaconloc")
    except PackageNotFoundError:
        return "unknown"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser(sys.argv[1:] if argv is None else argv).parse_args(argv)
    try:
        return int(args._run(args))
    except KeyboardInterrupt:
        return 130
    except OSError as err:  # unwritable output, missing input: say which, no traceback
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
