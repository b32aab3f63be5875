"""The seeded world simulator (clients.sim): determinism, layout, and the sensor models."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import pytest

from clients.sim import PAPER_WAYPOINTS, SimConfig, beacon_layout, landmark_layout, simulate
from clients.sim.cli import add_arguments, run
from server.protocol.scenario import Scenario, read_scenario

FloatArray = np.ndarray


def wrap(a: FloatArray) -> FloatArray:
    return np.angle(np.exp(1j * np.asarray(a)))


def truth(s: Scenario) -> FloatArray:
    assert s.groundtruth is not None
    return s.groundtruth.poses


def true_range_bearing(s: Scenario) -> tuple[FloatArray, FloatArray]:
    """True planar range and bearing of every reading of ``s`` from its true pose."""
    poses = truth(s)[s.observations.step]
    index = {int(i): k for k, i in enumerate(s.landmarks.ids)}
    lm = s.landmarks.xyz[[index[int(i)] for i in s.observations.landmark_id], :2]
    gx, gy = lm[:, 0] - poses[:, 0], lm[:, 1] - poses[:, 1]
    return np.hypot(gx, gy), wrap(np.arctan2(gy, gx) - poses[:, 2])


def true_increments(poses: FloatArray) -> FloatArray:
    a, b = poses[:-1], poses[1:]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    gx, gy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    return np.column_stack([c * gx + s * gy, -s * gx + c * gy, wrap(b[:, 2] - a[:, 2])])


def beacon_distances(s: Scenario) -> FloatArray:
    """Shape (n_steps, B): true distance from each pose to each beacon."""
    p = truth(s)
    return np.hypot(s.beacons.xy[None, :, 0] - p[:, 0:1], s.beacons.xy[None, :, 1] - p[:, 1:2])


def detected_matrix(s: Scenario) -> np.ndarray:
    index = {b: k for k, b in enumerate(s.beacons.ids)}
    out = np.zeros((s.n_steps, len(s.beacons.ids)), dtype=np.int64)
    for step, bid in zip(s.detections.step.tolist(), s.detections.beacon_id, strict=True):
        out[step, index[bid]] += 1
    return out


@pytest.fixture(scope="module")
def paper100() -> Scenario:
    return simulate(SimConfig(n_landmarks=100), seed=7)


# --------------------------------------------------------------------------- determinism, layout


def test_same_seed_same_scenario_other_seed_other_noise() -> None:
    config = SimConfig(n_steps=400, n_landmarks=30)
    a, b, c = simulate(config, 3), simulate(config, 3), simulate(config, 4)
    np.testing.assert_array_equal(a.odometry, b.odometry)
    np.testing.assert_array_equal(a.observations.range, b.observations.range)
    np.testing.assert_array_equal(a.observations.bearing, b.observations.bearing)
    np.testing.assert_array_equal(a.detections.step, b.detections.step)
    assert a.meta == b.meta
    # another seed: different noise ...
    assert not np.array_equal(a.odometry[1:], c.odometry[1:])
    assert np.abs(a.odometry[1:] - c.odometry[1:]).min() > 0.0
    assert a.observations.range.shape == c.observations.range.shape  # same visibility
    assert not np.array_equal(a.observations.range, c.observations.range)
    # ... same world and the same true path
    np.testing.assert_array_equal(a.landmarks.xyz, c.landmarks.xyz)
    np.testing.assert_array_equal(a.beacons.xy, c.beacons.xy)
    np.testing.assert_array_equal(truth(a), truth(c))
    assert c.meta["seed"] == 4 and a.meta["seed"] == 3


def test_layout_depends_on_layout_seed_only() -> None:
    paper = landmark_layout(SimConfig(n_landmarks=50))
    other = landmark_layout(SimConfig(n_landmarks=50, layout_seed=1))
    assert not np.allclose(paper.xyz, other.xyz)
    noisy = simulate(SimConfig(n_landmarks=50, n_steps=50, sigma_xy=0.1, outlier_rate=0.5), 99)
    np.testing.assert_array_equal(noisy.landmarks.xyz, paper.xyz)


def test_smaller_world_is_a_prefix_of_the_larger() -> None:
    small = landmark_layout(SimConfig(n_landmarks=20))
    full = landmark_layout(SimConfig(n_landmarks=100))
    more = landmark_layout(SimConfig(n_landmarks=150))
    np.testing.assert_array_equal(small.xyz, full.xyz[:20])
    np.testing.assert_array_equal(full.xyz, more.xyz[:100])
    np.testing.assert_array_equal(more.ids, np.arange(150))


def test_landmarks_respect_inset_spacing_and_height() -> None:
    lm = landmark_layout(SimConfig(n_landmarks=150)).xyz
    assert lm[:, 0].min() >= 0.3 and lm[:, 0].max() <= 15.7
    assert lm[:, 1].min() >= 0.3 and lm[:, 1].max() <= 11.7
    assert lm[:, 2].min() >= 0.3 and lm[:, 2].max() <= 2.5
    d = np.hypot(lm[:, None, 0] - lm[None, :, 0], lm[:, None, 1] - lm[None, :, 1])
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 0.8


def test_impossible_landmark_count_is_an_error() -> None:
    with pytest.raises(ValueError, match="cannot place"):
        landmark_layout(SimConfig(n_landmarks=400))


def test_beacons_are_spread_along_the_first_lap() -> None:
    beacons = beacon_layout(SimConfig(n_beacons=6))
    assert beacons.ids == ("b0", "b1", "b2", "b3", "b4", "b5")
    np.testing.assert_array_equal(beacons.xy[0], PAPER_WAYPOINTS[0])
    assert beacons.kind == ("ir",) * 6
    np.testing.assert_array_equal(beacons.radius, np.ones(6))
    # equal spacing along a ~38 m loop: consecutive beacons 6.3 m apart along the path,
    # so no two are closer than a few metres in the plane
    d = np.hypot(*(beacons.xy[:, None, :] - beacons.xy[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() > 3.0
    # every beacon lies on the driven path
    path = simulate(SimConfig(n_steps=1000, n_beacons=6), 0)
    gap = np.hypot(
        truth(path)[:, None, 0] - beacons.xy[None, :, 0],
        truth(path)[:, None, 1] - beacons.xy[None, :, 1],
    ).min(axis=0)
    assert gap.max() < 0.03
    assert beacon_layout(SimConfig(n_beacons=0)).xy.shape == (0, 2)


def test_trajectory_is_a_smooth_loop_inside_the_room(paper100: Scenario) -> None:
    p = truth(paper100)
    assert p.shape == (2500, 3)
    np.testing.assert_array_equal(p[0], [2.5, 2.5, 0.0])
    np.testing.assert_allclose(paper100.groundtruth.t, np.arange(2500) * 0.1)  # type: ignore[union-attr]
    assert p[:, 0].min() >= 1.0 and p[:, 0].max() <= 15.0
    assert p[:, 1].min() >= 1.0 and p[:, 1].max() <= 11.0
    step = np.hypot(np.diff(p[:, 0]), np.diff(p[:, 1]))
    np.testing.assert_allclose(step, 0.04, atol=1e-4)  # 0.4 m/s for 0.1 s (arc ~ chord)
    assert np.abs(wrap(np.diff(p[:, 2]))).max() <= 0.08 + 1e-12  # 0.8 rad/s
    assert np.abs(p[:, 2]).max() <= math.pi
    # it visits every waypoint, lap after lap (2500 steps = 100 m = 2.6 laps)
    for wx, wy in PAPER_WAYPOINTS:
        near = np.hypot(p[:, 0] - wx, p[:, 1] - wy) < 0.3
        visits = np.count_nonzero(np.diff(near.astype(int)) == 1) + int(near[0])
        assert visits >= 2


def test_meta_describes_the_generation() -> None:
    s = simulate(SimConfig(n_steps=20, kidnap_steps=(5, 9)), 12)
    assert s.meta["layout"] == "paper" and s.meta["seed"] == 12
    assert s.meta["layout_seed"] == 2013 and s.meta["kidnap_steps"] == [5, 9]
    assert s.meta["generator"] == "beaconloc simulate"
    assert s.meta["beacon_model"] == {
        "ir": {"miss_rate": 0.05, "false_rate": 0.0},
        "radio": {
            "tx_power_dbm": -40.0,
            "path_loss_exponent": 2.0,
            "sigma_db": 3.0,
            "threshold_dbm": -40.0,
        },
    }
    custom = simulate(SimConfig(n_steps=20, layout_seed=5), 0)
    assert custom.meta["layout"] == "custom"
    radio = simulate(SimConfig(n_steps=20, beacon_radius=2.0), 0)
    assert radio.meta["layout"] == "paper"
    assert radio.meta["beacon_model"]["radio"]["threshold_dbm"] == pytest.approx(
        -40 - 20 * math.log10(2)
    )
    assert (s.sensor.min_range, s.sensor.max_range, s.sensor.fov_deg) == (0.1, 6.0, 90.0)
    assert (s.sensor.sigma_range, s.sensor.sigma_bearing_deg) == (0.008, 1.0)
    assert (s.odometry_noise.sigma_xy, s.odometry_noise.sigma_theta_deg) == (0.005, 2.0)
    assert s.room == (0.0, 0.0, 16.0, 12.0) and s.dt == 0.1


def test_invalid_configs_and_seeds_are_rejected() -> None:
    for bad in ({"miss_rate": 1.5}, {"beacon_kind": "uwb"}, {"kidnap_steps": (0,)}, {"n_steps": 0}):
        with pytest.raises(ValueError):
            SimConfig(**bad)
    with pytest.raises(ValueError, match="seed"):
        simulate(SimConfig(n_steps=5), -1)


def test_simulating_the_100_landmark_paper_world_is_fast() -> None:
    config = SimConfig(n_landmarks=100)
    simulate(config, 0)  # warm-up (imports, caches)
    start = time.perf_counter()
    simulate(config, 1)
    assert time.perf_counter() - start < 0.5


# --------------------------------------------------------------------------- odometry


def test_odometry_residuals_match_the_sigmas(paper100: Scenario) -> None:
    odo = paper100.odometry
    np.testing.assert_array_equal(odo[0], [0.0, 0.0, 0.0])
    residual = odo[1:] - true_increments(truth(paper100))
    residual[:, 2] = wrap(residual[:, 2])
    n = len(residual)
    sigma = np.array([0.005, 0.005, math.radians(2.0)])
    # std estimate of n = 2499 normals: relative standard error 1/sqrt(2n) = 1.4%; allow 5x
    np.testing.assert_allclose(residual.std(axis=0), sigma, rtol=0.07)
    assert (np.abs(residual.mean(axis=0)) < 4 * sigma / math.sqrt(n)).all()
    assert np.abs(odo[:, 2]).max() <= math.pi


# --------------------------------------------------------------------------- landmark sensor


def test_every_visible_landmark_is_read_and_only_those(paper100: Scenario) -> None:
    s = paper100
    r, b = true_range_bearing(s)
    assert (r >= 0.1).all() and (r <= 6.0).all()
    assert (np.abs(b) <= math.radians(45) + 1e-12).all()
    # count visible pairs independently: all of them are reported (no dropout by default)
    p = truth(s)
    lm = s.landmarks.xyz[:, :2]
    gx, gy = lm[None, :, 0] - p[:, 0:1], lm[None, :, 1] - p[:, 1:2]
    rr = np.hypot(gx, gy)
    bb = wrap(np.arctan2(gy, gx) - p[:, 2:3])
    visible = (rr >= 0.1) & (rr <= 6.0) & (np.abs(bb) <= math.radians(45))
    assert len(s.observations.step) == np.count_nonzero(visible)
    assert np.all(np.diff(s.observations.step) >= 0)
    assert np.bincount(s.observations.step, minlength=2500).tolist() == visible.sum(1).tolist()


def test_reading_noise_matches_the_sensor_sigmas(paper100: Scenario) -> None:
    s = paper100
    r, b = true_range_bearing(s)
    dr = s.observations.range - r
    db = wrap(s.observations.bearing - b)
    m = len(dr)
    assert m > 10_000
    assert dr.std() == pytest.approx(0.008, rel=0.03)
    assert db.std() == pytest.approx(math.radians(1.0), rel=0.03)
    assert abs(dr.mean()) < 4 * 0.008 / math.sqrt(m)
    assert np.abs(s.observations.bearing).max() <= math.pi


def test_dropout_removes_the_expected_share_of_readings() -> None:
    config = SimConfig(n_landmarks=100, n_steps=1000)
    full = simulate(config, 2)
    thinned = simulate(dataclasses.replace(config, dropout_rate=0.3), 2)
    kept = len(thinned.observations.step) / len(full.observations.step)
    n = len(full.observations.step)
    assert kept == pytest.approx(0.7, abs=4 * math.sqrt(0.21 / n))
    # the readings that survive carry the same noise as without dropout
    key_full = dict(
        zip(
            zip(
                full.observations.step.tolist(), full.observations.landmark_id.tolist(), strict=True
            ),
            full.observations.range.tolist(),
            strict=True,
        )
    )
    for step, lid, rng in zip(
        thinned.observations.step.tolist()[:200],
        thinned.observations.landmark_id.tolist()[:200],
        thinned.observations.range.tolist()[:200],
        strict=True,
    ):
        assert key_full[(step, lid)] == rng


def test_outliers_are_uniform_in_the_field_of_view() -> None:
    s = simulate(SimConfig(n_landmarks=100, n_steps=1000, outlier_rate=1.0), 5)
    r, _ = true_range_bearing(s)
    rng, brg = s.observations.range, s.observations.bearing
    assert rng.min() >= 0.1 and rng.max() <= 6.0
    assert np.abs(brg).max() <= math.radians(45)
    assert np.abs(rng - r).std() > 1.0  # nothing like the 8 mm sensor noise
    assert rng.mean() == pytest.approx(3.05, abs=0.1)  # mean of U(0.1, 6)
    some = simulate(SimConfig(n_landmarks=100, n_steps=1000, outlier_rate=0.1), 5)
    r2, _ = true_range_bearing(some)
    share = np.mean(np.abs(some.observations.range - r2) > 0.05)
    n = len(r2)
    # an outlier falls within 5 cm of the truth with probability ~0.1 / 5.9: share ~ 0.1 * 0.983
    assert share == pytest.approx(0.1 * 0.983, abs=4 * math.sqrt(0.09 / n) + 0.003)


# --------------------------------------------------------------------------- beacons


def test_ir_detections_only_within_radius_at_the_miss_rate(paper100: Scenario) -> None:
    s = paper100
    d = beacon_distances(s)
    hits = detected_matrix(s)
    assert hits.max() <= 1
    assert np.isnan(s.detections.rssi).all()
    assert (d[hits == 1] <= 1.0).all()
    in_scope = d <= 1.0
    n = np.count_nonzero(in_scope)
    assert n > 500
    rate = hits[in_scope].mean()
    assert rate == pytest.approx(0.95, abs=4 * math.sqrt(0.95 * 0.05 / n))
    perfect = simulate(SimConfig(n_steps=1000, miss_rate=0.0), 0)
    np.testing.assert_array_equal(detected_matrix(perfect) == 1, beacon_distances(perfect) <= 1.0)


def test_ir_false_detections_at_the_false_rate() -> None:
    s = simulate(SimConfig(n_steps=2500, false_rate=0.1), 3)
    d = beacon_distances(s)
    hits = detected_matrix(s)
    out = d > 1.0
    n = np.count_nonzero(out)
    assert hits[out].mean() == pytest.approx(0.1, abs=4 * math.sqrt(0.09 / n))


def test_radio_detections_have_rssi_above_threshold() -> None:
    s = simulate(SimConfig(beacon_kind="radio", beacon_radius=1.5), 4)
    assert s.beacons.kind == ("radio",) * 6
    threshold = -40.0 - 20.0 * math.log10(1.5)
    assert s.meta["beacon_model"]["radio"]["threshold_dbm"] == pytest.approx(threshold)
    assert len(s.detections.step) > 300
    assert np.isfinite(s.detections.rssi).all()
    assert (s.detections.rssi >= threshold).all()
    # detection follows the path-loss model: near the beacon almost always (mean RSSI 6 dB
    # above threshold at half the radius, P = Phi(2) = 0.977), far away (2x radius, 6 dB
    # below) rarely (P = 0.023)
    d = beacon_distances(s)
    hits = detected_matrix(s) == 1
    near, far = d <= 0.75, (d >= 3.0) & (d <= 3.5)
    assert hits[near].mean() > 0.93
    assert hits[far].mean() < 0.02  # 8-9.4 dB below: P < 0.004
    index = {b: k for k, b in enumerate(s.beacons.ids)}
    dist = d[s.detections.step, [index[b] for b in s.detections.beacon_id]]
    model = -40.0 - 20.0 * np.log10(np.maximum(dist, 0.1))
    close = dist <= 0.5  # threshold is 9.5+ dB below the mean here: little truncation
    assert (s.detections.rssi[close] - model[close]).std() == pytest.approx(3.0, rel=0.2)


def test_no_beacons_and_no_landmarks_are_allowed() -> None:
    s = simulate(SimConfig(n_steps=50, n_beacons=0, n_landmarks=0), 1)
    assert s.beacons.ids == () and len(s.detections.step) == 0
    assert len(s.landmarks.ids) == 0 and len(s.observations.step) == 0


# --------------------------------------------------------------------------- kidnapping


def test_kidnap_makes_the_ground_truth_jump_but_not_the_odometry() -> None:
    base = SimConfig(n_steps=1500)
    plain = simulate(base, 8)
    kidnapped = simulate(dataclasses.replace(base, kidnap_steps=(600, 1100)), 8)
    p, q = truth(plain), truth(kidnapped)
    np.testing.assert_array_equal(q[:600], p[:600])
    jumps = np.hypot(np.diff(q[:, 0]), np.diff(q[:, 1]))
    assert jumps[599] > 0.5 and jumps[1099] > 0.5  # steps 600 and 1100
    others = np.delete(jumps, [599, 1099])
    assert others.max() < 0.041
    for k in (600, 1100):
        x, y = q[k, :2]
        assert 1.5 <= x <= 14.5 and 1.5 <= y <= 10.5
        # the odometry of the kidnap step is an ordinary forward move
        assert kidnapped.odometry[k, 0] == pytest.approx(0.04, abs=0.025)
    # it goes on driving the loop from wherever it was put, inside the room
    assert q[:, 0].min() > 0.5 and q[:, 0].max() < 15.5
    assert q[:, 1].min() > 0.5 and q[:, 1].max() < 11.5
    later = q[1100:]
    near_waypoint = [
        np.hypot(later[:, 0] - wx, later[:, 1] - wy).min() for wx, wy in PAPER_WAYPOINTS
    ]
    assert sum(dist < 0.3 for dist in near_waypoint) >= 2
    # the layout is unchanged and the noise seed decides the kidnap pose
    np.testing.assert_array_equal(kidnapped.beacons.xy, plain.beacons.xy)
    other = simulate(dataclasses.replace(base, kidnap_steps=(600, 1100)), 9)
    assert not np.allclose(truth(other)[600], q[600])


# --------------------------------------------------------------------------- CLI, isolation


def test_cli_writes_a_readable_scenario(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "scn"
    args = parser.parse_args(
        [str(out), "--landmarks", "12", "--beacons", "3", "--seed", "5", "--steps", "300",
         "--beacon-kind", "radio", "--kidnap-step", "200", "--kidnap-step", "100"]
    )  # fmt: skip
    assert run(args) == 0
    s = read_scenario(out)
    assert s.n_steps == 300 and len(s.landmarks.ids) == 12 and s.beacons.kind == ("radio",) * 3
    assert s.meta["kidnap_steps"] == [100, 200] and s.meta["seed"] == 5
    line = capsys.readouterr().out.strip()
    assert line == (
        f"wrote {out}: 300 steps, 12 landmarks, 3 beacons, "
        f"{len(s.observations.step)} readings, {len(s.detections.step)} detections"
    )
    bad = parser.parse_args([str(tmp_path / "bad"), "--miss-rate", "2"])
    assert run(bad) == 2
    assert "miss_rate" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_clients_never_import_the_estimator() -> None:
    root = Path(__file__).resolve().parents[1] / "clients"
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            for name in names:
                if name == "server" or name.startswith("server."):
                    assert name.startswith("server.protocol"), f"{path}: imports {name}"
