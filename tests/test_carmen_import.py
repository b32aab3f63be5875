"""``beaconloc import carmen``: hand-made logs of both kinds become scenarios with scans that
read back (corrected: ground truth and a grid from the corrected poses; raw: odometry, no
truth), ``evaluate`` runs on one, and the scenario format's scans and laser block."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from beaconloc.cli import main
from beaconloc.commands.carmen_import import increments
from beaconloc.evaluate import StartPose, evaluate, prepare
from server.protocol.carmen import read_carmen
from server.protocol.scenario import ScenarioError, read_scenario, write_scenario
from tests.support import INTEL_LOG, needs_intel
from tests.test_carmen import CORRECTED, RAW, write


def _import(tmp_path: Path, name: str, text: str) -> tuple[Path, Path]:
    log = write(tmp_path, name, text)
    out = tmp_path / "scenario"
    assert main(["import", "carmen", str(log), str(out)]) == 0
    return log, out


def test_a_corrected_log_gives_truth_odometry_scans_and_a_grid(tmp_path: Path) -> None:
    path, out = _import(tmp_path, "intel.log", CORRECTED)
    log = read_carmen(path)
    sc = read_scenario(out)
    assert sc.n_steps == 3 and sc.meta["kind"] == "corrected"
    assert sc.groundtruth is not None and log.reference is not None
    np.testing.assert_allclose(sc.groundtruth.poses[:, :2], log.reference[:, :2])
    np.testing.assert_allclose(sc.groundtruth.t, log.times - log.times[0])
    np.testing.assert_allclose(sc.odometry, increments(log.odometry), atol=1e-12)
    # the rebuilt raw odometry: C0 ⊕ (1, 0, 0) between scans 0 and 1, then a quarter turn
    np.testing.assert_allclose(sc.odometry[1], [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sc.odometry[2], [0.0, 0.0, math.pi / 2], atol=1e-12)
    assert sc.laser is not None and sc.scans is not None
    assert sc.laser.n_beams == 4 and sc.laser.sensor_pose == log.sensor_pose
    np.testing.assert_array_equal(sc.scans.step, [0, 1, 2])
    np.testing.assert_array_equal(sc.scans.ranges, log.ranges)
    assert sc.grid is not None and (sc.grid.cells == 100).any()  # (3 scans: walls only)
    assert json.loads((out / "scenario.json").read_text())["grid"] == "map.yaml"
    xmin, ymin, xmax, ymax = sc.room
    assert xmin < 1.0 < xmax and ymin < 1.0 < ymax


def test_a_raw_log_gives_odometry_scans_and_no_truth(tmp_path: Path) -> None:
    path, out = _import(tmp_path, "run.clf", RAW)
    log = read_carmen(path)
    sc = read_scenario(out)
    assert sc.meta["kind"] == "raw" and sc.groundtruth is None and sc.grid is None
    np.testing.assert_allclose(sc.odometry, increments(log.odometry), atol=1e-12)
    assert sc.scans is not None
    np.testing.assert_array_equal(sc.scans.ranges, log.ranges)
    assert main(["evaluate", str(out)]) == 2  # nothing to score against


def test_evaluate_runs_on_an_imported_log(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    _, out = _import(tmp_path, "intel.log", CORRECTED)
    prepared = prepare(read_scenario(out))
    assert prepared.grid is not None and all(s is not None for s in prepared.scans)
    assert prepared.scenario.groundtruth is not None
    start = StartPose.of(prepared.scenario.groundtruth.poses[0])
    metrics, trace = evaluate(prepared, strategy="full", n_particles=200, seed=0, start=start)
    assert np.isfinite(trace.mean).all()
    assert metrics["mean_position_error_m"] < 1.0
    capsys.readouterr()
    assert main(["evaluate", str(out), "--particles", "100", "--start-truth", "--json"]) == 0
    assert "mean_position_error_m" in capsys.readouterr().out


def test_scans_round_trip_and_malformed_ones_name_the_line(tmp_path: Path) -> None:
    _, out = _import(tmp_path, "intel.log", CORRECTED)
    sc = read_scenario(out)
    assert sc.scans is not None
    ranges = sc.scans.ranges.copy()
    ranges[0, 1] = np.inf
    again = tmp_path / "again"
    write_scenario(again, replace(sc, scans=replace(sc.scans, ranges=ranges)))
    back = read_scenario(again)
    assert back.scans is not None and back.laser == sc.laser
    np.testing.assert_array_equal(back.scans.ranges, ranges)
    lines = (again / "scans.csv").read_text().splitlines()
    (again / "scans.csv").write_text("\n".join([*lines[:2], "1,1 2 3", *lines[3:]]) + "\n")
    with pytest.raises(ScenarioError, match=r"scans.csv line 3: .*3 ranges"):
        read_scenario(again)
    (again / "scans.csv").write_text("\n".join([*lines[:2], "1,1 nan 3 4", *lines[3:]]) + "\n")
    with pytest.raises(ScenarioError, match=r"scans.csv line 3"):
        read_scenario(again)
    (again / "scans.csv").write_text("\n".join([*lines, lines[1]]) + "\n")
    with pytest.raises(ScenarioError, match=r"second scan"):
        read_scenario(again)
    write_scenario(again, replace(sc, laser=None, scans=None, grid=None))
    assert not (again / "scans.csv").exists()
    assert read_scenario(again).scans is None


@needs_intel
def test_the_intel_log_is_tracked_within_the_issues_targets(tmp_path: Path) -> None:
    """From the known start, 2000 particles, 60 beams (the defaults): mean ≤ 0.10 m, p95 ≤
    0.25 m, never past 1 m (the map is built from the same log's corrected poses)."""
    out = tmp_path / "intel"
    assert main(["import", "carmen", str(INTEL_LOG), str(out)]) == 0
    prepared = prepare(read_scenario(out))
    gt = prepared.scenario.groundtruth
    assert gt is not None
    metrics, _ = evaluate(
        prepared, strategy="full", n_particles=2000, seed=0, start=StartPose.of(gt.poses[0])
    )
    assert metrics["mean_position_error_m"] <= 0.10
    assert metrics["p95_position_error_m"] <= 0.25
    assert metrics["max_position_error_m"] < 1.0
