"""No write silently destroys data, and no pose is ever served non-finite (issue 11,
items 3, 6 and 8), through the REST app over a service on a real SQLite file.

* Finishing a mapping session into a map that has landmarks is refused (409) unless the
  request says ``replace`` or ``merge``; ``merge`` keeps what the session did not see.
* Deleting a map that robots localize on is refused (409) unless forced; forced, the
  robots are visibly unbound and a later ``PUT /robots/{id}/map`` binds them again.
* A filter fed a pose at 1e308 (or NaN odometry) reports ``lost`` with finite numbers
  and recovers; the pose schema cannot carry a null or a NaN.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.api import schemas
from server.api.app import create_app
from server.bus.memory import InMemoryBus
from server.protocol.messages import Odometry, encode, encoding_of
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService
from tests.support import wait_for
from tests.test_service import KEYS, Robot, error_of, make_stack, t_of

Parts = tuple[LocalizationService, InMemoryBus, InMemoryBus, TestClient]


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=400), 11)


@pytest.fixture
def api(tmp_path: Path, world: Scenario) -> Iterator[Parts]:
    with make_stack(tmp_path, world) as (service, server_bus, robot_bus):
        yield service, server_bus, robot_bus, TestClient(create_app(service))


def run_to(service: LocalizationService, robot: Robot, steps: int) -> None:
    """Publish ``steps`` more steps of ``robot`` and wait until the last is applied."""
    robot.run(steps)
    last = robot.t(robot.k - 1)
    wait_for(lambda: t_of(service, robot.id) == last, 30.0, f"{robot.id} at t={last}")


def tracking(service: LocalizationService, robot: Robot, world: Scenario) -> bool:
    snap = service.pose(robot.id)
    error = error_of(service, robot.id, world, robot.k - 1)
    return snap is not None and snap.health == "tracking" and error < 0.2


def landmarks_of(client: TestClient, map_id: str) -> dict[int, dict[str, object]]:
    r = client.get(f"/api/v1/maps/{map_id}")
    assert r.status_code == 200, r.text
    return {lm["id"]: lm for lm in r.json()["landmarks"]}


def start_mapping(client: TestClient, world: Scenario, robot_id: str, map_id: str) -> dict:
    start = [float(v) for v in world.groundtruth.poses[0]]  # type: ignore[union-attr]
    r = client.post(
        "/api/v1/mapping", json={"robot_id": robot_id, "map_id": map_id, "start_pose": start}
    )
    assert r.status_code == 201, r.text
    return dict(r.json())


# -- item 3: finishing a mapping session into an existing map -------------------------------------


def test_finishing_into_a_mapped_map_is_refused_without_a_mode_and_merge_keeps_it(
    api: Parts, world: Scenario
) -> None:
    service, _, robot_bus, client = api
    before = landmarks_of(client, "paper")
    assert len(before) == 20
    r1 = Robot(robot_bus, "r1", world)
    run_to(service, r1, 60)
    assert tracking(service, r1, world)

    started = start_mapping(client, world, "m1", "paper")
    assert started["map_existed"] is True and started["map_landmarks"] == 20
    m1 = Robot(robot_bus, "m1", world)
    run_to(service, m1, 20)  # a 2-second session: it sees a few of the 20
    status = client.get("/api/v1/mapping/m1").json()
    assert 1 <= status["confirmed"] < 20, status

    refused = client.post("/api/v1/mapping/m1/finish")
    assert refused.status_code == 409, refused.text
    detail = refused.json()["detail"]
    assert "20 landmarks" in detail and "merge" in detail and "replace" in detail
    assert landmarks_of(client, "paper") == before  # nothing written
    assert client.get("/api/v1/mapping/m1").status_code == 200  # the session runs on

    bad = client.post("/api/v1/mapping/m1/finish", json={"existing": "overwrite"})
    assert bad.status_code == 422, bad.text

    done = client.post("/api/v1/mapping/m1/finish", json={"existing": "merge"})
    assert done.status_code == 200, done.text
    body = done.json()
    assert body["saved"] is True and body["existing"] == "merge"
    assert body["matched"] >= 1 and body["matched"] + body["added"] == body["confirmed"]
    assert body["kept"] == 20 - body["matched"]
    after = landmarks_of(client, "paper")
    assert body["map_landmarks"] == len(after) == 20 + body["added"]
    assert set(before) <= set(after)  # every landmark of the map is still there
    moved = {
        i: math.hypot(after[i]["x"] - lm["x"], after[i]["y"] - lm["y"])  # type: ignore[operator]
        for i, lm in before.items()
    }
    unchanged = [i for i, d in moved.items() if d == 0.0]
    assert len(unchanged) >= body["kept"]  # what the session did not see is untouched
    assert max(moved.values()) < 0.3  # what it saw again is fused, not jumped
    fused = [after[i] for i, d in moved.items() if d > 0.0]
    assert all(lm["cov"] is not None and lm["observations"] > 0 for lm in fused)

    run_to(service, r1, 30)  # a robot on the map stays localized
    assert tracking(service, r1, world)


def test_merge_appends_what_the_map_lacks_under_ids_it_does_not_use(
    api: Parts, world: Scenario
) -> None:
    service, _, robot_bus, client = api
    start_mapping(client, world, "m1", "paper")
    run_to(service, Robot(robot_bus, "m1", world), 20)
    snap = service.pose("m1")
    assert snap is not None and snap.mapping is not None
    lms = snap.mapping.landmarks
    seen = sorted(int(i) for i in lms.ids[lms.confirmed])
    assert len(seen) >= 3, seen
    missing, moved = seen[0], seen[1]  # the map lacks one; its id `moved` names another
    true_xy = {int(i): p[:2] for i, p in zip(world.landmarks.ids, world.landmarks.xyz, strict=True)}
    xmin, ymin, xmax, ymax = world.room
    corners = [(x, y) for x in (xmin + 0.5, xmax - 0.5) for y in (ymin + 0.5, ymax - 0.5)]
    far = max(corners, key=lambda c: math.dist(c, true_xy[moved]))
    upload = [
        {"id": i, "x": float(p[0]), "y": float(p[1])}
        for i, p in true_xy.items()
        if i not in (missing, moved)
    ] + [{"id": moved, "x": far[0], "y": far[1]}]
    r = client.put("/api/v1/maps/paper/landmarks", json={"landmarks": upload})
    assert r.status_code == 200, r.text
    before = landmarks_of(client, "paper")

    done = client.post("/api/v1/mapping/m1/finish", json={"existing": "merge"})
    assert done.status_code == 200, done.text
    body = done.json()
    assert body["matched"] == len(seen) - 2 and body["added"] == 2
    after = landmarks_of(client, "paper")
    assert len(after) == 19 + 2 == body["map_landmarks"]
    assert after[moved] == before[moved]  # the map's own landmark of that id is kept as is
    assert missing in after  # a free session id is kept: the robot names it so
    new_ids = set(after) - set(before)
    assert len(new_ids) == 2 and missing in new_ids and moved not in new_ids
    (renamed,) = new_ids - {missing}
    assert math.dist((after[renamed]["x"], after[renamed]["y"]), true_xy[moved]) < 0.3
    assert math.dist((after[missing]["x"], after[missing]["y"]), true_xy[missing]) < 0.3


def test_replace_stores_only_the_sessions_landmarks(api: Parts, world: Scenario) -> None:
    service, _, robot_bus, client = api
    start_mapping(client, world, "m1", "paper")
    run_to(service, Robot(robot_bus, "m1", world), 20)
    done = client.post("/api/v1/mapping/m1/finish", json={"existing": "replace"})
    assert done.status_code == 200, done.text
    body = done.json()
    assert body["existing"] == "replace" and body["saved"] is True
    after = landmarks_of(client, "paper")
    assert len(after) == body["confirmed"] == body["map_landmarks"] < 20


def test_a_new_map_needs_no_mode_and_the_start_says_it_was_new(api: Parts, world: Scenario) -> None:
    service, _, robot_bus, client = api
    started = start_mapping(client, world, "m1", "fresh")
    assert started["map_existed"] is False and started["map_landmarks"] == 0
    run_to(service, Robot(robot_bus, "m1", world), 20)
    done = client.post("/api/v1/mapping/m1/finish")
    assert done.status_code == 200, done.text
    assert done.json()["existing"] == "new"
    assert len(landmarks_of(client, "fresh")) == done.json()["confirmed"] >= 1


def test_cancelling_a_session_leaves_the_map_alone(api: Parts, world: Scenario) -> None:
    service, _, robot_bus, client = api
    before = landmarks_of(client, "paper")
    start_mapping(client, world, "m1", "paper")
    run_to(service, Robot(robot_bus, "m1", world), 20)
    r = client.delete("/api/v1/mapping/m1")
    assert r.status_code == 200 and r.json()["saved"] is False
    assert landmarks_of(client, "paper") == before


def test_the_finish_body_is_documented(api: Parts) -> None:
    spec = api[3].get("/openapi.json").json()
    op = spec["paths"]["/api/v1/mapping/{robot_id}/finish"]["post"]
    assert "merge" in op["description"] and "409" in op["responses"]
    assert "requestBody" in op and not op["requestBody"].get("required", False)
    props = spec["components"]["schemas"]["MappingFinish"]["properties"]["existing"]
    assert {"replace", "merge"} <= set(json.dumps(props).replace('"', " ").split())
    assert "map_existed" in spec["components"]["schemas"]["MappingPublic"]["properties"]


# -- item 8: deleting a map that robots are bound to ----------------------------------------------


def test_deleting_a_map_in_use_is_refused_unless_forced_then_robots_are_unbound(
    api: Parts, world: Scenario
) -> None:
    service, _, robot_bus, client = api
    r1 = Robot(robot_bus, "r1", world)
    run_to(service, r1, 40)
    start_mapping(client, world, "m1", "paper")
    m1 = Robot(robot_bus, "m1", world)
    run_to(service, m1, 5)

    refused = client.delete("/api/v1/maps/paper")
    assert refused.status_code == 409, refused.text
    detail = refused.json()["detail"]
    assert "'r1'" in detail and "'m1'" in detail and "force" in detail
    assert client.get("/api/v1/maps/paper").status_code == 200
    run_to(service, r1, 5)
    assert tracking(service, r1, world)  # nothing changed

    assert client.delete("/api/v1/maps/paper?force=true").status_code == 204
    assert client.get("/api/v1/maps/paper").status_code == 404
    robot = client.get("/api/v1/robots/r1").json()
    assert robot["map_id"] is None and robot["health"] == "unbound" and robot["pose"] is None
    assert "paper" in robot["unbound_reason"]
    assert client.get("/api/v1/robots/r1/pose").status_code == 404
    assert client.get("/api/v1/mapping/m1").status_code == 404  # cancelled
    assert client.get("/api/v1/robots/m1").json()["health"] == "unbound"
    listed = {r["robot_id"]: r for r in client.get("/api/v1/robots").json()["items"]}
    assert listed["r1"]["health"] == "unbound"

    # Its messages are not stepped on the deleted map: counted as rejected, no_map.
    no_map = service.rejected.get("no_map", 0)
    updates = service.metrics().filter_updates
    r1.run(5)
    wait_for(lambda: service.rejected.get("no_map", 0) == no_map + 15, 30.0, "15 no_map")
    assert service.metrics().filter_updates == updates
    assert service.pose("r1") is None
    metrics = client.get("/metrics").text
    assert 'beaconloc_messages_rejected_total{reason="no_map",kind="odom"}' in metrics

    # A new map with the same landmarks; binding the robot to it brings it back.
    lms = [
        {"id": int(i), "x": float(p[0]), "y": float(p[1])}
        for i, p in zip(world.landmarks.ids, world.landmarks.xyz, strict=True)
    ]
    created = client.post(
        "/api/v1/maps", json={"id": "again", "room": list(world.room), "landmarks": lms}
    )
    assert created.status_code == 201, created.text
    bound = client.put("/api/v1/robots/r1/map", json={"map_id": "again"})
    assert bound.status_code == 200, bound.text
    assert bound.json()["map_id"] == "again" and bound.json()["health"] != "unbound"
    run_to(service, r1, 80)
    assert client.get("/api/v1/robots/r1").json()["map_id"] == "again"
    assert tracking(service, r1, world)


def test_a_recreated_map_of_the_same_id_does_not_rebind_silently(
    api: Parts, world: Scenario
) -> None:
    service, _, robot_bus, client = api
    r1 = Robot(robot_bus, "r1", world)
    run_to(service, r1, 10)
    assert client.delete("/api/v1/maps/paper?force=true").status_code == 204
    assert client.post("/api/v1/maps", json={"id": "paper"}).status_code == 201
    beacon = {"id": "b9", "x": 1.0, "y": 1.0, "radius": 1.0}
    assert client.post("/api/v1/maps/paper/beacons", json=beacon).status_code == 201
    assert client.get("/api/v1/robots/r1").json()["health"] == "unbound"
    assert client.put("/api/v1/robots/r1/map", json={"map_id": "paper"}).status_code == 200
    assert client.get("/api/v1/robots/r1").json()["map_id"] == "paper"


def test_deleting_a_map_nobody_uses_still_works(api: Parts) -> None:
    client = api[3]
    assert client.post("/api/v1/maps", json={"id": "spare"}).status_code == 201
    assert client.delete("/api/v1/maps/spare").status_code == 204
    assert client.delete("/api/v1/maps/spare").status_code == 404
    assert client.delete("/api/v1/maps/nothing?force=true").status_code == 404


# -- item 6: the service never serves a non-finite pose -------------------------------------------


def finite_pose(client: TestClient, robot_id: str) -> dict:
    r = client.get(f"/api/v1/robots/{robot_id}/pose")
    assert r.status_code == 200, r.text
    pose = r.json()
    numbers = [pose[k] for k in ("x", "y", "theta", "position_std", "heading_std")]
    numbers += [v for row in pose["cov"] for v in row]
    assert all(isinstance(v, float | int) and math.isfinite(v) for v in numbers), pose
    return dict(pose)


def test_a_cloud_thrown_to_1e308_is_reported_lost_finite_and_recovers(
    api: Parts, world: Scenario
) -> None:
    service, _, robot_bus, client = api
    r1 = Robot(robot_bus, "r1", world)
    run_to(service, r1, 40)

    def throw(worker: object) -> None:  # whatever the API lets through, the filter holds
        worker.sessions["r1"].localizer.relocalize(np.full((500, 3), 1e308))  # type: ignore[attr-defined]

    service._call("r1", throw)
    run_to(service, r1, 1)
    assert finite_pose(client, "r1")["health"] == "lost"
    robot = client.get("/api/v1/robots/r1").json()
    assert robot["health"] == "lost" and robot["counters"]["reseeded_clouds"] == 1
    run_to(service, r1, 80)
    assert tracking(service, r1, world)
    assert finite_pose(client, "r1")["health"] == "tracking"


def test_a_relocalize_circle_of_radius_1e308_never_yields_a_null_pose(
    api: Parts, world: Scenario
) -> None:
    service, _, robot_bus, client = api
    r1 = Robot(robot_bus, "r1", world)
    run_to(service, r1, 40)
    body = {"mode": "circle", "circle": {"x": 5.0, "y": 5.0, "radius": 1e308}}
    r = client.post("/api/v1/robots/r1/relocalize", json=body)
    assert r.status_code in (202, 422), r.text  # 422 once the input bounds refuse it
    run_to(service, r1, 1)
    pose = finite_pose(client, "r1")
    assert r.status_code == 422 or pose["health"] == "lost"
    run_to(service, r1, 80)
    assert tracking(service, r1, world)


def test_nan_odometry_moves_nothing_and_the_pose_stays_finite(api: Parts, world: Scenario) -> None:
    service, _, robot_bus, client = api
    r1 = Robot(robot_bus, "r1", world)
    run_to(service, r1, 40)
    rejected = sum(service.rejected.values())
    bad = Odometry(robot_id="r1", seq=10_000, t=r1.t(40), dx=float("nan"), dy=0.0, dtheta=0.0)
    robot_bus.publish(KEYS.robot("r1", "odom"), encode(bad), encoding=encoding_of(Odometry))
    r1.k = 41  # step 40's odometry was the bad one; its readings follow as usual
    r1.landmarks(40)
    r1.beacons(40)
    wait_for(lambda: t_of(service, "r1") == r1.t(40), 30.0, "step 40 applied")
    counters = client.get("/api/v1/robots/r1").json()["counters"]
    # dropped by the session (or refused earlier by the protocol's input bounds)
    assert counters["nonfinite_odometry"] == 1 or sum(service.rejected.values()) > rejected
    finite_pose(client, "r1")
    run_to(service, r1, 30)
    assert tracking(service, r1, world)


def test_the_pose_schema_refuses_nan_and_null() -> None:
    good = {
        "robot_id": "r1",
        "t": 1.0,
        "server_time": 2.0,
        "x": 1.0,
        "y": 2.0,
        "theta": 0.1,
        "cov": [[0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.01]],
        "position_std": 0.3,
        "heading_std": 0.1,
        "health": "tracking",
        "n_particles": 500,
        "map_id": "paper",
    }
    schemas.PosePublic(**good)  # type: ignore[arg-type]
    for field, value in [
        ("x", float("nan")),
        ("y", None),
        ("theta", float("inf")),
        ("position_std", float("nan")),
        ("cov", [[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]),
        ("cov", [[1.0, 0.0], [0.0, 1.0]]),
    ]:
        with pytest.raises(ValidationError):
            schemas.PosePublic(**{**good, field: value})  # type: ignore[arg-type]
    spec = schemas.PosePublic.model_json_schema()
    for field in ("x", "y", "theta", "cov", "position_std"):
        assert field in spec["required"]
        assert "anyOf" not in spec["properties"][field]  # not nullable
