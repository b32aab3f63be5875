"""Server settings: defaults, BEACONLOC_* environment, config file, flags — in that order."""

from pathlib import Path

import pytest
from pydantic import ValidationError

from server.settings import Settings


def test_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(__import__("os").environ):
        if k.startswith("BEACONLOC_"):
            monkeypatch.delenv(k)
    s = Settings.load()
    assert s.zenoh_connect == ["tcp/127.0.0.1:7447"] and s.http_port == 8080
    assert s.strategy == "full" and s.particles == 1000


def test_environment_file_and_overrides(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "beaconloc.toml"
    cfg.write_text('particles = 400\nhttp_port = 9000\nstrategy = "paper"\n')
    monkeypatch.setenv("BEACONLOC_CONFIG_FILE", str(cfg))
    monkeypatch.setenv("BEACONLOC_HTTP_PORT", "9100")  # the environment beats the file
    monkeypatch.setenv("BEACONLOC_ZENOH_CONNECT", "tcp/zenoh:7447, tcp/backup:7447")
    s = Settings.load(strategy="none")  # a flag beats both
    assert s.particles == 400 and s.http_port == 9100 and s.strategy == "none"
    assert s.zenoh_connect == ["tcp/zenoh:7447", "tcp/backup:7447"]
    monkeypatch.setenv("BEACONLOC_ZENOH_CONNECT", '["tcp/a:1"]')
    assert Settings.load().zenoh_connect == ["tcp/a:1"]


def test_bad_values_are_refused_with_the_field_name(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BEACONLOC_PARTICLES", "3")
    with pytest.raises(ValidationError, match="particles"):
        Settings.load()
    monkeypatch.delenv("BEACONLOC_PARTICLES")
    monkeypatch.setenv("BEACONLOC_STRATEGY", "magic")
    with pytest.raises(ValidationError, match="strategy"):
        Settings.load()


def test_the_api_token_is_secret_in_reprs(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BEACONLOC_API_TOKEN", "hunter2-long-token")
    monkeypatch.setenv("BEACONLOC_CORS_ORIGINS", "https://ops.example")
    s = Settings.load()
    assert s.api_token is not None and s.api_token.get_secret_value() == "hunter2-long-token"
    assert "hunter2" not in repr(s) and "hunter2" not in str(s.model_dump())
    assert s.cors_origins == ["https://ops.example"]
