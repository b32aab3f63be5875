"""Read CARMEN laser logs (the Intel Research Lab log, Radish/Freiburg ``.log`` and
``.clf`` files), plain or gzipped.

One message a line, whitespace-separated, ``#`` comments. Read here:

- ``PARAM name value ...``: kept as text in :attr:`CarmenLog.params`;
  ``robot_frontlaser_offset`` (m, forward) places the laser on the robot.
- ``FLASER n r1 … rn x y theta odom_x odom_y odom_theta timestamp host logger_timestamp``:
  a front-laser scan of ``n`` ranges (m). The beams are CARMEN's old-style front laser:
  ``angle_min`` −π/2, spaced 1° for 180 or 181 beams, 0.5° for 360 or 361, else spread
  evenly over 180° (first and last beam at ±90°).
- ``ODOM x y theta tv rv accel timestamp host logger_timestamp``: wheel odometry.

Every other message (``NEFF``, ``RLASER``, ``TRUEPOS``, ``ROBOTLASER1``, ...) is counted in
:attr:`CarmenLog.ignored` and otherwise skipped.

Two kinds of log (``kind``):

- ``"corrected"`` (the Intel log as distributed): a FLASER's ``x y theta`` (and its
  ``odom_*``, the same numbers) is the scan-matched pose, kept as :attr:`CarmenLog.reference`.
  The ODOM lines restart at every scan: between scans k and k+1 they are the corrected
  pose ``C_k`` composed with the raw motion since scan k. The raw odometry is rebuilt by
  chaining those motions, ``O_{k+1} = O_k ⊕ (C_k⁻¹ ⊕ ODOM_last)``, with ``ODOM_last`` the
  last ODOM line before scan k+1 (no ODOM line between two scans: no motion); ``O_0`` is
  the last ODOM line before the first scan (raw odometry from the log's start), else
  ``C_0``.
- ``"raw"`` (``.clf``): ``x y theta`` is the odometry pose; the odometry is the ``odom_*``
  fields; there is no reference.
- ``"auto"``: corrected if at least 90% of the scans followed by an ODOM line (before the
  next scan) have that line repeat the scan's pose, token for token (the restart), else raw.

Ranges are kept as recorded; a reading at or beyond :attr:`CarmenLog.range_max` is "no
return" (the Intel log writes 81.83 m).

Bounded: a line at most :data:`MAX_LINE_CHARS` characters, a scan at most
:data:`MAX_BEAMS` beams (and every scan of a log the same count), at most
:data:`MAX_SCANS` scans; numbers finite, poses within :mod:`server.protocol.bounds`' caps,
ranges in ``[0, bounds.MAX_RANGE_M]``. A malformed log raises :class:`CarmenError`, whose
message names the file and the line.
"""

from __future__ import annotations

import gzip
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Literal, cast

import numpy as np
from numpy.typing import NDArray

from . import bounds
from .angles import wrap_scalar
from .types import FloatArray, IntArray

MAX_LINE_CHARS = 65_536
"""A line at most: 4096 ranges of up to 15 characters."""

MAX_BEAMS = 4096
"""Ranges in one scan at most."""

MAX_SCANS = 200_000
"""Scans in one log at most (the Intel log has 910)."""

NO_RETURN_M = 81.0
"""The default :attr:`CarmenLog.range_max`: CARMEN's SICK driver writes a beam without a
return as 81.83 m."""

Kind = Literal["corrected", "raw"]


class CarmenError(ValueError):
    """A malformed CARMEN log: ``"<file> line <n>: <reason>"``."""

    def __init__(self, file: str, reason: str, *, line: int | None = None) -> None:
        self.file = file
        self.line = line
        self.reason = reason
        where = file if line is None else f"{file} line {line}"
        super().__init__(f"{where}: {reason}")


@dataclass(frozen=True, kw_only=True, eq=False)
class CarmenLog:
    """The scans of a CARMEN log (S scans of B beams).

    ``times``: (S,) the FLASER timestamps (s). ``ranges``: (S, B) float32 (m), beam k at
    bearing ``angle_min + k * angle_increment`` in the laser frame. ``poses``: (S, 3) the
    FLASER ``x y theta``. ``odometry``: (S, 3) raw odometry at each scan (rebuilt from the
    ODOM lines for a corrected log, the ``odom_*`` fields for a raw one). ``reference``:
    (S, 3) the corrected poses, or None for a raw log. ``sensor_pose``: the laser on the
    robot (x, y, theta). ``lines``: (S,) the 1-based line of each scan.
    """

    kind: Kind
    times: FloatArray
    ranges: NDArray[np.float32]
    angle_min: float
    angle_increment: float
    range_max: float
    poses: FloatArray
    odometry: FloatArray
    reference: FloatArray | None
    sensor_pose: tuple[float, float, float]
    lines: IntArray
    params: dict[str, str] = field(default_factory=dict)
    odom_messages: int = 0
    ignored: dict[str, int] = field(default_factory=dict)

    @property
    def n_scans(self) -> int:
        return int(self.ranges.shape[0])

    @property
    def angles(self) -> FloatArray:
        """(B,) the beams' bearings in the laser frame (rad)."""
        n = int(self.ranges.shape[1])
        return self.angle_min + self.angle_increment * np.arange(n, dtype=np.float64)


def beam_geometry(n_beams: int) -> tuple[float, float]:
    """(angle_min, angle_increment) of an old-style CARMEN front laser of ``n_beams``."""
    if n_beams in (180, 181):
        return -math.pi / 2, math.pi / 180
    if n_beams in (360, 361):
        return -math.pi / 2, math.pi / 360
    return -math.pi / 2, (math.pi / (n_beams - 1) if n_beams > 1 else 0.0)


def _compose(a: FloatArray, b: FloatArray) -> FloatArray:
    """SE(2) ``a ⊕ b``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_scalar(a[2] + b[2])]
    )


def _between(a: FloatArray, b: FloatArray) -> FloatArray:
    """SE(2) ``a⁻¹ ⊕ b``: ``b`` in the frame of ``a``."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_scalar(b[2] - a[2])])


def _lines(fh: IO[bytes], file: str) -> Iterator[tuple[int, str]]:
    n = 0
    while True:
        raw = fh.readline(MAX_LINE_CHARS + 2)
        if not raw:
            return
        n += 1
        if len(raw.rstrip(b"\r\n")) > MAX_LINE_CHARS:
            raise CarmenError(file, f"longer than {MAX_LINE_CHARS} characters", line=n)
        try:
            yield n, raw.decode("ascii")
        except UnicodeDecodeError:
            raise CarmenError(file, "not ASCII text", line=n) from None


def _open(path: Path) -> IO[bytes]:
    with path.open("rb") as probe:
        magic = probe.read(2)
    if magic == b"\x1f\x8b":
        return cast(IO[bytes], gzip.open(path, "rb"))
    return path.open("rb")


def read_carmen(
    path: str | Path,
    *,
    kind: Literal["auto", "corrected", "raw"] = "auto",
    range_max: float = NO_RETURN_M,
) -> CarmenLog:
    """Read a CARMEN log (see the module docstring).

    Args:
        path: The log, plain text or gzipped (told apart by its first bytes).
        kind: ``"corrected"``, ``"raw"`` or ``"auto"`` (decided from the ODOM restarts).
        range_max: Readings at or beyond this (m) are "no return".

    Raises:
        CarmenError: a malformed log, naming the line; or a log without a scan.
        OSError: a file that cannot be read (gzip errors included).
    """
    p = Path(path)
    file = str(p)
    if kind not in ("auto", "corrected", "raw"):
        raise ValueError(f"kind must be 'auto', 'corrected' or 'raw', got {kind!r}")
    range_max = bounds.check_positive("range_max", range_max)
    params: dict[str, str] = {}
    ignored: Counter[str] = Counter()
    times: list[float] = []
    ranges: list[NDArray[np.float32]] = []
    poses: list[tuple[float, float, float]] = []
    odoms: list[tuple[float, float, float]] = []
    pose_tokens: list[tuple[str, str, str]] = []
    lines: list[int] = []
    # Per scan k: the last ODOM line after it and before scan k+1, its tokens, and whether
    # the first ODOM line after it repeats its pose.
    last_odom_after: list[tuple[float, float, float] | None] = []
    restarts = 0
    followed = 0
    odom_before_first: tuple[float, float, float] | None = None
    first_after: bool = False
    n_odom = 0
    n_beams: int | None = None
    with _open(p) as fh:
        for n, text in _lines(fh, file):
            tokens = text.split()
            if not tokens or tokens[0].startswith("#"):
                continue
            tag = tokens[0]
            if tag == "PARAM":
                if len(tokens) < 3:
                    raise CarmenError(file, "PARAM needs a name and a value", line=n)
                params[tokens[1]] = tokens[2]
            elif tag == "ODOM":
                if len(tokens) < 8:
                    raise CarmenError(file, f"ODOM needs 7 numbers, got {len(tokens) - 1}", line=n)
                pose = _pose(tokens[1:4], file, n, "ODOM")
                _number(tokens[7], file, n, "ODOM timestamp")
                n_odom += 1
                if not lines:
                    odom_before_first = pose
                else:
                    if first_after:
                        first_after = False
                        followed += 1
                        restarts += tuple(tokens[1:4]) == pose_tokens[-1]
                    last_odom_after[-1] = pose
            elif tag == "FLASER":
                if len(lines) >= MAX_SCANS:
                    raise CarmenError(file, f"more than {MAX_SCANS} scans", line=n)
                count = _count(tokens, file, n)
                if n_beams is None:
                    n_beams = count
                elif count != n_beams:
                    raise CarmenError(
                        file, f"FLASER has {count} ranges, the log's first scan {n_beams}", line=n
                    )
                if len(tokens) < 2 + count + 7:
                    raise CarmenError(
                        file,
                        f"FLASER with {count} ranges needs {count + 7} numbers after the count, "
                        f"got {len(tokens) - 2}",
                        line=n,
                    )
                r = _ranges(tokens[2 : 2 + count], file, n)
                rest = tokens[2 + count :]
                poses.append(_pose(rest[0:3], file, n, "FLASER pose"))
                odoms.append(_pose(rest[3:6], file, n, "FLASER odometry"))
                times.append(_number(rest[6], file, n, "FLASER timestamp"))
                pose_tokens.append((rest[0], rest[1], rest[2]))
                ranges.append(r)
                lines.append(n)
                last_odom_after.append(None)
                first_after = True
            else:
                ignored[tag] += 1
    if not lines:
        raise CarmenError(file, "no FLASER scan in the log")
    assert n_beams is not None
    if kind == "auto":
        kind = "corrected" if followed and restarts >= 0.9 * followed else "raw"
    flaser = np.array(poses, dtype=np.float64)
    if kind == "corrected":
        odometry = np.zeros_like(flaser)
        odometry[0] = flaser[0] if odom_before_first is None else odom_before_first
        for k in range(1, flaser.shape[0]):
            after = last_odom_after[k - 1]
            step = np.zeros(3) if after is None else _between(flaser[k - 1], np.array(after))
            odometry[k] = _compose(odometry[k - 1], step)
        reference: FloatArray | None = flaser.copy()
    else:
        odometry = np.array(odoms, dtype=np.float64)
        reference = None
    offset = 0.0
    if "robot_frontlaser_offset" in params:
        offset = _number(params["robot_frontlaser_offset"], file, None, "robot_frontlaser_offset")
        offset = bounds.check_range("robot_frontlaser_offset", offset, -10.0, 10.0, "m")
    angle_min, angle_increment = beam_geometry(n_beams)
    return CarmenLog(
        kind=kind,
        times=np.array(times, dtype=np.float64),
        ranges=np.stack(ranges),
        angle_min=angle_min,
        angle_increment=angle_increment,
        range_max=range_max,
        poses=flaser,
        odometry=odometry,
        reference=reference,
        sensor_pose=(offset, 0.0, 0.0),
        lines=np.array(lines, dtype=np.int64),
        params=params,
        odom_messages=n_odom,
        ignored=dict(ignored),
    )


def _number(token: str, file: str, n: int | None, what: str) -> float:
    try:
        out = float(token)
    except ValueError:
        raise CarmenError(file, f"{what}: not a number: {token[:30]!r}", line=n) from None
    if not math.isfinite(out):
        raise CarmenError(file, f"{what}: must be finite, got {token[:30]!r}", line=n)
    return out


def _pose(tokens: list[str], file: str, n: int, what: str) -> tuple[float, float, float]:
    values = [_number(t, file, n, what) for t in tokens]
    try:
        return bounds.check_pose(what, values)
    except bounds.BoundsError as err:
        raise CarmenError(file, str(err), line=n) from None


def _count(tokens: list[str], file: str, n: int) -> int:
    if len(tokens) < 2 or not tokens[1].isdigit():
        raise CarmenError(file, "FLASER needs a beam count", line=n)
    count = int(tokens[1])
    if not 1 <= count <= MAX_BEAMS:
        raise CarmenError(file, f"FLASER beam count must be 1..{MAX_BEAMS}, got {count}", line=n)
    return count


def _ranges(tokens: list[str], file: str, n: int) -> NDArray[np.float32]:
    try:
        r = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise CarmenError(file, "FLASER ranges must be numbers", line=n) from None
    bad = ~(np.isfinite(r) & (r >= 0.0) & (r <= bounds.MAX_RANGE_M))
    if bad.any():
        k = int(np.argmax(bad))
        raise CarmenError(
            file,
            f"FLASER range {k} must be finite and in [0, {bounds.MAX_RANGE_M:g}] m, "
            f"got {tokens[k][:30]!r}",
            line=n,
        )
    return r.astype(np.float32)
