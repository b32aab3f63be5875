"""A map's occupancy grid and a robot's laser scan in Debian's Chromium: the grid's walls,
stored through the catalogue, are sent to the browser as the floor's point cloud and drawn
(hiding them changes the rendered pixels); a snapshot carrying a scan draws its beam ends
at the robot's estimate."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from server.protocol import gridfile
from server.protocol.messages import LaserScan, f32, scan_frame
from server.service.session import Snapshot
from server.store.base import GridRecord
from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, MAP_ID, LiveWorld
from tests.browser.test_viewer_browser import (
    VIEWPORT,
    capture,
    changed,
    dismiss_notices,
    scene_pixels,
    settle,
)
from tests.support import WAIT_S, wait_for

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason=f"Debian's Chromium is not installed at {CHROMIUM} (apt-get install chromium)",
    ),
]

RID = "lidar"


def room_walls() -> np.ndarray:
    """The paper's 16 m × 12 m room at 0.1 m a cell, walled, with a wall across it."""
    cells = np.zeros((120, 160), np.int8)
    cells[:2, :] = cells[-2:, :] = cells[:, :2] = cells[:, -2:] = 100
    cells[20:100, 78:82] = 100
    return cells


def scan_snapshot() -> Snapshot:
    rng = np.random.default_rng(2)
    particles = rng.normal([4.0, 6.0, 0.0], [0.2, 0.2, 0.05], (200, 3))
    ranges = np.full(181, 3.0)
    frame = scan_frame(
        LaserScan(
            robot_id=RID,
            seq=1,
            t=1.0,
            ranges=f32(ranges),
            angle_min=-math.pi / 2,
            angle_increment=math.pi / 180,
            range_min=0.1,
            range_max=8.0,
            sensor_x=0.0,
            sensor_y=0.0,
            sensor_theta=0.0,
        )
    )
    return Snapshot(
        robot_id=RID,
        seq=1,
        t=1.0,
        server_time=time.time(),
        mean=np.array([4.0, 6.0, 0.0]),
        cov=np.diag([0.04, 0.04, 0.01]),
        position_std=0.2,
        heading_std=0.05,
        health="tracking",
        n_particles=200,
        map_id=MAP_ID,
        particles=particles,
        scan=frame,
    )


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveWorld]:
    w = LiveWorld(tmp_path_factory.mktemp("grid"), particles=300, render_hz=5.0)
    try:
        yield w
    finally:
        w.close()


def test_the_grid_and_the_scan_are_drawn_in_the_browser(world: LiveWorld) -> None:
    from playwright.sync_api import sync_playwright

    viewer, service = world.viewer, world.service
    cells = room_walls()
    grid = gridfile.GridMap(cells=cells, resolution=0.1, origin=(0.0, 0.0, 0.0))
    service.catalogue.put_grid(MAP_ID, GridRecord.from_grid(grid))
    viewer.on_snapshot(scan_snapshot())
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page(viewport=VIEWPORT)
            pg.set_default_timeout(2 * WAIT_S * 1000)
            pg.goto(viewer.url)
            pg.wait_for_selector("canvas", timeout=WAIT_S * 1000)
            wait_for(lambda: bool(viewer.server.get_clients()), what="a connected client")
            scene = viewer.server.scene
            wait_for(
                lambda: "/map/occupancy" in viewer.nodes and "/scan/points" in viewer.nodes,
                what="the grid and the scan in the scene",
            )
            grid_node = scene.get_handle_by_name("/map/occupancy")
            assert grid_node is viewer.nodes["/map/occupancy"] and grid_node.visible
            assert grid_node.precision == "float32"
            assert len(grid_node.points) == int((cells == 100).sum())
            scan_node = scene.get_handle_by_name("/scan/points")
            assert scan_node.visible and len(scan_node.points) == 181
            radius = np.hypot(*(np.asarray(scan_node.points)[:, :2] - [4.0, 6.0]).T)
            np.testing.assert_allclose(radius, 3.0, atol=1e-4)
            notices = pg.locator(".mantine-Notification-closeButton")
            end = time.monotonic() + 10.0
            while notices.count() == 0 and time.monotonic() < end:
                time.sleep(0.1)
            dismiss_notices(pg)
            viewer.layers["particles"] = False
            passes = viewer.render_passes
            wait_for(lambda: viewer.render_passes > passes + 2, what="render passes")
            settle(pg)
            with_grid = scene_pixels(capture(pg, "grid-shown"))
            grid_node.visible = False
            settle(pg)
            without = scene_pixels(capture(pg, "grid-hidden"))
            grid_changed = changed(with_grid, without)
            viewer.layers["scan"] = False
            passes = viewer.render_passes
            wait_for(lambda: viewer.render_passes > passes + 2, what="render passes")
            settle(pg)
            no_scan = scene_pixels(capture(pg, "scan-hidden"))
            assert grid_changed > 2000, grid_changed  # the walls are drawn
            assert changed(without, no_scan) > 100  # so is the scan's arc
            assert viewer.render_errors == 0
        finally:
            browser.close()


def test_a_snapshot_without_a_scan_hides_it(world: LiveWorld) -> None:
    viewer = world.viewer
    viewer.layers["scan"] = True
    viewer.on_snapshot(replace(scan_snapshot(), seq=2, scan=None))
    viewer.render_once()  # no browser watches now: the render thread idles
    assert not viewer.nodes["/scan/points"].visible
