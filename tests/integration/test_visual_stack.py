"""A camera robot localized live from its SIFT features, with real parts: a visual map built
offline by ``map build --pipeline visual`` and imported through REST, then a router, the
server and a simulated robot that renders its camera and publishes ``VisualFeatures``."""

from __future__ import annotations

import json
from pathlib import Path

from beaconloc.cli import main
from beaconloc.demo import register_beacons
from beaconloc.http_client import http
from beaconloc.stack import LocalStack
from server.bus.zenoh_bus import ZenohBus
from tests.integration.tracking import TrackRecorder
from tests.support import WAIT_S, wait_for

MAP_ID = "visual-world"


def build_visual_map(tmp: Path) -> Path:
    scenario, map_file = tmp / "mapping-run", tmp / "visual-map.json"
    argv = ["simulate", str(scenario), "--camera", "--steps", "500", "--frame-every", "5"]
    assert main([*argv, "--seed", "1000"]) == 0
    build = ["map", "build", str(scenario), "-o", str(map_file), "--pipeline", "visual"]
    assert main([*build, "--map-id", MAP_ID, "--json"]) == 0
    return map_file


def test_a_camera_robot_localizes_on_an_imported_visual_map(tmp_path: Path) -> None:
    map_file = build_visual_map(tmp_path)
    stack = LocalStack(tmp_path / "stack", extra_env={"BEACONLOC_DEFAULT_MAP": MAP_ID})
    bus = None
    track = None
    try:
        stack.start_router()
        stack.start_server()
        status, body = http("POST", f"{stack.api}/maps/import", json.loads(map_file.read_text()))
        assert status == 201, body
        assert register_beacons(stack.api, MAP_ID, 6) == 6
        bus = ZenohBus.open(connect=[stack.endpoint])
        track = TrackRecorder(bus, "c1")
        stack.start(
            "robots",
            *("robots", "--count", "1", "--id-prefix", "c", "--connect", stack.endpoint),
            *("--rate", "2", "--camera"),
        )
        wait_for(lambda: http("GET", f"{stack.api}/robots/c1/pose")[0] == 200, what="a pose")
        # ~20 s of robot time (10 s at 2× real time; as long as it takes on a busy machine)
        wait_for(lambda: len(track.errors()) >= 200, 3 * WAIT_S, "200 matched poses", every=0.5)
        robot = http("GET", f"{stack.api}/robots/c1")[1]
        counters = robot["counters"]
        assert counters["visual_frames"] > 20, stack.log("robots")
        assert counters["visual_inliers"] > 5 * counters["visual_frames"]
        assert counters["visual_frames_without_map"] == 0
        errors = track.errors()
        assert len(errors) > 100, f"only {len(errors)} matched poses"
        steady = errors[len(errors) // 4 :]
        assert steady.mean() <= 0.3, f"steady-state mean error {steady.mean():.3f} m"
    finally:
        if track is not None:
            track.close()
        if bus is not None:
            bus.close()
        stack.close()
