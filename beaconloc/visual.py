"""The visual pipeline offline: camera frames → SIFT features → EKF-SLAM map → localization.

A scenario written by ``beaconloc simulate OUT --camera`` carries RGB-D frames every K
steps (``camera/``, see :mod:`clients.camera.frames`). This module runs the robot's front
end over them (:func:`clients.camera.frontend.extract`, cached in
``camera/features.npz``), then

* :func:`build_visual_map`: EKF-SLAM over odometry and the strongest features of each frame,
  without ids: association by descriptor (candidates within ``descriptor_max_distance``),
  χ² gating and joint compatibility; tentative landmarks confirmed after repeated
  sightings. Each map landmark keeps the descriptor that created it;
* :func:`localize_visual`: the particle filter, with each frame's features matched to the
  map (:class:`server.core.visual.VisualMatcher`: spatial index around the cloud, ratio
  test, RANSAC) and the inliers used as landmark readings.

Scoring uses the ground truth only. Each landmark built here remembers the true world point
of the feature that created it (its *origin*: which physical point it stands for). A match
is *wrong* when the feature's true world point (its robot-frame point placed at the true
pose) is more than :data:`WRONG_MATCH_M` from the origin of the landmark it matched (from
the landmark's estimate, for a map without origins): a wrong identity, not map error.
``map_error_*`` is the distance from each landmark's estimate to its origin.

One file over 500 lines on purpose: the visual pipeline's stages in the order they run
(features, map, localization), each consuming the previous one's output."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from beaconloc.evaluate import base_config, prepare
from server.core.ekf_slam import EkfSlam, EkfSlamConfig
from server.core.health import HEALTH_STATES
from server.core.landmark_model import RangeBearingSensor, inverse_measure
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    Strategy,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.metrics import position_errors, trajectory_metrics
from server.core.stats import chi2_quantile
from server.core.types import FloatArray, IntArray
from server.core.visual import (
    DescriptorIndex,
    MatcherConfig,
    VisualMatcher,
    mapping_readings,
    unit_rows,
    visual_sensor,
)
from server.protocol.scenario import Scenario

WRONG_MATCH_M = 0.3
"""A match whose feature truly lies farther than this from its landmark is wrong, m."""
CACHE_VERSION = 1
CHI2_2DOF_999 = chi2_quantile(0.999, 2)
"""The mapping filter's gate on descriptor-matched readings (13.8)."""
MAPPING_FEATURES = 30
"""Re-observed landmarks per frame fed to EKF-SLAM (the strongest features that matched)."""
NEW_PER_FRAME = 10
"""New landmarks a frame may start (its strongest unmatched features): bounds the map's growth."""


@dataclass(frozen=True)
class FrameSet:
    """The front end's output for every frame of a scenario (F frames, N features in all).

    ``steps`` (F,); ``offsets`` (F + 1,): frame f owns rows offsets[f]:offsets[f + 1];
    ``points`` (N, 3) robot frame; ``descriptors`` (N, 128) uint8 (as sent on the bus);
    ``responses`` (N,); ``extract_ms`` (F,) the front end's time per frame.
    """

    steps: IntArray
    offsets: IntArray
    points: FloatArray
    descriptors: NDArray[np.uint8]
    responses: NDArray[np.float32]
    extract_ms: FloatArray
    max_range: float
    min_range: float
    hfov: float
    dark_regions: tuple[tuple[float, ...], ...] = ()
    """The scenario's dark regions (xmin, ymin, xmax, ymax, gain), from ``camera.json``."""

    def __len__(self) -> int:
        return int(self.steps.shape[0])

    def rows(self, f: int) -> slice:
        return slice(int(self.offsets[f]), int(self.offsets[f + 1]))

    def per_step(self, n_steps: int) -> dict[int, int]:
        """step → frame index, for the frames inside ``n_steps``."""
        return {int(s): f for f, s in enumerate(self.steps) if 0 <= s < n_steps}


def to_uint8(descriptors: NDArray[Any]) -> NDArray[np.uint8]:
    """SIFT descriptors as OpenCV scales them (0..255 floats) to the bus's uint8."""
    return np.clip(np.rint(np.asarray(descriptors, dtype=np.float64)), 0, 255).astype(np.uint8)


def extract_frames(scenario_dir: str | Path, *, cache: bool = True) -> FrameSet:
    """Run the front end over every frame of ``scenario_dir`` (or load the cache)."""
    from clients.camera.frames import iter_frames, load_camera
    from clients.camera.frontend import extract

    root = Path(scenario_dir)
    camera, meta = load_camera(root)
    dark = tuple(tuple(float(v) for v in r) for r in meta.get("dark_regions", []))
    cache_file = root / "camera" / "features.npz"
    hfov = float(np.deg2rad(camera.hfov_deg))
    if cache and cache_file.is_file():
        with np.load(cache_file) as z:
            if int(z["version"]) == CACHE_VERSION:
                return FrameSet(
                    steps=z["steps"],
                    offsets=z["offsets"],
                    points=z["points"],
                    descriptors=z["descriptors"],
                    responses=z["responses"],
                    extract_ms=z["extract_ms"],
                    max_range=float(camera.max_range),
                    min_range=float(camera.min_range),
                    hfov=hfov,
                    dark_regions=dark,
                )
    steps: list[int] = []
    pts: list[FloatArray] = []
    desc: list[NDArray[np.uint8]] = []
    resp: list[NDArray[np.float32]] = []
    ms: list[float] = []
    for step, rgb, depth in iter_frames(root):
        t0 = time.perf_counter()
        feats = extract(rgb, depth, camera)
        ms.append((time.perf_counter() - t0) * 1e3)
        steps.append(int(step))
        pts.append(np.asarray(feats.points, dtype=np.float64).reshape(-1, 3))
        desc.append(to_uint8(np.asarray(feats.descriptors).reshape(-1, 128)))
        resp.append(np.asarray(feats.responses, dtype=np.float32).reshape(-1))
    counts = np.array([p.shape[0] for p in pts], dtype=np.int64)
    fs = FrameSet(
        steps=np.array(steps, dtype=np.int64),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        points=np.concatenate(pts) if pts else np.zeros((0, 3)),
        descriptors=np.concatenate(desc) if desc else np.zeros((0, 128), np.uint8),
        responses=np.concatenate(resp) if resp else np.zeros(0, np.float32),
        extract_ms=np.array(ms),
        max_range=float(camera.max_range),
        min_range=float(camera.min_range),
        hfov=hfov,
        dark_regions=dark,
    )
    if cache:
        np.savez(
            cache_file,
            version=CACHE_VERSION,
            steps=fs.steps,
            offsets=fs.offsets,
            points=fs.points,
            descriptors=fs.descriptors,
            responses=fs.responses,
            extract_ms=fs.extract_ms,
        )
    return fs


def frames_sensor(frames: FrameSet) -> RangeBearingSensor:
    """The filters' model of a visual reading: the camera's reach, visual noise."""
    return visual_sensor(
        RangeBearingSensor(max_range=frames.max_range, min_range=frames.min_range, fov=frames.hfov)
    )


# --------------------------------------------------------------------------- mapping


@dataclass
class VisualBuild:
    """A visual mapping run: the filter, its pose per step, and per-frame counts."""

    ekf: EkfSlam
    poses: FloatArray
    nees: FloatArray
    features: IntArray
    used: IntArray
    step_ms: FloatArray
    wall_s: float
    origins: dict[int, tuple[float, float]]
    """Landmark id → the true world point of the feature that created it (ground truth
    only; scoring: which physical point a landmark stands for)."""


def build_visual_map(
    scenario: Scenario,
    frames: FrameSet,
    *,
    start_pose: FloatArray | None = None,
    features_per_frame: int = MAPPING_FEATURES,
    new_per_frame: int = NEW_PER_FRAME,
    config: EkfSlamConfig | None = None,
) -> VisualBuild:
    """EKF-SLAM over every step: predict with odometry; at each frame, associate its
    features by gate and descriptor (:func:`server.core.visual.mapping_readings`) and
    update."""
    models = base_config(scenario)
    if start_pose is None:
        gt = scenario.groundtruth
        start_pose = np.zeros(3) if gt is None else np.asarray(gt.poses[0], dtype=np.float64)
    ekf = EkfSlam(
        odometry=models.odometry,
        sensor=frames_sensor(frames),
        start_pose=start_pose,
        config=config or EkfSlamConfig(id_gate=CHI2_2DOF_999, confirm_after=3),
    )
    n = scenario.n_steps
    at = frames.per_step(n)
    poses = np.zeros((n, 3))
    nees = np.full(n, np.nan)
    features = np.zeros(len(frames), dtype=np.int64)
    used = np.zeros(len(frames), dtype=np.int64)
    step_ms = np.zeros(n)
    next_id = 0
    origins: dict[int, tuple[float, float]] = {}
    gt = scenario.groundtruth
    t_start = time.perf_counter()
    for k in range(n):
        t0 = time.perf_counter()
        if k > 0:
            ekf.predict(scenario.odometry[k])
        f = at.get(k)
        if f is not None:
            first_new = next_id
            sl = frames.rows(f)
            features[f] = sl.stop - sl.start
            readings, next_id = mapping_readings(
                ekf,
                frames.points[sl],
                frames.descriptors[sl],
                next_id,
                max_matched=features_per_frame,
                max_new=new_per_frame,
            )
            res = ekf.update(readings)
            used[f] = int((res.landmark_id >= 0).sum())
            if gt is not None:
                new = np.flatnonzero(readings.ids >= first_new)
                xy = inverse_measure(gt.poses[k], readings.z[new])
                origins.update(
                    (int(i), (float(a), float(b)))
                    for i, (a, b) in zip(readings.ids[new], xy, strict=True)
                )
        step_ms[k] = (time.perf_counter() - t0) * 1e3
        poses[k] = ekf.pose
        if scenario.groundtruth is not None:
            nees[k] = ekf.nees(scenario.groundtruth.poses[k])
    return VisualBuild(
        ekf=ekf,
        poses=poses,
        nees=nees,
        features=features,
        used=used,
        step_ms=step_ms,
        wall_s=time.perf_counter() - t_start,
        origins=origins,
    )


@dataclass(frozen=True)
class VisualMap:
    """Confirmed landmarks of a visual map: ids (L,), xy (L, 2), descriptors (L, 128);
    ``origin`` (L, 2): the true point each landmark stands for, NaN where unknown."""

    ids: IntArray
    xy: FloatArray
    descriptors: NDArray[np.float32]
    origin: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def visual_map_from_file(map_file: Any) -> VisualMap:
    """The landmarks of a :class:`~server.protocol.mapfile.MapFile` that carry SIFT
    descriptors (128 uint8 or 128 float32 bytes); raises ValueError if none does."""
    from server.service.maps import sift_descriptor

    ids, xy, _ = map_file.arrays()
    rows = [
        (k, d)
        for k, d in enumerate(sift_descriptor(lm.descriptor) for lm in map_file.landmarks)
        if d is not None
    ]
    if not rows:
        raise ValueError(f"map {map_file.id!r} has no landmark with a SIFT descriptor")
    keep = np.array([k for k, _ in rows], dtype=np.int64)
    return VisualMap(
        ids=ids[keep], xy=xy[keep], descriptors=unit_rows(np.stack([d for _, d in rows]))
    )


def visual_map_of(ekf: EkfSlam, origins: dict[int, tuple[float, float]] | None = None) -> VisualMap:
    lms = ekf.landmarks()
    keep = np.flatnonzero(lms.confirmed)
    keep = np.array([k for k in keep if lms.descriptors[k] is not None], dtype=np.int64)
    desc = np.array([lms.descriptors[k] for k in keep], dtype=np.float32).reshape(-1, 128)
    origin = None
    if origins is not None:
        nan = (math.nan, math.nan)
        origin = np.array([origins.get(int(i), nan) for i in lms.ids[keep]]).reshape(-1, 2)
    return VisualMap(ids=lms.ids[keep], xy=lms.xy[keep], descriptors=unit_rows(desc), origin=origin)


def map_score(vmap: VisualMap, build: VisualBuild, scenario: Scenario) -> dict[str, Any]:
    """Mapping metrics: landmark count, path error, NEES band fraction, ms per frame."""
    out: dict[str, Any] = {"map_landmarks": len(vmap), "mapping_wall_s": build.wall_s}
    if vmap.origin is not None and len(vmap):
        err = np.hypot(*(vmap.xy - vmap.origin).T)
        out["map_error_median_m"] = float(np.nanmedian(err))
        out["map_error_mean_m"] = float(np.nanmean(err))
    gt = scenario.groundtruth
    if gt is not None:
        e = position_errors(build.poses, gt.poses)
        out["mapping_path_mean_error_m"] = float(e.mean())
        from server.core.stats import chi2_interval

        lo, hi = chi2_interval(3)
        ok = np.isfinite(build.nees)
        out["mapping_nees_in_band_fraction"] = float(
            ((build.nees[ok] >= lo) & (build.nees[ok] <= hi)).mean()
        )
    return out


# --------------------------------------------------------------------------- localization


@dataclass
class VisualRun:
    """A visual localization run: estimates and the matching statistics per frame."""

    mean: FloatArray
    position_std: FloatArray
    health: list[str]
    features: IntArray
    matches: IntArray
    inliers: IntArray
    wrong: IntArray
    wrong_before: IntArray
    frontend_ms: FloatArray
    step_ms: FloatArray


def localize_visual(
    scenario: Scenario,
    frames: FrameSet,
    vmap: VisualMap,
    *,
    strategy: Strategy,
    n_particles: int,
    seed: int,
    use_beacons: bool,
    matcher_config: MatcherConfig | None = None,
) -> VisualRun:
    """Run the particle filter over every step, with landmark readings from matched frames."""
    base = base_config(scenario)
    sensor = frames_sensor(frames)
    config = config_for_strategy(strategy, n_particles, base=replace(base, sensor=sensor))
    prepared = prepare(scenario, landmarks=LandmarkMap.from_arrays(vmap.ids, vmap.xy))
    beacons = prepared.beacons if use_beacons else BeaconMap.empty()
    rng = np.random.default_rng(seed)
    loc = Localizer(
        config, landmarks=prepared.landmarks, beacons=beacons, room=scenario.room, rng=rng
    )
    matcher = VisualMatcher(
        DescriptorIndex(vmap.ids, vmap.xy, vmap.descriptors),
        matcher_config or MatcherConfig(max_range=frames.max_range),
    )
    match_rng = np.random.default_rng(seed + 7_919)
    n = scenario.n_steps
    at = frames.per_step(n)
    gt = scenario.groundtruth
    mean = np.zeros((n, 3))
    pos_std = np.zeros(n)
    health: list[str] = []
    nf = len(frames)
    features = np.zeros(nf, np.int64)
    matches = np.zeros(nf, np.int64)
    inliers = np.zeros(nf, np.int64)
    wrong = np.zeros(nf, np.int64)
    wrong_before = np.zeros(nf, np.int64)
    frontend_ms = np.zeros(nf)
    step_ms = np.zeros(n)
    no_beacons = BeaconReadings.none_detected(0)
    prior: tuple[FloatArray, float] | None = None
    for k in range(n):
        readings = LandmarkReadings.empty()
        f = at.get(k)
        if f is not None:
            sl = frames.rows(f)
            t0 = time.perf_counter()
            m = matcher.match(
                frames.points[sl],
                frames.descriptors[sl],
                match_rng,
                prior_xy=None if prior is None else prior[0],
                prior_std=np.inf if prior is None else prior[1],
            )
            frontend_ms[f] = frames.extract_ms[f] + (time.perf_counter() - t0) * 1e3
            features[f] = sl.stop - sl.start
            matches[f] = m.n_matches
            inliers[f] = m.n_inliers
            if gt is not None and m.n_matches:
                true_xy = to_world(gt.poses[k], frames.points[sl][m.feature, :2])
                ref = vmap.xy if vmap.origin is None else vmap.origin
                ok_ref = np.isfinite(ref[m.landmark, 0])
                ref_xy = np.where(ok_ref[:, None], ref[m.landmark], vmap.xy[m.landmark])
                bad = np.hypot(*(true_xy - ref_xy).T) > WRONG_MATCH_M
                wrong_before[f] = int(bad.sum())
                wrong[f] = int((bad & m.inlier).sum())
            keep = m.inlier
            readings = LandmarkReadings(index=m.landmark[keep], z=m.z[keep])
        u = scenario.odometry[k] if k > 0 else None
        det = prepared.detections[k] if use_beacons else no_beacons
        t1 = time.perf_counter()
        res = loc.step(u, readings, det)
        step_ms[k] = (time.perf_counter() - t1) * 1e3
        mean[k] = res.estimate.mean
        pos_std[k] = res.estimate.position_std
        health.append(res.health.value)
        prior = (res.estimate.mean[:2].copy(), float(res.estimate.position_std))
    return VisualRun(
        mean=mean,
        position_std=pos_std,
        health=health,
        features=features,
        matches=matches,
        inliers=inliers,
        wrong=wrong,
        wrong_before=wrong_before,
        frontend_ms=frontend_ms,
        step_ms=step_ms,
    )


def to_world(pose: FloatArray, xy: FloatArray) -> FloatArray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.column_stack(
        [pose[0] + c * xy[:, 0] - s * xy[:, 1], pose[1] + s * xy[:, 0] + c * xy[:, 1]]
    )


def in_regions(xy: FloatArray, regions: list[list[float]]) -> NDArray[np.bool_]:
    """Whether each point (T, 2) lies in any of the rectangles [xmin, ymin, xmax, ymax, ...]."""
    inside = np.zeros(xy.shape[0], dtype=bool)
    for r in regions:
        inside |= (xy[:, 0] >= r[0]) & (xy[:, 0] <= r[2]) & (xy[:, 1] >= r[1]) & (xy[:, 1] <= r[3])
    return inside


def run_metrics(
    scenario: Scenario, run: VisualRun, *, dark_regions: list[list[float]] | None = None
) -> dict[str, Any]:
    """The foundation's trajectory metrics plus the visual front end's."""
    gt = scenario.groundtruth
    if gt is None:
        raise ValueError("the scenario has no groundtruth.csv: nothing to score against")
    out: dict[str, Any] = asdict(trajectory_metrics(run.mean, gt.poses, dt=scenario.dt))
    frames = run.features.shape[0]
    out.update(
        frames=int(frames),
        features_per_frame=float(run.features.mean()) if frames else 0.0,
        matches_per_frame=float(run.matches.mean()) if frames else 0.0,
        inliers_per_frame=float(run.inliers.mean()) if frames else 0.0,
        inlier_ratio=float(run.inliers.sum() / max(run.matches.sum(), 1)),
        wrong_match_rate=float(run.wrong.sum() / max(run.inliers.sum(), 1)),
        wrong_match_rate_before_ransac=float(run.wrong_before.sum() / max(run.matches.sum(), 1)),
        frontend_ms_mean=float(run.frontend_ms.mean()) if frames else 0.0,
        frontend_ms_median=float(np.median(run.frontend_ms)) if frames else 0.0,
        step_ms_mean=float(run.step_ms.mean()),
        health_fraction={h: run.health.count(h) / len(run.health) for h in HEALTH_STATES},
    )
    if dark_regions:
        out.update(region_errors(run.mean, gt.poses, dark_regions))
    return out


def region_errors(
    estimated: FloatArray, truth: FloatArray, regions: list[list[float]]
) -> dict[str, Any]:
    """Mean position error inside and outside the (dark) regions, and the steps inside."""
    e = position_errors(estimated, truth)
    dark = in_regions(truth[:, :2], regions)
    return {
        "dark_steps": int(dark.sum()),
        "dark_mean_error_m": float(e[dark].mean()) if dark.any() else None,
        "lit_mean_error_m": float(e[~dark].mean()) if (~dark).any() else None,
    }
