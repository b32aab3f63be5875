"""The landmark map file format ``beaconloc.map/1`` (JSON), written by ``beaconloc map build``.

One JSON object, UTF-8, world frame, metres::

    {
      "format": "beaconloc.map/1",
      "id": "lab-1",                       # [A-Za-z0-9_-]{1,64}: the map id on import
      "name": "lab, first floor",
      "frame": "world",                    # the only frame supported
      "room": [xmin, ymin, xmax, ymax],    # or null
      "source": "runs/r1",                 # the scenario directory or a run description
      "created_by": "beaconloc map build",
      "landmarks": [
        {"id": 0, "x": 3.1, "y": 1.2, "z": null, "cov": [[sxx, sxy], [sxy, syy]],
         "observations": 42},
        ...
      ]
    }

Per landmark: ``id`` a unique integer in [0, 2^62]; ``x``, ``y`` finite and within ±10 km
(``server.protocol.bounds``, as everywhere); ``z`` the same or null; ``cov`` the 2 × 2 xy
covariance (m², symmetric, positive semi-definite, variances ≤ (10 km)²) or null;
``observations`` the number of sightings, in [0, 2^63 - 1]; ``descriptor`` (optional) the
base64 of the landmark's descriptor bytes (uint8 descriptors as they are, float descriptors
as little-endian float32; a SIFT descriptor is 128 uint8 or 512 float32 bytes, the only
lengths taken), or null. ``name`` is at most 200 characters, ``source`` at most 1000. The
writer leaves ``descriptor`` out when it is null. A map file is exactly what
``POST /api/v1/maps/import`` accepts, descriptors included, so a visual map built offline
can be served live. Unknown top-level keys are ignored; unknown landmark keys are errors
(as in the REST API), which catches misspelt fields.

:func:`read_map_file` raises :class:`MapFileError` naming the file, the JSON line (syntax
errors) or the field (e.g. ``landmarks[3].cov``) and the reason.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from . import bounds
from .types import FloatArray, IntArray

FORMAT = "beaconloc.map/1"
CREATED_BY = "beaconloc map build"
MAX_LANDMARKS = 100_000
"""The REST API's limit on landmarks per map."""
MAX_LANDMARK_ID = 2**62
_ID_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_LANDMARK_KEYS = {"id", "x", "y", "z", "cov", "observations", "descriptor"}
_COV_TOLERANCE = 1e-9


class LocatedFileError(ValueError):
    """A malformed file, located: ``str(err)`` reads ``"<file>[ line <n>][: <field>]:
    <reason>"``. The base of the map files' and the grid files' errors (neither is the
    other's: a caller catches the one it reads)."""

    def __init__(
        self, file: str, reason: str, *, field: str | None = None, line: int | None = None
    ) -> None:
        self.file = file
        self.field = field
        self.line = line
        self.reason = reason
        where = file if line is None else f"{file} line {line}"
        if field is not None:
            where = f"{where}: {field}"
        super().__init__(f"{where}: {reason}")


class MapFileError(LocatedFileError):
    """A malformed map file (:class:`LocatedFileError`)."""


Cov2 = tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True, kw_only=True)
class MapLandmark:
    """One landmark, world frame. ``cov`` is the 2 × 2 xy covariance (m²) or None."""

    id: int
    x: float
    y: float
    z: float | None = None
    cov: Cov2 | None = None
    observations: int = 0
    descriptor: bytes | None = None


@dataclass(frozen=True, kw_only=True)
class MapFile:
    """A whole map file in memory (see the module docstring for the fields)."""

    id: str
    landmarks: tuple[MapLandmark, ...]
    name: str = ""
    frame: str = "world"
    room: tuple[float, float, float, float] | None = None
    source: str = ""
    created_by: str = CREATED_BY
    format: str = FORMAT
    extra: dict[str, Any] = field(default_factory=dict, compare=False)
    """Unknown top-level keys found on reading (kept, never written)."""

    @classmethod
    def from_arrays(
        cls,
        *,
        id: str,
        ids: ArrayLike,
        xy: ArrayLike,
        cov: ArrayLike | None = None,
        observations: ArrayLike | None = None,
        z: ArrayLike | None = None,
        descriptors: Sequence[bytes | None] | None = None,
        name: str = "",
        room: Sequence[float] | None = None,
        source: str = "",
    ) -> MapFile:
        """Build from arrays: ``ids`` (L,), ``xy`` (L, 2), ``cov`` (L, 2, 2), ``observations``
        (L,), ``z`` (L,) with NaN for unknown, ``descriptors`` L entries."""
        ii = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = ii.shape[0]
        pts = np.asarray(xy, dtype=np.float64).reshape(n, 2)
        cc = None if cov is None else np.asarray(cov, dtype=np.float64).reshape(n, 2, 2)
        oo = np.zeros(n, np.int64) if observations is None else np.asarray(observations)
        zz = np.full(n, np.nan) if z is None else np.asarray(z, dtype=np.float64).reshape(n)
        dd = [None] * n if descriptors is None else list(descriptors)
        if len(dd) != n or oo.shape != (n,):
            raise ValueError("observations and descriptors must have one entry per landmark")
        landmarks = tuple(
            MapLandmark(
                id=int(ii[k]),
                x=float(pts[k, 0]),
                y=float(pts[k, 1]),
                z=None if math.isnan(zz[k]) else float(zz[k]),
                cov=None
                if cc is None
                else (
                    (float(cc[k, 0, 0]), float(cc[k, 0, 1])),
                    (float(cc[k, 1, 0]), float(cc[k, 1, 1])),
                ),
                observations=int(oo[k]),
                descriptor=dd[k],
            )
            for k in range(n)
        )
        return cls(
            id=id,
            name=name,
            room=None
            if room is None
            else (float(room[0]), float(room[1]), float(room[2]), float(room[3])),
            source=source,
            landmarks=landmarks,
        )

    def arrays(self) -> tuple[IntArray, FloatArray, FloatArray]:
        """``(ids (L,) int64, xy (L, 2), cov (L, 2, 2))``; a missing cov is NaN."""
        n = len(self.landmarks)
        ids = np.array([lm.id for lm in self.landmarks], dtype=np.int64)
        xy = np.array([(lm.x, lm.y) for lm in self.landmarks], dtype=np.float64).reshape(n, 2)
        cov = np.full((n, 2, 2), np.nan)
        for k, lm in enumerate(self.landmarks):
            if lm.cov is not None:
                cov[k] = lm.cov
        return ids, xy, cov


# --------------------------------------------------------------------------- validation


class _Checker:
    def __init__(self, file: str) -> None:
        self.file = file

    def fail(self, field: str | None, reason: str) -> MapFileError:
        return MapFileError(self.file, reason, field=field)

    def number(self, value: object, field: str) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(field, f"must be a number, got {_kind(value)}")
        if not math.isfinite(value):
            raise self.fail(field, f"must be finite, got {value!r}")
        return float(value)

    def coordinate(self, value: object, field: str) -> float:
        """A number within the coordinate cap of ``bounds`` (what the REST import takes)."""
        out = self.number(value, field)
        if abs(out) > bounds.MAX_COORDINATE_M:
            raise self.fail(field, f"must be within ±{bounds.MAX_COORDINATE_M:g} m, got {out:g}")
        return out

    def string(self, value: object, field: str, max_chars: int | None = None) -> str:
        if not isinstance(value, str):
            raise self.fail(field, f"must be a string, got {_kind(value)}")
        if max_chars is not None and len(value) > max_chars:
            raise self.fail(field, f"must be at most {max_chars} characters, got {len(value)}")
        return value

    def integer(self, value: object, field: str, lo: int, hi: int | None = None) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise self.fail(field, f"must be an integer, got {_kind(value)} {value!r}")
        if value < lo or (hi is not None and value > hi):
            bound = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
            raise self.fail(field, f"must be {bound}, got {value}")
        if value > bounds.INT64_MAX:  # what SQLite stores
            raise self.fail(field, f"must be <= 2**63-1, got {value}")
        return int(value)


def _kind(value: object) -> str:
    return {
        type(None): "null",
        bool: "a boolean",
        str: "a string",
        list: "a list",
        dict: "an object",
    }.get(type(value), type(value).__name__)


def _check_cov(c: _Checker, value: object, field: str) -> Cov2 | None:
    if value is None:
        return None
    if not (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(row, list) and len(row) == 2 for row in value)
    ):
        raise c.fail(field, "must be a 2×2 matrix [[sxx, sxy], [sxy, syy]]")
    m = [[c.number(value[i][j], f"{field}[{i}][{j}]") for j in range(2)] for i in range(2)]
    if max(m[0][0], m[1][1]) > bounds.MAX_VARIANCE_M2:
        raise c.fail(field, f"variances must be <= {bounds.MAX_VARIANCE_M2:g} m²")
    scale = max(abs(m[0][0]), abs(m[1][1]), 1e-300)
    if abs(m[0][1] - m[1][0]) > _COV_TOLERANCE * scale:
        raise c.fail(field, f"must be symmetric, got sxy={m[0][1]!r} and syx={m[1][0]!r}")
    if m[0][0] < 0 or m[1][1] < 0 or m[0][0] * m[1][1] - m[0][1] ** 2 < -_COV_TOLERANCE * scale**2:
        raise c.fail(field, "must be positive semi-definite")
    return ((m[0][0], m[0][1]), (m[1][0], m[1][1]))


def _check_landmark(c: _Checker, value: object, k: int) -> MapLandmark:
    where = f"landmarks[{k}]"
    if not isinstance(value, dict):
        raise c.fail(where, f"must be an object, got {_kind(value)}")
    unknown = sorted(set(value) - _LANDMARK_KEYS)
    if unknown:
        raise c.fail(
            where, f"unknown field {unknown[0]!r} (allowed: {', '.join(sorted(_LANDMARK_KEYS))})"
        )
    for key in ("id", "x", "y"):
        if key not in value:
            raise c.fail(where, f"missing field {key!r}")
    z = value.get("z")
    descriptor = value.get("descriptor")
    raw: bytes | None = None
    if descriptor is not None:
        text = c.string(descriptor, f"{where}.descriptor")
        try:
            raw = base64.b64decode(text.encode("ascii"), validate=True)
        except (binascii.Error, UnicodeEncodeError):
            raise c.fail(f"{where}.descriptor", "is not valid base64") from None
        if len(raw) not in bounds.DESCRIPTOR_SIZES:
            raise c.fail(
                f"{where}.descriptor",
                f"must be 128 or 512 bytes (a SIFT descriptor as uint8 or float32), got {len(raw)}",
            )
    return MapLandmark(
        id=c.integer(value["id"], f"{where}.id", 0, MAX_LANDMARK_ID),
        x=c.coordinate(value["x"], f"{where}.x"),
        y=c.coordinate(value["y"], f"{where}.y"),
        z=None if z is None else c.coordinate(z, f"{where}.z"),
        cov=_check_cov(c, value.get("cov"), f"{where}.cov"),
        observations=c.integer(value.get("observations", 0), f"{where}.observations", 0),
        descriptor=raw,
    )


def map_from_json(doc: object, *, file: str = "<map>") -> MapFile:
    """Validate a parsed ``beaconloc.map/1`` document; :class:`MapFileError` if malformed."""
    c = _Checker(file)
    if not isinstance(doc, dict):
        raise c.fail(None, f"the top level must be a JSON object, got {_kind(doc)}")
    if "format" not in doc:
        raise c.fail("format", f"missing (expected {FORMAT!r})")
    if doc["format"] != FORMAT:
        raise c.fail("format", f"{doc['format']!r} is not {FORMAT!r}")
    if "id" not in doc:
        raise c.fail("id", "missing")
    map_id = c.string(doc["id"], "id")
    if not _ID_RE.fullmatch(map_id):
        raise c.fail("id", f"{map_id!r} must be 1-64 characters of A-Z, a-z, 0-9, '_' or '-'")
    frame = c.string(doc.get("frame", "world"), "frame")
    if frame != "world":
        raise c.fail("frame", f"{frame!r} is not supported (only 'world')")
    room_value = doc.get("room")
    room: tuple[float, float, float, float] | None = None
    if room_value is not None:
        if not isinstance(room_value, list) or len(room_value) != 4:
            raise c.fail("room", "must be null or [xmin, ymin, xmax, ymax]")
        r = [c.coordinate(v, f"room[{i}]") for i, v in enumerate(room_value)]
        if not (r[0] < r[2] and r[1] < r[3]):
            raise c.fail("room", f"needs xmin < xmax and ymin < ymax, got {r}")
        room = (r[0], r[1], r[2], r[3])
    if "landmarks" not in doc:
        raise c.fail("landmarks", "missing")
    lms = doc["landmarks"]
    if not isinstance(lms, list):
        raise c.fail("landmarks", f"must be a list, got {_kind(lms)}")
    if len(lms) > MAX_LANDMARKS:
        raise c.fail("landmarks", f"{len(lms)} landmarks exceed the limit of {MAX_LANDMARKS}")
    landmarks = tuple(_check_landmark(c, v, k) for k, v in enumerate(lms))
    first: dict[int, int] = {}
    for k, lm in enumerate(landmarks):
        if lm.id in first:
            raise c.fail(
                f"landmarks[{k}].id", f"duplicate id {lm.id} (first at landmarks[{first[lm.id]}])"
            )
        first[lm.id] = k
    known = {"format", "id", "name", "frame", "room", "source", "created_by", "landmarks"}
    return MapFile(
        id=map_id,
        name=c.string(doc.get("name", ""), "name", bounds.MAX_NAME_CHARS),
        frame=frame,
        room=room,
        source=c.string(doc.get("source", ""), "source", bounds.MAX_SOURCE_CHARS),
        created_by=c.string(doc.get("created_by", ""), "created_by", bounds.MAX_SOURCE_CHARS),
        landmarks=landmarks,
        extra={k: v for k, v in doc.items() if k not in known},
    )


def map_to_json(m: MapFile) -> dict[str, Any]:
    """The JSON document of ``m`` (``descriptor`` only where present)."""
    landmarks = []
    for lm in m.landmarks:
        entry: dict[str, Any] = {
            "id": lm.id,
            "x": lm.x,
            "y": lm.y,
            "z": lm.z,
            "cov": None if lm.cov is None else [list(lm.cov[0]), list(lm.cov[1])],
            "observations": lm.observations,
        }
        if lm.descriptor is not None:
            entry["descriptor"] = base64.b64encode(lm.descriptor).decode("ascii")
        landmarks.append(entry)
    return {
        "format": FORMAT,
        "id": m.id,
        "name": m.name,
        "frame": m.frame,
        "room": None if m.room is None else list(m.room),
        "source": m.source,
        "created_by": m.created_by,
        "landmarks": landmarks,
    }


# --------------------------------------------------------------------------- files


def write_map_file(path: str | Path, m: MapFile) -> None:
    """Write ``m`` to ``path`` atomically (a temporary file, then a rename).

    Checks ``m`` first with the reader's rules (ValueError, as :class:`MapFileError`), so a
    written file always reads back. One landmark per line; floats in repr precision, so the
    values read back exactly.
    """
    target = Path(path)
    doc = map_to_json(m)
    map_from_json(doc, file=target.name)  # never write what cannot be read
    head = {k: v for k, v in doc.items() if k != "landmarks"}
    lines = ["{"]
    lines += [f"  {json.dumps(k)}: {json.dumps(v, allow_nan=False)}," for k, v in head.items()]
    rows = [f"    {json.dumps(lm, allow_nan=False)}" for lm in doc["landmarks"]]
    if rows:
        lines.append('  "landmarks": [')
        lines.append(",\n".join(rows))
        lines.append("  ]")
    else:
        lines.append('  "landmarks": []')
    lines.append("}")
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    try:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def read_map_file(path: str | Path) -> MapFile:
    """Read and validate a map file; :class:`MapFileError` names file, line or field, reason."""
    p = Path(path)
    name = str(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise MapFileError(name, "no such file") from None
    except IsADirectoryError:
        raise MapFileError(name, "is a directory, not a map file") from None
    except UnicodeDecodeError:
        raise MapFileError(name, "not UTF-8 text") from None
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise MapFileError(
            name, f"invalid JSON: {exc.msg} (column {exc.colno})", line=exc.lineno
        ) from None
    except ValueError as exc:
        raise MapFileError(name, str(exc)) from None
    return map_from_json(doc, file=name)


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not a valid JSON number")
