"""Broken copies of docker-compose.yml: the checks and the local launcher must fail on
each, and say what is wrong and where.

Kept whole: tests/integration/test_compose_engine.py runs only the intact file, and a broken
one costs nothing here but an ``up`` (and often an image build) per case on an engine. The
launcher's half keeps the local replay, the fast path without an engine, from starting (and
passing) a file that the engine would refuse or run broken.
"""

from __future__ import annotations

import shutil
import socket
from pathlib import Path

import pytest

from tests.support import wait_for

from . import composefile as cf
from .local import LaunchError, LocalCompose


def broken_copy(tmp_path: Path, old: str, new: str) -> Path:
    """docker-compose.yml with the first ``old`` replaced by ``new``, in ``tmp_path`` next
    to a copy of deploy/ (the router config is a bind mount relative to the file)."""
    text = cf.COMPOSE_FILE.read_text()
    assert old in text, f"{old!r} is not in docker-compose.yml any more: update this test"
    path = tmp_path / "docker-compose.yml"
    path.write_text(text.replace(old, new, 1))
    shutil.copytree(cf.ROOT / "deploy", tmp_path / "deploy", dirs_exist_ok=True)
    return path


def port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_the_intact_file_passes(tmp_path: Path) -> None:
    assert cf.problems(broken_copy(tmp_path, "services:", "services:")) == []


def test_a_misspelled_subcommand_fails_the_checks_and_the_launcher(tmp_path: Path) -> None:
    path = broken_copy(tmp_path, 'command: ["server"]', 'command: ["sever"]')
    problems = cf.problems(path)
    assert any(
        p.startswith("service server: command `beaconloc sever` does not parse")
        and "invalid choice: 'sever'" in p
        for p in problems
    ), problems
    stack = LocalCompose(tmp_path / "run", compose_file=path)
    with pytest.raises(LaunchError) as err:
        stack.up()  # the zenoh stand-in starts, then the server exits with argparse's error
    message = str(err.value)
    assert "service server (beaconloc sever) exited with 2 before it was up" in message
    assert "invalid choice: 'sever'" in message  # the process's own words, from its log
    assert not any(stack.running(n) for n in stack.started)


def test_a_missing_required_variable_fails_the_checks_and_the_launcher(tmp_path: Path) -> None:
    path = broken_copy(
        tmp_path,
        "BEACONLOC_HTTP_PORT: ${BEACONLOC_SERVER_REST_PORT:-8080}",
        "BEACONLOC_HTTP_PORT: ${BEACONLOC_SERVER_REST_PORT:?set the REST port}",
    )
    expected = (
        "services.server.environment.BEACONLOC_HTTP_PORT: required variable "
        "BEACONLOC_SERVER_REST_PORT is missing a value: set the REST port"
    )
    assert cf.problems(path) == [expected]
    with pytest.raises(LaunchError, match=expected):
        LocalCompose(tmp_path / "run", compose_file=path)
    # given the variable, it loads; the checks still want a default for it
    fine = cf.problems(path, {"BEACONLOC_SERVER_REST_PORT": "8080"})
    assert fine == [
        "services.server.environment.BEACONLOC_HTTP_PORT: ${BEACONLOC_SERVER_REST_PORT} has no "
        "default (write ${BEACONLOC_SERVER_REST_PORT:-...})"
    ]


def test_a_server_without_its_router_address_fails_the_checks_and_never_gets_healthy(
    tmp_path: Path,
) -> None:
    path = broken_copy(
        tmp_path, "      BEACONLOC_ZENOH_CONNECT: ${BEACONLOC_ROUTER:-tcp/zenoh:7447}\n", ""
    )
    problems = cf.problems(path)
    assert any(
        "services.server: `server` has neither --connect nor BEACONLOC_ZENOH_CONNECT" in p
        for p in problems
    ), problems
    if not port_free(7447):
        pytest.skip("something listens on 127.0.0.1:7447, where the broken server would look")
    stack = LocalCompose(tmp_path / "run", compose_file=path)
    try:
        stack.up("server", wait=False)  # and what it needs; not setup, which waits on it
        # however long the start takes on a busy machine, the server comes to answer its
        # healthcheck with 503 (/readyz: the store is up, the bus is not) ...
        wait_for(lambda: "503" in stack.probe("server")[1], what="the server answering 503")
        # ... and stays unhealthy
        with pytest.raises(LaunchError) as err:
            stack.wait_up("server", timeout=3.0)
    finally:
        stack.close()
    message = str(err.value)
    assert "service server was not healthy (its healthcheck) within 3 s" in message
    assert "503" in message
    assert not any(stack.running(n) for n in stack.started)


@pytest.mark.parametrize(
    ("old", "new", "check", "launch"),
    [
        (
            "--connect\n      - ${BEACONLOC_ROUTER:-tcp/zenoh:7447}",
            "--connect\n      - tcp/zenoh:7448",
            "services.robots.command: service zenoh does not listen on port 7448",
            "service robots: tcp/zenoh:7448: service zenoh does not listen on port 7448",
        ),
        (
            "BEACONLOC_ZENOH_CONNECT: ${BEACONLOC_ROUTER:-tcp/zenoh:7447}",
            "BEACONLOC_ZENOH_CONNECT: tcp/zenho:7447",
            "services.server.environment.BEACONLOC_ZENOH_CONNECT: zenho:7447 names no service",
            "'zenho' is no service of",
        ),
        (
            "BEACONLOC_DB_URL: ${BEACONLOC_DATABASE:-postgresql://beaconloc@postgres:5432/beaconloc}",
            "BEACONLOC_DB_PATH: /var/lib/beaconloc.db",
            "BEACONLOC_DB_PATH: /var/lib/beaconloc.db is not on a named volume",
            "/var/lib/beaconloc.db is on no volume or bind mount of server",
        ),
        (
            "PGDATA: /var/lib/postgresql/data/pgdata",
            "PGDATA: /pgdata",
            "services.postgres: PGDATA /pgdata is not on a named volume",
            "service postgres: PGDATA=/pgdata: /pgdata is on no volume or bind mount of postgres",
        ),
        (
            "POSTGRES_USER: beaconloc",
            "POSTGRES_USER: admin",
            "BEACONLOC_DB_URL: user 'beaconloc' is not postgres's POSTGRES_USER 'admin'",
            None,
        ),
        (
            "postgres:\n        condition: service_healthy",
            "postgres:\n        condition: service_started",
            "the server should wait for postgres to be healthy",
            None,
        ),
        (
            'expose:\n      - "5432"',
            'expose:\n      - "5432"\n    ports:\n      - "5432:5432"',
            "services.postgres.ports: a database that trusts every connection is published",
            None,
        ),
        (
            "${BEACONLOC_DB_AUTH:-trust}",
            "${BEACONLOC_DB_AUTH:-scram-sha-256}",
            "POSTGRES_HOST_AUTH_METHOD scram-sha-256 without POSTGRES_PASSWORD",
            "superuser password is not specified",
        ),
        (
            '"pg_isready", "-h", "127.0.0.1", ',
            '"pg_isready", ',
            "services.postgres.healthcheck: not `pg_isready -h 127.0.0.1`",
            None,
        ),
        (
            "BEACONLOC_HTTP_HOST: ${BEACONLOC_BIND:-0.0.0.0}",
            "BEACONLOC_HTTP_HOST: 127.0.0.1",
            "BEACONLOC_HTTP_HOST is 127.0.0.1: the REST API would be unreachable",
            None,
        ),
        (
            "eclipse/zenoh:1.10.2",
            "eclipse/zenoh:latest",
            "image 'eclipse/zenoh:latest' is not pinned",
            None,
        ),
        (
            '"enabled": false',
            '"enabled": true',
            None,
            None,
        ),
        (
            'command: ["--config", "/etc/zenoh/router.json5"]',
            'command: ["--config", "/etc/zenoh/zenoh.json5"]',
            "service zenoh: --config /etc/zenoh/zenoh.json5 is not a mounted file",
            "service zenoh: --config /etc/zenoh/zenoh.json5 is not a mounted file",
        ),
        (
            "condition: service_healthy",
            "condition: service_ready",
            "service_ready",
            "unknown depends_on condition 'service_ready'",
        ),
    ],
    ids=[
        "wrong-router-port",
        "misspelled-service",
        "db-off-the-volume",
        "pgdata-off-the-volume",
        "db-user-mismatch",
        "db-not-awaited",
        "trusting-db-published",
        "db-password-missing",
        "db-healthcheck-on-the-socket",
        "loopback-bind",
        "unpinned-image",
        "multicast-on",
        "unmounted-config",
        "bad-condition",
    ],
)
def test_a_broken_setting_is_reported(
    tmp_path: Path, old: str, new: str, check: str | None, launch: str | None
) -> None:
    if old == '"enabled": false':  # the router config, not the compose file
        path = broken_copy(tmp_path, "services:", "services:")
        cfg = tmp_path / "deploy" / "zenoh" / "router.json5"
        cfg.write_text(cfg.read_text().replace(old, new))
        check = "services.zenoh: multicast scouting is on"
    else:
        path = broken_copy(tmp_path, old, new)
    problems = cf.problems(path)
    assert any(check in p for p in problems), problems
    if launch is not None:
        with pytest.raises(LaunchError, match=launch.replace("(", r"\(").replace(".", r"\.")):
            LocalCompose(tmp_path / "run", compose_file=path).up()


SERVER_EXPOSE = """    expose:
      - "${BEACONLOC_SERVER_REST_PORT:-8080}"
      - "${BEACONLOC_SERVER_VIEWER_PORT:-8081}"
    healthcheck:"""


@pytest.mark.parametrize(
    ("old", "new", "wanted"),
    [
        (  # a host port on the server: a second replica could not bind it
            SERVER_EXPOSE,
            SERVER_EXPOSE.replace("    expose:", '    ports:\n      - "8080:8080"\n    expose:'),
            "services.server.ports: host port 8080 is published: only one replica could bind it",
        ),
        (  # a fixed container name: one replica only
            SERVER_EXPOSE,
            "    container_name: beaconloc-server\n" + SERVER_EXPOSE,
            "services.server.container_name: a fixed name allows one replica only",
        ),
        (  # the proxy passes to a port the server does not listen on
            "REST_UPSTREAM: server:${BEACONLOC_SERVER_REST_PORT:-8080}",
            "REST_UPSTREAM: server:9999",
            "services.proxy.environment.REST_UPSTREAM: service server does not listen on port 9999",
        ),
        (  # a variable the template needs is missing
            '      REST_BODY_LIMIT: "16777216"  # the server\'s max_body_bytes (16 MiB)\n',
            "",
            "beaconloc.conf.template uses ${REST_BODY_LIMIT}, which is not set",
        ),
        (  # the filter would leave a variable in the rendered file
            'NGINX_ENVSUBST_FILTER: "^(NGINX_LOCAL_RESOLVERS|REST_.*|VIEWER_.*)$$"',
            'NGINX_ENVSUBST_FILTER: "^(NGINX_LOCAL_RESOLVERS|REST_.*)$$"',
            "FILTER: ${VIEWER_PORT} of beaconloc.conf.template would not be substituted",
        ),
        (  # the template listens on a port the proxy does not publish
            'VIEWER_PORT: "8081"',
            'VIEWER_PORT: "8082"',
            "listens on ${VIEWER_PORT} (8082), which is not published",
        ),
        (  # the proxy's body limit is not the server's
            'REST_BODY_LIMIT: "16777216"',
            'REST_BODY_LIMIT: "1048576"',
            "REST_BODY_LIMIT: 1048576 bytes, but the server's max_body_bytes is 16777216",
        ),
        (  # the templates are not mounted where the image reads them
            "./deploy/nginx:/etc/nginx/templates:ro",
            "./deploy/nginx:/etc/nginx/conf.d:ro",
            "services.proxy.volumes: no bind mount at /etc/nginx/templates",
        ),
    ],
    ids=[
        "host-port",
        "container-name",
        "upstream-port",
        "template-var",
        "filter",
        "listen",
        "body-limit",
        "mount",
    ],
)
def test_a_stack_that_cannot_scale_or_proxy_is_reported(
    tmp_path: Path, old: str, new: str, wanted: str
) -> None:
    problems = cf.problems(broken_copy(tmp_path, old, new))
    assert any(wanted in p for p in problems), problems


def test_without_a_proxy_the_unreachable_api_is_reported(tmp_path: Path) -> None:
    text = cf.COMPOSE_FILE.read_text()
    start, end = text.index("  proxy:\n"), text.index("  setup:\n")
    path = broken_copy(tmp_path, text[start:end], "")
    problems = cf.problems(path)
    assert any(p.startswith("no proxy service (nginx)") for p in problems), problems
