"""The textbook EKF baseline over a recorded scenario: started at the true pose, with the
readings' true landmark ids, scored like :func:`beaconloc.evaluate.evaluate`.

It is the independent estimator of a world's achievable floor (issue 12) and the peer of
every real-data figure (issue 13). Its readings are cut from ``scenario.observations``
(each reading's own landmark id looked up in ``prepared.landmarks``), never from
``prepared.readings``, so that however a world makes the particle filter's associations
ambiguous, the baseline keeps the known ones.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from beaconloc.evaluate import (
    PreparedScenario,
    base_config,
    readings_by_id,
    scaled_config,
    trust_figures,
)
from server.core.ekf_localizer import EkfConfig, EkfLocalizer
from server.core.localizer import LandmarkReadings
from server.core.metrics import kidnap_recovery_times, position_errors, trajectory_metrics
from server.core.modes import Mode
from server.core.se2 import wrap_angle
from server.core.types import BoolArray, FloatArray, IntArray

START_SIGMA_XY_M = 0.01
START_SIGMA_THETA_RAD = float(np.deg2rad(1.0))
DEFAULT_START_COV = np.diag([START_SIGMA_XY_M**2, START_SIGMA_XY_M**2, START_SIGMA_THETA_RAD**2])
"""The default start covariance: 1 cm and 1 deg about the true step-0 pose."""


@dataclass
class EkfTrace:
    """Per-step record of one EKF run; arrays have n_steps rows. ``mean``, ``std``,
    ``position_std`` and ``step_ms`` mean what they mean in
    :class:`~beaconloc.evaluate.RunTrace`."""

    mean: FloatArray
    cov: FloatArray
    """(T, 3, 3) posterior covariance per step."""
    std: FloatArray
    """(T, 3): standard deviations of x, y (m) and theta (rad) per step."""
    position_std: FloatArray
    step_ms: FloatArray
    accepted: IntArray
    """(T,) readings accepted by the update of each step."""
    rejected: IntArray
    """(T,) readings the gate rejected at each step."""

    @property
    def modes(self) -> list[tuple[Mode, ...]]:
        """T beliefs of one mode each: the EKF's Gaussian (``mean``, ``cov``, weight 1)."""
        return [
            (Mode(mean=m, cov=c, weight=1.0),) for m, c in zip(self.mean, self.cov, strict=True)
        ]


def ekf_config(
    prepared: PreparedScenario,
    *,
    sensor_sigma_scale: float = 1.0,
    odometry_sigma_scale: float = 1.0,
) -> EkfConfig:
    """The EKF's models from the scenario's declared sensors: the same prior knowledge
    :func:`~beaconloc.evaluate.base_config` gives the particle filter, with the
    same sigma scales as :func:`~beaconloc.evaluate.evaluate`."""
    base = scaled_config(
        base_config(prepared.scenario),
        sensor_sigma_scale=sensor_sigma_scale,
        odometry_sigma_scale=odometry_sigma_scale,
    )
    return EkfConfig(odometry=base.odometry, sensor=base.sensor)


def true_id_readings(prepared: PreparedScenario) -> list[LandmarkReadings]:
    """Per-step readings (n_steps entries) with each reading's map row taken from its own
    landmark id in ``scenario.observations`` (row -1 where the map lacks the id), whatever
    ``prepare`` made of them (in a world built to alias it tells the filter only the
    appearance; the EKF baseline is given the true associations)."""
    return readings_by_id(prepared.scenario, prepared.landmarks)[0]


def true_id_informative(prepared: PreparedScenario) -> BoolArray:
    """(T,) bool: the steps at which the EKF is given a reading of a map landmark (its
    informative steps; it reads no beacons)."""
    return np.array([bool((r.index >= 0).any()) for r in true_id_readings(prepared)], dtype=bool)


def run_ekf(
    prepared: PreparedScenario,
    *,
    start_pose: ArrayLike | None = None,
    start_cov: ArrayLike | None = None,
    config: EkfConfig | None = None,
) -> EkfTrace:
    """Run the EKF over every step of the scenario.

    Args:
        prepared: the scenario (its ``landmarks`` are the map).
        start_pose: (3,) world-frame pose at step 0; default the ground truth's row 0.
        start_cov: (3, 3) covariance of the start; default :data:`DEFAULT_START_COV`.
        config: the models; default :func:`ekf_config` of the scenario.

    Step 0 is an update alone (its odometry row is the zero increment into pose 0); every
    later step predicts with ``scenario.odometry[k]`` and then updates.
    """
    sc = prepared.scenario
    if start_pose is None:
        if sc.groundtruth is None:
            raise ValueError("run_ekf: the scenario has no groundtruth.csv and no start_pose")
        start_pose = sc.groundtruth.poses[0]
    ekf = EkfLocalizer(config or ekf_config(prepared), prepared.landmarks)
    ekf.reset(start_pose, DEFAULT_START_COV if start_cov is None else start_cov)
    readings = true_id_readings(prepared)
    n = sc.n_steps
    mean = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    step_ms = np.zeros(n)
    accepted = np.zeros(n, dtype=np.int64)
    rejected = np.zeros(n, dtype=np.int64)
    for k in range(n):
        u = sc.odometry[k] if k > 0 else None
        t0 = time.perf_counter()
        accepted[k] = ekf.step(u, readings[k])
        est = ekf.state()
        step_ms[k] = (time.perf_counter() - t0) * 1e3
        rejected[k] = ekf.last_rejected
        mean[k] = est.mean
        cov[k] = est.cov
    xy = cov[:, :2, :2]
    half_trace = 0.5 * (xy[:, 0, 0] + xy[:, 1, 1])
    spread = np.sqrt(0.25 * (xy[:, 0, 0] - xy[:, 1, 1]) ** 2 + xy[:, 0, 1] ** 2)
    return EkfTrace(
        mean=mean,
        cov=cov,
        std=np.sqrt(np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0)),
        position_std=np.sqrt(np.maximum(half_trace + spread, 0.0)),
        step_ms=step_ms,
        accepted=accepted,
        rejected=rejected,
    )


def nees_per_step(trace: EkfTrace, truth: FloatArray) -> FloatArray:
    """``eᵀ P⁻¹ e`` of every step's pose against ``truth`` (T, 3), heading wrapped: (T,)."""
    e = trace.mean - truth
    e[:, 2] = wrap_angle(e[:, 2])
    return np.asarray(np.einsum("ti,ti->t", e, np.linalg.solve(trace.cov, e[..., None])[..., 0]))


def evaluate_ekf(
    prepared: PreparedScenario,
    *,
    start_pose: ArrayLike | None = None,
    start_cov: ArrayLike | None = None,
    sensor_sigma_scale: float = 1.0,
    odometry_sigma_scale: float = 1.0,
) -> tuple[dict[str, Any], EkfTrace]:
    """Run the EKF from the true start (or ``start_pose``, with ``start_cov``) and return
    (metrics as a JSON-ready dict, the trace).

    The keys are :func:`~beaconloc.evaluate.evaluate`'s where they apply (the
    trajectory metrics, ``kidnap_recovery_s`` when the scenario has kidnaps, the step
    times, ``wall_s``), with ``strategy`` "ekf", and ``p95_position_error_m``,
    ``accepted_readings``, ``rejected_readings`` (by the gate) and ``nees`` (the mean over
    the steps of the pose NEES, 3 for a consistent filter). ``sensor_sigma_scale`` widens
    the filter's range and bearing sigmas and ``odometry_sigma_scale`` its odometry
    sigmas, as in ``evaluate``. The trust figures (:func:`~beaconloc.evaluate.trust_figures`)
    read the EKF's Gaussian as a belief of one mode, and the steps with a reading of a map
    landmark (it reads no beacons) as the informative ones.
    """
    sc = prepared.scenario
    if sc.groundtruth is None:
        raise ValueError("the scenario has no groundtruth.csv: nothing to score against")
    config = ekf_config(
        prepared,
        sensor_sigma_scale=sensor_sigma_scale,
        odometry_sigma_scale=odometry_sigma_scale,
    )
    t0 = time.perf_counter()
    trace = run_ekf(prepared, start_pose=start_pose, start_cov=start_cov, config=config)
    wall = time.perf_counter() - t0
    truth = sc.groundtruth.poses
    out: dict[str, Any] = asdict(trajectory_metrics(trace.mean, truth, dt=sc.dt))
    errors = position_errors(trace.mean, truth)
    kidnaps = [int(k) for k in sc.meta.get("kidnap_steps", [])]
    if kidnaps:
        out["kidnap_recovery_s"] = kidnap_recovery_times(errors, kidnaps, dt=sc.dt)
    nees = nees_per_step(trace, truth)
    out.update(
        trust_figures(
            t=sc.groundtruth.t,
            truth=truth,
            mean=trace.mean,
            modes=trace.modes,
            informative=true_id_informative(prepared),
        )
    )
    out.update(
        strategy="ekf",
        p95_position_error_m=float(np.percentile(errors, 95)),
        beacons_used=False,
        sensor_sigma_scale=sensor_sigma_scale,
        odometry_sigma_scale=odometry_sigma_scale,
        start="truth" if start_pose is None else "pose",
        step_ms_mean=float(trace.step_ms.mean()),
        step_ms_median=float(np.median(trace.step_ms)),
        wall_s=wall,
        accepted_readings=int(trace.accepted.sum()),
        rejected_readings=int(trace.rejected.sum()),
        nees=float(nees.mean()),
        nees_median=float(np.median(nees)),
        unknown_landmark_readings=int(
            (prepared.landmarks.indices(sc.observations.landmark_id) < 0).sum()
        ),
    )
    return out, trace
