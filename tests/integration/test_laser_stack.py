"""A laser robot end to end with real parts: a Zenoh router, the server and a simulated
robot with a lidar as separate processes over loopback; the map's occupancy grid uploaded
through REST; the robot's scans on ``robot/<id>/scan`` localize it."""

from __future__ import annotations

import urllib.request

import numpy as np

from beaconloc.demo import MAP_ID, http, register_world
from beaconloc.stack import LocalStack as Stack
from clients.sim.config import SimConfig
from clients.sim.walls import box_world, rasterize
from server.bus.zenoh_bus import ZenohBus
from server.protocol.gridfile import GridMap, grid_archive
from tests.integration.test_stack import counters, wait_pose
from tests.integration.tracking import TrackRecorder
from tests.support import WAIT_S, wait_for


def put_room_grid(stack: Stack) -> None:
    """The paper room's walls as the map's grid, uploaded as map_server files."""
    g = rasterize(box_world(SimConfig().room), resolution=0.05)
    body = grid_archive(GridMap(cells=g.data, resolution=g.resolution, origin=g.origin), MAP_ID)
    req = urllib.request.Request(
        f"{stack.api}/maps/{MAP_ID}/grid",
        data=body,
        method="PUT",
        headers={"Content-Type": "application/x-tar"},
    )
    with urllib.request.urlopen(req, timeout=30) as resp:
        assert resp.status in (200, 201), resp.status


def test_a_laser_robot_on_the_bus_is_localized_by_its_scans(stack: Stack) -> None:
    stack.extra_env["BEACONLOC_HOLD_S"] = "5"  # (see test_stack: nothing may come late)
    stack.start_router()
    stack.start_server()
    # No landmarks on the map: the robot's landmark readings are unknown to it, so its
    # scans (and the beacons, which tell the room's two halves apart) do the work.
    register_world(stack.api, 0, 6)
    put_room_grid(stack)
    bus = ZenohBus.open(connect=[stack.endpoint])
    track = TrackRecorder(bus, "r1")
    try:
        stack.start(
            "robots", "robots", "--count", "1", "--connect", stack.endpoint, "--rate", "3",
            "--lidar", "--lidar-beams", "180",
        )  # fmt: skip
        wait_pose(stack, "r1")
        wait_for(lambda: len(track.errors()) >= 300, 3 * WAIT_S, "300 matched poses", every=0.5)
        errors = track.errors()
        steady = errors[len(errors) // 5 :]
        assert steady.mean() <= 0.08, f"steady-state mean error {steady.mean():.3f} m"
        assert steady.max() <= 0.3, f"steady-state worst error {steady.max():.3f} m"
        c = counters(stack, "r1")
        assert c["laser_scans_used"] >= 250 and c["laser_scans_unused"] == 0, c
        assert c["beacon_detections_used"] > 0 and c["late_observations"] == 0, c
        # the pose through REST, against the truth at its time
        status, rest = http("GET", f"{stack.api}/robots/r1/pose")
        assert status == 200 and rest["map_id"] == MAP_ID
        truth = track.truths.get(round(rest["t"], 6))  # (published before the step)
        assert truth is not None, "no truth at the pose's time"
        assert float(np.hypot(rest["x"] - truth[0], rest["y"] - truth[1])) < 0.3, rest
        metrics = urllib.request.urlopen(f"{stack.base}/metrics", timeout=30).read().decode()
        assert "beaconloc_laser_scans_unused_total 0" in metrics
        assert 'beaconloc_messages_received_total{topic="scan"}' in metrics
    finally:
        track.close()
        bus.close()
