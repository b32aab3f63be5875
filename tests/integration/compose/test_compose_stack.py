"""The compose stack end to end: the suite the ``tests`` service runs (``docker compose
--profile test run tests``, targets from BEACONLOC_TEST_*), and here, without a Docker engine,
the developers' fast path against docker-compose.yml started as local processes (conftest.py).

Kept beside tests/integration/test_compose_engine.py, which covers on a real engine the stack
coming up healthy, three robots within 0.3 m through the proxy, the token, three replicas, a
killed replica, a database restart under writes, a router restart and ``down -v``: these
check what it does not (the world setup registers, the viewer's own port, the proxy passing
the server's errors, its 413 and the websocket's origin check, the Zenoh queryable, a kidnap,
and, on the local stack only since it stops the router's process, poses resuming within the
5 s the engine test only reports). Order matters: the router restart comes last.
"""

from __future__ import annotations

import base64
import hashlib
import math
import os
import socket
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import viser

from server.bus.zenoh_bus import ZenohBus
from server.protocol.messages import PoseReport, RobotCommand, decode, encode, encoding_of

from .local import LocalCompose
from .support import KEYS, WAIT_S, Target, Tracker, assert_oversize_body_refused, http, wait_for

pytestmark = pytest.mark.slow

TRACKING_M = 0.5
"""A robot is localized when its last TRACKING_N matched errors are all below this."""
TRACKING_N = 10
RESUME_WITHIN_S = 5.0
"""After a router restart, every robot's poses resume within this (the issue's bound)."""
KIDNAP_TARGETS = [(3.0, 9.5, 0.0), (13.0, 9.5, math.pi), (13.0, 3.0, math.pi / 2), (8.0, 6.0, 0.0)]


def rest_pose(target: Target, robot_id: str) -> dict | None:
    status, body = http("GET", f"{target.api}/robots/{robot_id}/pose", timeout=3.0)
    return body if status == 200 else None


def pose_times(target: Target) -> dict[str, float]:
    out = {}
    for rid in target.robots:
        pose = rest_pose(target, rid)
        out[rid] = pose["t"] if pose else -math.inf
    return out


def test_the_world_is_registered_through_rest(target: Target) -> None:
    from clients.sim.config import SimConfig
    from clients.sim.world import beacon_layout

    status, maps = http("GET", f"{target.api}/maps")
    assert status == 200, maps
    summary = {m["id"]: m for m in maps["items"]}
    assert target.map_id in summary, maps
    assert summary[target.map_id]["landmark_count"] == 20
    status, beacons = http("GET", f"{target.api}/maps/{target.map_id}/beacons")
    assert status == 200, beacons
    layout = beacon_layout(SimConfig(n_landmarks=20, n_beacons=6))
    got = {b["id"]: b for b in beacons["items"]}
    assert sorted(got) == sorted(layout.ids)
    for bid, xy, radius in zip(layout.ids, layout.xy, layout.radius, strict=True):
        assert (got[bid]["x"], got[bid]["y"]) == pytest.approx((xy[0], xy[1]))
        assert got[bid]["radius"] == pytest.approx(radius) and got[bid]["kind"] == "ir"


def test_the_viewer_is_served_on_its_port(target: Target) -> None:
    from server.settings import Settings

    if "viewer_port" not in Settings.model_fields:
        pytest.skip("server/settings.py has no viewer_port yet (the viewer is being built)")
    assert target.viewer, "no BEACONLOC_TEST_VIEWER"

    def page() -> bool:
        with urllib.request.urlopen(f"{target.viewer}/", timeout=3.0) as resp:
            return resp.status == 200 and b"<html" in resp.read(4096).lower()

    wait_for(page, WAIT_S, f"the viewer at {target.viewer}")


def proxied(target: Target) -> Target:
    if not target.proxy_api:
        pytest.skip(
            "the proxy does not run here: nginx is not installed (apt-get install nginx-light)"
        )
    return target


def test_the_proxy_serves_the_rest_api_as_the_server_does(target: Target) -> None:
    t = proxied(target)
    wait_for(
        lambda: http("GET", f"{t.proxy_api}/maps?limit=100", timeout=3.0)[0] == 200,
        WAIT_S,
        f"the REST API through the proxy at {t.proxy_api}",
    )
    direct = http("GET", f"{t.api}/maps/{t.map_id}/beacons?limit=100")
    through = http("GET", f"{t.proxy_api}/maps/{t.map_id}/beacons?limit=100")
    assert through == direct and direct[0] == 200
    status, body = http("GET", f"{t.proxy_api}/maps/no-such-map")
    assert status == 404 and "no-such-map" in str(body)  # the server's own error, passed on


def test_the_proxy_refuses_an_oversize_body_as_the_server_does(target: Target) -> None:
    """The proxy refuses a body over the server's limit before passing it on, with the
    server's JSON error (not nginx's HTML page, nor a 502 from a reset)."""
    assert_oversize_body_refused(proxied(target).proxy_api)


def first_frame_through(t: Target, origin: str) -> tuple[str, int, bytes]:
    """Open a websocket to the viewer through the proxy with ``origin``: the handshake's
    status line, then the opcode and payload of the first frame the viewer sends."""
    host, _, port = t.proxy_viewer.removeprefix("http://").partition(":")
    key = base64.b64encode(os.urandom(16)).decode()
    with socket.create_connection((host, int(port or 80)), timeout=10.0) as sock:
        sock.sendall(
            (
                f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                f"Sec-WebSocket-Version: 13\r\nOrigin: {origin}\r\n"
                f"Sec-WebSocket-Protocol: viser-v{viser.__version__}\r\n\r\n"
            ).encode()
        )
        data = b""
        while b"\r\n\r\n" not in data or len(data) < data.index(b"\r\n\r\n") + 6:
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    text = head.decode(errors="replace")
    accept = base64.b64encode(
        hashlib.sha1((key + "258EAFA5-E914-47DA-95CA-C5AB0DC85B11").encode()).digest()
    ).decode()
    headers = dict(
        (k.strip().lower(), v.strip())
        for k, _, v in (line.partition(":") for line in text.split("\r\n")[1:] if line)
    )
    assert headers.get("sec-websocket-accept") == accept, text  # viser's answer, passed on
    assert len(rest) >= 2, f"no frame after the handshake: {text}"
    length = rest[1] & 0x7F
    payload = rest[2 : 2 + length] if length < 126 else b""
    return text.split("\r\n", 1)[0], rest[0] & 0x0F, payload


def test_the_proxy_serves_the_viewer_and_its_websocket_with_the_origin_check(
    target: Target,
) -> None:
    t = proxied(target)

    def page() -> bool:
        with urllib.request.urlopen(f"{t.proxy_viewer}/", timeout=3.0) as resp:
            return resp.status == 200 and b"<html" in resp.read(4096).lower()

    wait_for(page, WAIT_S, f"the viewer through the proxy at {t.proxy_viewer}")
    # An Origin the server allows (its own address): the scene comes, in binary frames.
    status, opcode, payload = first_frame_through(t, t.viewer)
    assert status.startswith("HTTP/1.1 101") and opcode == 0x2, (status, opcode, payload)
    # A foreign page's: closed with 1008 before anything of the scene is sent.
    status, opcode, payload = first_frame_through(t, "http://evil.example")
    assert status.startswith("HTTP/1.1 101") and opcode == 0x8, (status, opcode)
    assert int.from_bytes(payload[:2], "big") == 1008


def test_every_robot_localizes_with_its_pose_on_rest_and_zenoh(
    target: Target, bus: ZenohBus, tracker: Tracker
) -> None:
    for rid in target.robots:
        wait_for(lambda rid=rid: rest_pose(target, rid), WAIT_S, f"a REST pose of {rid}")
    for rid in target.robots:
        wait_for(
            lambda rid=rid: tracker.tracking(rid, TRACKING_M, TRACKING_N),
            WAIT_S,
            f"{rid} tracking within {TRACKING_M} m of the truth "
            f"(last errors {[round(e, 3) for _, e in tracker.errors(rid)[-TRACKING_N:]]})",
        )
    for rid in target.robots:
        status, robot = http("GET", f"{target.api}/robots/{rid}")
        assert status == 200 and robot["online"] and robot["map_id"] == target.map_id, robot
        rest = rest_pose(target, rid)
        assert rest is not None and rest["map_id"] == target.map_id
        replies = bus.get(KEYS.robot(rid, "pose"), timeout=3.0)
        assert len(replies) == 1, f"{len(replies)} replies to the pose query of {rid}"
        queried = decode(PoseReport, replies[0].payload)
        assert queried.robot_id == rid and queried.map_id == target.map_id
        assert abs(queried.t - rest["t"]) < 5.0


def _kidnap(bus: ZenohBus, robot_id: str, pose: tuple[float, float, float]) -> None:
    command = RobotCommand(
        robot_id=robot_id, seq=0, t=time.time(), kind="kidnap", x=pose[0], y=pose[1], theta=pose[2]
    )
    bus.publish(KEYS.robot(robot_id, "cmd"), encode(command), encoding=encoding_of(RobotCommand))


def test_a_kidnapped_robot_recovers(target: Target, bus: ZenohBus, tracker: Tracker) -> None:
    rid = target.robots[0]
    wait_for(lambda: tracker.tracking(rid, TRACKING_M, TRACKING_N), WAIT_S, f"{rid} tracking")
    latest = tracker.latest_truth(rid)
    assert latest is not None
    t_before, here = latest
    goal = max(KIDNAP_TARGETS, key=lambda p: float(np.hypot(p[0] - here[0], p[1] - here[1])))
    jumped_at = None
    give_up = time.monotonic() + WAIT_S
    while jumped_at is None and time.monotonic() < give_up:
        _kidnap(bus, rid, goal)  # a command published before the route is known may be lost
        resend = time.monotonic() + 1.5
        while time.monotonic() < resend and jumped_at is None:
            near = [
                t
                for t, p in tracker.truths_since(rid, t_before)
                if np.hypot(p[0] - goal[0], p[1] - goal[1]) < 0.3
            ]
            jumped_at = near[0] if near else None
            time.sleep(0.05)
    assert jumped_at is not None, f"{rid} never reached the kidnap pose {goal}"
    jump = float(np.hypot(goal[0] - here[0], goal[1] - here[1]))
    assert jump > 3.0
    recovered = wait_for(
        lambda: tracker.tracking(rid, TRACKING_M, TRACKING_N, since=jumped_at),
        WAIT_S,
        f"{rid} recovering from a {jump:.1f} m kidnap "
        f"(errors since: {[round(e, 2) for _, e in tracker.errors(rid, jumped_at)][-20:]})",
    )
    assert recovered
    errors = tracker.errors(rid, jumped_at)
    first_ok = next(
        t for i, (t, _) in enumerate(errors) if all(e < TRACKING_M for _, e in errors[i:])
    )
    print(
        f"{rid} kidnapped {jump:.1f} m: worst error after {max(e for _, e in errors):.2f} m, "
        f"tracking again {first_ok - jumped_at:.1f} s (robot time) after the jump"
    )


def test_localization_resumes_after_a_router_restart(
    target: Target, local_stack: LocalCompose
) -> None:
    local_stack.stop("zenoh")
    time.sleep(1.0)
    frozen = pose_times(target)
    time.sleep(2.0)
    assert pose_times(target) == frozen, "poses still arrive with the router stopped"
    launched = time.monotonic()
    local_stack.start("zenoh")  # the same port
    local_stack.wait_up("zenoh")  # the router accepts connections again: the clock starts
    started = time.monotonic()
    resumed: dict[str, float] = {}
    for rid in target.robots:  # the bound: localization resumes within 5 s
        wait_for(
            lambda rid=rid: (rest_pose(target, rid) or {}).get("t", -1) > frozen[rid] + 1.0,
            max(0.1, RESUME_WITHIN_S - (time.monotonic() - started)),
            f"new poses of {rid} within {RESUME_WITHIN_S} s of the router being back",
            every=0.05,
        )
        resumed[rid] = time.monotonic() - started
    resumed_s = max(resumed.values())
    assert http("GET", f"{target.base}/readyz")[0] == 200
    with ZenohBus.open(connect=[target.zenoh], wait_for_router=False) as fresh:
        replies = wait_for(
            lambda: fresh.get(KEYS.robot(target.robots[0], "pose"), timeout=2.0),
            WAIT_S,
            "the pose queryable after the router restart",
        )
        assert decode(PoseReport, replies[0].payload).robot_id == target.robots[0]
    print(
        f"localization resumed {resumed_s:.2f} s after the router was seen up again "
        f"({started - launched + resumed_s:.2f} s after "
        f"its process was started)"
    )
