"""``beaconloc evaluate`` options for real data: a known start and scaled odometry sigmas."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from beaconloc.baseline import evaluate_ekf
from beaconloc.cli import main
from beaconloc.evaluate import StartPose, base_config, evaluate, prepare, scaled_config
from server.core.localizer import config_for_strategy
from server.protocol.scenario import read_scenario


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sc") / "run"
    args = ["simulate", str(out), "--landmarks", "20", "--beacons", "0", "--seed", "3"]
    assert main([*args, "--steps", "120"]) == 0
    return out


def _json(capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    out: dict[str, object] = json.loads(capsys.readouterr().out)
    return out


def test_start_truth_starts_at_the_true_pose(scenario_dir: Path) -> None:
    prepared = prepare(read_scenario(scenario_dir))
    gt = prepared.scenario.groundtruth
    assert gt is not None
    start = StartPose.of(gt.poses[0], 0.05, math.radians(2.0))
    _, known = evaluate(prepared, strategy="none", n_particles=300, seed=0, start=start)
    _, uniform = evaluate(prepared, strategy="none", n_particles=300, seed=0)
    err_known = np.hypot(*(known.mean[0, :2] - gt.poses[0, :2]))
    err_uniform = np.hypot(*(uniform.mean[0, :2] - gt.poses[0, :2]))
    assert err_known < 0.05 < 0.5 < err_uniform


@pytest.mark.parametrize("strategy", ["none", "paper"])
def test_start_pose_seeds_the_cloud_where_it_is_told(scenario_dir: Path, strategy: str) -> None:
    """A start far from the truth with a tight spread: step 0's estimate sits at it."""
    prepared = prepare(read_scenario(scenario_dir))
    gt = prepared.scenario.groundtruth
    assert gt is not None
    wrong = gt.poses[0] + np.array([1.5, -1.0, 0.0])
    start = StartPose.of(wrong, 0.01, math.radians(0.5))
    _, trace = evaluate(prepared, strategy=strategy, n_particles=200, seed=1, start=start)
    assert np.hypot(*(trace.mean[0, :2] - wrong[:2])) < 0.05


def test_full_keeps_a_true_start_and_replaces_a_contradicted_one(scenario_dir: Path) -> None:
    """full's recovery still runs on a known start: a true one needs no injection, a wrong
    one that 20 landmarks contradict is replaced at step 0 (what the uniform start does)."""
    prepared = prepare(read_scenario(scenario_dir))
    gt = prepared.scenario.groundtruth
    assert gt is not None
    truth = StartPose.of(gt.poses[0], 0.05, math.radians(2.0))
    wrong = StartPose.of(gt.poses[0] + np.array([1.5, -1.0, 0.0]), 0.01, math.radians(0.5))
    m, kept = evaluate(prepared, strategy="full", n_particles=200, seed=1, start=truth)
    _, replaced = evaluate(prepared, strategy="full", n_particles=200, seed=1, start=wrong)
    _, uniform = evaluate(prepared, strategy="full", n_particles=200, seed=1)
    assert m["start"] == "pose"
    assert kept.injected is not None and replaced.injected is not None
    assert uniform.injected is not None
    assert kept.injected[0] == 0 and kept.health[0] == "tracking"
    assert replaced.injected[0] > 0 and uniform.injected[0] > 0


def test_start_pose_draws_the_declared_spread() -> None:
    start = StartPose.of([1.0, 2.0, math.pi - 0.01], 0.1, math.radians(5.0))
    poses = start.sample(20000, np.random.default_rng(0))
    assert np.std(poses[:, 0]) == pytest.approx(0.1, rel=0.03)
    assert np.std(poses[:, 1]) == pytest.approx(0.1, rel=0.03)
    assert (np.abs(poses[:, 2]) <= math.pi).all()  # wrapped across pi
    dtheta = np.angle(np.exp(1j * (poses[:, 2] - start.pose[2])))
    assert np.std(dtheta) == pytest.approx(math.radians(5.0), rel=0.03)
    for bad in ([1.0, 2.0], [1.0, math.nan, 0.0]):
        with pytest.raises(ValueError, match="3 finite numbers"):
            StartPose.of(bad)
    with pytest.raises(ValueError, match="sigma_xy must be finite and positive"):
        StartPose.of([0, 0, 0], 0.0)


def test_odometry_sigma_scale_widens_the_motion_model(scenario_dir: Path) -> None:
    sc = read_scenario(scenario_dir)
    base = base_config(sc)
    scaled = scaled_config(base, odometry_sigma_scale=3.0)
    assert scaled.odometry.sigma_xy == pytest.approx(3 * base.odometry.sigma_xy)
    assert scaled.odometry.sigma_theta == pytest.approx(3 * base.odometry.sigma_theta)
    assert scaled.sensor == base.sensor
    assert config_for_strategy("none", 10, base=scaled).odometry == scaled.odometry
    prepared = prepare(sc)
    gt = sc.groundtruth
    assert gt is not None
    start = StartPose.of(gt.poses[0])
    m1, t1 = evaluate(prepared, strategy="none", n_particles=300, seed=0, start=start)
    m3, t3 = evaluate(
        prepared, strategy="none", n_particles=300, seed=0, start=start, odometry_sigma_scale=3.0
    )
    assert m1["odometry_sigma_scale"] == 1.0 and m3["odometry_sigma_scale"] == 3.0
    assert t3.position_std.mean() > 1.2 * t1.position_std.mean()
    with pytest.raises(ValueError, match="odometry_sigma_scale must be finite and positive"):
        evaluate(prepared, strategy="none", n_particles=10, seed=0, odometry_sigma_scale=0.0)


def test_ekf_takes_a_start_pose(scenario_dir: Path) -> None:
    prepared = prepare(read_scenario(scenario_dir))
    gt = prepared.scenario.groundtruth
    assert gt is not None
    wrong = gt.poses[0] + np.array([0.8, 0.0, 0.0])
    metrics, trace = evaluate_ekf(prepared, start_pose=wrong, start_cov=np.diag([1e-6] * 3))
    assert metrics["start"] == "pose"
    assert np.hypot(*(trace.mean[0, :2] - wrong[:2])) < 0.05
    default, trace0 = evaluate_ekf(prepared)
    assert default["start"] == "truth"
    assert np.hypot(*(trace0.mean[0, :2] - gt.poses[0, :2])) < 0.05
    scaled, _ = evaluate_ekf(prepared, odometry_sigma_scale=2.0)
    assert scaled["odometry_sigma_scale"] == 2.0 and scaled["nees"] != default["nees"]


@pytest.mark.parametrize("strategy", ["none", "ekf"])
def test_cli_start_options(
    scenario_dir: Path, strategy: str, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["evaluate", str(scenario_dir), "--particles", "200", "--strategy", strategy, "--json"]
    assert main([*base, "--start-truth", "--start-sigma", "0.05,2"]) == 0
    truth = _json(capsys)
    assert truth["start"] == "pose"
    gt = read_scenario(scenario_dir).groundtruth
    assert gt is not None
    x, y, th = gt.poses[0]
    assert main([*base, f"--start-pose={x},{y},{math.degrees(th)}", "--start-sigma=0.05,2"]) == 0
    same = _json(capsys)
    assert same["mean_position_error_m"] == pytest.approx(truth["mean_position_error_m"])
    assert (
        main([*base, f"--start-pose={x + 2.0},{y},{math.degrees(th)}", "--start-sigma=0.01,1"]) == 0
    )
    moved = _json(capsys)
    assert moved["max_position_error_m"] > 1.5  # step 0 sits 2 m off


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--odometry-sigma-scale", "0"], "--odometry-sigma-scale must be a finite positive"),
        (["--odometry-sigma-scale", "-2"], "--odometry-sigma-scale must be a finite positive"),
        (["--odometry-sigma-scale", "nan"], "--odometry-sigma-scale must be a finite positive"),
        (["--sensor-sigma-scale", "inf"], "--sensor-sigma-scale must be a finite positive"),
        (["--start-pose", "1,2"], "--start-pose takes X,Y,THETA_DEG"),
        (["--start-pose", "1,2,north"], "--start-pose takes X,Y,THETA_DEG"),
        (["--start-pose", "1,2,inf"], "--start-pose must be finite numbers"),
        (["--start-truth", "--start-sigma", "0,5"], "--start-sigma must be positive"),
        (["--start-truth", "--start-sigma", "0.1"], "--start-sigma takes SXY,STHETA_DEG"),
        (["--start-sigma", "0.1,5"], "--start-sigma needs --start-pose or --start-truth"),
        (
            ["--start-truth", "--pipeline", "visual"],
            "--start-pose, --start-truth and --odometry-sigma-scale run on --pipeline ideal",
        ),
    ],
)
def test_cli_rejects_bad_start_and_scale_options(
    scenario_dir: Path, extra: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", str(scenario_dir), *extra]) == 2
    assert f"error: {message}" in capsys.readouterr().err


def test_cli_start_pose_and_start_truth_exclude_each_other(scenario_dir: Path) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["evaluate", str(scenario_dir), "--start-truth", "--start-pose", "1,2,3"])
    assert exit_.value.code == 2


def test_cli_odometry_sigma_scale_is_reported(
    scenario_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["evaluate", str(scenario_dir), "--particles", "200", "--strategy", "none", "--json"]
    assert main([*args, "--odometry-sigma-scale", "2.5"]) == 0
    assert _json(capsys)["odometry_sigma_scale"] == 2.5
