"""``beaconloc map build`` end to end on small simulated scenarios, its scoring, ``bench ekf``."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from beaconloc.bench import ekf as bench_ekf
from beaconloc.cli import main
from beaconloc.commands.map_build import (
    MAP_BUILD_CONFIG,
    add_map_arguments,
    association_error_rate,
    build_config,
    build_map,
    match_landmarks,
    rigid_align,
    run,
    score,
)
from server.core.ekf_slam import BY_GATE, NEW, REJECTED
from server.protocol.mapfile import read_map_file
from server.protocol.mrclam import read_mrclam
from server.protocol.scenario import read_scenario
from tests.support import MRCLAM_DIR, needs_mrclam

REQUIRED_KEYS = {
    "landmark_rmse_m",
    "landmarks_mapped",
    "landmarks_true",
    "path_mean_error_m",
    "path_rmse_m",
    "nees_in_band_fraction",
    "association_error_rate",
    "step_ms_mean",
    "wall_s",
}


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sc") / "run"
    args = ["simulate", str(out), "--landmarks", "40", "--beacons", "0", "--seed", "3"]
    assert main([*args, "--steps", "400"]) == 0
    return out


def map_cli(argv: list[str]) -> int:
    """``beaconloc map ...`` as beaconloc/cli.py wires it (a ``map`` parser, then ``run``)."""
    parser = argparse.ArgumentParser(prog="beaconloc map")
    add_map_arguments(parser)
    return run(parser.parse_args(argv))


def test_map_build_json_end_to_end(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "lab.map.json"
    png = tmp_path / "fig.png"
    assert map_cli(["build", str(scenario_dir), "-o", str(out), "--json", "--png", str(png)]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert set(metrics) >= REQUIRED_KEYS
    assert metrics["landmarks_true"] == 40
    assert 0 < metrics["landmarks_mapped"] <= metrics["landmarks_observed"] <= 40
    # Seed 3 draws a map rotation of 2.2 σ at step 0 (the anchor): the absolute error is
    # mostly that rotation, the aligned one is the map's shape.
    assert metrics["landmark_rmse_m"] < 0.15
    assert metrics["landmark_rmse_aligned_m"] < 0.03
    assert metrics["path_mean_error_m"] < 0.15
    assert metrics["nees_in_band_fraction"] > 0.7
    assert metrics["association_error_rate"] == 0.0
    assert 0.7 < metrics["nis_mean_per_dof"] < 1.3
    m = read_map_file(out)
    assert m.id == "lab" and m.source == str(scenario_dir) and m.room == (0.0, 0.0, 16.0, 12.0)
    assert len(m.landmarks) == metrics["landmarks_mapped"]
    assert all(lm.cov is not None and lm.observations >= 3 for lm in m.landmarks)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_map_build_with_withheld_ids(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.json"
    argv = ["build", str(scenario_dir), "-o", str(out), "--unknown-ids", "--map-id", "blind"]
    assert map_cli([*argv, "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["unknown_ids"] is True
    assert metrics["association_error_rate"] < 0.01
    assert metrics["association"]["by_id"] == 0 and metrics["association"]["by_gate"] > 0
    assert metrics["landmark_rmse_aligned_m"] < 0.03
    assert abs(metrics["landmarks_mapped"] - metrics["landmarks_observed"]) <= 2
    assert read_map_file(out).id == "blind"


def test_map_build_text_output_and_start_pose(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.json"
    assert map_cli(["build", str(scenario_dir), "-o", str(out), "--start-pose=-2.5,2.5,0"]) == 0
    assert "landmark_rmse_m" in capsys.readouterr().out
    assert map_cli(["build", str(scenario_dir), "-o", str(out), "--start-pose", "2.5,2.5,0"]) == 0
    text = capsys.readouterr().out
    assert "landmark_rmse_m" in text and "nees_in_band_fraction" in text
    assert "FEJ iterated EKF" in text
    assert map_cli(["build", str(scenario_dir), "-o", str(out), "--textbook-ekf", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["filter"] == "textbook EKF"


def test_map_build_without_ground_truth(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bare = tmp_path / "bare"
    shutil.copytree(scenario_dir, bare)
    (bare / "groundtruth.csv").unlink()
    out = tmp_path / "m.json"
    assert map_cli(["build", str(bare), "-o", str(out), "--json", "--start-pose", "2.5,2.5,0"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["path_mean_error_m"] is None and metrics["nees_in_band_fraction"] is None
    assert metrics["landmarks_mapped"] > 0 and out.is_file()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--start-pose", "1,2"], "--start-pose needs x,y,theta"),
        (["--start-pose", "1,2,x"], "--start-pose needs x,y,theta"),
        (["--map-id", "a b"], "--map-id 'a b' must be"),
    ],
)
def test_map_build_bad_options(
    scenario_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    assert map_cli(["build", str(scenario_dir), "-o", str(tmp_path / "m.json"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()


def test_map_build_bad_paths(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert map_cli(["build", str(tmp_path / "none"), "-o", str(tmp_path / "m.json")]) == 2
    assert "not a directory" in capsys.readouterr().err
    assert map_cli(["build", str(tmp_path), "-o", str(tmp_path / "no" / "m.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert map_cli(["build", str(tmp_path), "-o", str(tmp_path / "m.json")]) == 2
    assert "scenario.json: required file is missing" in capsys.readouterr().err


def test_association_error_rate_uses_each_landmarks_majority() -> None:
    true_ids = np.array([5, 5, 5, 6, 6, 5, 9])
    landmark_ids = np.array([0, 0, 0, 0, 1, 1, -1])  # landmark 0 is mostly 5, landmark 1 a tie
    kinds = np.array([NEW, BY_GATE, BY_GATE, BY_GATE, NEW, BY_GATE, REJECTED], dtype=np.int8)
    # matched: (5→0 ok), (5→0 ok), (6→0 wrong), (5→1: majority of {6, 5} is 6, wrong)
    assert association_error_rate(true_ids, landmark_ids, kinds) == pytest.approx(0.5)
    assert association_error_rate(true_ids[:1], landmark_ids[:1], kinds[:1]) is None


def test_landmark_matching_and_rigid_alignment() -> None:
    true_xy = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    est, tru = match_landmarks(
        np.array([2, 0]), true_xy[[2, 0]] + 0.01, np.array([0, 1, 2]), true_xy, by_id=True
    )
    assert np.array_equal(tru, true_xy[[2, 0]]) and np.allclose(est, tru + 0.01)
    est, tru = match_landmarks(
        np.array([9, 9]), true_xy[[1, 2]] + 0.2, np.array([0, 1, 2]), true_xy, by_id=False
    )
    assert np.array_equal(tru, true_xy[[1, 2]]) and est.shape == (2, 2)
    c, s = np.cos(0.1), np.sin(0.1)
    moved = true_xy @ np.array([[c, -s], [s, c]]).T + [1.0, -2.0]
    assert np.allclose(rigid_align(moved, true_xy), true_xy)


def test_bench_ekf_runs(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(bench_ekf, "pin_one_core", lambda: "not pinned")  # keep pytest free
    t_predict, t_update = bench_ekf.time_ekf(30, 4)
    assert t_predict.shape == t_update.shape == (4,) and (t_update > 0).all()
    parser = argparse.ArgumentParser()
    bench_ekf.add_arguments(parser)
    assert bench_ekf.run(parser.parse_args(["--landmarks", "10", "20", "--steps", "2"])) == 0
    table = capsys.readouterr().out
    assert "| 20 | 43 |" in table
    assert bench_ekf.run(parser.parse_args(["--landmarks", "0"])) == 2


def test_the_cli_entries_for_the_lead_wire_up(
    scenario_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The exact ``beaconloc/cli.py`` entries this module documents: ``map build`` and
    ``bench ekf`` (set here, so the test holds before and after they are added)."""
    from beaconloc import cli

    monkeypatch.setitem(
        cli.COMMANDS,
        "map",
        ("beaconloc.commands.map_build", "add_map_arguments", "run", "landmark maps (EKF-SLAM)"),
    )
    monkeypatch.setitem(
        cli.BENCH,
        "ekf",
        ("beaconloc.bench.ekf", "add_arguments", "run", "EKF-SLAM time vs landmarks"),
    )
    monkeypatch.setattr(bench_ekf, "pin_one_core", lambda: "not pinned")
    out = tmp_path / "m.json"
    assert cli.main(["map", "build", str(scenario_dir), "-o", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["landmarks_mapped"] > 0
    assert cli.main(["bench", "ekf", "--landmarks", "10", "--steps", "1"]) == 0
    assert "| 10 | 23 |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["map"])  # the subcommand is required


def test_map_build_options_choose_the_filter() -> None:
    assert MAP_BUILD_CONFIG.robust_d2 is not None and MAP_BUILD_CONFIG.id_gate is not None
    assert build_config() == MAP_BUILD_CONFIG
    plain = build_config(gaussian=True)
    assert plain.robust_d2 is None and plain.id_gate is None and plain.first_estimates
    textbook = build_config(textbook=True)
    assert not textbook.first_estimates and textbook.iterations == 1
    assert textbook.robust_d2 is None  # the comparison baseline stays the plain EKF
    clustered = build_config(clustered=True)
    assert clustered.exclusive_birth and clustered.ambiguity_margin is not None


def test_robust_default_survives_wrong_id_outliers(tmp_path: Path) -> None:
    """Outlier readings keep their landmark's id (server.sim: a reading replaced by
    clutter): the plain Gaussian filter trusts them and diverges, the default does not."""
    out = tmp_path / "outliers"
    args = ["simulate", str(out), "--seed", "2", "--outlier-rate", "0.05", "--steps", "1500"]
    assert main(args) == 0
    scenario = read_scenario(out)
    rmse = {}
    for name, config in (("default", None), ("gaussian", build_config(gaussian=True))):
        ekf, trace = build_map(scenario, config=config)
        rmse[name] = score(scenario, ekf, trace, unknown_ids=False)["landmark_rmse_m"]
    assert rmse["default"] < 0.15
    assert rmse["gaussian"] > 2 * rmse["default"]


# --------------------------------------------------------------------------- the real data


REAL = MRCLAM_DIR


@needs_mrclam
@pytest.mark.slow
@pytest.mark.parametrize("robot", [1, 2])
@pytest.mark.parametrize("estimate_noise", [False, True])
def test_real_robots_known_ids_map_does_not_diverge(robot: int, estimate_noise: bool) -> None:
    """Dataset 6, known ids, anchored at the step-0 ground truth (measured: anchored RMSE
    0.15-0.45 m, of which a 4-5 degree rotation of the whole map on the nominal-noise runs;
    after rigid alignment 0.06-0.08 m). Every landmark is mapped, the shape is right, the
    path never leaves by metres."""
    scenario, _ = read_mrclam(REAL, robot, estimate_noise=estimate_noise)
    ekf, trace = build_map(scenario)
    m = score(scenario, ekf, trace, unknown_ids=False)
    assert m["landmarks_mapped"] == 15
    assert m["landmark_rmse_aligned_m"] <= 0.09
    assert m["landmark_rmse_m"] <= (0.16 if estimate_noise else 0.5)
    assert m["path_max_error_m"] < 1.6 and m["heading_mean_error_deg"] < 10.0


@needs_mrclam
@pytest.mark.slow
@pytest.mark.parametrize("robot", [1, 2])
def test_real_robots_unknown_ids_association_errors_stay_bounded(robot: int) -> None:
    """With ids withheld, MRCLAM's landmarks (clusters 0.18-0.28 m apart) defeat JCBB: plain
    and ``--clustered`` both get 35-42 % of matched readings wrong with the importer's
    range sigma that grows with range (measured 0.42 / 0.37 on robot 1, 0.37 / 0.38 on
    robot 2; with a fixed 0.10 m sigma ``--clustered`` cut 0.45 / 0.35 to 0.30 / 0.25).
    A guard against getting worse; the issue's 10 % is the xfail below."""
    scenario, _ = read_mrclam(REAL, robot)
    for clustered in (False, True):
        ekf, trace = build_map(scenario, unknown_ids=True, config=build_config(clustered=clustered))
        rate = score(scenario, ekf, trace, unknown_ids=True)["association_error_rate"]
        assert rate < 0.45, (clustered, rate)


@needs_mrclam
@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="open (issue 13): single-reading frames of a cluster cannot be told apart while "
    "the heading sigma is 2-6 deg; needs deferred association (multiple hypotheses or a "
    "smoother that re-associates)",
)
def test_real_robot_unknown_ids_associate_within_ten_percent() -> None:
    scenario, _ = read_mrclam(REAL, 2)
    ekf, trace = build_map(scenario, unknown_ids=True, config=build_config(clustered=True))
    assert score(scenario, ekf, trace, unknown_ids=True)["association_error_rate"] <= 0.10
