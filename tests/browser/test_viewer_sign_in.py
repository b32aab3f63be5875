"""The viewer with the API token set, in Debian's Chromium: the page (its own Origin) is
served, its panel is read-only, and signing in with the token in the panel gives that
page the write controls, whose kidnap reaches a simulated robot over the bus."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.browser.conftest import CHROMIUM, CHROMIUM_ARGS, LiveWorld
from tests.browser.test_viewer_browser import VIEWPORT, dismiss_notices, wait_for

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(),
        reason=f"Debian's Chromium is not installed at {CHROMIUM} (apt-get install chromium)",
    ),
]

TOKEN = "browser-test-token"


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveWorld]:
    w = LiveWorld(tmp_path_factory.mktemp("signin"), particles=300, render_hz=5.0, api_token=TOKEN)
    try:
        w.run_robots(1, hz=10.0)
        w.wait_robots(["r1"])
        yield w
    finally:
        w.close()


def test_a_browser_signs_in_with_the_token_and_then_kidnaps(world: LiveWorld) -> None:
    from playwright.sync_api import sync_playwright

    robots = world.robots
    assert robots is not None
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            pg = browser.new_page(viewport=VIEWPORT)
            pg.goto(world.viewer.url)
            pg.wait_for_selector("canvas", timeout=30_000)
            wait_for(lambda: bool(world.viewer.server.get_clients()), what="a connected client")
            # The sign-in folder: this page's own GUI.
            # (The row of the label: viser's label points at an id the input lacks.)
            field = pg.get_by_text("API token", exact=True).locator("xpath=../../..//input")
            field.wait_for(timeout=30_000)
            dismiss_notices(pg)
            kidnap = pg.get_by_role("button", name="kidnap (random pose)")
            assert kidnap.count() == 0  # read-only until signed in
            field.fill("wrong")
            pg.get_by_role("button", name="sign in").click()
            pg.get_by_text("wrong token", exact=False).first.wait_for(timeout=15_000)
            assert kidnap.count() == 0
            field.fill(TOKEN)
            pg.get_by_role("button", name="sign in").click()
            kidnap.wait_for(timeout=15_000)
            assert field.count() == 0  # the sign-in folder is gone
            dismiss_notices(pg)
            kidnap.click()
            wait_for(
                lambda: any(c.kind == "kidnap" for c in robots.commands), what="a kidnap command"
            )
        finally:
            browser.close()
