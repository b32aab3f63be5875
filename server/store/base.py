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

from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from numbers import Integral
from typing import Any, Literal, Protocol, TypeVar, runtime_checkable

import numpy as np

from server.protocol import bounds, gridfile
from server.protocol import ids as id_rule
from server.protocol.types import Room

Cov2 = tuple[float, float, float, float]
"""Row-major 2×2 xy covariance ``(σxx, σxy, σyx, σyy)`` in m², world frame."""

BeaconKind = Literal["ir", "radio"]

ID_PATTERN = id_rule.ID_PATTERN
"""Map and beacon ids: 1–64 characters from ``A–Z a–z 0–9 _ -`` (the rule of
:func:`server.protocol.ids.is_valid_id`)."""

MAX_LANDMARK_ID = bounds.INT64_MAX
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


class Stale(Conflict):
    """A write named a revision (``If-Match``) that is no longer the current one; the
    message says which revision is current. Nothing was written."""


class SchemaVersionError(StoreError):
    """The database was written by a newer schema than this code knows; it is not opened."""


# --------------------------------------------------------------------------- validation
# The limits themselves live in ``server.protocol.bounds`` (shared with the REST schemas,
# the service and the bus decoder); here they are applied and their errors become
# ``InvalidRecord``.


def _invalid(field: str, why: str) -> InvalidRecord:
    return InvalidRecord(f"{field}: {why}", field=field)


@contextmanager
def _as_invalid_record() -> Iterator[None]:
    try:
        yield
    except bounds.BoundsError as err:
        raise InvalidRecord(str(err), field=err.field) from None


def check_id(field: str, value: object) -> str:
    """Return ``value`` if it is a valid map/beacon id (the protocol's one id rule,
    :func:`server.protocol.ids.check_id`), else raise ``InvalidRecord`` naming ``field``."""
    if not isinstance(value, str):
        raise _invalid(field, f"must be a string, got {type(value).__name__}")
    try:
        return id_rule.check_id(value, field)
    except ValueError:
        raise _invalid(field, f"must match [A-Za-z0-9_-]{{1,64}}, got {value[:80]!r}") from None


def _real(field: str, value: object) -> float:
    with _as_invalid_record():
        return bounds.check_real(field, value)


def _coordinate(field: str, value: object) -> float:
    with _as_invalid_record():
        return bounds.check_coordinate(field, value)


def _coordinate_or_none(field: str, value: object) -> float | None:
    return None if value is None else _coordinate(field, value)


def check_room(field: str, value: object) -> Room | None:
    """Validate ``(xmin, ymin, xmax, ymax)`` (metres): finite, within the coordinate cap,
    ``xmin < xmax``, ``ymin < ymax``."""
    if value is None:
        return None
    with _as_invalid_record():
        return bounds.check_room(field, value)


def _check_cov(field: str, value: object) -> Cov2 | None:
    if value is None:
        return None
    with _as_invalid_record():
        sxx, sxy, syx, syy = bounds.check_cov(field, value, bounds.XY_VARIANCE_CAPS)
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
        with _as_invalid_record():
            bounds.check_text("map.name", self.name, bounds.MAX_NAME_CHARS)
            bounds.check_text("map.frame", self.frame, bounds.MAX_FRAME_CHARS, nonempty=True)
        _set(self, "room", check_room("map.room", self.room))
        with _as_invalid_record():
            bounds.check_text("map.source", self.source, bounds.MAX_SOURCE_CHARS)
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
        _set(self, "x", _coordinate("landmark.x", self.x))
        _set(self, "y", _coordinate("landmark.y", self.y))
        _set(self, "z", _coordinate_or_none("landmark.z", self.z))
        _set(self, "cov", _check_cov("landmark.cov", self.cov))
        obs = self.observations
        if isinstance(obs, bool) or not isinstance(obs, Integral) or int(obs) < 0:
            raise _invalid("landmark.observations", f"must be an integer >= 0, got {obs!r}")
        if int(obs) > bounds.INT64_MAX:
            raise _invalid(
                "landmark.observations",
                f"must be <= 2**63-1 (a signed 64-bit integer), got {int(obs)}",
            )
        _set(self, "observations", int(obs))
        if self.descriptor is not None:
            with _as_invalid_record():
                desc = bounds.check_descriptor("landmark.descriptor", self.descriptor)
            _set(self, "descriptor", desc)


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
        _set(self, "x", _coordinate("beacon.x", self.x))
        _set(self, "y", _coordinate("beacon.y", self.y))
        _set(self, "z", _coordinate_or_none("beacon.z", self.z))
        with _as_invalid_record():
            _set(self, "radius", bounds.check_radius("beacon.radius", self.radius))
        if self.kind not in ("ir", "radio"):
            raise _invalid("beacon.kind", f"must be 'ir' or 'radio', got {self.kind!r:.80}")
        with _as_invalid_record():
            for name, check in (
                ("tx_power_dbm", bounds.check_tx_power),
                ("path_loss_exponent", bounds.check_path_loss_exponent),
                ("sigma_db", bounds.check_sigma_db),
            ):
                value = getattr(self, name)
                _set(self, name, None if value is None else check(f"beacon.{name}", value))
        _set(self, "created_at", _real("beacon.created_at", self.created_at))
        _set(self, "updated_at", _real("beacon.updated_at", self.updated_at))


@dataclass(frozen=True, kw_only=True)
class GridInfo:
    """A map's occupancy grid without its cells (what a map summary shows).

    ``width``, ``height``: cells (1..``gridfile.MAX_CELLS_SIDE``). ``resolution``: metres
    per cell. ``origin``: ``(x, y, yaw)`` of the lower-left corner of cell (0, 0) in the
    map's world frame (m, m, rad). ``mode``: how its image was read (``trinary``, ``scale``
    or ``raw``, nav2 map_server's). ``revision``: the map's store revision when the grid was
    last written (the grid's version, what a replacement must name). ``updated_at``: Unix
    seconds, set by the store.
    """

    width: int
    height: int
    resolution: float
    origin: tuple[float, float, float]
    mode: str = "trinary"
    revision: int = 0
    updated_at: float = 0.0


@dataclass(frozen=True, kw_only=True, eq=False)
class GridRecord(GridInfo):
    """A map's occupancy grid: :class:`GridInfo` and ``cells``, ``height * width`` bytes of
    int8 (-1 unknown, 0 free, 100 occupied, 1..99 between), row-major with row 0 the bottom
    of the map (y-min), as :class:`server.protocol.gridfile.GridMap` holds them. Validated on
    construction with the map files' own rule (``gridfile.check_grid``)."""

    cells: bytes

    def __post_init__(self) -> None:
        for name in ("width", "height", "revision"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, Integral):
                raise _invalid(f"grid.{name}", f"must be an integer, got {type(v).__name__}")
            _set(self, name, int(v))
        if not isinstance(self.cells, bytes | bytearray | memoryview):
            raise _invalid("grid.cells", f"must be bytes, got {type(self.cells).__name__}")
        _set(self, "cells", bytes(self.cells))
        w, h = self.width, self.height
        side = gridfile.MAX_CELLS_SIDE
        if not (1 <= w <= side and 1 <= h <= side):
            raise _invalid("grid.size", f"must be 1..{side} cells a side, got {w} x {h}")
        if len(self.cells) != w * h:
            raise _invalid(
                "grid.cells", f"must be width * height = {w * h} bytes, got {len(self.cells)}"
            )
        with _as_invalid_record():
            _set(self, "origin", bounds.check_pose("grid.origin", self.origin))
            _set(
                self,
                "resolution",
                bounds.check_range("grid.resolution", self.resolution, *gridfile.RESOLUTION_M, "m"),
            )
        try:
            gridfile.check_grid(self.to_grid(), file="grid")
        except gridfile.GridFileError as err:
            raise InvalidRecord(
                f"grid.{err.field or 'cells'}: {err.reason}", field=f"grid.{err.field or 'cells'}"
            ) from None
        _set(self, "updated_at", _real("grid.updated_at", self.updated_at))

    def to_grid(self) -> gridfile.GridMap:
        """The grid as a ``GridMap`` (its cells a read-only view of ``cells``)."""
        cells = np.frombuffer(self.cells, dtype=np.int8).reshape(self.height, self.width)
        return gridfile.GridMap(
            cells=cells, resolution=self.resolution, origin=self.origin, mode=self.mode
        )

    @classmethod
    def from_grid(cls, grid: gridfile.GridMap) -> GridRecord:
        """The record of ``grid`` (``InvalidRecord`` naming the field if it breaks a bound)."""
        cells = np.asarray(grid.cells)
        if cells.ndim != 2 or cells.dtype != np.int8:
            raise _invalid("grid.cells", f"must be (H, W) int8, got {cells.dtype} {cells.shape}")
        return cls(
            width=int(cells.shape[1]),
            height=int(cells.shape[0]),
            resolution=grid.resolution,
            origin=grid.origin,
            mode=grid.mode,
            cells=np.ascontiguousarray(cells).tobytes(),
        )

    def info(self) -> GridInfo:
        """The record without its cells."""
        return GridInfo(**{f.name: getattr(self, f.name) for f in fields(GridInfo)})


R = TypeVar("R", MapRecord, LandmarkRecord, BeaconRecord, GridInfo)


def stored_record(cls: type[R], **values: Any) -> R:
    """A record as a store read it back, *without* validation: rows written by an older
    version may break today's bounds, and a read must not fail on them. Callers that
    use the values (the service's map models) check them with :func:`record_problem`."""
    record = object.__new__(cls)
    for f in fields(cls):
        _set(record, f.name, values.get(f.name, f.default))
    return record


def record_problem(record: MapRecord | LandmarkRecord | BeaconRecord) -> InvalidRecord | None:
    """Why ``record`` breaks today's bounds (the first problem found), or None."""
    if isinstance(record, LandmarkRecord) and _clearly_valid_landmark(record):
        return None  # the common case, 10× faster than rebuilding the record
    try:
        type(record)(**{f.name: getattr(record, f.name) for f in fields(record)})
    except InvalidRecord as err:
        return err
    except Exception as err:  # whatever an old row holds, report it
        return InvalidRecord(f"{type(record).__name__}: {err}")
    return None


def _clearly_valid_landmark(lm: LandmarkRecord) -> bool:
    """A quick test that is *stricter* than the record's own validation (exact symmetry,
    a non-negative determinant, plain int/float/bytes types): True only for landmarks that
    validation would accept; anything else goes through the full check for its message."""
    c = bounds.MAX_COORDINATE_M
    try:
        ok = (
            type(lm.id) is int
            and 0 <= lm.id <= MAX_LANDMARK_ID
            and type(lm.x) is float
            and -c <= lm.x <= c
            and type(lm.y) is float
            and -c <= lm.y <= c
            and (lm.z is None or (type(lm.z) is float and -c <= lm.z <= c))
            and type(lm.observations) is int
            and 0 <= lm.observations <= bounds.INT64_MAX
            and (
                lm.descriptor is None
                or (type(lm.descriptor) is bytes and len(lm.descriptor) in bounds.DESCRIPTOR_SIZES)
            )
        )
        if ok and lm.cov is not None:
            sxx, sxy, syx, syy = lm.cov
            v = bounds.MAX_VARIANCE_M2
            ok = (
                all(type(e) is float for e in lm.cov)
                and 0.0 <= sxx <= v
                and 0.0 <= syy <= v
                and sxy == syx
                and sxx * syy - sxy * syx >= 0.0
            )
    except (TypeError, ValueError):
        return False
    return bool(ok)


def check_landmark_batch(landmarks: object) -> list[LandmarkRecord]:
    """Validate a batch: every item a ``LandmarkRecord``, ids unique. Returns it as a list."""
    if isinstance(landmarks, str | bytes) or not isinstance(landmarks, Sequence):
        raise _invalid("landmarks", f"must be a sequence, got {type(landmarks).__name__}")
    out: list[LandmarkRecord] = []
    seen: set[int] = set()
    for k, lm in enumerate(landmarks):
        if not isinstance(lm, LandmarkRecord):
            raise _invalid(f"landmarks[{k}]", f"must be a LandmarkRecord, got {type(lm).__name__}")
        # Re-validate: a record may have been altered behind the frozen dataclass's back
        # (record_problem's quick path first: rebuilding 100k records took seconds).
        err = record_problem(lm)
        if err is not None:
            raise err
        if lm.id in seen:
            raise _invalid(f"landmarks[{k}].id", f"duplicate landmark id {lm.id} in the batch")
        seen.add(lm.id)
        out.append(lm)
    return out


def check_lookup_id(field: str, value: object) -> str:
    """Return ``value`` if it can name a stored map or beacon (any string: ids that today's
    pattern rejects may have been stored by an older version), else ``InvalidRecord``."""
    if not isinstance(value, str):
        raise InvalidRecord(f"{field}: must be a string, got {type(value).__name__}", field=field)
    return value


def check_beacon_changes(changes: Mapping[str, object]) -> None:
    """``InvalidRecord`` naming the first key of ``changes`` that ``Store.update_beacon``
    may not change (see ``BEACON_FIELDS_UPDATABLE``); the values are checked by the record."""
    for key in changes:
        if key not in BEACON_FIELDS_UPDATABLE:
            allowed = ", ".join(sorted(BEACON_FIELDS_UPDATABLE))
            raise InvalidRecord(
                f"beacon.{key}: cannot be changed by update_beacon (updatable: {allowed})",
                field=f"beacon.{key}",
            )


def check_count(field: str, value: object) -> int:
    """Validate an integer ≥ 0 (pagination ``limit``/``offset``)."""
    if isinstance(value, bool) or not isinstance(value, Integral) or int(value) < 0:
        raise _invalid(field, f"must be an integer >= 0, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------- interface


@runtime_checkable
class Store(Protocol):
    """Maps, their landmarks, their beacons and their occupancy grid. Every method is
    thread-safe.

    Every mutating method is atomic (all or nothing) and returns only once the change is
    durable. Reads of a missing map raise ``NotFound``. ``revision(map_id)`` strictly
    increases with every change to the map (its metadata, landmarks, beacons or grid) and never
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

    # occupancy grid (at most one per map)
    def put_grid(
        self, map_id: str, grid: GridRecord, *, if_revision: int | None = None
    ) -> GridRecord:
        """Store ``grid`` as the map's occupancy grid; returns it with its revision and
        timestamp. A map that has a grid keeps it unless ``if_revision`` names that grid's
        revision (``Conflict`` without one, ``Stale`` when it is not the current one)."""
        ...

    def get_grid(self, map_id: str) -> GridRecord:
        """The map's grid with its cells. ``NotFound`` if the map or its grid is absent."""
        ...

    def grid_info(self, map_id: str) -> GridInfo | None:
        """The map's grid without its cells, or None if it has none (``NotFound`` for an
        unknown map)."""
        ...

    def delete_grid(self, map_id: str, *, if_revision: int | None = None) -> None:
        """Delete the map's grid. ``NotFound`` if absent; ``Stale`` if ``if_revision`` is
        given and is not the grid's revision."""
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


def renamed_or_moved(
    current: MapRecord, name: str | None, room: Room | None, now: float
) -> tuple[MapRecord, tuple[float | None, ...]]:
    """``current`` with the given ``name`` and (already checked) ``room`` where they are not
    None, stamped ``now``; and the four room columns to store (None for no room). The one
    merge rule of ``update_map`` for every backend."""
    rec = replace(
        current,
        name=current.name if name is None else name,
        room=current.room if room is None else room,
        updated_at=now,
    )
    return rec, (rec.room if rec.room is not None else (None, None, None, None))
