"""Issue 11: every input bounded by ``server.protocol.bounds``, through REST, the service
(the viewer's path) and the store; strict JSON; no 500 from bad input; a 500 that keeps
the connection; stored records that break the bounds reported and kept out of filters.

REST runs over a real SQLite file and a running service; the keep-alive test uses a real
uvicorn server on loopback."""

from __future__ import annotations

import json
import logging
import math
import socket
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.protocol.messages import Odometry, encode
from server.service.service import LocalizationService, ServiceConfig
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.support import wait_for

API = "/api/v1"
ROOM = [0.0, -3.0, 10.0, 8.0]
TOKEN = "bounds-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _service(path: Path) -> tuple[SqliteStore, LocalizationService]:
    store = SqliteStore(path)
    service = LocalizationService(store, ServiceConfig(n_particles=200, seed=0, default_map="lab"))
    return store, service


def _robot(service: LocalizationService, robot_id: str = "r1") -> None:
    """A robot with a session on the default map (one odometry message)."""
    msg = Odometry(robot_id=robot_id, seq=0, t=100.0, dx=0.0, dy=0.0, dtheta=0.0)
    service.ingest(robot_id, "odom", encode(msg))
    wait_for(lambda: robot_id in service.robot_ids(), what="robot session")


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    store, service = _service(tmp_path / "bounds.sqlite")
    store.create_map(MapRecord(id="lab", name="Lab", room=tuple(ROOM)))  # type: ignore[arg-type]
    store.replace_landmarks("lab", [LandmarkRecord(id=i, x=float(i), y=1.0) for i in range(4)])
    service.start()
    _robot(service)
    with TestClient(create_app(service, api_token=TOKEN)) as c:
        c.headers.update(AUTH)
        yield c
    service.stop()
    store.close()


def detail(r: httpx.Response) -> str:
    body = r.json()
    assert set(body) == {"detail"}, body
    return str(body["detail"])


def refused(r: httpx.Response, *words: str) -> str:
    """A 422 whose detail names every one of ``words``."""
    assert r.status_code == 422, (r.status_code, r.text)
    text = detail(r)
    for w in words:
        assert w in text, (w, text)
    return text


# --------------------------------------------------------------------------- beacons (items 2, 1)


def beacon(**over: Any) -> dict[str, Any]:
    return {"id": "b1", "x": 2.0, "y": 2.0, "radius": 1.5, "kind": "radio", **over}


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("tx_power_dbm", -1e308, "greater than or equal to -100"),
        ("path_loss_exponent", 1e308, "less than or equal to 6"),
        ("sigma_db", 1e-300, "greater than or equal to 0.1"),
        ("radius", 1e299, "less than or equal to 100"),
        ("radius", -5.0, "greater than 0"),
        ("x", 1e308, "less than or equal to 10000"),
    ],
)
def test_a_beacon_outside_physical_bounds_is_refused(
    client: TestClient, field: str, value: float, why: str
) -> None:
    r = client.post(f"{API}/maps/lab/beacons", json=beacon(**{field: value}))
    refused(r, field, why)
    assert client.get(f"{API}/maps/lab/beacons").json()["total"] == 0
    client.post(f"{API}/maps/lab/beacons", json=beacon()).raise_for_status()
    r = client.patch(f"{API}/maps/lab/beacons/b1", json={field: value})
    refused(r, field, why)


def test_the_openapi_document_states_the_bounds(client: TestClient) -> None:
    doc = client.get("/openapi.json").json()
    props = doc["components"]["schemas"]["BeaconCreate"]["properties"]

    def number(name: str) -> dict[str, Any]:
        p = props[name]
        return next((a for a in p.get("anyOf", [p]) if a.get("type") == "number"), p)

    assert number("radius")["maximum"] == 100.0 and number("radius")["exclusiveMinimum"] == 0
    assert number("tx_power_dbm")["minimum"] == -100.0 and number("tx_power_dbm")["maximum"] == 30
    assert number("path_loss_exponent")["maximum"] == 6.0
    assert number("sigma_db")["minimum"] == 0.1
    assert number("x")["maximum"] == 10_000.0
    map_file = doc["components"]["schemas"]["MapFile"]["properties"]
    assert map_file["name"]["maxLength"] == 200 and map_file["source"]["maxLength"] == 1000


def test_a_beacon_far_outside_the_maps_room_is_refused_by_the_service(
    client: TestClient,
) -> None:
    """The record alone knows no map: the service checks room + margin (REST and viewer)."""
    r = client.post(f"{API}/maps/lab/beacons", json=beacon(x=500.0))
    refused(r, "outside the map's room")
    svc: LocalizationService = client.app.state.service  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="outside the map's room"):
        svc.create_beacon("lab", BeaconRecord(id="b2", x=2.0, y=-900.0, radius=1.0, kind="ir"))
    client.post(f"{API}/maps/lab/beacons", json=beacon(x=12.0)).raise_for_status()  # in margin
    refused(client.patch(f"{API}/maps/lab/beacons/b1", json={"y": 300.0}), "outside")
    assert client.get(f"{API}/maps/lab/beacons/b1").json()["y"] == 2.0


# ------------------------------------------------------------- maps (items 4, 5, 6, 7)


def test_a_10_mb_name_is_refused_by_import_as_by_create(client: TestClient) -> None:
    name = "n" * 10_000_000
    body = {"format": "beaconloc.map/1", "id": "big", "name": name, "landmarks": []}
    refused(client.post(f"{API}/maps/import", json=body), "name", "200")
    refused(client.post(f"{API}/maps", json={"id": "big", "name": name}), "name", "200")
    for field, size in (("source", 1001), ("frame", 65)):
        body = {"format": "beaconloc.map/1", "id": "big", field: "s" * size, "landmarks": []}
        refused(client.post(f"{API}/maps/import", json=body), field)
    assert client.get(f"{API}/maps").json()["total"] == 1


def test_landmark_observations_beyond_sqlite_integers_is_a_422_not_a_500(
    client: TestClient,
) -> None:
    lm = {"id": 1, "x": 0.0, "y": 0.0, "observations": 2**63}
    refused(client.post(f"{API}/maps", json={"id": "m", "landmarks": [lm]}), "observations")
    refused(client.put(f"{API}/maps/lab/landmarks", json={"landmarks": [lm]}), "observations")
    assert client.get(f"{API}/maps/lab").json()["landmark_count"] == 4


@pytest.mark.parametrize(
    ("landmark", "words"),
    [
        ({"descriptor": "AAAA"}, ("descriptor", "128 or 512 bytes", "got 3")),  # 3 bytes
        ({"cov": [[1e12, 1e3], [0.0, 1e12]]}, ("cov",)),  # non-symmetric (and too large)
        ({"cov": [[1.0, 0.999], [0.0, 1.0]]}, ("cov", "symmetric")),
        ({"cov": [[1.0, 2.0], [2.0, 1.0]]}, ("cov", "positive semi-definite")),
        ({"x": 1e308}, ("x", "10000")),
    ],
)
def test_malformed_landmarks_are_refused(
    client: TestClient, landmark: dict[str, Any], words: tuple[str, ...]
) -> None:
    lm = {"id": 1, "x": 0.0, "y": 0.0, **landmark}
    refused(client.post(f"{API}/maps", json={"id": "m", "landmarks": [lm]}), *words)
    body = {"format": "beaconloc.map/1", "id": "m", "landmarks": [lm]}
    refused(client.post(f"{API}/maps/import", json=body), *words)


@pytest.mark.parametrize("room", [[-1e308, -1e308, 1e308, 1e308], [0, 0, 20_000, 1]])
def test_a_room_beyond_the_coordinate_cap_is_refused(client: TestClient, room: list) -> None:
    refused(client.post(f"{API}/maps", json={"id": "m", "room": room}), "room")
    body = {"format": "beaconloc.map/1", "id": "m", "room": room, "landmarks": []}
    refused(client.post(f"{API}/maps/import", json=body), "room")


def test_mapping_start_pose_beyond_the_cap_is_refused(client: TestClient) -> None:
    body = {"robot_id": "r1", "map_id": "lab", "start_pose": [1e308, 0.0, 0.0]}
    refused(client.post(f"{API}/mapping", json=body), "start_pose")
    body = {"robot_id": "r1", "map_id": "lab", "start_pose": [0.0, 0.0, 1e300]}
    refused(client.post(f"{API}/mapping", json=body), "start_pose")


def test_the_service_checks_a_mapping_start_pose_as_rest_does(client: TestClient) -> None:
    """The service call is the gate for every caller, not only the REST schema."""
    svc: LocalizationService = client.app.state.service  # type: ignore[attr-defined]
    for pose in ((1e308, 0.0, 0.0), (0.0, math.nan, 0.0), (0.0, 0.0, 1e300)):
        with pytest.raises(ValueError, match=r"start_pose\["):
            svc.start_mapping("r1", "lab", start_pose=pose)
    with pytest.raises(ValueError, match="name"):
        svc.start_mapping("r1", "new-map", name="n" * 10_000)
    assert svc.mapping_sessions() == {}
    assert client.get(f"{API}/maps/new-map").status_code == 404


# --------------------------------------------------------------------------- strict JSON (item 7)


@pytest.mark.parametrize(
    ("path", "body", "field"),
    [
        (f"{API}/maps/lab/beacons", beacon(radius="1"), "radius"),
        (f"{API}/maps/lab/beacons", beacon(x=True), "x"),
        (f"{API}/maps", {"id": "m", "landmarks": [{"id": "1", "x": 0.0, "y": 0.0}]}, "id"),
        (
            f"{API}/robots/r1/relocalize",
            {"mode": "circle", "circle": {"x": 1, "y": 1, "radius": "1"}},
            "radius",
        ),
    ],
)
def test_no_string_or_bool_coercion_in_bodies(
    client: TestClient, path: str, body: dict[str, Any], field: str
) -> None:
    refused(client.post(path, json=body), field)


def test_duplicate_json_keys_are_refused_naming_the_key(client: TestClient) -> None:
    raw = b'{"id": "b1", "x": 2.0, "y": 2.0, "radius": 1.0, "radius": 1e299}'
    r = client.post(
        f"{API}/maps/lab/beacons", content=raw, headers={"content-type": "application/json"}
    )
    refused(r, "duplicate key 'radius'")
    nested = b'{"mode": "circle", "circle": {"x": 1, "x": 2, "y": 1, "radius": 1}}'
    r = client.post(
        f"{API}/robots/r1/relocalize", content=nested, headers={"content-type": "application/json"}
    )
    refused(r, "duplicate key 'x'")
    assert client.get(f"{API}/maps/lab/beacons").json()["total"] == 0


def test_query_parameters_still_parse_from_text(client: TestClient) -> None:
    assert client.get(f"{API}/maps", params={"limit": "5"}).status_code == 200


# ---------------------------------------------------------- relocalize (items 1, 5, 6)


@pytest.mark.parametrize(
    ("body", "words"),
    [
        (
            {"mode": "global", "polygon": [[], [], []]},
            ("polygon",),
        ),
        ({"mode": "global", "circle": {"x": 1, "y": 1, "radius": 1}}, ("circle", "global")),
        ({"mode": "global", "polygon": [[0, 0], [1, 0], [0, 1]]}, ("polygon", "global")),
        ({"mode": "circle", "circle": {"x": 1e308, "y": 0, "radius": 1}}, ("circle.x",)),
        ({"mode": "circle", "circle": {"x": 1, "y": 1, "radius": 1e308}}, ("radius",)),
        ({"mode": "circle", "circle": {"x": 1, "y": 1, "radius": -5}}, ("radius",)),
        (
            {"mode": "polygon", "polygon": [[-1e200, -1e200], [1e200, -1e200], [0, 1e200]]},
            ("polygon", "10000"),
        ),
        (
            {"mode": "pose", "pose": [1e308, 0, 0], "cov": np.eye(3).tolist()},
            ("pose",),
        ),
        (
            {"mode": "pose", "pose": [1, 1, 0], "cov": [[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]},
            ("cov", "symmetric"),
        ),
        (
            {"mode": "pose", "pose": [1, 1, 0], "cov": (np.eye(3) * 1e300).tolist()},
            ("cov", "variance"),
        ),
        (
            {"mode": "circle", "circle": {"x": 900, "y": 900, "radius": 5}},
            ("does not overlap the map's room",),
        ),
        (
            {"mode": "polygon", "polygon": [[500, 500], [600, 500], [550, 600]]},
            ("does not overlap",),
        ),
        (
            {"mode": "pose", "pose": [-700, 0, 0], "cov": np.eye(3).tolist()},
            ("outside the map's room",),
        ),
    ],
)
def test_bad_relocalize_requests_are_422_with_a_clear_message(
    client: TestClient, body: dict[str, Any], words: tuple[str, ...]
) -> None:
    text = refused(client.post(f"{API}/robots/r1/relocalize", json=body), *words)
    assert "NaN" not in text and "convert" not in text
    pose = client.get(f"{API}/robots/r1")
    assert pose.status_code == 200


def test_relocalize_in_the_service_checks_bounds_the_viewers_path(client: TestClient) -> None:
    """The viewer calls ``service.relocalize`` directly: radius −5 or 1e308 and a centre at
    1e308 are refused there too, and the filter's pose stays finite."""
    svc: LocalizationService = client.app.state.service  # type: ignore[attr-defined]
    for kwargs in (
        {"center": (1.0, 1.0), "radius": -5.0},
        {"center": (1.0, 1.0), "radius": 1e308},
        {"center": (1e308, 1.0), "radius": 1.0},
        {"center": (math.nan, 1.0), "radius": 1.0},
    ):
        with pytest.raises(ValueError):
            svc.relocalize("r1", "circle", **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="pose"):
        svc.relocalize("r1", "pose", pose=(1e308, 0.0, 0.0), cov=np.eye(3).tolist())
    with pytest.raises(ValueError, match="polygon"):
        svc.relocalize("r1", "global", polygon=[(0.0, 0.0)] * 3)
    svc.relocalize("r1", "circle", center=(2.0, 2.0), radius=1.0)
    _robot(svc, "r1")


# --------------------------------------------------------------------------- 500s (item 5)


class _Server:
    """A real uvicorn server on a loopback port, in a thread."""

    def __init__(self, app: Any) -> None:
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        self.port = sock.getsockname()[1]
        sock.close()
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> _Server:
        self.thread.start()
        wait_for(lambda: self.server.started, timeout=30.0, what="uvicorn start")
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30.0)


def _local_port(r: httpx.Response) -> int:
    stream = r.extensions["network_stream"]
    return int(stream.get_extra_info("socket").getsockname()[1])


def test_an_internal_error_is_a_json_500_and_keeps_the_connection(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    store, service = _service(tmp_path / "db.sqlite")

    def broken() -> list[str]:  # a test-only fault: the service raises on a read
        raise RuntimeError("boom (test fault)")

    service.robot_ids = broken  # type: ignore[method-assign]
    app = create_app(service, api_token=TOKEN)
    try:
        with _Server(app) as srv, httpx.Client(base_url=f"http://127.0.0.1:{srv.port}") as http:
            first = http.get("/healthz")
            assert first.status_code == 200
            with caplog.at_level(logging.ERROR, logger="beaconloc.api"):
                r = http.get(f"{API}/robots")
            assert r.status_code == 500 and r.json() == {"detail": "internal error"}
            assert "boom (test fault)" in caplog.text  # logged with its traceback
            assert any(rec.exc_info for rec in caplog.records)
            again = http.get(f"{API}/maps")
            assert again.status_code == 200
            assert _local_port(again) == _local_port(first) == _local_port(r)  # one connection
    finally:
        store.close()


# --------------------------------------------------------------------------- stored data


def _raw_rows(db: Path) -> None:
    """Rows an older version could have written, bypassing today's validation."""
    with sqlite3.connect(db) as conn:
        conn.execute(
            "INSERT INTO beacons (map_id, id, x, y, z, radius, kind, tx_power_dbm, "
            "path_loss_exponent, sigma_db, created_at, updated_at) "
            "VALUES ('lab', 'absurd', 5, 5, NULL, 1e299, 'radio', -1e308, 1e308, 1e-300, 0, 0)"
        )
        conn.execute(
            "INSERT INTO landmarks (map_id, id, x, y, observations) VALUES ('lab', 99, 1e300, 0, 0)"
        )
        conn.execute("UPDATE maps SET name = ? WHERE id = 'lab'", ("n" * 10_000_000,))


def test_stored_records_breaking_the_bounds_are_reported_and_kept_out_of_filters(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    db = tmp_path / "old.sqlite"
    store, service = _service(db)
    store.create_map(MapRecord(id="lab", name="Lab", room=tuple(ROOM)))  # type: ignore[arg-type]
    store.replace_landmarks("lab", [LandmarkRecord(id=i, x=float(i), y=1.0) for i in range(4)])
    store.create_beacon("lab", BeaconRecord(id="door", x=1.0, y=1.0, radius=1.0, kind="ir"))
    clean = service.map_model("lab")
    store.close()
    _raw_rows(db)

    store, service = _service(db)
    with caplog.at_level(logging.WARNING, logger="beaconloc.service"):
        service.start()
    try:
        warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 3, warnings  # one per bad record
        assert any("beacon 'absurd' of map 'lab'" in w and "beacon.radius" in w for w in warnings)
        assert any("landmark '99' of map 'lab'" in w and "landmark.x" in w for w in warnings)
        assert any("map 'lab' breaks" in w and "map.name" in w for w in warnings)
        model = service.map_model("lab")
        assert model.beacons.ids == clean.beacons.ids == ("door",)
        assert list(model.landmarks.ids) == list(clean.landmarks.ids)
        assert model.room == clean.room
        with TestClient(create_app(service)) as c:  # reads keep working
            assert c.get(f"{API}/maps").status_code == 200
            assert c.get(f"{API}/maps/lab").json()["landmark_count"] == 5
            assert c.get(f"{API}/maps/lab/beacons/absurd").json()["radius"] == 1e299
            metrics = c.get("/metrics").text
        assert "beaconloc_stored_records_invalid 3" in metrics.splitlines()
    finally:
        service.stop()
        store.close()


def test_one_absurd_radio_beacon_does_not_change_robots_that_never_detect_it() -> None:
    """Issue 11 item 2, in the filter itself: the beacon's parameters overflow the RSSI
    model; the likelihood leaves it out instead of poisoning every weight."""
    from dataclasses import replace

    from beaconloc.evaluate import evaluate, prepare
    from clients.sim.config import SimConfig
    from clients.sim.world import simulate
    from server.core.localizer import BeaconReadings
    from server.core.maps import BeaconMap

    prepared = prepare(simulate(SimConfig(n_landmarks=20, n_beacons=4, n_steps=150), 7))
    b = prepared.beacons
    radio = np.column_stack([np.full(len(b), np.nan)] * 3)
    absurd = BeaconMap.from_arrays(
        (*b.ids, "absurd"),
        np.vstack([b.xy, [5.0, 5.0]]),
        np.append(b.radius, 3.0),
        (*("radio" if r else "ir" for r in b.is_radio), "radio"),
        np.vstack([radio, [-1e308, 1e308, 1e-300]]),
    )
    with_it = replace(
        prepared,
        beacons=absurd,
        detections=[
            BeaconReadings(detected=np.append(d.detected, False), rssi=np.append(d.rssi, np.nan))
            for d in prepared.detections
        ],
    )
    _, base = evaluate(prepared, strategy="full", n_particles=300, seed=3)
    _, other = evaluate(with_it, strategy="full", n_particles=300, seed=3)
    assert np.isfinite(other.mean).all()
    np.testing.assert_array_equal(other.mean, base.mean)
    assert other.health == base.health


def test_json_numbers_nan_and_infinity_are_refused(client: TestClient) -> None:
    raw = json.dumps(beacon(radius=math.nan)).encode()  # Python writes NaN
    r = client.post(
        f"{API}/maps/lab/beacons", content=raw, headers={"content-type": "application/json"}
    )
    refused(r, "NaN")
