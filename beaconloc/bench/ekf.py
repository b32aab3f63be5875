"""``beaconloc bench ekf``: EKF-SLAM update and predict time against the landmark count.

For each landmark count L the filter starts with L landmarks in its state (all correlated
through the robot, as after a mapping run), then tracks a robot that wiggles in place with
five of them in view: every update stacks five readings (S is 10 × 10) and touches the whole
(3 + 2L)² covariance in its Joseph-form update. The process is pinned to one core, as in
``bench pf``. Figures are medians over the timed steps.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from numpy.typing import NDArray

from beaconloc.bench.common import pin_one_core
from server.core.ekf_slam import EkfSlam, SlamReadings
from server.core.landmark_model import RangeBearingSensor, measure
from server.core.motion import OdometryNoise, motion_model

IN_VIEW = np.array([[3.0, 0.5], [4.0, -1.0], [5.0, 1.5], [2.5, -0.8], [3.5, 2.0]])
"""The five landmarks ahead of the robot that every timed update reads (ids 0-4)."""


def _filter_with_landmarks(n_landmarks: int, rng: np.random.Generator) -> EkfSlam:
    """A filter at the origin holding ``n_landmarks`` landmarks: the five of
    :data:`IN_VIEW` and the rest uniform in a 30 m square around the robot."""
    sensor = RangeBearingSensor()
    ekf = EkfSlam(odometry=OdometryNoise(), sensor=sensor)
    rest = rng.uniform(-15.0, 15.0, (max(n_landmarks - len(IN_VIEW), 0), 2))
    rest += np.sign(rest) * 0.5  # keep them off the robot
    xy = np.vstack([IN_VIEW, rest])[:n_landmarks]
    z = measure(np.zeros(3), xy)
    z += rng.normal(0.0, [sensor.sigma_range, sensor.sigma_bearing], z.shape)
    ekf.update(SlamReadings(z, np.arange(n_landmarks)))
    return ekf


def time_ekf(
    n_landmarks: int, steps: int, *, unknown_ids: bool = False, seed: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Wall times (ms) of ``steps`` predicts and of ``steps`` 5-reading updates."""
    rng = np.random.default_rng(seed)
    ekf = _filter_with_landmarks(n_landmarks, rng)
    sensor = ekf.sensor
    truth = np.zeros(3)
    k_view = min(len(IN_VIEW), n_landmarks)
    ids = np.arange(k_view) if not unknown_ids else np.full(k_view, -1)
    t_predict = np.empty(steps)
    t_update = np.empty(steps)
    for k in range(steps):
        u = np.array([0.002 * np.sin(k), 0.0, 0.01 * np.cos(k)])
        truth = motion_model(truth, u)
        noisy_u = u + rng.normal(0.0, [0.001, 0.001, 0.002])
        z = measure(truth, IN_VIEW[:k_view])
        z += rng.normal(0.0, [sensor.sigma_range, sensor.sigma_bearing], z.shape)
        readings = SlamReadings(z, ids)
        t0 = time.perf_counter()
        ekf.predict(noisy_u)
        t1 = time.perf_counter()
        ekf.update(readings)
        t2 = time.perf_counter()
        t_predict[k] = (t1 - t0) * 1e3
        t_update[k] = (t2 - t1) * 1e3
    return t_predict, t_update


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--landmarks", type=int, nargs="+", default=[50, 200, 500, 1000], help="landmark counts"
    )
    p.add_argument("--steps", type=int, default=0, help="timed steps per size (default: by size)")
    p.add_argument(
        "--unknown-ids",
        action="store_true",
        help="withhold ids: each update also associates against every landmark",
    )


def run(args: argparse.Namespace) -> int:
    if min(args.landmarks) < 1 or args.steps < 0:
        print("error: --landmarks must be ≥ 1 and --steps ≥ 0", file=sys.stderr)
        return 2
    pinned = pin_one_core()
    mode = "unknown ids (Mahalanobis association)" if args.unknown_ids else "known ids"
    print(f"bench ekf: 5 readings per update, {mode}, median of timed steps, {pinned}")
    print("| landmarks | state size | update ms (median) | predict ms (median) |")
    print("|---|---|---|---|")
    for n in args.landmarks:
        steps = args.steps or max(20, min(300, int(2e7 // (3 + 2 * n) ** 2)))
        t_predict, t_update = time_ekf(n, steps + 3, unknown_ids=args.unknown_ids)
        print(
            f"| {n:,} | {3 + 2 * n:,} | {np.median(t_update[3:]):.3f} "
            f"| {np.median(t_predict[3:]):.3f} |"
        )
    return 0
