"""``--set FIELD=VALUE`` (:mod:`beaconloc.overrides`): what a setting changes, what it
refuses and how it says so, and that ``evaluate`` runs with it and records it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from beaconloc.cli import main
from beaconloc.overrides import MAX_OVERRIDES, OverrideError, apply_overrides
from server.core.beacon_evidence import BeaconEvidenceConfig
from server.core.localizer import config_for_strategy
from server.core.unseen import UnseenConfig

FULL = config_for_strategy("full", 500)


def test_a_part_is_turned_on_off_and_set_field_by_field() -> None:
    cfg = apply_overrides(FULL, ["unseen=on", "beacon_evidence=off"])
    assert cfg.unseen == UnseenConfig() and cfg.beacon_evidence is None
    cfg = apply_overrides(FULL, ["unseen.detection_prob=0.3", "beacon_evidence.threshold=8"])
    assert cfg.unseen == UnseenConfig(detection_prob=0.3)
    assert cfg.beacon_evidence == BeaconEvidenceConfig(threshold=8.0)
    assert apply_overrides(FULL, ["unseen=on"]).unseen is not FULL.unseen  # (it was off)
    assert apply_overrides(FULL, ["agreement=on"]).agreement is FULL.agreement  # (kept)


def test_numbers_booleans_tuples_and_none() -> None:
    cfg = apply_overrides(
        FULL, ["odometry_inflation=2", "joint_gate=false", "reset_blur=0.2,0.05", "n_particles=7"]
    )
    assert cfg.odometry_inflation == 2.0 and isinstance(cfg.odometry_inflation, float)
    assert cfg.joint_gate is False and cfg.reset_blur == (0.2, 0.05) and cfg.n_particles == 7
    assert apply_overrides(FULL, ["reset_blur=none"]).reset_blur is None
    assert apply_overrides(FULL, []) == FULL


@pytest.mark.parametrize(
    ("setting", "says"),
    [
        ("nonsense=1", "LocalizerConfig has no field 'nonsense'"),
        ("unseen.nope=1", "UnseenConfig has no field 'nope'"),
        ("joint_gate=3", "'joint_gate' is true or false"),
        ("unseen=0.5", "'unseen' takes on, off or a field"),
        ("odometry_inflation=nan", "not a finite number"),
        ("odometry_inflation=__import__('os')", "is not a number"),
        ("beacon_evidence.inject_fraction=2", "inject_fraction must be in (0, 1]"),
        ("joint_gate", "expected FIELD=VALUE"),
        ("a-b=1", "is not a field name"),
        ("odometry_inflation.x=1", "'odometry_inflation' has no fields to set"),
    ],
)
def test_a_bad_setting_is_refused_by_name(setting: str, says: str) -> None:
    with pytest.raises(OverrideError) as err:
        apply_overrides(FULL, [setting])
    assert says in str(err.value) and "--set" in str(err.value)


def test_too_many_settings_are_refused() -> None:
    with pytest.raises(OverrideError, match="at most"):
        apply_overrides(FULL, ["joint_gate=true"] * (MAX_OVERRIDES + 1))


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sc") / "run"
    args = ["simulate", str(out), "--landmarks", "20", "--beacons", "2", "--seed", "3"]
    assert main([*args, "--steps", "120"]) == 0
    return out


def test_evaluate_runs_with_the_settings_and_records_them(
    scenario_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["evaluate", str(scenario_dir), "--particles", "300", "--json"]
    assert main([*base, "--set", "unseen=on", "--set", "beacon_evidence=off"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["overrides"] == ["unseen=on", "beacon_evidence=off"]
    assert main(base) == 0
    assert json.loads(capsys.readouterr().out)["overrides"] == []


def test_evaluate_refuses_a_bad_setting_before_it_runs(
    scenario_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", str(scenario_dir), "--set", "nonsense=1"]) == 2
    assert "has no field 'nonsense'" in capsys.readouterr().err
    assert main(["evaluate", str(scenario_dir), "--strategy", "ekf", "--set", "unseen=on"]) == 2
    assert "not the ekf" in capsys.readouterr().err
