"""Import one robot of a UTIAS MRCLAM dataset directory into the scenario format.

The dataset (K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, "The UTIAS
Multi-Robot Cooperative Localization and Mapping Dataset", IJRR 30(8):969-974, 2011) is a
directory of whitespace-separated text files (``#`` comments, CRLF or LF line endings):

``Barcodes.dat``              subject, barcode (subjects 1-5 are robots, the others landmarks)
``Landmark_Groundtruth.dat``  subject, x, y, x std-dev, y std-dev (m)
``RobotN_Odometry.dat``       time (s), commanded forward velocity v (m/s), angular velocity w
``RobotN_Measurement.dat``    time, barcode (the header says "Subject #"), range (m), bearing
``RobotN_Groundtruth.dat``    time, x, y, theta (Vicon)

How the scenario is made (:func:`read_mrclam`):

- **Time base.** Step 0 is at ``t0``, the later of the first odometry and the first
  ground-truth time (before it one of the two is missing); steps follow every ``dt`` up to
  the earlier of the last odometry and the last ground-truth time.
  ``groundtruth.csv``'s ``t`` is ``k * dt`` (seconds since ``t0``); ``t0`` itself (Unix
  time) is in ``scenario.json``'s ``source``.
- **Odometry.** A command (v, w) holds from its own time stamp until the next one; a gap
  between commands (the data has gaps of up to about 1 s) simply holds the last command,
  and gaps over :data:`GAP_REPORT_S` are counted. The increment of step k is the exact arc
  (not an Euler step) driven over [t(k-1), t(k)] across every command change inside it,
  in the robot frame of pose k-1; row 0 is zeros.
- **Readings.** Barcodes map to subjects through ``Barcodes.dat``; a landmark keeps its
  subject number as its id. Readings of robots (subjects 1-5) are dropped and counted, and
  so are readings of a barcode that ``Barcodes.dat`` does not list or whose subject has no
  surveyed position (dataset 6 robot 1 reads a barcode 43 that is in no table): dropped
  and counted, not an error, because the raw release has them. A reading goes to the step
  whose time is nearest; readings more than ``dt / 2`` outside the step span are dropped
  and counted. Range and bearing are kept as recorded (bearing wrapped to (-pi, pi]).
- **Ground truth** is interpolated at the step times: linearly in x and y, and in the
  unwrapped heading.
- **Room**: the bounding box of the landmarks and the interpolated ground truth, widened
  by :data:`ROOM_MARGIN_M` on every side.
- **Sensor geometry** from the readings alone (a real user has them): ``max_range`` the
  longest kept range rounded up to 0.5 m, ``fov_deg`` twice the widest kept bearing rounded
  up to 5 deg, ``min_range`` 0.
- **Noise.** By default nominal, never from the ground truth (a real user has none):
  :data:`NOMINAL_SIGMA_RANGE_M` plus :data:`NOMINAL_SIGMA_RANGE_PER_M` of the range
  (``sigma_range_per_m``: a camera's range noise grows with range),
  :data:`NOMINAL_SIGMA_BEARING_DEG`, and odometry sigmas per
  step of :data:`NOMINAL_ODOMETRY_XY_PER_M` per metre and
  :data:`NOMINAL_ODOMETRY_THETA_PER_RAD` per radian of the 95th-percentile commanded
  increment of a step, with floors :data:`MIN_SIGMA_XY_M` and :data:`MIN_SIGMA_THETA_DEG`.
  ``meta["noise"]`` is ``"nominal"``. With ``estimate_noise=True`` the sigmas are estimated
  against the ground truth instead (an analysis option; ``meta["noise"]`` is ``"estimated
  against ground truth"``): bearing as the robust sigma (1.4826 x MAD) of the residuals
  at the true pose interpolated at each reading's own time; range as the two terms of
  ``sigma(r)² = sigma_range² + (sigma_range_per_m r)²`` fitted by non-negative weighted
  least squares to the robust sigmas (1.4826 x the median absolute deviation from the
  overall median) of the residuals in :data:`RANGE_BINS` equal-count bins of measured
  range, against each bin's mean squared range (``meta["noise_detail"]["range_bins"]``;
  see :func:`range_noise_terms`); odometry as the
  larger of the robust sigma of the per-step increment residuals and that of the 1 s
  (non-overlapping window) residuals divided by sqrt(steps per window), which is what a
  per-step sigma must be for independent noise to explain the 1 s error.

A malformed or incomplete directory raises :class:`MrclamError`, whose message names the
file, the line (1-based, counting comment lines) and the problem.

One file over 500 lines on purpose: one importer of one dataset format (parsing, barcode
mapping, exact integration of the commands, step assignment, noise estimation), each step
feeding the next."""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.protocol.angles import wrap_angle
from server.protocol.scenario import (
    BeaconDetections,
    Beacons,
    FloatArray,
    GroundTruth,
    IntArray,
    Landmarks,
    Observations,
    OdometrySpec,
    Scenario,
    SensorSpec,
)

CITATION = (
    'K. Y. K. Leung, Y. Halpern, T. D. Barfoot, H. H. T. Liu, "The UTIAS Multi-Robot '
    'Cooperative Localization and Mapping Dataset", International Journal of Robotics '
    "Research 30(8):969-974, 2011"
)
ROBOT_SUBJECTS = range(1, 6)
"""Subjects 1-5 are the robots; their barcodes' readings are robot-to-robot readings."""
ROOM_MARGIN_M = 1.0
GAP_REPORT_S = 0.5
"""Command gaps longer than this are counted in :class:`ImportReport` (they hold anyway)."""
NOMINAL_SIGMA_RANGE_M = 0.10
NOMINAL_SIGMA_RANGE_PER_M = 0.05
"""Nominal range-proportional range noise: 5 % of the range, a round relative error for a
camera that ranges a target from its apparent size (the relative range error is the
relative error of the size in pixels, a pixel or so on a target tens of pixels tall). A
reading of range r has sigma ``hypot(NOMINAL_SIGMA_RANGE_M, 0.05 r)``: 0.10 m up to about
1 m, 0.27 m at 5 m. Not fitted to the ground truth."""
NOMINAL_SIGMA_BEARING_DEG = 2.5
NOMINAL_ODOMETRY_XY_PER_M = 0.2
"""Nominal odometry sigma of dx and dy: 0.2 m per metre driven (commanded velocities, no
wheel encoders: the increments are what the robot was told, not what it did)."""
NOMINAL_ODOMETRY_THETA_PER_RAD = 0.2
MIN_SIGMA_XY_M = 0.005
MIN_SIGMA_THETA_DEG = 1.0
MAD_TO_SIGMA = 1.4826
RANGE_BINS = 10
"""Equal-count bins of measured range for the estimated range noise (fewer when there are
fewer than :data:`MIN_BIN_READINGS` readings a bin)."""
MIN_BIN_READINGS = 30

BARCODES = "Barcodes.dat"
LANDMARKS = "Landmark_Groundtruth.dat"


class MrclamError(ValueError):
    """A dataset file is missing or malformed; ``str(err)`` is ``"<file> line <n>: <reason>"``."""

    def __init__(self, file: str, line: int | None, reason: str) -> None:
        self.file = file
        self.line = line
        self.reason = reason
        where = f"{file} line {line}" if line is not None else file
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True)
class ImportReport:
    """What :func:`read_mrclam` kept and dropped."""

    readings_kept: int
    robot_readings_dropped: int
    """Readings of another robot's barcode (subjects 1-5)."""
    unknown_readings_dropped: int
    """Readings of a barcode not in Barcodes.dat, or of a subject without a position."""
    outside_span_dropped: int
    """Readings more than dt/2 before step 0 or after the last step."""
    command_gaps: int
    """Gaps between odometry time stamps longer than :data:`GAP_REPORT_S`."""
    longest_command_gap_s: float
    n_steps: int
    duration_s: float

    def summary(self) -> str:
        return (
            f"{self.n_steps} steps ({self.duration_s:.1f} s), {self.readings_kept} readings kept, "
            f"{self.robot_readings_dropped} robot readings dropped, "
            f"{self.unknown_readings_dropped} unknown-barcode readings dropped, "
            f"{self.outside_span_dropped} outside the time span dropped, "
            f"{self.command_gaps} command gaps > {GAP_REPORT_S:g} s "
            f"(longest {self.longest_command_gap_s:.2f} s)"
        )


# --------------------------------------------------------------------------- parsing

_NUMBER_RE = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


def _read_rows(directory: Path, file: str, columns: int, what: str) -> tuple[FloatArray, IntArray]:
    """The numeric rows of ``file`` (comments and blank lines skipped), shape (R, columns),
    and their 1-based line numbers; a row of any other field count is a MrclamError."""
    path = directory / file
    if not path.is_file():
        raise MrclamError(file, None, f"required file is missing (the {what})")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise MrclamError(file, None, "not UTF-8 text") from None
    rows: list[list[float]] = []
    lines: list[int] = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) != columns:
            raise MrclamError(file, number, f"{len(fields)} fields, expected {columns} ({what})")
        values: list[float] = []
        for index, cell in enumerate(fields, start=1):
            if not _NUMBER_RE.fullmatch(cell):
                raise MrclamError(file, number, f"field {index}: {cell!r} is not a number")
            values.append(float(cell))
        rows.append(values)
        lines.append(number)
    if not rows:
        raise MrclamError(file, None, f"no data lines (expected the {what})")
    return np.array(rows, dtype=np.float64), np.array(lines, dtype=np.int64)


def _integer(file: str, line: int, value: float, column: str) -> int:
    if value != int(value):
        raise MrclamError(file, line, f"{column} {value!r} is not an integer")
    return int(value)


def _check_time(file: str, t: FloatArray, lines: IntArray) -> None:
    back = np.flatnonzero(np.diff(t) < 0)
    if back.size:
        i = int(back[0]) + 1
        raise MrclamError(
            file,
            int(lines[i]),
            f"time goes backwards ({float(t[i])!r} after {float(t[i - 1])!r} "
            f"on line {int(lines[i - 1])})",
        )


def _read_barcodes(directory: Path) -> dict[int, int]:
    """barcode -> subject."""
    rows, lines = _read_rows(directory, BARCODES, 2, "subject and barcode numbers")
    subject_of: dict[int, int] = {}
    seen: dict[int, int] = {}
    for (subject_f, barcode_f), line in zip(rows.tolist(), lines.tolist(), strict=True):
        subject = _integer(BARCODES, line, subject_f, "subject")
        barcode = _integer(BARCODES, line, barcode_f, "barcode")
        if subject < 1:
            raise MrclamError(BARCODES, line, f"subject {subject} must be >= 1")
        if subject in seen:
            raise MrclamError(
                BARCODES, line, f"subject {subject} listed twice (first on line {seen[subject]})"
            )
        if barcode in subject_of:
            raise MrclamError(
                BARCODES,
                line,
                f"barcode {barcode} listed twice (first for subject {subject_of[barcode]})",
            )
        seen[subject] = line
        subject_of[barcode] = subject
    return subject_of


def _read_landmarks(directory: Path, subjects: set[int]) -> Landmarks:
    rows, lines = _read_rows(directory, LANDMARKS, 5, "subject, x, y, x std-dev, y std-dev")
    ids: list[int] = []
    seen: dict[int, int] = {}
    for row, line in zip(rows.tolist(), lines.tolist(), strict=True):
        subject = _integer(LANDMARKS, line, row[0], "subject")
        if subject in ROBOT_SUBJECTS:
            raise MrclamError(
                LANDMARKS, line, f"subject {subject} is a robot (1-5), not a landmark"
            )
        if subject not in subjects:
            raise MrclamError(LANDMARKS, line, f"subject {subject} has no barcode in {BARCODES}")
        if subject in seen:
            raise MrclamError(
                LANDMARKS, line, f"subject {subject} listed twice (first on line {seen[subject]})"
            )
        seen[subject] = line
        ids.append(subject)
    xyz = np.column_stack([rows[:, 1], rows[:, 2], np.full(len(ids), np.nan)])
    return Landmarks(ids=np.array(ids, dtype=np.int64), xyz=xyz)


# --------------------------------------------------------------------------- geometry


def _relative(a: FloatArray, b: FloatArray) -> FloatArray:
    """Pose b in the frame of pose a (both (..., 3)): the increment a -> b."""
    dx = b[..., 0] - a[..., 0]
    dy = b[..., 1] - a[..., 1]
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(b[..., 2] - a[..., 2])], axis=-1)


def integrate_commands(
    t_cmd: FloatArray, v: FloatArray, w: FloatArray, t_steps: FloatArray
) -> FloatArray:
    """Robot-frame increments (n_steps, 3) between consecutive ``t_steps``; row 0 zeros.

    Command i, (v[i], w[i]), holds on [t_cmd[i], t_cmd[i+1]) (the last one holds to the
    end; a step before the first command uses the first). Each constant-command piece is
    an exact arc; the pieces are composed in one frame and every increment is the
    relative pose of its step's end in the frame of its start.
    """
    t0, t1 = float(t_steps[0]), float(t_steps[-1])
    inner = t_cmd[(t_cmd > t0) & (t_cmd < t1)]
    knots = np.unique(np.concatenate([t_steps, inner]))
    start, tau = knots[:-1], np.diff(knots)
    i = np.clip(np.searchsorted(t_cmd, start, side="right") - 1, 0, len(t_cmd) - 1)
    vi, wi = v[i], w[i]
    dtheta = wi * tau
    theta = np.concatenate([[0.0], np.cumsum(dtheta)])
    th0, th1 = theta[:-1], theta[1:]
    straight = np.abs(dtheta) < 1e-9
    safe_w = np.where(straight, 1.0, wi)
    # exact arc; for a near-zero turn the chord of the arc (second order in dtheta)
    mid = th0 + 0.5 * dtheta
    sx = np.where(straight, vi * tau * np.cos(mid), vi / safe_w * (np.sin(th1) - np.sin(th0)))
    sy = np.where(straight, vi * tau * np.sin(mid), vi / safe_w * (np.cos(th0) - np.cos(th1)))
    path = np.column_stack(
        [np.concatenate([[0.0], np.cumsum(sx)]), np.concatenate([[0.0], np.cumsum(sy)]), theta]
    )
    at_steps = path[np.searchsorted(knots, t_steps)]
    out = np.zeros((len(t_steps), 3))
    out[1:] = _relative(at_steps[:-1], at_steps[1:])
    return out


def interpolate_poses(t: FloatArray, poses: FloatArray, at: FloatArray) -> FloatArray:
    """Poses (len(at), 3) at times ``at``: linear in x, y and the unwrapped heading."""
    heading = np.unwrap(poses[:, 2])
    return np.column_stack(
        [
            np.interp(at, t, poses[:, 0]),
            np.interp(at, t, poses[:, 1]),
            wrap_angle(np.interp(at, t, heading)),
        ]
    )


def _robust_sigma(residuals: FloatArray) -> float:
    r = np.asarray(residuals, dtype=np.float64)
    if r.size == 0:
        return math.nan
    return float(MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))


def _round_up(value: float, unit: float) -> float:
    return float(math.ceil(value / unit - 1e-9) * unit)


# --------------------------------------------------------------------------- import


def read_mrclam(
    dataset_dir: str | Path, robot: int, *, dt: float = 0.1, estimate_noise: bool = False
) -> tuple[Scenario, ImportReport]:
    """Read robot ``robot`` of the MRCLAM dataset in ``dataset_dir`` as a scenario.

    See the module docstring for every choice made. Raises :class:`MrclamError` for a
    missing or malformed file, and ValueError for a bad ``dt`` or robot number.
    """
    root = Path(dataset_dir)
    if not root.is_dir():
        raise MrclamError(str(root), None, "not a directory")
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if robot not in ROBOT_SUBJECTS:
        raise ValueError(f"robot must be 1-5 (MRCLAM's robot subjects), got {robot!r}")
    subject_of = _read_barcodes(root)
    if robot not in subject_of.values():
        raise MrclamError(BARCODES, None, f"robot {robot} (subject {robot}) has no barcode")
    present = [n for n in ROBOT_SUBJECTS if (root / f"Robot{n}_Odometry.dat").is_file()]
    odo_file = f"Robot{robot}_Odometry.dat"
    if robot not in present:
        found = ", ".join(str(n) for n in present) or "none"
        raise MrclamError(
            odo_file, None, f"robot {robot} is not in this dataset (robots present: {found})"
        )
    landmarks = _read_landmarks(root, set(subject_of.values()))
    odo, odo_lines = _read_rows(root, odo_file, 3, "time, forward velocity, angular velocity")
    meas_file = f"Robot{robot}_Measurement.dat"
    meas, meas_lines = _read_rows(root, meas_file, 4, "time, barcode, range, bearing")
    gt_file = f"Robot{robot}_Groundtruth.dat"
    gt, gt_lines = _read_rows(root, gt_file, 4, "time, x, y, orientation")
    _check_time(odo_file, odo[:, 0], odo_lines)
    _check_time(meas_file, meas[:, 0], meas_lines)
    _check_time(gt_file, gt[:, 0], gt_lines)

    t0 = max(float(odo[0, 0]), float(gt[0, 0]))
    t_end = min(float(odo[-1, 0]), float(gt[-1, 0]))
    if t_end - t0 < dt:
        raise MrclamError(
            odo_file,
            None,
            f"odometry ({float(odo[0, 0])!r}..{float(odo[-1, 0])!r} s) and {gt_file} "
            f"({float(gt[0, 0])!r}..{float(gt[-1, 0])!r} s) overlap for less than one step "
            f"of {dt} s",
        )
    n_steps = math.floor((t_end - t0) / dt + 1e-9) + 1
    t_rel = np.arange(n_steps, dtype=np.float64) * dt
    t_steps = t0 + t_rel

    odometry = integrate_commands(odo[:, 0], odo[:, 1], odo[:, 2], t_steps)
    gaps = np.diff(odo[:, 0])
    truth = interpolate_poses(gt[:, 0], gt[:, 1:], t_steps)

    # readings
    landmark_ids = set(landmarks.ids.tolist())
    subject = np.array(
        [
            subject_of.get(_integer(meas_file, line, code, "barcode"), -1)
            for code, line in zip(meas[:, 1].tolist(), meas_lines.tolist(), strict=True)
        ],
        dtype=np.int64,
    )
    bad_range = np.flatnonzero(meas[:, 2] < 0)
    if bad_range.size:
        i = int(bad_range[0])
        raise MrclamError(meas_file, int(meas_lines[i]), f"range {float(meas[i, 2])!r} is negative")
    is_robot = np.isin(subject, list(ROBOT_SUBJECTS))
    is_landmark = np.isin(subject, list(landmark_ids))
    step_f = (meas[:, 0] - t0) / dt
    inside = (step_f >= -0.5) & (step_f <= n_steps - 0.5)
    keep = is_landmark & inside
    step = np.clip(np.floor(step_f + 0.5), 0, n_steps - 1).astype(np.int64)
    order = np.argsort(step[keep], kind="stable")
    observations = Observations(
        step=step[keep][order],
        landmark_id=subject[keep][order],
        range=meas[keep, 2][order].astype(np.float64),
        bearing=wrap_angle(meas[keep, 3])[order],
    )

    report = ImportReport(
        readings_kept=int(keep.sum()),
        robot_readings_dropped=int(is_robot.sum()),
        unknown_readings_dropped=int((~is_robot & ~is_landmark).sum()),
        outside_span_dropped=int((is_landmark & ~inside).sum()),
        command_gaps=int((gaps > GAP_REPORT_S).sum()),
        longest_command_gap_s=float(gaps.max()) if gaps.size else 0.0,
        n_steps=n_steps,
        duration_s=float(t_rel[-1]),
    )

    xy = np.vstack([landmarks.xyz[:, :2], truth[:, :2]])
    lo = xy.min(axis=0) - ROOM_MARGIN_M
    hi = xy.max(axis=0) + ROOM_MARGIN_M
    room = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))

    max_range = _round_up(float(observations.range.max()), 0.5) if keep.any() else 6.0
    widest = float(np.abs(observations.bearing).max()) if keep.any() else math.radians(45.0)
    fov_deg = min(_round_up(2.0 * math.degrees(widest), 5.0), 360.0)

    noise: dict[str, Any]
    if estimate_noise:
        sigmas, noise = _estimated_noise(
            landmarks, gt, observations, meas[keep, 0][order], odometry, truth, dt
        )
        sigma_range, sigma_range_per_m, sigma_bearing_deg, sigma_xy, sigma_theta_deg = sigmas
        label = "estimated against ground truth"
    else:
        sigma_range, sigma_bearing_deg = NOMINAL_SIGMA_RANGE_M, NOMINAL_SIGMA_BEARING_DEG
        sigma_range_per_m = NOMINAL_SIGMA_RANGE_PER_M
        step_dist = np.hypot(odometry[1:, 0], odometry[1:, 1])
        step_turn = np.abs(odometry[1:, 2])
        p95_dist = float(np.percentile(step_dist, 95)) if step_dist.size else 0.0
        p95_turn = float(np.percentile(step_turn, 95)) if step_turn.size else 0.0
        sigma_xy = max(NOMINAL_ODOMETRY_XY_PER_M * p95_dist, MIN_SIGMA_XY_M)
        sigma_theta_deg = max(
            math.degrees(NOMINAL_ODOMETRY_THETA_PER_RAD * p95_turn), MIN_SIGMA_THETA_DEG
        )
        label = "nominal"
        noise = {
            "range_sigma_m": NOMINAL_SIGMA_RANGE_M,
            "range_sigma_per_m": NOMINAL_SIGMA_RANGE_PER_M,
            "bearing_sigma_deg": NOMINAL_SIGMA_BEARING_DEG,
            "odometry_xy_per_m": NOMINAL_ODOMETRY_XY_PER_M,
            "odometry_theta_per_rad": NOMINAL_ODOMETRY_THETA_PER_RAD,
            "p95_step_distance_m": p95_dist,
            "p95_step_turn_rad": p95_turn,
        }

    meta: dict[str, Any] = {
        "source": {
            "format": "UTIAS MRCLAM",
            "dataset": root.resolve().name,
            "robot": robot,
            "t0_unix_s": t0,
        },
        "citation": CITATION,
        "noise": label,
        "noise_detail": noise,
        "import": asdict(report),
    }
    scenario = Scenario(
        dt=float(dt),
        n_steps=n_steps,
        room=room,
        sensor=SensorSpec(
            max_range=max_range,
            min_range=0.0,
            fov_deg=fov_deg,
            sigma_range=float(sigma_range),
            sigma_bearing_deg=float(sigma_bearing_deg),
            sigma_range_per_m=float(sigma_range_per_m),
        ),
        odometry_noise=OdometrySpec(
            sigma_xy=float(sigma_xy), sigma_theta_deg=float(sigma_theta_deg)
        ),
        landmarks=landmarks,
        beacons=Beacons(ids=(), xy=np.zeros((0, 2)), radius=np.zeros(0), kind=()),
        odometry=odometry,
        observations=observations,
        detections=BeaconDetections(
            step=np.zeros(0, dtype=np.int64), beacon_id=(), rssi=np.zeros(0)
        ),
        groundtruth=GroundTruth(t=t_rel, poses=truth),
        meta=meta,
    )
    return scenario, report


def _estimated_noise(
    landmarks: Landmarks,
    gt: FloatArray,
    observations: Observations,
    reading_t: FloatArray,
    odometry: FloatArray,
    truth: FloatArray,
    dt: float,
) -> tuple[tuple[float, float, float, float, float], dict[str, Any]]:
    """(sigma_range, sigma_range_per_m, sigma_bearing_deg, sigma_xy, sigma_theta_deg)
    against the ground truth, and the figures behind them (see the module docstring)."""
    if observations.landmark_id.size == 0:
        raise ValueError("no landmark readings to estimate the sensor noise from")
    pose = interpolate_poses(gt[:, 0], gt[:, 1:], reading_t)
    row = {lid: i for i, lid in enumerate(landmarks.ids.tolist())}
    lm = landmarks.xyz[[row[lid] for lid in observations.landmark_id.tolist()], :2]
    dx, dy = lm[:, 0] - pose[:, 0], lm[:, 1] - pose[:, 1]
    range_res = observations.range - np.hypot(dx, dy)
    bearing_res = wrap_angle(observations.bearing - (np.arctan2(dy, dx) - pose[:, 2]))
    sigma_range_overall = _robust_sigma(range_res)
    sigma_range, sigma_range_per_m, bins = range_noise_terms(observations.range, range_res)
    range_sigmas = np.hypot(sigma_range, sigma_range_per_m * observations.range)
    sigma_bearing = _robust_sigma(bearing_res)

    true_inc = np.zeros_like(odometry)
    true_inc[1:] = _relative(truth[:-1], truth[1:])
    step_res = odometry[1:] - true_inc[1:]
    step_res[:, 2] = wrap_angle(step_res[:, 2])
    step_xy = _robust_sigma(step_res[:, :2].ravel())
    step_theta = _robust_sigma(step_res[:, 2])

    window = max(round(1.0 / dt), 1)
    ends = np.arange(window, len(odometry), window)
    if ends.size:
        dead = np.zeros((len(odometry), 3))  # dead reckoning from the true step-0 pose's frame
        pose_k = np.zeros(3)
        for k in range(1, len(odometry)):
            c, s = math.cos(pose_k[2]), math.sin(pose_k[2])
            u = odometry[k]
            pose_k = np.array(
                [pose_k[0] + c * u[0] - s * u[1], pose_k[1] + s * u[0] + c * u[1], pose_k[2] + u[2]]
            )
            dead[k] = pose_k
        odo_win = _relative(dead[ends - window], dead[ends])
        true_win = _relative(truth[ends - window], truth[ends])
        win_res = odo_win - true_win
        win_res[:, 2] = wrap_angle(win_res[:, 2])
        win_xy = _robust_sigma(win_res[:, :2].ravel()) / math.sqrt(window)
        win_theta = _robust_sigma(win_res[:, 2]) / math.sqrt(window)
    else:
        win_xy = win_theta = 0.0
    sigma_xy = max(step_xy, win_xy, 1e-6)
    sigma_theta = max(step_theta, win_theta, 1e-6)
    detail = {
        "range_sigma_m": sigma_range,
        "range_sigma_per_m": sigma_range_per_m,
        "range_sigma_overall_m": sigma_range_overall,
        "range_bins": bins,
        "range_bias_m": float(np.median(range_res)),
        "range_beyond_3_sigma": float(np.mean(np.abs(range_res) > 3 * range_sigmas)),
        "bearing_sigma_deg": math.degrees(sigma_bearing),
        "bearing_bias_deg": math.degrees(float(np.median(bearing_res))),
        "odometry_step_sigma_xy_m": step_xy,
        "odometry_step_sigma_theta_deg": math.degrees(step_theta),
        "odometry_1s_sigma_xy_m_per_sqrt_step": win_xy,
        "odometry_1s_sigma_theta_deg_per_sqrt_step": math.degrees(win_theta),
        "method": (
            "robust sigma (1.4826 x MAD); range sigma(r)^2 = a^2 + (b r)^2 by non-negative "
            "least squares on the robust sigmas of range bins; odometry the larger of "
            "per-step and 1 s / sqrt(n)"
        ),
    }
    sigmas = (
        sigma_range,
        sigma_range_per_m,
        math.degrees(sigma_bearing),
        sigma_xy,
        math.degrees(sigma_theta),
    )
    return sigmas, detail


def range_noise_terms(
    measured_range: FloatArray, residuals: FloatArray
) -> tuple[float, float, list[dict[str, float]]]:
    """``(sigma_range, sigma_range_per_m, bins)`` of range residuals (M,) against their
    measured ranges (M,): ``sigma(r)² = a² + (b r)²`` fitted to the robust sigma of each
    equal-count bin of measured range (1.4826 x the median absolute deviation from the
    overall median, so a bias that varies with range counts as noise) against the bin's
    mean squared range, by least squares weighted by the bin counts with a, b >= 0 (where
    the range term dominates, a is poorly determined: a few cm on 20 000 readings).
    ``bins``: per bin its median range, robust sigma and count."""
    r = np.asarray(measured_range, dtype=np.float64)
    res = np.asarray(residuals, dtype=np.float64)
    if r.size == 0:
        return math.nan, math.nan, []
    n_bins = max(1, min(RANGE_BINS, r.size // MIN_BIN_READINGS))
    order = np.argsort(r, kind="stable")
    center = float(np.median(res))
    bins: list[dict[str, float]] = []
    mean_r2: list[float] = []
    for part in np.array_split(order, n_bins):
        mean_r2.append(float(np.mean(r[part] ** 2)))
        bins.append(
            {
                "range_m": float(np.median(r[part])),
                "sigma_m": float(MAD_TO_SIGMA * np.median(np.abs(res[part] - center))),
                "count": float(part.size),
            }
        )
    x = np.array(mean_r2)
    y = np.array([b["sigma_m"] for b in bins]) ** 2
    w = np.array([b["count"] for b in bins])
    a2, b2 = _nonnegative_line(x, y, w)
    return math.sqrt(a2), math.sqrt(b2), bins


def _nonnegative_line(x: FloatArray, y: FloatArray, w: FloatArray) -> tuple[float, float]:
    """Weighted least squares ``y ≈ a + b x`` with a, b >= 0 (two parameters: the
    unconstrained fit, else the better of the two one-parameter fits on the boundary)."""
    sw = float(w.sum())
    xm, ym = float(w @ x) / sw, float(w @ y) / sw
    sxx = float(w @ (x - xm) ** 2)
    if sxx > 0:
        b = float(w @ ((x - xm) * (y - ym))) / sxx
        a = ym - b * xm
        if a >= 0 and b >= 0:
            return a, b
    candidates = [(max(ym, 0.0), 0.0)]  # b = 0: the weighted mean
    wxx = float(w @ (x * x))
    if wxx > 0:
        candidates.append((0.0, max(float(w @ (x * y)) / wxx, 0.0)))  # a = 0
    return min(candidates, key=lambda ab: float(w @ (y - ab[0] - ab[1] * x) ** 2))
