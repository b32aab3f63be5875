"""The Zenoh variables are read the same way by the server and its clients."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from clients.transport import client_config, connect_endpoints
from server.bus.router import listen_endpoints
from server.protocol import env
from server.protocol.zenoh_config import TlsFiles
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
CODE = ("server", "clients", "web", "beaconloc", "deploy")
DOCS = ("README.md", "deploy/README.md", "docs")
NAME = re.compile(r"BEACONLOC_[A-Z0-9_]*[A-Z0-9]\b")

ENV_READERS = {
    "server/settings.py": "Settings (pydantic) and the name of its config file",
    "server/protocol/env.py": "the Zenoh and ROS 2 variables of every process",
    "deploy/register_world.py": "a standalone script: BEACONLOC_API_TOKEN",
}
"""The files that read ``os.environ`` (a copy handed to a child process is not a read)."""

NOT_FROM_SETTINGS = {
    "particle_sample",
    "clock_reset_after",
    "max_odometry_step_m",
    "max_range_m",
    "base",
}
"""``ServiceConfig`` fields that no setting fills in (their defaults are the only ones)."""


TWO = '["tcp/zenoh:7447","tcp/b:7447"]'


@pytest.mark.parametrize("text", [TWO, "tcp/zenoh:7447, tcp/b:7447", " tcp/zenoh:7447,tcp/b:7447,"])
def test_clients_and_server_read_the_connect_list_alike(
    monkeypatch: pytest.MonkeyPatch, text: str
) -> None:
    monkeypatch.setenv(env.CONNECT_ENV, text)
    monkeypatch.delenv("BEACONLOC_CONFIG_FILE", raising=False)
    expected = ["tcp/zenoh:7447", "tcp/b:7447"]
    assert connect_endpoints(None) == expected  # was ['["tcp/zenoh:7447"', '"tcp/b:7447"]']
    assert Settings().zenoh_connect == expected
    assert connect_endpoints(["tcp/c:1,tcp/d:2"]) == ["tcp/c:1", "tcp/d:2"]  # --connect wins
    client_config(connect_endpoints(None), wait=False)  # a config Zenoh accepts


def test_the_router_reads_the_listen_list_as_json_too(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(env.LISTEN_ENV, '["tcp/0.0.0.0:7447", "tcp/[::]:7448"]')
    assert listen_endpoints(None) == ["tcp/0.0.0.0:7447", "tcp/[::]:7448"]


def test_zenoh_env() -> None:
    assert env.zenoh_env({}) == env.ZenohEnv()
    got = env.zenoh_env(
        {env.CONNECT_ENV: TWO, "BEACONLOC_ZENOH_TLS_ROOT_CA": "ca.pem", env.LISTEN_ENV: ""}
    )
    assert got == env.ZenohEnv(connect=("tcp/zenoh:7447", "tcp/b:7447"), tls=TlsFiles("ca.pem"))
    with pytest.raises(ValueError, match="JSON list"):
        env.split_list('["tcp/a:1"')
    with pytest.raises(ValueError, match="strings"):
        env.split_list("[1, 2]")
    assert env.msgs_dir_override({}) is None
    assert env.msgs_dir_override({env.MSGS_DIR_ENV: "/x"}) == Path("/x")
