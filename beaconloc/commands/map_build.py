"""``beaconloc map build SCENARIO_DIR -o MAP_FILE``: build a landmark map with EKF-SLAM.

The filter (:mod:`server.core.ekf_slam`) predicts with each step's odometry and corrects with
its landmark readings; its models are the scenario's declared sensors (as ``evaluate`` uses
them). The start pose, which anchors the map's frame, is the step-0 ground truth if the
scenario has one, else the origin, unless ``--start-pose`` says otherwise. With
``--unknown-ids`` the readings' landmark ids are withheld, so association must work from
geometry alone; the ids are still used afterwards to score the association.

The filter is :data:`MAP_BUILD_CONFIG`: robust updates (a reading past the 95% χ²(2)
quantile of its innovation is down-weighted, one with an id beyond the new-landmark gate is
not used), which real readings with heavy tails and wrong-id outliers need; ``--gaussian``
turns them off. ``--clustered`` adds, for landmarks that stand closer together than the
readings' spread (MRCLAM's clusters), a joint-NIS margin between association hypotheses and
the birth of a landmark from a reading whose every plausible match another reading of its
frame has taken.

The map file (``beaconloc.map/1``, :mod:`server.protocol.mapfile`) holds the confirmed
landmarks. Where the scenario has ground truth the command also scores the run: landmark
RMSE (landmarks matched by id, or by nearest true landmark when ids were withheld), the same
after the best rigid 2-D alignment, trajectory errors, the fraction of steps whose pose NEES
lies in the 95% χ²(3) band, NIS statistics and the association error rate.

One file over 500 lines on purpose: one command (`map build` and its scoring against the
ground truth), its options and its report."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from collections import Counter, defaultdict
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from beaconloc.evaluate import base_config
from server.core.ekf_slam import (
    BY_GATE,
    BY_ID,
    EkfSlam,
    EkfSlamConfig,
    SlamReadings,
)
from server.core.se2 import wrap_angle
from server.core.stats import chi2_interval, chi2_quantile
from server.core.types import FloatArray, IntArray
from server.protocol.mapfile import MapFile, write_map_file
from server.protocol.scenario import Scenario, ScenarioError, read_scenario

NEES_MASS = 0.95
"""The NEES and NIS bands hold this probability mass (two-sided)."""

ROBUST_MASS = 0.95
"""A reading beyond this χ²(2) quantile of its innovation is down-weighted (``robust_d2``)."""

MAP_BUILD_CONFIG = EkfSlamConfig(
    robust_d2=chi2_quantile(ROBUST_MASS, 2),
    id_gate=EkfSlamConfig().new_landmark_gate,
)
"""The filter ``map build`` runs by default: real readings have heavy tails and wrong-id
outliers, so a reading past the 95% χ²(2) quantile pulls no harder than one at it, and a
reading with an id that lies beyond the new-landmark gate (d² 40: no plausible match) is
not used. On clean simulated data both rarely fire."""

CLUSTERED_MARGIN = 4.0
"""``--clustered``: joint hypotheses more than this in joint NIS above the best one are
dropped (a likelihood ratio of e² ≈ 7.4)."""


@dataclass
class BuildTrace:
    """Per-step record of one mapping run (T steps, M readings in all).

    ``poses``, ``pose_std``: (T, 3) estimate and its standard deviations after each step's
    update; ``nees``: (T,) against the ground truth (NaN without one); ``nis``, ``nis_dof``:
    one entry per step that matched readings; ``step_ms``: (T,) wall time of predict +
    update; ``true_ids``, ``landmark_ids``, ``kinds``: (M,) per reading, the scenario's id,
    the filter's landmark id (-1 if rejected) and the outcome (``server.core.ekf_slam``).
    """

    poses: FloatArray
    pose_std: FloatArray
    nees: FloatArray
    nis: FloatArray
    nis_dof: IntArray
    step_ms: FloatArray
    true_ids: IntArray
    landmark_ids: IntArray
    kinds: NDArray[np.int8]
    wall_s: float


def default_start_pose(scenario: Scenario) -> FloatArray:
    """The step-0 ground truth if present, else the origin: (3,)."""
    if scenario.groundtruth is not None:
        return np.asarray(scenario.groundtruth.poses[0], dtype=np.float64).copy()
    return np.zeros(3)


def make_filter(
    scenario: Scenario,
    *,
    start_pose: FloatArray | None = None,
    config: EkfSlamConfig | None = None,
) -> EkfSlam:
    """An :class:`EkfSlam` with the scenario's declared odometry and sensor models."""
    models = base_config(scenario)
    return EkfSlam(
        odometry=models.odometry,
        sensor=models.sensor,
        start_pose=default_start_pose(scenario) if start_pose is None else start_pose,
        config=config,
    )


def build_map(
    scenario: Scenario,
    *,
    start_pose: FloatArray | None = None,
    unknown_ids: bool = False,
    config: EkfSlamConfig | None = None,
) -> tuple[EkfSlam, BuildTrace]:
    """Run EKF-SLAM over every step of ``scenario``; return the filter and the trace.
    ``config`` None is :data:`MAP_BUILD_CONFIG`."""
    config = MAP_BUILD_CONFIG if config is None else config
    ekf = make_filter(scenario, start_pose=start_pose, config=config)
    n = scenario.n_steps
    obs = scenario.observations
    bounds = np.searchsorted(obs.step, np.arange(n + 1))
    z_all = np.column_stack([obs.range, obs.bearing])
    gt = scenario.groundtruth
    poses = np.zeros((n, 3))
    pose_std = np.zeros((n, 3))
    nees = np.full(n, np.nan)
    step_ms = np.zeros(n)
    nis: list[float] = []
    nis_dof: list[int] = []
    landmark_ids = np.full(obs.step.shape[0], -1, dtype=np.int64)
    kinds = np.zeros(obs.step.shape[0], dtype=np.int8)
    t_start = time.perf_counter()
    for k in range(n):
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        ids = np.full(hi - lo, -1, dtype=np.int64) if unknown_ids else obs.landmark_id[lo:hi]
        readings = SlamReadings(z_all[lo:hi], ids)
        t0 = time.perf_counter()
        if k > 0:
            ekf.predict(scenario.odometry[k])
        result = ekf.update(readings)
        step_ms[k] = (time.perf_counter() - t0) * 1e3
        landmark_ids[lo:hi] = result.landmark_id
        kinds[lo:hi] = result.kind
        if result.dof:
            nis.append(result.nis)
            nis_dof.append(result.dof)
        poses[k] = ekf.pose
        pose_std[k] = np.sqrt(np.maximum(np.diag(ekf.pose_cov), 0.0))
        if gt is not None:
            nees[k] = ekf.nees(gt.poses[k])
    wall = time.perf_counter() - t_start
    return ekf, BuildTrace(
        poses=poses,
        pose_std=pose_std,
        nees=nees,
        nis=np.array(nis),
        nis_dof=np.array(nis_dof, dtype=np.int64),
        step_ms=step_ms,
        true_ids=obs.landmark_id.copy(),
        landmark_ids=landmark_ids,
        kinds=kinds,
        wall_s=wall,
    )


# --------------------------------------------------------------------------- scoring


def association_error_rate(
    true_ids: IntArray, landmark_ids: IntArray, kinds: NDArray[np.int8]
) -> float | None:
    """Fraction of matched readings whose true id differs from the majority true id of the
    readings given to the same landmark (creating ones included); None if none matched."""
    used = landmark_ids >= 0
    by_landmark: dict[int, Counter[int]] = defaultdict(Counter)
    for lid, tid in zip(landmark_ids[used].tolist(), true_ids[used].tolist(), strict=True):
        by_landmark[lid][tid] += 1
    majority = {lid: c.most_common(1)[0][0] for lid, c in by_landmark.items()}
    matched = (kinds == BY_GATE) | (kinds == BY_ID)
    if not matched.any():
        return None
    wrong = [
        majority[lid] != tid
        for lid, tid in zip(landmark_ids[matched].tolist(), true_ids[matched].tolist(), strict=True)
    ]
    return float(np.mean(wrong))


def match_landmarks(
    est_ids: IntArray,
    est_xy: FloatArray,
    true_ids: IntArray,
    true_xy: FloatArray,
    *,
    by_id: bool,
) -> tuple[FloatArray, FloatArray]:
    """Pairs (estimated (P, 2), true (P, 2)): by id, or each estimate to its nearest true one."""
    if est_xy.shape[0] == 0 or true_xy.shape[0] == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if by_id:
        index = {int(t): k for k, t in enumerate(true_ids.tolist())}
        pairs = [(k, index[int(i)]) for k, i in enumerate(est_ids.tolist()) if int(i) in index]
        if not pairs:
            return np.zeros((0, 2)), np.zeros((0, 2))
        e, t = (np.array(v, dtype=np.int64) for v in zip(*pairs, strict=True))
        return est_xy[e], true_xy[t]
    d = np.linalg.norm(est_xy[:, None, :] - true_xy[None, :, :], axis=2)
    return est_xy, true_xy[np.argmin(d, axis=1)]


def rigid_align(src: FloatArray, dst: FloatArray) -> FloatArray:
    """``src`` (P, 2) moved by the rotation and translation that best fit it to ``dst``
    in least squares (Kabsch), shape (P, 2)."""
    if src.shape[0] < 2:
        return src.copy()
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    U, _, Vt = np.linalg.svd((src - mu_s).T @ (dst - mu_d))
    D = np.diag([1.0, float(np.sign(np.linalg.det(Vt.T @ U.T)))])
    rot = Vt.T @ D @ U.T
    return np.asarray((src - mu_s) @ rot.T + mu_d, dtype=np.float64)


def _rmse(a: FloatArray, b: FloatArray) -> float | None:
    if a.shape[0] == 0:
        return None
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def score(
    scenario: Scenario, ekf: EkfSlam, trace: BuildTrace, *, unknown_ids: bool
) -> dict[str, Any]:
    """Metrics of a mapping run as a JSON-ready dict (None where there is no ground truth)."""
    lms = ekf.landmarks()
    conf = lms.confirmed
    true_xy = scenario.landmarks.xyz[:, :2]
    observed = np.unique(scenario.observations.landmark_id)
    est, tru = match_landmarks(
        lms.ids[conf], lms.xy[conf], scenario.landmarks.ids, true_xy, by_id=not unknown_ids
    )
    out: dict[str, Any] = {
        "landmark_rmse_m": _rmse(est, tru),
        "landmark_rmse_aligned_m": _rmse(rigid_align(est, tru), tru),
        "landmark_max_error_m": float(np.linalg.norm(est - tru, axis=1).max())
        if est.shape[0]
        else None,
        "landmarks_mapped": int(conf.sum()),
        "landmarks_tentative": int((~conf).sum()),
        "landmarks_true": int(scenario.landmarks.ids.shape[0]),
        "landmarks_observed": int(observed.shape[0]),
        "unknown_ids": unknown_ids,
    }
    gt = scenario.groundtruth
    if gt is not None:
        err = np.hypot(*(trace.poses[:, :2] - gt.poses[:, :2]).T)
        head = np.abs(wrap_angle(trace.poses[:, 2] - gt.poses[:, 2]))
        lo, hi = chi2_interval(3, NEES_MASS)
        out.update(
            path_mean_error_m=float(err.mean()),
            path_rmse_m=float(np.sqrt(np.mean(err * err))),
            path_max_error_m=float(err.max()),
            path_final_error_m=float(err[-1]),
            heading_mean_error_deg=float(np.rad2deg(head.mean())),
            nees_mean=float(trace.nees.mean()),
            nees_median=float(np.median(trace.nees)),
            nees_in_band_fraction=float(np.mean((trace.nees >= lo) & (trace.nees <= hi))),
            nees_band=[lo, hi],
        )
    else:
        out.update(
            path_mean_error_m=None,
            path_rmse_m=None,
            nees_in_band_fraction=None,
        )
    if trace.nis.shape[0]:
        bands = {d: chi2_interval(int(d), NEES_MASS) for d in np.unique(trace.nis_dof).tolist()}
        inside = [
            bands[d][0] <= v <= bands[d][1]
            for v, d in zip(trace.nis.tolist(), trace.nis_dof.tolist(), strict=True)
        ]
        out.update(
            nis_mean_per_dof=float(np.mean(trace.nis / trace.nis_dof)),
            nis_in_band_fraction=float(np.mean(inside)),
            nis_updates=int(trace.nis.shape[0]),
        )
    else:
        out.update(nis_mean_per_dof=None, nis_in_band_fraction=None, nis_updates=0)
    out["association_error_rate"] = association_error_rate(
        trace.true_ids, trace.landmark_ids, trace.kinds
    )
    out["association"] = asdict(ekf.association_stats)
    out.update(
        steps=int(trace.step_ms.shape[0]),
        step_ms_mean=float(trace.step_ms.mean()),
        step_ms_median=float(np.median(trace.step_ms)),
        step_ms_max=float(trace.step_ms.max()),
        wall_s=trace.wall_s,
    )
    return out


def map_file_from_filter(
    ekf: EkfSlam,
    *,
    map_id: str,
    name: str,
    room: tuple[float, float, float, float] | None,
    source: str,
) -> MapFile:
    """The confirmed landmarks of ``ekf`` as a :class:`MapFile` (z unknown: the filter is 2-D)."""
    lms = ekf.landmarks()
    keep = lms.confirmed
    descriptors = [
        None if d is None else (d.tobytes() if d.dtype == np.uint8 else d.astype("<f4").tobytes())
        for d, k in zip(lms.descriptors, keep, strict=True)
        if k
    ]
    return MapFile.from_arrays(
        id=map_id,
        ids=lms.ids[keep],
        xy=lms.xy[keep],
        cov=lms.cov[keep],
        observations=lms.observations[keep],
        descriptors=descriptors,
        name=name,
        room=room,
        source=source,
    )


# --------------------------------------------------------------------------- figure


def _ellipse_scale(cov: FloatArray, visible_m: float = 0.08) -> float:
    """The smallest of 1, 2, 5, 10, 20, ... that makes the median 2σ semi-major axis of the
    (L, 2, 2) covariances at least ``visible_m``."""
    if cov.shape[0] == 0:
        return 1.0
    semi = 2.0 * np.sqrt(np.maximum(np.linalg.eigvalsh(cov)[:, -1], 0.0))
    median = float(np.median(semi))
    scale = 1.0
    steps = (2.0, 2.5, 2.0)
    k = 0
    while median * scale < visible_m and scale < 1e4:
        scale *= steps[k % 3]
        k += 1
    return scale


def write_png(path: Path, scenario: Scenario, ekf: EkfSlam, trace: BuildTrace) -> None:
    """A figure like the paper's Fig. 6(a): true and estimated landmarks with 2σ ellipses,
    true and estimated path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse, Rectangle

    lms = ekf.landmarks()
    conf = lms.confirmed
    fig, ax = plt.subplots(figsize=(8, 6.4), dpi=120)
    xmin, ymin, xmax, ymax = scenario.room
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, color="0.6"))
    if scenario.groundtruth is not None:
        gt = scenario.groundtruth.poses
        ax.plot(gt[:, 0], gt[:, 1], color="tab:blue", lw=1.0, label="true path")
    ax.plot(trace.poses[:, 0], trace.poses[:, 1], color="tab:red", lw=0.7, label="EKF path")
    true_xy = scenario.landmarks.xyz[:, :2]
    ax.scatter(true_xy[:, 0], true_xy[:, 1], marker="+", s=40, color="k", label="true landmarks")
    ax.scatter(lms.xy[conf, 0], lms.xy[conf, 1], marker=".", s=20, color="tab:red", label="mapped")
    scale = _ellipse_scale(lms.cov[conf])
    for xy, cov in zip(lms.xy[conf], lms.cov[conf], strict=True):
        vals, vecs = np.linalg.eigh(cov)
        angle = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
        # 2σ semi-axes, as full widths, magnified by ``scale`` so that they show at room scale
        w, h = 2 * 2 * scale * np.sqrt(np.maximum(vals[::-1], 0.0))
        ax.add_patch(Ellipse(tuple(xy), w, h, angle=angle, fill=False, color="tab:red", lw=0.6))
    if (~conf).any():
        ax.scatter(
            lms.xy[~conf, 0], lms.xy[~conf, 1], marker="x", s=12, color="0.5", label="tentative"
        )
    ax.set_xlim(xmin - 0.5, xmax + 0.5)
    ax.set_ylim(ymin - 0.5, ymax + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    magnified = "" if scale == 1 else f" (drawn ×{scale:g})"
    ax.set_title(
        f"EKF-SLAM: {int(conf.sum())} landmarks mapped, 2σ ellipses{magnified}", fontsize=10
    )
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --------------------------------------------------------------------------- command


def _parse_pose(text: str) -> FloatArray:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"--start-pose needs x,y,theta (three numbers), got {text!r}")
    try:
        pose = np.array([float(p) for p in parts])
    except ValueError:
        raise ValueError(f"--start-pose needs x,y,theta (three numbers), got {text!r}") from None
    if not np.isfinite(pose).all():
        raise ValueError(f"--start-pose must be finite, got {text!r}")
    return pose


def _default_map_id(output: Path) -> str:
    stem = output.name.split(".")[0] if output.name else "map"
    cleaned = re.sub(r"[^A-Za-z0-9_-]+", "-", stem).strip("-")[:64]
    return cleaned or "map"


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``map build``."""
    p.add_argument("scenario", metavar="SCENARIO_DIR", help="a scenario directory")
    p.add_argument(
        "-o", "--output", required=True, metavar="MAP_FILE", help="map file to write (JSON)"
    )
    p.add_argument(
        "--start-pose",
        metavar="X,Y,THETA",
        default=None,
        help="start pose anchoring the map (default: step-0 ground truth, else the origin); "
        "write --start-pose=-1,2,0 when x is negative",
    )
    p.add_argument(
        "--unknown-ids",
        action="store_true",
        help="withhold the readings' landmark ids: associate by Mahalanobis gating and joint "
        "compatibility",
    )
    p.add_argument(
        "--clustered",
        action="store_true",
        help="with --unknown-ids, for landmarks standing closer than the readings' spread: "
        "decide between joint hypotheses by joint NIS, and start a landmark from a reading "
        "whose every candidate another reading of its frame has taken",
    )
    p.add_argument(
        "--gaussian",
        action="store_true",
        help="plain Gaussian updates: no down-weighting of large innovations, no gate on "
        "readings with ids",
    )
    p.add_argument(
        "--textbook-ekf",
        action="store_true",
        help="plain EKF for comparison: no first-estimates Jacobians, no iterated update, "
        "Gaussian updates",
    )
    p.add_argument(
        "--pipeline",
        choices=("ideal", "visual"),
        default="ideal",
        help="ideal: the scenario's range-bearing readings; visual: its camera frames through "
        "the SIFT front end, associated by descriptor (the map keeps each landmark's descriptor)",
    )
    p.add_argument("--map-id", default=None, help="map id in the file (default: from MAP_FILE)")
    p.add_argument("--name", default="", help="map name in the file")
    p.add_argument("--png", metavar="FILE", default=None, help="also write a Fig. 6(a)-like PNG")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def add_map_arguments(p: argparse.ArgumentParser) -> None:
    """The ``map`` command group: subcommands ``build`` and ``grid``
    (:mod:`beaconloc.commands.map_grid`), both run with :func:`run`."""
    from beaconloc.commands import map_grid

    sub = p.add_subparsers(dest="map_command", required=True, metavar="MAP_COMMAND")
    build = sub.add_parser(
        "build",
        help="build a landmark map from a scenario with EKF-SLAM",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_arguments(build)
    grid = sub.add_parser(
        "grid",
        help="build an occupancy grid (nav2 map_server YAML + PGM) from a laser log with "
        "known poses",
        description=map_grid.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    map_grid.add_grid_arguments(grid)


def build_config(
    *, textbook: bool = False, gaussian: bool = False, clustered: bool = False
) -> EkfSlamConfig:
    """The filter of ``map build``'s options: :data:`MAP_BUILD_CONFIG`, then ``textbook``
    (no FEJ, one pass, Gaussian: the baseline as it was), ``gaussian`` (no robust weighting
    or id gate) and ``clustered`` (NIS margin between hypotheses, exclusive birth)."""
    config = MAP_BUILD_CONFIG
    if textbook:
        config = replace(config, first_estimates=False, iterations=1)
    if gaussian or textbook:
        config = replace(config, robust_d2=None, id_gate=None)
    if clustered:
        config = replace(config, ambiguity_margin=CLUSTERED_MARGIN, exclusive_birth=True)
    return config


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    """Run ``map build``, or ``map grid`` (:func:`beaconloc.commands.map_grid.run_grid`)."""
    if getattr(args, "map_command", "build") == "grid":
        from beaconloc.commands import map_grid

        return map_grid.run_grid(args)
    output = Path(args.output)
    if not output.parent.is_dir():
        return _fail(f"cannot write {output}: directory {output.parent} does not exist")
    png = None if args.png is None else Path(args.png)
    if png is not None and not png.parent.is_dir():
        return _fail(f"cannot write {png}: directory {png.parent} does not exist")
    map_id = args.map_id if args.map_id is not None else _default_map_id(output)
    if not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", map_id):
        return _fail(f"--map-id {map_id!r} must be 1-64 characters of A-Z, a-z, 0-9, '_', '-'")
    try:
        start = None if args.start_pose is None else _parse_pose(args.start_pose)
    except ValueError as err:
        return _fail(str(err))
    try:
        scenario = read_scenario(args.scenario)
    except (ScenarioError, FileNotFoundError) as err:
        return _fail(str(err))
    if args.pipeline == "visual":
        return _run_visual(args, scenario, start, output, map_id, png)
    config = build_config(
        textbook=args.textbook_ekf, gaussian=args.gaussian, clustered=args.clustered
    )
    ekf, trace = build_map(scenario, start_pose=start, unknown_ids=args.unknown_ids, config=config)
    mf = map_file_from_filter(
        ekf, map_id=map_id, name=args.name, room=scenario.room, source=str(args.scenario)
    )
    write_map_file(output, mf)
    if png is not None:
        write_png(png, scenario, ekf, trace)
    metrics = score(scenario, ekf, trace, unknown_ids=args.unknown_ids)
    metrics["map_file"] = str(output)
    metrics["filter"] = "textbook EKF" if args.textbook_ekf else "FEJ iterated EKF"
    metrics["robust"] = config.robust_d2 is not None
    metrics["clustered"] = args.clustered
    return _print(metrics, args.json)


def _run_visual(
    args: argparse.Namespace,
    scenario: Scenario,
    start: FloatArray | None,
    output: Path,
    map_id: str,
    png: Path | None,
) -> int:
    """``map build --pipeline visual``: EKF-SLAM on the SIFT features of the frames."""
    from beaconloc.visual import (
        build_visual_map,
        extract_frames,
        map_score,
        visual_map_of,
    )

    try:
        frames = extract_frames(args.scenario)
    except (ValueError, OSError) as err:
        return _fail(str(err))
    build = build_visual_map(scenario, frames, start_pose=start)
    mf = map_file_from_filter(
        build.ekf, map_id=map_id, name=args.name, room=scenario.room, source=str(args.scenario)
    )
    write_map_file(output, mf)
    vmap = visual_map_of(build.ekf, build.origins)
    metrics = map_score(vmap, build, scenario)
    metrics.update(
        landmarks_mapped=len(vmap),
        frames=len(frames),
        features_per_frame=float(build.features.mean()) if len(frames) else 0.0,
        associated_per_frame=float(build.used.mean()) if len(frames) else 0.0,
        frontend_ms_mean=float(frames.extract_ms.mean()) if len(frames) else 0.0,
        step_ms_mean=float(build.step_ms.mean()),
        wall_s=build.wall_s,
        map_file=str(output),
        pipeline="visual",
    )
    if png is not None:
        write_png(png, scenario, build.ekf, _visual_trace(build))
    return _print(metrics, args.json)


def _visual_trace(build: Any) -> BuildTrace:
    n = build.poses.shape[0]
    return BuildTrace(
        poses=build.poses,
        pose_std=np.zeros((n, 3)),
        nees=build.nees,
        nis=np.zeros(0),
        nis_dof=np.zeros(0, dtype=np.int64),
        step_ms=build.step_ms,
        true_ids=np.zeros(0, dtype=np.int64),
        landmark_ids=np.zeros(0, dtype=np.int64),
        kinds=np.zeros(0, dtype=np.int8),
        wall_s=build.wall_s,
    )


def _print(metrics: dict[str, Any], as_json: bool) -> int:
    if as_json:
        print(json.dumps(metrics, sort_keys=True))
        return 0
    width = max(len(k) for k in metrics)
    for key, value in metrics.items():
        if isinstance(value, float):
            shown: Any = f"{value:.4f}"
        elif isinstance(value, dict):
            shown = ", ".join(f"{k} {v}" for k, v in value.items())
        elif isinstance(value, list):
            shown = "[" + ", ".join(f"{v:.3f}" for v in value) + "]"
        else:
            shown = value
        print(f"{key:<{width}}  {shown}")
    return 0
