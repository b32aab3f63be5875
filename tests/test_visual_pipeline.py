"""The visual pipeline's logic (mapping without ids by descriptor, localization by matching)
on synthetic frames: each true landmark carries a random SIFT-like descriptor, seen with
noise, plus clutter features that look like other landmarks. The camera and SIFT themselves
are tested in tests/test_camera.py."""

from __future__ import annotations

import numpy as np
import pytest

from beaconloc.visual import (
    FrameSet,
    build_visual_map,
    localize_visual,
    run_metrics,
    visual_map_of,
)
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.protocol.scenario import Scenario


def landmark_descriptors(n_lm: int) -> np.ndarray:
    desc = np.abs(np.random.default_rng(99).normal(size=(n_lm, 128)))
    return np.asarray(255 * desc / desc.max(axis=1, keepdims=True))


def synthetic_frames(sc: Scenario, rng: np.random.Generator, every: int = 2) -> FrameSet:
    n_lm = len(sc.landmarks.ids)
    desc = landmark_descriptors(n_lm)
    obs = sc.observations
    steps, offsets, pts, ds = [], [0], [], []
    for k in range(0, sc.n_steps, every):
        sel = np.flatnonzero(obs.step == k)
        row = np.searchsorted(sc.landmarks.ids, obs.landmark_id[sel])
        r, b = obs.range[sel], obs.bearing[sel]
        p = np.column_stack([r * np.cos(b), r * np.sin(b), np.ones(sel.size)])
        d = desc[row] + rng.normal(scale=6.0, size=(sel.size, 128))
        n_clutter = sel.size // 5
        if n_clutter:  # features at random places that look like some far landmark
            p = np.vstack(
                [p, np.column_stack([rng.uniform(1, 5, (n_clutter, 2)), np.ones(n_clutter)])]
            )
            d = np.vstack([d, desc[rng.integers(0, n_lm, n_clutter)]])
        steps.append(k)
        offsets.append(offsets[-1] + p.shape[0])
        pts.append(p)
        ds.append(np.clip(d, 0, 255).astype(np.uint8))
    points = np.vstack(pts)
    return FrameSet(
        steps=np.array(steps, dtype=np.int64),
        offsets=np.array(offsets, dtype=np.int64),
        points=points,
        descriptors=np.vstack(ds),
        responses=rng.uniform(0.01, 0.1, points.shape[0]).astype(np.float32),
        extract_ms=np.zeros(len(steps)),
        max_range=6.0,
        min_range=0.1,
        hfov=float(np.deg2rad(90.0)),
    )


@pytest.fixture(scope="module")
def world() -> tuple[Scenario, Scenario, FrameSet, FrameSet]:
    config = SimConfig(n_steps=600, n_landmarks=60, sigma_range=0.02, sigma_bearing_deg=0.5)
    mapping, run = simulate(config, 1), simulate(config, 2)
    rng = np.random.default_rng(0)
    return mapping, run, synthetic_frames(mapping, rng), synthetic_frames(run, rng)


def test_visual_mapping_without_ids_finds_the_landmarks(world) -> None:
    mapping, _, frames, _ = world
    build = build_visual_map(mapping, frames)
    vmap = visual_map_of(build.ekf)
    true_xy = mapping.landmarks.xyz[:, :2]
    seen = np.unique(mapping.observations.landmark_id)
    assert 0.8 * seen.size <= len(vmap) <= 1.2 * seen.size  # no duplicates, little clutter
    d = np.hypot(*(vmap.xy[:, None, :] - true_xy[None, :, :]).transpose(2, 0, 1)).min(axis=1)
    assert np.median(d) < 0.1
    assert (d < 0.3).mean() > 0.9
    assert vmap.descriptors.shape == (len(vmap), 128)


def test_visual_localization_on_the_built_map(world) -> None:
    mapping, run, frames_map, frames_run = world
    vmap = visual_map_of(build_visual_map(mapping, frames_map).ekf)
    result = localize_visual(
        run, frames_run, vmap, strategy="full", n_particles=500, seed=3, use_beacons=True
    )
    m = run_metrics(run, result)
    assert m["mean_position_error_m"] < 0.3
    assert m["wrong_match_rate"] < 0.05
    assert m["wrong_match_rate_before_ransac"] > m["wrong_match_rate"]
    assert 0.5 < m["inlier_ratio"] <= 1.0
    assert m["frames"] == len(frames_run)
