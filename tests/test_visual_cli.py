"""The whole visual pipeline through its commands, on a short rendered scenario:
``simulate --camera`` → ``map build --pipeline visual`` → ``evaluate --pipeline visual``,
and a frame rendered near a mapped pose matched against the built map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from beaconloc.cli import main
from beaconloc.visual import to_world, visual_map_from_file
from clients.camera import make_scene, render
from clients.camera.frames import load_camera
from clients.camera.frontend import extract
from server.core.visual import DescriptorIndex, VisualMatcher
from server.protocol.mapfile import read_map_file
from server.protocol.scenario import read_scenario

STEPS = 200


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("visual")
    out = root / "run"
    argv = ["simulate", str(out), "--camera", "--steps", str(STEPS), "--frame-every", "4"]
    assert main([*argv, "--seed", "3"]) == 0
    return out


def run_json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict:
    capsys.readouterr()
    assert main(argv) == 0
    return dict(json.loads(capsys.readouterr().out))


def test_map_build_then_evaluate_on_the_visual_map(scenario: Path, capsys) -> None:
    map_file = scenario.parent / "vmap.json"
    built = run_json(
        capsys,
        ["map", "build", str(scenario), "-o", str(map_file), "--pipeline", "visual", "--json"],
    )
    assert built["pipeline"] == "visual"
    assert built["landmarks_mapped"] > 50
    assert built["features_per_frame"] > 50
    assert built["mapping_path_mean_error_m"] < 0.3
    mf = read_map_file(map_file)
    assert all(lm.descriptor is not None and len(lm.descriptor) == 512 for lm in mf.landmarks)
    m = run_json(
        capsys,
        ["evaluate", str(scenario), "--pipeline", "visual", "--map", str(map_file), "--json"],
    )
    for key in ("features_per_frame", "inlier_ratio", "wrong_match_rate", "frontend_ms_mean"):
        assert key in m
    assert m["wrong_match_rate"] < 0.05
    assert m["inlier_ratio"] > 0.5
    assert m["mean_position_error_m"] < 0.3
    assert m["frames"] == STEPS // 4


def test_a_frame_near_a_mapped_pose_matches_the_right_landmarks(scenario: Path, capsys) -> None:
    map_file = scenario.parent / "vmap2.json"
    run_json(
        capsys,
        ["map", "build", str(scenario), "-o", str(map_file), "--pipeline", "visual", "--json"],
    )
    vmap = visual_map_from_file(read_map_file(map_file))
    camera, meta = load_camera(scenario)
    sc = read_scenario(scenario)
    assert sc.groundtruth is not None
    pose = sc.groundtruth.poses[100] + np.array([0.1, -0.05, 0.03])
    scene = make_scene(int(meta["scene_seed"]))
    rgb, depth = render(scene, pose, np.random.default_rng(8), camera=camera)
    feats = extract(rgb, depth, camera)
    matcher = VisualMatcher(DescriptorIndex(vmap.ids, vmap.xy, vmap.descriptors))
    m = matcher.match(
        feats.points, feats.descriptors, np.random.default_rng(0), prior_xy=pose[:2], prior_std=0.2
    )
    assert m.n_inliers >= 10
    true_xy = to_world(pose, feats.points[m.feature[m.inlier], :2])
    err = np.hypot(*(true_xy - vmap.xy[m.landmark[m.inlier]]).T)
    assert np.median(err) < 0.1
    assert (err < 0.3).mean() > 0.95
    assert m.fit.pose is not None
    assert np.hypot(*(m.fit.pose[:2] - pose[:2])) < 0.15


def test_a_dark_region_costs_features(tmp_path: Path, capsys) -> None:
    out = tmp_path / "dark"
    argv = ["simulate", str(out), "--camera", "--steps", "60", "--frame-every", "4", "--seed", "3"]
    assert main([*argv, "--dark-region", "0,0,16,12,0.08"]) == 0
    m = run_json(capsys, ["evaluate", str(out), "--pipeline", "visual", "--json"])
    assert m["features_per_frame"] < 20
    assert m["dark_steps"] == 60


def test_reproduce_visual_writes_the_report(tmp_path: Path, capsys) -> None:
    out = tmp_path / "rv"
    argv = ["reproduce-visual", "--out", str(out), "--seeds", "1", "--steps", "250"]
    report = run_json(capsys, [*argv, "--frame-every", "5", "--particles", "200", "--json"])
    rows = report["summary"]
    assert {(r["room"], r["pipeline"], r["beacons"]) for r in rows} == {
        (room, pipeline, beacons)
        for room in ("lit", "dark", "dark-radio")
        for pipeline in ("visual", "ideal")
        for beacons in (False, True)
    }
    lit = next(r for r in rows if r["room"] == "lit" and r["pipeline"] == "visual")
    dark = next(r for r in rows if r["room"] == "dark" and r["pipeline"] == "visual")
    assert lit["features_per_frame"] > dark["features_per_frame"]  # the dark region costs
    assert lit["map_landmarks"] > 20 and lit["map_error_median_m"] < 0.3
    assert dark["dark_mean_error_m"] is not None
    assert (out / "visual.json").is_file() and (out / "visual.md").read_text().startswith("|")


def test_bench_frontend_runs(tmp_path: Path, capsys) -> None:
    argv = ["bench", "frontend", "--frames", "3", "--steps", "60", "--tiles", "2"]
    out = run_json(capsys, [*argv, "--work-dir", str(tmp_path), "--json"])
    assert out["frames"] == 3 and out["tiled_landmarks"] == 2 * out["map_landmarks"]
    assert out["inliers_per_frame"] > 5  # the frames matched the built map
    assert out["match_ms"]["median"] > 0
    assert out["tiled_candidates_per_frame"] <= out["map_landmarks"]  # the index: one copy
