"""One filter step for many robots: :func:`step_batch` (issue 15).

:meth:`Localizer.step <server.core.localizer.Localizer.step>` is this on a batch of one:
there is one filter path. The step (the :mod:`server.core.localizer` docstring describes
it) runs in phases, each over every robot before the next starts. Batched: the motion
update (:func:`~.batch_stacks.predict_batch`), the landmark likelihood (readings padded to
the stack's largest count with a mask, landmarks gathered from each robot's own map, so
robots on different maps share a batch), the IR beacon likelihood, which readings the
best particle explains, the tempering's ESS test, the normalization and ESS, systematic
resampling and the estimate. Per robot, in Python: the strategy state (beacon discs,
re-spread, injection, surprise and trust, health, the mode estimate of a spread cloud)
and the rare branches (ambiguous readings, a sensor without an outlier floor, a radio
beacon near the cloud, KLD resampling, the search for the tempering's β, re-seeding).
The batched phases run over stacks of robots of one particle count
(:mod:`.batch_stacks`). Each robot draws from its own ``numpy.random.Generator`` in the
order it does stepped alone, so its result in a batch is bit for bit the one it gets
alone (``tests/test_batch.py``).

One file over 500 lines on purpose: the batched step's phases in the order they run,
each next to the per-robot bookkeeping that keeps it bit-identical to a batch of one.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from . import agreement as agreement_
from .batch_kernels import (
    ir_beacon_log_likelihood_batch,
    landmark_log_likelihood_batch,
    pad_rows,
    stack_poses,
    stack_rows,
    tempering,
)
from .batch_stacks import STACK_PARTICLES as STACK_PARTICLES
from .batch_stacks import predict_batch as predict_batch
from .batch_stacks import stacks
from .beacon_model import beacon_log_likelihood
from .clusters import (
    cluster_labels,
    cluster_weights,
    clustered_resample,
    comparison_sensor,
    modes_of,
    reweigh_clusters,
    within_cluster_ess,
)
from .health import Health, classify_health
from .info_floor import (
    counted,
    deficit,
    disc_information,
    floor_covariance,
    information,
    seed_information,
)
from .kld import kld_resample
from .landmark_model import group_rows, log_likelihood, mixture_log_likelihood
from .localizer_io import BeaconReadings, LandmarkReadings, StepResult
from .modes import MODE_SWITCH_RATIO, Mode, covering_cov, is_ambiguous
from .particles import (
    PoseEstimate,
    as_particles,
    estimate_batch,
    estimate_weighted,
    finite_estimate,
    position_spread,
)
from .recovery import explained_by_gaussian, explained_by_pose_batch, observation_fit
from .resampling import (
    normalize_log_weights,
    normalize_log_weights_batch,
    systematic_resample,
    systematic_resample_batch,
)
from .types import BoolArray, FloatArray, IntArray

if TYPE_CHECKING:
    from .localizer import Localizer


@dataclass(eq=False)
class _Work:
    """One robot's part of a batched step: its inputs and what the step found so far."""

    loc: Localizer
    odometry: FloatArray | None
    readings: LandmarkReadings
    detections: BeaconReadings
    initialized: str | None = None
    reseeded: str | None = None
    cos_sin: tuple[FloatArray, FloatArray] | None = None
    index: IntArray | None = None
    z: FloatArray | None = None
    lm_xy: FloatArray | None = None
    reading: IntArray | None = None
    ll: FloatArray | None = None
    tight: BoolArray | None = None
    beacon_ll: FloatArray | None = None
    n_readings: int = 0
    fit: float | None = None
    explained: bool = True
    log_w: FloatArray | None = None
    """The step's unnormalized log-weights."""
    n_inject: int = 0
    w: FloatArray | None = None
    ess: float = 0.0
    resampled: bool = False
    estimate: PoseEstimate | None = None
    prior_log_w: FloatArray | None = None
    """The log-weights before this step's readings."""
    clustered: tuple[IntArray, int] | None = None
    """The clusters of the predicted particles (labels (N,), count), once found."""
    labels: IntArray | None = None
    """The cluster of each particle after resampling (clustered beliefs only)."""
    n_clusters: int = 1
    modes: tuple[Mode, ...] = ()
    held: tuple[IntArray, FloatArray] | None = None
    """Rows (map rows (D,), z (D, 2)) of disagreeing landmarks, left out (:mod:`.agreement`)."""
    raw_detections: BeaconReadings | None = None
    """The detections before a disagreeing beacon's were masked (:mod:`.agreement`)."""
    summary: agreement_.AgreementSummary | None = None


def step_batch(
    localizers: Sequence[Localizer],
    odometry: Sequence[FloatArray | None],
    readings: Sequence[LandmarkReadings],
    detections: Sequence[BeaconReadings],
) -> list[StepResult]:
    """Advance R robots' filters by one time step in one vectorized pass.

    Robot r's result is exactly what ``localizers[r].step(odometry[r], readings[r],
    detections[r])`` gives stepped alone (that method is this function on a batch of
    one). The robots may have different maps, configurations and particle counts; the
    batched kernels run over the robots of each particle count together.

    Args:
        localizers: R filters, each at most once; each is advanced in place and draws
            from its own ``rng``.
        odometry: R increments (dx, dy, dθ) since each robot's last step, (3,), robot
            frame of its previous pose (metres, radians); None for no motion.
        readings: R steps of landmark readings, each ``index`` (K_r,) rows of that robot's
            landmark map and ``z`` (K_r, 2) range and bearing (robot frame); K_r may be 0.
        detections: R steps of beacon detections, each ``detected`` (B_r,) and ``rssi``
            (B_r,) in the order of that robot's beacon map.

    Returns:
        R :class:`~server.core.localizer_io.StepResult`, in the order of ``localizers``:
        each robot's reported pose estimate (world frame), health and what its step did.
    """
    work = [
        _Work(loc, odo, rd, det)
        for loc, odo, rd, det in zip(localizers, odometry, readings, detections, strict=True)
    ]
    if len({id(w.loc) for w in work}) != len(work):
        raise ValueError("step_batch: a filter appears twice in one batch")
    moving, existing = [], []
    for w in work:
        loc = w.loc
        _mask_beacons(w)
        if w.detections.detected.any():
            k = loc._detected_beacon(w.detections, near=None)
            if k >= 0:
                loc._last_beacon = loc.beacons.ids[k]
        if loc.poses is None:
            w.initialized = loc._initialize(w.detections)
            continue
        existing.append(w)
        if w.odometry is not None:
            moving.append((loc, w.odometry))
    predict_batch([loc for loc, _ in moving], [u for _, u in moving])
    for w in existing:
        w.reseeded = w.loc.unusable()
        if w.reseeded is not None:
            w.initialized = w.loc._initialize(w.detections)
    for group in _by_count(work):
        poses = stack_poses([w.loc.poses for w in group])  # type: ignore[misc]
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        for r, w in enumerate(group):
            w.cos_sin = (cos[r], sin[r])
    _weigh_landmarks(work)
    _weigh_beacons(work)
    _explain(work)
    for w in work:
        _observe(w)
    _temper(work)
    _normalize(work)
    for w in work:
        _weigh_clusters(w)
        _plan_recovery(w)
    _resample(work)
    _estimate(work)
    results = [_finish(w) for w in work]
    return [
        r if w.summary is None else replace(r, agreement=w.summary)
        for r, w in zip(results, work, strict=True)
    ]


def _count(w: _Work) -> tuple[int]:
    assert w.loc.poses is not None
    return (w.loc.poses.shape[0],)


def _by_count(work: Iterable[_Work]) -> list[list[_Work]]:
    """The robots in stacks of one particle count (see :func:`_stacks`)."""
    return stacks(work, _count)


def _weigh_landmarks(work: list[_Work]) -> None:
    """Each robot's usable readings and their joint log-likelihood ``w.ll`` (N,)."""
    batched = []
    for w in work:
        loc, rd = w.loc, w.readings
        assert loc.poses is not None
        keep = (rd.index >= 0) & np.isfinite(rd.z).all(axis=1)
        ag = loc.agreement
        if ag is not None and ag.any_disagreeing and rd.reading is None and keep.any():
            lid = np.full(keep.shape[0], -1, dtype=np.int64)  # (ambiguous ones: no tallies)
            lid[keep] = loc.landmarks.ids[rd.index[keep]]
            out = keep & ag.discounted(lid)
            if out.any():
                w.held, keep = (rd.index[out], rd.z[out]), keep & ~out
        every = bool(keep.all())  # (the usual frame: no copies but of a non-C-ordered z)
        w.index = rd.index if every else rd.index[keep]
        w.z = np.ascontiguousarray(rd.z) if every else rd.z[keep]
        w.reading = rd.reading if rd.reading is None or every else rd.reading[keep]
        w.lm_xy = loc.landmarks.xy[w.index]
        n_rows = w.z.shape[0]
        if n_rows == 0:
            w.ll = np.zeros(loc.poses.shape[0])
            continue
        sensor = loc.config.sensor
        distinct = w.reading is None or group_rows(w.reading)[1].shape[0] == n_rows
        if distinct and sensor.outlier_prob > 0.0:
            w.n_readings = n_rows
            batched.append(w)
        elif w.reading is None:
            w.ll = log_likelihood(loc.poses, w.lm_xy, w.z, sensor, cos_sin=w.cos_sin)
            w.n_readings = n_rows
        else:
            w.ll, w.n_readings = loc._ambiguous_log_likelihood(
                loc.poses, w.lm_xy, w.z, w.reading, w.cos_sin
            )
    batched.sort(key=lambda w: w.n_readings)  # (less padding in each stack)
    for group in _by_count(batched):
        k = max(w.n_readings for w in group)
        lm_xy, mask = pad_rows([w.lm_xy for w in group], k)  # type: ignore[misc]
        z, _ = pad_rows([w.z for w in group], k)  # type: ignore[misc]
        cs = [w.cos_sin for w in group]
        ll = landmark_log_likelihood_batch(
            stack_poses([w.loc.poses for w in group]),  # type: ignore[misc]
            stack_rows([c[0] for c in cs]),  # type: ignore[index]
            stack_rows([c[1] for c in cs]),  # type: ignore[index]
            lm_xy,
            z,
            mask,
            [w.loc.config.sensor for w in group],
        )
        for r, w in enumerate(group):
            w.ll = ll[r]


def _weigh_beacons(work: list[_Work]) -> None:
    """The beacon likelihood ``w.beacon_ll`` (N,) of the robots whose strategy uses it:
    batched where the beacons near a robot's particles are IR discs, else per robot."""
    todo = [w for w in work if w.loc.config.beacon_likelihood and len(w.loc.beacons) > 0]
    alone = [w for w in todo if w.raw_detections is not None]  # (a disagreeing beacon: below)
    todo = [w for w in todo if w.raw_detections is None]
    for group in _by_count(todo):
        if len(group) == 1:  # (the kernel's own setup costs more than it saves)
            alone.extend(group)
            continue
        ll = ir_beacon_log_likelihood_batch(
            stack_poses([w.loc.poses for w in group]),  # type: ignore[misc]
            [w.loc.beacons for w in group],
            [w.detections.detected for w in group],
            [w.loc.config.ir for w in group],
        )
        if ll is None:
            alone.extend(group)
            continue
        for r, w in enumerate(group):
            w.beacon_ll = ll[r]
    for w in alone:
        assert w.loc.poses is not None
        cfg = w.loc.config
        beacons, det = w.loc.beacons, w.detections
        kept = None if w.loc.agreement is None else w.loc.agreement.beacon_keep(beacons)
        if kept is not None:  # a disagreeing beacon is no evidence
            beacons = kept[0]
            det = BeaconReadings(detected=det.detected[kept[1]], rssi=det.rssi[kept[1]])
        w.beacon_ll = beacon_log_likelihood(
            w.loc.poses[:, :2], beacons, det.detected, det.rssi, ir=cfg.ir, radio=cfg.radio
        )


def _explain(work: list[_Work]) -> None:
    """Which readings the best particle explains (``w.tight``, batched over the robots
    whose strategy asks)."""
    todo = [
        w
        for w in work
        if w.z is not None
        and w.z.shape[0] > 0
        and (w.loc.config.reset_after_frames > 1 or w.loc.config.respread_yields_to_landmarks)
    ]
    if not todo:
        return
    best, lms, zs = [], [], []
    for w in todo:
        assert w.loc.poses is not None and w.ll is not None
        assert w.lm_xy is not None and w.z is not None
        best.append(w.loc.poses[int(np.argmax(w.ll))])
        lms.append(w.lm_xy)
        zs.append(w.z)
    k = max(z.shape[0] for z in zs)
    lm_xy, _ = pad_rows(lms, k)
    z, _ = pad_rows(zs, k)
    sensors = [w.loc.config.sensor for w in todo]
    tight = explained_by_pose_batch(stack_rows(best), lm_xy, z, sensors)
    for r, w in enumerate(todo):
        w.tight = tight[r, : zs[r].shape[0]]


def _observe(w: _Work) -> None:
    """The fit of the readings, what the cloud explains, the streaks, the beacon likelihood
    and the tempering: the step's unnormalized log-weights ``w.log_w``."""
    loc, cfg = w.loc, w.loc.config
    poses, ll, z, lm_xy, reading = loc.poses, w.ll, w.z, w.lm_xy, w.reading
    assert poses is not None and ll is not None and z is not None and lm_xy is not None
    gated, held_reset = 0, False
    if z.shape[0] > 0:
        n_readings = w.n_readings
        explained = True
        if cfg.reset_after_frames > 1 or cfg.respread_yields_to_landmarks:
            tight = w.tight
            assert tight is not None
            either = tight
            prior = None
            if not tight.all():  # the cloud's Gaussian may explain what its best particle does not
                prior = estimate_weighted(poses, np.exp(loc.log_w), cos_sin=w.cos_sin)
                either = tight.copy()
                either[~tight] = explained_by_gaussian(
                    prior.mean, prior.cov, lm_xy[~tight], z[~tight], cfg.sensor
                )
            # (with ambiguous readings a row is one hypothesis: count per reading)
            n_either = min(int(either.sum()), n_readings)
            explained = 2 * n_either >= n_readings
            trusted = loc._trusted
            # trust is earned by a particle that explains the frame, not by a belief
            # so wide that it explains anything
            loc._trusted = loc._trusted or 2 * min(int(tight.sum()), n_readings) >= n_readings
            assert w.index is not None
            ag = loc.agreement
            # (readings of look-alike landmarks pin no pose down: beside them, one
            # landmark that the cloud cannot explain is the cue that tells the twins apart)
            alike = reading is not None
            min_landmarks = (
                1 if ag is None or not trusted or alike else ag.config.reset_min_landmarks
            )
            persistent = loc._track_unexplained(w.index, either, reading, min_landmarks)
            explained = explained and not persistent
            if ag is not None and reading is None:
                ll, gated, held_reset = _agree(w, either, ll, prior, trusted=trusted)
                held_reset = held_reset and not explained
                z, n_readings = w.z, w.n_readings
                assert z is not None
        fit = observation_fit(ll, n_readings, cfg.sensor, measured_range=z[:, 0], reading=reading)
        w.fit = fit
        loc._fit_ema = fit if loc._fit_ema is None else 0.7 * loc._fit_ema + 0.3 * fit
        w.explained = explained
        surprising = not explained and not held_reset
        loc._surprise_streak = loc._surprise_streak + 1 if surprising else 0
    if loc.agreement is not None:
        w.summary = loc.agreement.summary(
            discounted=0 if w.held is None else int(w.held[0].shape[0]),
            gated=gated,
            held_reset=held_reset,
        )
    if w.beacon_ll is not None:
        ll = ll + w.beacon_ll
    w.ll = ll


def _agree(
    w: _Work, either: BoolArray, ll: FloatArray, prior: PoseEstimate | None, *, trusted: bool
) -> tuple[FloatArray, int, bool]:
    """Count the frame into the robot's agreement tallies (:mod:`.agreement`) and gate out
    a single reading the frame's other landmarks contradict: the log-likelihood (N,)
    without the gated rows (``w.index``, ``w.z``, ``w.lm_xy`` lose them too), how many were
    gated, and whether the frame falls short of re-seeding a trusted cloud (fewer than
    ``reset_min_landmarks`` distinct landmarks and no detected beacon disagree)."""
    loc, cfg = w.loc, w.loc.config
    ag, poses = loc.agreement, loc.poses
    assert ag is not None and poses is not None
    assert w.index is not None and w.z is not None and w.lm_xy is not None
    acfg = ag.config
    ids = loc.landmarks.ids[w.index]
    counts = agreement_.frame_counts(ids, either)
    held_ok = None
    if w.held is not None:  # disagreeing landmarks: still compared with the belief
        rows, hz = w.held
        best = poses[int(np.argmax(ll))]
        held_ok = explained_by_pose_batch(
            best[None], loc.landmarks.xy[rows][None], hz[None], [cfg.sensor]
        )[0]
        if not held_ok.all():
            if prior is None:
                prior = estimate_weighted(poses, np.exp(loc.log_w), cos_sin=w.cos_sin)
            held_ok[~held_ok] = explained_by_gaussian(
                prior.mean, prior.cov, loc.landmarks.xy[rows][~held_ok], hz[~held_ok], cfg.sensor
            )
    if trusted:
        ag.observe_landmarks(ids, either, witnessed_by=counts.witnessed_by)
        if held_ok is not None:
            n_ok = [counts.agreeing] * held_ok.shape[0]
            ag.observe_landmarks(loc.landmarks.ids[w.held[0]], held_ok, witnessed_by=n_ok)  # type: ignore[index]
    beacon_disagrees = False
    det = w.raw_detections if w.raw_detections is not None else w.detections
    pinned = trusted and counts.agreeing >= 2
    # (a beacon's verdict counts when the landmarks pin the cloud, or may hold a reset)
    wanted = pinned or (trusted and counts.disagreeing < acfg.reset_min_landmarks)
    if wanted and det.detected.any() and len(loc.beacons):
        wts = np.exp(loc.log_w)
        for k in np.flatnonzero(det.detected & ~loc.beacons.is_radio).tolist():
            ok = agreement_.beacon_agrees(
                poses[:, :2], wts, loc.beacons.xy[k], float(loc.beacons.radius[k]), acfg
            )
            flagged = ag.is_disagreeing_beacon(loc.beacons.ids[k])
            beacon_disagrees = beacon_disagrees or (ok is not True and not flagged)
            if pinned and ok is not None:
                ag.observe_beacon(loc.beacons.ids[k], ok)
    held_reset = trusted and counts.disagreeing < acfg.reset_min_landmarks and not beacon_disagrees
    if acfg.gate_witnesses <= 0 or counts.disagreeing == 0:
        return ll, 0, held_reset
    gate = ~either & (np.array(counts.witnessed_by) >= acfg.gate_witnesses)
    if not gate.any():
        return ll, 0, held_reset
    ll = ll - log_likelihood(
        poses,
        w.lm_xy[gate],
        w.z[gate],
        cfg.sensor,
        cos_sin=w.cos_sin,
    )
    keep = ~gate
    w.index, w.z, w.lm_xy = w.index[keep], w.z[keep], w.lm_xy[keep]
    w.n_readings = int(keep.sum())
    return ll, int(gate.sum()), held_reset


def _mask_beacons(w: _Work) -> None:
    """Hide the detections of beacons the robot's tallies call disagreeing (they seed,
    re-spread and weigh nothing; :func:`_weigh_beacons` leaves their likelihood out)."""
    ag = w.loc.agreement
    if ag is None:
        return
    kept = ag.beacon_keep(w.loc.beacons)
    if kept is None or not w.detections.detected[~kept[1]].any():
        if kept is not None:
            w.raw_detections = w.detections  # (the sub-map path of the likelihood)
        return
    w.raw_detections = w.detections
    w.detections = BeaconReadings(
        detected=w.detections.detected & kept[1],
        rssi=np.where(kept[1], w.detections.rssi, np.nan),
    )


def _temper(work: list[_Work]) -> None:
    """Temper the likelihood where the strategy asks and the full one would leave the ESS
    below its fraction (see :func:`tempering`: the ESS at β = 1 is batched, the search for
    β runs per robot); the step's unnormalized log-weights ``w.log_w``."""
    todo = [w for w in work if w.loc.config.temper_ess_fraction is not None and w.fit is not None]
    for group in _by_count(todo):
        log_w = stack_rows([w.loc.log_w for w in group])
        ll = stack_rows([w.ll for w in group])  # type: ignore[misc]
        finite = np.asarray(np.isfinite(ll).all(axis=1) & np.isfinite(log_w).all(axis=1))
        lw = log_w + 1.0 * ll
        lw = lw - lw.max(axis=1)[:, None]
        weights = np.exp(lw)
        ess = weights.sum(axis=1) ** 2 / np.vecdot(weights, weights)
        for r, w in enumerate(group):
            cfg = w.loc.config
            frac = cfg.temper_ess_fraction
            assert frac is not None and w.ll is not None
            n = log_w.shape[1]
            diffuse = cfg.temper_ess_fraction_diffuse
            if diffuse is not None and diffuse > frac and not ess[r] >= diffuse * n:
                assert w.loc.poses is not None
                if prior_position_spread(w.loc.poses, w.loc.log_w) > cfg.diffuse_spread_m:
                    frac = diffuse
            if finite[r] and not ess[r] >= frac * n:
                w.ll = w.ll * tempering(w.loc.log_w, w.ll, frac)
    for w in work:
        assert w.ll is not None
        w.prior_log_w = w.loc.log_w
        w.log_w = w.loc.log_w + w.ll


def prior_position_spread(poses: FloatArray, log_w: FloatArray) -> float:
    """The position spread (m, major axis) of particles ``poses`` (N, 3) under normalized
    log-weights ``log_w`` (N,): :func:`~.particles.position_spread` of their weighted 2×2
    covariance, without the heading's circular mean (tempering needs only the width)."""
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    x, y = poses[:, 0], poses[:, 1]  # (strided columns: dot products, not a (N, 2) GEMM)
    dx, dy = x - np.dot(w, x), y - np.dot(w, y)
    wdx, wdy = w * dx, w * dy
    sxy = float(np.dot(wdx, dy))
    return position_spread(np.array([[np.dot(wdx, dx), sxy], [sxy, np.dot(wdy, dy)]]))


def _normalize(work: list[_Work]) -> None:
    """Normalize the log-weights (batched); a cloud whose weights are all zero, NaN or
    +inf starts over (re-seeded)."""
    finite = []
    for w in work:
        assert w.log_w is not None
        if np.isfinite(w.log_w.max()):
            finite.append(w)
        else:  # a NaN or +inf weight, or every particle ruled out: start over
            w.reseeded = w.reseeded or "non-finite or all-zero weights"
            w.initialized = w.loc._initialize(w.detections)
            w.cos_sin, w.fit = None, None
    for group in _by_count(finite):
        log_w = normalize_log_weights_batch(stack_rows([w.log_w for w in group]))  # type: ignore[misc]
        weights = np.exp(log_w)
        ess = 1.0 / np.vecdot(weights, weights)
        for r, w in enumerate(group):
            w.loc.log_w, w.w, w.ess = log_w[r], weights[r], float(ess[r])
    for w in work:
        if w.w is None:
            w.w = np.exp(w.loc.log_w)
            w.ess = 1.0 / float(np.dot(w.w, w.w))


def _weigh_clusters(w: _Work) -> None:
    """Set a clustered belief's cluster totals by their best particles' fit at the
    comparison resolution (:func:`~.clusters.reweigh_clusters`), on a step with landmark
    readings."""
    loc, cc = w.loc, w.loc.config.clusters
    if cc is None or w.fit is None or w.prior_log_w is None:
        return
    poses = loc.poses
    assert poses is not None and w.w is not None and w.lm_xy is not None and w.z is not None
    if w.prior_log_w.shape[0] != poses.shape[0]:
        return  # (re-seeded in this step)
    w.clustered = cluster_labels(poses, cc)
    labels, n = w.clustered
    if n < 2:
        return
    sensor = comparison_sensor(loc.config.sensor, cc)
    if w.reading is None:
        score = log_likelihood(poses, w.lm_xy, w.z, sensor, cos_sin=w.cos_sin)
    else:
        score = mixture_log_likelihood(poses, w.lm_xy, w.z, w.reading, sensor, cos_sin=w.cos_sin)[0]
    if w.beacon_ll is not None:
        score = score + w.beacon_ll
    prior = np.exp(normalize_log_weights(w.prior_log_w))
    new = reweigh_clusters(prior, w.w, labels, n, score)
    if new is not w.w:
        with np.errstate(divide="ignore"):
            loc.log_w = np.log(new)
        w.w, w.ess = new, 1.0 / float(np.dot(new, new))


def _plan_recovery(w: _Work) -> None:
    """How many particles to replace (sensor resetting, augmented MCL): ``w.n_inject``."""
    loc, cfg, fit = w.loc, w.loc.config, w.fit
    inject_fraction = 0.0
    if fit is not None:
        if cfg.augmented_mcl:
            inject_fraction = loc._mcl.update(fit)
        if cfg.sensor_resetting and fit < cfg.reset_fit_threshold:
            srl = cfg.max_reset_fraction * (1.0 - fit / cfg.reset_fit_threshold)
            inject_fraction = max(inject_fraction, srl)
    if loc._trusted and loc._surprise_streak < cfg.reset_after_frames:
        # a cloud that has explained readings before is kept until the readings have
        # contradicted it for a while (a fresh cloud has nothing to keep)
        inject_fraction = 0.0
    w.n_inject = round(min(inject_fraction, cfg.max_reset_fraction) * cfg.n_particles)


def _resample(work: list[_Work]) -> None:
    """Resample (Table 1, second loop), with injection where asked; systematic resampling
    of robots of one particle count to one target count is batched."""
    batched: list[tuple[_Work, float]] = []
    for w in work:
        loc, cfg = w.loc, w.loc.config
        if cfg.clusters is not None and _resample_clustered(w):
            continue
        poses, weights = loc.poses, w.w
        assert poses is not None and weights is not None
        n, n_target = poses.shape[0], cfg.n_particles
        if w.n_inject > 0:  # fewer (none) when the readings contradict the beacons
            assert w.lm_xy is not None and w.z is not None
            new = loc._injection_poses(w.n_inject, w.lm_xy, w.z, w.detections, reading=w.reading)
            w.n_inject = new.shape[0]
            if w.n_inject > 0:
                keep_idx = systematic_resample(weights, n_target - w.n_inject, loc.rng)
                loc.poses = as_particles(np.concatenate([poses[keep_idx], new]))
                loc.log_w = np.full(n_target, -np.log(n_target))
                w.cos_sin, w.resampled = None, True
                continue
        if w.ess < cfg.resample_ess_fraction * n:
            assert w.cos_sin is not None
            w.resampled = True
            if cfg.kld is not None:
                idx = kld_resample(poses, weights, n_target, cfg.kld, loc.rng)
                _gathered(w, np.take(poses.T, idx, axis=1), idx)  # (4x cheaper than [:, idx])
            else:
                batched.append((w, loc.rng.random()))
    for group in stacks(batched, lambda t: (t[0].loc.poses.shape[0], t[0].loc.config.n_particles)):  # type: ignore[union-attr]
        n_target = group[0][0].loc.config.n_particles
        idx = systematic_resample_batch(
            stack_rows([w.w for w, _ in group]),  # type: ignore[misc]
            n_target,
            np.array([u for _, u in group]),
        )
        for r, (w, _) in enumerate(group):
            assert w.loc.poses is not None
            _gathered(w, np.take(w.loc.poses.T, idx[r], axis=1), idx[r])


def _resample_clustered(w: _Work) -> bool:
    """Resample a belief of several hypotheses inside its clusters (:mod:`.clusters`), with
    injection where asked: the injected particles share the injected fraction of the
    weight, the clusters the rest. False if the belief is one cluster, which the ordinary
    (batched) path resamples: the clustered resampling of one cluster is the ordinary one."""
    loc, cfg = w.loc, w.loc.config
    cc = cfg.clusters
    poses, weights = loc.poses, w.w
    assert cc is not None and poses is not None and weights is not None
    n_target = cfg.n_particles
    labels, n = w.clustered if w.clustered is not None else cluster_labels(poses, cc)
    w.labels, w.n_clusters = labels, n
    if n == 1 and poses.shape[0] == n_target:
        return False
    if w.n_inject > 0:
        assert w.lm_xy is not None and w.z is not None
        new = loc._injection_poses(w.n_inject, w.lm_xy, w.z, w.detections, reading=w.reading)
        w.n_inject = new.shape[0]
        if w.n_inject > 0:
            idx, log_w, kept_labels = clustered_resample(
                weights, labels, n, n_target - w.n_inject, loc.rng, cc
            )
            f = w.n_inject / n_target
            loc.poses = as_particles(np.concatenate([poses[idx], new]))
            loc.log_w = np.concatenate(
                [log_w + np.log1p(-f), np.full(w.n_inject, np.log(f / w.n_inject))]
            )
            w.labels = np.concatenate([kept_labels, np.full(w.n_inject, n, dtype=np.int64)])
            w.n_clusters, w.cos_sin, w.resampled = n + 1, None, True
            return True
    total = cluster_weights(weights, labels, n)
    prunable = bool((total < cc.prune_weight).any())
    if (
        prunable
        or poses.shape[0] != n_target
        or within_cluster_ess(weights, labels, n) < cfg.resample_ess_fraction * poses.shape[0]
    ):
        assert w.cos_sin is not None
        idx, log_w, new_labels = clustered_resample(weights, labels, n, n_target, loc.rng, cc)
        _gathered(w, np.take(poses.T, idx, axis=1), idx)
        loc.log_w = log_w
        labels = new_labels
        w.resampled = True
    w.labels, w.n_clusters = labels, n
    return True


def _gathered(w: _Work, poses: FloatArray, idx: IntArray) -> None:
    """Install resampled particles ``poses`` (3, n) drawn by indices ``idx`` (n,) (np.take)."""
    assert w.cos_sin is not None
    w.loc.poses = np.ascontiguousarray(poses).T
    w.loc.log_w = np.full(idx.shape[0], -np.log(idx.shape[0]))
    w.cos_sin = (w.cos_sin[0].take(idx), w.cos_sin[1].take(idx))


def _estimate(work: list[_Work]) -> None:
    """The estimate of each robot's set (batched), moved to its densest mode when the
    strategy says so (per robot)."""
    for group in _by_count(work):
        poses = stack_poses([w.loc.poses for w in group])  # type: ignore[misc]
        weights = stack_rows([_weights_now(w) for w in group])
        cached = [w.cos_sin for w in group]
        if all(c is not None for c in cached):  # (they are exactly those of the headings)
            cos = stack_rows([c[0] for c in cached])  # type: ignore[index]
            sin = stack_rows([c[1] for c in cached])  # type: ignore[index]
        else:
            cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        ests = estimate_batch(poses, weights, cos, sin)
        for r, (w, est) in enumerate(zip(group, ests, strict=True)):
            if w.labels is not None and w.n_clusters > 1:
                w.estimate = _report_modes(w, poses[r].T, weights[r], est)
            else:
                w.estimate = w.loc._report(est)
                w.modes = (Mode(mean=w.estimate.mean, cov=w.estimate.cov, weight=1.0),)


def _weights_now(w: _Work) -> FloatArray:
    """The normalized weights (N,) of the robot's set after resampling."""
    if not w.resampled:
        assert w.w is not None
        return w.w
    if w.loc.config.clusters is not None:
        return np.exp(w.loc.log_w)
    n = w.loc.log_w.shape[0]
    return np.full(n, 1.0 / n)


def _report_modes(
    w: _Work, poses: FloatArray, weights: FloatArray, est: PoseEstimate
) -> PoseEstimate:
    """The estimate of a belief of several clusters: the mean of the mode reported last
    (moved by the odometry since) unless another weighs :data:`MODE_SWITCH_RATIO` times
    more, else of the heaviest, with the covariance that covers every mode (``w.modes``:
    the reported mode first, then the others heaviest first)."""
    loc, cc = w.loc, w.loc.config.clusters
    assert cc is not None and w.labels is not None
    modes = modes_of(poses, weights, w.labels, w.n_clusters, cc)
    best = modes[0]
    anchor = loc._anchor
    if anchor is not None and len(modes) > 1:
        d = [float(np.hypot(*(m.mean[:2] - anchor[:2]))) for m in modes]
        near = int(np.argmin(d))
        if d[near] <= 3.0 * cc.cell_m and MODE_SWITCH_RATIO * modes[near].weight >= best.weight:
            best = modes[near]
    cov = covering_cov(modes, best.mean)
    loc._anchor = best.mean
    w.modes = (best, *(m for m in modes if m is not best))  # (the reported mode first)
    return PoseEstimate(
        mean=best.mean,
        cov=cov,
        position_std=position_spread(cov),
        heading_std=float(np.sqrt(max(float(cov[2, 2]), 0.0))),
        ess=est.ess,
    )


def _apply_floor(w: _Work, est: PoseEstimate, *, fresh: bool) -> PoseEstimate:
    """Count the step's evidence into the covariance floor (:mod:`.info_floor`) and, where
    a one-cluster cloud has collapsed past the floor at the reported pose, jitter the
    particles by the deficit and report it: the estimate with the deficit in its
    covariance. A fresh cloud (seeded, re-spread) starts the count over, with its own
    covariance as what it knew (a cloud seeded at a given pose knows that pose)."""
    loc, cfg = w.loc, w.loc.config
    fc = cfg.floor
    assert fc is not None
    n_landmarks = loc.landmarks.xy.shape[0]
    counts = loc._floor_counts
    if fresh or counts is None or counts.shape[0] != n_landmarks:
        loc._floor_counts = np.zeros(n_landmarks)
        loc._floor_seed = seed_information(est.cov, fc)
        return est
    if w.z is not None and w.z.shape[0] > 0 and w.lm_xy is not None and w.index is not None:
        ok = counted(est.mean, est.cov, w.lm_xy, w.z, cfg.sensor, fc)
        if w.reading is not None:  # an ambiguous reading counts where one candidate fits
            _, inverse = np.unique(w.reading, return_inverse=True)
            fits = np.bincount(inverse.reshape(-1), weights=ok.astype(np.float64))
            ok &= fits[inverse.reshape(-1)] == 1.0
        if ok.any():  # (a frame that teaches nothing leaves the memory as it is)
            counts *= 1.0 - 1.0 / fc.memory_frames
            np.add.at(counts, w.index[ok], 1.0)
    if w.n_clusters > 1 or loc.poses is None or float(counts.sum()) < fc.min_counts:
        return est
    seen = np.flatnonzero(counts > 1e-3)
    J = loc._floor_seed + information(est.mean, loc.landmarks.xy[seen], counts[seen], cfg.sensor)
    k = loc._detected_beacon(w.detections, near=est.mean) if len(loc.beacons) else -1
    if k >= 0:
        J = J + disc_information(float(loc.beacons.radius[k]))
    D = deficit(floor_covariance(J, fc), est.cov, fc)
    if D is None:
        return est
    vals, vecs = np.linalg.eigh(D)
    root = vecs * np.sqrt(np.maximum(vals, 0.0))
    moved = loc.poses + loc.rng.standard_normal((loc.poses.shape[0], 3)) @ root.T
    moved[:, 2] = (moved[:, 2] + np.pi) % (2.0 * np.pi) - np.pi
    loc.poses = moved
    loc._cos_sin = None
    cov = est.cov + D
    return replace(
        est,
        cov=cov,
        position_std=position_spread(cov),
        heading_std=float(np.sqrt(est.heading_std**2 + float(D[2, 2]))),
    )


def _finish(w: _Work) -> StepResult:
    """The last guard, consistency control (b) and health: the robot's StepResult."""
    loc, cfg, det = w.loc, w.loc.config, w.detections
    est = w.estimate
    assert est is not None
    reseeded, initialized, cos_sin = w.reseeded, w.initialized, w.cos_sin
    if not finite_estimate(est):  # a last guard: never report a non-finite pose
        reseeded = reseeded or "non-finite estimate"
        initialized = loc._initialize(det)
        cos_sin = None
        est = loc._estimate(None, None)
    loc._cos_sin = cos_sin
    # --- (b) consistency control
    respread = None
    wants_respread = False
    k = -1
    # (a spread below every disc's threshold is never re-spread: no beacon search)
    small = est.position_std <= cfg.respread_threshold * loc._min_radius
    if cfg.beacon_respread and reseeded is None and not small and bool(det.detected.any()):
        k = loc._detected_beacon(det, near=est.mean)
        wants_respread = (
            est.position_std > cfg.respread_threshold * float(loc.beacons.radius[k])
            and loc._contradicts(k, w.n_inject)
            and not (cfg.respread_yields_to_landmarks and w.fit is not None and w.explained)
        )
    loc._respread_streak = loc._respread_streak + 1 if wants_respread else 0
    if wants_respread and loc._respread_streak >= cfg.respread_after:
        loc._respread(k, cfg.respread_fraction)
        loc._cos_sin = None
        loc._respread_streak = 0
        respread = loc.beacons.ids[k]
    if cfg.floor is not None:
        fresh = initialized is not None or respread is not None
        est = _apply_floor(w, est, fresh=fresh)

    health = (
        Health.LOST
        if reseeded is not None
        else classify_health(
            position_std=est.position_std,
            fit=loc._fit_ema,
            ess_fraction=est.ess / max(loc.log_w.shape[0], 1),
            config=cfg.health,
        )
    )
    modes = (
        w.modes
        if w.modes and est is w.estimate
        else (Mode(mean=est.mean, cov=est.cov, weight=1.0),)
    )
    if loc._surprise_streak >= max(cfg.reset_after_frames, 1):
        health = Health.LOST  # the readings have contradicted the cloud for a while
    elif reseeded is None and is_ambiguous(modes):
        health = Health.AMBIGUOUS  # (whatever the covering spread says: the modes say why)
    elif not w.explained and health is Health.TRACKING:
        health = Health.UNCERTAIN
    return StepResult(
        estimate=est,
        health=health,
        n_particles=int(loc.log_w.shape[0]),
        fit=w.fit,
        initialized=initialized,
        respread=respread,
        reseeded=reseeded,
        injected=w.n_inject,
        resampled=w.resampled,
        modes=modes,
    )
