"""docker-compose.yml on a real container engine: built, started, scaled and broken.

The images are the ones deploy/images/build-local.sh makes from Debian (nothing is pulled);
the module runs it first unless ``BEACONLOC_TEST_ENGINE_BUILT=1`` says the images are built
already (``.ci/run`` builds them, and times it, before the suite). The stack runs as a user
has it: docker-compose.yml and deploy/ copied into a project directory of their own, with an
``.env`` beside them holding the secrets (BEACONLOC_API_TOKEN, BEACONLOC_CLUSTER_KEY); the
image names and the host ports (free ones, on 127.0.0.1 only) come from the environment of
the compose commands. Every request goes to those published ports on the loopback address;
the containers talk over the stack's own bridge network.

Skipped, saying why, where no engine answers (no docker client or compose, or no daemon);
``BEACONLOC_TEST_ENGINE_REQUIRED=1`` (set by ``.ci/run``) turns that into a failure.
Timings are waited on, never asserted: each test waits for its condition within a generous
bound and reports the figure it took (printed, and appended to the file named by
``BEACONLOC_TEST_ENGINE_REPORT`` when set). The tests share one stack and run in order.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
import socket
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from beaconloc.http_client import http as call
from server.bus.zenoh_bus import ZenohBus
from tests.integration.compose.support import (
    Target,
    Tracker,
    assert_oversize_body_refused,
    wait_for,
)
from tests.integration.compose.test_compose_stack import first_frame_through

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]
BUILD_LOCAL = REPO / "deploy" / "images" / "build-local.sh"
PROJECT = "beaconloc-engine-test"
ROBOTS = ["r1", "r2", "r3"]
MAP_ID = "paper-world"
POSE_TOLERANCE_M = 0.3
WAIT_S = 120.0
"""The bound of every wait (a 2-core machine shared with other work): generous on purpose."""
REPLICAS = 3


def report(line: str) -> None:
    print(line)
    path = os.environ.get("BEACONLOC_TEST_ENGINE_REPORT")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(line + "\n")


def _run(
    argv: list[str],
    timeout: float = 300.0,
    env: dict[str, str] | None = None,
    cwd: Path | None = None,
) -> str:
    proc = subprocess.run(
        argv, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(
            f"{' '.join(argv)} exited with {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
        )
    return proc.stdout


def _engine_problem() -> tuple[list[str], list[str], str | None]:
    """(docker argv, compose argv, None), or a reason why no engine can be used here."""
    docker = os.environ.get("BEACONLOC_TEST_DOCKER") or shutil.which("docker")
    if not docker:
        return [], [], "no docker client (apt-get install docker.io)"
    try:
        _run([docker, "info", "--format", "{{.ServerVersion}}"], timeout=20.0)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as err:
        return [], [], f"no docker daemon answers ({err}); start dockerd"
    compose = os.environ.get("BEACONLOC_TEST_COMPOSE", "").split() or (
        [c] if (c := shutil.which("docker-compose")) else [docker, "compose"]
    )
    try:
        _run([*compose, "version"], timeout=20.0)
    except (RuntimeError, OSError, subprocess.TimeoutExpired) as err:
        return [], [], f"no docker compose ({err}); apt-get install docker-compose"
    if not BUILD_LOCAL.exists():
        return [], [], f"{BUILD_LOCAL} is missing"
    return [docker], compose, None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@dataclass
class Stack:
    """The compose project and what the tests need of it."""

    directory: Path
    docker: list[str]
    compose: list[str]
    env: dict[str, str]
    token: str
    rest_port: int
    viewer_port: int
    zenoh_port: int
    figures: dict[str, float] = field(default_factory=dict)

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.rest_port}/api/v1"

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.rest_port}"

    @property
    def viewer(self) -> str:
        return f"http://127.0.0.1:{self.viewer_port}"

    @property
    def zenoh(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def compose_cmd(self, *args: str, timeout: float = 600.0) -> str:
        """A compose command in the project directory (its docker-compose.yml and .env)."""
        return _run(
            [*self.compose, "--project-name", PROJECT, *args],
            timeout=timeout,
            env={**os.environ, **self.env, "PWD": str(self.directory)},
            cwd=self.directory,
        )

    def dock(self, *args: str, timeout: float = 120.0) -> str:
        return _run([*self.docker, *args], timeout=timeout)

    def containers(self, service: str | None = None, all_: bool = True) -> list[str]:
        labels = ["--filter", f"label=com.docker.compose.project={PROJECT}"]
        if service:
            labels += ["--filter", f"label=com.docker.compose.service={service}"]
        out = self.dock("ps", *(["-a"] if all_ else []), "-q", "--no-trunc", *labels)
        return out.split()

    def inspect(self, container: str) -> dict[str, Any]:
        data: list[dict[str, Any]] = json.loads(self.dock("inspect", container))
        return data[0]

    def logs(self, service: str) -> str:
        try:
            return self.compose_cmd("logs", "--no-color", "--tail", "60", service, timeout=60.0)
        except RuntimeError as err:
            return str(err)


def engine_env() -> dict[str, str]:
    """The image variables build-local.sh prints (its names for the images it builds)."""
    out = _run(["bash", str(BUILD_LOCAL), "--print-env"], timeout=30.0)
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    docker, compose, problem = _engine_problem()
    if problem is not None:
        if os.environ.get("BEACONLOC_TEST_ENGINE_REQUIRED") == "1":
            pytest.fail(f"BEACONLOC_TEST_ENGINE_REQUIRED=1, but {problem}")
        pytest.skip(problem)
    if os.environ.get("BEACONLOC_TEST_ENGINE_BUILT") != "1":
        started = time.monotonic()
        _run(["bash", str(BUILD_LOCAL)], timeout=1800.0)
        report(f"engine: images built (build-local.sh) in {time.monotonic() - started:.0f} s")
    directory = tmp_path_factory.mktemp("compose-engine")
    shutil.copy(REPO / "docker-compose.yml", directory / "docker-compose.yml")
    for sub in ("nginx", "zenoh"):
        shutil.copytree(REPO / "deploy" / sub, directory / "deploy" / sub)
    token = secrets.token_hex(32)
    (directory / ".env").write_text(
        f"BEACONLOC_API_TOKEN={token}\nBEACONLOC_CLUSTER_KEY={secrets.token_hex(32)}\n"
    )
    images = engine_env()
    env = {
        k: images[k]
        for k in (
            "PYTHON_IMAGE",
            "BEACONLOC_IMAGE",
            "BEACONLOC_ZENOH_IMAGE",
            "BEACONLOC_POSTGRES_IMAGE",
            "BEACONLOC_PROXY_IMAGE",
        )
    }
    ports = {n: free_port() for n in ("REST", "VIEWER", "ZENOH")}
    env.update({f"BEACONLOC_PUBLISH_{n}": str(p) for n, p in ports.items()})
    s = Stack(
        directory, docker, compose, env, token, ports["REST"], ports["VIEWER"], ports["ZENOH"]
    )
    s.compose_cmd("down", "-v", "--remove-orphans", timeout=180.0)  # a run killed midway
    try:
        started = time.monotonic()
        s.compose_cmd("up", "-d", "--no-build", timeout=900.0)
        s.figures["up"] = time.monotonic() - started
        report(f"engine: `up -d` returned after {s.figures['up']:.1f} s")
        yield s
    finally:
        try:
            s.compose_cmd("down", "-v", "--remove-orphans", "--timeout", "5", timeout=300.0)
        except (RuntimeError, subprocess.TimeoutExpired) as err:
            print(f"down -v failed: {err}")


@pytest.fixture(scope="module")
def bus(stack: Stack) -> Iterator[ZenohBus]:
    with ZenohBus.open(connect=[stack.zenoh], wait_for_router=False) as b:
        yield b


@pytest.fixture(scope="module")
def tracker(bus: ZenohBus) -> Iterator[Tracker]:
    t = Tracker(bus)
    yield t
    t.close()


def health(stack: Stack, container: str) -> str:
    state = stack.inspect(container)["State"]
    return str(state.get("Health", {}).get("Status", "none"))


def rest_pose(stack: Stack, rid: str) -> dict | None:
    status, body = call("GET", f"{stack.api}/robots/{rid}/pose", timeout=3.0)
    return body if status == 200 else None


def pose_error(tracker: Tracker, pose: dict) -> float | None:
    """The REST pose's distance from the robot's truth at the same robot time, if known."""
    with tracker._lock:  # the truth the tracker heard on the bus
        truth = dict(tracker.truth.get(pose["robot_id"], {}))
    xy = truth.get(round(pose["t"], 6))
    return None if xy is None else float(np.hypot(pose["x"] - xy[0], pose["y"] - xy[1]))


def wait_timed(check: Callable[[], Any], what: str, timeout: float = WAIT_S) -> float:
    started = time.monotonic()
    wait_for(check, timeout, what, every=0.05)
    return time.monotonic() - started


def server_shards(stack: Stack) -> dict[str, str]:
    """Container id of every running server replica, by its hostname (the shard prefix)."""
    out = {}
    for cid in stack.containers("server", all_=False):
        out[stack.inspect(cid)["Config"]["Hostname"]] = cid
    return out


def replicas_healthy(stack: Stack) -> bool:
    replicas = stack.containers("server", all_=False)
    return len(replicas) == REPLICAS and all(health(stack, c) == "healthy" for c in replicas)


def owners(stack: Stack) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for rid in ROBOTS:
        status, body = call("GET", f"{stack.api}/robots/{rid}", timeout=3.0)
        out[rid] = body.get("shard") if status == 200 else None
    return out


# -- the stack up ---------------------------------------------------------------------------


def test_every_healthcheck_becomes_healthy_and_setup_succeeds(stack: Stack) -> None:
    checked = [c for c in stack.containers() if stack.inspect(c)["Config"].get("Healthcheck")]
    names = {stack.inspect(c)["Config"]["Labels"]["com.docker.compose.service"] for c in checked}
    assert {"postgres", "server"} <= names, names
    took = wait_timed(
        lambda: all(health(stack, c) == "healthy" for c in checked),
        f"every healthcheck healthy ({ {c[:12]: health(stack, c) for c in checked} })",
    )
    (setup,) = stack.containers("setup")

    def setup_done() -> bool:
        state = stack.inspect(setup)["State"]
        return state["Status"] == "exited"

    wait_for(setup_done, WAIT_S, "setup to finish")
    assert stack.inspect(setup)["State"]["ExitCode"] == 0, stack.logs("setup")
    for name in ("zenoh", "postgres", "server", "proxy", "robots"):
        (cid,) = stack.containers(name, all_=False) or [""]
        assert cid, f"{name} is not running:\n{stack.logs(name)}"
    report(f"engine: every healthcheck healthy {took:.1f} s after `up -d` returned")


def test_three_robots_localize_through_the_proxy(stack: Stack, tracker: Tracker) -> None:
    errors: dict[str, float] = {}

    def close_enough(rid: str) -> bool:
        pose = rest_pose(stack, rid)
        err = None if pose is None else pose_error(tracker, pose)
        if err is not None:
            errors[rid] = err
        return err is not None and err < POSE_TOLERANCE_M

    started = time.monotonic()
    for rid in ROBOTS:
        wait_for(
            lambda rid=rid: close_enough(rid),
            WAIT_S,
            f"a REST pose of {rid} through the proxy within {POSE_TOLERANCE_M} m of its truth "
            f"(last error {errors.get(rid)})\n{stack.logs('robots')}",
        )
    report(
        f"engine: three robots localized through the proxy {time.monotonic() - started:.1f} s "
        f"after the stack was healthy; errors "
        + ", ".join(f"{r} {e:.3f} m" for r, e in sorted(errors.items()))
    )


def test_a_write_needs_the_api_token_from_the_env_file(stack: Stack) -> None:
    beacon = {"id": "token-probe", "x": 2.0, "y": 2.0, "radius": 0.5, "kind": "ir"}
    url = f"{stack.api}/maps/{MAP_ID}/beacons"
    status, body = call("POST", url, beacon)
    assert status == 401, (status, body)
    status, body = call("POST", url, beacon, token="not-the-token")
    assert status in (401, 403), (status, body)
    status, body = call("POST", url, beacon, token=stack.token)
    assert status == 201, (status, body)
    assert call("GET", f"{url}/token-probe")[0] == 200  # reads stay open
    assert call("DELETE", f"{url}/token-probe", token=stack.token)[0] == 204


def test_the_proxy_passes_the_servers_refusals_on(stack: Stack) -> None:
    """Through nginx on the engine, as the local replay checks them: a missing map's 404 is
    the server's own JSON; a body over the server's limit is refused by nginx with the
    server's JSON 413 (not nginx's HTML page, nor a 502 from a reset); a foreign page's
    websocket is upgraded and then closed with 1008 before any of the scene is sent."""
    status, body = call("GET", f"{stack.api}/maps/no-such-map")
    assert status == 404 and "no-such-map" in str(body), (status, body)
    assert_oversize_body_refused(stack.api, stack.token)
    status, opcode, payload = first_frame_through(viewer_target(stack), "http://evil.example")
    assert status.startswith("HTTP/1.1 101") and opcode == 0x8, (status, opcode)
    assert int.from_bytes(payload[:2], "big") == 1008


def viewer_target(stack: Stack) -> Target:
    """The stack as :func:`first_frame_through` takes it (the viewer through the proxy)."""
    return Target(
        api=stack.api,
        zenoh=stack.zenoh,
        robots=ROBOTS,
        map_id=MAP_ID,
        stack=None,
        viewer=stack.viewer,
        proxy_api=stack.api,
        proxy_viewer=stack.viewer,
    )


# -- three replicas ---------------------------------------------------------------------------


def test_three_replicas_share_the_robots_behind_the_proxy(stack: Stack, tracker: Tracker) -> None:
    started = time.monotonic()
    stack.compose_cmd("up", "-d", "--no-build", "--no-recreate", "--scale", f"server={REPLICAS}")
    wait_for(lambda: replicas_healthy(stack), WAIT_S, f"{REPLICAS} healthy server replicas")
    healthy = time.monotonic() - started
    shards = server_shards(stack)

    def shared() -> bool:
        got = owners(stack)
        return all(o and o.split("-")[0] in shards for o in got.values())

    wait_for(shared, WAIT_S, f"every robot owned by a live replica ({owners(stack)})")
    by_owner = owners(stack)
    # Each robot has one owner, whichever replica answers: ask each question many times.
    answers: dict[str, set[str | None]] = {rid: set() for rid in ROBOTS}
    statuses = []
    for _ in range(10):
        for rid in ROBOTS:
            status, body = call("GET", f"{stack.api}/robots/{rid}")
            statuses.append(status)
            answers[rid].add(body.get("shard") if status == 200 else None)
        statuses.append(call("GET", f"{stack.api}/maps/{MAP_ID}/beacons")[0])
        statuses.append(call("GET", f"{stack.base}/readyz")[0])
    assert statuses == [200] * len(statuses), statuses
    assert all(len(a) == 1 for a in answers.values()), answers
    # The viewer's websocket through nginx: upgraded (101), the scene's first binary frame.
    target = viewer_target(stack)
    # The Origin a browser sends from the stack's default viewer address (127.0.0.1:8081),
    # which the server allows (its own port, loopback names); here the port is a free one.
    status, opcode, _ = first_frame_through(target, "http://127.0.0.1:8081")
    assert status.startswith("HTTP/1.1 101") and opcode == 0x2, (status, opcode)
    report(
        f"engine: {REPLICAS} replicas healthy {healthy:.1f} s after `--scale server={REPLICAS}`; "
        f"owners {sorted(by_owner.items())}; websocket through nginx: {status.strip()}, "
        f"first frame opcode {opcode:#x}"
    )


# -- faults ---------------------------------------------------------------------------------


def test_a_killed_replicas_robots_get_poses_from_another(stack: Stack) -> None:
    shards = server_shards(stack)
    by_owner = owners(stack)
    victim_host = next(o.split("-")[0] for o in by_owner.values() if o)
    victim = shards[victim_host]
    orphans = [rid for rid, o in by_owner.items() if o and o.split("-")[0] == victim_host]
    last_t = {rid: (rest_pose(stack, rid) or {}).get("t", -math.inf) for rid in orphans}
    killed = time.monotonic()  # from the command, not its return (it returns once it is dead)
    stack.dock("kill", victim)
    kill_took = time.monotonic() - killed
    took: dict[str, float] = {}
    for rid in orphans:

        def taken_over(rid: str = rid) -> bool:
            pose = rest_pose(stack, rid)
            return bool(
                pose
                and pose["t"] > last_t[rid]
                and pose.get("shard")
                and pose["shard"].split("-")[0] != victim_host
            )

        wait_for(taken_over, WAIT_S, f"a pose of {rid} from another replica", every=0.05)
        took[rid] = time.monotonic() - killed
    report(
        f"engine: `docker kill` of replica {victim_host}: its robots "
        + ", ".join(f"{r} posed by another replica {t:.2f} s after" for r, t in took.items())
        + f" the command (which returned after {kill_took:.2f} s; the issue's bound: 2 s)"
    )
    # the killed replica comes back (restart: unless-stopped) or is started again
    stack.compose_cmd("up", "-d", "--no-build", "--no-recreate", "--scale", f"server={REPLICAS}")
    wait_for(lambda: replicas_healthy(stack), WAIT_S, f"{REPLICAS} healthy replicas again")


def test_every_acknowledged_write_survives_a_database_restart(stack: Stack) -> None:
    acknowledged: list[str] = []
    refused: list[int] = []
    stop = threading.Event()
    url = f"{stack.api}/maps/{MAP_ID}/beacons"

    def write() -> None:
        for i in range(2000):  # bounded, and stopped by the test well before
            if stop.is_set():
                return
            bid = f"pg-restart-{i}"
            beacon = {"id": bid, "x": 1.0 + (i % 10), "y": 2.0, "radius": 0.5, "kind": "ir"}
            try:
                status, _ = call("POST", url, beacon, token=stack.token, timeout=10.0)
            except OSError:
                status = -1
            if status == 201:
                acknowledged.append(bid)
            else:
                refused.append(status)
            time.sleep(0.05)

    writer = threading.Thread(target=write, name="beacon-writer", daemon=True)
    writer.start()
    try:
        wait_for(lambda: len(acknowledged) >= 5, WAIT_S, "writes before the restart")
        before = len(acknowledged)
        started = time.monotonic()
        (pg,) = stack.containers("postgres", all_=False)
        stack.dock("restart", pg)
        wait_for(lambda: health(stack, pg) == "healthy", WAIT_S, "postgres healthy again")
        back = time.monotonic() - started
        after_restart = len(acknowledged)
        wait_for(lambda: len(acknowledged) >= after_restart + 5, WAIT_S, "writes after the restart")
    finally:
        stop.set()
        writer.join(30.0)
    status, body = call("GET", f"{url}?limit=1000")
    assert status == 200, body
    present = {b["id"] for b in body["items"]}
    missing = [b for b in acknowledged if b not in present]
    assert not missing, f"acknowledged but lost: {missing}"
    report(
        f"engine: `docker restart postgres` while writing beacons: {len(acknowledged)} "
        f"acknowledged ({before} before the restart), all present after; {len(refused)} "
        f"refused during it ({sorted(set(refused))}); postgres healthy again after {back:.1f} s"
    )
    for bid in acknowledged:
        call("DELETE", f"{url}/{bid}", token=stack.token)


def test_poses_resume_after_the_router_restarts(stack: Stack) -> None:
    frozen = {rid: (rest_pose(stack, rid) or {}).get("t", -math.inf) for rid in ROBOTS}
    (router,) = stack.containers("zenoh", all_=False)
    started = time.monotonic()
    stack.dock("restart", "--time", "5", router)
    restarted = time.monotonic()
    took: dict[str, float] = {}

    def all_back() -> bool:  # every robot asked each round, so each time is its own
        for rid in ROBOTS:
            if rid not in took and (rest_pose(stack, rid) or {}).get("t", -math.inf) > (
                frozen[rid] + 1.0
            ):
                took[rid] = time.monotonic() - restarted
        return len(took) == len(ROBOTS)

    wait_for(
        all_back,
        WAIT_S,
        lambda: (
            f"new poses of {sorted(set(ROBOTS) - set(took))} after the router restart\n"
            f"{stack.logs('zenoh')}"
        ),
        every=0.05,
    )
    took = {rid: took[rid] for rid in ROBOTS}
    report(
        f"engine: `docker restart zenoh` ({restarted - started:.1f} s): poses again "
        + ", ".join(f"{r} {t:.2f} s" for r, t in took.items())
        + " after it returned (the issue's bound: 5 s)"
    )


def test_down_v_leaves_nothing_behind(stack: Stack) -> None:
    started = time.monotonic()
    stack.compose_cmd("down", "-v", "--remove-orphans", timeout=300.0)
    took = time.monotonic() - started
    label = f"label=com.docker.compose.project={PROJECT}"
    assert stack.dock("ps", "-a", "-q", "--filter", label).split() == []
    assert stack.dock("network", "ls", "-q", "--filter", label).split() == []
    assert stack.dock("volume", "ls", "-q", "--filter", label).split() == []
    report(f"engine: `down -v` took {took:.1f} s and left no container, network or volume")
