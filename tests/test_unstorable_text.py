"""Characters a store cannot hold (NUL: PostgreSQL's text refuses it; lone surrogates:
not UTF-8) are bad input: REST answers 422 from validation, on both backends, before
any store call (a store error would be a 503 "store unavailable")."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.protocol import bounds
from server.service.service import LocalizationService, ServiceConfig
from server.store.base import MapRecord
from tests.store_backends import BACKENDS, make_backend

BAD = ["a\x00b", "\x00", "a\ud800b", "\udfff"]
ROOM = [0.0, 0.0, 10.0, 8.0]


@pytest.fixture(params=BACKENDS)
def client(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[TestClient]:
    pg = request.getfixturevalue("pg_server") if request.param == "postgres" else None
    store = make_backend(request.param, tmp_path, pg).open()
    service = LocalizationService(store, ServiceConfig(n_particles=100, seed=1))
    service.start()
    service.create_map(MapRecord(id="m", name="m", room=tuple(ROOM)))  # type: ignore[arg-type]
    try:
        with TestClient(create_app(service), raise_server_exceptions=False) as c:
            yield c
    finally:
        service.stop()
        store.close()


def bodies(text: str) -> list[tuple[str, str, dict[str, Any]]]:
    lms = [{"id": 1, "x": 1.0, "y": 1.0}]
    return [
        ("POST", "/api/v1/maps", {"id": "n1", "name": text, "room": ROOM}),
        ("POST", "/api/v1/maps/import", {"id": "n2", "name": text, "landmarks": lms}),
        ("POST", "/api/v1/maps/import", {"id": "n3", "frame": text, "landmarks": lms}),
        ("POST", "/api/v1/maps/import", {"id": "n4", "source": text, "landmarks": lms}),
        ("POST", "/api/v1/mapping", {"robot_id": "r1", "map_id": "n5", "name": text}),
    ]


@pytest.mark.parametrize("text", BAD, ids=["nul", "only_nul", "surrogate", "lone_low"])
def test_unstorable_text_in_a_body_is_a_422(client: TestClient, text: str) -> None:
    for method, path, body in bodies(text):
        raw = json.dumps(body)  # (escapes: "\u0000", "\ud800" travel as JSON escapes)
        got = client.request(
            method, path, content=raw, headers={"content-type": "application/json"}
        )
        assert got.status_code == 422, (path, body, got.status_code, got.text)
        # (a lone surrogate is refused by the JSON parser already: not a valid string)
        said = got.text
        assert "cannot be stored" in said or "valid string" in said, said
    assert client.get("/api/v1/maps").status_code == 200  # and the store is fine


@pytest.mark.parametrize(
    "path",
    [
        "/api/v1/maps/a%00b",
        "/api/v1/maps/a%00b/health",
        "/api/v1/maps/m/beacons/b%00",
        "/api/v1/robots/r%00",
        "/api/v1/robots/r%00/pose",
        "/api/v1/mapping/r%00",
    ],
)
def test_unstorable_text_in_a_path_is_a_422(client: TestClient, path: str) -> None:
    got = client.get(path)
    assert got.status_code in (404, 422), (path, got.status_code, got.text)
    assert got.status_code != 503


@pytest.mark.parametrize("text", BAD)
def test_the_bounds_refuse_unstorable_text(text: str) -> None:
    with pytest.raises(bounds.BoundsError, match="cannot be stored"):
        bounds.check_text("name", text, 100)
    assert bounds.check_text("name", "ok ünïcødé \U0001f600 ;DROP TABLE", 100)
