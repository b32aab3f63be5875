"""``beaconloc reproduce``: the paper's experiments (Table 2, Figs. 11-14) over many seeds.

The world is the simulator's fixed paper layout (``clients.sim``): a 16 m × 12 m room,
a closed waypoint loop driven at 0.4 m/s for 2500 steps of 0.1 s, landmarks drawn once
from layout seed 2013 (the 20- and 30-landmark worlds are prefixes of the 100-landmark
one), six IR beacons of 1 m radius at equal arc length along the loop, the first above
the start. The paper's sensor (6 m, ±45°, 0.008 m, 1°) and odometry (0.005 m, 2° per
step). The seed changes the sensor and odometry noise and the filter's draws; every
strategy of one seed runs on the same scenario (paired comparison).

Strategies per case: ``paper`` is the paper's method — plain MCL with a uniform start
when the case has no beacons, strategy control when it has; ``full`` is the project's
best, with the beacons withheld in the cases without beacons.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from beaconloc.evaluate import evaluate, prepare
from clients.sim.config import SimConfig
from clients.sim.world import simulate


@dataclass(frozen=True)
class Case:
    key: str
    figure: str
    landmarks: int
    particles: int
    beacons: bool
    published_m: float | None


CASES: tuple[Case, ...] = (
    Case("t2-800-no", "Fig. 13(a)", 20, 800, False, 3.5510),
    Case("t2-2000-no", "Fig. 14(a)", 20, 2000, False, 1.0791),
    Case("t2-800-yes", "Fig. 13(b)", 20, 800, True, 0.4248),
    Case("t2-2000-yes", "Fig. 14(b)", 20, 2000, True, 0.2589),
    Case("f11-100-2000", "Fig. 11(a)", 100, 2000, False, None),
    Case("f11-100-1000", "Fig. 11(c)", 100, 1000, False, None),
    Case("f11-30-1000", "Fig. 11(d)", 30, 1000, False, None),
)
STRATEGIES = ("paper", "full")
N_BEACONS = 6


def run_job(
    case: Case, strategy: str, seed: int, steps: int, keep_trace: bool, pipeline: bool = True
) -> dict[str, Any]:
    scenario = simulate(
        SimConfig(n_landmarks=case.landmarks, n_beacons=N_BEACONS, n_steps=steps), seed
    )
    filter_strategy = "none" if (strategy == "paper" and not case.beacons) else strategy
    metrics, trace = evaluate(
        prepare(scenario),
        strategy=filter_strategy,  # type: ignore[arg-type]
        n_particles=case.particles,
        seed=seed,
        use_beacons=case.beacons,
    )
    out: dict[str, Any] = {"case": case.key, "strategy": strategy, "metrics": metrics}
    if strategy == "full" and pipeline:
        # The paper's whole pipeline: an EKF-SLAM mapping run (its own noise, seed + 1000)
        # builds the map; the same localization run is scored on that map.
        from beaconloc.commands.map_build import build_map
        from server.core.maps import LandmarkMap

        mapping_run = simulate(
            SimConfig(n_landmarks=case.landmarks, n_beacons=N_BEACONS, n_steps=steps),
            seed + 1000,
        )
        ekf, _ = build_map(mapping_run)
        lms = ekf.landmarks()
        built = LandmarkMap.from_arrays(lms.ids[lms.confirmed], lms.xy[lms.confirmed])
        on_built, _ = evaluate(
            prepare(scenario, landmarks=built),
            strategy="full",
            n_particles=case.particles,
            seed=seed,
            use_beacons=case.beacons,
        )
        out["built_map"] = on_built
    if keep_trace:
        assert scenario.groundtruth is not None
        out["trace"] = {
            "truth": scenario.groundtruth.poses.tolist(),
            "mean": trace.mean.tolist(),
            "std": trace.std.tolist(),
            "landmarks": scenario.landmarks.xyz[:, :2].tolist(),
            "beacons": np.column_stack([scenario.beacons.xy, scenario.beacons.radius]).tolist()
            if case.beacons
            else [],
            "room": list(scenario.room),
            "dt": scenario.dt,
        }
    return out


def summarize(results: list[dict[str, Any]], cases: tuple[Case, ...]) -> list[dict[str, Any]]:
    rows = []
    for case in cases:
        row: dict[str, Any] = {"case": case, "by_strategy": {}}
        for strategy in STRATEGIES:
            ms = [
                r["metrics"] for r in results if r["case"] == case.key and r["strategy"] == strategy
            ]
            if not ms:
                continue
            err = np.array([m["mean_position_error_m"] for m in ms])
            conv = [m["converged_step"] for m in ms]
            row["by_strategy"][strategy] = {
                "seeds": len(ms),
                "mean_m": float(err.mean()),
                "sd_m": float(err.std(ddof=1)) if len(ms) > 1 else 0.0,
                "median_m": float(np.median(err)),
                "worst_m": float(err.max()),
                "converged_by_40": sum(c is not None and c <= 40 for c in conv),
                "step_ms_median": float(np.median([m["step_ms_median"] for m in ms])),
            }
        built = [
            r["built_map"]["mean_position_error_m"]
            for r in results
            if r["case"] == case.key and "built_map" in r
        ]
        if built:
            e = np.array(built)
            row["built_map"] = {
                "seeds": len(built),
                "mean_m": float(e.mean()),
                "sd_m": float(e.std(ddof=1)) if len(built) > 1 else 0.0,
                "worst_m": float(e.max()),
            }
        rows.append(row)
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    lines = [
        "| Case | Landmarks | Particles | Beacons | Paper (published) | `paper` (ours) "
        "| `full` (ours) | `full` on an EKF-SLAM map | seeds converged ≤ 40 steps |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        c: Case = row["case"]
        cells = []
        for s in STRATEGIES:
            st = row["by_strategy"].get(s)
            cells.append(
                "—"
                if st is None
                else f"{st['mean_m']:.4f} ± {st['sd_m']:.4f} m (worst {st['worst_m']:.3f})"
            )
        conv = ", ".join(
            f"{x} {st['converged_by_40']}/{st['seeds']}"
            for x, st in ((x, row["by_strategy"].get(x)) for x in STRATEGIES)
            if st
        )
        pub = "—" if c.published_m is None else f"{c.published_m:.4f} m"
        bm = row.get("built_map")
        cells.append(
            f"{bm['mean_m']:.4f} ± {bm['sd_m']:.4f} m (worst {bm['worst_m']:.3f})" if bm else "—"
        )
        beacons = "yes" if c.beacons else "no"
        lines.append(
            f"| {c.figure} | {c.landmarks} | {c.particles} | {beacons} | {pub} | "
            + " | ".join(cells)
            + f" | {conv} |"
        )
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, default=Path("results"), help="results folder")
    p.add_argument("--seeds", type=int, default=10, help="seeds per case (0..N-1)")
    p.add_argument("--steps", type=int, default=2500, help="time steps per run (paper: 2500)")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument(
        "--cases",
        nargs="+",
        choices=[c.key for c in CASES],
        metavar="CASE",
        help=f"a subset of cases: {', '.join(c.key for c in CASES)}",
    )
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.add_argument(
        "--no-pipeline",
        action="store_true",
        help="skip the EKF-SLAM mapping run (the 'full on a built map' column)",
    )


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    cases = tuple(c for c in CASES if not args.cases or c.key in args.cases)
    for flag, value, least in (
        ("--seeds", args.seeds, 1),
        ("--steps", args.steps, 2),
        ("--jobs", args.jobs, 1),
    ):
        if value < least:
            print(f"error: {flag} must be at least {least}, got {value}", file=sys.stderr)
            return 2
    jobs = [(c, s, seed) for seed in range(args.seeds) for c in cases for s in STRATEGIES]
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [
            pool.submit(
                run_job,
                c,
                s,
                seed,
                args.steps,
                seed == 0 and not args.no_figures,
                not args.no_pipeline,
            )
            for c, s, seed in jobs
        ]
        for fut in tqdm(as_completed(futures), total=len(futures), desc="reproduce", unit="run"):
            results.append(fut.result())
    wall = time.perf_counter() - t0
    rows = summarize(results, cases)
    table = markdown_table(rows)
    header = (
        f"Mean position error over {args.seeds} seeds × {args.steps} steps "
        "(mean ± sd over seeds, worst seed).\n\n"
    )
    (args.out / "table2.md").write_text(header + table + "\n")
    summary = [
        {
            "case": r["case"].key,
            "figure": r["case"].figure,
            "landmarks": r["case"].landmarks,
            "particles": r["case"].particles,
            "beacons": r["case"].beacons,
            "published_m": r["case"].published_m,
            **{s: v for s, v in r["by_strategy"].items()},
            "full_on_built_map": r.get("built_map"),
        }
        for r in rows
    ]
    per_run = [{k: v for k, v in r.items() if k != "trace"} for r in results]
    (args.out / "reproduce.json").write_text(
        json.dumps(
            {
                "seeds": args.seeds,
                "steps": args.steps,
                "wall_s": wall,
                "summary": summary,
                "runs": per_run,
            },
            indent=1,
        )
    )
    if not args.no_figures:
        from beaconloc.commands.figures import write_figures

        traces = {(r["case"], r["strategy"]): r["trace"] for r in results if "trace" in r}
        written = write_figures(traces, cases, args.out)
        print(f"figures: {', '.join(str(p) for p in written)}")
    print(header + table)
    print(f"wall {wall:.0f} s with {args.jobs} workers")
    print(f"wrote {args.out / 'table2.md'} and {args.out / 'reproduce.json'}")
    return 0
