"""ROS 2 robot namespaces through REST (``/api/v1/ros2/namespaces``) over the in-memory
bus: listed, added and removed at runtime; the adapter declares and undeclares the
robot's subscriptions and graph tokens; a robot added this way localizes."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.api.app import create_app
from server.bus.memory import InMemoryBus
from server.bus.ros2 import NamespaceConflict, NamespaceNotServed, Ros2Adapter, Ros2Config
from server.protocol.ros2 import cdr, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.typehash import type_hash
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService
from tests.support import wait_for
from tests.test_ros2_adapter import ZID, RosRobot, errors, key, make_service

API = "/api/v1/ros2/namespaces"
TOKEN = "ros2-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=300), 11)


@pytest.fixture
def stack(
    tmp_path: Path, world: Scenario
) -> Iterator[tuple[TestClient, LocalizationService, InMemoryBus, Ros2Adapter]]:
    """(REST client with the token, service, the robots' bus, an adapter serving nothing)."""
    with make_service(tmp_path, world) as service:
        server_bus = InMemoryBus()
        robot_bus = server_bus.peer()
        adapter = Ros2Adapter(server_bus, service, Ros2Config(namespaces=()), zid=ZID)
        app = create_app(service, api_token=TOKEN, ros2=lambda: adapter)
        try:
            with TestClient(app) as client:
                yield client, service, robot_bus, adapter
        finally:
            adapter.close()
            robot_bus.close()
            server_bus.close()


def graph(bus: InMemoryBus) -> dict[str, set[str]]:
    """The topics of the beaconloc node's alive publisher and subscription tokens."""
    tokens: dict[str, bool] = {}
    watch = bus.watch_liveliness(wire.domain_tokens(0), lambda k, a: tokens.__setitem__(k, a))
    watch.close()
    out: dict[str, set[str]] = {wire.PUBLISHER: set(), wire.SUBSCRIPTION: set()}
    for k, alive in tokens.items():
        t = wire.parse_token(k)
        if alive and t.zid == ZID and t.kind in out and t.topic is not None:
            out[t.kind].add(t.topic)
    return out


def test_namespaces_are_listed_added_and_removed(stack) -> None:
    client, _service, bus, adapter = stack
    r = client.get(API)
    assert r.status_code == 200
    assert r.json() == {
        "items": [],
        "total": 0,
        "limit": 1000,
        "offset": 0,
        "domain_id": 0,
        "node_name": "beaconloc",
        "rmw_zenoh": "rmw_zenoh_cpp >= 0.2.4 (Jazzy), >= 0.6.0 (Rolling)",
        "older_peers": {},
        "laser_scans_received": 0,
        "scan_pose_from_tf": 0,
        "scan_pose_from_setting": 0,
    }
    assert graph(bus) == {wire.PUBLISHER: set(), wire.SUBSCRIPTION: set()}

    r = client.put(f"{API}/robot1", headers=AUTH)
    assert r.status_code == 201, r.text
    assert r.json() == {"namespace": "/robot1", "robot_id": "robot1"}
    r = client.put(f"{API}/robot1/", headers=AUTH)  # idempotent, normalized the same way
    assert r.status_code == 200 and r.json()["namespace"] == "/robot1"
    r = client.put(f"{API}/fleet/r1", headers=AUTH)
    assert r.status_code == 201 and r.json() == {"namespace": "/fleet/r1", "robot_id": "fleet_r1"}
    assert graph(bus) == {
        wire.SUBSCRIPTION: {
            f"{ns}/{t}"
            for ns in ("/robot1", "/fleet/r1")
            for t in ("odom", "landmarks", "beacons", "initialpose", "scan", "tf", "tf_static")
        },
        wire.PUBLISHER: {
            f"{ns}/{t}"
            for ns in ("/robot1", "/fleet/r1")
            for t in ("amcl_pose", "particle_cloud", "tf")
        },
    }
    r = client.get(API)
    assert [i["namespace"] for i in r.json()["items"]] == ["/robot1", "/fleet/r1"]
    assert r.json()["total"] == 2
    r = client.get(API, params={"limit": 1, "offset": 1})
    assert [i["namespace"] for i in r.json()["items"]] == ["/fleet/r1"]
    assert client.get(API, params={"limit": 1001}).status_code == 422

    # another namespace with the same robot id
    r = client.put(f"{API}/fleet_r1", headers=AUTH)
    assert r.status_code == 409 and "fleet_r1" in r.json()["detail"], r.text

    r = client.delete(f"{API}/robot1", headers=AUTH)
    assert r.status_code == 200 and r.json() == {"namespace": "/robot1", "robot_id": "robot1"}
    g = graph(bus)
    assert not any(t.startswith("/robot1/") for t in g[wire.SUBSCRIPTION] | g[wire.PUBLISHER])
    assert "/fleet/r1/tf" in g[wire.PUBLISHER]  # still one robot
    r = client.delete(f"{API}/robot1", headers=AUTH)
    assert r.status_code == 404 and "/robot1" in r.json()["detail"]
    assert client.delete(f"{API}/fleet/r1", headers=AUTH).status_code == 200
    assert graph(bus) == {wire.PUBLISHER: set(), wire.SUBSCRIPTION: set()}
    assert client.get(API).json()["items"] == []
    assert adapter.namespaces == {}
    # and back: its tf publisher is declared again with the robot
    assert client.put(f"{API}/robot1", headers=AUTH).status_code == 201
    assert "/robot1/tf" in graph(bus)[wire.PUBLISHER]


@pytest.mark.parametrize(
    ("path", "says"),
    [
        ("robot%201", "not a ROS name"),
        ("1robot", "not a ROS name"),
        ("r/" * 200, "at most 256"),
        ("r" * 300, "at most 256"),
        ("r" * 65, "[A-Za-z0-9_-]{1,64}"),
        ("a/" + "b" * 63, "[A-Za-z0-9_-]{1,64}"),  # robot id a_bbb… of 65 characters
        ("r%C3%A9", "not a ROS name"),
        ("r%00", "not a ROS name"),
    ],
)
def test_bad_namespaces_get_a_clear_422(stack, path: str, says: str) -> None:
    client, _service, bus, adapter = stack
    for method in (client.put, client.delete):
        r = method(f"{API}/{path}", headers=AUTH)
        assert r.status_code == 422, (path, r.status_code, r.text)
        assert says in r.json()["detail"], r.text
    assert adapter.namespaces == {}
    assert graph(bus)[wire.SUBSCRIPTION] == set()


def test_the_root_namespace_is_the_root_robot(stack) -> None:
    """nav2's single-robot layout (``/amcl_pose``, ``/tf``): the namespace ``/``, written
    ``%2F`` in the path (or left empty), is robot ``root``."""
    client, _service, bus, _adapter = stack
    r = client.put(f"{API}/%2F", headers=AUTH)
    assert r.status_code == 201 and r.json() == {"namespace": "/", "robot_id": "root"}
    assert {"/odom", "/initialpose"} <= graph(bus)[wire.SUBSCRIPTION]
    assert {"/amcl_pose", "/particle_cloud", "/tf"} <= graph(bus)[wire.PUBLISHER]
    r = client.put(f"{API}/", headers=AUTH)  # the same namespace: served already
    assert r.status_code == 200 and r.json()["robot_id"] == "root", r.text
    assert client.delete(f"{API}/%2F", headers=AUTH).json()["robot_id"] == "root"


def test_writes_need_the_token(stack) -> None:
    client, *_ = stack
    assert client.get(API).status_code == 200  # reads open by default
    for method in (client.put, client.delete):
        r = method(f"{API}/robot1")
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        r = method(f"{API}/robot1", headers={"Authorization": "Bearer wrong"})
        assert r.status_code == 403
    assert client.get(API).json()["items"] == []


def test_without_the_adapter_the_routes_say_it_is_off(tmp_path: Path, world: Scenario) -> None:
    with make_service(tmp_path, world) as service:
        client = TestClient(create_app(service))  # no ros2=: the adapter is off
        for method, url in (("GET", API), ("PUT", f"{API}/robot1"), ("DELETE", f"{API}/r")):
            r = client.request(method, url)
            assert r.status_code == 409, r.text
            assert "ROS 2 adapter is off" in r.json()["detail"]
            assert "BEACONLOC_ROS2" in r.json()["detail"]
        client = TestClient(create_app(service, ros2=lambda: "not running yet: no bus"))
        r = client.put(f"{API}/robot1")
        assert (r.status_code, r.json()) == (409, {"detail": "not running yet: no bus"})


def test_a_robot_added_through_rest_localizes_and_stops_when_removed(stack, world) -> None:
    client, service, bus, _adapter = stack
    robot = RosRobot(bus, world)
    robot.step()  # before its namespace is served: nothing reaches the service
    assert service.robot_ids() == []
    assert client.put(f"{API}/robot1", headers=AUTH).status_code == 201
    poses: list[Any] = []
    bus.subscribe(key("amcl_pose", it.POSE_WITH_COVARIANCE_STAMPED), poses.append)
    n = 80
    errs = errors(service, world, n, robot.step)
    steady = float(np.mean(errs[n // 4 :]))
    assert steady <= 0.2, f"steady-state mean error {steady:.3f} m"
    assert service.rejected == {}
    wait_for(lambda: len(poses) >= n - 1, what="the amcl_pose outputs")
    last = cdr.decode(poses[-1].payload, it.POSE_WITH_COVARIANCE_STAMPED)
    assert last.header.frame_id == "map"

    assert client.delete(f"{API}/robot1", headers=AUTH).status_code == 200
    received = service.metrics().messages_received
    before = (dict(received), len(poses), service.pose("robot1"))
    for _ in range(5):
        robot.step()
    received = service.metrics().messages_received
    assert (dict(received), len(poses), service.pose("robot1")) == before
    assert service.robot("robot1").map_id == "paper"  # the service keeps the robot


def test_a_driver_alive_before_the_namespace_is_added_makes_the_robot_online(stack, world) -> None:
    client, service, bus, _adapter = stack
    driver = wire.Token(
        0,
        "ffff",
        "0",
        "1",
        wire.PUBLISHER,
        "/robot1",
        "driver",
        topic="/robot1/odom",
        type_name=it.ODOMETRY,
        type_hash=type_hash(it.ODOMETRY),
        qos=wire.Qos(depth=10),
    )
    token = bus.liveliness_token(driver.key())
    assert client.put(f"{API}/robot1", headers=AUTH).status_code == 201
    RosRobot(bus, world).step()
    wait_for(lambda: service.robots() and service.robot("robot1").online, what="robot online")
    assert client.delete(f"{API}/robot1", headers=AUTH).status_code == 200
    wait_for(lambda: not service.robot("robot1").online, what="offline once not served")
    token.close()


def test_the_adapter_api_directly(tmp_path: Path, world: Scenario) -> None:
    with make_service(tmp_path, world) as service:
        bus = InMemoryBus()
        adapter = Ros2Adapter(bus, service, Ros2Config(namespaces=("/a",)), zid=ZID)
        assert adapter.add_namespace("b/") == "b"
        assert adapter.namespaces == {"/a": "a", "/b": "b"}
        with pytest.raises(NamespaceConflict):
            adapter.add_namespace("/b")
        with pytest.raises(NamespaceNotServed):
            adapter.remove_namespace("/c")
        with pytest.raises(ValueError):
            adapter.add_namespace("/robot 1")
        assert adapter.add_namespace("/") == "root"  # nav2's single-robot layout
        assert adapter.remove_namespace("") == "root"
        assert adapter.remove_namespace("/a") == "a"
        assert adapter.robot_ids == ("b",)
        few = Ros2Adapter(bus, service, Ros2Config((), max_namespaces=1), zid=ZID[::-1])
        few.add_namespace("/x")
        with pytest.raises(NamespaceConflict, match="1 namespaces are served already"):
            few.add_namespace("/y")
        few.close()
        adapter.close()
        with pytest.raises(RuntimeError):
            adapter.add_namespace("/d")
        assert bus.closed is False
        bus.close()


def test_settings_use_the_same_namespace_check(monkeypatch: pytest.MonkeyPatch) -> None:
    from pydantic import ValidationError

    from beaconloc.runner import ros2_enabled
    from server.settings import Settings

    for bad in ("/" + "r" * 65, "r" * 300, "/a/" + "b" * 63):
        with pytest.raises(ValidationError, match=r"1,64|at most 256"):
            Settings.load(ros2_namespaces=[bad])
    # one robot id, one namespace: the adapter's robot_id_of decides, as for REST (409)
    with pytest.raises(ValidationError, match="robot 'fleet_r1' is named already by '/fleet/r1'"):
        Settings.load(ros2_namespaces="/fleet/r1,/fleet_r1")
    with pytest.raises(ValidationError, match="'/robot1' is listed twice"):
        Settings.load(ros2_namespaces="/robot1,robot1/")
    assert Settings.load(ros2_namespaces="/fleet/r1,/r1").ros2_namespaces == ["/fleet/r1", "/r1"]
    assert not ros2_enabled(Settings.load())
    assert ros2_enabled(Settings.load(ros2_namespaces="/robot1"))
    monkeypatch.setenv("BEACONLOC_ROS2", "true")
    assert ros2_enabled(Settings.load())
    monkeypatch.setenv("BEACONLOC_ROS2", "false")
    assert not ros2_enabled(Settings.load(ros2_namespaces="/robot1"))


@pytest.mark.slow
def test_over_a_real_router_a_namespace_added_through_rest_is_served(
    tmp_path: Path, world: Scenario
) -> None:
    """The adapter started with no namespaces (BEACONLOC_ROS2=true) on a real Zenoh
    session; a robot's graph tokens and data follow PUT and DELETE."""
    import json

    import zenoh

    from beaconloc.runner import _ros2_adapter
    from server.bus.zenoh_bus import ZenohBus
    from server.settings import Settings
    from tests.test_bus import free_tcp_port

    port = free_tcp_port()
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(config)
    endpoint = f"tcp/127.0.0.1:{port}"
    with make_service(tmp_path, world) as service:
        bus = ZenohBus.open([endpoint])
        robot_bus = ZenohBus.open([endpoint])
        adapter = _ros2_adapter(Settings(ros2=True), service, bus)
        tokens: dict[str, bool] = {}
        watch = robot_bus.watch_liveliness(
            wire.domain_tokens(0), lambda k, a: tokens.__setitem__(k, a)
        )

        def served() -> set[str]:
            parsed = [wire.parse_token(k) for k, a in tokens.items() if a]
            return {t.topic for t in parsed if t.zid == bus.zid and t.topic is not None}

        try:
            client = TestClient(create_app(service, api_token=TOKEN, ros2=lambda: adapter))
            assert client.get(API).json()["items"] == []
            r = client.put(f"{API}/robot1", headers=AUTH)
            assert r.status_code == 201, r.text
            wait_for(lambda: "/robot1/odom" in served() and "/robot1/tf" in served(), what="tokens")
            robot = RosRobot(robot_bus, world)
            wait_for(
                lambda: (robot.step(), service.pose("robot1") if service.robot_ids() else None)[1],
                what="an estimate of the robot added through REST",
            )
            assert client.delete(f"{API}/robot1", headers=AUTH).status_code == 200
            wait_for(lambda: served() == set(), what="its tokens undeclared")
        finally:
            watch.close()
            adapter.close()
            robot_bus.close()
            bus.close()
            router.close()
