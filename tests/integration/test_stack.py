"""The whole path with real parts: router, server and robots as separate processes."""

from __future__ import annotations

from beaconloc.demo import MAP_ID, http, register_world
from beaconloc.stack import LocalStack as Stack
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, decode
from tests.integration.tracking import TrackRecorder
from tests.support import WAIT_S, wait_for

KEYS = Keys()


def wait_pose(stack: Stack, robot_id: str) -> dict:
    def pose() -> dict | None:
        status, body = http("GET", f"{stack.api}/robots/{robot_id}/pose")
        return body if status == 200 else None

    body: dict = wait_for(
        pose,
        what=lambda: f"a pose of {robot_id}: {stack.log('server')}\n{stack.log('robots')}",
        every=0.2,
    )
    return body


def counters(stack: Stack, robot_id: str) -> dict:
    counters: dict = http("GET", f"{stack.api}/robots/{robot_id}")[1]["counters"]
    return counters


def test_poses_reach_rest_and_zenoh_and_track_the_truth(stack: Stack) -> None:
    # A frame waits up to 5 s for its other half (not 50 ms): on a busy machine the robots'
    # process may pause between a step's landmarks and beacons; nothing may come late here
    stack.extra_env["BEACONLOC_HOLD_S"] = "5"
    stack.start_router()
    stack.start_server()
    register_world(stack.api, 20, 6)
    bus = ZenohBus.open(connect=[stack.endpoint])
    track = TrackRecorder(bus, "r1")
    try:
        stack.start("robots", "robots", "--count", "1", "--connect", stack.endpoint, "--rate", "3")
        wait_pose(stack, "r1")
        # ~30 s of robot time (10 s at 3× real time; as long as it takes on a busy machine)
        wait_for(lambda: len(track.errors()) >= 300, 3 * WAIT_S, "300 matched poses", every=0.5)
        # REST and the Zenoh queryable agree on the latest pose.
        status, rest = http("GET", f"{stack.api}/robots/r1/pose")
        assert status == 200 and rest["map_id"] == MAP_ID
        replies = bus.get(KEYS.robot("r1", "pose"), timeout=10.0)
        assert len(replies) == 1
        queried = decode(PoseReport, replies[0].payload)
        assert queried.robot_id == "r1" and queried.t >= rest["t"] - 1.0
        errors = track.errors()
        assert len(errors) > 200, f"only {len(errors)} matched poses"
        steady = errors[len(errors) // 5 :]  # after the first fifth (convergence)
        assert steady.mean() <= 0.15, f"steady-state mean error {steady.mean():.3f} m"
        robot = http("GET", f"{stack.api}/robots/r1")[1]
        assert robot["online"] and robot["counters"]["beacon_detections_used"] > 0
        assert robot["counters"]["late_observations"] == 0
    finally:
        track.close()
        bus.close()


def test_registering_a_beacon_through_rest_changes_the_filter(stack: Stack) -> None:
    stack.start_router()
    stack.start_server()
    register_world(stack.api, 20, 0)  # the map without beacons
    stack.start("robots", "robots", "--count", "1", "--connect", stack.endpoint, "--rate", "3")
    wait_pose(stack, "r1")
    wait_for(lambda: counters(stack, "r1")["unknown_beacon_detections"] > 0, what="detections")
    assert counters(stack, "r1")["beacon_detections_used"] == 0
    register_world(stack.api, 20, 6)  # now the beacons, through REST
    wait_for(lambda: counters(stack, "r1")["beacon_detections_used"] > 0, what="beacons used")


def test_a_restarted_server_keeps_every_map_and_beacon(stack: Stack) -> None:
    stack.start_router()
    stack.start_server()
    register_world(stack.api, 20, 6)
    extra = {
        "id": "late-one",
        "x": 3.0,
        "y": 4.0,
        "radius": 0.8,
        "kind": "radio",
        "tx_power_dbm": -42.0,
    }
    assert http("POST", f"{stack.api}/maps/{MAP_ID}/beacons", extra)[0] == 201
    maps_before = http("GET", f"{stack.api}/maps")[1]["items"]
    beacons_before = http("GET", f"{stack.api}/maps/{MAP_ID}/beacons")[1]["items"]
    stack.stop("server", sig=9)  # SIGKILL: no clean shutdown
    stack.start_server()
    maps_after = http("GET", f"{stack.api}/maps")[1]["items"]
    beacons_after = http("GET", f"{stack.api}/maps/{MAP_ID}/beacons")[1]["items"]
    assert [m["id"] for m in maps_after] == [m["id"] for m in maps_before]
    assert maps_after[0]["landmark_count"] == 20
    assert beacons_after == beacons_before
