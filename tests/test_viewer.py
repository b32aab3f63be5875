"""The 3D viewer without a browser: the listener, the scene it builds, history scrubbing,
the GUI actions (beacon placement through the service, relocalize, kidnap) and its port."""

from __future__ import annotations

import ast
import math
import socket
import time
import urllib.request
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from server.bus.base import Sample
from server.bus.memory import InMemoryBus
from server.core.modes import Mode, covering_cov
from server.core.se2 import wrap_angle
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    RobotCommand,
    Truth,
    decode,
    encode,
    encoding_of,
    f64,
    i64,
)
from server.service.service import LocalizationService, ServiceConfig
from server.service.session import Snapshot
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.support import wait_for
from web import geometry as geo
from web.history import History
from web.viewer import (
    CONFIRMED_COLOUR,
    TENTATIVE_COLOUR,
    Viewer,
    ViewerConfig,
    floor_point,
)

ROOT = Path(__file__).resolve().parents[1]
KEYS = Keys()
MAP = "lab"
LANDMARKS = [
    LandmarkRecord(id=0, x=1.0, y=1.0, z=1.2),
    LandmarkRecord(id=1, x=8.0, y=1.5, z=None),
    LandmarkRecord(id=2, x=5.0, y=6.0, z=0.3),
    LandmarkRecord(id=3, x=2.0, y=7.0, z=None),
]
BEACONS = [
    BeaconRecord(id="b0", x=2.0, y=2.0, z=2.5, radius=1.0, kind="ir"),
    BeaconRecord(id="b1", x=7.0, y=5.0, radius=1.5, kind="radio"),
]


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def snapshot(
    robot_id: str = "r1",
    seq: int = 1,
    *,
    xy: tuple[float, float] = (3.0, 4.0),
    n: int = 200,
    spread: float = 0.2,
    t: float | None = None,
    map_id: str = MAP,
    seed: int = 0,
) -> Snapshot:
    rng = np.random.default_rng(seed)
    particles = np.column_stack(
        [
            rng.normal(xy[0], spread, n),
            rng.normal(xy[1], spread, n),
            rng.uniform(-np.pi, np.pi, n),
        ]
    )
    return Snapshot(
        robot_id=robot_id,
        seq=seq,
        t=float(seq) * 0.1 if t is None else t,
        server_time=time.time(),
        mean=np.array([xy[0], xy[1], 0.3]),
        cov=np.diag([spread**2, spread**2, 0.01]),
        position_std=spread,
        heading_std=0.1,
        health="tracking",
        n_particles=n,
        map_id=map_id,
        particles=particles,
    )


@pytest.fixture
def service(tmp_path: Path) -> Iterator[LocalizationService]:
    store = SqliteStore(tmp_path / "viewer.sqlite")
    svc = LocalizationService(store, ServiceConfig(n_particles=300, default_map=MAP, seed=1))
    svc.create_map(MapRecord(id=MAP, name="lab", room=(0.0, 0.0, 10.0, 8.0)), LANDMARKS)
    for b in BEACONS:
        svc.create_beacon(MAP, b)
    svc.start()
    try:
        yield svc
    finally:
        svc.stop()
        store.close()


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


@pytest.fixture
def viewer(service: LocalizationService, clock: FakeClock) -> Iterator[Viewer]:
    v = Viewer(service, ViewerConfig(port=0, render_thread=False), clock=clock)
    v.start()
    try:
        yield v
    finally:
        v.stop()


def feed_robot(service: LocalizationService, robot_id: str, frames: int) -> None:
    """Real bus payloads through ``service.ingest``: odometry plus empty readings."""
    for k in range(frames):
        t = 100.0 + 0.1 * k
        service.ingest(
            robot_id,
            "odom",
            encode(Odometry(robot_id=robot_id, seq=k, t=t, dx=0.01, dy=0.0, dtheta=0.0)),
        )
        service.ingest(
            robot_id,
            "landmarks",
            encode(
                LandmarkObservations(
                    robot_id=robot_id, seq=k, t=t, ids=i64([]), ranges=f64([]), bearings=f64([])
                )
            ),
        )
        service.ingest(
            robot_id,
            "beacons",
            encode(BeaconObservations(robot_id=robot_id, seq=k, t=t, ids=[], rssi=f64([]))),
        )


# --------------------------------------------------------------------------- listener


def test_the_listener_keeps_a_bounded_history_and_never_raises(
    service: LocalizationService,
) -> None:
    """The listener runs on the service's worker thread: it must neither raise nor grow.
    (How fast it is, is measured by ``beaconloc bench viewer``, not asserted here.)"""
    v = Viewer(service, ViewerConfig(port=0, max_snapshots=500))
    snaps = [snapshot(f"r{k % 3}", k, n=50) for k in range(1000)]
    for _ in range(36):  # 36k snapshots: the ring buffers are long full
        for s in snaps:
            v.on_snapshot(s)
    assert v.history.snapshots_received == 36_000
    assert v.history.latest("r1") is not None
    # Bounded memory: each robot keeps at most max_snapshots.
    assert all(len(t.snapshots) <= 500 for t in v.history._tracks.values())
    # Odd but valid snapshots are stored, not rejected.
    v.on_snapshot(snapshot("odd", 1, n=0))
    nan = snapshot("odd", 2)
    nan.mean[:] = np.nan
    v.on_snapshot(nan)
    assert v.history.latest("odd") is nan


def test_the_listener_is_registered_and_gets_the_service_snapshots(
    service: LocalizationService, viewer: Viewer
) -> None:
    assert viewer.on_snapshot in service._listeners
    feed_robot(service, "r7", 5)
    wait_for(lambda: viewer.history.latest("r7") is not None)
    snap = viewer.history.latest("r7")
    assert snap is not None and snap.map_id == MAP and snap.particles.shape[1] == 3


# --------------------------------------------------------------------------- the scene


def test_a_render_pass_builds_the_map_beacons_and_one_cloud_per_robot(viewer: Viewer) -> None:
    for i in range(3):
        viewer.on_snapshot(snapshot(f"r{i + 1}", 1, xy=(2.0 + 2 * i, 3.0), n=150 + i, seed=i))
    viewer.render_once()
    names = set(viewer.nodes)
    assert {"/map/grid", "/map/room", "/landmarks/points", "/landmarks/stems"} <= names
    for b in BEACONS:
        for part in ("disc", "ring", "stem", "marker", "label"):
            assert f"/beacons/{b.id}/{part}" in names
    clouds = sorted(n for n in names if n.startswith("/particles/") and n.endswith("/cloud"))
    assert clouds == ["/particles/r1/cloud", "/particles/r2/cloud", "/particles/r3/cloud"]
    for i in range(3):
        rid = f"r{i + 1}"
        ellipse = f"/robots/{rid}/modes/0/ellipse"
        for name in (f"/robots/{rid}/pose", ellipse, f"/paths/{rid}/estimate"):
            assert name in names
        cloud = viewer.nodes[f"/particles/{rid}/cloud"]
        assert cloud.precision == "float32" and cloud.points.dtype == np.float32
        assert cloud.points.shape == (150 + i, 3)
        # viser knows the node under the same name (it is what the browser gets)
        assert viewer.server.scene.get_handle_by_name(f"/particles/{rid}/cloud") is cloud
    # Landmarks at their stored height, 0.5 m where unknown.
    pts = viewer.nodes["/landmarks/points"].points
    assert pts.shape == (4, 3)
    np.testing.assert_allclose(pts[:, 2], [1.2, 0.5, 0.3, 0.5], atol=1e-6)
    # Beacon markers where mounted (default height where unknown), coloured by kind.
    np.testing.assert_allclose(viewer.nodes["/beacons/b0/marker"].position, [2.0, 2.0, 2.5])
    np.testing.assert_allclose(
        viewer.nodes["/beacons/b1/marker"].position, [7.0, 5.0, viewer.config.default_beacon_z]
    )
    assert viewer.nodes["/beacons/b0/marker"].color != viewer.nodes["/beacons/b1/marker"].color


def test_nodes_are_updated_in_place_with_each_new_snapshot(viewer: Viewer) -> None:
    viewer.on_snapshot(snapshot("r1", 1, xy=(3.0, 3.0)))
    viewer.render_once()
    cloud = viewer.nodes["/particles/r1/cloud"]
    pose = viewer.nodes["/robots/r1/pose"]
    later = snapshot("r1", 2, xy=(6.0, 5.0), n=300, seed=5)
    viewer.on_snapshot(later)
    viewer.render_once()
    assert viewer.nodes["/particles/r1/cloud"] is cloud and viewer.nodes["/robots/r1/pose"] is pose
    np.testing.assert_allclose(cloud.points[:, :2], later.particles[:, :2], atol=1e-5)
    np.testing.assert_allclose(pose.position[:2], [6.0, 5.0])


def test_layers_heading_modes_and_the_robot_selector(viewer: Viewer) -> None:
    for i in range(2):
        viewer.on_snapshot(snapshot(f"r{i + 1}", 1, n=400))
    viewer.render_once()
    assert viewer.gui["robot"].options == ("r1", "r2")
    assert viewer.selected_robot == "r1"
    assert "r2" in viewer.gui["status"].content and "tracking" in viewer.gui["status"].content
    headings = viewer.nodes["/particles/r1/headings"]
    assert headings.visible and headings.points.shape == (viewer.config.heading_arrows, 2, 3)
    viewer.layers["particles"] = False
    viewer.layers["beacons"] = False
    viewer.render_once()
    assert not viewer.nodes["/particles"].visible and not viewer.nodes["/beacons"].visible
    assert viewer.nodes["/landmarks"].visible
    viewer.layers["particles"] = True
    viewer.heading_mode = "height (Fig. 8)"
    viewer.render_once()
    snap = viewer.history.latest("r1")
    assert snap is not None
    z = viewer.nodes["/particles/r1/cloud"].points[:, 2]
    expected = (wrap_angle(snap.particles[:, 2]) + np.pi) * geo.HEADING_HEIGHT_M / (2 * np.pi)
    np.testing.assert_allclose(z, expected, atol=1e-5)
    assert not headings.visible


def test_truth_and_beacon_detections_arrive_over_the_bus(viewer: Viewer, clock: FakeClock) -> None:
    bus = InMemoryBus()
    viewer.connect_bus(bus.peer(), KEYS)
    viewer.on_snapshot(snapshot("r1", 1, t=5.0))
    for k, t in enumerate((4.9, 5.0, 5.1)):
        truth = Truth(robot_id="r1", seq=k, t=t, x=3.0 + k, y=4.0, theta=0.5)
        bus.publish(KEYS.robot("r1", "truth"), encode(truth), encoding=encoding_of(Truth))
    seen = BeaconObservations(robot_id="r1", seq=0, t=5.0, ids=["b0"], rssi=f64([np.nan]))
    bus.publish(KEYS.robot("r1", "beacons"), encode(seen))
    bus.publish(KEYS.robot("r1", "truth"), b"\x00garbage")  # ignored, not raised
    viewer.render_once()
    truth_node = viewer.nodes["/truth/r1/pose"]
    assert truth_node.visible
    np.testing.assert_allclose(truth_node.position, [4.0, 4.0, 0.0])  # the truth at t = 5.0
    assert viewer.lit_beacons() == {"b0"}
    lit_colour = viewer.nodes["/beacons/b0/marker"].color
    clock.t += viewer.config.lit_s + 0.5
    viewer.render_once()
    assert viewer.lit_beacons() == set()
    assert viewer.nodes["/beacons/b0/marker"].color != lit_colour


# --------------------------------------------------------------------------- history


def test_history_returns_older_snapshots() -> None:
    clock = FakeClock(0.0)
    h = History(seconds=30.0, clock=clock)
    for k in range(100):  # one snapshot every 0.1 s
        clock.t = 0.1 * k
        h.add_snapshot(snapshot("r1", k))
    clock.t = 9.9
    latest = h.at("r1", 0.0)
    assert latest is not None and latest.seq == 99
    back = h.at("r1", 3.0)
    assert back is not None and back.seq == 69
    oldest = h.at("r1", 1000.0)
    assert oldest is not None and oldest.seq == 0
    assert h.oldest_age() == pytest.approx(9.9)
    clock.t = 35.0
    h.trim()  # keeps the last 30 s
    assert h.oldest_age() <= 30.0 + 1e-9
    kept = h.at("r1", 1000.0)
    assert kept is not None and kept.seq == 50
    clock.t = 500.0
    h.trim()
    kept = h.at("r1", 1000.0)
    assert kept is not None and kept.seq == 99  # the newest survives any trim


def test_scrubbing_renders_the_past_while_new_snapshots_arrive(
    viewer: Viewer, clock: FakeClock
) -> None:
    for k in range(100):
        clock.t += 0.1
        viewer.on_snapshot(snapshot("r1", k, xy=(1.0 + 0.05 * k, 4.0)))
    viewer.seconds_ago = 5.0
    viewer.render_once()
    pose = viewer.nodes["/robots/r1/pose"]
    assert pose.position[0] == pytest.approx(1.0 + 0.05 * 49, abs=1e-6)
    assert "5 s ago" in viewer.gui["status"].content
    for k in range(100, 110):  # the run goes on
        clock.t += 0.1
        viewer.on_snapshot(snapshot("r1", k, xy=(1.0 + 0.05 * k, 4.0)))
    viewer.render_once()
    assert pose.position[0] == pytest.approx(1.0 + 0.05 * 59, abs=1e-6)  # still 5 s back
    path = viewer.nodes["/paths/r1/estimate"].points
    assert path[:, :, 0].max() <= 1.0 + 0.05 * 59 + 1e-5  # no future in the path
    viewer.seconds_ago = 0.0
    viewer.render_once()
    assert pose.position[0] == pytest.approx(1.0 + 0.05 * 109, abs=1e-6)


# --------------------------------------------------------------------------- actions


def test_placing_a_beacon_goes_through_the_service(
    viewer: Viewer, service: LocalizationService, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[str, BeaconRecord]] = []
    real = service.create_beacon

    def spy(map_id: str, record: BeaconRecord) -> BeaconRecord:
        calls.append((map_id, record))
        return real(map_id, record)

    monkeypatch.setattr(service, "create_beacon", spy)
    viewer.render_once()
    assert not viewer.floor_click(4.0, 3.0).ok  # nothing armed yet
    viewer.beacon_radius, viewer.beacon_kind, viewer.beacon_z = 1.5, "radio", 2.0
    viewer.arm("beacon")
    assert viewer.armed == "beacon"
    result = viewer.floor_click(4.0, 3.0)
    assert result.ok, result.message
    assert viewer.armed is None
    assert len(calls) == 1 and calls[0][0] == MAP
    bid = calls[0][1].id
    stored = service.store.get_beacon(MAP, bid)
    assert (stored.x, stored.y, stored.z, stored.radius, stored.kind) == (
        4.0,
        3.0,
        2.0,
        1.5,
        "radio",
    )
    assert bid in service.map_model(MAP).beacons.ids  # running filters see it
    viewer.render_once()
    assert f"/beacons/{bid}/disc" in viewer.nodes
    # A click in the browser: a ray from above the floor point.
    viewer.beacon_id = "b-click"
    viewer.arm("beacon")
    viewer._on_click(
        SimpleNamespace(ray_origin=(6.0, 2.0, 10.0), ray_direction=(0, 0, -1.0), client=None)
    )
    assert service.store.get_beacon(MAP, "b-click").x == pytest.approx(6.0)
    # The same id again: refused by the store, reported, nothing raised.
    viewer.arm("beacon")
    again = viewer.floor_click(1.0, 1.0)
    assert not again.ok and "b-click" in again.message
    assert len(calls) == 3


def test_relocalize_calls_the_service(viewer: Viewer, service: LocalizationService) -> None:
    assert not viewer.relocalize().ok  # no robot yet
    feed_robot(service, "r1", 3)
    wait_for(lambda: viewer.history.latest("r1") is not None)
    viewer.render_once()
    assert viewer.selected_robot == "r1"
    assert viewer.relocalize().ok
    viewer.relocalize_radius = 0.5
    viewer.arm("relocalize")
    result = viewer.floor_click(5.0, 4.0)
    assert result.ok, result.message
    poses = service._worker_of("r1").sessions["r1"].localizer.poses
    assert poses is not None
    assert np.all(np.hypot(poses[:, 0] - 5.0, poses[:, 1] - 4.0) <= 0.5 + 1e-9)
    assert not viewer.relocalize("nobody").ok


def test_kidnap_publishes_a_robot_command(viewer: Viewer) -> None:
    assert not viewer.kidnap("r1").ok  # no bus yet
    bus = InMemoryBus()
    got: list[Sample] = []
    bus.subscribe(KEYS.all_robots("cmd"), got.append)
    viewer.connect_bus(bus.peer(), KEYS)
    assert viewer.kidnap("r1").ok
    assert [s.key for s in got] == ["beaconloc/robot/r1/cmd"]
    cmd = decode(RobotCommand, got[0].payload)
    assert cmd.robot_id == "r1" and cmd.kind == "kidnap"
    assert (cmd.x, cmd.y, cmd.theta) == (None, None, None)  # a random pose
    assert got[0].encoding == encoding_of(RobotCommand)


# --------------------------------------------------------------------------- lifecycle


def test_the_viewer_starts_and_stops_freeing_its_port(service: LocalizationService) -> None:
    port = free_port()
    for _ in range(2):  # the second start on the same port proves the first freed it
        v = Viewer(service, ViewerConfig(port=port))
        v.start()
        try:
            assert v.port == port and v.url == f"http://127.0.0.1:{port}"
            with urllib.request.urlopen(v.url, timeout=60) as resp:
                assert resp.status == 200 and b"<html" in resp.read(2000).lower()
        finally:
            v.stop()
        assert not v.running
        with socket.socket() as s:
            s.bind(("127.0.0.1", port))  # free again


def test_the_render_thread_idles_without_a_browser(service: LocalizationService) -> None:
    v = Viewer(service, ViewerConfig(port=0, render_hz=50.0))
    v.start()
    try:
        v.on_snapshot(snapshot("r1", 1))
        wait_for(lambda: v.loop_passes >= 5)  # the thread has gone round, idle
        assert v.render_passes == 0  # nobody watching: no work
    finally:
        v.stop()
    v2 = Viewer(service, ViewerConfig(port=0, render_hz=50.0, idle_without_clients=False))
    v2.start()
    try:
        v2.on_snapshot(snapshot("r1", 1))
        wait_for(lambda: v2.render_passes >= 3)
        assert v2.render_errors == 0 and "/particles/r1/cloud" in v2.nodes
    finally:
        v2.stop()


# --------------------------------------------------------------------------- geometry


def ambiguous(snap: Snapshot) -> Snapshot:
    """``snap`` as a belief of two modes of weight 0.5, at its mean and 4 m along +x."""
    near = np.diag([0.04, 0.01, 0.01])
    modes = (
        Mode(mean=snap.mean, cov=near, weight=0.5),
        Mode(mean=snap.mean + np.array([4.0, 0.0, 0.0]), cov=near, weight=0.5),
    )
    cov = covering_cov(modes, modes[0].mean)
    return replace(snap, cov=cov, health="ambiguous", modes=modes)


def test_an_ambiguous_robot_draws_one_ellipse_per_mode_with_its_weight(viewer: Viewer) -> None:
    viewer.on_snapshot(ambiguous(snapshot("r1", 1, xy=(3.0, 4.0))))
    viewer.render_once()
    nodes = viewer.nodes
    for k, x in enumerate((3.0, 7.0)):
        ellipse = nodes[f"/robots/r1/modes/{k}/ellipse"]
        assert ellipse.visible and ellipse.points.dtype == np.float32
        np.testing.assert_allclose(ellipse.points[:, 0, :2].mean(axis=0), [x, 4.0], atol=1e-5)
        assert nodes[f"/robots/r1/modes/{k}/weight"].text == "50 %"
        assert nodes[f"/robots/r1/modes/{k}/weight"].visible
    assert "/robots/r1/modes/2/ellipse" not in nodes
    assert nodes["/robots/r1/label"].text == "r1 · ambiguous: 2 modes"
    viewer.panel.update_status(time.time() + 10.0)
    assert "ambiguous: 2 modes" in viewer.gui["status"].content
    viewer.on_snapshot(snapshot("r1", 2, xy=(3.0, 4.0)))  # one mode again (no modes: the mean)
    viewer.render_once()
    assert nodes["/robots/r1/modes/0/ellipse"].visible
    assert not nodes["/robots/r1/modes/1/ellipse"].visible
    assert not nodes["/robots/r1/modes/0/weight"].visible  # one mode: no weight label
    assert nodes["/robots/r1/label"].text == "r1 · tracking"


def test_a_modes_ellipse_is_its_95_percent_position_region() -> None:
    mean = np.array([1.0, 2.0, 0.3])
    c = np.array([[4.0, 1.2], [1.2, 1.0]])
    cov = np.zeros((3, 3))
    cov[:2, :2], cov[2, 2] = c, 0.5  # the heading's variance is not drawn
    segs = geo.mode_ellipse_segments(mean, cov, 0.04, n=96)
    assert segs.shape == (96, 2, 3) and segs.dtype == np.float32
    np.testing.assert_allclose(segs[1:, 0], segs[:-1, 1])  # a closed chain of segments
    np.testing.assert_allclose(segs[0, 0], segs[-1, 1])
    assert np.all(segs[:, :, 2] == np.float32(0.04))
    d = segs[:, 0, :2].astype(np.float64) - mean[:2]
    r2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(c), d)
    # every vertex on the ellipse whose inside holds 95 % of a 2-D Gaussian
    np.testing.assert_allclose(r2, geo.POSITION_95_SIGMA**2, rtol=1e-5)
    assert 1.0 - math.exp(-(geo.POSITION_95_SIGMA**2) / 2.0) == pytest.approx(0.95)
    inside = np.einsum(
        "ni,ij,nj->n",
        z := np.random.default_rng(0).multivariate_normal([0.0, 0.0], c, 20_000),
        np.linalg.inv(c),
        z,
    )
    assert np.mean(inside <= geo.POSITION_95_SIGMA**2) == pytest.approx(0.95, abs=0.01)
    # its major axis is the covariance's leading eigenvector
    values, vectors = np.linalg.eigh(c)
    far = d[np.argmax(np.hypot(d[:, 0], d[:, 1]))]
    assert abs(far @ vectors[:, 1]) == pytest.approx(np.hypot(*far), rel=1e-3)
    assert np.hypot(*far) == pytest.approx(geo.POSITION_95_SIGMA * math.sqrt(values[1]), rel=1e-3)
    assert geo.weight_text(0.5) == "50 %" and geo.weight_text(0.001) == "<1 %"
    full, light = geo.mode_colour((90, 150, 240), 1.0), geo.mode_colour((90, 150, 240), 0.1)
    assert sum(light) < sum(full)


def test_the_covariance_ellipse_is_two_sigma() -> None:
    xy = geo.ellipse_xy(np.array([1.0, 2.0, 0.0]), np.diag([4.0, 1.0, 0.1]), n=360)
    assert xy[:, 0].max() == pytest.approx(1.0 + 4.0, abs=1e-3)
    assert xy[:, 1].max() == pytest.approx(2.0 + 2.0, abs=1e-3)


def test_geometry_helpers() -> None:
    assert floor_point((1.0, 2.0, 4.0), (1.0, 0.0, -2.0)) == (3.0, 2.0)
    assert floor_point((1.0, 2.0, 4.0), (1.0, 0.0, 1.0)) is None  # looking up
    assert floor_point(None, None) is None
    colours = geo.density_colours(np.random.default_rng(0).normal(0, 1, (1000, 2)), (66, 165, 245))
    assert colours.shape == (1000, 3) and colours.dtype == np.uint8
    assert geo.density_colours(np.zeros((0, 2)), (1, 2, 3)).shape == (0, 3)
    assert geo.polyline_segments(np.zeros((1, 2)), 0.0).shape == (0, 2, 3)
    verts, faces = geo.disc_mesh((0.0, 0.0), 1.0, 0.0, n=12)
    assert verts.shape == (13, 3) and faces.shape == (12, 3) and faces.max() == 12
    w, _, _, z = geo.yaw_wxyz(np.pi / 2)
    assert (w, z) == pytest.approx((np.sqrt(0.5), np.sqrt(0.5)))


def test_web_never_imports_the_clients() -> None:
    problems = []
    for path in sorted((ROOT / "web").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names: list[Any] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module]
            problems += [f"{path.name}: {n}" for n in names if n.split(".")[0] == "clients"]
    assert not problems


def test_bench_viewer_prints_a_row_per_case(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from web import bench

    p = argparse.ArgumentParser()
    bench.add_arguments(p)
    argv = ["--cases", "2x300", "1x1000", "--passes", "3", "--warmup", "1", "--hz", "100"]
    args = p.parse_args([*argv, "--no-browser"])
    assert bench.run(args) == 0
    out = capsys.readouterr().out
    assert "| 2 × 300 | none |" in out and "| 1 × 1,000 | none |" in out
    assert "listener (on_snapshot)" in out
    assert bench.run(p.parse_args(["--cases", "three"])) == 2


# --------------------------------------------------------------------------- mapping


def feed_scenario(service: LocalizationService, robot_id: str, world: Any, steps: range) -> None:
    """A simulated run's steps as bus payloads (odometry, landmark readings, no beacons)."""
    o = world.observations
    for k in steps:
        t = 100.0 + k * world.dt
        dx, dy, dth = (float(v) for v in world.odometry[k])
        odom = Odometry(robot_id=robot_id, seq=k, t=t, dx=dx, dy=dy, dtheta=dth)
        service.ingest(robot_id, "odom", encode(odom))
        sel = o.step == k
        lm = LandmarkObservations(
            robot_id=robot_id,
            seq=k,
            t=t,
            ids=i64(o.landmark_id[sel]),
            ranges=f64(o.range[sel]),
            bearings=f64(o.bearing[sel]),
        )
        service.ingest(robot_id, "landmarks", encode(lm))
        empty = BeaconObservations(robot_id=robot_id, seq=k, t=t, ids=[], rssi=f64([]))
        service.ingest(robot_id, "beacons", encode(empty))


def mapped_frames(viewer: Viewer, robot_id: str) -> int:
    snap = viewer.history.latest(robot_id)
    return -1 if snap is None or snap.mapping is None else snap.mapping.frames


def test_a_mapping_session_grows_in_the_scene_and_its_map_is_shown_when_it_ends(
    service: LocalizationService, clock: FakeClock
) -> None:
    from clients.sim.config import SimConfig
    from clients.sim.world import simulate

    world = simulate(SimConfig(n_landmarks=20, n_beacons=0, n_steps=400), 3)
    true_xy = {int(i): p[:2] for i, p in zip(world.landmarks.ids, world.landmarks.xyz, strict=True)}
    cap, k = 6, 24
    viewer = Viewer(
        service,
        ViewerConfig(port=0, render_thread=False, mapping_ellipses=cap, mapping_ellipse_points=k),
        clock=clock,
    )
    viewer.start()
    try:
        start = tuple(float(v) for v in world.groundtruth.poses[0])
        service.start_mapping("m1", "built", start_pose=start)  # type: ignore[arg-type]
        viewer.render_once()
        assert viewer.mapping_sessions() == {"m1": "built"}
        status = viewer.gui["status"].content
        assert "mapping" in status and "m1" in status and "built" in status
        assert viewer.current_map() == MAP  # the stored map stays on show while mapping

        def render_after(first: int, last: int) -> tuple[Any, np.ndarray]:
            feed_scenario(service, "m1", world, range(first, last))
            wait_for(lambda: mapped_frames(viewer, "m1") == last)
            clock.t += 1.0
            viewer.render_once()
            snap = viewer.history.latest("m1")
            assert snap is not None and snap.mapping is not None
            return snap.mapping, viewer.nodes["/mapping/m1/landmarks"].points

        early, early_pts = render_after(0, 60)
        lms = early.landmarks
        assert len(lms) >= 3 and early_pts.shape == (len(lms), 3)
        np.testing.assert_allclose(early_pts[:, :2], lms.xy, atol=1e-5)
        for i, xy in zip(lms.ids, lms.xy, strict=True):
            assert np.hypot(*(xy - true_xy[int(i)])) < 0.3
        late, late_pts = render_after(60, 400)  # the map grows as frames come in
        assert len(late.landmarks) > len(lms) and late_pts.shape == (len(late.landmarks), 3)
        assert int(np.count_nonzero(late.landmarks.confirmed)) > int(
            np.count_nonzero(lms.confirmed)
        )
        # Confirmed and tentative landmarks differ in colour.
        colours = viewer.nodes["/mapping/m1/landmarks"].colors
        confirmed = late.landmarks.confirmed
        assert confirmed.any()
        assert all(tuple(c) == CONFIRMED_COLOUR for c in colours[confirmed])
        assert all(tuple(c) == TENTATIVE_COLOUR for c in colours[~confirmed])
        # 2σ ellipses on the floor, at most ``cap`` of them.
        segs = viewer.nodes["/mapping/m1/ellipses"].points
        assert segs.shape == (min(cap, len(late.landmarks)) * k, 2, 3)
        assert np.allclose(segs[:, :, 2], 0.02)
        # The EKF's pose and path.
        np.testing.assert_allclose(
            viewer.nodes["/mapping/m1/pose"].position[:2], late.pose[:2], atol=1e-6
        )
        assert np.hypot(*(late.pose[:2] - world.groundtruth.poses[399][:2])) < 0.3
        path = viewer.nodes["/mapping/m1/path"]
        assert path.visible and path.points.shape[0] >= 100
        assert "400" in viewer.gui["status"].content  # frames, in the session's row
        # The layer toggle.
        viewer.layers["mapping"] = False
        viewer.render_once()
        assert not viewer.nodes["/mapping"].visible
        viewer.layers["mapping"] = True
        # Finishing stores the confirmed landmarks; the viewer shows that map.
        done = service.finish_mapping("m1")
        clock.t += 1.0
        viewer.render_once()
        assert viewer.mapping_sessions() == {}
        assert not any(name.startswith("/mapping/m1/") for name in viewer.nodes)
        assert viewer.current_map() == "built"
        stored = viewer.nodes["/landmarks/points"].points
        assert stored.shape == (done.confirmed, 3)
        assert "built" in viewer.gui["status"].content
    finally:
        viewer.stop()


def test_the_history_shares_mapping_landmarks_between_close_snapshots() -> None:
    from server.core.ekf_slam import LandmarkEstimates
    from server.service.session import MappingSnapshot

    clock = FakeClock(0.0)
    h = History(seconds=30.0, mapping_keep_s=0.5, clock=clock)
    for k in range(20):
        clock.t = 0.1 * k
        lms = LandmarkEstimates(
            ids=np.arange(k),
            xy=np.zeros((k, 2)),
            cov=np.zeros((k, 2, 2)),
            observations=np.ones(k, dtype=np.int64),
            confirmed=np.ones(k, dtype=bool),
        )
        m = MappingSnapshot(
            map_id="m",
            session=1,
            frames=k,
            pose=np.array([0.1 * k, 0.0, 0.0]),
            pose_cov=np.eye(3),
            landmarks=lms,
        )
        h.add_snapshot(replace(snapshot("r1", k), mapping=m))
        latest = h.latest("r1")
        assert latest is not None and latest.mapping is m  # the newest is always fresh
    kept = {id(s.mapping.landmarks) for _, s in h._tracks["r1"].snapshots if s.mapping}
    assert len(kept) == 4  # at 0.0, 0.5, 1.0 and 1.5 s
    back = h.at("r1", 0.15)  # received at 1.7 s
    assert back is not None and back.mapping is not None and back.mapping.frames == 17
    assert len(back.mapping.landmarks) == 15  # the copy kept at 1.5 s: never newer than it
    np.testing.assert_allclose(h.mapping_path("r1", 1e9, 100)[:, 0], 0.1 * np.arange(20))


def test_ellipses_segments_match_the_single_ellipse() -> None:
    xy = np.array([[1.0, 2.0], [0.0, 0.0]])
    cov = np.array([np.diag([4.0, 1.0]), [[1.0, 0.5], [0.5, 1.0]]])
    segs = geo.ellipses_segments(xy, cov, 0.1, n=360)
    assert segs.shape == (720, 2, 3) and segs.dtype == np.float32
    assert segs[:360, :, 0].max() == pytest.approx(5.0, abs=1e-3)
    np.testing.assert_allclose(segs[360:, 0, :2], geo.ellipse_xy(xy[1], cov[1], n=360), atol=1e-5)
    ring = segs[:360]
    np.testing.assert_allclose(ring[1:, 0], ring[:-1, 1])  # consecutive segments join
    np.testing.assert_allclose(ring[0, 0], ring[-1, 1], atol=1e-5)  # and close the ellipse
    assert geo.ellipses_segments(np.zeros((0, 2)), np.zeros((0, 2, 2)), 0.0).shape == (0, 2, 3)
