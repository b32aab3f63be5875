"""The viewer draws a map's occupancy grid as the floor (its occupied cells, a float32 point
cloud, where the cells are in the world frame) and the selected robot's latest laser scan
at its estimated pose, taken from the robot's snapshots (the path every per-robot datum
takes), without a browser."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from server.protocol import gridfile
from server.protocol.messages import (
    LandmarkObservations,
    LaserScan,
    Odometry,
    encode,
    f32,
    f64,
    i64,
    scan_frame,
)
from server.service.service import LocalizationService, ServiceConfig
from server.store.base import GridRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.support import wait_for
from tests.test_service_scans import scan
from tests.test_viewer import FakeClock, feed_robot, snapshot
from web import geometry as geo
from web.viewer import Viewer, ViewerConfig

MAP = "lab"


def walls(h: int = 40, w: int = 60) -> np.ndarray:
    cells = np.zeros((h, w), np.int8)
    cells[0, :] = cells[-1, :] = 100  # bottom and top walls
    cells[:, 0] = 100
    cells[10:20, 30] = -1  # unknown cells are not drawn
    return cells


@pytest.fixture
def service(tmp_path: Path) -> Iterator[LocalizationService]:
    store = SqliteStore(tmp_path / "viewer.sqlite")
    svc = LocalizationService(store, ServiceConfig(n_particles=100, default_map=MAP, seed=1))
    svc.create_map(MapRecord(id=MAP, name="lab", room=(0.0, 0.0, 6.0, 4.0)))
    svc.start()
    yield svc
    svc.stop()
    store.close()


@pytest.fixture
def viewer(service: LocalizationService) -> Iterator[Viewer]:
    v = Viewer(service, ViewerConfig(port=0, render_thread=False), clock=FakeClock())
    v.start()
    yield v
    v.stop()


def put_grid(service: LocalizationService, cells: np.ndarray, **kw: object) -> None:
    grid = gridfile.GridMap(
        cells=cells,
        resolution=float(kw.get("resolution", 0.1)),  # type: ignore[arg-type]
        origin=kw.get("origin", (0.0, 0.0, 0.0)),  # type: ignore[arg-type]
    )
    info = service.catalogue.grid_info(MAP)
    service.catalogue.put_grid(
        MAP, GridRecord.from_grid(grid), if_revision=None if info is None else info.revision
    )


def test_the_grid_is_drawn_as_the_floor_where_its_cells_are(
    service: LocalizationService, viewer: Viewer
) -> None:
    viewer.render_once()
    assert "/map/occupancy" not in viewer.nodes  # no grid yet
    cells = walls()
    put_grid(service, cells, origin=(-1.0, 2.0, 0.0))
    viewer.map_scene.redraw_soon()
    viewer.render_once()
    cloud = viewer.nodes["/map/occupancy"]
    assert cloud.precision == "float32" and cloud.points.dtype == np.float32
    assert viewer.server.scene.get_handle_by_name("/map/occupancy") is cloud
    assert len(cloud.points) == int((cells == 100).sum())
    assert cloud.point_size == pytest.approx(0.1)
    # cell (i, j) has its centre at origin + resolution * (j + 0.5, i + 0.5)
    xy = {(round(float(x), 3), round(float(y), 3)) for x, y, _ in cloud.points}
    assert (-1.0 + 0.05, 2.0 + 0.05) in xy  # cell (0, 0), a corner of the walls
    assert (-1.0 + 5.95, 2.0 + 3.95) in xy  # cell (39, 59), the top right
    assert (-1.0 + 3.05, 2.0 + 1.55) not in xy  # an unknown cell
    # a new grid (a new store revision) is drawn again; deleting it removes it
    put_grid(service, np.full((4, 4), 100, np.int8))
    viewer.map_scene.redraw_soon()
    viewer.render_once()
    assert len(viewer.nodes["/map/occupancy"].points) == 16
    service.catalogue.delete_grid(MAP)
    viewer.map_scene.redraw_soon()
    viewer.render_once()
    assert "/map/occupancy" not in viewer.nodes


def test_a_large_grid_is_drawn_in_coarser_blocks() -> None:
    cells = np.full((1000, 1000), 100, np.int8)
    pts, cell = geo.occupied_cell_points(cells, 0.05, (0.0, 0.0, 0.0), max_points=100_000)
    assert len(pts) <= 100_000 and cell == pytest.approx(0.05 * 4)
    assert pts.dtype == np.float32
    np.testing.assert_allclose(pts[:, :2].min(axis=0), [0.1, 0.1], atol=1e-6)


def test_a_rotated_origin_turns_the_cells() -> None:
    cells = np.zeros((2, 3), np.int8)
    cells[0, 2] = 100
    pts, _ = geo.occupied_cell_points(cells, 1.0, (1.0, 1.0, math.pi / 2))
    np.testing.assert_allclose(pts[0], [1.0 - 0.5, 1.0 + 2.5, 0.0], atol=1e-6)
    assert geo.grid_extent((2, 3), 1.0, (1.0, 1.0, math.pi / 2)) == pytest.approx(
        (-1.0, 1.0, 1.0, 4.0)
    )


def laser(ranges: list[float], t: float = 0.1) -> object:
    return scan_frame(
        LaserScan(
            robot_id="r1",
            seq=1,
            t=t,
            ranges=f32(np.array(ranges)),
            angle_min=0.0,
            angle_increment=math.pi / 2,
            range_min=0.1,
            range_max=5.0,
            sensor_x=0.5,
            sensor_y=0.0,
            sensor_theta=0.0,
        )
    )


def test_the_selected_robots_scan_is_drawn_at_its_estimate(viewer: Viewer) -> None:
    viewer.on_snapshot(snapshot("r1", 1, xy=(3.0, 2.0)))
    viewer.render_once()
    assert "/scan/points" not in viewer.nodes  # no scan in its snapshots yet
    # beams at 0, 90, 180 and 270 degrees: a return, no return, too short, a return
    snap = replace(
        snapshot("r1", 2, xy=(3.0, 2.0)),
        mean=np.array([3.0, 2.0, math.pi / 2]),
        scan=laser([1.0, math.inf, 0.05, 2.0]),  # type: ignore[arg-type]
    )
    viewer.on_snapshot(snap)
    viewer.render_once()
    cloud = viewer.nodes["/scan/points"]
    assert cloud.precision == "float32" and cloud.points.dtype == np.float32
    # robot at (3, 2) facing +y, sensor 0.5 m ahead: beam 0 ends at (3, 3.5); beam 3
    # (robot frame -y, at 2 m from the sensor) at (3 + 2, 2.5)
    np.testing.assert_allclose(cloud.points[:, :2], [[3.0, 3.5], [5.0, 2.5]], atol=1e-5)
    assert cloud.visible
    viewer.layers["scan"] = False
    viewer.render_once()
    assert not viewer.nodes["/scan"].visible
    viewer.layers["scan"] = True
    viewer.on_snapshot(snapshot("r2", 1))  # another robot, without a scan
    viewer.render_once()
    assert viewer.nodes["/scan/points"].visible  # r1 is still the one selected
    viewer.selected_robot = "r2"
    viewer.render_once()
    assert not viewer.nodes["/scan/points"].visible


def test_a_scan_ingested_by_the_service_reaches_the_viewer(
    service: LocalizationService, viewer: Viewer
) -> None:
    """The whole path: a bus ``scan`` payload into ``service.ingest``, held by the robot's
    session, carried by its next snapshot to the viewer's listener, drawn."""
    feed_robot(service, "r1", 3)
    wait_for(lambda: viewer.history.latest("r1") is not None)
    service.ingest("r1", "scan", scan("r1", 0, 100.2))
    for k in range(3, 6):  # later frames: the next snapshots carry the scan
        t = 100.0 + 0.1 * k
        service.ingest(
            "r1", "odom", encode(Odometry(robot_id="r1", seq=k, t=t, dx=0.01, dy=0.0, dtheta=0.0))
        )
        service.ingest(
            "r1",
            "landmarks",
            encode(
                LandmarkObservations(
                    robot_id="r1", seq=k, t=t, ids=i64([]), ranges=f64([]), bearings=f64([])
                )
            ),
        )
    wait_for(lambda: (s := viewer.history.latest("r1")) is not None and s.scan is not None)
    viewer.selected_robot = "r1"
    viewer.render_once()
    assert len(viewer.nodes["/scan/points"].points) == 3  # the beam without a return left out
