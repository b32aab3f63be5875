"""The environment is read in one place per variable, documented, and read the same way by
the server and its clients; the service's defaults are the settings' defaults."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest

from clients.transport import client_config, connect_endpoints
from server.bus.router import listen_endpoints
from server.core.laser_model import LikelihoodFieldConfig
from server.protocol import env
from server.protocol.zenoh_config import TlsFiles
from server.service.config import ServiceConfig
from server.settings import (
    DELIBERATE_DIFFERENCES,
    LASER_FIELDS,
    SERVICE_FIELDS,
    Settings,
    service_config,
)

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


def _code_files() -> list[Path]:
    return [p for d in CODE for p in sorted((ROOT / d).rglob("*.py"))]


def _string_names(path: Path) -> set[str]:
    """The ``BEACONLOC_*`` names in the string literals (docstrings included) of ``path``."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str):
            names |= set(NAME.findall(node.value))
    return names


def _settings_names() -> set[str]:
    return {f"BEACONLOC_{name.upper()}" for name in Settings.model_fields}


def test_every_variable_named_in_the_code_is_read_in_one_place() -> None:
    known = _settings_names() | {"BEACONLOC_CONFIG_FILE"} | set(env.NAMES)
    unknown = {
        f"{path.relative_to(ROOT)}: {name}"
        for path in _code_files()
        for name in _string_names(path)
        if name not in known
    }
    assert not unknown, sorted(unknown)
    # read by Settings or by server.protocol.env, never both (the TLS files and the
    # connect endpoints are the server's settings and the clients' variables: same names,
    # one reader per process kind, one parser of the list form)
    both = (_settings_names() & set(env.NAMES)) - {env.CONNECT_ENV, *env.TLS_ENV}
    assert not both


def test_only_the_listed_files_read_the_environment() -> None:
    readers: dict[str, list[int]] = {}
    for path in _code_files():
        tree = ast.parse(path.read_text(), filename=str(path))
        copied = {  # {**os.environ, ...}: the environment of a child process
            id(v)
            for node in ast.walk(tree)
            if isinstance(node, ast.Dict)
            for k, v in zip(node.keys, node.values, strict=True)
            if k is None
        }
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and node.attr in ("environ", "getenv")
                and isinstance(node.value, ast.Name)
                and node.value.id == "os"
                and id(node) not in copied
            ):
                readers.setdefault(str(path.relative_to(ROOT)), []).append(node.lineno)
    readers.pop("beaconloc/bench/frontend.py", None)  # sets OMP_NUM_THREADS
    assert set(readers) <= set(ENV_READERS), readers


def test_every_variable_is_documented() -> None:
    text = "".join(
        p.read_text()
        for d in DOCS
        for p in ([ROOT / d] if (ROOT / d).is_file() else sorted((ROOT / d).rglob("*.md")))
    )
    named = {n for path in _code_files() for n in _string_names(path)}
    every = named | _settings_names() | {"BEACONLOC_CONFIG_FILE"} | set(env.NAMES)
    missing = sorted(n for n in every if not re.search(rf"\b{n}\b", text))
    assert not missing, f"not in README.md, deploy/README.md or docs/: {missing}"


FROM_LASER_SETTINGS = {"laser"}
"""``ServiceConfig`` fields that the ``laser_*`` settings fill in (:data:`LASER_FIELDS`)."""


def test_service_config_defaults_are_the_settings_defaults() -> None:
    fields = {f.name: f for f in dataclasses.fields(ServiceConfig)}
    assert set(fields) == set(SERVICE_FIELDS) | FROM_LASER_SETTINGS | NOT_FROM_SETTINGS
    assert set(DELIBERATE_DIFFERENCES) <= set(SERVICE_FIELDS)
    defaults = ServiceConfig()
    settings = Settings.model_construct()  # defaults only: no environment, no file
    for field, setting in SERVICE_FIELDS.items():
        ours, theirs = getattr(defaults, field), getattr(settings, setting)
        if field in DELIBERATE_DIFFERENCES:
            assert ours != theirs, f"{field} is listed as different but agrees"
        else:
            assert ours == theirs, f"ServiceConfig.{field}={ours!r}, Settings.{setting}={theirs!r}"
    # the laser model: every field of it is a setting, with its defaults (nav2_amcl's)
    assert {f.name for f in dataclasses.fields(LikelihoodFieldConfig)} == set(LASER_FIELDS)
    laser = defaults.laser
    assert laser == LikelihoodFieldConfig()
    for field, setting in LASER_FIELDS.items():
        ours, theirs = getattr(laser, field), getattr(settings, setting)
        assert ours == theirs, (
            f"LikelihoodFieldConfig.{field}={ours!r}, Settings.{setting}={theirs!r}"
        )
    assert service_config(Settings()).laser == laser


def test_service_config_copies_every_setting() -> None:
    settings = Settings(
        strategy="paper",
        particles=321,
        default_map="m",
        workers=3,
        hold_s=0.2,
        batch_window_ms=7.0,
        trajectory_length=10,
        offline_after_s=2.0,
        seed=5,
        max_robots=4,
        forget_after_s=9.0,
        max_clock_jump_s=3.0,
        laser_z_hit=0.9,
        laser_z_rand=0.1,
        laser_sigma_hit=0.1,
        laser_max_beams=30,
        laser_max_range=12.0,
        laser_min_range=0.3,
        laser_combine="amcl",
        laser_beam_skip=True,
        laser_beam_skip_distance=0.4,
        laser_beam_skip_threshold=0.25,
        laser_beam_skip_error_threshold=0.8,
    )
    config = service_config(settings)
    for field, setting in SERVICE_FIELDS.items():
        assert getattr(config, field) == getattr(settings, setting)
    assert config.laser is not None
    for field, setting in LASER_FIELDS.items():
        assert getattr(config.laser, field) == getattr(settings, setting)
        assert getattr(config.laser, field) != getattr(LikelihoodFieldConfig(), field), field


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
