"""The persistence interface the service is written against: records, errors, ``Store``.

Units and frames: every position is in metres in the map's world frame (``MapRecord.frame``,
normally ``"world"``); angles would be radians (no record stores one yet); radio power in dBm;
timestamps are Unix seconds (``time.time()``), set by the store, never by the caller.

Records are frozen, keyword-only dataclasses that validate and normalize themselves on
construction (numbers become ``float``/``int``, sequences become tuples), raising
``InvalidRecord`` naming the offending field. A store validates again whatever it is given
and checks what a single record cannot (landmark ids unique within a batch, etc.).
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Literal, Protocol, runtime_checkable

Room = tuple[float, float, float, float]
"""Axis-aligned bounds ``(xmin, ymin, xmax, ymax)`` in metres, world frame."""

Cov2 = tuple[float, float, float, float]
"""Row-major 2×2 xy covariance ``(σxx, σxy, σyx, σyy)`` in m², world frame."""

BeaconKind = Literal["ir", "radio"]

ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""Map and beacon ids: 1–64 characters from ``A–Z a–z 0–9 _ -``."""

MAX_LANDMARK_ID = 2**63 - 1
"""Landmark ids are stored as signed 64-bit integers."""

BEACON_FIELDS_UPDATABLE = frozenset(
    {"x", "y", "z", "radius", "kind", "tx_power_dbm", "path_loss_exponent", "sigma_db"}
)
"""The ``BeaconRecord`` fields ``Store.update_beacon`` accepts as changes."""


# --------------------------------------------------------------------------- errors


class StoreError(Exception):
    """Base class of every error a store raises (including I/O and schema problems)."""


class NotFound(StoreError):
    """The map (or the beacon within a map) does not exist; the message says which."""


class Conflict(StoreError):
    """A record with that id already exists; the message names the id."""


class InvalidRecord(StoreError, ValueError):
    """A record or argument is invalid; ``field`` names it and the message says why."""

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class SchemaVersionError(StoreError):
    """The database was written by a newer schema than this code knows; it is not opened."""


# --------------------------------------------------------------------------- validation


def _invalid(field: str, why: str) -> InvalidRecord:
    return InvalidRecord(f"{field}: {why}", field=field)


def check_id(field: str, value: object) -> str:
    """Return ``value`` if it is a valid map/beacon id, else raise ``InvalidRecord``."""
    if not isinstance(value, str):
        raise _invalid(field, f"must be a string, got {type(value).__name__}")
    if ID_PATTERN.fullmatch(value) is None:
        raise _invalid(field, f"must match [A-Za-z0-9_-]{{1,64}}, got {value!r}")
    return value


def _real(field: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise _invalid(field, f"must be a real number, got {type(value).__name__}")
    out = float(value)
    if not math.isfinite(out):
        raise _invalid(field, f"must be finite, got {out!r}")
    return out


def _real_or_none(field: str, value: object) -> float | None:
    return None if value is None else _real(field, value)


def _positive_or_none(field: str, value: object) -> float | None:
    out = _real_or_none(field, value)
    if out is not None and out <= 0.0:
        raise _invalid(field, f"must be > 0, got {out!r}")
    return out


def _str(field: str, value: object, *, nonempty: bool = False) -> str:
    if not isinstance(value, str):
        raise _invalid(field, f"must be a string, got {type(value).__name__}")
    if nonempty and not value:
        raise _invalid(field, "must not be empty")
    return value


def _floats(field: str, value: object, n: int) -> tuple[float, ...]:
    """A length-``n`` sequence (or array, flattened) of finite reals, as a tuple."""
    flat = getattr(value, "flat", None)  # numpy arrays of any shape
    items = list(flat) if flat is not None else value
    if isinstance(items, str | bytes) or not isinstance(items, Sequence):
        raise _invalid(field, f"must be a sequence of {n} numbers, got {type(value).__name__}")
    if len(items) != n:
        raise _invalid(field, f"must have {n} numbers, got {len(items)}")
    return tuple(_real(f"{field}[{k}]", v) for k, v in enumerate(items))


def check_room(field: str, value: object) -> Room | None:
    """Validate ``(xmin, ymin, xmax, ymax)`` (metres): finite, ``xmin < xmax``, ``ymin < ymax``."""
    if value is None:
        return None
    xmin, ymin, xmax, ymax = _floats(field, value, 4)
    if not xmin < xmax:
        raise _invalid(field, f"needs xmin < xmax, got xmin={xmin!r}, xmax={xmax!r}")
    if not ymin < ymax:
        raise _invalid(field, f"needs ymin < ymax, got ymin={ymin!r}, ymax={ymax!r}")
    return (xmin, ymin, xmax, ymax)


def _check_cov(field: str, value: object) -> Cov2 | None:
    if value is None:
        return None
    sxx, sxy, syx, syy = _floats(field, value, 4)
    if sxx < 0.0 or syy < 0.0:
        raise _invalid(field, f"variances must be >= 0, got σxx={sxx!r}, σyy={syy!r}")
    if abs(sxy - syx) > 1e-9 * max(1.0, abs(sxx) + abs(syy)):
        raise _invalid(field, f"must be symmetric, got σxy={sxy!r} != σyx={syx!r}")
    return (sxx, sxy, syx, syy)


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


# --------------------------------------------------------------------------- records


@dataclass(frozen=True, kw_only=True)
class MapRecord:
    """A map: metadata only (its landmarks and beacons are stored separately).

    ``room``: ``(xmin, ymin, xmax, ymax)`` in metres in ``frame``, or None if unbounded.
    ``source``: where the map came from (scenario name, map file). ``created_at`` and
    ``updated_at`` are Unix seconds set by the store (values given to ``create_map`` are
    ignored); ``updated_at`` also advances when the map's landmarks or beacons change.
    """

    id: str
    name: str
    frame: str = "world"
    room: Room | None = None
    source: str = ""
    created_at: float = 0.0
    updated_at: float = 0.0

    def __post_init__(self) -> None:
        check_id("map.id", self.id)
        _str("map.name", self.name)
        _str("map.frame", self.frame, nonempty=True)
        _set(self, "room", check_room("map.room", self.room))
        _str("map.source", self.source)
        _set(self, "created_at", _real("map.created_at", self.created_at))
        _set(self, "updated_at", _real("map.updated_at", self.updated_at))


@dataclass(frozen=True, kw_only=True)
class LandmarkRecord:
    """A point landmark of an EKF-SLAM map, world frame.

    ``id``: integer ≥ 0, unique within its map. ``x``, ``y``, ``z``: metres (``z`` None when
    unknown). ``cov``: row-major 2×2 xy covariance in m² (None when unknown).
    ``observations``: how many times it was observed while mapping. ``descriptor``: opaque
    appearance descriptor bytes, or None.
    """

    id: int
    x: float
    y: float
    z: float | None = None
    cov: Cov2 | None = None
    observations: int = 0
    descriptor: bytes | None = None

    def __post_init__(self) -> None:
        if isinstance(self.id, bool) or not isinstance(self.id, Integral):
            raise _invalid("landmark.id", f"must be an integer, got {type(self.id).__name__}")
        lid = int(self.id)
        if not 0 <= lid <= MAX_LANDMARK_ID:
            raise _invalid("landmark.id", f"must be in [0, 2**63-1], got {lid}")
        _set(self, "id", lid)
        _set(self, "x", _real("landmark.x", self.x))
        _set(self, "y", _real("landmark.y", self.y))
        _set(self, "z", _real_or_none("landmark.z", self.z))
        _set(self, "cov", _check_cov("landmark.cov", self.cov))
        obs = self.observations
        if isinstance(obs, bool) or not isinstance(obs, Integral) or int(obs) < 0:
            raise _invalid("landmark.observations", f"must be an integer >= 0, got {obs!r}")
        _set(self, "observations", int(obs))
        desc = self.descriptor
        if desc is not None:
            if not isinstance(desc, bytes | bytearray | memoryview):
                raise _invalid("landmark.descriptor", f"must be bytes, got {type(desc).__name__}")
            _set(self, "descriptor", bytes(desc))


@dataclass(frozen=True, kw_only=True)
class BeaconRecord:
    """An artificial beacon, world frame.

    ``x``, ``y``: mount position projected on the floor, metres; ``z``: mount height in metres
    (None when unknown). ``radius``: scope radius in metres (> 0). ``kind``: ``"ir"`` (a
    detection disc) or ``"radio"`` (RSSI). Radio model parameters — ``tx_power_dbm`` (RSSI
    at 1 m, dBm), ``path_loss_exponent`` (> 0), ``sigma_db`` (RSSI noise std, dB, > 0) — are
    None for "use the server's default"; IR beacons ignore them. ``created_at`` and
    ``updated_at``: Unix seconds set by the store.
    """

    id: str
    x: float
    y: float
    z: float | None = None
    radius: float
    kind: BeaconKind
    tx_power_dbm: float | None = None
    path_loss_exponent: float | None = None
    sigma_db: float | None = None
    created_at: float = 0.0
    updated_at: float = 0.0

    def __post_init__(self) -> None:
        check_id("beacon.id", self.id)
        _set(self, "x", _real("beacon.x", self.x))
        _set(self, "y", _real("beacon.y", self.y))
        _set(self, "z", _real_or_none("beacon.z", self.z))
        radius = _real("beacon.radius", self.radius)
        if radius <= 0.0:
            raise _invalid("beacon.radius", f"must be > 0, got {radius!r}")
        _set(self, "radius", radius)
        if self.kind not in ("ir", "radio"):
            raise _invalid("beacon.kind", f"must be 'ir' or 'radio', got {self.kind!r}")
        _set(self, "tx_power_dbm", _real_or_none("beacon.tx_power_dbm", self.tx_power_dbm))
        _set(
            self,
            "path_loss_exponent",
            _positive_or_none("beacon.path_loss_exponent", self.path_loss_exponent),
        )
        _set(self, "sigma_db", _positive_or_none("beacon.sigma_db", self.sigma_db))
        _set(self, "created_at", _real("beacon.created_at", self.created_at))
        _set(self, "updated_at", _real("beacon.updated_at", self.updated_at))


def check_landmark_batch(landmarks: object) -> list[LandmarkRecord]:
    """Validate a batch: every item a ``LandmarkRecord``, ids unique. Returns it as a list."""
    if isinstance(landmarks, str | bytes) or not isinstance(landmarks, Sequence):
        raise _invalid("landmarks", f"must be a sequence, got {type(landmarks).__name__}")
    out: list[LandmarkRecord] = []
    seen: set[int] = set()
    for k, lm in enumerate(landmarks):
        if not isinstance(lm, LandmarkRecord):
            raise _invalid(f"landmarks[{k}]", f"must be a LandmarkRecord, got {type(lm).__name__}")
        # Re-validate: a record may have been altered behind the frozen dataclass's back.
        LandmarkRecord(**{f: getattr(lm, f) for f in _LANDMARK_FIELDS})
        if lm.id in seen:
            raise _invalid(f"landmarks[{k}].id", f"duplicate landmark id {lm.id} in the batch")
        seen.add(lm.id)
        out.append(lm)
    return out


def check_count(field: str, value: object) -> int:
    """Validate an integer ≥ 0 (pagination ``limit``/``offset``)."""
    if isinstance(value, bool) or not isinstance(value, Integral) or int(value) < 0:
        raise _invalid(field, f"must be an integer >= 0, got {value!r}")
    return int(value)


_LANDMARK_FIELDS = ("id", "x", "y", "z", "cov", "observations", "descriptor")


# --------------------------------------------------------------------------- interface


@runtime_checkable
class Store(Protocol):
    """Maps, their landmarks and their beacons. Every method is thread-safe.

    Every mutating method is atomic (all or nothing) and returns only once the change is
    durable. Reads of a missing map raise ``NotFound``. ``revision(map_id)`` strictly
    increases with every change to the map (its metadata, landmarks or beacons) and never
    with a read, so a running filter can poll it cheaply to learn that its map changed.
    """

    # maps
    def create_map(self, record: MapRecord, landmarks: Sequence[LandmarkRecord] = ()) -> MapRecord:
        """Store a new map with its ``landmarks``, atomically (timestamps set by the store).
        ``Conflict`` if the id exists."""
        ...

    def get_map(self, map_id: str) -> MapRecord:
        """The map's metadata. ``NotFound`` if absent."""
        ...

    def list_maps(self, *, limit: int = 100, offset: int = 0) -> list[MapRecord]:
        """A page of maps ordered by id."""
        ...

    def count_maps(self) -> int:
        """Number of maps."""
        ...

    def delete_map(self, map_id: str) -> None:
        """Delete the map with its landmarks and beacons. ``NotFound`` if absent."""
        ...

    def update_map(
        self, map_id: str, *, name: str | None = None, room: Room | None = None
    ) -> MapRecord:
        """Change the name and/or room (None leaves a field unchanged); returns the result."""
        ...

    # landmarks
    def replace_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        """Replace all of the map's landmarks with ``landmarks`` (atomic); returns the count."""
        ...

    def add_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        """Add landmarks (atomic); ``Conflict`` naming the ids already present. Returns count."""
        ...

    def get_landmarks(self, map_id: str) -> list[LandmarkRecord]:
        """All of the map's landmarks, ordered by id."""
        ...

    def count_landmarks(self, map_id: str) -> int:
        """Number of landmarks in the map."""
        ...

    # beacons
    def create_beacon(self, map_id: str, record: BeaconRecord) -> BeaconRecord:
        """Add a beacon (timestamps set by the store). ``Conflict`` if its id exists."""
        ...

    def get_beacon(self, map_id: str, beacon_id: str) -> BeaconRecord:
        """One beacon. ``NotFound`` if the map or the beacon is absent."""
        ...

    def list_beacons(
        self, map_id: str, *, limit: int = 1000, offset: int = 0
    ) -> list[BeaconRecord]:
        """A page of the map's beacons ordered by id."""
        ...

    def update_beacon(self, map_id: str, beacon_id: str, **changes: object) -> BeaconRecord:
        """Change fields among ``BEACON_FIELDS_UPDATABLE`` (validated); returns the result."""
        ...

    def delete_beacon(self, map_id: str, beacon_id: str) -> None:
        """Delete one beacon. ``NotFound`` if the map or the beacon is absent."""
        ...

    def count_beacons(self, map_id: str) -> int:
        """Number of beacons in the map."""
        ...

    # change tracking and housekeeping
    def revision(self, map_id: str) -> int:
        """The map's change counter: strictly increases on every change, never on reads."""
        ...

    def ping(self) -> bool:
        """True if the store answers a trivial query (readiness probe); never raises."""
        ...

    def schema_version(self) -> int:
        """The schema version of the open database."""
        ...

    def close(self) -> None:
        """Release the database. Idempotent; other methods raise ``StoreError`` afterwards."""
        ...
