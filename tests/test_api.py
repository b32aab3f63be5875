"""The REST API over a real SQLite store and a running service (FastAPI's test client)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.core.modes import Mode, covering_cov
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    encode,
    f64,
    i64,
)
from server.service.service import LocalizationService, ServiceConfig
from server.store.sqlite import SqliteStore
from tests.support import wait_for

API = "/api/v1"
LANDMARKS = [
    {"id": i, "x": float(x), "y": float(y)}
    for i, (x, y) in enumerate([(3, 1), (5, -2), (8, 4), (2, 6)])
]


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    store = SqliteStore(tmp_path / "api.sqlite")
    service = LocalizationService(store, ServiceConfig(n_particles=200, seed=0, default_map="lab"))
    service.start()
    with TestClient(create_app(service)) as c:
        yield c
    service.stop()
    store.close()


def make_map(client: TestClient, map_id: str = "lab") -> None:
    r = client.post(
        f"{API}/maps",
        json={"id": map_id, "name": "Lab", "room": [0, -3, 10, 8], "landmarks": LANDMARKS},
    )
    assert r.status_code == 201, r.text


def test_map_lifecycle(client: TestClient) -> None:
    make_map(client)
    r = client.get(f"{API}/maps")
    assert r.status_code == 200
    body = r.json()
    assert body["total"] == 1 and body["items"][0]["landmark_count"] == 4
    m = client.get(f"{API}/maps/lab").json()
    assert [lm["id"] for lm in m["landmarks"]] == [0, 1, 2, 3]
    r = client.put(f"{API}/maps/lab/landmarks", json={"landmarks": LANDMARKS[:2]})
    assert r.status_code == 200 and r.json()["landmark_count"] == 2
    assert client.delete(f"{API}/maps/lab").status_code == 204
    assert client.get(f"{API}/maps/lab").status_code == 404


def test_map_errors_say_what_is_wrong(client: TestClient) -> None:
    make_map(client)
    r = client.post(f"{API}/maps", json={"id": "lab"})
    assert r.status_code == 409 and "lab" in r.json()["detail"]
    r = client.post(f"{API}/maps", json={"id": "bad id!"})
    assert r.status_code == 422 and "id" in r.json()["detail"]
    r = client.post(f"{API}/maps", json={"id": "m2", "room": [5, 0, 1, 1]})
    assert r.status_code == 422 and "xmin < xmax" in r.json()["detail"]
    r = client.post(
        f"{API}/maps",
        json={"id": "m3", "landmarks": [{"id": 1, "x": 0, "y": 0}, {"id": 1, "x": 1, "y": 1}]},
    )
    assert r.status_code in (409, 422) and "1" in r.json()["detail"]
    assert client.get(f"{API}/maps/nope").status_code == 404
    r = client.post(
        f"{API}/maps", content=b"{not json", headers={"content-type": "application/json"}
    )
    assert r.status_code == 422


def test_import_map_file(client: TestClient) -> None:
    body = {
        "format": "beaconloc.map/1",
        "id": "built",
        "source": "runs/r1",
        "landmarks": [
            {
                "id": 7,
                "x": 1.0,
                "y": 2.0,
                "z": 0.5,
                "cov": [[0.01, 0], [0, 0.02]],
                "observations": 12,
            }
        ],
    }
    r = client.post(f"{API}/maps/import", json=body)
    assert r.status_code == 201, r.text
    lm = r.json()["landmarks"][0]
    assert lm["cov"] == [[0.01, 0.0], [0.0, 0.02]] and lm["observations"] == 12


def test_beacon_lifecycle_and_errors(client: TestClient) -> None:
    make_map(client)
    b = {"id": "b1", "x": 1.0, "y": 2.0, "radius": 1.5, "kind": "ir"}
    r = client.post(f"{API}/maps/lab/beacons", json=b)
    assert r.status_code == 201 and r.json()["map_id"] == "lab"
    assert client.post(f"{API}/maps/lab/beacons", json=b).status_code == 409
    assert client.post(f"{API}/maps/nope/beacons", json=b).status_code == 404
    bad = client.post(f"{API}/maps/lab/beacons", json={**b, "id": "b2", "radius": -1})
    assert bad.status_code == 422 and "radius" in bad.json()["detail"]
    r = client.patch(f"{API}/maps/lab/beacons/b1", json={"radius": 2.5})
    assert r.status_code == 200 and r.json()["radius"] == 2.5
    radio = {
        "id": "r1",
        "x": 4,
        "y": 4,
        "radius": 5,
        "kind": "radio",
        "tx_power_dbm": -45,
        "path_loss_exponent": 2.2,
    }
    assert client.post(f"{API}/maps/lab/beacons", json=radio).status_code == 201
    listing = client.get(f"{API}/maps/lab/beacons").json()
    assert listing["total"] == 2 and {x["id"] for x in listing["items"]} == {"b1", "r1"}
    assert client.delete(f"{API}/maps/lab/beacons/b1").status_code == 204
    assert client.get(f"{API}/maps/lab/beacons/b1").status_code == 404


def feed(client: TestClient, robot_id: str, steps: int) -> None:
    svc: LocalizationService = client.app.state.service  # type: ignore[attr-defined]
    truth = np.array([1.0, 1.0, 0.2])
    lms = np.array([[lm["x"], lm["y"]] for lm in LANDMARKS])
    for k in range(steps):
        t = 100.0 + 0.1 * k
        svc.ingest(
            robot_id,
            "odom",
            encode(Odometry(robot_id=robot_id, seq=k, t=t, dx=0.0, dy=0.0, dtheta=0.0)),
        )
        d = lms - truth[:2]
        z_r = np.hypot(d[:, 0], d[:, 1])
        z_b = np.arctan2(d[:, 1], d[:, 0]) - truth[2]
        svc.ingest(
            robot_id,
            "landmarks",
            encode(
                LandmarkObservations(
                    robot_id=robot_id,
                    seq=k,
                    t=t,
                    ids=i64(range(4)),
                    ranges=f64(z_r),
                    bearings=f64(z_b),
                )
            ),
        )
        svc.ingest(
            robot_id,
            "beacons",
            encode(BeaconObservations(robot_id=robot_id, seq=k, t=t, ids=[], rssi=b"")),
        )

    def caught_up() -> bool:
        r = client.get(f"{API}/robots/{robot_id}/pose")
        return r.status_code == 200 and abs(r.json()["t"] - (100.0 + 0.1 * (steps - 1))) < 1e-9

    wait_for(caught_up, what="the pose of the last step")


def test_robot_pose_trajectory_particles_and_relocalize(client: TestClient) -> None:
    make_map(client)
    # 3 s of four exact readings from a uniform start: settled (at 2 s, 200 particles of
    # `full` still report `uncertain` with a spread of 0.6 m, 6 cm off)
    feed(client, "r1", 30)
    pose = client.get(f"{API}/robots/r1/pose").json()
    assert abs(pose["x"] - 1.0) < 0.05 and abs(pose["y"] - 1.0) < 0.05
    assert len(pose["cov"]) == 3 and pose["health"] in ("tracking", "uncertain", "lost")
    robots = client.get(f"{API}/robots").json()["items"]
    assert [r["robot_id"] for r in robots] == ["r1"] and robots[0]["online"]
    traj = client.get(f"{API}/robots/r1/trajectory", params={"since": 102.0}).json()["points"]
    assert all(p[0] >= 102.0 for p in traj) and len(traj) == 10
    parts = client.get(f"{API}/robots/r1/particles", params={"n": 50}).json()["particles"]
    assert len(parts) == 50 and len(parts[0]) == 3
    r = client.post(
        f"{API}/robots/r1/relocalize",
        json={"mode": "circle", "circle": {"x": 1, "y": 1, "radius": 0.5}},
    )
    assert r.status_code == 202
    r = client.post(
        f"{API}/robots/r1/relocalize",
        json={
            "mode": "pose",
            "pose": [1, 1, 0.2],
            "cov": [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]],
        },
    )
    assert r.status_code == 202
    bad = client.post(f"{API}/robots/r1/relocalize", json={"mode": "pose", "pose": [1, 1, 0.2]})
    assert bad.status_code == 422 and "cov" in bad.json()["detail"]
    bad = client.post(
        f"{API}/robots/r1/relocalize", json={"mode": "polygon", "polygon": [[0, 0], [1, 1], [2, 2]]}
    )
    assert bad.status_code == 422 and "zero area" in bad.json()["detail"]
    assert client.get(f"{API}/robots/ghost/pose").status_code == 404
    assert client.post(f"{API}/robots/ghost/relocalize", json={"mode": "global"}).status_code == 404


def test_set_robot_map(client: TestClient) -> None:
    make_map(client)
    make_map(client, "other")
    feed(client, "r1", 3)
    r = client.put(f"{API}/robots/r1/map", json={"map_id": "other"})
    assert r.status_code == 200 and r.json()["map_id"] == "other"
    assert client.put(f"{API}/robots/r1/map", json={"map_id": "nope"}).status_code == 404


def test_health_ready_metrics(client: TestClient) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["store"] is True
    make_map(client)
    feed(client, "r1", 3)
    text = client.get("/metrics").text
    assert 'beaconloc_messages_received_total{topic="odom"} 3' in text
    assert "beaconloc_filter_update_seconds_count 3" in text
    assert 'beaconloc_robots{state="online"} 1' in text


def test_openapi_is_served(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    assert "/api/v1/maps/{map_id}/beacons" in spec["paths"]
    assert client.get("/docs").status_code == 200


@pytest.fixture
def guarded(tmp_path: Path) -> Iterator[TestClient]:
    store = SqliteStore(tmp_path / "auth.sqlite")
    service = LocalizationService(store, ServiceConfig(n_particles=100, seed=0))
    service.start()
    app = create_app(service, api_token="s3cret-token", max_body_bytes=10_000)
    with TestClient(app) as c:
        yield c
    service.stop()
    store.close()


def test_mutating_calls_need_the_bearer_token(guarded: TestClient) -> None:
    body = {"id": "lab"}
    r = guarded.post(f"{API}/maps", json=body)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = guarded.post(f"{API}/maps", json=body, headers={"Authorization": "Bearer wrong"})
    assert r.status_code == 403
    r = guarded.post(f"{API}/maps", json=body, headers={"Authorization": "Bearer s3cret-token"})
    assert r.status_code == 201
    assert guarded.get(f"{API}/maps").status_code == 200  # reads stay open by default
    assert guarded.get("/healthz").status_code == 200


def test_oversized_bodies_are_refused(guarded: TestClient) -> None:
    big = {"id": "big", "landmarks": [{"id": i, "x": 0.0, "y": 0.0} for i in range(2000)]}
    r = guarded.post(f"{API}/maps", json=big, headers={"Authorization": "Bearer s3cret-token"})
    assert r.status_code == 413 and "limit" in r.json()["detail"]


def test_import_of_a_built_map_file_with_descriptors(client: TestClient, tmp_path: Path) -> None:
    import base64
    import json

    from server.protocol.mapfile import read_map_file  # the map build command's format

    desc = base64.b64encode(bytes(range(128))).decode()  # a uint8 SIFT descriptor
    body = {
        "format": "beaconloc.map/1",
        "id": "sift",
        "frame": "world",
        "landmarks": [
            {"id": 1, "x": 1.0, "y": 2.0, "cov": [[0.01, 0.0], [0.0, 0.01]], "descriptor": desc}
        ],
    }
    path = tmp_path / "m.json"
    path.write_text(json.dumps(body))
    read_map_file(path)  # the file is valid for the map tools too
    r = client.post(f"{API}/maps/import", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["landmarks"][0]["descriptor"] == desc
    bad = {**body, "id": "bad", "landmarks": [{**body["landmarks"][0], "descriptor": "%%%"}]}
    r = client.post(f"{API}/maps/import", json=bad)
    assert r.status_code == 422 and "base64" in r.json()["detail"]


def two_modes() -> tuple[Mode, Mode]:
    """Two hypotheses of weight 0.5 each, 6 m apart (a belief that fits two places)."""
    cov = np.diag([0.04, 0.04, 0.01])
    return (
        Mode(mean=np.array([1.0, 1.0, 0.2]), cov=cov, weight=0.5),
        Mode(mean=np.array([7.0, 1.0, 0.2]), cov=cov, weight=0.5),
    )


def test_a_pose_carries_its_modes_and_may_be_ambiguous(client: TestClient) -> None:
    make_map(client)
    feed(client, "r1", 10)
    pose = client.get(f"{API}/robots/r1/pose").json()
    (mode,) = pose["modes"]  # the filter's one hypothesis today: the estimate itself
    assert mode["weight"] == 1.0
    assert (mode["x"], mode["y"], mode["theta"]) == (pose["x"], pose["y"], pose["theta"])
    assert np.asarray(mode["covariance"]).shape == (3, 3)
    svc: LocalizationService = client.app.state.service  # type: ignore[attr-defined]
    svc.wait_idle()
    session = svc.registry.session("r1")
    assert session.latest is not None
    modes = two_modes()
    cov = covering_cov(modes, modes[0].mean)
    session.latest = replace(
        session.latest, mean=modes[0].mean, cov=cov, health="ambiguous", modes=modes
    )
    pose = client.get(f"{API}/robots/r1/pose").json()
    assert pose["health"] == "ambiguous" and (pose["x"], pose["y"]) == (1.0, 1.0)
    assert pose["cov"][0][0] == pytest.approx(0.04 + 0.5 * 6.0**2)  # covers the far mode
    assert [(m["x"], m["y"], m["weight"]) for m in pose["modes"]] == [(1, 1, 0.5), (7, 1, 0.5)]
    assert pose["modes"][1]["covariance"] == np.diag([0.04, 0.04, 0.01]).tolist()
    robot = client.get(f"{API}/robots/r1").json()
    assert robot["health"] == "ambiguous" and len(robot["pose"]["modes"]) == 2
    schema = client.get("/openapi.json").json()["components"]["schemas"]
    assert "ambiguous" in schema["PosePublic"]["properties"]["health"]["enum"]
    assert set(schema["ModePublic"]["properties"]) == {"x", "y", "theta", "covariance", "weight"}


def feed_map_error(
    client: TestClient, robot_id: str, steps: int, world: list[tuple[float, float]]
) -> None:
    """:func:`feed`'s stationary robot, its readings taken in ``world`` (the true landmark
    positions), whatever the map says."""
    svc: LocalizationService = client.app.state.service  # type: ignore[attr-defined]
    truth = np.array([1.0, 1.0, 0.2])
    lms = np.array(world)
    for k in range(steps):
        t = 100.0 + 0.1 * k
        svc.ingest(
            robot_id,
            "odom",
            encode(Odometry(robot_id=robot_id, seq=k, t=t, dx=0.0, dy=0.0, dtheta=0.0)),
        )
        d = lms - truth[:2]
        msg = LandmarkObservations(
            robot_id=robot_id,
            seq=k,
            t=t,
            ids=i64(range(len(world))),
            ranges=f64(np.hypot(d[:, 0], d[:, 1])),
            bearings=f64(np.arctan2(d[:, 1], d[:, 0]) - truth[2]),
        )
        svc.ingest(robot_id, "landmarks", encode(msg))
        svc.ingest(
            robot_id,
            "beacons",
            encode(BeaconObservations(robot_id=robot_id, seq=k, t=t, ids=[], rssi=b"")),
        )

    def caught_up() -> bool:
        r = client.get(f"{API}/robots/{robot_id}/pose")
        return r.status_code == 200 and abs(r.json()["t"] - (100.0 + 0.1 * (steps - 1))) < 1e-9

    wait_for(caught_up, what="the pose of the last step")


def test_map_health_names_the_landmark_the_readings_disagree_with(client: TestClient) -> None:
    assert client.get(f"{API}/maps/nope/health").status_code == 404
    world = [(3.0, 1.0), (5.0, -2.0), (8.0, 4.0), (2.0, 6.0), (6.0, 1.5)]
    wrong = list(world)
    wrong[3] = (3.5, 6.0)  # landmark 3 is 1.5 m off on the map
    r = client.post(
        f"{API}/maps",
        json={
            "id": "lab",
            "name": "Lab",
            "room": [0, -3, 10, 8],
            "landmarks": [{"id": i, "x": x, "y": y} for i, (x, y) in enumerate(wrong)],
        },
    )
    assert r.status_code == 201, r.text
    empty = client.get(f"{API}/maps/lab/health").json()
    assert empty["items"] == [] and empty["disagreeing"] == 0 and not empty["partial"]
    feed_map_error(client, "r1", 60, world)
    health = client.get(f"{API}/maps/lab/health").json()
    assert health["map_id"] == "lab" and health["robots"] == ["r1"]
    assert health["disagreeing"] == 1 and not health["partial"] and health["instances"] == []
    first = health["items"][0]
    assert (first["kind"], first["id"], first["disagreeing"]) == ("landmark", "3", True)
    # (the share depends on how soon the cloud is trusted: 100 % on the filter before
    # issue 23's tempering of diffuse clouds, 74 % with it; the verdict needs 60 %)
    assert first["readings"] >= 10 and first["disagreeing_share"] > 0.6
    assert first["robots"] == ["r1"] and first["disagreeing_robots"] == ["r1"]
    share = round(100 * first["disagreeing_share"])
    assert first["message"].startswith(
        f"landmark 3 disagrees with {share} % of the readings of it since "
    )
    assert first["since"].endswith("+00:00") and first["disagreeing_since"] is not None
    assert all(not e["disagreeing"] for e in health["items"][1:])
    # the operator fixes the map: landmark 3's tallies start over
    body = {"landmarks": [{"id": i, "x": x, "y": y} for i, (x, y) in enumerate(world)]}
    assert client.put(f"{API}/maps/lab/landmarks", json=body).status_code == 200
    health = client.get(f"{API}/maps/lab/health").json()
    assert health["disagreeing"] == 0 and all(e["id"] != "3" for e in health["items"])


def test_map_health_is_a_read_guarded_like_the_others(tmp_path: Path) -> None:
    store = SqliteStore(tmp_path / "reads.sqlite")
    service = LocalizationService(store, ServiceConfig(n_particles=100, seed=0))
    service.start()
    app = create_app(service, api_token="s3cret-token", protect_reads=True)
    auth = {"Authorization": "Bearer s3cret-token"}
    with TestClient(app) as c:
        assert c.post(f"{API}/maps", json={"id": "lab"}, headers=auth).status_code == 201
        assert c.get(f"{API}/maps/lab/health").status_code == 401
        assert (
            c.get(f"{API}/maps/lab/health", headers={"Authorization": "Bearer x"}).status_code
            == 403
        )
        assert c.get(f"{API}/maps/lab/health", headers=auth).status_code == 200
        assert c.get(f"{API}/maps/nope/health", headers=auth).status_code == 404
    service.stop()
    store.close()
