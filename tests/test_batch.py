"""The batched filter step (server.core.batch, issue 15): a robot stepped in a batch gets
bit for bit what it gets stepped alone, and each stacked kernel equals its single-robot
function."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from server.core.batch import predict_batch, step_batch
from server.core.batch_kernels import (
    ir_beacon_log_likelihood_batch,
    landmark_log_likelihood_batch,
    pad_rows,
    stack_poses,
)
from server.core.beacon_model import IrBeaconModel, beacon_log_likelihood
from server.core.kld import KldConfig
from server.core.landmark_model import RangeBearingSensor, log_likelihood, measure, visible
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    LocalizerConfig,
    StepResult,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.motion import OdometryNoise, motion_model, sample_motion_batch, sample_motion_model
from server.core.particles import estimate_batch, estimate_weighted
from server.core.resampling import (
    normalize_log_weights,
    normalize_log_weights_batch,
    systematic_resample,
    systematic_resample_batch,
)

Frame = tuple[np.ndarray | None, LandmarkReadings, BeaconReadings]


def _world(seed: int) -> tuple[LandmarkMap, BeaconMap, tuple[float, float, float, float]]:
    g = np.random.default_rng(1000 + seed)
    n_lm = int(g.integers(8, 30))
    lm = LandmarkMap.from_arrays(np.arange(n_lm) * 3 + 7, g.uniform([0, 0], [12, 8], (n_lm, 2)))
    n_b = int(g.integers(1, 6))
    kinds = tuple("radio" if g.random() < 0.3 else "ir" for _ in range(n_b))
    bm = BeaconMap.from_arrays(
        tuple(f"b{i}" for i in range(n_b)),
        g.uniform([0, 0], [12, 8], (n_b, 2)),
        g.uniform(1.0, 4.0, n_b),
        kinds,
    )
    return lm, bm, (0.0, 0.0, 12.0, 8.0)


def _frames(seed: int, lm: LandmarkMap, bm: BeaconMap, steps: int) -> list[Frame]:
    """A robot driving about the room: visible landmarks with noise, clutter, ambiguous
    readings, masked rows (NaN, index -1), empty frames, a kidnap, beacon detections."""
    g = np.random.default_rng(seed)
    sensor = RangeBearingSensor()
    truth = np.array([6.0, 4.0, 0.3])
    out: list[Frame] = []
    for k in range(steps):
        u = np.array([0.05, 0.0, 0.04 * np.sin(0.1 * k)])
        truth = motion_model(truth, u)
        if not (0.5 < truth[0] < 11.5 and 0.5 < truth[1] < 7.5):
            truth[2] += np.pi
        if k == steps // 2 and seed % 3 == 0:
            truth = np.array([g.uniform(1, 11), g.uniform(1, 7), g.uniform(-3, 3)])
        vis = np.flatnonzero(visible(truth, lm.xy, sensor))
        vis = vis[g.random(vis.size) < 0.8]
        noise = g.normal(0, [sensor.sigma_range, sensor.sigma_bearing], (vis.size, 2))
        z = measure(truth, lm.xy[vis]) + noise
        idx = vis.astype(np.int64)
        reading = None
        if g.random() < 0.2:  # clutter
            idx = np.append(idx, g.integers(0, len(lm)))
            z = np.vstack([z, [g.uniform(0.5, 5), g.uniform(-0.7, 0.7)]])
        if seed % 4 == 1 and idx.size and g.random() < 0.3:  # one reading, two landmarks
            reading = np.append(np.arange(idx.size), 0)
            idx = np.append(idx, (idx[0] + 1) % len(lm))
            z = np.vstack([z, z[:1]])
        if g.random() < 0.1 and idx.size:  # masked rows
            z[0, 0] = np.nan
            idx[-1] = -1
        if g.random() < 0.1:
            idx, z, reading = idx[:0], z[:0], None
        dist = np.hypot(*(bm.xy - truth[:2]).T)
        det = (dist <= bm.radius) & (g.random(len(bm)) < 0.95)
        mean = -40 - 20 * np.log10(np.maximum(dist, 0.1))
        rssi = np.where(det & bm.is_radio, mean + g.normal(0, 3, len(bm)), np.nan)
        odo = None if k == 3 else u + g.normal(0, [0.005, 0.005, 0.02])
        out.append(
            (
                odo,
                LandmarkReadings(index=idx, z=z, reading=reading),
                BeaconReadings(detected=det, rssi=rssi),
            )
        )
    return out


def _configs() -> list[LocalizerConfig]:
    full = config_for_strategy("full", 300)
    return [
        config_for_strategy("none", 200),
        config_for_strategy("paper", 300),
        full,
        replace(config_for_strategy("full", 800), kld=KldConfig()),
        replace(full, sensor=RangeBearingSensor(sigma_range_per_m=0.01)),
        replace(config_for_strategy("paper", 300), sensor=RangeBearingSensor(outlier_prob=0.0)),
        replace(full, odometry=OdometryNoise(sigma_xy=0.02, sigma_theta=0.05)),
    ]


def _robot(i: int) -> tuple[Localizer, list[Frame]]:
    """Robot i: its own world (map), configuration, seed and frames."""
    cfg = _configs()[i % len(_configs())]
    lm, bm, room = _world(i % 5)
    loc = Localizer(cfg, landmarks=lm, beacons=bm, room=room, rng=np.random.default_rng(i))
    return loc, _frames(i, lm, bm, 40)


def _same(a: StepResult, b: StepResult) -> None:
    ea, eb = a.estimate, b.estimate
    assert np.array_equal(ea.mean, eb.mean) and np.array_equal(ea.cov, eb.cov)
    assert (ea.position_std, ea.heading_std, ea.ess) == (eb.position_std, eb.heading_std, eb.ess)
    assert (a.health, a.n_particles, a.fit, a.initialized) == (
        b.health,
        b.n_particles,
        b.fit,
        b.initialized,
    )
    assert (a.respread, a.reseeded, a.injected, a.resampled) == (
        b.respread,
        b.reseeded,
        b.injected,
        b.resampled,
    )


def test_a_batch_gives_each_robot_what_it_gets_alone() -> None:
    """Mixed maps, strategies, particle counts (KLD), reading counts (zero too), masked
    and ambiguous readings, kidnaps, and a cloud made unusable mid-run."""
    n_robots = 14
    alone = [_robot(i) for i in range(n_robots)]
    batch = [_robot(i) for i in range(n_robots)]
    kinds = {"injected": 0, "resampled": 0, "respread": 0, "reseeded": 0, "counts": set()}
    for k in range(40):
        if k == 20:
            for loc, _ in (alone[2], batch[2]):
                loc.reset(np.full((300, 3), np.nan))
            for loc, _ in (alone[5], batch[5]):
                loc.log_w = np.full(loc.log_w.shape, -np.inf)
        single = [loc.step(*frames[k]) for loc, frames in alone]
        batched = step_batch(
            [loc for loc, _ in batch],
            [f[k][0] for _, f in batch],
            [f[k][1] for _, f in batch],
            [f[k][2] for _, f in batch],
        )
        for (la, _), (lb, _), ra, rb in zip(alone, batch, single, batched, strict=True):
            _same(ra, rb)
            assert np.array_equal(la.poses, lb.poses) and np.array_equal(la.log_w, lb.log_w)
            assert np.array_equal(la.rng.random(2), lb.rng.random(2))  # the same draws so far
            kinds["injected"] += ra.injected > 0
            kinds["resampled"] += ra.resampled
            kinds["respread"] += ra.respread is not None
            kinds["reseeded"] += ra.reseeded is not None
            kinds["counts"].add(ra.n_particles)  # type: ignore[attr-defined]
    # the run exercised the branches it is meant to compare
    assert kinds["injected"] and kinds["resampled"] and kinds["respread"] and kinds["reseeded"]
    assert len(kinds["counts"]) >= 3  # type: ignore[arg-type]


def test_a_batch_of_one_robot_on_a_subset_and_in_another_order() -> None:
    """Which robots share a batch, and in what order, changes nothing."""
    a = [_robot(i) for i in range(4)]
    b = [_robot(i) for i in range(4)]
    for k in range(15):
        single = [loc.step(*f[k]) for loc, f in a]
        order = [3, 1] if k % 2 else [0, 2, 3, 1]
        rest = [i for i in range(4) if i not in order]
        results: dict[int, StepResult] = {}
        for part in (order, rest):
            got = step_batch(
                [b[i][0] for i in part],
                [b[i][1][k][0] for i in part],
                [b[i][1][k][1] for i in part],
                [b[i][1][k][2] for i in part],
            )
            results.update(zip(part, got, strict=True))
        for i in range(4):
            _same(single[i], results[i])


def test_step_batch_refuses_a_filter_twice() -> None:
    loc, frames = _robot(0)
    with pytest.raises(ValueError, match="twice"):
        step_batch([loc, loc], [frames[0][0]] * 2, [frames[0][1]] * 2, [frames[0][2]] * 2)


def test_predict_batch_is_predict() -> None:
    a, b = _robot(1)[0], _robot(1)[0]
    c, d = _robot(2)[0], _robot(2)[0]
    u = np.array([0.1, 0.02, 0.05])
    assert predict_batch([b, d], [u, u]) == [False, False]  # no particles yet
    for loc in (a, b, c, d):
        loc.reset(np.random.default_rng(7).normal(0.0, 1.0, (300, 3)))
    assert a.predict(u) and c.predict(u) and not a.predict(np.array([np.nan, 0, 0]))
    assert predict_batch([b, d], [u, np.array([np.inf, 0, 0])]) == [True, False]
    assert predict_batch([d], [u]) == [True]
    assert np.array_equal(a.poses, b.poses) and np.array_equal(c.poses, d.poses)


def test_kernels_equal_the_single_robot_functions() -> None:
    g = np.random.default_rng(3)
    n_robots, n = 5, 257
    poses = [np.asfortranarray(g.normal(0, 2, (n, 3))) for _ in range(n_robots)]
    stacked = stack_poses(poses)
    cos, sin = np.cos(stacked[:, 2]), np.sin(stacked[:, 2])
    # motion
    noise = [OdometryNoise(), OdometryNoise(sigma_xy=0.1, sigma_theta=0.3)] * 3
    u = g.normal(0, 0.1, (n_robots, 3))
    gens = [np.random.default_rng(r) for r in range(n_robots)]
    draws = np.stack([np.random.default_rng(r).standard_normal((3, n)) for r in range(n_robots)])
    sig = np.array([[m.sigma_xy, m.sigma_xy, m.sigma_theta] for m in noise[:n_robots]])
    moved = sample_motion_batch(stacked, u, sig, draws, cos, sin)
    for r in range(n_robots):
        alone = sample_motion_model(poses[r], u[r], noise[r], gens[r])
        assert np.array_equal(moved[r].T, alone)
    # landmark likelihood, readings padded (robot 2 has none)
    counts = [3, 1, 0, 6, 2]
    sensors = [RangeBearingSensor(), RangeBearingSensor(sigma_range_per_m=0.02)] * 3
    lms = [g.uniform(-5, 5, (k, 2)) for k in counts]
    zs = [np.column_stack([g.uniform(0.5, 6, k), g.uniform(-0.8, 0.8, k)]) for k in counts]
    lm_pad, mask = pad_rows(lms, max(counts))
    z_pad, _ = pad_rows(zs, max(counts))
    ll = landmark_log_likelihood_batch(stacked, cos, sin, lm_pad, z_pad, mask, sensors[:n_robots])
    for r in range(n_robots):
        alone = log_likelihood(poses[r], lms[r], zs[r], sensors[r], cos_sin=(cos[r], sin[r]))
        assert np.array_equal(ll[r], alone)
    # normalization, resampling, estimate
    log_w = g.normal(0, 3, (n_robots, n))
    norm = normalize_log_weights_batch(log_w)
    w = np.exp(norm)
    offsets = np.array([np.random.default_rng(r).random() for r in range(n_robots)])
    idx = systematic_resample_batch(w, 300, offsets)
    ests = estimate_batch(stacked, w, cos, sin)
    for r in range(n_robots):
        assert np.array_equal(norm[r], normalize_log_weights(log_w[r]))
        assert np.array_equal(idx[r], systematic_resample(w[r], 300, np.random.default_rng(r)))
        alone = estimate_weighted(poses[r], w[r])
        assert np.array_equal(ests[r].mean, alone.mean) and np.array_equal(ests[r].cov, alone.cov)
        assert (ests[r].position_std, ests[r].heading_std, ests[r].ess) == (
            alone.position_std,
            alone.heading_std,
            alone.ess,
        )


def test_ir_beacon_kernel_equals_beacon_log_likelihood() -> None:
    g = np.random.default_rng(5)
    n_robots, n = 4, 300
    poses = [np.asfortranarray(g.normal([3.0, 3.0, 0.0], 1.5, (n, 3))) for _ in range(n_robots)]
    maps = [
        BeaconMap.from_arrays(
            tuple(f"b{i}" for i in range(k)),
            g.uniform(0, 8, (k, 2)),
            g.uniform(0.5, 3, k),
            ("ir",) * k,
        )
        for k in (1, 3, 0, 5)
    ]
    detected = [g.random(len(b)) < 0.5 for b in maps]
    models = [IrBeaconModel(), IrBeaconModel(miss_rate=0.2, false_rate=0.05, edge_width=0.1)] * 2
    got = ir_beacon_log_likelihood_batch(stack_poses(poses), maps, detected, models)
    assert got is not None
    for r in range(n_robots):
        alone = beacon_log_likelihood(
            poses[r][:, :2],
            maps[r],
            detected[r],
            np.full(len(maps[r]), np.nan),
            ir=models[r],
            radio=LocalizerConfig().radio,
        )
        assert np.array_equal(got[r], alone)
    radio = BeaconMap.from_arrays(("r",), [[3.0, 3.0]], [2.0], ("radio",))
    assert (
        ir_beacon_log_likelihood_batch(
            stack_poses(poses[:1]), [radio], [np.ones(1, bool)], models[:1]
        )
        is None
    )
