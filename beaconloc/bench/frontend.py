"""``beaconloc bench frontend``: the visual front end's cost per 640×480 frame, on one core.

Detection + description (SIFT, the robot's :func:`clients.camera.frontend.extract`) and
matching against a visual map (the server's :class:`server.core.visual.VisualMatcher`:
spatial index around the pose prior, ratio test, RANSAC). The map is built by EKF-SLAM
from a mapping run (``simulate --camera``, noise seed 1000); the frames are rendered along a
second run (seed 0) and matched with the true pose as the prior (σ 0.2 m, a tracking
filter's). To show that matching does not grow with the map, the same frames are also
matched against the map tiled ``--tiles`` times side by side (a building of identical
rooms: every copy is a candidate for a global search, only the local one for the index).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--frames", type=int, default=60, help="frames timed")
    p.add_argument("--steps", type=int, default=600, help="steps of the mapping run")
    p.add_argument("--tiles", type=int, default=10, help="copies of the map for the scale test")
    p.add_argument("--work-dir", default=None, help="keep the scenarios here (default: temp)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90))}


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    from beaconloc.visual import build_visual_map, extract_frames, visual_map_of
    from clients.camera.frames import iter_frames, load_camera
    from clients.camera.frontend import extract
    from clients.sim.cli import main as simulate_main
    from server.core.visual import DescriptorIndex, VisualMatcher
    from server.protocol.scenario import read_scenario

    cv2.setNumThreads(1)
    if args.frames < 1 or args.steps < 50 or args.tiles < 1:
        print("error: --frames >= 1, --steps >= 50, --tiles >= 1", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.work_dir or tmp)
        mapping, run_dir = work / "frontend-map", work / "frontend-run"
        for scenario_dir, seed in ((mapping, 1000), (run_dir, 0)):
            if not (scenario_dir / "camera" / "camera.json").is_file():
                argv = [
                    str(scenario_dir),
                    "--camera",
                    "--steps",
                    str(args.steps),
                    "--seed",
                    str(seed),
                ]
                with contextlib.redirect_stdout(sys.stderr):  # stdout is for --json
                    rc = simulate_main([*argv, "--frame-every", "5", "--force"])
                if rc != 0:
                    return 1
        build = build_visual_map(read_scenario(mapping), extract_frames(mapping))
        vmap = visual_map_of(build.ekf, build.origins)
        camera, _ = load_camera(run_dir)
        truth = read_scenario(run_dir).groundtruth
        assert truth is not None
        width = 20.0
        tiled = DescriptorIndex(
            np.arange(len(vmap) * args.tiles),
            np.concatenate([vmap.xy + np.array([width * t, 0.0]) for t in range(args.tiles)]),
            np.concatenate([vmap.descriptors] * args.tiles),
        )
        one = VisualMatcher(DescriptorIndex(vmap.ids, vmap.xy, vmap.descriptors))
        many = VisualMatcher(tiled)
        rng = np.random.default_rng(0)
        t_ext: list[float] = []
        t_match: list[float] = []
        t_tiled: list[float] = []
        t_global: list[float] = []
        feats_n: list[int] = []
        inliers: list[int] = []
        cands: list[int] = []
        for k, (step, rgb, depth) in enumerate(iter_frames(run_dir)):
            if k >= args.frames:
                break
            prior = truth.poses[step, :2]
            t0 = time.perf_counter()
            f = extract(rgb, depth, camera)
            t1 = time.perf_counter()
            m = one.match(f.points, f.descriptors, rng, prior_xy=prior, prior_std=0.2)
            t2 = time.perf_counter()
            mt = many.match(f.points, f.descriptors, rng, prior_xy=prior, prior_std=0.2)
            t3 = time.perf_counter()
            many.match(f.points, f.descriptors, rng)  # no prior: every landmark
            t4 = time.perf_counter()
            t_ext.append((t1 - t0) * 1e3)
            t_match.append((t2 - t1) * 1e3)
            t_tiled.append((t3 - t2) * 1e3)
            t_global.append((t4 - t3) * 1e3)
            feats_n.append(len(f))
            inliers.append(m.n_inliers)
            cands.append(mt.candidates)
        total = [a + b for a, b in zip(t_ext, t_match, strict=True)]
        out: dict[str, Any] = {
            "frames": len(t_ext),
            "map_landmarks": len(vmap),
            "tiled_landmarks": len(tiled),
            "features_per_frame": float(np.mean(feats_n)),
            "inliers_per_frame": float(np.mean(inliers)),
            "extract_ms": _pct(t_ext),
            "match_ms": _pct(t_match),
            "total_ms": _pct(total),
            "match_tiled_indexed_ms": _pct(t_tiled),
            "match_tiled_global_ms": _pct(t_global),
            "tiled_candidates_per_frame": float(np.mean(cands)),
        }
    if args.json:
        print(json.dumps(out, sort_keys=True))
        return 0
    print(
        f"frames {out['frames']}, map {out['map_landmarks']} landmarks, "
        f"{out['features_per_frame']:.0f} features and "
        f"{out['inliers_per_frame']:.0f} inliers per frame"
    )
    for key in (
        "extract_ms",
        "match_ms",
        "total_ms",
        "match_tiled_indexed_ms",
        "match_tiled_global_ms",
    ):
        print(f"{key:<24} median {out[key]['median']:7.2f}   p90 {out[key]['p90']:7.2f}")
    print(
        f"tiled map: {out['tiled_landmarks']} landmarks, "
        f"{out['tiled_candidates_per_frame']:.0f} candidates per frame through the index"
    )
    return 0
