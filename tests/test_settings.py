"""Server settings: defaults, BEACONLOC_* environment, config file, flags — in that order."""

import os
from pathlib import Path

import pytest
from pydantic import ValidationError

from server.core.laser_model import LikelihoodFieldConfig
from server.settings import Settings, service_config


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


def test_the_laser_model_is_read_from_the_environment_and_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "beaconloc.toml"
    cfg.write_text("laser_sigma_hit = 0.1\nlaser_max_beams = 90\nlaser_beam_skip = true\n")
    monkeypatch.setenv("BEACONLOC_CONFIG_FILE", str(cfg))
    monkeypatch.setenv("BEACONLOC_LASER_MAX_BEAMS", "30")  # the environment beats the file
    monkeypatch.setenv("BEACONLOC_LASER_MAX_RANGE", "12.5")
    monkeypatch.setenv("BEACONLOC_LASER_COMBINE", "amcl")
    laser = service_config(Settings.load()).laser
    assert laser == LikelihoodFieldConfig(
        sigma_hit=0.1, max_beams=30, beam_skip=True, laser_max_range=12.5, combine="amcl"
    )


def _clean(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(os.environ):
        if k.startswith("BEACONLOC_"):
            monkeypatch.delenv(k)


def test_the_laser_defaults_are_nav2s(monkeypatch: pytest.MonkeyPatch) -> None:
    _clean(monkeypatch)
    assert service_config(Settings.load()).laser == LikelihoodFieldConfig()
    s = Settings.load()
    assert (s.laser_z_hit, s.laser_z_rand, s.laser_sigma_hit, s.laser_max_beams) == (
        0.5,
        0.5,
        0.2,
        60,
    )
    assert s.laser_max_range is None and s.laser_min_range is None and not s.laser_beam_skip


BAD_LASER = [
    ({"BEACONLOC_LASER_Z_HIT": "0", "BEACONLOC_LASER_Z_RAND": "0"}, "LASER_Z_RAND", "not both 0"),
    ({"BEACONLOC_LASER_Z_HIT": "-0.1"}, "LASER_Z_HIT", ">= 0"),
    ({"BEACONLOC_LASER_Z_RAND": "-1"}, "LASER_Z_RAND", ">= 0"),
    ({"BEACONLOC_LASER_Z_HIT": "2"}, "laser_z_hit", "less than or equal to 1"),
    ({"BEACONLOC_LASER_Z_RAND": "nan"}, "laser_z_rand", "finite"),
    ({"BEACONLOC_LASER_SIGMA_HIT": "0"}, "laser_sigma_hit", "greater than or equal"),
    ({"BEACONLOC_LASER_SIGMA_HIT": "1e308"}, "laser_sigma_hit", "less than or equal to 10"),
    ({"BEACONLOC_LASER_SIGMA_HIT": "inf"}, "laser_sigma_hit", "finite"),
    ({"BEACONLOC_LASER_SIGMA_HIT": "nan"}, "laser_sigma_hit", "finite"),
    ({"BEACONLOC_LASER_MAX_BEAMS": "0"}, "laser_max_beams", "greater than or equal to 1"),
    ({"BEACONLOC_LASER_MAX_BEAMS": str(10**9)}, "laser_max_beams", "less than or equal to 4096"),
    ({"BEACONLOC_LASER_MAX_BEAMS": "4097"}, "laser_max_beams", "less than or equal to 4096"),
    ({"BEACONLOC_LASER_MAX_BEAMS": "1.5"}, "laser_max_beams", "integer"),
    ({"BEACONLOC_LASER_MAX_RANGE": "inf"}, "laser_max_range", "finite"),
    ({"BEACONLOC_LASER_MAX_RANGE": "0"}, "laser_max_range", "greater than 0"),
    ({"BEACONLOC_LASER_MAX_RANGE": "1e9"}, "laser_max_range", "less than or equal to 1000"),
    ({"BEACONLOC_LASER_MIN_RANGE": "-1"}, "laser_min_range", "greater than or equal to 0"),
    ({"BEACONLOC_LASER_MIN_RANGE": "nan"}, "laser_min_range", "finite"),
    (
        {"BEACONLOC_LASER_MIN_RANGE": "5", "BEACONLOC_LASER_MAX_RANGE": "5"},
        "BEACONLOC_LASER_MAX_RANGE",
        "minimum range must be below the maximum",
    ),
    (
        {"BEACONLOC_LASER_MIN_RANGE": "8", "BEACONLOC_LASER_MAX_RANGE": "2"},
        "BEACONLOC_LASER_MIN_RANGE",
        "minimum range must be below the maximum",
    ),
    ({"BEACONLOC_LASER_COMBINE": "beam"}, "laser_combine", "'prob' or 'amcl'"),
    ({"BEACONLOC_LASER_BEAM_SKIP": "maybe"}, "laser_beam_skip", "boolean"),
    ({"BEACONLOC_LASER_BEAM_SKIP_DISTANCE": "0"}, "laser_beam_skip_distance", "greater than 0"),
    ({"BEACONLOC_LASER_BEAM_SKIP_DISTANCE": "1e308"}, "laser_beam_skip_distance", "less than"),
    ({"BEACONLOC_LASER_BEAM_SKIP_THRESHOLD": "1.5"}, "laser_beam_skip_threshold", "less than"),
    (
        {"BEACONLOC_LASER_BEAM_SKIP_ERROR_THRESHOLD": "-0.1"},
        "laser_beam_skip_error_threshold",
        "greater than",
    ),
]


@pytest.mark.parametrize(("variables", "named", "reason"), BAD_LASER)
def test_bad_laser_values_are_refused_naming_the_variable(
    monkeypatch: pytest.MonkeyPatch, variables: dict[str, str], named: str, reason: str
) -> None:
    _clean(monkeypatch)
    for k, v in variables.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(ValidationError) as err:
        Settings.load()
    text = str(err.value)
    assert named.lower() in text.lower() and reason in text, text
    assert err.value.error_count() == 1, text


def test_a_laser_error_does_not_show_the_other_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    _clean(monkeypatch)
    monkeypatch.setenv("BEACONLOC_API_TOKEN", "hunter2-long-token")
    monkeypatch.setenv("BEACONLOC_LASER_Z_HIT", "0")
    monkeypatch.setenv("BEACONLOC_LASER_Z_RAND", "0")
    with pytest.raises(ValidationError, match="BEACONLOC_LASER_Z_HIT") as err:
        Settings.load()
    assert "hunter2" not in str(err.value)
