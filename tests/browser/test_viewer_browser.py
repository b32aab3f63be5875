"""The viewer in a real browser: Debian's Chromium (headless, SwiftShader WebGL) driven by
Playwright shows a live service with three simulated robots. Checks the page connects,
the 3D canvas renders, the particle layer toggle changes the rendered pixels, and the
robot selector lists the robots; writes the screenshot results/viewer.png (and
docs/viewer.png with BEACONLOC_UPDATE_DOCS_SCREENSHOT=1)."""

from __future__ import annotations

import io
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, LiveWorld
from tests.support import WAIT_S, wait_for

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason=f"Debian's Chromium is not installed at {CHROMIUM} (apt-get install chromium)",
    ),
]

ROOT = Path(__file__).resolve().parents[2]
VIEWPORT = {"width": 1440, "height": 900}
SCENE_WIDTH = 0.7
RENDER_HZ = 5.0
"""Software WebGL on a small machine: half the live rate keeps the browser responsive."""
"""The left part of the page, clear of the GUI panel, is where the pixels are counted."""


def capture(pg: object, name: str) -> bytes:
    """A screenshot of the page, also kept as results/browser-<name>.png (for a failure)."""
    png: bytes = pg.screenshot()  # type: ignore[attr-defined]
    out = ROOT / "results"
    out.mkdir(exist_ok=True)
    (out / f"browser-{name}.png").write_bytes(png)
    return png


def dismiss_notices(pg: object) -> None:
    """Close every notification (they cover part of the scene)."""
    pg.evaluate(  # type: ignore[attr-defined]
        "document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
    )
    time.sleep(0.5)  # the closing animation


def scene_pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    return img[:, : int(img.shape[1] * SCENE_WIDTH)]


def background(img: np.ndarray) -> np.ndarray:
    """The most common colour of the top rows (the empty space above the room)."""
    top = img[:40].reshape(-1, 3)
    colours, counts = np.unique(top, axis=0, return_counts=True)
    return colours[counts.argmax()]


def changed(a: np.ndarray, b: np.ndarray, threshold: int = 40) -> int:
    return int((np.abs(a - b).sum(axis=2) > threshold).sum())


def blue_pixels(img: np.ndarray) -> int:
    """Pixels of r1's colour (ROBOT_PALETTE[0], (66, 165, 245), shaded by density): blue well
    above red and green. Nothing else in the scene is drawn in it (landmarks are white,
    beacons orange and violet, the other robots red and green)."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((b > 150) & (b - r > 80) & (b > g + 20)).sum())


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveWorld]:
    # The paper's strategy keeps visible clouds (``full`` shrinks them to centimetres in
    # a step or two, which makes a dull picture).
    w = LiveWorld(tmp_path_factory.mktemp("viewer"), strategy="paper", render_hz=RENDER_HZ)
    try:
        w.run_robots(3, hz=10.0, spread=300)
        w.wait_robots(["r1", "r2", "r3"])
        yield w
    finally:
        w.close()


@pytest.fixture(scope="module")
def page(world: LiveWorld) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        # Debian's Chromium; Playwright never downloads a browser here.
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page(viewport=VIEWPORT)
            # software WebGL beside other work: a screenshot can take over Playwright's 30 s
            pg.set_default_timeout(2 * WAIT_S * 1000)
            pg.goto(world.viewer.url)
            pg.wait_for_selector("canvas", timeout=WAIT_S * 1000)
            wait_for(lambda: bool(world.viewer.server.get_clients()), what="a connected client")
            # SwiftShader makes viser warn about software WebGL; dismiss the notice (by
            # script: a busy 2-core machine can make Playwright's pointer click time out).
            notices = pg.locator(".mantine-Notification-closeButton")
            end = time.monotonic() + 10.0
            while notices.count() == 0 and time.monotonic() < end:
                time.sleep(0.1)
            dismiss_notices(pg)
            yield pg
        finally:
            browser.close()


def test_the_page_connects_and_the_canvas_renders(world: LiveWorld, page: object) -> None:
    pg = page  # playwright's Page (untyped here to keep the import lazy)
    assert len(world.viewer.server.get_clients()) == 1
    assert pg.locator("canvas").count() >= 1  # type: ignore[attr-defined]
    wait_for(lambda: world.viewer.render_passes > 10, what="render passes")
    # Software WebGL on a busy machine can take a while over its first full frame.
    end = time.monotonic() + WAIT_S
    while True:
        img = scene_pixels(capture(pg, "canvas"))
        bg = background(img)
        differs = (np.abs(img - bg).sum(axis=2) > 30).mean()
        bright = (img.sum(axis=2) > 500).mean()  # landmarks, labels, the room outline
        if (differs > 0.03 and bright > 0.002) or time.monotonic() > end:
            break
        time.sleep(0.5)
    assert bg.max() < 60, f"a dark page was expected, background {bg}"
    assert differs > 0.03, f"only {differs:.1%} of the scene differs from the background"
    assert bright > 0.002, f"only {bright:.2%} bright pixels"
    assert world.viewer.render_errors == 0


def test_the_robot_selector_lists_the_running_robots(world: LiveWorld, page: object) -> None:
    pg = page
    select = pg.get_by_label("robot", exact=True)  # type: ignore[attr-defined]
    select.click()
    options = pg.get_by_role("option")  # type: ignore[attr-defined]
    options.first.wait_for(timeout=WAIT_S * 1000)
    names = sorted(options.nth(i).inner_text().strip() for i in range(options.count()))
    assert names == ["r1", "r2", "r3"]
    options.nth(names.index("r2")).click()  # pick r2 ...
    wait_for(lambda: world.viewer.selected_robot == "r2", what="r2 selected")
    pg.get_by_label("camera follows", exact=True).click()  # type: ignore[attr-defined]
    client = next(iter(world.viewer.server.get_clients().values()))

    def near_r2() -> bool:
        snap = world.viewer.history.latest("r2")
        return snap is not None and np.hypot(*(client.camera.look_at[:2] - snap.mean[:2])) < 1.0

    wait_for(near_r2, what="the camera on r2")  # ... and the camera follows it
    pg.get_by_role("button", name="home view").click()  # type: ignore[attr-defined]
    wait_for(lambda: not world.viewer.follow, what="following stopped")
    table = pg.locator("table").first.inner_text()  # type: ignore[attr-defined]
    assert all(r in table for r in ("r1", "r2", "r3")) and "health" in table


def still_scene(world: LiveWorld) -> None:
    """Freeze the run in a telling state (once per module): r2 was kidnapped a second ago
    (its estimate lags its true pose), then the robots stop; r1's filter starts over
    within 2 m of its estimate and r3's over the whole room, and one frame in which each
    sees nothing brings those clouds out. Returns once no snapshot arrives any more."""
    if getattr(world, "still", False):
        return
    viewer, robots = world.viewer, world.robots
    assert robots is not None
    assert viewer.kidnap("r2").ok  # over the bus, to the simulated robot
    time.sleep(1.0)  # for the picture: r2 moves on a while from the kidnap pose
    robots.stop()
    world.service.wait_idle()  # the last frames are applied
    r1, r3 = viewer.history.latest("r1"), viewer.history.latest("r3")
    assert r1 is not None and r3 is not None
    viewer.relocalize_radius = 2.0
    assert viewer.relocalize("r1", center=(float(r1.mean[0]), float(r1.mean[1]))).ok
    assert viewer.relocalize("r3").ok  # global
    robots.blind_frame("r1")
    robots.blind_frame("r3")
    for rid, before in (("r1", r1), ("r3", r3)):
        wait_for(
            lambda rid=rid, before=before: (
                getattr(viewer.history.latest(rid), "seq", 0) > before.seq
            ),
            what=f"{rid}'s estimate after the relocalization",
        )
    world.service.wait_idle()  # every frame sent is applied: no snapshot comes any more
    latest = viewer.history.latest("r1")
    assert latest is not None and latest.position_std > 0.5, "r1's cloud should be spread"
    passes = viewer.render_passes
    wait_for(lambda: viewer.render_passes > passes + 3, what="render passes")
    world.still = True  # type: ignore[attr-defined]


def settle(pg: object) -> None:
    """Until the browser has drawn the last updates: two screenshots half a second apart
    that agree (the scene is still), or ``WAIT_S`` (the assertions that follow decide)."""
    end = time.monotonic() + WAIT_S
    last = scene_pixels(pg.screenshot())  # type: ignore[attr-defined]
    while time.monotonic() < end:
        time.sleep(0.5)
        now = scene_pixels(pg.screenshot())  # type: ignore[attr-defined]
        if changed(last, now) < 50:
            return
        last = now


def quiet_page(world: LiveWorld, pg: object) -> None:
    """The still scene with no notification over it, drawn."""
    still_scene(world)
    dismiss_notices(pg)
    settle(pg)


def test_a_screenshot_of_the_scene_for_the_docs(world: LiveWorld, page: object) -> None:
    pg = page
    quiet_page(world, pg)
    pg.evaluate("document.activeElement && document.activeElement.blur()")  # type: ignore[attr-defined]
    png = pg.screenshot()  # type: ignore[attr-defined]
    # Every run writes results/viewer.png (ignored by git); the README's docs/viewer.png
    # is refreshed only on request, so a test run never dirties the work tree.
    results = ROOT / "results"
    results.mkdir(exist_ok=True)
    (results / "viewer.png").write_bytes(png)
    if os.environ.get("BEACONLOC_UPDATE_DOCS_SCREENSHOT") == "1":
        shutil.copyfile(results / "viewer.png", ROOT / "docs" / "viewer.png")
    img = scene_pixels(png)
    assert (np.abs(img - background(img)).sum(axis=2) > 30).mean() > 0.03


def test_toggling_the_particle_layer_changes_the_rendered_pixels(
    world: LiveWorld, page: object
) -> None:
    pg = page
    viewer = world.viewer
    quiet_page(world, pg)

    def shot(name: str) -> np.ndarray:
        return scene_pixels(capture(pg, name))

    def toggle(on: bool) -> None:
        pg.get_by_label("particles", exact=True).click()  # type: ignore[attr-defined]
        wait_for(lambda: viewer.layers["particles"] is on, what=f"particles layer {on}")
        passes = viewer.render_passes
        wait_for(lambda: viewer.render_passes > passes + 2, what="render passes")
        settle(pg)

    with_particles = shot("particles-on")
    toggle(False)
    without = shot("particles-off")
    toggle(True)
    again = shot("particles-on-again")
    off_diff = changed(with_particles, without)
    assert off_diff > 2000, f"hiding the particles changed only {off_diff} pixels"
    # Showing them again brings r1's cloud back. (Counted by colour, not compared pixel by
    # pixel: the camera may settle by a fraction of a pixel between the shots, which moves
    # every fine point of the scene; measured: 47,414 pixels differed between the two
    # "on" shots of a CI run while r1's blue pixels were 9,677 and 9,219, and 506 "off".)
    on, off, on_again = (blue_pixels(img) for img in (with_particles, without, again))
    assert on > 2000 and off < on / 4, (on, off)
    assert abs(on_again - on) < on / 4, (on, on_again)
