"""The limits every input is held to, from physics and from the storage, in one place.

The REST schemas (``server.api.schemas``), the store records (``server.store.base``), the
service's control calls (relocalize, beacons) and the bus decoder (``messages``) all take
their limits from here, so one value cannot be accepted by one door and refused by another.
The decoder knows no map: it applies the global caps only; the service adds the checks
against a map's declared room.

Units: metres, radians, dBm, dB; world frame. Each ``check_*`` function returns the value
(normalized: ``float``, ``int``, tuples) or raises :class:`BoundsError`, whose text is
``"<field path>: <reason>"``, e.g. ``beacon.radius: must be <= 100 m, got 1e+299``.

Standard library only (this package depends on nothing but the stdlib and the encoder).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from numbers import Integral, Real

from .types import Room

# ----------------------------------------------------------------------------- limits

MAX_COORDINATE_M = 10_000.0
"""|x|, |y|, |z| of anything placed in a world frame (m): a 20 km square holds any
building; beyond it a value is a unit or sign mistake, and squares of it would lose the
centimetres a filter needs."""

MAX_RANGE_M = 3.0 * MAX_COORDINATE_M
"""A measured range (m): more than the diagonal of the capped world (2√2 × the cap)."""

MAX_ANGLE_RAD = 1000.0
"""|angle| (rad) of a heading or bearing on the bus: angles need not be wrapped, but past
this (160 turns) a value is not an angle and wrapping it loses precision."""

MAX_BEACON_RADIUS_M = 100.0
"""A beacon's scope radius (m): 0 < r ≤ this. IR discs are metres wide; radio beacons
rated for 100 m indoors are at the edge of what an RSSI model can use."""

MAX_REGION_RADIUS_M = MAX_COORDINATE_M
"""A relocalize circle's radius (m): 0 < r ≤ this."""

TX_POWER_DBM = (-100.0, 30.0)
"""RSSI at 1 m (dBm): from below any receiver's sensitivity to the 1 W regulatory cap."""

PATH_LOSS_EXPONENT = (1.0, 6.0)
"""Log-distance path-loss exponent: 2 in free space, up to ~6 through walls; < 1 is
not a propagation law (power would not fall with distance)."""

SIGMA_DB = (0.1, 20.0)
"""RSSI noise standard deviation (dB): below 0.1 dB no radio measures; above 20 dB a
reading says nothing about distance."""

RSSI_DBM = (-200.0, 50.0)
"""A reported RSSI (dBm) on the bus; NaN means 'not measured'."""

MAX_ROS2_NAMESPACE_CHARS = 256
"""A ROS 2 robot namespace as given (settings, REST): its robot id has at most 64
characters, so a longer one can only be padding or a mistake."""

MAX_VARIANCE_M2 = MAX_COORDINATE_M**2
"""A position variance (m²): a standard deviation up to the coordinate cap."""

MAX_HEADING_VARIANCE_RAD2 = (2.0 * math.pi) ** 2
"""A heading variance (rad²): a standard deviation of one full turn (uniform headings
have π²/3)."""

COV_SYMMETRY_TOLERANCE = 1e-9
"""|c_ij − c_ji| allowed, relative to max(1, the largest |diagonal| entry)."""

INT64_MAX = 2**63 - 1
"""Integers are stored as SQLite's signed 64-bit INTEGER: 0 ≤ n ≤ this."""

MAX_PARTICLES = 1_000_000
"""Particles per robot at most (the ``particles`` setting's cap; a pose report's count)."""

MAX_NAME_CHARS = 200
"""A map's display name."""

MAX_SOURCE_CHARS = 1000
"""A map's ``source`` (a scenario directory or a run description)."""

MAX_FRAME_CHARS = 64
"""A frame name (``"world"``)."""

DESCRIPTOR_SIZES = (128, 512)
"""Bytes of a stored landmark descriptor: a SIFT descriptor's 128 components as uint8
(as the bus carries them) or as little-endian float32 (as ``map build`` writes them)."""

MAX_DESCRIPTOR_BASE64_CHARS = 4 * ((max(DESCRIPTOR_SIZES) + 2) // 3)
"""Base64 text of the longest descriptor (what the REST API carries)."""

ROOM_MARGIN_M = 10.0
"""How far (m) beyond a map's declared room a beacon may stand and a relocalize region
may reach: beacons are mounted on and beyond walls, rooms are drawn roughly."""

MAX_POLYGON_POINTS = 1000
"""Vertices of a relocalize polygon."""

MAX_SCAN_BEAMS = 4096
"""Beams in one laser scan at most: a 0.1 deg scanner over a full turn has 3600."""

MAX_SCAN_RANGE_M = 1000.0
"""A laser scan's ``range_max`` (m): indoor scanners reach 10-100 m, long-range outdoor
ones a few hundred; past this a value is a unit mistake (mm for m)."""

MAX_SENSOR_OFFSET_M = 10.0
"""|x|, |y| (m) of a sensor's mount on the robot: further out it is not on the robot."""

MAX_SCAN_ANGLE_RAD = 2.0 * math.pi
"""|angle_min| and |sensor theta| (rad) of a laser scan: a direction, one turn either way."""

SCAN_SPAN_TOLERANCE_RAD = 1e-5
"""A scan's span |angle_increment| × (beams − 1) may exceed 2π by this much: a full-turn
increment computed in float32 (as ROS's ``LaserScan`` carries it) rounds up by ~4e-7."""


# ----------------------------------------------------------------------------- errors


class BoundsError(ValueError):
    """A value outside its limits. ``field`` is the path (``beacon.radius``,
    ``polygon[2][0]``) and ``reason`` why; ``str()`` is ``"<field>: <reason>"``."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


# ----------------------------------------------------------------------------- scalars


def check_real(field: str, value: object) -> float:
    """A finite real number (not a bool), as ``float``."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise BoundsError(field, f"must be a real number, got {type(value).__name__}")
    try:
        out = float(value)
    except OverflowError:  # an int too large for a float
        raise BoundsError(field, f"must be finite, got {value!r:.40}") from None
    if not math.isfinite(out):
        raise BoundsError(field, f"must be finite, got {out!r}")
    return out


def check_range(field: str, value: object, lo: float, hi: float, unit: str = "") -> float:
    """A finite real in ``[lo, hi]``."""
    out = check_real(field, value)
    u = f" {unit}" if unit else ""
    if out < lo:
        raise BoundsError(field, f"must be >= {lo:g}{u}, got {out:g}")
    if out > hi:
        raise BoundsError(field, f"must be <= {hi:g}{u}, got {out:g}")
    return out


def check_coordinate(field: str, value: object) -> float:
    """A position component (m): finite, ``|v| ≤`` :data:`MAX_COORDINATE_M`."""
    return check_range(field, value, -MAX_COORDINATE_M, MAX_COORDINATE_M, "m")


def check_angle(field: str, value: object) -> float:
    """An angle (rad): finite, ``|a| ≤`` :data:`MAX_ANGLE_RAD`."""
    return check_range(field, value, -MAX_ANGLE_RAD, MAX_ANGLE_RAD, "rad")


def check_radius(field: str, value: object, hi: float = MAX_BEACON_RADIUS_M) -> float:
    """A radius (m): finite, ``0 < r ≤ hi``."""
    out = check_positive(field, value)
    if out > hi:
        raise BoundsError(field, f"must be <= {hi:g} m, got {out:g}")
    return out


def check_positive(field: str, value: object) -> float:
    """A finite real > 0."""
    out = check_real(field, value)
    if out <= 0.0:
        raise BoundsError(field, f"must be > 0, got {out!r}")
    return out


def check_int(field: str, value: object, lo: int = 0, hi: int = INT64_MAX) -> int:
    """An integer (not a bool) in ``[lo, hi]`` (default: what SQLite stores, ≥ 0)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise BoundsError(field, f"must be an integer, got {type(value).__name__}")
    out = int(value)
    if not lo <= out <= hi:
        raise BoundsError(field, f"must be in [{lo}, {_int_text(hi)}], got {out}")
    return out


def _int_text(n: int) -> str:
    return "2**63-1" if n == INT64_MAX else str(n)


def check_text(field: str, value: object, max_chars: int, *, nonempty: bool = False) -> str:
    """A string of at most ``max_chars`` characters that every store can hold
    (:func:`check_storable`)."""
    if not isinstance(value, str):
        raise BoundsError(field, f"must be a string, got {type(value).__name__}")
    if nonempty and not value:
        raise BoundsError(field, "must not be empty")
    if len(value) > max_chars:
        raise BoundsError(field, f"must be at most {max_chars} characters, got {len(value)}")
    return check_storable(field, value)


_UNSTORABLE = re.compile("[\x00\ud800-\udfff]")


def check_storable(field: str, value: str) -> str:
    """``value`` unless it holds a character that a store cannot hold: NUL (PostgreSQL's
    text refuses it; SQLite would keep it, so the two backends would disagree) or a lone
    surrogate (U+D800..U+DFFF: not UTF-8). Any other Unicode is fine."""
    bad = _UNSTORABLE.search(value)
    if bad is not None:
        what = "NUL" if bad.group() == "\x00" else f"a lone surrogate U+{ord(bad.group()):04X}"
        raise BoundsError(field, f"cannot be stored: {what} at index {bad.start()}")
    return value


# ----------------------------------------------------------------------------- radio


def check_tx_power(field: str, value: object) -> float:
    """RSSI at 1 m (dBm) in :data:`TX_POWER_DBM`."""
    return check_range(field, value, *TX_POWER_DBM, "dBm")


def check_path_loss_exponent(field: str, value: object) -> float:
    """Path-loss exponent in :data:`PATH_LOSS_EXPONENT`."""
    return check_range(field, check_positive(field, value), *PATH_LOSS_EXPONENT)


def check_sigma_db(field: str, value: object) -> float:
    """RSSI noise (dB) in :data:`SIGMA_DB`."""
    return check_range(field, check_positive(field, value), *SIGMA_DB, "dB")


# ----------------------------------------------------------------------------- bytes


def check_descriptor(field: str, value: object) -> bytes:
    """Descriptor bytes of a length in :data:`DESCRIPTOR_SIZES`."""
    if not isinstance(value, bytes | bytearray | memoryview):
        raise BoundsError(field, f"must be bytes, got {type(value).__name__}")
    out = bytes(value)
    if len(out) not in DESCRIPTOR_SIZES:
        sizes = " or ".join(str(n) for n in DESCRIPTOR_SIZES)
        raise BoundsError(
            field, f"must be {sizes} bytes (a SIFT descriptor as uint8 or float32), got {len(out)}"
        )
    return out


# ----------------------------------------------------------------------------- shapes


def check_numbers(field: str, value: object, n: int) -> tuple[float, ...]:
    """A length-``n`` sequence (or array, flattened) of finite reals, as a tuple."""
    flat = getattr(value, "flat", None)  # numpy arrays of any shape
    items = list(flat) if flat is not None else value
    if isinstance(items, str | bytes) or not isinstance(items, Sequence):
        raise BoundsError(field, f"must be a sequence of {n} numbers, got {type(value).__name__}")
    if len(items) != n:
        raise BoundsError(field, f"must have {n} numbers, got {len(items)}")
    return tuple(check_real(f"{field}[{k}]", v) for k, v in enumerate(items))


def check_point(field: str, value: object) -> tuple[float, float]:
    """An ``(x, y)`` position (m) within the coordinate cap."""
    x, y = check_numbers(field, value, 2)
    return (check_coordinate(f"{field}[0]", x), check_coordinate(f"{field}[1]", y))


def check_room(field: str, value: object) -> Room:
    """``(xmin, ymin, xmax, ymax)`` (m): finite, within the cap, ``xmin < xmax``,
    ``ymin < ymax`` (a positive area)."""
    xmin, ymin, xmax, ymax = check_numbers(field, value, 4)
    for k, v in enumerate((xmin, ymin, xmax, ymax)):
        check_coordinate(f"{field}[{k}]", v)
    if not xmin < xmax:
        raise BoundsError(field, f"needs xmin < xmax, got xmin={xmin!r}, xmax={xmax!r}")
    if not ymin < ymax:
        raise BoundsError(field, f"needs ymin < ymax, got ymin={ymin!r}, ymax={ymax!r}")
    return (xmin, ymin, xmax, ymax)


def check_cov(field: str, value: object, variance_caps: Sequence[float]) -> tuple[float, ...]:
    """A row-major n×n covariance (n = ``len(variance_caps)``), nested or flat: finite,
    symmetric (:data:`COV_SYMMETRY_TOLERANCE`), positive semi-definite, each variance at
    most its cap. Returned flat, row-major."""
    n = len(variance_caps)
    flat = _flatten_square(field, value, n)
    c = [[flat[i * n + j] for j in range(n)] for i in range(n)]
    for i in range(n):
        if c[i][i] < 0.0:
            raise BoundsError(field, f"variances must be >= 0, got [{i}][{i}] = {c[i][i]!r}")
        if c[i][i] > variance_caps[i]:
            raise BoundsError(
                field, f"variance [{i}][{i}] must be <= {variance_caps[i]:g}, got {c[i][i]:g}"
            )
    scale = max(1.0, *(abs(c[i][i]) for i in range(n)))
    for i in range(n):
        for j in range(i + 1, n):
            if abs(c[i][j] - c[j][i]) > COV_SYMMETRY_TOLERANCE * scale:
                raise BoundsError(
                    field,
                    f"must be symmetric, got [{i}][{j}] = {c[i][j]!r} != [{j}][{i}] = {c[j][i]!r}",
                )
    if not _positive_semidefinite(c):
        raise BoundsError(field, "must be positive semi-definite")
    return flat


def _flatten_square(field: str, value: object, n: int) -> tuple[float, ...]:
    flat = getattr(value, "flat", None)
    items = list(flat) if flat is not None else value
    if isinstance(items, str | bytes) or not isinstance(items, Sequence):
        raise BoundsError(field, f"must be a {n}×{n} matrix, got {type(value).__name__}")
    if len(items) == n and all(
        isinstance(r, Sequence) and not isinstance(r, str | bytes) for r in items
    ):
        if any(len(r) != n for r in items):
            raise BoundsError(field, f"must be a {n}×{n} matrix")
        return tuple(
            check_real(f"{field}[{i}][{j}]", v)
            for i, row in enumerate(items)
            for j, v in enumerate(row)
        )
    if len(items) != n * n:
        raise BoundsError(field, f"must have {n * n} numbers, got {len(items)}")
    return tuple(check_real(f"{field}[{k}]", v) for k, v in enumerate(items))


def _positive_semidefinite(c: list[list[float]]) -> bool:
    """Every principal minor ≥ −ε (Sylvester's criterion for semi-definiteness needs all
    of them, not just the leading ones), for n ≤ 3."""
    n = len(c)
    scale = max(1.0, *(abs(c[i][i]) for i in range(n)))
    eps = 1e-9
    for i in range(n):
        for j in range(i + 1, n):
            if c[i][i] * c[j][j] - c[i][j] * c[j][i] < -eps * scale * scale:
                return False
    if n == 3:
        det = (
            c[0][0] * (c[1][1] * c[2][2] - c[1][2] * c[2][1])
            - c[0][1] * (c[1][0] * c[2][2] - c[1][2] * c[2][0])
            + c[0][2] * (c[1][0] * c[2][1] - c[1][1] * c[2][0])
        )
        if not math.isfinite(det) or det < -eps * scale**3:
            return False
    return True


XY_VARIANCE_CAPS = (MAX_VARIANCE_M2, MAX_VARIANCE_M2)
"""Caps of a 2×2 xy covariance (m²)."""

POSE_VARIANCE_CAPS = (MAX_VARIANCE_M2, MAX_VARIANCE_M2, MAX_HEADING_VARIANCE_RAD2)
"""Caps of a 3×3 (x, y, θ) covariance (m², m², rad²)."""


def check_polygon(field: str, value: object) -> tuple[tuple[float, float], ...]:
    """3 to :data:`MAX_POLYGON_POINTS` ``(x, y)`` vertices within the cap, with a positive
    area (the shoelace formula)."""
    if isinstance(value, str | bytes) or not isinstance(value, Sequence):
        raise BoundsError(field, f"must be a list of [x, y] points, got {type(value).__name__}")
    if not 3 <= len(value) <= MAX_POLYGON_POINTS:
        raise BoundsError(field, f"needs 3 to {MAX_POLYGON_POINTS} points, got {len(value)}")
    pts = tuple(check_point(f"{field}[{k}]", p) for k, p in enumerate(value))
    area = 0.5 * abs(
        sum(pts[i][0] * pts[i - 1][1] - pts[i - 1][0] * pts[i][1] for i in range(len(pts)))
    )
    if not area > 1e-9:
        raise BoundsError(field, "has zero area")
    return pts


def check_pose(field: str, value: object) -> tuple[float, float, float]:
    """``(x, y, θ)``: position within the cap, heading within :data:`MAX_ANGLE_RAD`."""
    x, y, theta = check_numbers(field, value, 3)
    return (
        check_coordinate(f"{field}[0]", x),
        check_coordinate(f"{field}[1]", y),
        check_angle(f"{field}[2]", theta),
    )


# ----------------------------------------------------------------------------- rooms


def grown(room: Room, margin: float = ROOM_MARGIN_M) -> Room:
    """``room`` with ``margin`` added on every side."""
    return (room[0] - margin, room[1] - margin, room[2] + margin, room[3] + margin)


def check_in_room(field: str, point: Sequence[float], room: Room) -> None:
    """``point`` (x, y) lies within ``room`` plus :data:`ROOM_MARGIN_M`."""
    lo_x, lo_y, hi_x, hi_y = grown(room)
    x, y = float(point[0]), float(point[1])
    if not (lo_x <= x <= hi_x and lo_y <= y <= hi_y):
        raise BoundsError(
            field,
            f"({x:g}, {y:g}) is outside the map's room {list(room)} "
            f"plus its {ROOM_MARGIN_M:g} m margin",
        )


def check_disc_overlaps_room(
    field: str, center: Sequence[float], radius: float, room: Room
) -> None:
    """The disc reaches into ``room`` plus :data:`ROOM_MARGIN_M`."""
    lo_x, lo_y, hi_x, hi_y = grown(room)
    x, y = float(center[0]), float(center[1])
    gap = math.hypot(max(lo_x - x, 0.0, x - hi_x), max(lo_y - y, 0.0, y - hi_y))
    if gap >= radius:
        raise BoundsError(
            field,
            f"the circle around ({x:g}, {y:g}) of radius {radius:g} m does not overlap "
            f"the map's room {list(room)} (plus its {ROOM_MARGIN_M:g} m margin)",
        )


def check_polygon_overlaps_room(field: str, polygon: Sequence[Sequence[float]], room: Room) -> None:
    """The polygon's bounding box meets ``room`` plus :data:`ROOM_MARGIN_M`."""
    lo_x, lo_y, hi_x, hi_y = grown(room)
    xs = [float(p[0]) for p in polygon]
    ys = [float(p[1]) for p in polygon]
    if max(xs) < lo_x or min(xs) > hi_x or max(ys) < lo_y or min(ys) > hi_y:
        raise BoundsError(
            field,
            f"the polygon spanning x {min(xs):g}..{max(xs):g}, y {min(ys):g}..{max(ys):g} "
            f"does not overlap the map's room {list(room)} (plus its {ROOM_MARGIN_M:g} m margin)",
        )
