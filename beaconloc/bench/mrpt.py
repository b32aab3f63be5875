"""``beaconloc bench mrpt``: our EKF-SLAM beside MRPT's ``kf-slam`` on the same scenarios.

For each landmark count and seed the command simulates a scenario as ``beaconloc simulate
OUT --landmarks N --seed S`` does, runs ``beaconloc map build`` on it (in process), and
runs MRPT's ``kf-slam`` application (Debian package ``mrpt-apps``) on the same readings.

Feeding MRPT. The scenario is written as an MRPT rawlog (actions/sensory-frames format,
gzip): per step a ``CActionCollection`` holding one ``CActionRobotMovement2D`` (the step's
odometry increment, Gaussian motion model with ``minStdXY`` / ``minStdPHI`` set to the
scenario's declared odometry sigmas and the other coefficients 0), then a
``CSensoryFrame`` holding one ``CObservationBearingRange`` (the step's readings with their
landmark ids, so ``kf-slam`` associates by id as ``map build`` does; its range, field of
view and sigmas are the scenario's sensor's). Step 0's action carries no motion and no
noise, so both filters start with an exact start pose (the map's anchor). The bytes are
MRPT's own serialization (class-name framing, version byte, little-endian fields, 0x88 end
flag), written here in Python; ``rawlog-edit --info`` reads them back. Readings without a
landmark id, and a second reading of one id in one frame, which ``kf-slam`` refuses, are
left out of its rawlog (counted in the output; the default simulator makes none).

Reading MRPT's answer. ``kf-slam`` (``kf_implementation = CRangeBearingKFSLAM2D``, full
EKF) writes its final state as a MATLAB script of 2σ-ellipse polylines. In MRPT 2.5.8 that
script prints only one coordinate of each ellipse, the y (the other vector is all zeros),
so the command runs ``kf-slam`` twice: once as is and once with the robot turned by +90°
before its first reading (the whole estimate then turns by 90° in MRPT's frame, and its y
coordinates are the first run's x). The EKF is rotation-equivariant, so the two runs are
one estimate. ``kf-slam`` leaves the robot where it is until its map holds a landmark
(so the turn would be lost), so the file starts with one pair without motion that reads
an *anchor* landmark 1 m ahead (id 2³⁰), never seen again: it enters the state while the
robot's pose is exact, so it stays uncorrelated with everything else and changes nothing;
it is dropped from the results.
Each ellipse's centre (the mean of its evenly spaced points, printed to 0.1 mm) is the
landmark's mean; its id comes from ``data_association.log``. Estimates are moved from
MRPT's frame (the start pose) into the world by the step-0 true pose. As a check,
``kf-slam`` is given the true landmarks and its own "Mean Error" line is compared with the
mean error computed here.

Scoring. Landmark RMSE against the true landmarks, matched by id (:func:`match_landmarks`,
as ``map build`` does): ours over its confirmed landmarks, MRPT's over every landmark in its
state (``kf-slam`` has no tentative landmarks).

One file over 500 lines on purpose: one comparison, most of it the writer of MRPT's binary
rawlog format, which nothing else uses."""

from __future__ import annotations

import argparse
import gzip
import json
import math
import re
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.core.types import FloatArray, IntArray
from server.protocol.scenario import Scenario, read_scenario

KF_SLAM = "kf-slam"
MISSING = (
    "MRPT's kf-slam was not found on PATH: this benchmark needs the Debian package "
    "mrpt-apps (apt-get install mrpt-apps)."
)
END_FLAG = 0x88
TICKS_PER_S = 10_000_000
"""MRPT timestamps: 100 ns ticks (Windows FILETIME epoch)."""
T0_TICKS = 132_159_670_633_605_833
"""The first timestamp written (that of MRPT's own kf-slam demo rawlog)."""
ANCHOR_ID = 2**30
"""Id of the anchor landmark of the rawlog's first pair (not a scenario landmark)."""


# --------------------------------------------------------------------------- rawlog writing


class _Archive:
    """The subset of MRPT's binary archive (``mrpt::serialization::CArchive``) we write."""

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def u8(self, v: int) -> None:
        self.parts.append(struct.pack("<B", v))

    def u32(self, v: int) -> None:
        self.parts.append(struct.pack("<I", v))

    def i32(self, v: int) -> None:
        self.parts.append(struct.pack("<i", v))

    def u64(self, v: int) -> None:
        self.parts.append(struct.pack("<Q", v))

    def f32(self, *v: float) -> None:
        self.parts.append(struct.pack(f"<{len(v)}f", *v))

    def f64(self, *v: float) -> None:
        self.parts.append(struct.pack(f"<{len(v)}d", *v))

    def begin(self, class_name: str, version: int) -> None:
        """An object's header: name length | 0x80, the class name, its version."""
        name = class_name.encode("ascii")
        self.u8(0x80 | len(name))
        self.parts.append(name)
        self.u8(version)

    def end(self) -> None:
        self.u8(END_FLAG)

    def bytes(self) -> bytes:
        return b"".join(self.parts)


def _action(a: _Archive, u: FloatArray, sigma_xy: float, sigma_theta: float) -> None:
    """A ``CActionCollection`` with one ``CActionRobotMovement2D`` (v7, emOdometry,
    Gaussian model: a1..a4 = 0, minStdXY, minStdPHI)."""
    a.begin("CActionCollection", 0)
    a.u32(1)
    a.begin("CActionRobotMovement2D", 7)
    a.u32(0)  # estimationMethod = emOdometry
    a.begin("CPose2D", 1)
    a.f64(float(u[0]), float(u[1]), float(u[2]))
    a.end()
    a.u32(0)  # modelSelection = mmGaussian
    a.f32(0.0, 0.0, 0.0, 0.0, sigma_xy, sigma_theta)
    # Thrun model (unused with mmGaussian): MRPT's defaults.
    a.u32(300)
    a.f32(0.05, math.radians(4.0), 0.01, math.degrees(0.0001), 0.001, math.radians(0.05))
    a.u8(0)  # hasVelocities
    a.u8(0)  # hasEncodersInfo
    a.u64(0)  # timestamp
    a.end()
    a.end()


def _frame(
    a: _Archive,
    ticks: int,
    z: FloatArray,
    ids: IntArray,
    *,
    min_range: float,
    max_range: float,
    fov: float,
    sigma_range: float,
    sigma_bearing: float,
) -> None:
    """A ``CSensoryFrame`` with one ``CObservationBearingRange`` (v3)."""
    a.begin("CSensoryFrame", 2)
    a.u32(1)
    a.begin("CObservationBearingRange", 3)
    a.f32(min_range, max_range, fov, fov)
    a.begin("CPose3D", 2)  # sensor on the robot's origin: x y z qr qx qy qz
    a.f64(0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    a.end()
    a.u64(ticks)
    a.u8(0)  # validCovariances: no, the sigmas follow
    a.f32(sigma_range, sigma_bearing, 0.0)
    a.u32(len(ids))
    for (r, b), i in zip(z.tolist(), ids.tolist(), strict=True):
        a.f32(r, b, 0.0)
        a.i32(int(i))
    a.u32(0)  # sensorLabel ""
    a.end()
    a.end()


@dataclass(frozen=True)
class RawlogReadings:
    """What was written: every reading's (step, id, range) in file order, and what was
    left out."""

    step: IntArray
    ids: IntArray
    range: FloatArray
    dropped_no_id: int
    dropped_duplicate: int


def write_rawlog(path: Path, scenario: Scenario, *, turn: float = 0.0) -> RawlogReadings:
    """Write ``scenario`` as an MRPT rawlog at ``path`` (gzip). ``turn``: heading (rad)
    the robot takes before its first reading (with no noise)."""
    sensor, odo = scenario.sensor, scenario.odometry_noise
    obs = scenario.observations
    bounds = np.searchsorted(obs.step, np.arange(scenario.n_steps + 1))
    a = _Archive()
    steps, ids_out, ranges = [], [], []
    no_id = dup = 0
    sigma_xy = float(odo.sigma_xy)
    sigma_theta = math.radians(float(odo.sigma_theta_deg))
    sensor_kw: dict[str, float] = {
        "min_range": float(sensor.min_range),
        "max_range": float(sensor.max_range),
        "fov": math.radians(float(sensor.fov_deg)),
        "sigma_range": float(sensor.sigma_range),
        "sigma_bearing": math.radians(float(sensor.sigma_bearing_deg)),
    }
    # kf-slam moves the robot only once its map holds a landmark: a first pair without
    # motion reads an anchor landmark, never seen again (see the module docstring).
    _action(a, np.zeros(3), 0.0, 0.0)
    anchor_z = np.array([[1.0, 0.0]])
    anchor_id = np.array([ANCHOR_ID], dtype=np.int64)
    _frame(a, T0_TICKS - TICKS_PER_S, anchor_z, anchor_id, **sensor_kw)
    steps.append(np.array([-1], dtype=np.int64))
    ids_out.append(anchor_id)
    ranges.append(anchor_z[:, 0])
    for k in range(scenario.n_steps):
        if k == 0:
            _action(a, np.array([0.0, 0.0, turn]), 0.0, 0.0)
        else:
            _action(a, scenario.odometry[k], sigma_xy, sigma_theta)
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        keep = []
        seen: set[int] = set()
        for j in range(lo, hi):
            lid = int(obs.landmark_id[j])
            if lid < 0:
                no_id += 1
            elif lid in seen:
                dup += 1
            else:
                seen.add(lid)
                keep.append(j)
        sel = np.asarray(keep, dtype=np.int64)
        z = np.column_stack([obs.range[sel], obs.bearing[sel]]).reshape(-1, 2)
        _frame(
            a,
            T0_TICKS + round(k * scenario.dt * TICKS_PER_S),
            z,
            obs.landmark_id[sel],
            **sensor_kw,
        )
        steps.append(np.full(len(sel), k, dtype=np.int64))
        ids_out.append(obs.landmark_id[sel])
        ranges.append(obs.range[sel])
    with gzip.open(path, "wb", compresslevel=1) as f:
        f.write(a.bytes())
    return RawlogReadings(
        step=np.concatenate(steps) if steps else np.zeros(0, dtype=np.int64),
        ids=np.concatenate(ids_out).astype(np.int64) if ids_out else np.zeros(0, dtype=np.int64),
        range=np.concatenate(ranges) if ranges else np.zeros(0),
        dropped_no_id=no_id,
        dropped_duplicate=dup,
    )


# --------------------------------------------------------------------------- running kf-slam

INI = """\
# kf-slam configuration written by beaconloc bench mrpt (2-D range-bearing EKF-SLAM)
[MappingApplication]
kf_implementation = CRangeBearingKFSLAM2D
ground_truth_file = {gt}
ground_truth_file_robot =
logOutput_dir = {out}
SAVE_LOG_FREQUENCY = {every}
SAVE_DA_LOG = true
SAVE_3D_SCENES = false
SAVE_MAP_REPRESENTATIONS = true
SHOW_3D_LIVE = false
CAMERA_3DSCENE_FOLLOWS_ROBOT = false

[RangeBearingKFSLAM_KalmanFilter]
# 0: full EKF
method = 0
verbose = 0

[RangeBearingKFSLAM]
stdXY_no_odo = 0.1
stdPhi_no_odo_deg = 2
std_odo_z_additional = 0
force_ignore_odometry = false
std_sensor_range = {sigma_range}
std_sensor_yaw_deg = {sigma_bearing_deg}
std_sensor_pitch_deg = 0.1
quantiles_3D_representation = 3
"""


@dataclass(frozen=True)
class KfSlamRun:
    """One ``kf-slam`` run: one coordinate of the landmark means (MRPT's frame) by map
    index (see :func:`_ellipse_centres`), the map index
    of each reading written, kf-slam's own mean error line (None if absent), wall time."""

    xs: FloatArray
    index_of_reading: IntArray
    reported_mean_error: float | None
    wall_s: float


_PLOT = re.compile(r"plot\(\[([^\]]*)\],\[([^\]]*)\],'b'\);")
_MEAN_ERROR = re.compile(r"Mean Error:\s*([-+0-9.eE]+)\s*meters")


def _ellipse_centres(mfile: Path) -> FloatArray:
    """The first printed coordinate of the centre of every landmark ellipse (style 'b') in
    a kf-slam state script: in MRPT 2.5.8 that vector holds the ellipse's y values (the
    second one is all zeros)."""
    out = []
    for m in _PLOT.finditer(mfile.read_text()):
        xs = np.array([float(v) for v in m.group(1).split(",")])
        out.append(float(xs[:-1].mean()))  # the last point closes the polyline
    return np.asarray(out, dtype=np.float64)


def _read_da_log(path: Path, n_readings: int, ranges: FloatArray) -> IntArray:
    rows = [line.split() for line in path.read_text().splitlines() if line and line[0] != "%"]
    if len(rows) != n_readings:
        raise RuntimeError(f"{path}: {len(rows)} associations for {n_readings} readings written")
    index = np.array([int(r[2]) for r in rows], dtype=np.int64)
    logged = np.array([float(r[3]) for r in rows])
    if n_readings and np.abs(logged - ranges).max() > 1e-3:
        raise RuntimeError(f"{path}: the logged ranges do not line up with the readings")
    return index


def run_kf_slam(
    exe: str,
    work: Path,
    scenario: Scenario,
    *,
    turn: float,
    gt_file: Path,
    timeout_s: float = 1800.0,
) -> tuple[KfSlamRun, RawlogReadings]:
    """Write the rawlog and the ini into ``work`` and run ``kf-slam`` once."""
    work.mkdir(parents=True, exist_ok=True)
    rawlog = work / "scenario.rawlog"
    written = write_rawlog(rawlog, scenario, turn=turn)
    out = work / "out"
    last = scenario.n_steps  # the leading empty pair is step 0
    sensor = scenario.sensor
    ini = work / "kf-slam.ini"
    ini.write_text(
        INI.format(
            gt=gt_file,
            out=out,
            every=max(last, 1),
            sigma_range=repr(float(sensor.sigma_range)),
            sigma_bearing_deg=repr(float(sensor.sigma_bearing_deg)),
        )
    )
    t0 = time.perf_counter()
    with (work / "kf-slam.log").open("w") as log:
        proc = subprocess.run(
            [exe, str(ini), str(rawlog)],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            timeout=timeout_s,
            cwd=work,
            check=False,
        )
    wall = time.perf_counter() - t0
    text = (work / "kf-slam.log").read_text(errors="replace")
    if proc.returncode != 0:
        raise RuntimeError(f"kf-slam failed ({proc.returncode}); see {work / 'kf-slam.log'}")
    state = out / f"slam_state_{last:05d}.m"
    if not state.exists():
        raise RuntimeError(f"kf-slam wrote no final state {state}")
    xs = _ellipse_centres(state)
    index = _read_da_log(out / "data_association.log", len(written.ids), written.range)
    m = _MEAN_ERROR.search(text)
    return KfSlamRun(xs, index, float(m.group(1)) if m else None, wall), written


@dataclass(frozen=True)
class MrptMap:
    ids: IntArray
    xy: FloatArray
    """World frame, (L, 2)."""
    reported_mean_error: float | None
    """kf-slam's own mean landmark error (its frame; matched by id)."""
    wall_s: float
    dropped_no_id: int
    dropped_duplicate: int


def mrpt_map(exe: str, work: Path, scenario: Scenario) -> MrptMap:
    """Run ``kf-slam`` twice (see the module docstring) and return its landmark map."""
    gt = scenario.groundtruth
    start = np.zeros(3) if gt is None else np.asarray(gt.poses[0], dtype=np.float64)
    c, s = math.cos(start[2]), math.sin(start[2])
    rot = np.array([[c, -s], [s, c]])
    true_xy = scenario.landmarks.xyz[:, :2]
    local = (true_xy - start[:2]) @ rot  # the true landmarks in MRPT's frame
    gt_file = work / "landmarks_gt.txt"
    work.mkdir(parents=True, exist_ok=True)
    with gt_file.open("w") as f:
        for (x, y), lid in zip(local.tolist(), scenario.landmarks.ids.tolist(), strict=True):
            f.write(f"{x:.9f} {y:.9f} 0 0 0 0 {int(lid)}\n")
    plain, written = run_kf_slam(exe, work / "as-is", scenario, turn=0.0, gt_file=gt_file)
    turned, _ = run_kf_slam(
        exe, work / "turned", scenario, turn=math.pi / 2, gt_file=work / "none.txt"
    )
    if plain.xs.shape != turned.xs.shape or not np.array_equal(
        plain.index_of_reading, turned.index_of_reading
    ):
        raise RuntimeError("the two kf-slam runs disagree on their maps' landmarks")
    n = plain.xs.shape[0]
    ids = np.full(n, -1, dtype=np.int64)
    ids[plain.index_of_reading] = written.ids
    xy_local = np.column_stack([turned.xs, plain.xs])  # y_turned = x, see _ellipse_centres
    xy_world = xy_local @ rot.T + start[:2]
    real = ids != ANCHOR_ID
    return MrptMap(
        ids=ids[real],
        xy=xy_world[real],
        reported_mean_error=plain.reported_mean_error,
        wall_s=plain.wall_s,
        dropped_no_id=written.dropped_no_id,
        dropped_duplicate=written.dropped_duplicate,
    )


# --------------------------------------------------------------------------- the benchmark


def _rmse_by_id(ids: IntArray, xy: FloatArray, scenario: Scenario) -> tuple[float | None, float]:
    from beaconloc.commands.map_build import match_landmarks

    est, tru = match_landmarks(
        ids, xy, scenario.landmarks.ids, scenario.landmarks.xyz[:, :2], by_id=True
    )
    if est.shape[0] == 0:
        return None, math.nan
    err = np.linalg.norm(est - tru, axis=1)
    return float(np.sqrt(np.mean(err**2))), float(err.mean())


def compare(exe: str, work: Path, scenario: Scenario) -> dict[str, Any]:
    """Both filters on one scenario: a JSON-ready dict."""
    from beaconloc.commands.map_build import build_map, score

    ekf, trace = build_map(scenario)
    ours = score(scenario, ekf, trace, unknown_ids=False)
    mrpt = mrpt_map(exe, work, scenario)
    rmse, mean_err = _rmse_by_id(mrpt.ids, mrpt.xy, scenario)
    return {
        "ours_landmark_rmse_m": ours["landmark_rmse_m"],
        "ours_landmarks_mapped": ours["landmarks_mapped"],
        "ours_wall_s": ours["wall_s"],
        "mrpt_landmark_rmse_m": rmse,
        "mrpt_landmark_mean_error_m": mean_err,
        "mrpt_reported_mean_error_m": mrpt.reported_mean_error,
        "mrpt_landmarks_mapped": int(mrpt.ids.shape[0]),
        "mrpt_wall_s": mrpt.wall_s,
        "mrpt_readings_dropped": mrpt.dropped_no_id + mrpt.dropped_duplicate,
        "landmarks_true": int(scenario.landmarks.ids.shape[0]),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--landmarks",
        type=int,
        nargs="+",
        default=[100, 30, 20],
        metavar="N",
        help="landmark counts of the simulated scenarios (default: 100 30 20)",
    )
    p.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=[0, 1, 2],
        metavar="S",
        help="scenario seeds, as beaconloc simulate --seed (default: 0 1 2)",
    )
    p.add_argument("--steps", type=int, default=2500, help="steps per scenario (default 2500)")
    p.add_argument(
        "--scenario",
        type=Path,
        default=None,
        metavar="DIR",
        help="compare on this scenario directory instead of simulating",
    )
    p.add_argument(
        "--keep",
        type=Path,
        default=None,
        metavar="DIR",
        help="keep MRPT's rawlogs, configs and outputs under DIR",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object per scenario")


def _scenarios(args: argparse.Namespace) -> list[tuple[str, Scenario]]:
    if args.scenario is not None:
        return [(str(args.scenario), read_scenario(args.scenario))]
    from clients.sim.config import SimConfig
    from clients.sim.world import simulate

    out = []
    for n in args.landmarks:
        for seed in args.seeds:
            cfg = SimConfig(n_landmarks=n, n_steps=args.steps)
            out.append((f"{n} landmarks, seed {seed}", simulate(cfg, seed)))
    return out


def _fmt(v: float | None, digits: int = 3) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def run(args: argparse.Namespace) -> int:
    exe = shutil.which(KF_SLAM)
    if exe is None:
        print(MISSING, file=sys.stderr)
        return 2
    rows: list[tuple[str, int, dict[str, Any]]] = []
    with tempfile.TemporaryDirectory(prefix="beaconloc-mrpt-") as tmp:
        base = args.keep if args.keep is not None else Path(tmp)
        for k, (name, scenario) in enumerate(_scenarios(args)):
            try:
                result = compare(exe, base / f"case{k:02d}", scenario)
            except (RuntimeError, OSError, subprocess.TimeoutExpired) as err:
                print(f"{name}: kf-slam run failed: {err}", file=sys.stderr)
                return 1
            result["case"] = name
            if args.json:
                print(json.dumps(result), flush=True)
            else:
                print(
                    f"{name}: ours {_fmt(result['ours_landmark_rmse_m'])} m, "
                    f"MRPT kf-slam {_fmt(result['mrpt_landmark_rmse_m'])} m "
                    f"(its own mean error {_fmt(result['mrpt_reported_mean_error_m'])} m, "
                    f"ours-computed {_fmt(result['mrpt_landmark_mean_error_m'])} m)",
                    flush=True,
                )
            rows.append((name, int(scenario.landmarks.ids.shape[0]), result))
    if not args.json:
        print(summary_table(rows))
    return 0


def summary_table(rows: list[tuple[str, int, dict[str, Any]]]) -> str:
    """Markdown: per landmark count, the mean (and worst) RMSE of both and the ratio."""
    lines = [
        "| landmarks | seeds | ours RMSE mean / max (m) | MRPT kf-slam RMSE mean / max (m) "
        "| MRPT / ours | ours s | MRPT s |",
        "|---|---|---|---|---|---|---|",
    ]
    for n in sorted({r[1] for r in rows}, reverse=True):
        group = [r[2] for r in rows if r[1] == n]
        ours = np.array([g["ours_landmark_rmse_m"] or math.nan for g in group])
        mrpt = np.array([g["mrpt_landmark_rmse_m"] or math.nan for g in group])
        ratio = float(np.nanmean(mrpt)) / float(np.nanmean(ours))
        lines.append(
            f"| {n} | {len(group)} | {np.nanmean(ours):.3f} / {np.nanmax(ours):.3f} "
            f"| {np.nanmean(mrpt):.3f} / {np.nanmax(mrpt):.3f} | {ratio:.1f}× "
            f"| {np.mean([g['ours_wall_s'] for g in group]):.1f} "
            f"| {np.mean([g['mrpt_wall_s'] for g in group]):.1f} |"
        )
    return "\n".join(lines)
