"""An ambiguous robot in Debian's Chromium: fed a snapshot of two modes of weight 0.5
each, the viewer draws two 95 % ellipses with their weights, the browser's status table
says "ambiguous: 2 modes", and hiding the second ellipse changes the rendered pixels (the
browser draws it)."""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np
import pytest

from server.core.modes import Mode, covering_cov
from server.service.session import Snapshot
from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, MAP_ID, LiveWorld
from tests.browser.test_viewer_browser import (
    VIEWPORT,
    capture,
    dismiss_notices,
    scene_pixels,
    settle,
)
from tests.support import WAIT_S, wait_for
from web import geometry as geo

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason=f"Debian's Chromium is not installed at {CHROMIUM} (apt-get install chromium)",
    ),
]

RID = "amb"
CENTRES = ((4.0, 6.0), (12.0, 6.0))
"""The two hypotheses, 8 m apart in the paper's 16 m × 12 m room."""


def ambiguous_snapshot() -> Snapshot:
    """A belief of two modes of weight 0.5 (σ 0.8 m each); the estimate is the first."""
    cov = np.diag([0.64, 0.64, 0.05])
    modes = tuple(Mode(mean=np.array([x, y, 0.0]), cov=cov, weight=0.5) for x, y in CENTRES)
    rng = np.random.default_rng(3)
    particles = np.vstack([rng.normal([x, y, 0.0], [0.8, 0.8, 0.2], (100, 3)) for x, y in CENTRES])
    return Snapshot(
        robot_id=RID,
        seq=1,
        t=1.0,
        server_time=time.time(),
        mean=modes[0].mean,
        cov=covering_cov(modes, modes[0].mean),
        position_std=4.0,
        heading_std=0.2,
        health="ambiguous",
        n_particles=len(particles),
        map_id=MAP_ID,
        particles=particles,
        modes=modes,
    )


def colour_pixels(img: np.ndarray, colour: geo.RGB) -> int:
    """Pixels within 60 (summed over R, G, B) of ``colour``. Counted by colour, not
    compared pixel by pixel: the camera may settle by a fraction of a pixel between two
    shots, which moves every fine line of the scene."""
    return int((np.abs(img - np.array(colour)).sum(axis=2) < 60).sum())


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveWorld]:
    w = LiveWorld(tmp_path_factory.mktemp("modes"), particles=300, render_hz=5.0)
    try:
        yield w
    finally:
        w.close()


def test_an_ambiguous_robot_draws_two_ellipses_with_their_weights(world: LiveWorld) -> None:
    from playwright.sync_api import sync_playwright

    viewer = world.viewer
    viewer.on_snapshot(ambiguous_snapshot())
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page(viewport=VIEWPORT)
            pg.set_default_timeout(2 * WAIT_S * 1000)
            pg.goto(viewer.url)
            pg.wait_for_selector("canvas", timeout=WAIT_S * 1000)
            wait_for(lambda: bool(viewer.server.get_clients()), what="a connected client")
            ellipses = [f"/robots/{RID}/modes/{k}/ellipse" for k in range(2)]
            scene = viewer.server.scene

            def check_scene() -> None:
                # The scene the browser is sent: two visible ellipses, one around each
                # mode, each labelled with its weight, and no third.
                for k, (x, y) in enumerate(CENTRES):
                    ellipse = scene.get_handle_by_name(ellipses[k])
                    assert ellipse is viewer.nodes[ellipses[k]] and ellipse.visible
                    ring = np.asarray(ellipse.points, dtype=np.float64)[:, 0, :2]
                    np.testing.assert_allclose(ring.mean(axis=0), [x, y], atol=1e-4)
                    radius = np.hypot(*(ring - [x, y]).T)
                    np.testing.assert_allclose(radius, 0.8 * np.sqrt(-2 * np.log(0.05)), rtol=1e-4)
                    weight = viewer.nodes[f"/robots/{RID}/modes/{k}/weight"]
                    assert weight.visible and weight.text == "50 %"
                assert f"/robots/{RID}/modes/2/ellipse" not in viewer.nodes
                assert viewer.nodes[f"/robots/{RID}/label"].text == f"{RID} · ambiguous: 2 modes"

            def scene_done() -> bool:
                check_scene()
                return True

            wait_for(lambda: all(n in viewer.nodes for n in ellipses), what="two mode ellipses")
            # (a render pass adds a mode's nodes, then sets their points, weight and
            # visibility: a check between the two would see an empty ellipse)
            wait_for(
                scene_done,
                what="the two mode ellipses drawn and labelled",
                retry=(AssertionError, KeyError),
            )
            # The page's robot panel says so.
            table = pg.locator("table").first
            table.wait_for(timeout=WAIT_S * 1000)
            wait_for(
                lambda: "ambiguous: 2 modes" in table.inner_text(),
                what="'ambiguous: 2 modes' in the status table",
            )
            # The browser draws the second ellipse: hiding it takes about half of the
            # ellipses' pixels away (the particles are hidden: their blue is near it).
            notices = pg.locator(".mantine-Notification-closeButton")
            end = time.monotonic() + 10.0
            while notices.count() == 0 and time.monotonic() < end:
                time.sleep(0.1)
            dismiss_notices(pg)
            viewer.layers["particles"] = False  # the clouds would hide the ring's change
            passes = viewer.render_passes
            wait_for(lambda: viewer.render_passes > passes + 2, what="render passes")
            settle(pg)
            colour = geo.mode_colour(geo.robot_colour(viewer.history.colour_index(RID)), 0.5)
            both = colour_pixels(scene_pixels(capture(pg, "modes-both")), colour)
            viewer.nodes[ellipses[1]].visible = False
            settle(pg)
            one = colour_pixels(scene_pixels(capture(pg, "modes-one")), colour)
            assert both > 300 and 0.2 * both < one < 0.8 * both, (both, one)
            assert viewer.render_errors == 0
        finally:
            browser.close()
