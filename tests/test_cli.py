"""The ``beaconloc`` commands, end to end on small inputs."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from beaconloc.cli import main

REQUIRED_KEYS = {
    "mean_position_error_m",
    "median_position_error_m",
    "rmse_position_m",
    "final_position_error_m",
    "mean_heading_error_deg",
    "converged_step",
    "steps",
    "step_ms_mean",
    "wall_s",
    "coverage95",
    "coverage95_from_s",
    "overconfident_s",
    "overconfident_tracking_s",
}


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sc") / "run"
    assert (
        main(
            [
                "simulate",
                str(out),
                "--landmarks",
                "20",
                "--beacons",
                "3",
                "--seed",
                "1",
                "--steps",
                "150",
            ]
        )
        == 0
    )
    return out


def test_entry_point_lists_commands() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "beaconloc", "--help"], capture_output=True, text=True, check=True
    )
    for cmd in ("simulate", "evaluate", "reproduce", "bench"):
        assert cmd in out.stdout


def test_simulate_writes_the_scenario_files(scenario_dir: Path) -> None:
    names = {p.name for p in scenario_dir.iterdir()}
    assert {
        "scenario.json",
        "landmarks.csv",
        "odometry.csv",
        "observations.csv",
        "groundtruth.csv",
    } <= names
    assert "beacons.csv" in names


@pytest.mark.parametrize("strategy", ["none", "paper", "full"])
def test_evaluate_json_has_the_documented_keys(
    scenario_dir: Path, strategy: str, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(
        ["evaluate", str(scenario_dir), "--particles", "300", "--strategy", strategy, "--json"]
    )
    assert rc == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics.keys() >= REQUIRED_KEYS
    assert metrics["steps"] == 150 and metrics["strategy"] == strategy
    assert metrics["beacons_used"] is (strategy != "none")


def test_evaluate_reports_malformed_scenario_with_file_and_line(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = tmp_path / "broken"
    broken.mkdir()
    for p in scenario_dir.iterdir():
        (broken / p.name).write_bytes(p.read_bytes())
    lines = (broken / "observations.csv").read_text().splitlines()
    fields = lines[3].split(",")
    fields[2] = "far"
    lines[3] = ",".join(fields)
    (broken / "observations.csv").write_text("\n".join(lines) + "\n")
    assert main(["evaluate", str(broken)]) == 2
    err = capsys.readouterr().err
    assert "observations.csv line 4" in err and "'far'" in err


def test_evaluate_missing_directory_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", str(tmp_path / "nope")]) == 2
    assert "nope: not a directory" in capsys.readouterr().err


def test_reproduce_writes_table_json_and_figures(tmp_path: Path) -> None:
    out = tmp_path / "results"
    rc = main(
        [
            "reproduce",
            "--seeds",
            "2",
            "--steps",
            "80",
            "--jobs",
            "1",
            "--cases",
            "t2-800-yes",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    table = (out / "table2.md").read_text()
    assert "0.4248 m" in table and "Fig. 13(b)" in table
    data = json.loads((out / "reproduce.json").read_text())
    assert len(data["runs"]) == 4  # 2 seeds × (paper, full)
    (row,) = data["summary"]
    assert row["paper"]["seeds"] == 2 and row["full"]["seeds"] == 2
    png = out / "fig13_landmarks20_particles800.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_pf_prints_a_row_per_size(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "pf", "--particles", "500", "1000", "--steps", "3"]) == 0
    out = capsys.readouterr().out
    assert "| 500 |" in out and "| 1,000 |" in out


def test_evaluate_on_a_map_built_by_ekf_slam(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    map_file = tmp_path / "built.json"
    assert main(["map", "build", str(scenario_dir), "-o", str(map_file), "--json"]) == 0
    capsys.readouterr()
    rc = main(
        ["evaluate", str(scenario_dir), "--particles", "300", "--map", str(map_file), "--json"]
    )
    assert rc == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["map_file"] == str(map_file) and metrics["mean_position_error_m"] < 0.5
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": "beaconloc.map/1", "id": "x", "landmarks": [{"id": 1}]}')
    assert main(["evaluate", str(scenario_dir), "--map", str(broken)]) == 2
    assert "broken.json" in capsys.readouterr().err


def test_help_loads_no_subcommand_module_and_version_is_printed() -> None:
    code = (
        "import sys\n"
        "from beaconloc.cli import main\n"
        "try:\n"
        "    main(['--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = [m for m in ('zenoh', 'cv2', 'viser', 'numpy', 'fastapi') if m in sys.modules]\n"
        "print('LOADED', ','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().endswith("LOADED"), out.stdout
    version = subprocess.run(
        [sys.executable, "-m", "beaconloc", "--version"], capture_output=True, text=True, check=True
    )
    assert version.stdout.startswith("beaconloc ")


def test_evaluate_help_loads_no_estimation_code() -> None:
    code = (
        "import sys\n"
        "from beaconloc.cli import main\n"
        "try:\n"
        "    main(['evaluate', '--help'])\n"
        "except SystemExit:\n"
        "    pass\n"
        "heavy = [m for m in ('numpy', 'server.core', 'cv2') if m in sys.modules]\n"
        "print('LOADED', ','.join(heavy))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "--start-sigma" in out.stdout and out.stdout.strip().endswith("LOADED"), out.stdout


def test_the_light_defaults_are_the_filters() -> None:
    import math

    from beaconloc import defaults
    from server.core.localizer import STRATEGIES

    assert defaults.STRATEGY_NAMES == STRATEGIES
    assert defaults.DEFAULT_START_SIGMA_THETA_RAD == float(np.deg2rad(5.0)) == math.radians(5)


def test_only_the_chosen_command_is_wired() -> None:
    from beaconloc.cli import build_parser

    args = build_parser(["bench", "pf", "--steps", "3"]).parse_args(["bench", "pf", "--steps", "3"])
    assert args.steps == 3 and callable(args._run)
    # a command that was not chosen is listed but not wired: it has no run function
    other = build_parser(["simulate"]).parse_args(["evaluate"])
    assert not hasattr(other, "_run")
