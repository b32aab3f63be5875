"""``beaconloc bench real``: jumps counted as documented, and the table on a dataset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from beaconloc.bench.real import jumps, robots_in
from beaconloc.cli import main
from tests.support import MRCLAM_DIR as REAL
from tests.support import needs_mrclam
from tests.test_mrclam import make_dataset


def test_jumps_and_bad_jumps() -> None:
    mean = np.zeros((60, 3))
    mean[20:, 0] = 2.0  # a 2 m jump at step 20 ...
    mean[40:, 0] = 4.5  # ... and another at step 40
    errors = np.full(60, 0.1)
    errors[30:] = 0.5  # the second jump starts from an error of 0.5 m: not "bad"
    read = np.zeros(60, dtype=bool)
    read[15] = True  # a reading 0.5 s before the first jump
    assert jumps(mean, errors, read, dt=0.1) == (2, 1)
    read[:] = False  # nothing read in the last second: not "bad" either
    assert jumps(mean, errors, read, dt=0.1) == (2, 0)


def test_bench_real_on_a_synthetic_dataset(tmp_path: Path) -> None:
    dataset = make_dataset(tmp_path / "MRCLAM_Test")
    assert robots_in(dataset) == [1]
    out = tmp_path / "out"
    args = ["bench", "real", str(dataset), "--seeds", "1", "--particles", "50", "--out", str(out)]
    assert main(args) == 0
    table = (out / "real.md").read_text()
    for label in ("full, uniform start", "full, true start", "none, uniform start", "ekf"):
        assert label in table
    assert "coverage95, mean (worst robot)" in table
    data = json.loads((out / "real.json").read_text())
    assert set(data) == {"1", "summary"} and len(data["1"]["full, uniform start"]) == 1
    for runs in data["1"].values():
        assert 0.0 <= runs[0]["coverage95"] <= 1.0 and runs[0]["overconfident_s"] >= 0.0
    summary = data["summary"]
    assert set(summary) == set(data["1"])
    ekf = summary["ekf, true start"]
    assert ekf["robots"] == 1 and ekf["coverage95"] == ekf["coverage95_min"]
    assert ekf["coverage95"] == data["1"]["ekf, true start"][0]["coverage95"]
    none = summary["none, uniform start"]
    assert none["overconfident_s_max"] == data["1"]["none, uniform start"][0]["overconfident_s"]
    assert none["overconfident_runs"] == int(none["overconfident_s_max"] > 1.0)
    assert (out / "robot1.png").stat().st_size > 1000
    assert main(["bench", "real", str(tmp_path / "absent")]) == 2
    assert main(["bench", "real", str(out)]) == 2  # no RobotN_Odometry.dat there
    # a preset's tunable changed from the command line, and said so in the results
    assert main([*args, "--set", "beacon_evidence=off", "--no-plots"]) == 0
    assert "--set beacon_evidence=off" in (out / "real.md").read_text()
    assert json.loads((out / "real.json").read_text())["overrides"] == ["beacon_evidence=off"]
    assert main([*args, "--set", "nonsense=1"]) == 2


@needs_mrclam
def test_bench_real_on_dataset_6_robot_1(tmp_path: Path) -> None:
    out = tmp_path / "out"
    args = ["bench", "real", str(REAL), "--robot", "1", "--seeds", "1", "--particles", "300"]
    assert main([*args, "--no-plots", "--out", str(out)]) == 0
    rows = json.loads((out / "real.json").read_text())["1"]
    ekf = rows["ekf, true start"][0]
    assert 0.05 < ekf["mean"] < 0.4  # the EKF tracks the real robot (0.16 m measured)
    assert rows["full, true start"][0]["mean"] < 0.5


def test_converged_at_needs_the_error_held_for_ten_seconds() -> None:
    from beaconloc.bench.real import converged_at, excursions

    t = np.arange(40) * 1.0
    errors = np.full(40, 2.0)
    errors[5:12] = 0.1  # 7 s under 0.3 m: not held long enough
    errors[20:] = 0.1  # from 20 s to the end (19 s): converged at step 20
    assert converged_at(errors, t) == 20
    errors[30] = 1.5  # one excursion past 1 m after converging (then the hold is 10 s)
    assert converged_at(errors, t) == 20 and excursions(errors, 20) == 1
    assert converged_at(np.full(40, 0.5), t) is None


def test_bench_real_on_an_imported_laser_log(tmp_path: Path) -> None:
    from tests.test_carmen import CORRECTED, write

    log = write(tmp_path, "intel.log", CORRECTED)
    scenario = tmp_path / "intel"
    assert main(["import", "carmen", str(log), str(scenario)]) == 0
    out = tmp_path / "out"
    args = ["bench", "real", str(scenario), "--seeds", "1", "--particles", "50", "--out", str(out)]
    assert main(args) == 0
    data = json.loads((out / "real.json").read_text())
    assert set(data["1"]) == {"full, uniform start", "full, true start", "none, uniform start"}
    assert "converged_s" in data["1"]["full, true start"][0]
    assert (out / "robot1.png").is_file()
