"""The scenario interchange format: a directory of CSV files plus ``scenario.json``.

Units are SI; angles are radians in files and in memory, counter-clockwise, wrapped to
(-pi, pi]. Frames: the world (map) frame is x right, y up, theta from +x; a robot-frame
increment (dx, dy, dtheta) is expressed in the frame of the pose it starts from.

Files (extra columns and extra files are ignored):

``landmarks.csv``          ``id,x,y`` and optional ``z`` and ``appearance``; ``id`` a
                           non-negative integer. ``appearance`` (a non-negative integer; an
                           empty cell means the landmark's own id) says which landmarks look
                           alike: landmarks sharing a value are copies of one appearance (the
                           same poster twice), which a sensor cannot tell apart. Without the
                           column every landmark is unique.
``beacons.csv``            ``id,x,y,radius,kind``; ``kind`` is ``ir`` or ``radio``; optional file.
``groundtruth.csv``        ``step,t,x,y,theta``: true pose at each step; optional file.
``odometry.csv``           ``step,dx,dy,dtheta``: noisy increment from pose k-1 to pose k in the
                           robot frame of pose k-1; step 0 is zeros; one row per step.
``observations.csv``       ``step,landmark_id,range,bearing``: zero or more readings at pose k.
                           ``landmark_id`` is the landmark truly seen (ground truth; a
                           generated world's misread ids, recorded in ``scenario.json``'s
                           ``faults``, excepted); where landmarks share an appearance, a
                           filter must be given only the appearance (see
                           ``beaconloc.evaluate.prepare``).
``beacon_detections.csv``  ``step,beacon_id`` and an optional ``rssi`` (dBm); optional file.
``map_landmarks.csv``      the landmark map a filter is given, when it differs from the world the
                           robot senses (``landmarks.csv``): the columns of ``landmarks.csv``;
                           optional file (absent: the filter is given ``landmarks.csv``). Its
                           ids need not match: a reading of a landmark it lacks is unknown to
                           the filter. ``scenario.json``'s ``faults`` says what differs.
``map_beacons.csv``        likewise the beacon map a filter is given (the columns of
                           ``beacons.csv``); optional file (absent: ``beacons.csv``).
``scenario.json``          at least ``dt``, ``n_steps``, ``room`` = [xmin, ymin, xmax, ymax],
                           ``sensor`` {max_range, min_range, fov_deg, sigma_range,
                           sigma_bearing_deg}, ``odometry`` {sigma_xy, sigma_theta_deg}.
                           ``fov_deg`` is the full horizontal field of view (90 = +-45 deg).
                           ``sensor`` may also hold ``sigma_range_per_m`` (m per m, finite,
                           >= 0, default 0): a reading of measured range r then has range
                           sigma ``hypot(sigma_range, sigma_range_per_m * r)`` (a camera's
                           range noise grows with range).
                           Optional: ``laser`` {angle_min, angle_increment, range_min,
                           range_max, n_beams, sensor_pose = [x, y, theta]}, the scanner of
                           ``scans.csv`` (beam k at ``angle_min + k * angle_increment``, rad,
                           counter-clockwise in the sensor frame; the sensor at
                           ``sensor_pose`` in the robot frame, m and rad; a range at or past
                           ``range_max`` or at or below ``range_min`` is no return), and
                           ``grid``, the name of a nav2 map_server YAML file in the scenario
                           directory (:mod:`server.protocol.gridfile`): the occupancy grid a
                           filter is given.
``scans.csv``              ``step,ranges``: at most one laser scan per step, taken at pose k;
                           ``ranges`` is ``n_beams`` numbers (m, >= 0) separated by single
                           spaces, ``inf`` for no return. Optional file; present exactly when
                           ``scenario.json`` has a ``laser`` block.

A malformed scenario raises :class:`ScenarioError`, whose message names the file, the line
(1-based, the header is line 1) and the problem.

One file over 500 lines on purpose: the format's reader and writer stand side by side, with
the error messages that name file and line, so that a change to one file of the format
changes both directions in one place."""

from __future__ import annotations

import csv
import json
import math
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import bounds
from .gridfile import GridFileError, GridMap, read_grid_file, write_grid_file
from .types import FloatArray, IntArray


class ScenarioError(ValueError):
    """A scenario file is malformed. ``str(err)`` reads ``"<file> line <n>: <reason>"``."""

    def __init__(self, file: str, line: int | None, reason: str) -> None:
        self.file = file
        self.line = line
        self.reason = reason
        where = f"{file} line {line}" if line is not None else file
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True, kw_only=True)
class SensorSpec:
    """Range-bearing sensor of the scenario (the paper's RGB-D camera by default)."""

    max_range: float = 6.0
    min_range: float = 0.0
    fov_deg: float = 90.0
    sigma_range: float = 0.008
    sigma_bearing_deg: float = 1.0
    sigma_range_per_m: float = 0.0
    """Range-proportional range noise: a reading of measured range r has range sigma
    ``hypot(sigma_range, sigma_range_per_m * r)``; optional in the file (default 0)."""


@dataclass(frozen=True, kw_only=True)
class OdometrySpec:
    """Per-step odometry noise: sigma of dx and dy (m) and of dtheta (deg)."""

    sigma_xy: float = 0.005
    sigma_theta_deg: float = 2.0


@dataclass(frozen=True, kw_only=True)
class Landmarks:
    """``ids``: shape (L,), int64. ``xyz``: shape (L, 3) in the world frame; z is NaN if unknown.

    ``appearance``: shape (L,), int64, or None when every landmark is unique. Landmarks with
    equal values look alike (a reading cannot say which of them it saw); a unique landmark
    has its own id as its value.
    """

    ids: IntArray
    xyz: FloatArray
    appearance: IntArray | None = None


@dataclass(frozen=True, kw_only=True)
class Beacons:
    """``ids``: B strings. ``xy``: shape (B, 2). ``radius``: shape (B,) m. ``kind``: ir|radio."""

    ids: tuple[str, ...]
    xy: FloatArray
    radius: FloatArray
    kind: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class GroundTruth:
    """``t``: shape (n_steps,) s. ``poses``: shape (n_steps, 3) as (x, y, theta), world frame."""

    t: FloatArray
    poses: FloatArray


@dataclass(frozen=True, kw_only=True)
class Observations:
    """All landmark readings, sorted by step (stable). Each array has shape (M,)."""

    step: IntArray
    landmark_id: IntArray
    range: FloatArray
    bearing: FloatArray


@dataclass(frozen=True, kw_only=True)
class BeaconDetections:
    """All beacon detections, sorted by step (stable). ``rssi`` is NaN where absent."""

    step: IntArray
    beacon_id: tuple[str, ...]
    rssi: FloatArray


@dataclass(frozen=True, kw_only=True)
class LaserSpec:
    """The scanner of a scenario's scans (see the module docstring)."""

    angle_min: float
    angle_increment: float
    range_min: float
    range_max: float
    n_beams: int
    sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def angles(self) -> FloatArray:
        """(n_beams,) the beams' bearings in the sensor frame (rad)."""
        return self.angle_min + self.angle_increment * np.arange(self.n_beams, dtype=np.float64)


@dataclass(frozen=True, kw_only=True)
class Scans:
    """The laser scans, sorted by step: ``step`` (S,) int64, distinct; ``ranges`` (S, B)
    float32 m, +inf for no return."""

    step: IntArray
    ranges: NDArray[np.float32]


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A whole scenario in memory. ``odometry``: shape (n_steps, 3), row 0 is zeros."""

    dt: float
    n_steps: int
    room: tuple[float, float, float, float]
    sensor: SensorSpec
    odometry_noise: OdometrySpec
    landmarks: Landmarks
    beacons: Beacons
    odometry: FloatArray
    observations: Observations
    detections: BeaconDetections
    groundtruth: GroundTruth | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    """Every other key of ``scenario.json`` (e.g. ``beacon_model``, ``seed``, ``layout``)."""
    map_landmarks: Landmarks | None = None
    """The landmark map a filter is given when it differs from ``landmarks`` (the world the
    robot senses, which ``observations`` refer to); None: ``landmarks``."""
    map_beacons: Beacons | None = None
    """The beacon map a filter is given when it differs from ``beacons``; None: ``beacons``."""
    laser: LaserSpec | None = None
    """The scanner of ``scans``; None: the scenario has no scans."""
    scans: Scans | None = None
    """The laser scans (``scans.csv``), present exactly when ``laser`` is."""
    grid: GridMap | None = None
    """The occupancy grid a filter is given (the file ``scenario.json``'s ``grid`` names)."""

    @property
    def filter_landmarks(self) -> Landmarks:
        """The landmark map a filter is given: ``map_landmarks``, else ``landmarks``."""
        return self.landmarks if self.map_landmarks is None else self.map_landmarks

    @property
    def filter_beacons(self) -> Beacons:
        """The beacon map a filter is given: ``map_beacons``, else ``beacons``."""
        return self.beacons if self.map_beacons is None else self.map_beacons


SCENARIO_JSON = "scenario.json"
LANDMARKS_CSV = "landmarks.csv"
BEACONS_CSV = "beacons.csv"
GROUNDTRUTH_CSV = "groundtruth.csv"
ODOMETRY_CSV = "odometry.csv"
OBSERVATIONS_CSV = "observations.csv"
DETECTIONS_CSV = "beacon_detections.csv"
MAP_LANDMARKS_CSV = "map_landmarks.csv"
MAP_BEACONS_CSV = "map_beacons.csv"
SCANS_CSV = "scans.csv"
GRID_YAML = "map.yaml"
"""The grid's file name :func:`write_scenario` uses."""
MAX_SCAN_BEAMS = bounds.MAX_SCAN_BEAMS
MAX_SCAN_RANGE_M = bounds.MAX_SCAN_RANGE_M

BEACON_KINDS = ("ir", "radio")
ANGLE_TOLERANCE = 1e-9
"""Angles in files may exceed pi in magnitude by this much (rounding of a wrapped value)."""

_CORE_KEYS = ("dt", "n_steps", "room", "sensor", "odometry")
_LASER_KEYS = ("angle_min", "angle_increment", "range_min", "range_max")
_PARSED_KEYS = (*_CORE_KEYS, "laser", "grid")
"""Keys :func:`read_scenario` reads into fields (the rest are ``meta``)."""
_SENSOR_KEYS = ("max_range", "min_range", "fov_deg", "sigma_range", "sigma_bearing_deg")
_SENSOR_OPTIONAL = {"sigma_range_per_m": 0.0}
"""Optional sensor keys and their defaults; written only when not the default."""
_ODOMETRY_KEYS = ("sigma_xy", "sigma_theta_deg")
_INT_RE = re.compile(r"[+-]?[0-9]+")


# --------------------------------------------------------------------------- reading


class _Table:
    """The rows of one CSV file, with their 1-based line numbers and a column index."""

    def __init__(self, file: str, columns: dict[str, int], rows: list[tuple[int, list[str]]]):
        self.file = file
        self.columns = columns
        self.rows = rows

    def has(self, column: str) -> bool:
        return column in self.columns

    def cell(self, row: list[str], column: str) -> str:
        return row[self.columns[column]].strip()

    def error(self, line: int | None, reason: str) -> ScenarioError:
        return ScenarioError(self.file, line, reason)

    def number(self, line: int, row: list[str], column: str) -> float:
        """The finite float in ``column``; ScenarioError otherwise."""
        text = self.cell(row, column)
        try:
            if "_" in text:
                raise ValueError(text)
            value = float(text)
        except ValueError:
            raise self.error(line, f"column '{column}': {text!r} is not a number") from None
        if not math.isfinite(value):
            raise self.error(line, f"column '{column}': {text!r} is not finite")
        return value

    def optional_number(self, line: int, row: list[str], column: str) -> float:
        """Like :meth:`number`, but an absent column or an empty cell gives NaN."""
        if not self.has(column) or self.cell(row, column) == "":
            return math.nan
        return self.number(line, row, column)

    def integer(self, line: int, row: list[str], column: str) -> int:
        text = self.cell(row, column)
        if not _INT_RE.fullmatch(text):
            raise self.error(line, f"column '{column}': {text!r} is not an integer")
        return int(text)

    def angle(self, line: int, row: list[str], column: str) -> float:
        value = self.number(line, row, column)
        if abs(value) > math.pi + ANGLE_TOLERANCE:
            raise self.error(
                line, f"column '{column}': {value!r} rad is outside [-pi, pi] (angles are wrapped)"
            )
        return value

    def step(self, line: int, row: list[str], n_steps: int) -> int:
        step = self.integer(line, row, "step")
        if not 0 <= step < n_steps:
            raise self.error(line, f"column 'step': step {step} is outside [0, {n_steps})")
        return step


def _read_table(
    directory: Path,
    file: str,
    required: Sequence[str],
    optional: Sequence[str] = (),
    *,
    required_file: bool = True,
) -> _Table | None:
    """Read ``file`` as CSV with a header row; None if it is absent and optional."""
    path = directory / file
    if not path.is_file():
        if required_file:
            raise ScenarioError(file, None, "required file is missing")
        return None
    rows: list[tuple[int, list[str]]] = []
    line = 1
    try:
        with path.open(newline="", encoding="utf-8-sig") as handle:
            reader = csv.reader(handle, strict=True)
            header = next(reader, None)
            if header is None or not any(name.strip() for name in header):
                raise ScenarioError(file, 1, f"no header (expected columns {', '.join(required)})")
            names = [name.strip() for name in header]
            for row in reader:
                line = reader.line_num
                if not row:
                    continue  # a blank line
                if len(row) != len(names):
                    raise ScenarioError(
                        file, line, f"{len(row)} fields, but the header has {len(names)}"
                    )
                rows.append((line, row))
    except csv.Error as exc:
        raise ScenarioError(file, line + 1, f"malformed CSV: {exc}") from None
    except UnicodeDecodeError:
        raise ScenarioError(file, None, "not UTF-8 text") from None
    columns: dict[str, int] = {}
    for index, name in enumerate(names):
        if name in columns and name in (*required, *optional):
            raise ScenarioError(file, 1, f"column '{name}' appears twice in the header")
        columns.setdefault(name, index)
    for name in required:
        if name not in columns:
            raise ScenarioError(
                file, 1, f"missing required column '{name}' (header: {','.join(names)})"
            )
    return _Table(file, columns, rows)


def _json_number(obj: dict[str, Any], key: str, where: str) -> float:
    if key not in obj:
        raise ScenarioError(SCENARIO_JSON, None, f"missing key {where}{key!r}")
    value = obj[key]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ScenarioError(
            SCENARIO_JSON, None, f"{where}{key!r} must be a number, got {type(value).__name__}"
        )
    if not math.isfinite(value):
        raise ScenarioError(SCENARIO_JSON, None, f"{where}{key!r} must be finite, got {value!r}")
    return float(value)


def _json_object(obj: dict[str, Any], key: str) -> dict[str, Any]:
    if key not in obj:
        raise ScenarioError(SCENARIO_JSON, None, f"missing key {key!r}")
    value = obj[key]
    if not isinstance(value, dict):
        raise ScenarioError(
            SCENARIO_JSON, None, f"{key!r} must be an object, got {type(value).__name__}"
        )
    return value


def _json_check(ok: bool, reason: str) -> None:
    if not ok:
        raise ScenarioError(SCENARIO_JSON, None, reason)


def _read_json(
    directory: Path,
) -> tuple[float, int, tuple[float, float, float, float], SensorSpec, OdometrySpec, dict[str, Any]]:
    path = directory / SCENARIO_JSON
    if not path.is_file():
        raise ScenarioError(SCENARIO_JSON, None, "required file is missing")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise ScenarioError(SCENARIO_JSON, None, "not UTF-8 text") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ScenarioError(
            SCENARIO_JSON, exc.lineno, f"invalid JSON: {exc.msg} (column {exc.colno})"
        ) from None
    if not isinstance(doc, dict):
        raise ScenarioError(SCENARIO_JSON, None, "the top level must be a JSON object")

    dt = _json_number(doc, "dt", "")
    _json_check(dt > 0, f"'dt' must be > 0, got {dt!r}")

    if "n_steps" not in doc:
        raise ScenarioError(SCENARIO_JSON, None, "missing key 'n_steps'")
    n_steps = doc["n_steps"]
    if isinstance(n_steps, bool) or not isinstance(n_steps, int):
        raise ScenarioError(
            SCENARIO_JSON, None, f"'n_steps' must be an integer, got {type(n_steps).__name__}"
        )
    _json_check(n_steps >= 1, f"'n_steps' must be >= 1, got {n_steps}")

    if "room" not in doc:
        raise ScenarioError(SCENARIO_JSON, None, "missing key 'room'")
    room_value = doc["room"]
    _json_check(
        isinstance(room_value, list) and len(room_value) == 4,
        "'room' must be a list of 4 numbers [xmin, ymin, xmax, ymax]",
    )
    room_keys = ("xmin", "ymin", "xmax", "ymax")
    room_list = [
        _json_number(dict(zip(room_keys, room_value, strict=True)), key, "room ")
        for key in room_keys
    ]
    xmin, ymin, xmax, ymax = room_list
    _json_check(xmin < xmax, f"'room' needs xmin < xmax, got xmin={xmin!r}, xmax={xmax!r}")
    _json_check(ymin < ymax, f"'room' needs ymin < ymax, got ymin={ymin!r}, ymax={ymax!r}")

    sensor_obj = _json_object(doc, "sensor")
    s = {key: _json_number(sensor_obj, key, "sensor ") for key in _SENSOR_KEYS}
    for key, default in _SENSOR_OPTIONAL.items():
        s[key] = _json_number(sensor_obj, key, "sensor ") if key in sensor_obj else default
    _json_check(s["min_range"] >= 0, "sensor 'min_range' must be >= 0")
    _json_check(s["max_range"] > s["min_range"], "sensor 'max_range' must exceed 'min_range'")
    _json_check(0 < s["fov_deg"] <= 360, "sensor 'fov_deg' must be in (0, 360]")
    _json_check(s["sigma_range"] >= 0, "sensor 'sigma_range' must be >= 0")
    _json_check(s["sigma_bearing_deg"] >= 0, "sensor 'sigma_bearing_deg' must be >= 0")
    _json_check(
        s["sigma_range_per_m"] >= 0,
        f"sensor 'sigma_range_per_m' must be >= 0, got {s['sigma_range_per_m']!r}",
    )
    sensor = SensorSpec(**s)

    odometry_obj = _json_object(doc, "odometry")
    o = {key: _json_number(odometry_obj, key, "odometry ") for key in _ODOMETRY_KEYS}
    _json_check(o["sigma_xy"] >= 0, "odometry 'sigma_xy' must be >= 0")
    _json_check(o["sigma_theta_deg"] >= 0, "odometry 'sigma_theta_deg' must be >= 0")
    odometry = OdometrySpec(**o)

    meta = {key: value for key, value in doc.items() if key not in _CORE_KEYS}
    return dt, n_steps, (xmin, ymin, xmax, ymax), sensor, odometry, meta


def _read_laser(meta: dict[str, Any]) -> LaserSpec | None:
    """The ``laser`` block of scenario.json (popped from ``meta``), or None."""
    if "laser" not in meta:
        return None
    obj = meta.pop("laser")
    _json_check(isinstance(obj, dict), "'laser' must be an object")
    v = {key: _json_number(obj, key, "laser ") for key in _LASER_KEYS}
    n = obj.get("n_beams")
    _json_check(
        isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= MAX_SCAN_BEAMS,
        f"laser 'n_beams' must be an integer in [1, {MAX_SCAN_BEAMS}], got {n!r}",
    )
    assert isinstance(n, int)
    _json_check(
        0 <= v["range_min"] < v["range_max"] <= MAX_SCAN_RANGE_M,
        f"laser needs 0 <= range_min < range_max <= {MAX_SCAN_RANGE_M:g}",
    )
    _json_check(
        abs(v["angle_min"]) <= 2 * math.pi and 0 <= abs(v["angle_increment"]) <= 2 * math.pi,
        "laser 'angle_min' and 'angle_increment' must be within 2 pi",
    )
    pose = obj.get("sensor_pose", [0.0, 0.0, 0.0])
    _json_check(
        isinstance(pose, list) and len(pose) == 3,
        "laser 'sensor_pose' must be a list of 3 numbers [x, y, theta]",
    )
    sp = [_json_number({"v": x}, "v", "laser sensor_pose ") for x in pose]
    _json_check(max(abs(sp[0]), abs(sp[1])) <= 100.0, "laser 'sensor_pose' is over 100 m off")
    return LaserSpec(
        angle_min=v["angle_min"],
        angle_increment=v["angle_increment"],
        range_min=v["range_min"],
        range_max=v["range_max"],
        n_beams=n,
        sensor_pose=(sp[0], sp[1], sp[2]),
    )


def _read_grid(directory: Path, meta: dict[str, Any]) -> GridMap | None:
    """The grid file scenario.json's ``grid`` names (popped from ``meta``), or None."""
    if "grid" not in meta:
        return None
    name = meta.pop("grid")
    _json_check(isinstance(name, str) and name != "", "'grid' must name a map YAML file")
    assert isinstance(name, str)
    path = (directory / name).resolve()
    _json_check(
        path.parent == directory.resolve() or directory.resolve() in path.parents,
        f"'grid' must stay inside the scenario directory, got {name!r}",
    )
    try:
        return read_grid_file(path)
    except (GridFileError, OSError) as err:
        raise ScenarioError(name, None, str(err)) from None


def _read_scans(directory: Path, n_steps: int, laser: LaserSpec | None) -> Scans | None:
    path = directory / SCANS_CSV
    if laser is None:
        if path.is_file():
            raise ScenarioError(SCANS_CSV, None, "present, but scenario.json has no 'laser' block")
        return None
    table = _read_table(directory, SCANS_CSV, ("step", "ranges"))
    assert table is not None
    steps: list[int] = []
    rows: list[NDArray[np.float32]] = []
    first: dict[int, int] = {}
    for line, row in table.rows:
        step = table.step(line, row, n_steps)
        if step in first:
            raise table.error(line, f"step {step} has a second scan (first on line {first[step]})")
        first[step] = line
        text = table.cell(row, "ranges")
        try:
            r = np.array(text.split(" ") if text else [], dtype=np.float64)
        except ValueError:
            raise table.error(line, "column 'ranges': not numbers separated by spaces") from None
        if r.shape[0] != laser.n_beams:
            raise table.error(
                line, f"column 'ranges': {r.shape[0]} ranges, laser 'n_beams' is {laser.n_beams}"
            )
        if np.isnan(r).any() or (r < 0).any() or (np.isfinite(r) & (r > MAX_SCAN_RANGE_M)).any():
            raise table.error(
                line, f"column 'ranges': ranges must be in [0, {MAX_SCAN_RANGE_M:g}] m or inf"
            )
        steps.append(step)
        rows.append(r.astype(np.float32))
    order = np.argsort(np.array(steps, dtype=np.int64), kind="stable")
    ranges = np.stack(rows)[order] if rows else np.zeros((0, laser.n_beams), dtype=np.float32)
    return Scans(step=np.array(steps, dtype=np.int64)[order], ranges=ranges)


def _read_landmarks(directory: Path, file: str = LANDMARKS_CSV) -> Landmarks | None:
    table = _read_table(
        directory, file, ("id", "x", "y"), ("z", "appearance"), required_file=file == LANDMARKS_CSV
    )
    if table is None:
        return None
    ids: list[int] = []
    xyz: list[tuple[float, float, float]] = []
    appearance: list[int] = []
    first_line: dict[int, int] = {}
    for line, row in table.rows:
        lid = table.integer(line, row, "id")
        if lid < 0:
            raise table.error(line, f"column 'id': landmark id {lid} is negative")
        if lid in first_line:
            raise table.error(
                line, f"duplicate landmark id {lid} (first on line {first_line[lid]})"
            )
        first_line[lid] = line
        x = table.number(line, row, "x")
        y = table.number(line, row, "y")
        z = table.optional_number(line, row, "z")
        if table.has("appearance"):
            if table.cell(row, "appearance") == "":
                appearance.append(lid)
            else:
                a = table.integer(line, row, "appearance")
                if a < 0:
                    raise table.error(line, f"column 'appearance': appearance {a} is negative")
                appearance.append(a)
        ids.append(lid)
        xyz.append((x, y, z))
    return Landmarks(
        ids=np.array(ids, dtype=np.int64),
        xyz=np.array(xyz, dtype=np.float64).reshape(len(xyz), 3),
        appearance=np.array(appearance, dtype=np.int64) if table.has("appearance") else None,
    )


def _read_beacons(directory: Path, file: str = BEACONS_CSV) -> Beacons | None:
    table = _read_table(directory, file, ("id", "x", "y", "radius", "kind"), required_file=False)
    if table is None:
        return None
    ids: list[str] = []
    xy: list[tuple[float, float]] = []
    radius: list[float] = []
    kinds: list[str] = []
    first_line: dict[str, int] = {}
    for line, row in table.rows:
        bid = table.cell(row, "id")
        if not bid:
            raise table.error(line, "column 'id': empty beacon id")
        if bid in first_line:
            raise table.error(
                line, f"duplicate beacon id {bid!r} (first on line {first_line[bid]})"
            )
        first_line[bid] = line
        x = table.number(line, row, "x")
        y = table.number(line, row, "y")
        r = table.number(line, row, "radius")
        if r <= 0:
            raise table.error(line, f"column 'radius': {r!r} must be > 0")
        kind = table.cell(row, "kind")
        if kind not in BEACON_KINDS:
            raise table.error(line, f"column 'kind': {kind!r} is not one of 'ir', 'radio'")
        ids.append(bid)
        xy.append((x, y))
        radius.append(r)
        kinds.append(kind)
    return Beacons(
        ids=tuple(ids),
        xy=np.array(xy, dtype=np.float64).reshape(len(xy), 2),
        radius=np.array(radius, dtype=np.float64),
        kind=tuple(kinds),
    )


def _one_row_per_step(
    table: _Table, n_steps: int, values: Iterable[tuple[int, int, tuple[float, ...]]], width: int
) -> FloatArray:
    """Arrange ``(line, step, values)`` rows into an (n_steps, width) array, one row per step."""
    out = np.zeros((n_steps, width), dtype=np.float64)
    line_of = np.zeros(n_steps, dtype=np.int64)
    for line, step, row_values in values:
        if line_of[step]:
            raise table.error(
                line, f"step {step} is duplicated (first on line {int(line_of[step])})"
            )
        line_of[step] = line
        out[step] = row_values
    missing = np.flatnonzero(line_of == 0).tolist()
    if missing:
        listed = ", ".join(str(k) for k in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        noun = "step" if len(missing) == 1 else "steps"
        raise table.error(
            None, f"{noun} {listed}{more} missing (need one row per step 0..{n_steps - 1})"
        )
    return out


def _read_odometry(directory: Path, n_steps: int) -> FloatArray:
    table = _read_table(directory, ODOMETRY_CSV, ("step", "dx", "dy", "dtheta"))
    assert table is not None
    parsed: list[tuple[int, int, tuple[float, ...]]] = []
    for line, row in table.rows:
        step = table.step(line, row, n_steps)
        dx = table.number(line, row, "dx")
        dy = table.number(line, row, "dy")
        dtheta = table.angle(line, row, "dtheta")
        if step == 0 and (dx, dy, dtheta) != (0.0, 0.0, 0.0):
            raise table.error(
                line,
                f"step 0 must be zeros (no motion before the first pose), got {(dx, dy, dtheta)}",
            )
        parsed.append((line, step, (dx, dy, dtheta)))
    return _one_row_per_step(table, n_steps, parsed, 3)


def _read_groundtruth(directory: Path, n_steps: int) -> GroundTruth | None:
    table = _read_table(
        directory, GROUNDTRUTH_CSV, ("step", "t", "x", "y", "theta"), required_file=False
    )
    if table is None:
        return None
    parsed: list[tuple[int, int, tuple[float, ...]]] = []
    for line, row in table.rows:
        step = table.step(line, row, n_steps)
        t = table.number(line, row, "t")
        x = table.number(line, row, "x")
        y = table.number(line, row, "y")
        theta = table.angle(line, row, "theta")
        parsed.append((line, step, (t, x, y, theta)))
    out = _one_row_per_step(table, n_steps, parsed, 4)
    return GroundTruth(t=out[:, 0].copy(), poses=out[:, 1:].copy())


def _read_observations(directory: Path, n_steps: int, landmark_ids: IntArray) -> Observations:
    table = _read_table(directory, OBSERVATIONS_CSV, ("step", "landmark_id", "range", "bearing"))
    assert table is not None
    known = set(landmark_ids.tolist())
    steps: list[int] = []
    lids: list[int] = []
    ranges: list[float] = []
    bearings: list[float] = []
    for line, row in table.rows:
        step = table.step(line, row, n_steps)
        lid = table.integer(line, row, "landmark_id")
        if lid not in known:
            raise table.error(line, f"column 'landmark_id': {lid} is not in {LANDMARKS_CSV}")
        rng = table.number(line, row, "range")
        if rng < 0:
            raise table.error(line, f"column 'range': {rng!r} is negative")
        bearing = table.angle(line, row, "bearing")
        steps.append(step)
        lids.append(lid)
        ranges.append(rng)
        bearings.append(bearing)
    order = np.argsort(np.array(steps, dtype=np.int64), kind="stable")
    return Observations(
        step=np.array(steps, dtype=np.int64)[order],
        landmark_id=np.array(lids, dtype=np.int64)[order],
        range=np.array(ranges, dtype=np.float64)[order],
        bearing=np.array(bearings, dtype=np.float64)[order],
    )


def _read_detections(
    directory: Path, n_steps: int, beacon_ids: tuple[str, ...]
) -> BeaconDetections:
    table = _read_table(
        directory, DETECTIONS_CSV, ("step", "beacon_id"), ("rssi",), required_file=False
    )
    if table is None:
        return BeaconDetections(step=np.zeros(0, dtype=np.int64), beacon_id=(), rssi=np.zeros(0))
    known = set(beacon_ids)
    steps: list[int] = []
    bids: list[str] = []
    rssi: list[float] = []
    for line, row in table.rows:
        step = table.step(line, row, n_steps)
        bid = table.cell(row, "beacon_id")
        if bid not in known:
            absent = "" if (directory / BEACONS_CSV).is_file() else ", which is absent"
            raise table.error(line, f"column 'beacon_id': {bid!r} is not in {BEACONS_CSV}{absent}")
        steps.append(step)
        bids.append(bid)
        rssi.append(table.optional_number(line, row, "rssi"))
    order = np.argsort(np.array(steps, dtype=np.int64), kind="stable")
    return BeaconDetections(
        step=np.array(steps, dtype=np.int64)[order],
        beacon_id=tuple(bids[i] for i in order.tolist()),
        rssi=np.array(rssi, dtype=np.float64)[order],
    )


def read_scenario(directory: str | Path) -> Scenario:
    """Read and validate the scenario in ``directory``; raise :class:`ScenarioError`.

    Files are checked in the order scenario.json, landmarks.csv, beacons.csv, odometry.csv,
    groundtruth.csv, observations.csv, beacon_detections.csv, map_landmarks.csv,
    map_beacons.csv; the first problem found is raised.
    Columns are found by header name, in any order; rows of odometry.csv and groundtruth.csv
    may come in any order. A "step ... missing" error has no line (``err.line is None``).
    """
    root = Path(directory)
    if not root.is_dir():
        raise ScenarioError(str(root), None, "not a directory")
    dt, n_steps, room, sensor, odometry_noise, meta = _read_json(root)
    landmarks = _read_landmarks(root)
    assert landmarks is not None  # a required file
    beacons = _read_beacons(root) or Beacons(
        ids=(), xy=np.zeros((0, 2)), radius=np.zeros(0), kind=()
    )
    odometry = _read_odometry(root, n_steps)
    groundtruth = _read_groundtruth(root, n_steps)
    observations = _read_observations(root, n_steps, landmarks.ids)
    detections = _read_detections(root, n_steps, beacons.ids)
    laser = _read_laser(meta)
    grid = _read_grid(root, meta)
    scans = _read_scans(root, n_steps, laser)
    return Scenario(
        dt=dt,
        n_steps=n_steps,
        room=room,
        sensor=sensor,
        odometry_noise=odometry_noise,
        landmarks=landmarks,
        beacons=beacons,
        odometry=odometry,
        observations=observations,
        detections=detections,
        groundtruth=groundtruth,
        meta=meta,
        map_landmarks=_read_landmarks(root, MAP_LANDMARKS_CSV),
        map_beacons=_read_beacons(root, MAP_BEACONS_CSV),
        laser=laser,
        scans=scans,
        grid=grid,
    )


# --------------------------------------------------------------------------- writing


def _fmt(values: FloatArray) -> list[str]:
    """Shortest strings that read back as exactly the same floats; NaN becomes ''."""
    return ["" if v != v else repr(v) for v in np.asarray(values, dtype=np.float64).tolist()]


def _ints(values: IntArray) -> list[str]:
    return [str(v) for v in np.asarray(values, dtype=np.int64).tolist()]


def _write_csv(path: Path, header: Sequence[str], columns: Sequence[Sequence[str]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle, lineterminator="\n")
        writer.writerow(header)
        writer.writerows(zip(*columns, strict=True))


def _check_shape(name: str, array: FloatArray | IntArray, shape: tuple[int, ...]) -> None:
    if np.shape(array) != shape:
        raise ValueError(f"{name} has shape {np.shape(array)}, expected {shape}")


def _sensor_doc(sensor: SensorSpec) -> dict[str, float]:
    doc = {key: float(getattr(sensor, key)) for key in _SENSOR_KEYS}
    for key, default in _SENSOR_OPTIONAL.items():
        value = float(getattr(sensor, key))
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"sensor.{key} must be finite and >= 0, got {value!r}")
        if value != default:
            doc[key] = value
    return doc


def _check_landmarks(name: str, lm: Landmarks) -> None:
    n_lm = len(lm.ids)
    _check_shape(f"{name}.xyz", lm.xyz, (n_lm, 3))
    if lm.appearance is not None:
        _check_shape(f"{name}.appearance", lm.appearance, (n_lm,))
        if (np.asarray(lm.appearance) < 0).any():
            raise ValueError(f"{name}.appearance must be non-negative")


def _check_beacons(name: str, bc: Beacons) -> None:
    n_bc = len(bc.ids)
    _check_shape(f"{name}.xy", bc.xy, (n_bc, 2))
    _check_shape(f"{name}.radius", bc.radius, (n_bc,))
    if len(bc.kind) != n_bc:
        raise ValueError(f"{name}.kind and {name}.ids differ in length")


def _write_landmarks(path: Path, lm: Landmarks) -> None:
    header = ["id", "x", "y"]
    columns = [_ints(lm.ids), _fmt(lm.xyz[:, 0]), _fmt(lm.xyz[:, 1])]
    if np.isfinite(lm.xyz[:, 2]).any():
        header.append("z")
        columns.append(_fmt(lm.xyz[:, 2]))
    if lm.appearance is not None:
        header.append("appearance")
        columns.append(_ints(lm.appearance))
    _write_csv(path, header, columns)


def _write_beacons(path: Path, bc: Beacons) -> None:
    _write_csv(
        path,
        ["id", "x", "y", "radius", "kind"],
        [list(bc.ids), _fmt(bc.xy[:, 0]), _fmt(bc.xy[:, 1]), _fmt(bc.radius), list(bc.kind)],
    )


def write_scenario(directory: str | Path, scenario: Scenario) -> None:
    """Write ``scenario`` into ``directory`` (created if missing) in the format above.

    Floats are written with repr precision, so :func:`read_scenario` returns identical
    arrays. beacons.csv and beacon_detections.csv are always written (header only if empty);
    the ``z`` and ``rssi`` columns only if some value is finite (NaN is an empty cell), the
    ``appearance`` column only if ``landmarks.appearance`` is set.
    groundtruth.csv, map_landmarks.csv and map_beacons.csv are written only if present, and a
    stale one is removed otherwise. The sensor's optional ``sigma_range_per_m`` is written
    only when it is not 0.
    Raises ValueError if arrays have inconsistent shapes or ``meta`` repeats a core key.
    """
    root = Path(directory)
    n = scenario.n_steps
    lm, bc, obs, det = (
        scenario.landmarks,
        scenario.beacons,
        scenario.observations,
        scenario.detections,
    )
    n_obs, n_det = len(obs.step), len(det.step)
    _check_shape("odometry", scenario.odometry, (n, 3))
    _check_landmarks("landmarks", lm)
    _check_beacons("beacons", bc)
    if scenario.map_landmarks is not None:
        _check_landmarks("map_landmarks", scenario.map_landmarks)
    if scenario.map_beacons is not None:
        _check_beacons("map_beacons", scenario.map_beacons)
    for name in ("landmark_id", "range", "bearing"):
        _check_shape(f"observations.{name}", getattr(obs, name), (n_obs,))
    _check_shape("detections.rssi", det.rssi, (n_det,))
    if len(det.beacon_id) != n_det:
        raise ValueError("detections.beacon_id and detections.step differ in length")
    gt = scenario.groundtruth
    if gt is not None:
        _check_shape("groundtruth.t", gt.t, (n,))
        _check_shape("groundtruth.poses", gt.poses, (n, 3))
    if (scenario.laser is None) != (scenario.scans is None):
        raise ValueError("laser and scans go together (both set or both None)")
    if scenario.scans is not None and scenario.laser is not None:
        sc = scenario.scans
        if sc.ranges.ndim != 2 or sc.ranges.shape != (len(sc.step), scenario.laser.n_beams):
            raise ValueError(f"scans.ranges has shape {sc.ranges.shape}, expected (S, n_beams)")
        if (
            np.unique(sc.step).shape[0] != len(sc.step)
            or not ((sc.step >= 0) & (sc.step < n)).all()
        ):
            raise ValueError("scans.step must be distinct steps in [0, n_steps)")
    clash = sorted(set(scenario.meta) & set(_PARSED_KEYS))
    if clash:
        raise ValueError(f"meta must not contain the core keys {clash}")

    root.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {
        "dt": float(scenario.dt),
        "n_steps": int(n),
        "room": [float(v) for v in scenario.room],
        "sensor": _sensor_doc(scenario.sensor),
        "odometry": {key: float(getattr(scenario.odometry_noise, key)) for key in _ODOMETRY_KEYS},
    }
    doc.update(scenario.meta)
    if scenario.laser is not None:
        las = scenario.laser
        doc["laser"] = {
            **{key: float(getattr(las, key)) for key in _LASER_KEYS},
            "n_beams": int(las.n_beams),
            "sensor_pose": [float(v) for v in las.sensor_pose],
        }
    if scenario.grid is not None:
        doc["grid"] = GRID_YAML
        write_grid_file(root / GRID_YAML, scenario.grid)
    (root / SCENARIO_JSON).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")

    _write_landmarks(root / LANDMARKS_CSV, lm)
    _write_beacons(root / BEACONS_CSV, bc)
    if scenario.map_landmarks is None:
        (root / MAP_LANDMARKS_CSV).unlink(missing_ok=True)
    else:
        _write_landmarks(root / MAP_LANDMARKS_CSV, scenario.map_landmarks)
    if scenario.map_beacons is None:
        (root / MAP_BEACONS_CSV).unlink(missing_ok=True)
    else:
        _write_beacons(root / MAP_BEACONS_CSV, scenario.map_beacons)

    odo = scenario.odometry
    _write_csv(
        root / ODOMETRY_CSV,
        ["step", "dx", "dy", "dtheta"],
        [[str(k) for k in range(n)], _fmt(odo[:, 0]), _fmt(odo[:, 1]), _fmt(odo[:, 2])],
    )

    if gt is not None:
        _write_csv(
            root / GROUNDTRUTH_CSV,
            ["step", "t", "x", "y", "theta"],
            [
                [str(k) for k in range(n)],
                _fmt(gt.t),
                _fmt(gt.poses[:, 0]),
                _fmt(gt.poses[:, 1]),
                _fmt(gt.poses[:, 2]),
            ],
        )
    else:
        (root / GROUNDTRUTH_CSV).unlink(missing_ok=True)

    _write_csv(
        root / OBSERVATIONS_CSV,
        ["step", "landmark_id", "range", "bearing"],
        [_ints(obs.step), _ints(obs.landmark_id), _fmt(obs.range), _fmt(obs.bearing)],
    )

    det_header = ["step", "beacon_id"]
    det_columns = [_ints(det.step), list(det.beacon_id)]
    if np.isfinite(det.rssi).any():
        det_header.append("rssi")
        det_columns.append(_fmt(det.rssi))
    _write_csv(root / DETECTIONS_CSV, det_header, det_columns)

    if scenario.scans is None:
        (root / SCANS_CSV).unlink(missing_ok=True)
    else:
        _write_csv(
            root / SCANS_CSV,
            ["step", "ranges"],
            [
                _ints(scenario.scans.step),
                [" ".join(_fmt32(r)) for r in scenario.scans.ranges],
            ],
        )


def _fmt32(values: NDArray[np.float32]) -> list[str]:
    """float32 ranges as the shortest strings that read back as the same float32."""
    return [np.format_float_positional(x, unique=True, trim="-") for x in values]
