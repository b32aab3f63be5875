"""Statistical tests of the whole filter on small seeded scenarios from the simulator.

Seeds are fixed; tolerances are several times the spread seen across seeds, so a test
fails when the filter gets worse, not when a seed is unlucky.
"""

import numpy as np
import pytest

from beaconloc.evaluate import evaluate, prepare
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.core.metrics import position_errors


@pytest.fixture(scope="module")
def dense() -> object:
    """100 landmarks, 400 steps (40 s), the paper's sensor and odometry."""
    return prepare(simulate(SimConfig(n_landmarks=100, n_beacons=6, n_steps=400), 3))


@pytest.fixture(scope="module")
def sparse() -> object:
    """20 landmarks (the Table 2 world), 600 steps."""
    return prepare(simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=600), 4))


def test_full_converges_from_uniform_start_within_40_steps(dense) -> None:
    steps = []
    for seed in range(3):
        m, _ = evaluate(dense, strategy="full", n_particles=1000, seed=seed, use_beacons=False)
        steps.append(m["converged_step"])
        assert m["mean_position_error_m"] < 0.1
    assert all(s is not None and s <= 40 for s in steps), steps


def test_full_tracks_the_sparse_world_with_and_without_beacons(sparse) -> None:
    with_b, _ = evaluate(sparse, strategy="full", n_particles=800, seed=0)
    without, _ = evaluate(sparse, strategy="full", n_particles=800, seed=0, use_beacons=False)
    assert with_b["mean_position_error_m"] < 0.10
    assert without["mean_position_error_m"] < 0.50
    assert with_b["beacons_used"] and not without["beacons_used"]


def test_paper_strategy_beats_plain_mcl_with_beacons(sparse) -> None:
    paper = [evaluate(sparse, strategy="paper", n_particles=800, seed=s)[0] for s in range(3)]
    plain = [evaluate(sparse, strategy="none", n_particles=800, seed=s)[0] for s in range(3)]
    e_paper = np.mean([m["mean_position_error_m"] for m in paper])
    e_plain = np.mean([m["mean_position_error_m"] for m in plain])
    assert e_paper < 0.5 * e_plain
    # The paper's initialization: the first beacon sits above the start pose.
    assert all(m["converged_step"] is not None and m["converged_step"] < 100 for m in paper)


def test_full_recovers_from_kidnapping() -> None:
    cfg = SimConfig(n_landmarks=40, n_beacons=6, n_steps=900, kidnap_steps=(400,))
    prepared = prepare(simulate(cfg, 5))
    m, trace = evaluate(prepared, strategy="full", n_particles=1000, seed=1)
    (recovery,) = m["kidnap_recovery_s"]
    assert recovery is not None and recovery < 5.0
    truth = prepared.scenario.groundtruth
    assert truth is not None
    assert np.hypot(*(truth.poses[400, :2] - truth.poses[399, :2])) > 1.0  # a real jump
    # The readings at the kidnap fit no particle: no longer tracking at once, and lost --
    # with sensor resetting -- once three frames in a row have contradicted the cloud.
    assert trace.health[400] != "tracking"
    assert trace.health[402] == "lost"
    assert trace.injected is not None and trace.injected[402] > 0
    errors = position_errors(trace.mean, truth.poses)
    assert np.median(errors[-200:]) < 0.1
