"""A map's occupancy grid in the store, on both backends: the round trip is cell for cell,
a grid is bounded and validated on the way in (the map files' own rule), replacing one must
name its revision (no silent overwrite), and it goes with its map."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from server.protocol import gridfile
from server.store import (
    Conflict,
    GridRecord,
    InvalidRecord,
    MapRecord,
    NotFound,
    Stale,
    Store,
    StoreError,
)
from tests.store_backends import BACKENDS, Backend, make_backend


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest, tmp_path: Path) -> Backend:
    pg = request.getfixturevalue("pg_server") if request.param == "postgres" else None
    return make_backend(request.param, tmp_path, pg)


@pytest.fixture
def store(backend: Backend) -> Iterator[Store]:
    s = backend.open()
    s.create_map(MapRecord(id="lab", name="Lab"))
    yield s
    s.close()


def grid(h: int = 30, w: int = 40, seed: int = 0, *, mode: str = "trinary") -> GridRecord:
    rng = np.random.default_rng(seed)
    values = np.array([-1, 0, 100] if mode == "trinary" else list(range(-1, 101)), np.int8)
    cells = rng.choice(values, size=(h, w)).astype(np.int8)
    return GridRecord.from_grid(
        gridfile.GridMap(cells=cells, resolution=0.05, origin=(-1.0, -2.5, 0.1), mode=mode)
    )


def test_a_grid_round_trips_cell_for_cell_with_its_fields(store: Store) -> None:
    g = grid(mode="scale")
    assert store.grid_info("lab") is None
    rev_before = store.revision("lab")
    out = store.put_grid("lab", g)
    assert out.revision == store.revision("lab") > rev_before
    back = store.get_grid("lab")
    assert back.cells == g.cells
    assert (back.width, back.height, back.resolution, back.origin, back.mode) == (
        40,
        30,
        0.05,
        (-1.0, -2.5, 0.1),
        "scale",
    )
    assert back.revision == out.revision and back.updated_at == out.updated_at > 0
    info = store.grid_info("lab")
    assert info == back.info()
    np.testing.assert_array_equal(
        back.to_grid().cells, np.frombuffer(g.cells, np.int8).reshape(30, 40)
    )


def test_the_largest_grid_is_stored_compactly(store: Store, backend: Backend) -> None:
    side = gridfile.MAX_CELLS_SIDE
    cells = np.zeros((side, side), np.int8)
    cells[::50] = 100
    store.put_grid(
        "lab",
        GridRecord.from_grid(gridfile.GridMap(cells=cells, resolution=0.05, origin=(0, 0, 0))),
    )
    (stored,) = backend.raw("SELECT length(cells_zlib) FROM grids WHERE map_id = ?", ("lab",))
    assert stored[0] < side * side / 50
    assert store.get_grid("lab").cells == cells.tobytes()


def test_replacing_a_grid_must_name_its_revision(store: Store) -> None:
    first = store.put_grid("lab", grid(seed=1))
    with pytest.raises(Conflict, match=rf"has a grid already \(revision {first.revision}\)"):
        store.put_grid("lab", grid(seed=2))
    with pytest.raises(Stale, match=f"grid revision {first.revision}, not revision 1"):
        store.put_grid("lab", grid(seed=2), if_revision=1)
    assert store.get_grid("lab").cells == grid(seed=1).cells  # nothing was overwritten
    second = store.put_grid("lab", grid(seed=2), if_revision=first.revision)
    assert second.revision > first.revision
    assert store.get_grid("lab").cells == grid(seed=2).cells
    with pytest.raises(Stale):  # the first revision is gone for good
        store.delete_grid("lab", if_revision=first.revision)
    store.delete_grid("lab", if_revision=second.revision)
    assert store.grid_info("lab") is None
    assert store.revision("lab") > second.revision


def test_a_first_grid_may_name_revision_zero_but_no_other(store: Store) -> None:
    with pytest.raises(Stale, match="no grid"):
        store.put_grid("lab", grid(), if_revision=5)
    assert store.put_grid("lab", grid(), if_revision=0).revision > 0


def test_missing_maps_and_grids_are_named(store: Store) -> None:
    with pytest.raises(NotFound, match="map 'lab' has no grid"):
        store.get_grid("lab")
    with pytest.raises(NotFound, match="map 'lab' has no grid"):
        store.delete_grid("lab")
    with pytest.raises(NotFound, match="map 'nope' not found"):
        store.get_grid("nope")
    with pytest.raises(NotFound, match="map 'nope' not found"):
        store.grid_info("nope")
    with pytest.raises(NotFound, match="map 'nope' not found"):
        store.put_grid("nope", grid())


def test_a_grid_goes_with_its_map(store: Store, backend: Backend) -> None:
    store.put_grid("lab", grid())
    store.delete_map("lab")
    assert backend.raw("SELECT count(*) FROM grids") == [(0,)]


@pytest.mark.parametrize(
    ("change", "field", "why"),
    [
        ({"width": 0, "cells": b""}, "grid.size", "1..4096 cells a side, got 0 x 30"),
        ({"width": 4097, "cells": bytes(4097 * 30)}, "grid.size", "got 4097 x 30"),
        ({"cells": bytes(10)}, "grid.cells", r"must be width \* height = 1200 bytes, got 10"),
        ({"cells": b"\x65" * 1200}, "grid.cells", "values must be -1 .* got 101..101"),
        ({"cells": b"\x80" * 1200}, "grid.cells", "got -128..-128"),
        ({"resolution": 0.0}, "grid.resolution", "0.001"),
        ({"resolution": float("nan")}, "grid.resolution", "must be finite, got nan"),
        ({"origin": (0.0, float("inf"), 0.0)}, "grid.origin[1]", "must be finite, got inf"),
        ({"origin": (0.0, 0.0)}, "grid.origin", "must have 3 numbers, got 2"),
        ({"mode": "fancy"}, "grid.mode", "must be one of trinary, scale, raw"),
        ({"cells": "abc"}, "grid.cells", "must be bytes"),
    ],
)
def test_bad_grids_are_refused_naming_the_field(
    change: dict[str, object], field: str, why: str
) -> None:
    good = dataclasses.asdict(grid())
    good.update(change)
    with pytest.raises(InvalidRecord, match=why) as err:
        GridRecord(**good)  # type: ignore[arg-type]
    assert err.value.field == field
    assert str(err.value).startswith(field)


def test_a_record_altered_behind_its_back_is_refused_by_the_store(store: Store) -> None:
    g = grid()
    object.__setattr__(g, "cells", b"\x65" * len(g.cells))
    with pytest.raises(InvalidRecord, match=r"grid\.cells"):
        store.put_grid("lab", g)
    assert store.grid_info("lab") is None


def test_a_corrupt_stored_grid_is_a_store_error_naming_the_map(
    store: Store, backend: Backend
) -> None:
    store.put_grid("lab", grid())
    backend.raw("UPDATE grids SET cells_zlib = ? WHERE map_id = ?", (b"not zlib", "lab"))
    with pytest.raises(StoreError, match="the stored grid of map 'lab' is corrupt"):
        store.get_grid("lab")
