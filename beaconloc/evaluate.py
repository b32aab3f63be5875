"""Run a localizer over a recorded scenario and score it against the ground truth."""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from beaconloc.defaults import DEFAULT_START_SIGMA_THETA_RAD, DEFAULT_START_SIGMA_XY_M
from beaconloc.overrides import apply_overrides
from server.core.beacon_model import IrBeaconModel, RadioBeaconModel
from server.core.grid import OccupancyGrid
from server.core.health import HEALTH_STATES
from server.core.landmark_model import RangeBearingSensor
from server.core.laser_model import LaserScan, LikelihoodFieldConfig
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    LocalizerConfig,
    Strategy,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.metrics import (
    coverage95,
    kidnap_recovery_times,
    overconfident_s,
    position_errors,
    scored_steps,
    silently_overconfident_s,
    trajectory_metrics,
)
from server.core.modes import Mode
from server.core.motion import OdometryNoise
from server.core.types import BoolArray, FloatArray, IntArray
from server.protocol.scenario import Scenario


@dataclass(frozen=True)
class StartPose:
    """A known start: the filter's particles are drawn from N(pose, diag(sxy², sxy², sθ²))."""

    pose: FloatArray
    """(3,) world-frame (x, y, theta)."""
    sigma_xy: float = DEFAULT_START_SIGMA_XY_M
    sigma_theta: float = DEFAULT_START_SIGMA_THETA_RAD

    @classmethod
    def of(
        cls,
        pose: ArrayLike,
        sigma_xy: float = DEFAULT_START_SIGMA_XY_M,
        sigma_theta: float = DEFAULT_START_SIGMA_THETA_RAD,
    ) -> StartPose:
        """Validated: a finite (3,) pose and finite sigmas, sigma_xy > 0 and sigma_theta > 0."""
        p = np.asarray(pose, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.isfinite(p).all():
            raise ValueError(f"start pose must be 3 finite numbers x, y, theta, got {pose!r}")
        for name, value in (("sigma_xy", sigma_xy), ("sigma_theta", sigma_theta)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"start {name} must be finite and positive, got {value!r}")
        return cls(pose=p, sigma_xy=float(sigma_xy), sigma_theta=float(sigma_theta))

    def covariance(self) -> FloatArray:
        return np.diag([self.sigma_xy**2, self.sigma_xy**2, self.sigma_theta**2])

    def sample(self, n: int, rng: np.random.Generator) -> FloatArray:
        """(n, 3) particles around the pose, headings wrapped to (-pi, pi]."""
        poses = self.pose + rng.standard_normal((n, 3)) * np.array(
            [self.sigma_xy, self.sigma_xy, self.sigma_theta]
        )
        poses[:, 2] = np.mod(poses[:, 2] + np.pi, 2.0 * np.pi) - np.pi
        return poses


@dataclass(frozen=True)
class PreparedScenario:
    """A scenario cut into per-step filter inputs (done once, reused across runs)."""

    scenario: Scenario
    landmarks: LandmarkMap
    beacons: BeaconMap
    readings: list[LandmarkReadings]
    detections: list[BeaconReadings]
    unknown_landmark_readings: int
    ambiguous_readings: int = 0
    """Readings whose landmark looks like more than one landmark of the map."""
    grid: OccupancyGrid | None = None
    """The scenario's occupancy grid (the filter's map for its scans), if any."""
    scans: list[LaserScan | None] = field(default_factory=list)
    """Per step, its laser scan or None (empty: the scenario has no scans)."""


def prepare(scenario: Scenario, *, landmarks: LandmarkMap | None = None) -> PreparedScenario:
    """Cut ``scenario`` into per-step filter inputs. The filter is given the scenario's map
    (``Scenario.filter_landmarks`` and ``filter_beacons``: its ``map_landmarks`` and
    ``map_beacons`` where it has them, else the true ones). ``landmarks`` replaces that
    landmark map with another (e.g. one built by EKF-SLAM); readings of landmarks the map
    lacks count as ``unknown_landmark_readings`` and are ignored.

    When the scenario's landmarks have an ``appearance``, the filter is told only what a
    reading looks like: each observation becomes one reading with a hypothesis row for
    every landmark of the map of that appearance (``LandmarkReadings.reading`` groups
    them; a map landmark the scenario does not list is unique). Observations with more
    than one hypothesis count as ``ambiguous_readings``; a step without any gets plain
    readings (``reading=None``)."""
    given = scenario.filter_landmarks
    lm = landmarks or LandmarkMap.from_arrays(given.ids, given.xyz[:, :2])
    b = scenario.filter_beacons
    beacons = BeaconMap.from_arrays(b.ids, b.xy, b.radius, b.kind)
    n = scenario.n_steps
    ambiguous = 0
    if scenario.landmarks.appearance is None:
        readings, unknown = readings_by_id(scenario, lm)
    else:
        obs = scenario.observations
        z = np.column_stack([obs.range, obs.bearing])
        bounds = np.searchsorted(obs.step, np.arange(n + 1))
        readings, unknown, ambiguous = _ambiguous_readings(scenario, lm, z, bounds)
    det = scenario.detections
    detected = np.zeros((n, len(beacons)), dtype=bool)
    rssi = np.full((n, len(beacons)), np.nan)
    for step, bid, value in zip(det.step, det.beacon_id, det.rssi, strict=True):
        k = beacons.index(bid)
        if k >= 0:
            detected[step, k] = True
            rssi[step, k] = value
    detections = [BeaconReadings(detected=detected[k], rssi=rssi[k]) for k in range(n)]
    grid, scans = _laser_inputs(scenario)
    return PreparedScenario(
        scenario=scenario,
        landmarks=lm,
        beacons=beacons,
        readings=readings,
        detections=detections,
        unknown_landmark_readings=unknown,
        ambiguous_readings=ambiguous,
        grid=grid,
        scans=scans,
    )


def _laser_inputs(scenario: Scenario) -> tuple[OccupancyGrid | None, list[LaserScan | None]]:
    """The scenario's grid as the core's, and its scans per step (empty without scans)."""
    g = scenario.grid
    grid = (
        None
        if g is None
        else OccupancyGrid(cells=g.cells, resolution=g.resolution, origin=g.origin)
    )
    laser, sc = scenario.laser, scenario.scans
    if laser is None or sc is None:
        return grid, []
    scans: list[LaserScan | None] = [None] * scenario.n_steps
    angles = laser.angles
    for step, ranges in zip(sc.step.tolist(), sc.ranges, strict=True):
        scans[step] = LaserScan(
            ranges=ranges,
            angles=angles,
            range_min=laser.range_min,
            range_max=laser.range_max,
            sensor_pose=laser.sensor_pose,
        )
    return grid, scans


def readings_by_id(scenario: Scenario, lm: LandmarkMap) -> tuple[list[LandmarkReadings], int]:
    """Per-step readings (n_steps entries), each matched to the map row of its own landmark
    id (-1 where ``lm`` lacks it), and how many such unknown readings there are."""
    obs = scenario.observations
    rows = lm.indices(obs.landmark_id)
    z = np.column_stack([obs.range, obs.bearing]).astype(np.float64)
    bounds = np.searchsorted(obs.step, np.arange(scenario.n_steps + 1))
    readings = [
        LandmarkReadings(index=rows[bounds[k] : bounds[k + 1]], z=z[bounds[k] : bounds[k + 1]])
        for k in range(scenario.n_steps)
    ]
    return readings, int((rows < 0).sum())


def _ambiguous_readings(
    scenario: Scenario, lm: LandmarkMap, z: FloatArray, bounds: IntArray
) -> tuple[list[LandmarkReadings], int, int]:
    """Per-step readings where each observation lists every map landmark of its
    appearance (see :func:`prepare`); with the counts of unknown and ambiguous ones."""
    true = scenario.landmarks
    assert true.appearance is not None
    appearance_of = dict(zip(true.ids.tolist(), true.appearance.tolist(), strict=True))
    rows_of: dict[int, list[int]] = {}
    for row, lid in enumerate(lm.ids.tolist()):
        rows_of.setdefault(appearance_of.get(lid, lid), []).append(row)
    hypotheses = [
        rows_of.get(appearance_of[lid], [-1]) for lid in scenario.observations.landmark_id.tolist()
    ]
    unknown = sum(h[0] < 0 for h in hypotheses)
    ambiguous = sum(len(h) > 1 for h in hypotheses)
    readings: list[LandmarkReadings] = []
    for k in range(scenario.n_steps):
        lo, hi = int(bounds[k]), int(bounds[k + 1])
        step_rows = hypotheses[lo:hi]
        counts = np.array([len(h) for h in step_rows], dtype=np.int64)
        index = np.array([r for h in step_rows for r in h], dtype=np.int64)
        group = np.repeat(np.arange(lo, hi, dtype=np.int64), counts)
        readings.append(
            LandmarkReadings(
                index=index,
                z=z[group],
                reading=group if bool((counts > 1).any()) else None,
            )
        )
    return readings, unknown, ambiguous


def base_config(scenario: Scenario) -> LocalizerConfig:
    """Filter models taken from the scenario's declared sensors (the filter's prior knowledge
    of its own sensors, as a deployment would configure them)."""
    s, o = scenario.sensor, scenario.odometry_noise
    model = scenario.meta.get("beacon_model", {}) if isinstance(scenario.meta, dict) else {}
    ir_meta = model.get("ir", {}) if isinstance(model, dict) else {}
    radio_meta = model.get("radio", {}) if isinstance(model, dict) else {}
    ir = IrBeaconModel(
        miss_rate=max(float(ir_meta.get("miss_rate", 0.05)), 0.01),
        false_rate=max(float(ir_meta.get("false_rate", 0.0)), 0.005),
    )
    radio = RadioBeaconModel(
        tx_power_dbm=float(radio_meta.get("tx_power_dbm", -40.0)),
        path_loss_exponent=float(radio_meta.get("path_loss_exponent", 2.0)),
        sigma_db=float(radio_meta.get("sigma_db", 3.0)),
    )
    return LocalizerConfig(
        laser=LikelihoodFieldConfig() if scenario.laser is not None else None,
        odometry=OdometryNoise(
            sigma_xy=o.sigma_xy, sigma_theta=float(np.deg2rad(o.sigma_theta_deg))
        ),
        sensor=RangeBearingSensor(
            max_range=s.max_range,
            min_range=s.min_range,
            fov=float(np.deg2rad(s.fov_deg)),
            sigma_range=s.sigma_range,
            sigma_bearing=float(np.deg2rad(s.sigma_bearing_deg)),
            sigma_range_per_m=s.sigma_range_per_m,
        ),
        ir=ir,
        radio=radio,
    )


def scaled_config(
    base: LocalizerConfig, *, sensor_sigma_scale: float = 1.0, odometry_sigma_scale: float = 1.0
) -> LocalizerConfig:
    """``base`` with its range and bearing sigmas (both range terms) times
    ``sensor_sigma_scale`` and its odometry sigmas times ``odometry_sigma_scale`` (each
    finite and positive, else ValueError)."""
    for name, value in (
        ("sensor_sigma_scale", sensor_sigma_scale),
        ("odometry_sigma_scale", odometry_sigma_scale),
    ):
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be finite and positive, got {value!r}")
    if sensor_sigma_scale != 1.0:
        base = replace(
            base,
            sensor=replace(
                base.sensor,
                sigma_range=base.sensor.sigma_range * sensor_sigma_scale,
                sigma_bearing=base.sensor.sigma_bearing * sensor_sigma_scale,
                sigma_range_per_m=base.sensor.sigma_range_per_m * sensor_sigma_scale,
            ),
        )
    if odometry_sigma_scale != 1.0:
        base = replace(
            base,
            odometry=replace(
                base.odometry,
                sigma_xy=base.odometry.sigma_xy * odometry_sigma_scale,
                sigma_theta=base.odometry.sigma_theta * odometry_sigma_scale,
            ),
        )
    return base


@dataclass
class RunTrace:
    """Per-step record of one filter run. Arrays have n_steps rows."""

    mean: FloatArray
    std: FloatArray
    """(T, 3): standard deviations of x, y (m) and theta (rad) per step."""
    position_std: FloatArray
    n_particles: NDArray[np.int64]
    step_ms: FloatArray
    health: list[str]
    respread_steps: list[int] = field(default_factory=list)
    injected: NDArray[np.int64] | None = None
    cov: FloatArray | None = None
    """(T, 3, 3): the reported covariance per step (it covers every mode)."""
    modes: list[tuple[Mode, ...]] = field(default_factory=list)
    """T beliefs: the modes reported at each step, heaviest first."""
    informative: BoolArray | None = None
    """(T,) bool: the steps the filter was given a reading (:func:`readings_given`)."""
    flagged: dict[str, int] = field(default_factory=dict)
    """The first step at which each landmark (``"landmark:<id>"``) or beacon
    (``"beacon:<id>"``) was called disagreeing (:mod:`server.core.agreement`)."""


def readings_given(prepared: PreparedScenario, *, use_beacons: bool) -> BoolArray:
    """(T,) bool: the steps at which the filter is given any landmark reading of a map
    landmark or (with ``use_beacons``) any beacon detection. The first of them starts the
    clock of :func:`server.core.metrics.scored_steps`."""
    out = np.array([bool((r.index >= 0).any()) for r in prepared.readings], dtype=bool)
    if prepared.scans and prepared.grid is not None:
        out |= np.array([s is not None for s in prepared.scans], dtype=bool)
    if use_beacons:
        out |= np.array([bool(d.detected.any()) for d in prepared.detections], dtype=bool)
    return out


def reported_mode(modes: Sequence[Mode], mean: FloatArray) -> Mode:
    """The mode whose mean is the reported pose ``mean`` (3,): the one nearest it (the
    filter reports the mode it reported last unless another is much heavier, so it need
    not be the heaviest, ``modes[0]``)."""
    d = [float(np.hypot(*(m.mean[:2] - mean[:2]))) for m in modes]
    return modes[int(np.argmin(d))]


def trust_figures(
    *,
    t: FloatArray,
    truth: FloatArray,
    mean: FloatArray,
    modes: Sequence[Sequence[Mode]],
    informative: BoolArray,
    health: Sequence[str] | None = None,
) -> dict[str, Any]:
    """How far a run's reported belief can be trusted, as a JSON-ready dict:
    ``coverage95`` (:func:`~server.core.metrics.coverage95`, None if no step is scored),
    ``coverage95_from_s`` (the time scoring starts, None likewise), ``overconfident_s``
    (:func:`~server.core.metrics.overconfident_s`, with the spread of the mode being
    reported: :func:`reported_mode`) and ``overconfident_tracking_s``, the part of it
    whose health said ``tracking`` (:func:`~server.core.metrics.silently_overconfident_s`;
    an estimator without a health, ``health`` None, never raises a flag: all of it).

    Args:
        t: (T,) step times, s.
        truth: (T, 3) true poses, world frame.
        mean: (T, 3) reported poses, world frame.
        modes: T beliefs, each its modes heaviest first (at least one per step).
        informative: (T,) bool, :func:`readings_given`.
        health: (T,) each step's health value, or None.
    """
    scored = scored_steps(t, informative)
    hits = np.flatnonzero(scored)
    spread = np.array(
        [reported_mode(m, mu).position_std for m, mu in zip(modes, mean, strict=True)]
    )
    errors = position_errors(mean, truth)
    over = overconfident_s(errors, spread, t)
    return {
        "coverage95": coverage95(truth, modes, scored=scored),
        "coverage95_from_s": float(t[hits[0]]) if hits.size else None,
        "overconfident_s": over,
        "overconfident_tracking_s": (
            over if health is None else silently_overconfident_s(errors, spread, t, health)
        ),
    }


TRACE_COLUMNS = (
    "t",
    "truth_x",
    "truth_y",
    "truth_theta",
    "x",
    "y",
    "theta",
    "cxx",
    "cxy",
    "cxt",
    "cyy",
    "cyt",
    "ctt",
    "health",
    "informative",
    "n_modes",
    "modes",
)
"""The columns of :func:`write_trace`."""


def write_trace(
    path: str | Path,
    *,
    t: FloatArray,
    truth: FloatArray,
    mean: FloatArray,
    cov: FloatArray,
    modes: Sequence[Sequence[Mode]],
    informative: BoolArray,
    health: Sequence[str] | None = None,
) -> None:
    """Write a run step by step as CSV (:data:`TRACE_COLUMNS`), enough to recompute its
    trust figures elsewhere: ``t`` (s); the true and the reported pose (m, m, rad, world
    frame); the six unique entries of the reported (3, 3) covariance (x, y, theta: m², m·rad,
    rad²); ``health`` (empty for an estimator that reports none); ``informative`` (1 at a
    step that gave the filter a reading, :func:`readings_given`); ``n_modes``; and
    ``modes``, a JSON list of ``{"x", "y", "theta", "cov" (3×3 nested list), "weight"}``,
    heaviest first. Floats are written with ``repr`` (they read back exactly).

    Args:
        t: (T,); truth, mean: (T, 3); cov: (T, 3, 3); modes: T beliefs;
        informative: (T,) bool; health: T names, or None.
    """
    with Path(path).open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(TRACE_COLUMNS)
        for k in range(t.shape[0]):
            c = cov[k]
            belief = [
                {
                    "x": float(m.mean[0]),
                    "y": float(m.mean[1]),
                    "theta": float(m.mean[2]),
                    "cov": np.asarray(m.cov, dtype=np.float64).tolist(),
                    "weight": float(m.weight),
                }
                for m in modes[k]
            ]
            w.writerow(
                [
                    *(repr(float(v)) for v in (t[k], *truth[k], *mean[k])),
                    *(repr(float(c[i, j])) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2))),
                    repr(float(c[2, 2])),
                    "" if health is None else health[k],
                    int(bool(informative[k])),
                    len(belief),
                    json.dumps(belief),
                ]
            )


def run(
    prepared: PreparedScenario,
    config: LocalizerConfig,
    *,
    seed: int,
    use_beacons: bool = True,
    start: StartPose | None = None,
) -> RunTrace:
    """Run the filter over every step. With use_beacons False the beacons are withheld.
    ``start`` seeds the particles around a known pose instead of the filter's own start
    (uniform, or at a detected beacon); they are drawn first from the filter's generator."""
    sc = prepared.scenario
    beacons = prepared.beacons if use_beacons else BeaconMap.empty()
    rng = np.random.default_rng(seed)
    start_poses = None if start is None else start.sample(config.n_particles, rng)
    loc = Localizer(
        config,
        landmarks=prepared.landmarks,
        beacons=beacons,
        room=sc.room,
        rng=rng,
        grid=prepared.grid,
    )
    if start_poses is not None:
        loc.reset(start_poses)
    n = sc.n_steps
    no_beacons = BeaconReadings.none_detected(0)
    mean = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    std = np.zeros((n, 3))
    pos_std = np.zeros(n)
    modes: list[tuple[Mode, ...]] = []
    n_particles = np.zeros(n, dtype=np.int64)
    injected = np.zeros(n, dtype=np.int64)
    step_ms = np.zeros(n)
    health: list[str] = []
    respread: list[int] = []
    flagged: dict[str, int] = {}
    for k in range(n):
        u = sc.odometry[k] if k > 0 else None
        det = prepared.detections[k] if use_beacons else no_beacons
        t0 = time.perf_counter()
        scan = prepared.scans[k] if prepared.scans else None
        res = loc.step(u, prepared.readings[k], det, scan)
        step_ms[k] = (time.perf_counter() - t0) * 1e3
        est = res.estimate
        mean[k] = est.mean
        cov[k] = est.cov
        std[k] = np.sqrt(np.maximum(np.diag(est.cov), 0.0))
        pos_std[k] = est.position_std
        modes.append(res.modes or (Mode(mean=est.mean, cov=est.cov, weight=1.0),))
        n_particles[k] = res.n_particles
        injected[k] = res.injected
        health.append(res.health.value)
        if res.respread is not None:
            respread.append(k)
        if res.agreement is not None:
            for lid in res.agreement.disagreeing_landmarks:
                flagged.setdefault(f"landmark:{lid}", k)
            for bid in res.agreement.disagreeing_beacons:
                flagged.setdefault(f"beacon:{bid}", k)
    return RunTrace(
        mean=mean,
        std=std,
        position_std=pos_std,
        n_particles=n_particles,
        step_ms=step_ms,
        health=health,
        respread_steps=respread,
        injected=injected,
        cov=cov,
        modes=modes,
        informative=readings_given(prepared, use_beacons=use_beacons),
        flagged=flagged,
    )


def evaluate(
    prepared: PreparedScenario,
    *,
    strategy: Strategy,
    n_particles: int,
    seed: int,
    use_beacons: bool | None = None,
    sensor_sigma_scale: float = 1.0,
    odometry_sigma_scale: float = 1.0,
    start: StartPose | None = None,
    overrides: Sequence[str] = (),
) -> tuple[dict[str, Any], RunTrace]:
    """Run ``strategy`` and return (metrics as a JSON-ready dict, the trace).

    ``use_beacons`` defaults to False for ``none`` and True otherwise.
    ``sensor_sigma_scale`` widens the filter's landmark likelihood (the scenario's
    sigmas stay the truth): a diagnostic for over-confident likelihoods.
    ``odometry_sigma_scale`` does the same for the motion model's sigmas (real odometry's
    errors are correlated; a per-step sigma understates them). ``start`` starts the
    filter around a known pose (see :func:`run`) instead of its own uniform/beacon start.
    ``overrides``: ``FIELD=VALUE`` settings applied to the preset
    (:func:`~beaconloc.overrides.apply_overrides`; raises its ``OverrideError``). Beside
    the errors, the dict has the trust figures of :func:`trust_figures`.
    """
    sc = prepared.scenario
    if sc.groundtruth is None:
        raise ValueError("the scenario has no groundtruth.csv: nothing to score against")
    beacons_on = (strategy != "none") if use_beacons is None else use_beacons
    base = scaled_config(
        base_config(sc),
        sensor_sigma_scale=sensor_sigma_scale,
        odometry_sigma_scale=odometry_sigma_scale,
    )
    config = apply_overrides(config_for_strategy(strategy, n_particles, base=base), overrides)
    t0 = time.perf_counter()
    trace = run(prepared, config, seed=seed, use_beacons=beacons_on, start=start)
    wall = time.perf_counter() - t0
    m = trajectory_metrics(trace.mean, sc.groundtruth.poses, dt=sc.dt)
    out: dict[str, Any] = asdict(m)
    errors = position_errors(trace.mean, sc.groundtruth.poses)
    out["p95_position_error_m"] = float(np.percentile(errors, 95))
    kidnaps = [int(k) for k in sc.meta.get("kidnap_steps", [])]
    if kidnaps:
        out["kidnap_recovery_s"] = kidnap_recovery_times(errors, kidnaps, dt=sc.dt)
    assert trace.informative is not None
    out.update(
        trust_figures(
            t=sc.groundtruth.t,
            truth=sc.groundtruth.poses,
            mean=trace.mean,
            modes=trace.modes,
            informative=trace.informative,
            health=trace.health,
        )
    )
    out.update(
        strategy=strategy,
        particles=n_particles,
        seed=seed,
        beacons_used=beacons_on and len(prepared.beacons) > 0,
        sensor_sigma_scale=sensor_sigma_scale,
        odometry_sigma_scale=odometry_sigma_scale,
        start="uniform" if start is None else "pose",
        overrides=list(overrides),
        step_ms_mean=float(trace.step_ms.mean()),
        step_ms_median=float(np.median(trace.step_ms)),
        wall_s=wall,
        respreads=len(trace.respread_steps),
        mean_particles=float(trace.n_particles.mean()),
        health_fraction={h: trace.health.count(h) / len(trace.health) for h in HEALTH_STATES},
        unknown_landmark_readings=prepared.unknown_landmark_readings,
        ambiguous_readings=prepared.ambiguous_readings,
    )
    return out, trace
