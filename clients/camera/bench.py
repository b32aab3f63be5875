"""``beaconloc bench camera``: cost of rendering an RGB-D frame and of the SIFT front end.

Poses: ``--poses`` evenly spaced along the first lap of the paper's path (looking along
it). For each, one frame is rendered and its features extracted (after one untimed warm-up
frame); the figures are the median and 90th percentile over the poses. Single-threaded:
the process is pinned to one core and OpenCV runs with one thread (numpy's elementwise
work is single-threaded anyway). ``--compare`` also times alternative SIFT options on the
same frames, with their repeatability (share of features re-found, by descriptor ratio
test and within 5 cm in the world, in the frame rendered 5 steps = 0.2 m further on).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict

import cv2
import numpy as np
from numpy.typing import NDArray

from clients.camera.frontend import DEFAULT_OPTIONS, Features, SiftOptions, extract
from clients.camera.render import CameraModel, Lighting, render
from clients.camera.scene import make_scene
from clients.sim.cli import parse_dark_region
from clients.sim.config import SimConfig
from clients.sim.trajectory import drive

COMPARED = {
    "full-size, 3 layers": SiftOptions(downscale=1),
    "full-size, 2 layers, contrast 0.06": SiftOptions(
        downscale=1, n_octave_layers=2, contrast_threshold=0.06
    ),
    "half-size, 3 layers (default)": DEFAULT_OPTIONS,
    "half-size, 2 layers": SiftOptions(n_octave_layers=2),
    "half-size, 3 layers, contrast 0.03": SiftOptions(contrast_threshold=0.03),
}


def _single_thread() -> str:
    cv2.setNumThreads(1)
    try:
        cpu = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
        return f"pinned to cpu {cpu}, cv2 threads 1"
    except (AttributeError, OSError):  # not Linux
        return "not pinned, cv2 threads 1"


def path_poses(n: int, *, offset: int = 0) -> NDArray[np.float64]:
    """``n`` true poses (n, 3) evenly spaced over the first lap (950 steps) of the paper
    path, each shifted ``offset`` steps further."""
    poses, _ = drive(SimConfig(n_steps=960 + offset), np.random.default_rng(0))
    return np.asarray(poses[np.linspace(0, 950, n).astype(int) + offset], dtype=np.float64)


def _to_world(pose: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.column_stack(
        [
            pose[0] + c * points[:, 0] - s * points[:, 1],
            pose[1] + s * points[:, 0] + c * points[:, 1],
            points[:, 2],
        ]
    )


def repeatability(
    a: Features, pose_a: NDArray[np.float64], b: Features, pose_b: NDArray[np.float64]
) -> float:
    """Share of ``a``'s features whose ratio-test (0.8) match in ``b`` is the same world
    point (within 5 cm, with the true poses)."""
    if len(a) == 0:
        return 0.0
    if len(b) < 2:
        return 0.0
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2)
    wa, wb = _to_world(pose_a, a.points), _to_world(pose_b, b.points)
    good = sum(
        1
        for m in matches
        if len(m) == 2
        and m[0].distance < 0.8 * m[1].distance
        and float(np.linalg.norm(wa[m[0].queryIdx] - wb[m[0].trainIdx])) < 0.05
    )
    return good / len(a)


def _stats(ms: list[float]) -> dict[str, float]:
    return {"median": float(np.median(ms)), "p90": float(np.percentile(ms, 90))}


def _counts(counts: list[int]) -> dict[str, float]:
    return {
        "median": float(np.median(counts)),
        "mean": float(np.mean(counts)),
        "min": float(np.min(counts)),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--poses", type=int, default=50, help="poses along the path")
    p.add_argument("--scene-seed", type=int, default=0, help="scene seed")
    p.add_argument("--max-features", type=int, default=150, help="feature cap per frame")
    p.add_argument(
        "--dark-region",
        action="append",
        default=[],
        metavar="XMIN,YMIN,XMAX,YMAX[,GAIN]",
        help="also count features with this region dimmed (repeatable)",
    )
    p.add_argument("--compare", action="store_true", help="also time alternative SIFT options")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    if args.poses < 2 or args.max_features < 1:
        print("error: --poses must be >= 2 and --max-features >= 1", file=sys.stderr)
        return 2
    try:
        dark = Lighting.dark([parse_dark_region(r) for r in args.dark_region])
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    pinned = _single_thread()
    camera = CameraModel()
    scene = make_scene(args.scene_seed)
    rng = np.random.default_rng(0)
    poses = path_poses(args.poses)
    later = path_poses(args.poses, offset=5)

    render(scene, poses[0], rng)
    extract(*render(scene, poses[0], rng), camera, max_features=args.max_features)
    t_render: list[float] = []
    t_extract: list[float] = []
    counts: list[int] = []
    frames = []
    for pose in poses:
        t0 = time.perf_counter()
        rgb, depth = render(scene, pose, rng)
        t1 = time.perf_counter()
        features = extract(rgb, depth, camera, max_features=args.max_features)
        t2 = time.perf_counter()
        t_render.append((t1 - t0) * 1e3)
        t_extract.append((t2 - t1) * 1e3)
        counts.append(len(features))
        frames.append((rgb, depth))
    fpf = _counts(counts)
    result: dict[str, object] = {
        "poses": args.poses,
        "threads": pinned,
        "image": [camera.width, camera.height],
        "max_features": args.max_features,
        "sift": asdict(DEFAULT_OPTIONS),
        "render_ms": _stats(t_render),
        "extract_ms": _stats(t_extract),
        "features_per_frame": fpf,
    }
    fpf_dark: dict[str, float] | None = None
    if dark.dark_regions:
        fpf_dark = _counts(
            [
                len(extract(*render(scene, p, rng, dark), camera, max_features=args.max_features))
                for p in poses
            ]
        )
        result["dark_regions"] = [list(r) for r in dark.dark_regions]
        result["features_per_frame_dark"] = fpf_dark
    rows: dict[str, dict[str, float]] = {}
    if args.compare:
        later_frames = [render(scene, pose, rng) for pose in later]
        for name, options in COMPARED.items():
            times, reps, n = [], [], []
            for pose, pose_b, (rgb, depth), (rgb_b, depth_b) in zip(
                poses, later, frames, later_frames, strict=True
            ):
                t0 = time.perf_counter()
                fa = extract(rgb, depth, camera, max_features=args.max_features, options=options)
                times.append((time.perf_counter() - t0) * 1e3)
                fb = extract(
                    rgb_b, depth_b, camera, max_features=args.max_features, options=options
                )
                reps.append(repeatability(fa, pose, fb, pose_b))
                n.append(len(fa))
            stats = _stats(times)
            rows[name] = {
                "extract_ms_median": stats["median"],
                "extract_ms_p90": stats["p90"],
                "features_per_frame": float(np.mean(n)),
                "repeatability": float(np.mean(reps)),
            }
        result["compare"] = rows
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench camera: {args.poses} poses along the path, 640 x 480, {pinned}")
    print("| stage | median ms | p90 ms |")
    print("|---|---|---|")
    for label, ms in (("render (RGB + depth)", t_render), ("extract (SIFT + depth)", t_extract)):
        stats = _stats(ms)
        print(f"| {label} | {stats['median']:.1f} | {stats['p90']:.1f} |")
    print(
        f"features per frame: median {fpf['median']:.0f}, mean {fpf['mean']:.1f}, "
        f"min {fpf['min']:.0f}"
    )
    if fpf_dark is not None:
        print(
            f"features per frame with the dark regions: median {fpf_dark['median']:.0f}, "
            f"mean {fpf_dark['mean']:.1f}, min {fpf_dark['min']:.0f}"
        )
    if rows:
        print("| SIFT option | extract median ms | p90 ms | features/frame | repeatability |")
        print("|---|---|---|---|---|")
        for name, row in rows.items():
            print(
                f"| {name} | {row['extract_ms_median']:.1f} | {row['extract_ms_p90']:.1f} "
                f"| {row['features_per_frame']:.0f} | {row['repeatability']:.2f} |"
            )
    return 0
