"""``beaconloc bench real DATASET_DIR``: every robot of a recorded MRCLAM dataset, the
particle filter beside its textbook-EKF peer, in one table.

Per robot present (``RobotN_Odometry.dat``), imported as :func:`server.protocol.mrclam.
read_mrclam` does (nominal noise, or ``--estimate-noise``): ``full`` from a uniform start
and from the true start (σ 0.1 m, 5°), ``none`` from a uniform start, each over
``--seeds`` filter seeds, and the EKF from the true start. Per run: mean, median, p95 and
max position error, mean heading error, **jumps** (steps where the estimate moves more
than 1 m), **bad jumps** (such a step while the error before it was under 0.3 m and a
landmark was read in the last second), the median step time, and how far the reported
belief can be trusted (:func:`beaconloc.evaluate.trust_figures`): ``coverage95``, the share
of steps from 1 s after the first reading whose truth lies in the union of the modes' 95 %
position ellipses, and ``overconfident_s``, the seconds off by more than 1 m and by more
than 3 reported spreads. The table shows the range over seeds (worst seed last); a second
one gives per run, over the robots, the mean coverage (worst robot), the runs
over-confident for more than 1 s and the longest; a PNG per robot shows the truth, the EKF
and ``full`` from a uniform start (seed 0).

DATASET_DIR may also be one scenario directory (``scenario.json``, with ground truth), for
instance a laser log imported by ``beaconloc import carmen``: the same runs on it, as one
"robot" named after the directory, the EKF left out when the scenario has no landmarks (it
would be dead reckoning), and the PNG drawn on the scenario's grid when it has one. Each run
also reports **converged_s**, the time from the start after which the error stays under
:data:`CONVERGED_M` for :data:`CONVERGED_HOLD_S` (None if never), and **excursions**, the
stretches past :data:`JUMP_M` of error after that time.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from beaconloc import overrides as overrides_
from beaconloc.baseline import evaluate_ekf
from beaconloc.bench.worlds import OVERCONFIDENT_RUN_S, trust_row
from beaconloc.evaluate import PreparedScenario, StartPose, evaluate, prepare
from server.core.metrics import heading_errors, position_errors
from server.protocol.mrclam import MrclamError, read_mrclam
from server.protocol.scenario import SCENARIO_JSON, ScenarioError, read_scenario

JUMP_M = 1.0
BAD_JUMP_FROM_M = 0.3
RECENT_READING_S = 1.0
CONVERGED_M = 0.3
CONVERGED_HOLD_S = 10.0
RUNS = (
    ("full, uniform start", "full", False),
    ("full, true start", "full", True),
    ("none, uniform start", "none", False),
)
RUN_NAMES = ("full-uniform", "full-true", "none-uniform")
"""``--runs`` names of :data:`RUNS`, in its order."""


def robots_in(dataset: Path) -> list[int]:
    """The robot numbers with an odometry file in ``dataset``, ascending."""
    found = [re.fullmatch(r"Robot(\d+)_Odometry\.dat", p.name) for p in dataset.iterdir()]
    return sorted(int(m.group(1)) for m in found if m)


def jumps(mean: np.ndarray, errors: np.ndarray, read: np.ndarray, dt: float) -> tuple[int, int]:
    """(jumps, bad jumps) of an estimated trajectory (see the module docstring)."""
    step = np.hypot(*np.diff(mean[:, :2], axis=0).T)
    at = np.flatnonzero(step > JUMP_M) + 1
    window = max(1, round(RECENT_READING_S / dt))
    c = np.concatenate(([0], np.cumsum(read)))
    recent = (c[at] - c[np.maximum(at - window, 0)]) > 0
    bad = (errors[at - 1] < BAD_JUMP_FROM_M) & recent
    return int(at.size), int(bad.sum())


def converged_at(errors: np.ndarray, t: np.ndarray) -> int | None:
    """The first step from which the error stays under :data:`CONVERGED_M` for at least
    :data:`CONVERGED_HOLD_S` of time (a stretch that reaches the run's end counts only if
    it is that long), or None."""
    ok = errors < CONVERGED_M
    k = 0
    n = ok.shape[0]
    while k < n:
        if not ok[k]:
            k += 1
            continue
        j = k
        while j + 1 < n and ok[j + 1]:
            j += 1
        end = t[j + 1] if j + 1 < n else t[j]
        if end - t[k] >= CONVERGED_HOLD_S:
            return k
        k = j + 1
    return None


def excursions(errors: np.ndarray, start: int) -> int:
    """Stretches of error past :data:`JUMP_M` from step ``start`` on."""
    bad = np.concatenate(([False], errors[start:] > JUMP_M))
    return int(np.count_nonzero(bad[1:] & ~bad[:-1]))


def score(
    prepared: PreparedScenario, mean: np.ndarray, step_ms: np.ndarray, metrics: dict[str, Any]
) -> dict[str, float | int | None]:
    """Figures of one run: its trajectory ``mean`` (T, 3), step times ``step_ms`` (T,) and
    the trust figures taken from the run's ``evaluate`` (or ``evaluate_ekf``) ``metrics``."""
    sc = prepared.scenario
    assert sc.groundtruth is not None
    truth = sc.groundtruth.poses
    errors = position_errors(mean, truth)
    heading = heading_errors(mean, truth)
    read = np.bincount(sc.observations.step, minlength=sc.n_steps) > 0
    if sc.scans is not None:
        read[sc.scans.step] = True
    n_jumps, n_bad = jumps(mean, errors, read, sc.dt)
    t = sc.groundtruth.t
    k = converged_at(errors, t)
    return {
        "converged_s": None if k is None else float(t[k] - t[0]),
        "excursions": excursions(errors, 0 if k is None else k),
        "mean": float(errors.mean()),
        "median": float(np.median(errors)),
        "p95": float(np.percentile(errors, 95)),
        "max": float(errors.max()),
        "heading_deg": float(np.degrees(heading.mean())),
        "jumps": n_jumps,
        "bad_jumps": n_bad,
        "ms_per_step": float(np.median(step_ms)),
        "coverage95": metrics["coverage95"],
        "overconfident_s": float(metrics["overconfident_s"]),
        "overconfident_tracking_s": float(metrics["overconfident_tracking_s"]),
    }


def bench_robot(
    dataset: Path,
    robot: int,
    *,
    seeds: int,
    particles: int,
    estimate_noise: bool,
    overrides: Sequence[str] = (),
    runs: Sequence[str] = RUN_NAMES,
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, Any]]:
    if (dataset / SCENARIO_JSON).is_file():
        scenario, report = read_scenario(dataset), None
    else:
        scenario, report = read_mrclam(dataset, robot, estimate_noise=estimate_noise)
    prepared = prepare(scenario)
    assert scenario.groundtruth is not None
    truth0 = scenario.groundtruth.poses[0]
    rows: dict[str, list[dict[str, Any]]] = {}
    traces: dict[str, Any] = {"truth": scenario.groundtruth.poses}
    chosen = [run for name, run in zip(RUN_NAMES, RUNS, strict=True) if name in runs]
    for label, strategy, known in chosen:
        for seed in range(seeds):
            metrics, trace = evaluate(
                prepared,
                strategy=strategy,  # type: ignore[arg-type]
                n_particles=particles,
                seed=seed,
                start=StartPose.of(truth0) if known else None,
                overrides=overrides,
            )
            rows.setdefault(label, []).append(score(prepared, trace.mean, trace.step_ms, metrics))
            if seed == 0 and label == chosen[0][0]:
                traces["full"], traces["label"] = trace.mean, label
    if len(prepared.landmarks) > 0:
        metrics, ekf = evaluate_ekf(prepared)
        rows["ekf, true start"] = [score(prepared, ekf.mean, ekf.step_ms, metrics)]
        traces["ekf"] = ekf.mean
    traces["landmarks"] = scenario.landmarks.xyz[:, :2]
    traces["grid"] = scenario.grid
    traces["report"] = report
    return rows, traces


def _cell(runs: list[dict[str, Any]], key: str, fmt: str, scale: float = 1.0) -> str:
    values = [r[key] if scale == 1.0 else scale * r[key] for r in runs if r.get(key) is not None]
    if not values:
        return "—"
    if len(values) == 1 or min(values) == max(values):
        return format(values[0], fmt)
    return f"{format(min(values), fmt)}–{format(max(values), fmt)}"


def _converged(runs: list[dict[str, Any]]) -> str:
    """The range of ``converged_s`` over the runs, with how many never converged."""
    never = sum(r.get("converged_s") is None for r in runs)
    cell = _cell(runs, "converged_s", ".0f")
    return cell if never == 0 else f"{cell} ({never}/{len(runs)} never)"


def summarize(table: dict[int, dict[str, list[dict[str, Any]]]]) -> dict[str, dict[str, Any]]:
    """Per run label, over the robots (:func:`~beaconloc.bench.worlds.trust_row`
    with a robot for a world): ``robots``, ``coverage95`` (the mean over robots of each
    robot's mean over seeds), ``coverage95_min`` (the worst robot's), ``overconfident_runs``
    (runs over-confident for more than :data:`OVERCONFIDENT_RUN_S`) and
    ``overconfident_s_max``, and the same while the health said ``tracking``
    (``overconfident_tracking_runs``, ``overconfident_tracking_s_max``)."""
    labels = list(dict.fromkeys(label for rows in table.values() for label in rows))
    out: dict[str, dict[str, Any]] = {}
    for label in labels:
        per_robot = [rows[label] for rows in table.values() if label in rows]
        out[label] = {"robots": len(per_robot), **trust_row(per_robot)}
    return out


def markdown(table: dict[int, dict[str, list[dict[str, Any]]]], title: str) -> str:
    lines = [
        title,
        "",
        "| robot | run | mean m | median m | p95 m | max m | heading ° | jumps > 1 m | bad jumps "
        "| converged s | excursions > 1 m | ms/step | coverage95 % | over-confident s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for robot, rows in table.items():
        for label, runs in rows.items():
            lines.append(
                f"| {robot} | {label} | {_cell(runs, 'mean', '.3f')} | "
                f"{_cell(runs, 'median', '.3f')} | {_cell(runs, 'p95', '.3f')} | "
                f"{_cell(runs, 'max', '.2f')} | {_cell(runs, 'heading_deg', '.1f')} | "
                f"{_cell(runs, 'jumps', 'd')} | {_cell(runs, 'bad_jumps', 'd')} | "
                f"{_converged(runs)} | {_cell(runs, 'excursions', 'd')} | "
                f"{_cell(runs, 'ms_per_step', '.2f')} | "
                f"{_cell(runs, 'coverage95', '.1f', 100.0)} | "
                f"{_cell(runs, 'overconfident_s', '.1f')} |"
            )
    lines += [
        "",
        f"| run | robots | coverage95, mean (worst robot) | over-confident > "
        f"{OVERCONFIDENT_RUN_S:g} s: runs (longest) | of it while `tracking`: runs (longest) |",
        "|---|---|---|---|---|",
    ]
    for label, row in summarize(table).items():
        cover = (
            "—"
            if row.get("coverage95") is None
            else f"{100 * row['coverage95']:.1f} % ({100 * row['coverage95_min']:.1f} %)"
        )
        over = (
            f"{row['overconfident_runs']} ({row['overconfident_s_max']:.1f} s)"
            if "overconfident_runs" in row
            else "—"
        )
        silent = (
            f"{row['overconfident_tracking_runs']} ({row['overconfident_tracking_s_max']:.1f} s)"
            if "overconfident_tracking_runs" in row
            else "—"
        )
        lines.append(f"| {label} | {row['robots']} | {cover} | {over} | {silent} |")
    return "\n".join(lines)


def plot(traces: dict[str, Any], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6))
    grid = traces.get("grid")
    if grid is not None:
        h, w = grid.shape
        x0, y0, _ = grid.origin
        shade = np.where(grid.cells >= 65, 0.0, np.where(grid.cells == 0, 1.0, 0.8))
        extent = (x0, x0 + w * grid.resolution, y0, y0 + h * grid.resolution)
        ax.imshow(shade, cmap="gray", vmin=0, vmax=1, origin="lower", extent=extent)
    truth_label = "Vicon" if grid is None else "corrected poses"
    ax.plot(*traces["truth"][:, :2].T, color="k", lw=0.8, label=truth_label)
    if "ekf" in traces:
        ax.plot(*traces["ekf"][:, :2].T, color="tab:green", lw=0.6, label="EKF, true start")
    if "full" in traces:
        ax.plot(*traces["full"][:, :2].T, color="tab:red", lw=0.6, label=traces["label"])
    lm = traces["landmarks"]
    if lm.shape[0]:
        ax.scatter(lm[:, 0], lm[:, 1], marker="D", s=16, color="tab:blue", label="landmarks")
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "dataset",
        metavar="DATASET_DIR",
        type=Path,
        help="an MRCLAM dataset directory, or one scenario directory with ground truth",
    )
    p.add_argument("--seeds", type=int, default=3, help="filter seeds per particle-filter run")
    p.add_argument("--particles", type=int, default=1000, help="particle count")
    p.add_argument(
        "--estimate-noise",
        action="store_true",
        help="import with sigmas estimated against the ground truth (an analysis option)",
    )
    p.add_argument("--robot", type=int, action="append", help="only this robot (repeatable)")
    p.add_argument("--out", type=Path, default=Path("results/real"), help="results folder")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument(
        "--runs",
        nargs="+",
        choices=RUN_NAMES,
        default=list(RUN_NAMES),
        help="which particle-filter runs (default: all)",
    )
    overrides_.add_argument(p)


def run(args: argparse.Namespace) -> int:
    if args.seeds < 1 or args.particles < 1:
        print("error: --seeds and --particles must be at least 1", file=sys.stderr)
        return 2
    problem = overrides_.check(args.overrides)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    dataset: Path = args.dataset
    if not dataset.is_dir():
        print(f"error: {dataset} is not a directory", file=sys.stderr)
        return 2
    one = (dataset / SCENARIO_JSON).is_file()
    robots = [1] if one else (args.robot or robots_in(dataset))
    if not robots:
        print(f"error: {dataset} holds no RobotN_Odometry.dat", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table: dict[int, dict[str, list[dict[str, Any]]]] = {}
    for robot in robots:
        try:
            rows, traces = bench_robot(
                dataset,
                robot,
                seeds=args.seeds,
                particles=args.particles,
                estimate_noise=args.estimate_noise,
                overrides=args.overrides,
                runs=args.runs,
            )
        except (MrclamError, ScenarioError, ValueError) as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        table[robot] = rows
        if not args.no_plots:
            path = args.out / f"robot{robot}.png"
            plot(traces, path, dataset.name if one else f"{dataset.name}, robot {robot}")
            print(f"plot: {path}")
    noise = "sigmas estimated against the ground truth" if args.estimate_noise else "nominal sigmas"
    title = (
        f"{dataset.name}, {args.particles} particles, {args.seeds} seeds (range over seeds), "
        f"{noise}."
    )
    if args.overrides:
        title += " Filter runs with --set " + " --set ".join(args.overrides) + "."
    text = markdown(table, title)
    (args.out / "real.md").write_text(text + "\n")
    doc: dict[str, Any] = {str(k): v for k, v in table.items()}
    doc["summary"] = summarize(table)
    if args.overrides:  # (the other keys are the robots' and "summary")
        doc["overrides"] = list(args.overrides)
    (args.out / "real.json").write_text(json.dumps(doc, indent=1))
    print(text)
    print(f"wrote {args.out / 'real.md'} and {args.out / 'real.json'}")
    return 0
