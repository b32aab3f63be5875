"""``beaconloc reproduce-visual``: the paper's claim end to end, with a camera.

For each seed:

1. a mapping run in the lit room (noise seed ``seed + 1000``, a frame every
   ``--map-frame-every`` steps) → the robot's SIFT front end → EKF-SLAM without ids → a map
   of visual landmarks with descriptors. The map is made once, with the lights on, as a
   site survey would be;
2. localization runs (noise seed ``seed``, a frame every ``--frame-every`` steps) in the lit
   room and in the same room with a dark region, localized on that map by the ``full``
   strategy from matched features, with and without beacons;
   A third room is the dark one with the same beacons as radio beacons (RSSI, 3 m scope),
   for how much the choice of beacon matters where the camera is blind;
3. the ideal range-bearing pipeline on the same runs (true landmark map, known ids), with
   and without beacons, for reference (light does not change it).

It reports features per frame, inlier ratio, wrong-match rate, map size, front-end time
and the localization mean error, overall and inside the dark region, as a table and as
JSON (``OUT/visual.json``). The scenarios are written under ``OUT/scenarios`` and reused
when present (their features are cached there too).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path
from statistics import mean
from typing import Any

from beaconloc.evaluate import evaluate, prepare
from beaconloc.visual import (
    build_visual_map,
    extract_frames,
    localize_visual,
    map_score,
    region_errors,
    run_metrics,
    visual_map_of,
)
from server.protocol.scenario import read_scenario

DARK_REGION = (10.5, 0.0, 16.0, 12.0, 0.08)
"""The dark part of the room: xmin, ymin, xmax, ymax, light gain. It holds the loop's whole
right leg and two of its beacons (b2, b3)."""
ROOMS = ("lit", "dark", "dark-radio")
"""``dark-radio``: the dark room with the six beacons as radio beacons (RSSI) of
:data:`RADIO_RADIUS` m scope instead of 1 m IR discs."""
RADIO_RADIUS = 3.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="results/visual", help="output directory")
    p.add_argument("--seeds", type=int, default=3, help="number of seeds (0..N-1)")
    p.add_argument("--steps", type=int, default=1200, help="steps per run (1000 ≈ one lap)")
    p.add_argument(
        "--frame-every", type=int, default=5, help="localization runs: a frame every K steps"
    )
    p.add_argument(
        "--map-frame-every", type=int, default=2, help="the mapping run: a frame every K steps"
    )
    p.add_argument("--particles", type=int, default=1000, help="particles of the filter")
    p.add_argument("--json", action="store_true", help="print the JSON report only")


def _simulate(
    out: Path, *, seed: int, steps: int, frame_every: int, dark: bool, radio: bool = False
) -> Path:
    """Write (or reuse) one camera scenario through the ``simulate`` command itself."""
    if (out / "camera" / "camera.json").is_file() and (out / "scenario.json").is_file():
        return out
    from clients.sim.cli import main as simulate_main

    argv = [str(out), "--seed", str(seed), "--steps", str(steps), "--force", "--camera"]
    argv += ["--frame-every", str(frame_every)]
    if dark:
        argv += ["--dark-region", ",".join(str(v) for v in DARK_REGION)]
    if radio:
        argv += ["--beacon-kind", "radio", "--beacon-radius", str(RADIO_RADIUS)]
    with contextlib.redirect_stdout(sys.stderr):  # keep stdout for the report (--json)
        rc = simulate_main(argv)
    if rc != 0:
        raise RuntimeError(f"simulate {' '.join(argv)} failed with exit code {rc}")
    return out


def build_map(root: Path, seed: int, args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    """The lit mapping run of ``seed`` and its visual map (with its mapping metrics)."""
    kw = {"steps": args.steps, "frame_every": args.map_frame_every, "dark": False}
    map_dir = _simulate(root / f"map-{seed}", seed=seed + 1000, **kw)
    map_sc = read_scenario(map_dir)
    build = build_visual_map(map_sc, extract_frames(map_dir))
    vmap = visual_map_of(build.ekf, build.origins)
    return vmap, map_score(vmap, build, map_sc)


def run_one(
    root: Path, room: str, seed: int, vmap: Any, mapping: dict[str, Any], args: argparse.Namespace
) -> list[dict[str, Any]]:
    """Every row of one (room, seed): visual and ideal pipelines, with and without beacons."""
    dark = room.startswith("dark")
    regions = [list(DARK_REGION[:4])] if dark else None
    kw = {"steps": args.steps, "frame_every": args.frame_every, "dark": dark}
    kw["radio"] = room == "dark-radio"
    run_dir = _simulate(root / f"{room}-run-{seed}", seed=seed, **kw)
    run_sc = read_scenario(run_dir)
    run_frames = extract_frames(run_dir)
    rows: list[dict[str, Any]] = []
    for beacons in (False, True):
        res = localize_visual(
            run_sc,
            run_frames,
            vmap,
            strategy="full",
            n_particles=args.particles,
            seed=seed,
            use_beacons=beacons,
        )
        m = run_metrics(run_sc, res, dark_regions=regions)
        m.update(mapping)
        m.update(room=room, seed=seed, pipeline="visual", beacons=beacons)
        rows.append(m)
    prepared = prepare(run_sc)
    for beacons in (False, True):
        m, trace = evaluate(
            prepared, strategy="full", n_particles=args.particles, seed=seed, use_beacons=beacons
        )
        if regions:
            assert run_sc.groundtruth is not None
            m.update(region_errors(trace.mean, run_sc.groundtruth.poses, regions))
        m.update(room=room, seed=seed, pipeline="ideal", beacons=beacons)
        rows.append(m)
    return rows


COLUMNS = (
    ("features_per_frame", "features/frame", "{:.0f}"),
    ("inlier_ratio", "inlier ratio", "{:.2f}"),
    ("wrong_match_rate", "wrong matches", "{:.3f}"),
    ("map_landmarks", "map landmarks", "{:.0f}"),
    ("map_error_median_m", "map error m", "{:.3f}"),
    ("frontend_ms_mean", "front end ms", "{:.1f}"),
    ("mean_position_error_m", "mean error m", "{:.3f}"),
    ("dark_mean_error_m", "error in dark m", "{:.3f}"),
)


def summarize(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Means over seeds per (room, pipeline, beacons)."""
    out = []
    for room in ROOMS:
        for pipeline in ("visual", "ideal"):
            for beacons in (False, True):
                group = [
                    r
                    for r in rows
                    if r["room"] == room and r["pipeline"] == pipeline and r["beacons"] == beacons
                ]
                if not group:
                    continue
                s: dict[str, Any] = {
                    "room": room,
                    "pipeline": pipeline,
                    "beacons": beacons,
                    "seeds": len(group),
                }
                for key, _, _ in COLUMNS:
                    vals = [r[key] for r in group if r.get(key) is not None]
                    s[key] = mean(vals) if vals else None
                s["mean_position_error_m_per_seed"] = [r["mean_position_error_m"] for r in group]
                out.append(s)
    return out


def table(summary: list[dict[str, Any]]) -> str:
    head = ["room", "pipeline", "beacons"] + [title for _, title, _ in COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summary:
        cells = [s["room"], s["pipeline"], "yes" if s["beacons"] else "no"]
        for key, _, fmt in COLUMNS:
            v = s.get(key)
            cells.append("–" if v is None else fmt.format(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if (
        args.seeds < 1
        or args.steps < 10
        or min(args.frame_every, args.map_frame_every) < 1
        or args.particles < 1
    ):
        print(
            "error: --seeds, --frame-every, --particles must be >= 1, --steps >= 10",
            file=sys.stderr,
        )
        return 2
    out = Path(args.out)
    root = out / "scenarios"
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for seed in range(args.seeds):
        vmap, mapping = build_map(root, seed, args)
        for room in ROOMS:
            rows.extend(run_one(root, room, seed, vmap, mapping, args))
            if not args.json:
                print(
                    f"{room} seed {seed} done ({time.perf_counter() - t0:.0f} s)", file=sys.stderr
                )
    summary = summarize(rows)
    report = {
        "steps": args.steps,
        "frame_every": args.frame_every,
        "map_frame_every": args.map_frame_every,
        "particles": args.particles,
        "dark_region": list(DARK_REGION),
        "summary": summary,
        "runs": rows,
        "wall_s": time.perf_counter() - t0,
    }
    (out / "visual.json").write_text(json.dumps(report, indent=1, sort_keys=True, default=str))
    md = table(summary)
    (out / "visual.md").write_text(md + "\n")
    if args.json:
        print(json.dumps(report, sort_keys=True, default=str))
    else:
        print(md)
        print(f"\nwrote {out / 'visual.json'} and {out / 'visual.md'}")
    return 0
