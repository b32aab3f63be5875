"""The map store: records, errors, atomicity, revisions, durability and concurrency.

The ``store`` and ``backend`` tests run on both backends (tests/store_backends.py): real
SQLite files in ``tmp_path`` (plus one ``":memory:"`` check), and a database of its own on
the session's PostgreSQL server (the ``pg_server`` fixture, tests/conftest.py). The tests
named ``sqlite`` check what only SQLite has (its file, pragmas and one-owner lock).
"""

from __future__ import annotations

import math
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.store import (
    SCHEMA_VERSION,
    BeaconRecord,
    Conflict,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    SchemaVersionError,
    SqliteStore,
    Store,
    StoreError,
)
from server.store.sqlite import MIGRATIONS, StoreLocked
from tests.store_backends import BACKENDS, Backend, make_backend, module_of

ROOT = Path(__file__).resolve().parents[1]

# Untyped aliases for building records from loosely typed input (numpy scalars, arrays,
# wrong types) on purpose: the records normalize or reject it at run time.
LooseMap: Any = MapRecord
LooseLandmark: Any = LandmarkRecord


@pytest.fixture
def db_path(tmp_path: Path) -> Path:
    return tmp_path / "beaconloc.db"


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Backend:
    """A fresh database of each backend (PostgreSQL: skipped, saying why, without one)."""
    pg = request.getfixturevalue("pg_server") if request.param == "postgres" else None
    return make_backend(request.param, tmp_path, pg)


@pytest.fixture
def store(backend: Backend) -> Iterator[Store]:
    s = backend.open()
    yield s
    s.close()


@pytest.fixture
def sqlite_store(db_path: Path) -> Iterator[SqliteStore]:
    s = SqliteStore(db_path)
    yield s
    s.close()


def lab(map_id: str = "lab", **kw: Any) -> MapRecord:
    return MapRecord(id=map_id, name=kw.pop("name", "Lab"), **kw)


def beacon(bid: str = "b1", **kw: Any) -> BeaconRecord:
    fields: dict[str, Any] = {"x": 1.0, "y": 2.0, "radius": 1.5, "kind": "ir"}
    fields.update(kw)
    return BeaconRecord(id=bid, **fields)


def landmarks(ids: range | list[int], dx: float = 0.0) -> list[LandmarkRecord]:
    return [
        LandmarkRecord(id=i, x=float(i) + dx, y=-float(i), cov=(0.01, 0.0, 0.0, 0.02)) for i in ids
    ]


def run_child(code: str, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), *args],
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
        check=False,
    )


# --------------------------------------------------------------------------- maps


def test_the_store_satisfies_the_store_protocol(store: Store) -> None:
    assert isinstance(store, Store)
    assert store.ping()
    assert store.schema_version() == SCHEMA_VERSION == 3


def test_map_crud_and_store_set_timestamps(store: Store) -> None:
    before = time.time()
    created = store.create_map(
        lab(room=(0, 0, 12.5, 8), source="scenarios/lab.json", created_at=5.0, updated_at=6.0)
    )
    after = time.time()
    # Timestamps come from the store's clock, not from the caller's record.
    assert before <= created.created_at <= after
    assert created.updated_at == created.created_at
    assert created.room == (0.0, 0.0, 12.5, 8.0)
    assert created.frame == "world"
    assert store.get_map("lab") == created
    assert store.count_maps() == 1
    assert store.list_maps() == [created]

    renamed = store.update_map("lab", name="Lab (east wing)")
    assert renamed.name == "Lab (east wing)"
    assert renamed.room == created.room  # None leaves the room unchanged
    assert renamed.created_at == created.created_at
    assert renamed.updated_at >= created.updated_at
    moved = store.update_map("lab", room=(-1, -1, 3, 4))
    assert moved.name == "Lab (east wing)" and moved.room == (-1.0, -1.0, 3.0, 4.0)
    assert store.get_map("lab") == moved
    assert store.update_map("lab") == moved  # nothing to change: no write

    store.delete_map("lab")
    assert store.count_maps() == 0
    with pytest.raises(NotFound, match="map 'lab' not found"):
        store.get_map("lab")


def test_map_without_room_roundtrips(store: Store) -> None:
    store.create_map(lab(name=""))
    got = store.get_map("lab")
    assert got.room is None and got.name == ""
    assert store.update_map("lab", name="x").room is None


def test_map_conflict_and_not_found_messages(store: Store) -> None:
    store.create_map(lab())
    with pytest.raises(Conflict, match="map 'lab' already exists"):
        store.create_map(lab(name="another"))
    assert store.get_map("lab").name == "Lab"
    for call in (
        lambda: store.get_map("nope"),
        lambda: store.delete_map("nope"),
        lambda: store.update_map("nope", name="x"),
        lambda: store.revision("nope"),
        lambda: store.get_landmarks("nope"),
        lambda: store.count_landmarks("nope"),
        lambda: store.replace_landmarks("nope", []),
        lambda: store.add_landmarks("nope", landmarks(range(2))),
        lambda: store.create_beacon("nope", beacon()),
        lambda: store.list_beacons("nope"),
        lambda: store.count_beacons("nope"),
        lambda: store.get_beacon("nope", "b1"),
    ):
        with pytest.raises(NotFound, match="map 'nope' not found"):
            call()


def test_update_map_validates(store: Store) -> None:
    store.create_map(lab(room=(0, 0, 1, 1)))
    with pytest.raises(InvalidRecord, match=r"map\.room: needs xmin < xmax") as err:
        store.update_map("lab", room=(2, 0, 1, 1))
    assert err.value.field == "map.room"
    with pytest.raises(InvalidRecord, match=r"map\.name: must be a string"):
        store.update_map("lab", name=3)  # type: ignore[arg-type]
    assert store.get_map("lab").room == (0.0, 0.0, 1.0, 1.0)


def test_list_maps_pagination_orders_by_id(store: Store) -> None:
    ids = [f"m{k:02d}" for k in range(25)] + ["A", "Z_last", "a-first"]
    for mid in reversed(ids):
        store.create_map(lab(mid))
    expected = sorted(ids)  # code-point order, as Python sorts str
    pages = [store.list_maps(limit=10, offset=o) for o in range(0, 40, 10)]
    assert [len(p) for p in pages] == [10, 10, 8, 0]
    assert [m.id for p in pages for m in p] == expected
    assert [m.id for m in store.list_maps()] == expected
    assert store.list_maps(limit=0) == []
    assert [m.id for m in store.list_maps(limit=3, offset=26)] == expected[26:]
    assert store.count_maps() == len(ids)
    with pytest.raises(InvalidRecord, match="limit: must be an integer >= 0"):
        store.list_maps(limit=-1)
    with pytest.raises(InvalidRecord, match="offset: must be an integer >= 0"):
        store.list_maps(offset=-5)


def test_delete_map_cascades_to_landmarks_and_beacons(store: Store, backend: Backend) -> None:
    store.create_map(lab())
    store.create_map(lab("other"))
    store.replace_landmarks("lab", landmarks(range(5)))
    store.create_beacon("lab", beacon("b1"))
    store.create_beacon("lab", beacon("b2"))
    store.replace_landmarks("other", landmarks(range(3)))
    store.create_beacon("other", beacon("b1"))

    store.delete_map("lab")

    count = "SELECT count(*) FROM {} WHERE map_id = ?"
    assert backend.raw(count.format("landmarks"), ("lab",))[0][0] == 0
    assert backend.raw(count.format("beacons"), ("lab",))[0][0] == 0
    assert backend.raw(count.format("landmarks"), ("other",))[0][0] == 3
    store.create_map(lab())  # the same id again starts empty
    assert store.get_landmarks("lab") == []
    assert store.list_beacons("lab") == []
    assert store.count_beacons("other") == 1 and store.count_landmarks("other") == 3


# --------------------------------------------------------------------------- landmarks


def test_landmark_crud(store: Store) -> None:
    store.create_map(lab())
    batch = [
        LooseLandmark(id=7, x=1.5, y=-2.0, z=0.3, cov=np.array([[0.1, 0.01], [0.01, 0.2]])),
        LandmarkRecord(id=2**63 - 1, x=0, y=0, observations=12, descriptor=b"\x00\xffde" * 32),
        LooseLandmark(id=0, x=np.float32(3.25), y=np.int64(4), descriptor=bytearray(b"ab" * 64)),
    ]
    assert store.replace_landmarks("lab", batch) == 3
    got = store.get_landmarks("lab")
    assert [lm.id for lm in got] == [0, 7, 2**63 - 1]  # ordered by id
    assert got[0] == LandmarkRecord(id=0, x=3.25, y=4.0, descriptor=b"ab" * 64)
    assert got[1] == LandmarkRecord(id=7, x=1.5, y=-2.0, z=0.3, cov=(0.1, 0.01, 0.01, 0.2))
    assert got[2].observations == 12 and got[2].descriptor == b"\x00\xffde" * 32
    assert got[2].z is None and got[2].cov is None
    assert all(type(v) is float for lm in got for v in (lm.x, lm.y))
    assert store.count_landmarks("lab") == 3

    assert store.add_landmarks("lab", landmarks([1, 2])) == 2
    assert store.add_landmarks("lab", []) == 0
    assert [lm.id for lm in store.get_landmarks("lab")] == [0, 1, 2, 7, 2**63 - 1]

    assert store.replace_landmarks("lab", landmarks(range(10, 13))) == 3
    assert store.get_landmarks("lab") == landmarks(range(10, 13))
    assert store.replace_landmarks("lab", []) == 0
    assert store.count_landmarks("lab") == 0


def test_add_landmarks_conflict_is_atomic_and_names_ids(store: Store) -> None:
    store.create_map(lab())
    store.replace_landmarks("lab", landmarks([1, 2, 3]))
    rev = store.revision("lab")
    with pytest.raises(Conflict, match=r"map 'lab' already has landmark id\(s\) 2, 3") as err:
        store.add_landmarks("lab", landmarks([10, 2, 11, 3]))
    assert "nothing was added" in str(err.value)
    assert [lm.id for lm in store.get_landmarks("lab")] == [1, 2, 3]
    assert store.revision("lab") == rev


def test_add_landmarks_finds_conflicts_in_every_chunk_of_a_large_batch(store: Store) -> None:
    """The id check looks ids up IN_CHUNK at a time: a conflict in a later chunk counts."""
    from server.store.sql import IN_CHUNK

    store.create_map(lab())
    store.replace_landmarks("lab", landmarks([5, 2 * IN_CHUNK + 7]))
    batch = landmarks(range(10, 10 + 3 * IN_CHUNK))  # 2 * IN_CHUNK + 7 is in the third chunk
    with pytest.raises(Conflict, match=rf"landmark id\(s\) {2 * IN_CHUNK + 7} \(1 in all\)"):
        store.add_landmarks("lab", batch)
    assert store.count_landmarks("lab") == 2
    assert store.add_landmarks("lab", landmarks(range(10, 10 + IN_CHUNK + 1))) == IN_CHUNK + 1


def test_replace_landmarks_invalid_batch_keeps_old_landmarks(store: Store) -> None:
    store.create_map(lab())
    old = landmarks(range(5))
    store.replace_landmarks("lab", old)
    rev = store.revision("lab")

    with pytest.raises(InvalidRecord, match=r"landmarks\[3\]\.id: duplicate landmark id 1"):
        store.replace_landmarks("lab", landmarks([100, 1, 101, 1]))
    # A record altered behind the frozen dataclass's back is re-validated by the store.
    tampered = LandmarkRecord(id=9, x=0.0, y=0.0)
    object.__setattr__(tampered, "x", math.nan)
    with pytest.raises(InvalidRecord, match=r"landmark\.x: must be finite"):
        store.replace_landmarks("lab", [*landmarks(range(50, 60)), tampered])
    with pytest.raises(InvalidRecord, match=r"landmarks\[1\]: must be a LandmarkRecord"):
        store.replace_landmarks("lab", [old[0], {"id": 1}])  # type: ignore[list-item]

    assert store.get_landmarks("lab") == old
    assert store.revision("lab") == rev


def test_replace_landmarks_failure_inside_the_transaction_rolls_back(
    store: Store, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A failure after the old rows were deleted (mid-transaction) still leaves them intact."""
    store.create_map(lab())
    old = landmarks(range(5))
    store.replace_landmarks("lab", old)
    backend_mod = module_of(store)
    real_row = backend_mod._landmark_row

    def exploding_row(map_id: str, lm: LandmarkRecord) -> tuple[Any, ...]:
        if lm.id == 103:
            raise RuntimeError("disk on fire")
        return real_row(map_id, lm)

    monkeypatch.setattr(backend_mod, "_landmark_row", exploding_row)
    with pytest.raises(RuntimeError, match="disk on fire"):
        store.replace_landmarks("lab", landmarks(range(100, 110)))
    monkeypatch.undo()
    assert store.get_landmarks("lab") == old
    store.add_landmarks("lab", landmarks([5]))  # the store is still usable
    assert store.count_landmarks("lab") == 6


# --------------------------------------------------------------------------- beacons


def test_beacon_crud(store: Store) -> None:
    store.create_map(lab())
    t0 = time.time()
    ir = store.create_beacon("lab", beacon("door", x=0.5, y=1, radius=2, created_at=1.0))
    radio = store.create_beacon(
        "lab",
        beacon(
            "ap-1",
            z=2.5,
            kind="radio",
            tx_power_dbm=-45,
            path_loss_exponent=2.2,
            sigma_db=4,
        ),
    )
    assert ir.created_at >= t0 and ir.updated_at == ir.created_at
    assert ir.x == 0.5 and ir.radius == 2.0 and ir.kind == "ir" and ir.tx_power_dbm is None
    assert store.get_beacon("lab", "door") == ir
    assert store.get_beacon("lab", "ap-1") == radio
    assert radio.tx_power_dbm == -45.0 and radio.path_loss_exponent == 2.2 and radio.z == 2.5
    assert store.list_beacons("lab") == [radio, ir]  # ordered by id
    assert store.count_beacons("lab") == 2

    moved = store.update_beacon("lab", "ap-1", x=3, y=4, sigma_db=None, radius=5)
    assert (moved.x, moved.y, moved.radius, moved.sigma_db) == (3.0, 4.0, 5.0, None)
    assert moved.tx_power_dbm == -45.0  # untouched fields keep their values
    assert moved.created_at == radio.created_at and moved.updated_at >= radio.updated_at
    assert store.get_beacon("lab", "ap-1") == moved
    assert store.update_beacon("lab", "ap-1") == moved

    store.delete_beacon("lab", "door")
    assert store.count_beacons("lab") == 1
    with pytest.raises(NotFound, match="beacon 'door' not found in map 'lab'"):
        store.get_beacon("lab", "door")
    with pytest.raises(NotFound, match="beacon 'door' not found in map 'lab'"):
        store.delete_beacon("lab", "door")
    with pytest.raises(NotFound, match="beacon 'ghost' not found in map 'lab'"):
        store.update_beacon("lab", "ghost", x=1)


def test_beacon_conflict_and_same_id_in_two_maps(store: Store) -> None:
    store.create_map(lab())
    store.create_map(lab("hall"))
    store.create_beacon("lab", beacon("b1"))
    with pytest.raises(Conflict, match="beacon 'b1' already exists in map 'lab'"):
        store.create_beacon("lab", beacon("b1", x=9))
    assert store.get_beacon("lab", "b1").x == 1.0
    store.create_beacon("hall", beacon("b1", x=9))  # ids are unique per map only
    assert store.get_beacon("hall", "b1").x == 9.0


def test_update_beacon_validates_and_leaves_the_record_alone(store: Store) -> None:
    store.create_map(lab())
    original = store.create_beacon("lab", beacon())
    rev = store.revision("lab")
    cases: list[tuple[dict[str, Any], str]] = [
        ({"radius": 0}, r"beacon\.radius: must be > 0"),
        ({"radius": -1.0}, r"beacon\.radius: must be > 0"),
        ({"kind": "uwb"}, r"beacon\.kind: must be 'ir' or 'radio', got 'uwb'"),
        ({"x": math.inf}, r"beacon\.x: must be finite"),
        ({"y": "3"}, r"beacon\.y: must be a real number, got str"),
        ({"sigma_db": 0.0}, r"beacon\.sigma_db: must be > 0"),
        ({"path_loss_exponent": -2}, r"beacon\.path_loss_exponent: must be > 0"),
        ({"id": "b2"}, r"beacon\.id: cannot be changed by update_beacon"),
        ({"created_at": 0.0}, r"beacon\.created_at: cannot be changed"),
        ({"colour": "red"}, r"beacon\.colour: cannot be changed .*updatable: kind, path_loss"),
    ]
    for changes, message in cases:
        with pytest.raises(InvalidRecord, match=message):
            store.update_beacon("lab", "b1", **changes)
    assert store.get_beacon("lab", "b1") == original
    assert store.revision("lab") == rev


def test_list_beacons_pagination(store: Store) -> None:
    store.create_map(lab())
    ids = [f"b{k:03d}" for k in range(23)]
    for bid in reversed(ids):
        store.create_beacon("lab", beacon(bid))
    pages = [store.list_beacons("lab", limit=5, offset=o) for o in range(0, 25, 5)]
    assert [len(p) for p in pages] == [5, 5, 5, 5, 3]
    assert [b.id for p in pages for b in p] == ids
    assert len(store.list_beacons("lab")) == 23
    assert store.list_beacons("lab", offset=23) == []
    with pytest.raises(InvalidRecord, match="limit"):
        store.list_beacons("lab", limit=-1)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("make", "field", "why"),
    [
        (lambda: LooseMap(id="", name="x"), "map.id", "must match"),
        (lambda: LooseMap(id="a" * 65, name="x"), "map.id", "must match"),
        (lambda: LooseMap(id="lab 1", name="x"), "map.id", "'lab 1'"),
        (lambda: LooseMap(id="lab\n", name="x"), "map.id", "must match"),
        (lambda: LooseMap(id=5, name="x"), "map.id", "must be a string, got int"),
        (lambda: LooseMap(id="m", name="x", frame=""), "map.frame", "must not be empty"),
        (lambda: LooseMap(id="m", name="x", room=(0, 0, 0, 1)), "map.room", "xmin < xmax"),
        (lambda: LooseMap(id="m", name="x", room=(0, 2, 1, 1)), "map.room", "ymin < ymax"),
        (lambda: LooseMap(id="m", name="x", room=(0, 0, 1)), "map.room", "4 numbers, got 3"),
        (
            lambda: LooseMap(id="m", name="x", room=(0, 0, math.nan, 1)),
            "map.room[2]",
            "finite",
        ),
        (lambda: LooseLandmark(id=-1, x=0, y=0), "landmark.id", "must be in [0, 2**63-1]"),
        (lambda: LooseLandmark(id=2**63, x=0, y=0), "landmark.id", "must be in"),
        (lambda: LooseLandmark(id=True, x=0, y=0), "landmark.id", "must be an integer"),
        (lambda: LooseLandmark(id=1.0, x=0, y=0), "landmark.id", "must be an integer"),
        (lambda: LooseLandmark(id=1, x=math.nan, y=0), "landmark.x", "finite"),
        (lambda: LooseLandmark(id=1, x=0, y=0, z=-math.inf), "landmark.z", "finite"),
        (
            lambda: LooseLandmark(id=1, x=0, y=0, cov=(1, 0.5, 0.4, 1)),
            "landmark.cov",
            "symmetric",
        ),
        (lambda: LooseLandmark(id=1, x=0, y=0, cov=(-1, 0, 0, 1)), "landmark.cov", ">= 0"),
        (lambda: LooseLandmark(id=1, x=0, y=0, cov=[1, 0, 0]), "landmark.cov", "4 numbers"),
        (lambda: LooseLandmark(id=1, x=0, y=0, observations=-1), "landmark.observations", ">= 0"),
        (lambda: LooseLandmark(id=1, x=0, y=0, descriptor="ab"), "landmark.descriptor", "bytes"),
        (lambda: beacon("b/1"), "beacon.id", "must match"),
        (lambda: beacon(radius=0.0), "beacon.radius", "must be > 0, got 0.0"),
        (lambda: beacon(radius=math.nan), "beacon.radius", "finite"),
        (lambda: beacon(kind="IR"), "beacon.kind", "must be 'ir' or 'radio'"),
        (lambda: beacon(x=None), "beacon.x", "real number, got NoneType"),
        (lambda: beacon(tx_power_dbm=math.inf), "beacon.tx_power_dbm", "finite"),
        (lambda: beacon(sigma_db=-3.0), "beacon.sigma_db", "must be > 0"),
    ],
)
def test_records_validate_fields_with_helpful_messages(
    make: Callable[[], object], field: str, why: str
) -> None:
    with pytest.raises(InvalidRecord) as err:
        make()
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert why in str(err.value)
    assert isinstance(err.value, ValueError) and isinstance(err.value, StoreError)


def test_records_are_frozen_and_keyword_only() -> None:
    rec = beacon()
    with pytest.raises(AttributeError):
        rec.x = 3.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        LandmarkRecord(1, 0.0, 0.0)  # type: ignore[call-arg]


def test_store_revalidates_tampered_beacon(store: Store) -> None:
    store.create_map(lab())
    rec = beacon()
    object.__setattr__(rec, "radius", -2.0)
    with pytest.raises(InvalidRecord, match=r"beacon\.radius"):
        store.create_beacon("lab", rec)
    assert store.count_beacons("lab") == 0


# --------------------------------------------------------------------------- revision


def test_revision_increases_on_every_change_and_not_on_reads(store: Store) -> None:
    store.create_map(lab())
    store.create_map(lab("other"))
    revs = [store.revision("lab")]

    def changed() -> None:
        revs.append(store.revision("lab"))
        assert revs[-1] > revs[-2], revs

    def unchanged() -> None:
        assert store.revision("lab") == revs[-1]

    store.create_beacon("lab", beacon("b1"))
    changed()
    store.update_beacon("lab", "b1", radius=3.0)
    changed()
    store.replace_landmarks("lab", landmarks(range(3)))
    changed()
    store.add_landmarks("lab", landmarks([5]))
    changed()
    store.replace_landmarks("lab", [])
    changed()
    store.update_map("lab", room=(0, 0, 4, 4))
    changed()
    store.delete_beacon("lab", "b1")
    changed()

    store.get_map("lab")
    store.list_maps()
    store.count_maps()
    store.get_landmarks("lab")
    store.count_landmarks("lab")
    store.list_beacons("lab")
    store.count_beacons("lab")
    store.add_landmarks("lab", [])
    store.update_map("lab")
    with pytest.raises(NotFound):
        store.get_beacon("lab", "b1")
    unchanged()
    store.create_beacon("other", beacon("b1"))  # another map's change
    store.replace_landmarks("other", landmarks(range(2)))
    unchanged()

    # Deleting and re-creating a map never repeats an earlier revision.
    store.delete_map("lab")
    store.create_map(lab())
    assert store.revision("lab") > revs[-1]


# --------------------------------------------------------------------------- durability


def _populate(s: Store) -> None:
    s.create_map(lab(room=(0, 0, 10, 6), source="scenarios/lab.json"))
    s.create_map(lab("hall", name="Hall"))
    s.replace_landmarks("lab", landmarks(range(40)))
    for k in range(10):
        s.create_beacon("lab", beacon(f"b{k}", x=k, kind="radio" if k % 2 else "ir"))
    s.update_beacon("lab", "b3", radius=4.0)
    s.delete_beacon("lab", "b4")


def test_every_acknowledged_write_survives_close_and_reopen(backend: Backend) -> None:
    with backend.open() as s:
        _populate(s)
        snapshot = (
            s.list_maps(),
            s.get_landmarks("lab"),
            s.list_beacons("lab"),
            s.revision("lab"),
        )
    with backend.open() as s:
        again = (s.list_maps(), s.get_landmarks("lab"), s.list_beacons("lab"), s.revision("lab"))
        assert again == snapshot
        assert s.get_beacon("lab", "b3").radius == 4.0
        assert s.count_beacons("lab") == 9


def test_sqlite_durability_settings(sqlite_store: SqliteStore) -> None:
    store = sqlite_store
    conn = store._conn
    assert conn is not None
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert conn.execute("PRAGMA busy_timeout").fetchone()[0] == 5000
    store.create_map(lab())
    assert not conn.in_transaction  # the method returned after COMMIT


def test_second_process_writes_while_first_has_the_database_open(backend: Backend) -> None:
    with backend.open() as s:
        s.create_map(lab())
        s.replace_landmarks("lab", landmarks(range(3)))
        rev = s.revision("lab")
        assert s.get_landmarks("lab")  # the first process has read (and holds) the file
        child = run_child(
            """
            import sys
            from server.store import BeaconRecord, LandmarkRecord, open_database
            with open_database(sys.argv[1]) as s:
                s.create_beacon("lab", BeaconRecord(id="from-child", x=4, y=5, radius=2,
                                                    kind="radio", sigma_db=2.5))
                s.add_landmarks("lab", [LandmarkRecord(id=99, x=1, y=2)])
                print(s.revision("lab"))
            """,
            backend.target,
        )
        assert child.returncode == 0, child.stderr
        got = s.get_beacon("lab", "from-child")
        assert (got.x, got.y, got.radius, got.kind, got.sigma_db) == (4.0, 5.0, 2.0, "radio", 2.5)
        assert [lm.id for lm in s.get_landmarks("lab")] == [0, 1, 2, 99]
        assert s.revision("lab") == int(child.stdout) > rev
        s.create_beacon("lab", beacon("from-parent"))  # and the first can still write
    with backend.open() as s:
        assert [b.id for b in s.list_beacons("lab")] == ["from-child", "from-parent"]


CRASH_CHILD = """
import sys
from server.store import BeaconRecord, open_database
s = open_database(sys.argv[1])
for k in range(200):
    bid = f"b{k:03d}"
    s.create_beacon("lab", BeaconRecord(id=bid, x=k * 0.1, y=1.0, radius=1.0, kind="ir"))
    print(bid, flush=True)  # acknowledged: create_beacon has returned
"""


def test_sigkill_mid_way_loses_no_acknowledged_write(backend: Backend) -> None:
    with backend.open() as s:
        s.create_map(lab())
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen(
        [sys.executable, "-c", CRASH_CHILD, backend.target],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    assert child.stdout is not None
    acknowledged: list[str] = []
    try:
        for line in child.stdout:
            acknowledged.append(line.strip())
            if len(acknowledged) == 60:
                child.send_signal(signal.SIGKILL)
                break
        acknowledged += [line.strip() for line in child.stdout]  # lines already in the pipe
    finally:
        child.wait(timeout=120)
        child.stdout.close()
        assert child.stderr is not None
        err = child.stderr.read()
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL, f"child was not killed mid-way: {err}"
    assert 60 <= len(acknowledged) < 200

    if backend.name == "sqlite":
        assert backend.raw("PRAGMA integrity_check")[0][0] == "ok"
    with backend.open() as s:
        stored = [b.id for b in s.list_beacons("lab")]
    assert set(acknowledged) <= set(stored), sorted(set(acknowledged) - set(stored))
    # Writes happen in order, so what is stored is a prefix (at most one unacknowledged extra).
    assert stored == [f"b{k:03d}" for k in range(len(stored))]
    assert len(stored) - len(acknowledged) <= 1


# --------------------------------------------------------------------------- schema


def test_newer_schema_version_is_refused_with_a_clear_message(backend: Backend) -> None:
    with backend.open() as s:
        s.create_map(lab())
    backend.set_version(7)
    with pytest.raises(SchemaVersionError) as err:
        backend.open()
    message = str(err.value)
    assert backend.where in message
    assert (
        "schema version 7" in message
        and f"up to {SCHEMA_VERSION}" in message
        and "newer" in message
    )
    assert backend.stored_version() == 7  # left untouched


def test_migration_hook_applies_missing_steps_in_order(backend: Backend) -> None:
    with backend.open() as s:
        s.create_map(lab())
        s.create_beacon("lab", beacon())
    v3 = (
        *backend.migrations,
        ("ALTER TABLE beacons ADD COLUMN note TEXT",),
        ("UPDATE beacons SET note = 'v3:' || id", "CREATE INDEX beacons_note ON beacons(note)"),
    )
    with backend.open(migrations=v3) as s:
        assert s.schema_version() == SCHEMA_VERSION + 2
        assert s.get_beacon("lab", "b1").radius == 1.5  # data kept
    assert backend.raw("SELECT note FROM beacons") == [("v3:b1",)]
    with backend.open(migrations=v3) as s:  # already current: nothing re-applied
        assert s.schema_version() == SCHEMA_VERSION + 2
    with pytest.raises(SchemaVersionError, match=f"schema version {SCHEMA_VERSION + 2}"):
        backend.open()


def test_failed_migration_leaves_the_previous_version(backend: Backend) -> None:
    backend.open().close()
    broken = (*backend.migrations, ("CREATE TABLE extra (a INTEGER)", "THIS IS NOT SQL"))
    with pytest.raises(StoreError, match="schema migration failed"):
        backend.open(migrations=broken)
    with backend.open() as s:
        assert s.schema_version() == SCHEMA_VERSION
    tables = backend.tables()
    assert "extra" not in tables and "landmarks" in tables


def test_sqlite_a_file_that_is_not_a_database_is_refused(tmp_path: Path) -> None:
    bogus = tmp_path / "notes.db"
    bogus.write_bytes(b"this is not a database, just some text" * 100)
    with pytest.raises(StoreError, match="as a SQLite database"):
        SqliteStore(bogus)


# --------------------------------------------------------------------------- lifecycle


def test_sqlite_parent_directories_are_created_and_memory_works(tmp_path: Path) -> None:
    nested = tmp_path / "a" / "b" / "maps.db"
    with SqliteStore(str(nested)) as s:
        s.create_map(lab())
    assert nested.exists()
    with SqliteStore(":memory:") as m:
        m.create_map(lab())
        m.replace_landmarks("lab", landmarks(range(4)))
        assert m.count_landmarks("lab") == 4
        assert m.ping()


def test_closed_store_refuses_calls(store: Store) -> None:
    store.create_map(lab())
    store.close()
    store.close()  # idempotent
    assert store.ping() is False
    with pytest.raises(StoreError, match="is closed"):
        store.get_map("lab")
    with pytest.raises(StoreError, match="is closed"):
        store.create_map(lab("x"))
    with pytest.raises(StoreError, match="is closed"):
        store.schema_version()


# --------------------------------------------------------------------------- concurrency


@pytest.mark.parametrize("shared", [True, False], ids=["one-store", "store-per-thread"])
def test_concurrent_writes_from_four_threads_all_land(backend: Backend, shared: bool) -> None:
    """Four threads write at once, through one store or through four stores on one database."""
    first = backend.open()
    first.create_map(lab())
    rev0 = first.revision("lab")
    stores = [first] * 4 if shared else [first, *(backend.open() for _ in range(3))]
    errors: list[BaseException] = []
    start = threading.Barrier(4)

    def work(t: int) -> None:
        s = stores[t]
        try:
            start.wait()
            for k in range(25):
                s.create_beacon("lab", beacon(f"t{t}-b{k:02d}", x=t, y=k))
                s.add_landmarks("lab", landmarks([t * 1000 + k]))
                s.revision("lab")
                s.list_beacons("lab", limit=5)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout=60)
    try:
        assert not errors, errors
        assert first.count_beacons("lab") == 100
        assert first.count_landmarks("lab") == 100
        expected = {f"t{t}-b{k:02d}" for t in range(4) for k in range(25)}
        assert {b.id for b in first.list_beacons("lab")} == expected
        assert first.revision("lab") == rev0 + 200  # one step per change, none lost
    finally:
        for s in set(stores):
            s.close()


# --------------------------------------------------------------------------- bounds (issue 11)


@pytest.mark.parametrize(
    ("make", "field", "why"),
    [
        (lambda: beacon(kind="radio", tx_power_dbm=-1e308), "beacon.tx_power_dbm", ">= -100 dBm"),
        (
            lambda: beacon(kind="radio", path_loss_exponent=1e308),
            "beacon.path_loss_exponent",
            "<= 6",
        ),
        (lambda: beacon(kind="radio", sigma_db=1e-300), "beacon.sigma_db", ">= 0.1 dB"),
        (lambda: beacon(radius=1e299), "beacon.radius", "must be <= 100 m, got 1e+299"),
        (lambda: beacon(radius=-5.0), "beacon.radius", "must be > 0"),
        (lambda: beacon(x=1e308), "beacon.x", "must be <= 10000 m"),
        (lambda: beacon(z=-2e4), "beacon.z", "must be >= -10000 m"),
        (
            lambda: LooseLandmark(id=1, x=0, y=0, observations=2**63),
            "landmark.observations",
            "2**63-1",
        ),
        (lambda: LooseLandmark(id=1, x=0, y=0, descriptor=b"abc"), "landmark.descriptor", "got 3"),
        (
            lambda: LooseLandmark(id=1, x=0, y=0, cov=(1e12, 1e3, 0.0, 1e12)),
            "landmark.cov",
            "variance",
        ),
        (
            lambda: LooseLandmark(id=1, x=0, y=0, cov=(1e6, 1.0, 0.0, 1e6)),
            "landmark.cov",
            "symmetric",
        ),
        (
            lambda: LooseLandmark(id=1, x=0, y=0, cov=(1.0, 2.0, 2.0, 1.0)),
            "landmark.cov",
            "positive semi-definite",
        ),
        (lambda: LooseLandmark(id=1, x=1e300, y=0), "landmark.x", "10000"),
        (lambda: lab(name="n" * 10_000_000), "map.name", "at most 200 characters"),
        (lambda: lab(source="s" * 1001), "map.source", "at most 1000 characters"),
        (lambda: lab(frame="f" * 65), "map.frame", "at most 64 characters"),
        (lambda: lab(room=(-1e308, -1e308, 1e308, 1e308)), "map.room[0]", "10000"),
    ],
)
def test_records_hold_the_physical_and_storage_bounds(
    make: Callable[[], object], field: str, why: str
) -> None:
    with pytest.raises(InvalidRecord) as err:
        make()
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}: ")
    assert why in str(err.value)


def test_records_accept_values_at_the_bounds() -> None:
    b = beacon(kind="radio", tx_power_dbm=30, path_loss_exponent=1, sigma_db=20, radius=100)
    assert (b.tx_power_dbm, b.path_loss_exponent, b.sigma_db, b.radius) == (30.0, 1.0, 20.0, 100.0)
    lm = LandmarkRecord(id=1, x=-1e4, y=1e4, observations=2**63 - 1, descriptor=bytes(512))
    assert lm.observations == 2**63 - 1
    assert lab(name="n" * 200, room=(-1e4, -1e4, 1e4, 1e4)).room == (-1e4, -1e4, 1e4, 1e4)


def test_rows_an_older_version_stored_read_back_without_failing(backend: Backend) -> None:
    """A row that breaks today's bounds (written before them) is returned as stored, and
    ``record_problem`` says what is wrong with it."""
    from server.store.base import record_problem

    s = backend.open()
    s.create_map(lab(room=(0, 0, 10, 10)))
    s.close()
    backend.raw(
        "INSERT INTO beacons (map_id, id, x, y, radius, kind, tx_power_dbm, "
        "path_loss_exponent, sigma_db, created_at, updated_at) "
        "VALUES ('lab', 'old', 1, 2, 1e299, 'radio', -1e308, 1e308, 1e-300, 0, 0)"
    )
    backend.raw(
        "INSERT INTO landmarks (map_id, id, x, y, observations, descriptor) "
        "VALUES ('lab', 5, 0, 0, 3, ?)",
        (b"\x01\x02\x03",),
    )
    backend.raw("UPDATE maps SET name = ?", ("n" * 100_000,))
    with backend.open() as s:
        old = s.get_beacon("lab", "old")
        assert old.radius == 1e299 and s.list_beacons("lab") == [old]
        problem = record_problem(old)
        assert problem is not None and problem.field == "beacon.radius"
        (lm,) = s.get_landmarks("lab")
        assert lm.descriptor == b"\x01\x02\x03"
        assert getattr(record_problem(lm), "field", None) == "landmark.descriptor"
        m = s.get_map("lab")
        assert len(m.name) == 100_000 and s.list_maps() == [m]
        assert getattr(record_problem(m), "field", None) == "map.name"
        assert record_problem(s.get_map("lab")) is not None
        with pytest.raises(InvalidRecord, match=r"beacon\.radius"):  # a change must fix it
            s.update_beacon("lab", "old", x=3.0)
        fixed = s.update_beacon(
            "lab", "old", radius=5.0, tx_power_dbm=-40.0, path_loss_exponent=2.0, sigma_db=3.0
        )
        assert record_problem(fixed) is None


# --------------------------------------------------------------------------- ownership

OWNER_CHILD = """
import sys
from server.store import SqliteStore
s = SqliteStore(sys.argv[1], owner="child-server")
print("owning", flush=True)
sys.stdin.read()  # hold the lock until killed
"""


def test_sqlite_one_owner_per_database_and_a_killed_owner_leaves_no_lock(db_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    child = subprocess.Popen(
        [sys.executable, "-c", OWNER_CHILD, str(db_path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "owning"
        with pytest.raises(StoreLocked) as err:
            SqliteStore(db_path, owner="second-server")
        message = str(err.value)
        assert str(db_path) in message and f"pid={child.pid}" in message
        assert "owner=child-server" in message and "in use by another BeaconLoc server" in message
        assert isinstance(err.value, StoreError)  # callers that catch StoreError see it too
        with SqliteStore(db_path) as reader:  # tools and tests (no owner) still open it
            assert reader.count_maps() == 0
            reader.create_map(lab())
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        for f in (child.stdin, child.stdout, child.stderr):
            assert f is not None
            f.close()
    # kill -9 released it: the next owner starts, and its own close releases it again.
    with SqliteStore(db_path, owner="next-server") as s:
        assert [m.id for m in s.list_maps()] == ["lab"]
    with SqliteStore(db_path, owner="after-close") as s:
        assert s.count_maps() == 1
        with pytest.raises(StoreLocked, match="owner=after-close"):
            SqliteStore(db_path, owner="same-process-twice")
    assert Path(f"{db_path}.lock").exists()  # the lock file stays; the kernel's lock is gone


def test_sqlite_a_refused_owner_leaves_the_owners_lock_as_it_was(db_path: Path) -> None:
    lock = Path(f"{db_path}.lock")
    with SqliteStore(db_path, owner="first"):
        for _ in range(2):
            with pytest.raises(StoreLocked, match="owner=first"):
                SqliteStore(db_path, owner="second")
        assert lock.read_text() == f"pid={os.getpid()} owner=first\n"
    with SqliteStore(":memory:", owner="memory") as m:  # nothing to share, nothing locked
        m.create_map(lab())


# --------------------------------------------------------------------------- responsiveness


def test_sqlite_reads_of_other_maps_go_on_while_a_big_delete_is_in_progress(
    db_path: Path,
) -> None:
    """A reader thread completes reads of another map, and ``ping``, between the start and
    the end of a delete (held open by a progress handler until the reader says done)."""
    with SqliteStore(db_path) as s:
        s.create_map(lab("other"))
        s.replace_landmarks("other", landmarks(range(50)))
        s.create_map(lab("big"))
        s.replace_landmarks("big", landmarks(range(5000)))
        writer = s._conn
        assert writer is not None
        deleting, reader_done = threading.Event(), threading.Event()
        in_delete = threading.Event()
        read: list[int] = []
        pinged: list[bool] = []

        def trace(sql: str) -> None:
            if sql.startswith("DELETE FROM maps"):
                in_delete.set()

        def progress() -> int:
            if in_delete.is_set() and not deleting.is_set():
                deleting.set()
                reader_done.wait(timeout=60)  # the delete stays in progress meanwhile
            return 0

        def reader() -> None:
            if deleting.wait(timeout=60):
                read.append(len(s.get_landmarks("other")))
                read.append(s.count_maps())
                pinged.append(s.ping())
            reader_done.set()

        writer.set_trace_callback(trace)
        writer.set_progress_handler(progress, 100)
        t = threading.Thread(target=reader)
        t.start()
        try:
            s.delete_map("big")
        finally:
            writer.set_progress_handler(None, 0)
            writer.set_trace_callback(None)
            t.join(timeout=60)
        finished_before_delete_ended = reader_done.is_set() and read == [50, 2]
        assert deleting.is_set(), "the delete never ran"
        assert finished_before_delete_ended, read
        assert pinged == [True]
        assert s.count_maps() == 1 and s.count_landmarks("other") == 50


def test_a_map_created_with_its_landmarks_is_all_or_nothing(store: Store) -> None:
    made = store.create_map(lab("full"), landmarks(range(300)))
    assert made.id == "full" and store.count_landmarks("full") == 300
    bad = [*landmarks(range(10)), LooseLandmark(id=3, x=0.0, y=0.0)]  # id 3 twice
    with pytest.raises((InvalidRecord, StoreError)):
        store.create_map(lab("half"), bad)
    assert [m.id for m in store.list_maps()] == ["full"]  # no map without its landmarks


def test_sqlite_schema_1_files_are_migrated_keeping_every_row_and_foreign_key(
    db_path: Path,
) -> None:
    with SqliteStore(db_path, migrations=MIGRATIONS[:1]) as old:
        old.create_map(lab("lab", name="n" * 200))
        old.replace_landmarks("lab", landmarks(range(20)))
        old.create_beacon("lab", beacon())
        before = (old.list_maps(), old.get_landmarks("lab"), old.list_beacons("lab"))
        rev = old.revision("lab")
    with SqliteStore(db_path) as s:
        assert s.schema_version() == SCHEMA_VERSION
        assert (s.list_maps(), s.get_landmarks("lab"), s.list_beacons("lab")) == before
        assert s.revision("lab") == rev
        s.delete_map("lab")  # the cascade still holds after the rebuild
        raw = sqlite3.connect(db_path)
        try:
            assert raw.execute("SELECT count(*) FROM landmarks").fetchone()[0] == 0
            assert raw.execute("SELECT count(*) FROM beacons").fetchone()[0] == 0
            sql = raw.execute("SELECT sql FROM sqlite_master WHERE name = 'maps'").fetchone()[0]
            # A rowid table: the foreign-key check of a landmark insert reads the key's
            # index, never the map's row (a 10 MB name made each insert read 10 MB).
            assert "WITHOUT ROWID" not in sql
        finally:
            raw.close()
        with pytest.raises(NotFound):
            s.add_landmarks("lab", landmarks([1]))


def test_concurrent_reads_share_a_bounded_pool_of_connections(store: Store) -> None:
    store.create_map(lab())
    store.replace_landmarks("lab", landmarks(range(200)))
    max_readers = module_of(store).MAX_READERS
    n = max_readers * 3
    start = threading.Barrier(n)
    counts: list[int] = []
    errors: list[BaseException] = []

    def read() -> None:
        try:
            start.wait(timeout=60)
            for _ in range(5):
                counts.append(len(store.get_landmarks("lab")))
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=read) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors and counts == [200] * (5 * n), errors
    readers = store._readers  # type: ignore[attr-defined]
    assert len(readers) <= max_readers  # idle ones, kept for reuse
    store.close()
    assert store._readers == []  # type: ignore[attr-defined]
