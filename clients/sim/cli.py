"""The ``beaconloc simulate`` subcommand: simulate a scenario and write it to a directory.

With ``--camera`` it also renders the RGB-D camera at the true pose every ``--frame-every``
steps into ``OUT_DIR/camera`` (format: :mod:`clients.camera.frames`)."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from clients.sim.config import BEACON_KINDS, SimConfig
from clients.sim.world import simulate
from clients.sim.worlds import FAULTS
from server.protocol.scenario import Scenario, write_scenario

if TYPE_CHECKING:  # the camera (and OpenCV) is imported only when --camera asks for it
    from clients.camera.render import CameraModel, Lighting
    from clients.camera.scene import Scene

DEFAULT_FRAME_EVERY = 8
"""A frame every 0.8 s (0.32 m of path): 2500 steps -> 313 frames, about 240 MB (a lit
frame is about 0.52 MB of RGB and 0.25 MB of depth PNG; the sensor noise does not
compress). ``--frame-every 5`` (2 Hz, the live camera's rate) makes about 380 MB."""
DEFAULT_DARK_GAIN = 0.08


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
        "--world",
        type=int,
        default=None,
        metavar="W",
        help="write generated world W (clients.sim.worlds: random room, landmarks, path, "
        "beacons and faults) instead of the paper layout; --seed stays the noise seed and "
        "--steps the length; the layout and fault options do not apply",
    )
    parser.add_argument(
        "--kidnap-step",
        type=int,
        action="append",
        default=[],
        metavar="K",
        help="kidnap the robot at step K (repeatable)",
    )
    parser.add_argument(
        "--world-fault",
        default=None,
        choices=FAULTS,
        help="with --world: add this data fault (a wrong map or misread ids, drawn from the "
        "world seed; recorded in scenario.json's faults); without it the world is clean",
    )
    cam = parser.add_argument_group("camera (RGB-D frames, see clients.camera)")
    cam.add_argument(
        "--camera", action="store_true", help="also render RGB-D frames into OUT_DIR/camera"
    )
    cam.add_argument(
        "--frame-every",
        type=int,
        default=DEFAULT_FRAME_EVERY,
        metavar="K",
        help="a frame every K steps (about 0.77 MB per frame)",
    )
    cam.add_argument(
        "--dark-region",
        action="append",
        default=[],
        metavar="XMIN,YMIN,XMAX,YMAX[,GAIN]",
        help=f"dim surfaces seen in this world rectangle to GAIN (default {DEFAULT_DARK_GAIN}); "
        "repeatable",
    )
    cam.add_argument(
        "--scene-seed", type=int, default=0, metavar="S", help="seed of the textured scene"
    )
    cam.add_argument(
        "--camera-fov", type=float, default=90.0, metavar="DEG", help="horizontal field of view"
    )
    cam.add_argument(
        "--camera-max-range", type=float, default=6.0, metavar="M", help="depth range limit, m"
    )


def parse_dark_region(text: str) -> list[float]:
    """``"xmin,ymin,xmax,ymax[,gain]"`` -> 5 floats (ValueError if malformed)."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise ValueError(
            f"--dark-region {text!r}: expected numbers xmin,ymin,xmax,ymax[,gain]"
        ) from None
    if len(values) == 4:
        values.append(DEFAULT_DARK_GAIN)
    if len(values) != 5:
        raise ValueError(f"--dark-region {text!r}: expected 4 or 5 numbers")
    return values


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
        camera_setup = _camera_setup(args, config) if args.camera else None
        if not args.camera and (args.dark_region or args.frame_every != DEFAULT_FRAME_EVERY):
            raise ValueError("--dark-region and --frame-every need --camera")
        if args.world_fault is not None and args.world is None:
            raise ValueError("--world-fault needs --world")
        scenario = _generated(args) if args.world is not None else simulate(config, args.seed)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out_dir)
    if (out / "scenario.json").exists() and not args.force:
        print(f"error: {out} already holds a scenario; pass --force to overwrite", file=sys.stderr)
        return 2
    write_scenario(out, scenario)
    summary = (
        f"wrote {args.out_dir}: {scenario.n_steps} steps, {len(scenario.landmarks.ids)} "
        f"landmarks, {len(scenario.beacons.ids)} beacons, "
        f"{len(scenario.observations.step)} readings, {len(scenario.detections.step)} detections"
    )
    stale = out / "camera"
    if camera_setup is None:
        if (stale / "camera.json").exists():
            shutil.rmtree(stale)  # frames of an overwritten scenario would no longer match
    else:
        from clients.camera.frames import write_frames
        from clients.camera.live import camera_rng

        t0 = time.perf_counter()
        if scenario.groundtruth is None:  # the simulator always has the truth
            raise RuntimeError("simulated scenario without ground truth")
        n = write_frames(
            out,
            scenario.groundtruth.poses,
            scene=camera_setup.scene,
            scene_seed=args.scene_seed,
            camera=camera_setup.camera,
            lighting=camera_setup.lighting,
            frame_every=args.frame_every,
            rng=camera_rng(args.seed),
        )
        summary += f", {n} camera frames ({time.perf_counter() - t0:.1f} s)"
    print(summary)
    return 0


def _generated(args: argparse.Namespace) -> Scenario:
    """The scenario of ``--world`` (ValueError if combined with options it ignores)."""
    from dataclasses import replace

    from clients.sim.worlds import draw_world, generate

    defaults = SimConfig()
    ignored = [
        flag
        for flag, value, default in (
            ("--landmarks", args.landmarks, defaults.n_landmarks),
            ("--beacons", args.beacons, defaults.n_beacons),
            ("--layout-seed", args.layout_seed, defaults.layout_seed),
            ("--beacon-kind", args.beacon_kind, defaults.beacon_kind),
            ("--beacon-radius", args.beacon_radius, defaults.beacon_radius),
            ("--miss-rate", args.miss_rate, defaults.miss_rate),
            ("--false-rate", args.false_rate, defaults.false_rate),
            ("--outlier-rate", args.outlier_rate, defaults.outlier_rate),
            ("--dropout-rate", args.dropout_rate, defaults.dropout_rate),
            ("--camera", args.camera, False),
        )
        if value != default
    ]
    if ignored:
        raise ValueError(f"--world draws its own layout and faults: drop {', '.join(ignored)}")
    spec = draw_world(args.world, n_steps=args.steps, fault=args.world_fault)
    if args.kidnap_step:
        spec = replace(spec, kidnap_steps=tuple(sorted(set(args.kidnap_step))))
        for k in spec.kidnap_steps:
            if not 1 <= k < spec.n_steps:
                raise ValueError(f"kidnap step {k} outside [1, {spec.n_steps})")
    return generate(spec, args.seed)


class _CameraSetup(NamedTuple):
    scene: Scene
    camera: CameraModel
    lighting: Lighting


def _camera_setup(args: argparse.Namespace, config: SimConfig) -> _CameraSetup:
    """Scene, camera and lighting the options ask for (ValueError if invalid)."""
    from clients.camera.render import CameraModel, Lighting
    from clients.camera.scene import make_scene

    if args.frame_every < 1:
        raise ValueError(f"--frame-every must be >= 1, got {args.frame_every}")
    if args.scene_seed < 0:
        raise ValueError(f"--scene-seed must be >= 0, got {args.scene_seed}")
    lighting = Lighting.dark([parse_dark_region(r) for r in args.dark_region])
    camera = CameraModel(hfov_deg=args.camera_fov, max_range=args.camera_max_range)
    scene = make_scene(
        args.scene_seed, room=config.room, waypoints=config.waypoints, max_range=camera.max_range
    )
    return _CameraSetup(scene=scene, camera=camera, lighting=lighting)


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry point: ``python -m clients.sim OUT_DIR ...``."""
    parser = argparse.ArgumentParser(prog="beaconloc simulate", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))
