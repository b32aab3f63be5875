"""``beaconloc bench viewer``: the 3D viewer's cost per update.

A real service over a temporary SQLite store holds a 16 m × 12 m map (20 landmarks, six
beacons); synthetic snapshots of moving robots (each with a fresh particle cloud, a true
pose and beacon detections) are fed to the viewer's listener, then one render pass runs
(what the render thread does at 10 Hz). Reported: the median (and p90, max) wall time of
a render pass for each robots × particles case, with no browser connected and with one
headless Chromium showing the page (Playwright driving ``/usr/bin/chromium``; skipped if
either is missing); the process CPU per pass, which adds viser's threads encoding and
sending the updates; and the listener's cost per snapshot (what a filter step pays).
Passes are paced at ``--hz`` so a connected browser sees a realistic stream. The
snapshots carry the whole cloud (the service sends a subsample of ``particle_sample``,
500 by default, so live clouds are smaller than these).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from server.protocol.messages import BeaconObservations, Truth
from server.service.service import LocalizationService, ServiceConfig
from server.service.session import Snapshot
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from web.viewer import Viewer, ViewerConfig

MAP_ID = "bench"
ROOM = (0.0, 0.0, 16.0, 12.0)
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def make_service(tmp: Path) -> tuple[LocalizationService, SqliteStore]:
    rng = np.random.default_rng(0)
    store = SqliteStore(tmp / "bench.sqlite")
    service = LocalizationService(store, ServiceConfig(default_map=MAP_ID))
    landmarks = [
        LandmarkRecord(
            id=i, x=float(rng.uniform(1, 15)), y=float(rng.uniform(1, 11)), z=rng.uniform(0.3, 2)
        )
        for i in range(20)
    ]
    service.create_map(MapRecord(id=MAP_ID, name="bench", room=ROOM), landmarks=landmarks)
    for k in range(6):
        a = 2 * math.pi * k / 6
        service.create_beacon(
            MAP_ID,
            BeaconRecord(
                id=f"b{k}", x=8 + 4 * math.cos(a), y=6 + 3 * math.sin(a), radius=1.0, kind="ir"
            ),
        )
    return service, store


class Feeder:
    """Synthetic snapshots of ``robots`` robots with ``particles`` particles each, made
    ahead of time so that feeding them costs only the viewer's listener."""

    def __init__(self, viewer: Viewer, robots: int, particles: int, passes: int) -> None:
        self.viewer = viewer
        self.robots = [f"r{i + 1}" for i in range(robots)]
        rng = np.random.default_rng(0)
        self.items: list[list[tuple[Snapshot, Truth, BeaconObservations]]] = []
        for k in range(1, passes + 1):
            t = 0.1 * k
            batch = []
            for i, rid in enumerate(self.robots):
                a = 0.1 * t + 2 * math.pi * i / robots
                x, y, th = 8 + 4 * math.cos(a), 6 + 3 * math.sin(a), a + math.pi / 2
                spread = 0.05 + 0.3 * (1 + math.sin(0.05 * k + i))
                cloud = np.column_stack(
                    [
                        rng.normal(x, spread, particles),
                        rng.normal(y, spread, particles),
                        rng.normal(th, 0.1, particles),
                    ]
                )
                snap = Snapshot(
                    robot_id=rid,
                    seq=k,
                    t=t,
                    server_time=time.time(),
                    mean=np.array([x, y, th]),
                    cov=np.diag([spread**2, spread**2, 0.01]),
                    position_std=spread,
                    heading_std=0.1,
                    health="tracking",
                    n_particles=particles,
                    map_id=MAP_ID,
                    particles=cloud,
                )
                truth = Truth(robot_id=rid, seq=k, t=t, x=x, y=y, theta=th)
                seen = BeaconObservations(robot_id=rid, seq=k, t=t, ids=["b0"], rssi=b"")
                batch.append((snap, truth, seen))
            self.items.append(batch)

    def feed(self, k: int) -> None:
        for snap, truth, seen in self.items[k % len(self.items)]:
            self.viewer.on_snapshot(snap)
            self.viewer.on_truth(truth)
            self.viewer.on_beacon_detections(seen)


@contextlib.contextmanager
def browser_on(url: str, viewer: Viewer, timeout: float = 30.0) -> Iterator[str]:
    """A headless Chromium showing ``url`` until the block ends; yields a status word."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=timeout * 1000)
            end = time.monotonic() + timeout
            while not viewer.server.get_clients() and time.monotonic() < end:
                time.sleep(0.05)
            yield "connected" if viewer.server.get_clients() else "not connected"
        finally:
            browser.close()


def time_passes(
    viewer: Viewer, feeder: Feeder, passes: int, warmup: int, hz: float
) -> tuple[np.ndarray, float]:
    """Render-pass times (ms) of the timed passes, and the process CPU per pass (ms: the
    pass plus viser's own threads, which encode and send the updates)."""
    times = []
    cpu0 = 0.0
    for k in range(warmup + passes):
        if k == warmup:
            cpu0 = time.process_time()
        t0 = time.perf_counter()
        feeder.feed(k)
        ms = viewer.render_once()
        if k >= warmup:
            times.append(ms)
        time.sleep(max(0.0, 1.0 / hz - (time.perf_counter() - t0)))
    cpu = (time.process_time() - cpu0) * 1e3 / passes
    return np.asarray(times), cpu


def listener_us(viewer: Viewer, n: int = 20_000) -> float:
    """Median cost (µs) of one ``on_snapshot`` call, in batches of 1000."""
    snap = viewer.history.latest("r1")
    assert snap is not None
    batches = []
    for _ in range(n // 1000):
        t0 = time.perf_counter()
        for _ in range(1000):
            viewer.on_snapshot(snap)
        batches.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(batches))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--cases",
        nargs="+",
        default=["3x2000", "1x20000"],
        help="robots x particles per snapshot",
    )
    p.add_argument("--passes", type=int, default=50, help="timed render passes per case")
    p.add_argument("--warmup", type=int, default=10, help="untimed passes first")
    p.add_argument("--hz", type=float, default=10.0, help="pace of the passes")
    p.add_argument("--no-browser", action="store_true", help="skip the Chromium runs")


def _parse_case(text: str) -> tuple[int, int]:
    robots, _, particles = text.partition("x")
    return int(robots), int(particles)


def run(args: argparse.Namespace) -> int:
    try:
        cases = [_parse_case(c) for c in args.cases]
    except ValueError:
        print("error: cases look like 3x2000 (robots x particles)", file=sys.stderr)
        return 2
    if args.passes < 1 or args.hz <= 0 or any(r < 1 or n < 1 for r, n in cases):
        print("error: --passes ≥ 1, --hz > 0, robots and particles ≥ 1", file=sys.stderr)
        return 2
    browsers = ["none"]
    why_not = ""
    if not args.no_browser:
        try:
            import playwright  # noqa: F401
        except ImportError:
            why_not = "playwright is not installed"
        if not CHROMIUM.exists():
            why_not = f"{CHROMIUM} is missing"
        if not why_not:
            browsers.append("chromium")
    print(
        f"bench viewer: {args.passes} render passes per case at {args.hz:g} Hz after "
        f"{args.warmup} warm-up passes; each pass gets a fresh snapshot per robot"
    )
    print("| robots × particles | browser | render p50 ms | p90 ms | max ms | CPU ms/pass |")
    print("|---|---|---|---|---|---|")
    listener: list[float] = []
    for robots, particles in cases:
        for browser in browsers:
            with tempfile.TemporaryDirectory() as tmp:
                service, store = make_service(Path(tmp))
                viewer = Viewer(service, ViewerConfig(port=0, render_thread=False))
                viewer.start()
                try:
                    feeder = Feeder(viewer, robots, particles, args.warmup + args.passes)
                    with contextlib.ExitStack() as stack:
                        status = "none"
                        if browser == "chromium":
                            status = stack.enter_context(browser_on(viewer.url, viewer))
                        t, cpu = time_passes(viewer, feeder, args.passes, args.warmup, args.hz)
                    if browser == "none":
                        listener.append(listener_us(viewer))
                finally:
                    viewer.stop()
                    store.close()
            label = f"{robots} × {particles:,}"
            shown = "none" if browser == "none" else f"1 Chromium ({status})"
            p50, p90, mx = np.percentile(t, 50), np.percentile(t, 90), t.max()
            print(
                f"| {label} | {shown} | {p50:.2f} | {p90:.2f} | {mx:.2f} | {cpu:.2f} |", flush=True
            )
    if why_not:
        print(f"(browser runs skipped: {why_not})")
    if listener:
        print(f"listener (on_snapshot): {max(listener):.2f} µs per snapshot (median of batches)")
    return 0
