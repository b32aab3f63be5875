"""The map catalogue: stored maps, their landmarks and beacons, and the rules around them.

Writes go through the store first (acknowledged = durable), then every running filter
on the map sees the new revision. The catalogue also holds the map each robot was told
to localize on, the *default-map rule* (the configured default, else the only stored
map), the rule that a map in use is not deleted unless forced, and the screening of
stored records that break today's bounds (reported, and kept out of the filters).

It is handed callables for what only the service knows (who uses a map, pushing a model
to the workers, unbinding a deleted map's robots), not the service. The REST API and the
viewer read maps, beacons and landmarks through the public methods here.

Several instances on one store (:mod:`server.bus.map_events`): every committed write is
handed to the write hooks (:meth:`MapCatalogue.add_write_hook`) with the map's new
revision, and a write made by another instance is applied here by :meth:`MapCatalogue.reload`,
exactly as a local one: re-read from the store, pushed to the filters on the map, or
handled as a deletion. The catalogue itself knows no bus.

One file over 500 lines on purpose: the map cache, its revision floor and the pushes to the
filters are one consistency rule (what every filter on a map has), kept under one lock.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from server.core.grid import OccupancyGrid
from server.core.laser_map import LaserMap, laser_map
from server.protocol import bounds
from server.protocol.map_events import MapChangeKind
from server.service.maps import MapModel
from server.store.base import (
    BeaconRecord,
    Conflict,
    GridInfo,
    GridRecord,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    Store,
    StoreError,
    check_room,
    record_problem,
)

log = logging.getLogger("beaconloc.service")

ProblemKind = Literal["map", "landmark", "beacon"]


@dataclass(frozen=True, kw_only=True)
class StoredProblem:
    """A stored record that breaks today's bounds (written by an older version, or by
    hand): reported, and kept out of the map models the filters use."""

    map_id: str
    kind: ProblemKind
    record_id: str
    field: str | None
    why: str

    def __str__(self) -> str:
        field = self.field or "record"
        if self.kind == "map":
            return (
                f"stored map {self.map_id!r} breaks the bounds: {field}: {self.why[:300]}; "
                "the filters do not use that field"
            )
        return (
            f"stored {self.kind} {self.record_id!r} of map {self.map_id!r} breaks the bounds: "
            f"{field}: {self.why[:300]}; it is left out of the filters"
        )


@dataclass(frozen=True, kw_only=True)
class MapInfo:
    """A stored map's record with its landmark and beacon counts, store revision and grid
    (without its cells; None if it has none)."""

    record: MapRecord
    landmark_count: int
    beacon_count: int
    revision: int
    grid: GridInfo | None = None


MapUsers = Callable[[str], tuple[list[str], list[str]]]
"""``users(map_id)`` → ``(robots localizing on it, robots whose mapping session builds it)``."""

WriteHook = Callable[[str, int, MapChangeKind], None]
"""``hook(map_id, revision, kind)``: called after a write to the map committed; ``revision``
is the map's store revision after it (0 for ``map_deleted``). Runs on the writer's thread:
it must return quickly and not raise (an exception is logged, the write stands)."""

ReloadOutcome = Literal["applied", "deleted", "current", "unused"]
"""What :meth:`MapCatalogue.reload` did: pushed a newer revision to the filters, handled a
deletion, found this instance already current, or found nothing here using the map."""


class MapCatalogue:
    """The stored maps as the service and its API see them.

    Args:
        store: the persistence backend.
        default_map: the configured default map id (None: the only stored map, if one).
        users: who uses a map (:data:`MapUsers`).
        changed: pushes a map's new model to every filter on it.
        deleted: unbinds the robots of a deleted map and cancels its mapping sessions;
            returns the robots unbound, sorted.
    """

    def __init__(
        self,
        store: Store,
        *,
        default_map: str | None,
        users: MapUsers,
        changed: Callable[[MapModel], None],
        deleted: Callable[[str], list[str]],
    ) -> None:
        self.store = store
        self.configured_default = default_map
        """The configured default map (None: the rule falls back to :meth:`only_map`)."""
        self._users = users
        self._changed = changed
        self._deleted = deleted
        self._lock = threading.Lock()
        self._models: dict[str, MapModel] = {}
        self._robot_maps: dict[str, str] = {}
        self._invalid_stored: dict[str, int] = {}
        self._reported: set[StoredProblem] = set()
        self._write_hooks: list[WriteHook] = []
        self._users_elsewhere: Callable[[str], list[str]] = lambda _map_id: []
        self._push_lock = threading.Lock()
        """Held while reading a map's newest model and pushing it (:meth:`map_changed`)."""
        self._floor: dict[str, int] = {}
        """Map → a revision every filter on it has at least: the first model built, then
        each revision pushed (a model rebuilt for a reader, e.g. the viewer, does not
        raise it: the filters were not given that one)."""

    # ------------------------------------------------------------------ which map
    def default_map(self) -> str | None:
        """The map a new robot localizes on: the configured default, else the only stored
        map (None when there are none or several)."""
        if self.configured_default is not None:
            return self.configured_default
        return self.only_map()

    def only_map(self) -> str | None:
        """The id of the only stored map (None when there are none or several)."""
        maps = self.store.list_maps(limit=2)
        return maps[0].id if len(maps) == 1 else None

    def map_for(self, robot_id: str) -> str | None:
        """The map ``robot_id`` was given (:meth:`assign`), else :meth:`default_map`."""
        return self._robot_maps.get(robot_id) or self.default_map()

    def assign(self, robot_id: str, map_id: str) -> None:
        """Remember that ``robot_id`` localizes on ``map_id`` (until the map is deleted)."""
        self._robot_maps[robot_id] = map_id

    # ------------------------------------------------------------------ reads
    def maps(self, *, limit: int = 100, offset: int = 0) -> list[MapRecord]:
        """Stored maps, a page of at most ``limit`` from ``offset`` (in id order)."""
        return self.store.list_maps(limit=limit, offset=offset)

    def map_ids(self, limit: int = 100) -> list[str]:
        """The ids of the first ``limit`` stored maps."""
        return [m.id for m in self.store.list_maps(limit=limit)]

    def count_maps(self) -> int:
        return self.store.count_maps()

    def get_map(self, map_id: str) -> MapRecord:
        """The stored map record (``NotFound`` for an unknown map)."""
        return self.store.get_map(map_id)

    def info(self, record: MapRecord) -> MapInfo:
        """``record`` with its counts and revision (``NotFound`` if deleted meanwhile)."""
        return MapInfo(
            record=record,
            landmark_count=self.store.count_landmarks(record.id),
            beacon_count=self.store.count_beacons(record.id),
            revision=self.store.revision(record.id),
            grid=self.store.grid_info(record.id),
        )

    def revision(self, map_id: str) -> int:
        """The store revision of ``map_id`` (it moves on every write to the map)."""
        return self.store.revision(map_id)

    def landmarks(self, map_id: str) -> list[LandmarkRecord]:
        """Every stored landmark of ``map_id``, as stored (unscreened)."""
        return self.store.get_landmarks(map_id)

    def count_landmarks(self, map_id: str) -> int:
        return self.store.count_landmarks(map_id)

    def beacons(self, map_id: str, *, limit: int = 1000, offset: int = 0) -> list[BeaconRecord]:
        """A page of the stored beacons of ``map_id`` (``NotFound`` for an unknown map)."""
        self.store.get_map(map_id)
        return self.store.list_beacons(map_id, limit=limit, offset=offset)

    def count_beacons(self, map_id: str) -> int:
        return self.store.count_beacons(map_id)

    def beacon(self, map_id: str, beacon_id: str) -> BeaconRecord:
        return self.store.get_beacon(map_id, beacon_id)

    def ping(self) -> bool:
        """Whether the store answers (for ``/readyz``)."""
        return self.store.ping()

    # ------------------------------------------------------------------ models
    def map_model(self, map_id: str) -> MapModel:
        """The current revision of a stored map (cached until the store's revision moves)."""
        revision = self.store.revision(map_id)  # NotFound for an unknown map
        with self._lock:
            cached = self._models.get(map_id)
        if cached is not None and cached.revision == revision:
            return cached
        record = self.store.get_map(map_id)
        room, landmarks, beacons, problems = _screen(
            record,
            self.store.get_landmarks(map_id),
            self.store.list_beacons(map_id, limit=100_000),
        )
        self._report_stored(map_id, problems)
        laser, grid_revision = self._laser_of(map_id, cached)
        model = MapModel.build(
            map_id,
            revision=revision,
            landmark_ids=[lm.id for lm in landmarks],
            landmark_xy=[(lm.x, lm.y) for lm in landmarks],
            landmark_descriptors=[lm.descriptor for lm in landmarks],
            beacon_ids=[b.id for b in beacons],
            beacon_xy=[(b.x, b.y) for b in beacons],
            beacon_radius=[b.radius for b in beacons],
            beacon_kind=[b.kind for b in beacons],
            room=room,
            beacon_radio_params=[
                (_or_nan(b.tx_power_dbm), _or_nan(b.path_loss_exponent), _or_nan(b.sigma_db))
                for b in beacons
            ],
            laser=laser,
            grid_revision=grid_revision,
        )
        with self._lock:
            held = self._models.get(map_id)
            if held is not None and held.revision > revision:
                return held  # a newer one was built meanwhile (a concurrent write)
            self._models[map_id] = model
            self._floor.setdefault(map_id, revision)
        return model

    def _laser_of(self, map_id: str, cached: MapModel | None) -> tuple[LaserMap | None, int | None]:
        """The map's grid ready for the filters, with its grid revision ((None, None)
        without a grid): the cached model's while the grid has not been written since,
        else built (its distance field computed) from the stored cells."""
        info = self.store.grid_info(map_id)
        if info is None:
            return None, None
        held = None if cached is None else cached.laser
        if held is not None and cached is not None and cached.grid_revision == info.revision:
            return held, info.revision
        try:
            record = self.store.get_grid(map_id)
        except NotFound:  # deleted meanwhile
            return None, None
        cells = np.frombuffer(record.cells, dtype=np.int8).reshape(record.height, record.width)
        grid = OccupancyGrid(cells=cells, resolution=record.resolution, origin=record.origin)
        return laser_map(grid), record.revision

    def _report_stored(self, map_id: str, problems: list[StoredProblem]) -> None:
        """Log each invalid stored record once (per problem), and keep the per-map count
        that ``/metrics`` shows as ``beaconloc_stored_records_invalid``."""
        with self._lock:
            self._invalid_stored[map_id] = len(problems)
            new = [p for p in problems if p not in self._reported]
            self._reported.update(new)
        for p in new:
            log.warning("%s", p)

    def check_stored(self) -> list[StoredProblem]:
        """Check every stored map (metadata, landmarks, beacons) against today's bounds,
        log each bad record, and build the map models without them."""
        problems: list[StoredProblem] = []
        offset = 0
        while True:
            page = self.store.list_maps(limit=100, offset=offset)
            if not page:
                break
            offset += len(page)
            for m in page:
                try:
                    self.map_model(m.id)
                except NotFound:  # deleted meanwhile
                    continue
                with self._lock:
                    problems += [p for p in self._reported if p.map_id == m.id]
        return problems

    def stored_records_invalid(self) -> int:
        """Stored records of the current maps that break the bounds (kept out of filters)."""
        with self._lock:
            return sum(n for m, n in self._invalid_stored.items() if m in self._models)

    def map_changed(self, map_id: str) -> int | None:
        """Push the stored map's new revision to every running filter on it, at once;
        returns that revision (None if the map is gone meanwhile). Pushes are serialized,
        each reading the newest revision, so that the filters receive revisions in order
        (two writers, or a writer and :meth:`reload`, never leave an older one last)."""
        with self._push_lock:
            try:
                model = self.map_model(map_id)
            except NotFound:
                return None
            self._changed(model)
            with self._lock:
                self._floor[map_id] = max(self._floor.get(map_id, 0), model.revision)
        return model.revision

    # ------------------------------------------------------------------ other writers
    def add_write_hook(self, hook: WriteHook) -> Callable[[], None]:
        """Call ``hook(map_id, revision, kind)`` after every committed write made through
        this catalogue (:data:`WriteHook`); returns the function that removes it."""
        with self._lock:
            self._write_hooks.append(hook)

        def remove() -> None:
            with self._lock:
                if hook in self._write_hooks:
                    self._write_hooks.remove(hook)

        return remove

    def _written(self, map_id: str, revision: int | None, kind: MapChangeKind) -> None:
        with self._lock:
            hooks = list(self._write_hooks)
        if not hooks:
            return
        try:
            if revision is None:
                revision = 0 if kind == "map_deleted" else self.store.revision(map_id)
        except (NotFound, StoreError):  # deleted meanwhile, or the store is away: the
            return  # next write, or the other instances' periodic check, catches up
        for hook in hooks:
            try:
                hook(map_id, revision, kind)
            except Exception:
                log.exception("the write hook failed for map %s", map_id)

    def known_maps(self) -> dict[str, int]:
        """The maps this instance holds a model of or has robots assigned to → a revision
        that every filter on it has at least (-1: none built yet)."""
        with self._lock:
            out = {m: -1 for m in self._robot_maps.values()}
            out.update(self._floor)
        return out

    def reload(self, map_id: str) -> ReloadOutcome:
        """Apply a write that another instance made to ``map_id``, as a local write is
        applied: re-read the map's revision from the store; a newer one is pushed to every
        filter on the map (:meth:`map_changed`); a map gone from the store is handled as a
        forced local delete (its robots unbound, its mapping sessions cancelled).

        Args:
            map_id: the map written elsewhere (a valid id).

        Returns:
            :data:`ReloadOutcome`. Raises ``StoreError`` if the store does not answer.
        """
        with self._lock:
            floor = self._floor.get(map_id)
            assigned = map_id in self._robot_maps.values()
        robots, mappers = self._users(map_id)
        if floor is None and not assigned and not robots and not mappers:
            return "unused"  # nothing here holds it; the next read goes to the store
        try:
            revision = self.store.revision(map_id)
        except NotFound:
            unbound = self._forget(map_id)
            log.warning("map %s deleted by another instance; robots %s unbound", map_id, unbound)
            return "deleted"
        if floor is not None and floor >= revision:
            return "current"
        self.map_changed(map_id)
        return "applied"

    def _forget(self, map_id: str) -> list[str]:
        """A deleted map: drop its model and assignments, unbind its users."""
        with self._lock:
            self._models.pop(map_id, None)
            self._floor.pop(map_id, None)
            for rid in [r for r, m in self._robot_maps.items() if m == map_id]:
                del self._robot_maps[rid]
        return self._deleted(map_id)

    # ------------------------------------------------------------------ writes
    def create_map(self, record: MapRecord, landmarks: Sequence[LandmarkRecord] = ()) -> MapRecord:
        out = self.store.create_map(record, landmarks)  # one transaction: all or nothing
        self._written(out.id, None, "map_created")
        return out

    def ensure_map(self, map_id: str, name: str) -> bool:
        """Whether ``map_id`` existed; if not, it is created empty, named ``name``."""
        try:
            self.store.get_map(map_id)
            return True
        except NotFound:
            self.store.create_map(MapRecord(id=map_id, name=name))
            self._written(map_id, None, "map_created")
            return False

    def create_beacon(self, map_id: str, record: BeaconRecord) -> BeaconRecord:
        """Store a beacon (the record checked its own bounds) after checking that it stands
        within the map's declared room plus its margin (``InvalidRecord`` if not)."""
        self._check_beacon_in_room(map_id, record.x, record.y)
        out = self.store.create_beacon(map_id, record)
        self._written(map_id, self.map_changed(map_id), "beacon_created")
        return out

    def update_beacon(self, map_id: str, beacon_id: str, **changes: object) -> BeaconRecord:
        """Change a beacon; its new position is held to the map's room as on creation."""
        if "x" in changes or "y" in changes:
            current = self.store.get_beacon(map_id, beacon_id)
            x, y = changes.get("x", current.x), changes.get("y", current.y)
            if isinstance(x, int | float) and isinstance(y, int | float):  # else the store says
                self._check_beacon_in_room(map_id, float(x), float(y))
        out = self.store.update_beacon(map_id, beacon_id, **changes)
        self._written(map_id, self.map_changed(map_id), "beacon_updated")
        return out

    def _check_beacon_in_room(self, map_id: str, x: float, y: float) -> None:
        room = _valid_room(self.store.get_map(map_id))
        if room is not None:
            try:
                bounds.check_in_room("beacon.position", (x, y), room)
            except bounds.BoundsError as err:
                raise InvalidRecord(str(err), field=err.field) from None

    def delete_beacon(self, map_id: str, beacon_id: str) -> None:
        self.store.delete_beacon(map_id, beacon_id)
        self._written(map_id, self.map_changed(map_id), "beacon_deleted")

    def replace_landmarks(self, map_id: str, landmarks: Sequence[LandmarkRecord]) -> int:
        """Store ``landmarks`` in place of the map's; returns how many were stored."""
        n = self.store.replace_landmarks(map_id, landmarks)
        self._written(map_id, self.map_changed(map_id), "landmarks_replaced")
        return n

    def grid(self, map_id: str) -> GridRecord:
        """The map's occupancy grid with its cells (``NotFound``: no map, or no grid)."""
        return self.store.get_grid(map_id)

    def grid_info(self, map_id: str) -> GridInfo | None:
        """The map's occupancy grid without its cells, None if it has none."""
        return self.store.grid_info(map_id)

    def put_grid(
        self, map_id: str, grid: GridRecord, *, if_revision: int | None = None
    ) -> GridRecord:
        """Store the map's occupancy grid; a grid already there is replaced only when
        ``if_revision`` names its revision (``Conflict`` / ``Stale``, see the store)."""
        out = self.store.put_grid(map_id, grid, if_revision=if_revision)
        self._written(map_id, self.map_changed(map_id), "grid_replaced")
        return out

    def delete_grid(self, map_id: str, *, if_revision: int | None = None) -> None:
        """Delete the map's occupancy grid (``NotFound`` if none; ``Stale`` if
        ``if_revision`` is given and is not its revision)."""
        self.store.delete_grid(map_id, if_revision=if_revision)
        self._written(map_id, self.map_changed(map_id), "grid_deleted")

    def map_users(self, map_id: str) -> tuple[list[str], list[str]]:
        """``(robots, mappers)``: the robots localizing on ``map_id`` and those whose
        mapping session builds it, each sorted (a cheap read; never waits for a worker)."""
        return self._users(map_id)

    def set_users_elsewhere(self, users: Callable[[str], list[str]]) -> None:
        """Where the robots that localize on a map on *other* instances of the cluster are
        found (``users(map_id)``, sorted ids; with shards, their pose reports): a delete
        without ``force`` is refused while there are any, as for this instance's own."""
        self._users_elsewhere = users

    def delete_map(self, map_id: str, *, force: bool = False) -> list[str]:
        """Delete the map with its landmarks and beacons; returns the robots unbound here.

        ``Conflict`` naming its users while robots localize on it (here or on another
        instance of the cluster) or mapping sessions build it, unless ``force``: then,
        once the store has deleted it, the ``deleted`` hook unbinds them (and the other
        instances theirs, when the deletion reaches them). ``NotFound`` for an unknown map.
        """
        robots, mappers = self.map_users(map_id)
        if not force:
            robots = sorted({*robots, *self._users_elsewhere(map_id)})
        if (robots or mappers) and not force:
            self.store.get_map(map_id)  # an unknown map is a 404, not a conflict
            raise Conflict(_in_use(map_id, robots, mappers))
        self.store.delete_map(map_id)
        unbound = self._forget(map_id)
        self._written(map_id, 0, "map_deleted")
        if unbound:
            log.warning("map %s deleted (forced); robots %s unbound", map_id, unbound)
        return unbound


def _in_use(map_id: str, robots: list[str], mappers: list[str]) -> str:
    def names(ids: list[str]) -> str:
        shown = ", ".join(repr(r) for r in ids[:20])
        return shown + (f" and {len(ids) - 20} more" if len(ids) > 20 else "")

    parts = []
    if robots:
        parts.append(f"robots {names(robots)} localize on it")
    if mappers:
        parts.append(f"mapping sessions of {names(mappers)} build it")
    return (
        f"map {map_id!r} is in use: {'; '.join(parts)}. Give those robots another map and "
        "finish or cancel the mapping sessions first, or force the deletion (force=true), "
        "which cancels the mapping sessions and leaves the robots unbound (no map, no pose) "
        "until they are given a map."
    )


def _valid_room(record: MapRecord) -> bounds.Room | None:
    """The map's declared room if it is within today's bounds, else None."""
    try:
        return check_room("map.room", record.room)
    except InvalidRecord:
        return None


def _screen(
    record: MapRecord, landmarks: list[LandmarkRecord], beacons: list[BeaconRecord]
) -> tuple[bounds.Room | None, list[LandmarkRecord], list[BeaconRecord], list[StoredProblem]]:
    """Split a stored map into what the filters may use and what breaks the bounds: the
    declared room (None if absent or invalid), the valid landmarks and beacons (beacons
    also within the room plus its margin), and one problem per bad record."""
    problems: list[StoredProblem] = []

    def problem(kind: ProblemKind, rid: object, err: InvalidRecord) -> None:
        why = str(err)
        if err.field is not None:
            why = why.removeprefix(f"{err.field}: ")
        problems.append(
            StoredProblem(
                map_id=record.id, kind=kind, record_id=str(rid)[:64], field=err.field, why=why
            )
        )

    room = _valid_room(record)
    err = record_problem(record)
    if err is not None:
        problem("map", record.id, err)
    room_reported = err is not None and (err.field or "").startswith("map.room")
    if record.room is not None and room is None and not room_reported:
        try:  # a bad name hides a bad room from record_problem: report the room too
            check_room("map.room", record.room)
        except InvalidRecord as room_err:
            problem("map", record.id, room_err)
    good_landmarks = []
    for lm in landmarks:
        err = record_problem(lm)
        if err is None:
            good_landmarks.append(lm)
        else:
            problem("landmark", lm.id, err)
    good_beacons = []
    for b in beacons:
        err = record_problem(b)
        if err is None and room is not None:
            try:
                bounds.check_in_room("beacon.position", (b.x, b.y), room)
            except bounds.BoundsError as out:
                err = InvalidRecord(str(out), field=out.field)
        if err is None:
            good_beacons.append(b)
        else:
            problem("beacon", b.id, err)
    return room, good_landmarks, good_beacons, problems


def _or_nan(value: float | None) -> float:
    return float("nan") if value is None else float(value)
