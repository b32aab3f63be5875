"""The stack the compose suite runs against.

Under compose (the ``tests`` service) the targets come from the environment:
``BEACONLOC_TEST_API`` (``http://server:8080/api/v1``), ``BEACONLOC_TEST_ZENOH``
(``tcp/zenoh:7447``), ``BEACONLOC_TEST_VIEWER`` (``http://server:8081``),
``BEACONLOC_TEST_ROBOTS`` (how many robots r1..rN), ``BEACONLOC_TEST_MAP`` and the proxy's
addresses, ``BEACONLOC_TEST_PROXY_API`` and ``BEACONLOC_TEST_PROXY_VIEWER``. Without
``BEACONLOC_TEST_API`` a session fixture starts the stack of docker-compose.yml as local
processes (:mod:`.local`) and takes the same values from the ``tests`` service's own
environment, mapped to the local addresses.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from server.bus.zenoh_bus import ZenohBus

from .local import LocalCompose
from .support import Target, Tracker, http, wait_for

TEST_SERVICE = "tests"


def _from_env(env: dict[str, str], stack: LocalCompose | None) -> Target:
    api = env.get("BEACONLOC_TEST_API", "").rstrip("/")
    zenoh = env.get("BEACONLOC_TEST_ZENOH", "")
    if not api or not zenoh:
        raise pytest.UsageError(
            "the compose suite needs both BEACONLOC_TEST_API and BEACONLOC_TEST_ZENOH "
            f"(got {api!r}, {zenoh!r})"
        )
    count = int(env.get("BEACONLOC_TEST_ROBOTS", "3"))
    # Locally, the proxy runs only where nginx is installed (LocalCompose leaves it out).
    proxy = env if stack is None or "proxy" in stack.started else {}
    return Target(
        api=api,
        zenoh=zenoh,
        robots=[f"r{i}" for i in range(1, count + 1)],
        map_id=env.get("BEACONLOC_TEST_MAP", "paper-world"),
        stack=stack,
        viewer=env.get("BEACONLOC_TEST_VIEWER", "").rstrip("/"),
        proxy_api=proxy.get("BEACONLOC_TEST_PROXY_API", "").rstrip("/"),
        proxy_viewer=proxy.get("BEACONLOC_TEST_PROXY_VIEWER", "").rstrip("/"),
    )


@pytest.fixture(scope="session")
def target(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Target]:
    if os.environ.get("BEACONLOC_TEST_API"):
        t = _from_env(dict(os.environ), None)
        wait_for(
            lambda: http("GET", f"{t.base}/readyz", timeout=2.0)[0] == 200,
            90.0,
            f"{t.base}/readyz",
        )
        yield t
        return
    stack = LocalCompose(tmp_path_factory.mktemp("compose"))
    try:
        stack.up()
        yield _from_env(stack.plans[TEST_SERVICE].env, stack)
    finally:
        stack.close()


@pytest.fixture(scope="session")
def local_stack(target: Target) -> LocalCompose:
    """The local stack, for the router restart that stops its process (skipped under
    compose; test_compose_engine.py restarts the router container on a real engine)."""
    if target.stack is None:
        pytest.skip(
            "restarting the router needs the docker socket, which the tests "
            "container has not: run `pytest tests/integration/compose` on a machine without "
            "BEACONLOC_TEST_API to run it against the stack started as local processes"
        )
    return target.stack


@pytest.fixture(scope="module")
def bus(target: Target) -> Iterator[ZenohBus]:
    b = ZenohBus.open(connect=[target.zenoh], wait_for_router=False)
    try:
        yield b
    finally:
        b.close()


@pytest.fixture(scope="module")
def tracker(bus: ZenohBus) -> Iterator[Tracker]:
    t = Tracker(bus)
    try:
        yield t
    finally:
        t.close()
