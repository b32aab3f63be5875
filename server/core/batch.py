"""One filter step for many robots: :func:`step_batch`.

:meth:`Localizer.step <server.core.localizer.Localizer.step>` is this on a batch of one:
there is one filter path. The step (the :mod:`server.core.localizer` docstring describes
it) runs in phases, each over every robot before the next starts. Batched: the motion
update (:func:`~.batch_stacks.predict_batch`), the landmark likelihood (readings padded to
the stack's largest count with a mask, landmarks gathered from each robot's own map, so
robots on different maps share a batch), the IR beacon likelihood, which readings the
best particle explains, the tempering's ESS test, the normalization and ESS, systematic
resampling and the estimate. Per robot, in Python, through the strategy parts: the
strategy state (beacon discs, re-spread, injection, surprise and trust, health, the mode
estimate of a spread cloud); and the rare branches (ambiguous readings, a sensor without
an outlier floor, a radio beacon near the cloud, KLD resampling, the search for the
tempering's β, re-seeding). The batched phases run over stacks of robots of one particle
count (:mod:`.batch_stacks`). Each robot draws from its own ``numpy.random.Generator`` in the
order it does stepped alone, so its result in a batch is bit for bit the one it gets
alone (``tests/test_batch.py``).

Each robot's filter is its :class:`~.filter_state.FilterState` (``localizer.state``),
which the phases read and write; what one step finds on the way is a private work record
of this module. One file over 500 lines on purpose: the batched step's phases in the order they run,
each next to the per-robot bookkeeping that keeps it bit-identical to a batch of one.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from . import agreement as agreement_
from . import beacon_evidence, beacon_strategy, info_floor, injection
from .batch_kernels import (
    ir_beacon_log_likelihood_batch,
    landmark_log_likelihood_batch,
    pad_rows,
    stack_poses,
    stack_rows,
)
from .batch_stacks import STACK_PARTICLES as STACK_PARTICLES
from .batch_stacks import predict_batch as predict_batch
from .batch_stacks import predict_states, stacks
from .beacon_model import beacon_log_likelihood
from .clusters import (
    cluster_labels,
    clustered_resample,
    comparison_sensor,
    modes_of,
    resample_with_injection,
    resampling_due,
    reweigh_clusters,
)
from .filter_state import Cloud, FilterState, HasFilterState, unusable
from .health import Health, lost_estimate, step_health
from .kld import kld_resample
from .landmark_model import group_rows, log_likelihood, mixture_log_likelihood
from .laser_map import scan_fit, scan_log_likelihood
from .laser_model import LaserScan
from .localizer_io import BeaconReadings, LandmarkReadings, StepResult
from .modes import Mode, report, report_modes
from .particles import (
    Box,
    PoseEstimate,
    as_particles,
    bounding_box,
    estimate_batch,
    estimate_weighted,
    finite_estimate,
)
from .recovery import (
    explained_by_gaussian,
    explained_by_pose_batch,
    jointly_explained_by_gaussian,
    observation_fit,
)
from .resampling import (
    normalize_log_weights,
    normalize_log_weights_batch,
    systematic_resample,
    systematic_resample_batch,
)
from .tempering import tempered
from .types import BoolArray, FloatArray, IntArray
from .unseen import unseen_log_likelihood


def _no_rows() -> FloatArray:
    return np.zeros((0, 2))


def _no_index() -> IntArray:
    return np.zeros(0, dtype=np.int64)


def _no_weights() -> FloatArray:
    return np.zeros(0)


@dataclass(eq=False)
class _Work:
    """One robot's part of a batched step: its state, its seeded cloud, its inputs and
    what the step found so far."""

    state: FilterState
    cloud: Cloud
    """``state.cloud`` (re-seeding in the step replaces both)."""
    odometry: FloatArray | None
    readings: LandmarkReadings
    detections: BeaconReadings
    scan: LaserScan | None = None
    """This step's laser scan, if any."""
    raw_detections: BeaconReadings | None = None
    """The detections before a disagreeing beacon's were masked (:mod:`.agreement`)."""
    initialized: str | None = None
    reseeded: str | None = None
    cos_sin: tuple[FloatArray, FloatArray] | None = None
    index: IntArray = field(default_factory=_no_index)
    """(K,) the map rows of the usable readings."""
    z: FloatArray = field(default_factory=_no_rows)
    lm_xy: FloatArray = field(default_factory=_no_rows)
    reading: IntArray | None = None
    ll: FloatArray = field(default_factory=_no_weights)
    """The readings' joint log-likelihood (N,) (then with the beacons', tempered)."""
    tight: BoolArray | None = None
    beacon_ll: FloatArray | None = None
    unseen_ll: FloatArray | None = None
    """The landmarks expected in view and not read (:mod:`.unseen`), (N,), if any."""
    laser_ll: FloatArray | None = None
    """The scan's log-likelihood (N,) (:mod:`.laser_map`), on a step with a usable scan."""
    laser_beams: int = 0
    """The beams the scan's log-likelihood used."""
    n_readings: int = 0
    fit: float | None = None
    explained: bool = True
    log_w: FloatArray = field(default_factory=_no_weights)
    """The step's unnormalized log-weights."""
    n_inject: int = 0
    contradicted: int = -1
    """The row of a beacon whose detections contradict the cloud enough to inject a
    competing hypothesis this step (:mod:`.beacon_evidence`), or -1."""
    w: FloatArray = field(default_factory=_no_weights)
    """The normalized weights (N,), once normalized."""
    normalized: bool = False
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
    summary: agreement_.AgreementSummary | None = None
    box: tuple[FloatArray, Box] | None = None
    """The particle poses (N, 3) and the bounding box of their positions, once found
    (:func:`_box`)."""


def step_batch(
    localizers: Sequence[HasFilterState],
    odometry: Sequence[FloatArray | None],
    readings: Sequence[LandmarkReadings],
    detections: Sequence[BeaconReadings],
    scans: Sequence[LaserScan | None] | None = None,
) -> list[StepResult]:
    """Advance R robots' filters by one time step in one vectorized pass.

    Robot r's result is exactly what ``localizers[r].step(odometry[r], readings[r],
    detections[r])`` gives stepped alone (that method is this function on a batch of
    one). The robots may have different maps, configurations and particle counts; the
    batched kernels run over the robots of each particle count together.

    Args:
        localizers: R filters (each holds a :class:`~.filter_state.FilterState`), each at
            most once; each is advanced in place and draws from its own ``rng``.
        odometry: R increments (dx, dy, dθ) since each robot's last step, (3,), robot
            frame of its previous pose (metres, radians); None for no motion.
        readings: R steps of landmark readings, each ``index`` (K_r,) rows of that robot's
            landmark map and ``z`` (K_r, 2) range and bearing (robot frame); K_r may be 0.
        detections: R steps of beacon detections, each ``detected`` (B_r,) and ``rssi``
            (B_r,) in the order of that robot's beacon map.
        scans: R laser scans (sensor frame; None for a robot without one this step), or
            None: no robot has one. A scan is weighed only by a filter with a grid and
            ``config.laser`` (:func:`_weigh_laser`).

    Returns:
        R :class:`~server.core.localizer_io.StepResult`, in the order of ``localizers``:
        each robot's reported pose estimate (world frame), health and what its step did.
    """
    scan_of: Sequence[LaserScan | None] = [None] * len(localizers) if scans is None else scans
    inputs = list(
        zip(
            [loc.state for loc in localizers],
            odometry,
            readings,
            detections,
            scan_of,
            strict=True,
        )
    )
    if len({id(st) for st, _, _, _, _ in inputs}) != len(inputs):
        raise ValueError("step_batch: a filter appears twice in one batch")
    work: list[_Work] = []
    existing: list[_Work] = []
    for st, odo, rd, det, scan in inputs:
        det, raw = _mask_beacons(st, det)
        beacon_strategy.note_detections(st, det)
        cloud = st.cloud
        if cloud is None:
            cloud, label = beacon_strategy.initialize(st, det)
            work.append(_Work(st, cloud, odo, rd, det, scan, raw, initialized=label))
            continue
        w = _Work(st, cloud, odo, rd, det, scan, raw)
        work.append(w)
        existing.append(w)
    moving = [(w.state, w.odometry) for w in existing if w.odometry is not None]
    predict_states([st for st, _ in moving], [u for _, u in moving])
    for w in existing:
        w.reseeded = unusable(w.cloud, w.state.config)
        if w.reseeded is not None:
            w.cloud, w.initialized = beacon_strategy.initialize(w.state, w.detections)
    for group in _by_count(work):
        poses = stack_poses([w.cloud.poses for w in group])
        cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        for r, w in enumerate(group):
            w.cos_sin = (cos[r], sin[r])
    _weigh_landmarks(work)
    _weigh_laser(work)
    _weigh_unseen(work)
    _weigh_beacons(work)
    _explain(work)
    for w in work:
        _observe(w)
        _weigh_evidence(w)
    _temper(work)
    _normalize(work)
    for w in work:
        _weigh_clusters(w)
        _plan_recovery(w)
    _resample(work)
    _estimate(work)
    return [_finish(w) for w in work]


def _box(w: _Work) -> Box:
    """The bounding box of the robot's particle positions (:func:`~.particles.bounding_box`),
    found once per cloud: the beacon likelihood, the beacon evidence, the agreement's
    beacon test and the tempering's spread test all read it."""
    poses = w.cloud.poses
    if w.box is None or w.box[0] is not poses:
        w.box = (poses, bounding_box(poses[:, :2]))
    return w.box[1]


def _known_box(w: _Work) -> Box | None:
    """The robot's :func:`_box` if this step has found it already, else None."""
    return w.box[1] if w.box is not None and w.box[0] is w.cloud.poses else None


def _count(w: _Work) -> tuple[int]:
    return (w.cloud.poses.shape[0],)


def _by_count(work: Iterable[_Work]) -> list[list[_Work]]:
    """The robots in stacks of one particle count (see :func:`~.batch_stacks.stacks`)."""
    return stacks(work, _count)


def _mask_beacons(
    state: FilterState, detections: BeaconReadings
) -> tuple[BeaconReadings, BeaconReadings | None]:
    """The detections to use, without those of beacons the robot's tallies call
    disagreeing (they seed, re-spread and weigh nothing; :func:`_weigh_beacons` leaves
    their likelihood out), and the raw detections when some beacon is disagreeing."""
    ag = state.agreement
    if ag is None:
        return detections, None
    kept = ag.beacon_keep(state.beacons)
    if kept is None:
        return detections, None
    if not detections.detected[~kept[1]].any():
        return detections, detections  # (the sub-map path of the likelihood)
    masked = BeaconReadings(
        detected=detections.detected & kept[1],
        rssi=np.where(kept[1], detections.rssi, np.nan),
    )
    return masked, detections


def _weigh_landmarks(work: list[_Work]) -> None:
    """Each robot's usable readings and their joint log-likelihood ``w.ll`` (N,)."""
    batched = []
    for w in work:
        st, rd, poses = w.state, w.readings, w.cloud.poses
        keep = (rd.index >= 0) & np.isfinite(rd.z).all(axis=1)
        ag = st.agreement
        if ag is not None and ag.any_disagreeing and rd.reading is None and keep.any():
            lid = np.full(keep.shape[0], -1, dtype=np.int64)  # (ambiguous ones: no tallies)
            lid[keep] = st.landmarks.ids[rd.index[keep]]
            out = keep & ag.discounted(lid)
            if out.any():
                w.held, keep = (rd.index[out], rd.z[out]), keep & ~out
        every = bool(keep.all())  # (the usual frame: no copies but of a non-C-ordered z)
        w.index = rd.index if every else rd.index[keep]
        w.z = np.ascontiguousarray(rd.z) if every else rd.z[keep]
        w.reading = rd.reading if rd.reading is None or every else rd.reading[keep]
        w.lm_xy = st.landmarks.xy[w.index]
        n_rows = w.z.shape[0]
        if n_rows == 0:
            w.ll = np.zeros(poses.shape[0])
            continue
        sensor = st.config.sensor
        distinct = w.reading is None or group_rows(w.reading)[1].shape[0] == n_rows
        if distinct and sensor.outlier_prob > 0.0:
            w.n_readings = n_rows
            batched.append(w)
        elif w.reading is None:
            w.ll = log_likelihood(poses, w.lm_xy, w.z, sensor, cos_sin=w.cos_sin)
            w.n_readings = n_rows
        else:
            w.ll, w.n_readings = mixture_log_likelihood(
                poses, w.lm_xy, w.z, w.reading, sensor, cos_sin=w.cos_sin
            )
    batched.sort(key=lambda w: w.n_readings)  # (less padding in each stack)
    for group in _by_count(batched):
        k = max(w.n_readings for w in group)
        lm_xy, mask = pad_rows([w.lm_xy for w in group], k)
        z, _ = pad_rows([w.z for w in group], k)
        cs = [w.cos_sin for w in group if w.cos_sin is not None]
        ll = landmark_log_likelihood_batch(
            stack_poses([w.cloud.poses for w in group]),
            stack_rows([c[0] for c in cs]),
            stack_rows([c[1] for c in cs]),
            lm_xy,
            z,
            mask,
            [w.state.config.sensor for w in group],
        )
        for r, w in enumerate(group):
            w.ll = ll[r]


def _weigh_laser(work: list[_Work]) -> None:
    """The scan's log-likelihood ``w.laser_ll`` (N,) of each robot with a scan, a grid and
    ``config.laser`` (the likelihood field, :func:`~.laser_map.scan_log_likelihood`; per
    robot: one gather over particles × beams each). Beam skipping, where configured, acts
    once the cloud is trusted (nav2_amcl: once it has converged)."""
    for w in work:
        st, scan = w.state, w.scan
        cfg = st.config.laser
        if scan is None or cfg is None or st.laser_map is None:
            continue
        ll, n_beams = scan_log_likelihood(
            st.laser_map, w.cloud.poses, scan, cfg, converged=st.trusted
        )
        if n_beams > 0:
            w.laser_ll, w.laser_beams = ll, n_beams


def _weigh_unseen(work: list[_Work]) -> None:
    """The negative information of each frame whose strategy asks (``w.unseen_ll``): the
    landmarks a particle expects in view that the frame read none of, the landmarks its
    readings name (every candidate of an ambiguous one, the discounted ones too) and those
    its agreement tallies call disagreeing left out. A step without a frame of the landmark
    sensor (``observed`` False) has none."""
    for w in work:
        cfg = w.state.config
        if cfg.unseen is None or w.cos_sin is None or not w.readings.observed:
            continue
        landmarks = w.state.landmarks
        read = np.zeros(landmarks.xy.shape[0], dtype=bool)
        named = w.readings.index
        read[named[(named >= 0) & (named < read.shape[0])]] = True
        ag = w.state.agreement
        if ag is not None and ag.any_disagreeing:
            read |= ag.discounted(landmarks.ids)
        w.unseen_ll = unseen_log_likelihood(
            w.cloud.poses, w.cos_sin, landmarks.xy, read, cfg.sensor, cfg.unseen
        )


def _weigh_beacons(work: list[_Work]) -> None:
    """The beacon likelihood ``w.beacon_ll`` (N,) of the robots whose strategy uses it:
    batched where the beacons near a robot's particles are IR discs, else per robot."""
    todo = [w for w in work if w.state.config.beacon_likelihood and len(w.state.beacons) > 0]
    alone = [w for w in todo if w.raw_detections is not None]  # (a disagreeing beacon: below)
    todo = [w for w in todo if w.raw_detections is None]
    for group in _by_count(todo):
        if len(group) == 1:  # (the kernel's own setup costs more than it saves)
            alone.extend(group)
            continue
        ll = ir_beacon_log_likelihood_batch(
            stack_poses([w.cloud.poses for w in group]),
            [w.state.beacons for w in group],
            [w.detections.detected for w in group],
            [w.state.config.ir for w in group],
        )
        if ll is None:
            alone.extend(group)
            continue
        for r, w in enumerate(group):
            w.beacon_ll = ll[r]
    for w in alone:
        cfg = w.state.config
        beacons, det = w.state.beacons, w.detections
        kept = None if w.state.agreement is None else w.state.agreement.beacon_keep(beacons)
        if kept is not None:  # a disagreeing beacon is no evidence
            beacons = kept[0]
            det = BeaconReadings(detected=det.detected[kept[1]], rssi=det.rssi[kept[1]])
        w.beacon_ll = beacon_log_likelihood(
            w.cloud.poses[:, :2],
            beacons,
            det.detected,
            det.rssi,
            ir=cfg.ir,
            radio=cfg.radio,
            box=_box(w),
        )


def _explain(work: list[_Work]) -> None:
    """Which readings the best particle explains (``w.tight``, batched over the robots
    whose strategy asks)."""
    todo = [
        w
        for w in work
        if w.z.shape[0] > 0
        and (w.state.config.reset_after_frames > 1 or w.state.config.respread_yields_to_landmarks)
    ]
    if not todo:
        return
    best, lms, zs = [], [], []
    for w in todo:
        best.append(w.cloud.poses[int(np.argmax(w.ll))])
        lms.append(w.lm_xy)
        zs.append(w.z)
    k = max(z.shape[0] for z in zs)
    lm_xy, _ = pad_rows(lms, k)
    z, _ = pad_rows(zs, k)
    sensors = [w.state.config.sensor for w in todo]
    tight = explained_by_pose_batch(stack_rows(best), lm_xy, z, sensors)
    for r, w in enumerate(todo):
        w.tight = tight[r, : zs[r].shape[0]]


def _observe(w: _Work) -> None:
    """The fit of the readings, what the cloud explains, the streaks and trust, and the
    beacon likelihood: the step's log-likelihood ``w.ll`` before tempering."""
    st, cfg = w.state, w.state.config
    poses, ll, z, lm_xy, reading = w.cloud.poses, w.ll, w.z, w.lm_xy, w.reading
    gated, held_reset = 0, False
    fit: float | None = None
    explained, surprising, n_fit = True, False, 0
    if z.shape[0] > 0:
        n_readings = w.n_readings
        explained = True
        if cfg.reset_after_frames > 1 or cfg.respread_yields_to_landmarks:
            tight = w.tight
            assert tight is not None
            either = tight
            prior = None
            if not tight.all():  # the cloud's Gaussian may explain what its best particle does not
                prior = estimate_weighted(poses, np.exp(w.cloud.log_w), cos_sin=w.cos_sin)
                either = tight.copy()
                either[~tight] = explained_by_gaussian(
                    prior.mean, prior.cov, lm_xy[~tight], z[~tight], cfg.sensor
                )
                loose = either & ~tight
                if (
                    cfg.joint_gate
                    and reading is None
                    and np.unique(w.index[loose]).size >= 2
                    and not jointly_explained_by_gaussian(
                        prior.mean, prior.cov, lm_xy[loose], z[loose], cfg.sensor
                    )
                ):
                    either = tight
            trusted = st.trusted
            explained = injection.frame_explained(
                st, w.index, tight, either, reading, n_readings=n_readings
            )
            ag = st.agreement
            if ag is not None and reading is None:
                ll, gated, held_reset = _agree(w, ag, either, ll, prior, trusted=trusted)
                held_reset = held_reset and not explained
                z, n_readings = w.z, w.n_readings
        fit = observation_fit(ll, n_readings, cfg.sensor, measured_range=z[:, 0], reading=reading)
        surprising, n_fit = not explained and not held_reset, n_readings
    if w.laser_ll is not None:
        ll = ll + w.laser_ll
        fit, explained, surprising = _observe_scan(w, fit, n_fit, explained, surprising)
    if fit is not None:
        w.fit = fit
        w.explained = explained
        injection.note_fit(st, fit, surprising=surprising)
    if st.agreement is not None:
        w.summary = st.agreement.summary(
            discounted=0 if w.held is None else int(w.held[0].shape[0]),
            gated=gated,
            held_reset=held_reset,
        )
    if w.beacon_ll is not None:
        ll = ll + w.beacon_ll
    if w.unseen_ll is not None:
        ll = ll + w.unseen_ll
    w.ll = ll


def _observe_scan(
    w: _Work, fit: float | None, n_fit: int, explained: bool, surprising: bool
) -> tuple[float, bool, bool]:
    """Count the scan in as a frame of readings, the landmark frame's way: its fit
    (:func:`~.laser_map.scan_fit` of the particle the scan likes best) joins the landmark
    readings' as a per-reading geometric mean (each beam one reading); the frame is
    explained when the landmark readings are (if any) and at least half of the used
    beams end near a wall from that particle; a scan that is not explained makes the
    frame surprising. A particle that explains the scan earns the cloud's trust (as one
    that explains a landmark frame does, :func:`~.injection.frame_explained`). Beams are
    not tracked one by one (the landmark frame's per-landmark streaks): a beam is no
    identity, and the one that hits a person now is another beam next step.

    Returns (fit, explained, surprising) of the whole frame."""
    st, cfg = w.state, w.state.config
    assert w.laser_ll is not None and cfg.laser is not None and st.laser_map is not None
    assert w.scan is not None
    best = w.cloud.poses[int(np.argmax(w.laser_ll))]
    scan_q, scan_ok, tight = scan_fit(st.laser_map, best, w.scan, cfg.laser)
    st.trusted = st.trusted or tight
    k = w.laser_beams
    if fit is None:
        joint = scan_q
    else:
        joint = float(np.exp((n_fit * np.log(fit) + k * np.log(scan_q)) / (n_fit + k)))
    return joint, explained and scan_ok, surprising or not scan_ok


def _agree(
    w: _Work,
    ag: agreement_.AgreementState,
    either: BoolArray,
    ll: FloatArray,
    prior: PoseEstimate | None,
    *,
    trusted: bool,
) -> tuple[FloatArray, int, bool]:
    """Count the frame into the robot's agreement tallies ``ag`` and gate out a single
    reading the frame's other landmarks contradict (:func:`~.agreement.judge_frame`): the
    log-likelihood (N,) without the gated rows (``w.index``, ``w.z``, ``w.lm_xy`` lose
    them too), how many were gated, and whether the frame falls short of re-seeding a
    trusted cloud."""
    st, cfg, cloud = w.state, w.state.config, w.cloud
    poses, landmarks = cloud.poses, st.landmarks
    ids = landmarks.ids[w.index]
    best = poses[int(np.argmax(ll))]
    held = None
    if w.held is not None:  # disagreeing landmarks: still compared with the belief
        rows, hz = w.held
        held_ok = explained_by_pose_batch(
            best[None], landmarks.xy[rows][None], hz[None], [cfg.sensor]
        )[0]
        if not held_ok.all():
            if prior is None:
                prior = estimate_weighted(poses, np.exp(cloud.log_w), cos_sin=w.cos_sin)
            held_ok[~held_ok] = explained_by_gaussian(
                prior.mean, prior.cov, landmarks.xy[rows][~held_ok], hz[~held_ok], cfg.sensor
            )
        held = (landmarks.ids[rows], held_ok, hz)
    det = w.raw_detections if w.raw_detections is not None else w.detections
    gate, held_reset = agreement_.judge_frame(
        ag,
        ids,
        either,
        held=held,
        trusted=trusted,
        beacons=st.beacons,
        detected=det.detected,
        poses=poses,
        log_w=cloud.log_w,
        z=w.z,
        best=best,
        sensor=cfg.sensor,
        box=_box(w) if det.detected.any() else None,  # (read only for a detection)
    )
    if gate is None:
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


def _temper(work: list[_Work]) -> None:
    """Temper the likelihood where the strategy asks and the full one would leave the ESS
    below its fraction (:func:`~.tempering.tempered`: the ESS at β = 1 is batched, the
    search for β runs per robot); the step's unnormalized log-weights ``w.log_w``."""
    todo = [w for w in work if w.state.config.temper_ess_fraction is not None and w.fit is not None]
    for group in _by_count(todo):
        log_w = stack_rows([w.cloud.log_w for w in group])
        ll = stack_rows([w.ll for w in group])
        finite = np.asarray(np.isfinite(ll).all(axis=1) & np.isfinite(log_w).all(axis=1))
        lw = log_w + ll  # (β = 1)
        lw = lw - lw.max(axis=1)[:, None]
        weights = np.exp(lw)
        ess = weights.sum(axis=1) ** 2 / np.vecdot(weights, weights)
        for r, w in enumerate(group):
            w.ll = tempered(
                w.ll,
                w.cloud.log_w,
                w.cloud.poses,
                w.state.config,
                ess_full=ess[r],
                finite=bool(finite[r]),
                box=_known_box(w),
            )
    for w in work:
        w.prior_log_w = w.cloud.log_w
        w.log_w = w.cloud.log_w + w.ll


def _normalize(work: list[_Work]) -> None:
    """Normalize the log-weights (batched); a cloud whose weights are all zero, NaN or
    +inf starts over (re-seeded)."""
    finite = []
    for w in work:
        if np.isfinite(w.log_w.max()):
            finite.append(w)
        else:  # a NaN or +inf weight, or every particle ruled out: start over
            w.reseeded = w.reseeded or "non-finite or all-zero weights"
            w.cloud, w.initialized = beacon_strategy.initialize(w.state, w.detections)
            w.cos_sin, w.fit = None, None
    for group in _by_count(finite):
        log_w = normalize_log_weights_batch(stack_rows([w.log_w for w in group]))
        weights = np.exp(log_w)
        ess = 1.0 / np.vecdot(weights, weights)
        for r, w in enumerate(group):
            w.cloud.log_w, w.w, w.ess = log_w[r], weights[r], float(ess[r])
            w.normalized = True
    for w in work:
        if not w.normalized:
            w.w = np.exp(w.cloud.log_w)
            w.ess = 1.0 / float(np.dot(w.w, w.w))
            w.normalized = True


def _weigh_clusters(w: _Work) -> None:
    """Set a clustered belief's cluster totals by their best particles' fit at the
    comparison resolution (:func:`~.clusters.reweigh_clusters`), on a step with landmark
    readings."""
    cloud, cc = w.cloud, w.state.config.clusters
    if cc is None or w.fit is None or w.prior_log_w is None:
        return
    poses = cloud.poses
    if w.prior_log_w.shape[0] != poses.shape[0]:
        return  # (re-seeded in this step)
    w.clustered = cluster_labels(poses, cc)
    labels, n = w.clustered
    if n < 2:
        return
    sensor = comparison_sensor(w.state.config.sensor, cc)
    if w.reading is None:
        score = log_likelihood(poses, w.lm_xy, w.z, sensor, cos_sin=w.cos_sin)
    else:
        score = mixture_log_likelihood(poses, w.lm_xy, w.z, w.reading, sensor, cos_sin=w.cos_sin)[0]
    if w.beacon_ll is not None:
        score = score + w.beacon_ll
    if w.laser_ll is not None:
        score = score + w.laser_ll
    prior = np.exp(normalize_log_weights(w.prior_log_w))
    new = reweigh_clusters(prior, w.w, labels, n, score)
    if new is not w.w:
        with np.errstate(divide="ignore"):
            cloud.log_w = np.log(new)
        w.w, w.ess = new, 1.0 / float(np.dot(new, new))


def _weigh_evidence(w: _Work) -> None:
    """Sum the step's beacon detections that the cloud (before the step's readings)
    contradicts (:mod:`.beacon_evidence`): ``w.contradicted``."""
    st, cfg = w.state, w.state.config
    ev = cfg.beacon_evidence
    if ev is None or len(st.beacons) == 0 or w.initialized is not None:
        return
    if not st.beacon_evidence and not w.detections.detected.any():
        return
    w.contradicted = beacon_evidence.update(
        st.beacon_evidence,
        w.cloud.poses[:, :2],
        w.cloud.log_w,
        st.beacons,
        w.detections.detected,
        w.detections.rssi,
        ir=cfg.ir,
        radio=cfg.radio,
        config=ev,
        box=_box(w) if w.detections.detected.any() else _known_box(w),
    )


def _plan_recovery(w: _Work) -> None:
    """How many particles to replace (sensor resetting, augmented MCL,
    :func:`~.injection.injection_count`; a competing hypothesis where the beacons
    contradict the cloud, :mod:`.beacon_evidence`): ``w.n_inject``."""
    w.n_inject = injection.injection_count(w.state, w.fit)
    ev = w.state.config.beacon_evidence
    if w.contradicted >= 0 and ev is not None:
        w.n_inject = max(w.n_inject, round(ev.inject_fraction * w.state.config.n_particles))


def _resample(work: list[_Work]) -> None:
    """Resample (Table 1, second loop), with injection where asked; systematic resampling
    of robots of one particle count to one target count is batched."""
    batched: list[tuple[_Work, float]] = []
    for w in work:
        st, cfg, cloud = w.state, w.state.config, w.cloud
        if cfg.clusters is not None and _resample_clustered(w):
            continue
        poses, weights = cloud.poses, w.w
        n, n_target = poses.shape[0], cfg.n_particles
        if w.n_inject > 0:  # fewer (none) when the readings contradict the beacons
            new = _injected(w, w.n_inject)
            w.n_inject = new.shape[0]
            if w.n_inject > 0:
                keep_idx = systematic_resample(weights, n_target - w.n_inject, st.rng)
                cloud.poses = as_particles(np.concatenate([poses[keep_idx], new]))
                cloud.log_w = np.full(n_target, -np.log(n_target))
                w.cos_sin, w.resampled = None, True
                continue
        if w.ess < cfg.resample_ess_fraction * n:
            w.resampled = True
            if cfg.kld is not None:
                idx = kld_resample(poses, weights, n_target, cfg.kld, st.rng)
                _gathered(w, np.take(poses.T, idx, axis=1), idx)  # (4x cheaper than [:, idx])
            else:
                batched.append((w, st.rng.random()))
    for group in stacks(
        batched, lambda t: (t[0].cloud.poses.shape[0], t[0].state.config.n_particles)
    ):
        n_target = group[0][0].state.config.n_particles
        idx = systematic_resample_batch(
            stack_rows([w.w for w, _ in group]),
            n_target,
            np.array([u for _, u in group]),
        )
        for r, (w, _) in enumerate(group):
            _gathered(w, np.take(w.cloud.poses.T, idx[r], axis=1), idx[r])


LASER_RESET_OVERSAMPLE = 20
"""Candidates per injected particle when a scan picks them (:func:`_injected`)."""


def _injected(w: _Work, n: int) -> FloatArray:
    """The poses (M, 3), M <= n, that recovery injects (:func:`~.injection.injection_poses`).
    On a step whose scan was weighed and whose frame has no landmark reading (so the
    injection draws from a region: a detected beacon's disc or the free space), the scan
    picks them: :data:`LASER_RESET_OVERSAMPLE` × n candidates are drawn from the region and
    n resampled by the scan's likelihood (sensor resetting for a laser). Uniform poses in a
    1 m disc, headings uniform, put about one in a hundred thousand within a decimetre and
    a few degrees of the truth: under a likelihood field of decimetres, drawn blindly they
    die on the next scan whatever the beacon said."""
    st, cfg = w.state, w.state.config
    laser = cfg.laser
    if w.laser_ll is None or w.z.shape[0] > 0 or laser is None or st.laser_map is None:
        return injection.injection_poses(
            st, w.cloud, n, w.lm_xy, w.z, w.detections, reading=w.reading
        )
    assert w.scan is not None
    m = LASER_RESET_OVERSAMPLE * n
    candidates = injection.injection_poses(st, w.cloud, m, w.lm_xy, w.z, w.detections)
    if candidates.shape[0] == 0:
        return candidates
    ll, _ = scan_log_likelihood(st.laser_map, candidates, w.scan, laser)
    p = np.exp(ll - ll.max())
    idx = systematic_resample(p / p.sum(), n, st.rng)
    return as_particles(candidates[idx])


def _resample_clustered(w: _Work) -> bool:
    """Resample a belief of several hypotheses inside its clusters (:mod:`.clusters`), with
    injection where asked: the injected particles share the injected fraction of the
    weight, the clusters the rest. False if the belief is one cluster, which the ordinary
    (batched) path resamples: the clustered resampling of one cluster is the ordinary one."""
    st, cfg, cloud = w.state, w.state.config, w.cloud
    cc = cfg.clusters
    poses, weights = cloud.poses, w.w
    assert cc is not None
    n_target = cfg.n_particles
    labels, n = w.clustered if w.clustered is not None else cluster_labels(poses, cc)
    w.labels, w.n_clusters = labels, n
    if n == 1 and poses.shape[0] == n_target:
        return False
    if w.n_inject > 0:
        new = _injected(w, w.n_inject)
        w.n_inject = new.shape[0]
        if w.n_inject > 0:
            cloud.poses, cloud.log_w, w.labels = resample_with_injection(
                weights, labels, n, poses, new, n_target, st.rng, cc
            )
            w.n_clusters, w.cos_sin, w.resampled = n + 1, None, True
            return True
    if resampling_due(
        weights, labels, n, n_target=n_target, ess_fraction=cfg.resample_ess_fraction, config=cc
    ):
        idx, log_w, new_labels = clustered_resample(weights, labels, n, n_target, st.rng, cc)
        _gathered(w, np.take(poses.T, idx, axis=1), idx)
        cloud.log_w = log_w
        labels = new_labels
        w.resampled = True
    w.labels, w.n_clusters = labels, n
    return True


def _gathered(w: _Work, poses: FloatArray, idx: IntArray) -> None:
    """Install resampled particles ``poses`` (3, n) drawn by indices ``idx`` (n,) (np.take)."""
    cos_sin = w.cos_sin
    assert cos_sin is not None
    w.cloud.poses = np.ascontiguousarray(poses).T
    w.cloud.log_w = np.full(idx.shape[0], -np.log(idx.shape[0]))
    w.cos_sin = (cos_sin[0].take(idx), cos_sin[1].take(idx))


def _estimate(work: list[_Work]) -> None:
    """The estimate of each robot's set (batched), moved to its densest mode when the
    strategy says so (per robot)."""
    for group in _by_count(work):
        poses = stack_poses([w.cloud.poses for w in group])
        weights = stack_rows([_weights_now(w) for w in group])
        cached = [w.cos_sin for w in group if w.cos_sin is not None]
        if len(cached) == len(group):  # (they are exactly those of the headings)
            cos = stack_rows([c[0] for c in cached])
            sin = stack_rows([c[1] for c in cached])
        else:
            cos, sin = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        ests = estimate_batch(poses, weights, cos, sin)
        for r, (w, est) in enumerate(zip(group, ests, strict=True)):
            if w.labels is not None and w.n_clusters > 1:
                w.estimate = _report_modes(w, poses[r].T, weights[r], est)
            else:
                w.estimate = _report(w.state, w.cloud, est)
                w.modes = (Mode(mean=w.estimate.mean, cov=w.estimate.cov, weight=1.0),)


def _report(state: FilterState, cloud: Cloud, est: PoseEstimate) -> PoseEstimate:
    """The pose to report of one cloud (:func:`~.modes.report`); it becomes the mode
    estimate's anchor."""
    est = report(
        est, cloud.poses, cloud.log_w, mode_seeking=state.config.mode_estimate, anchor=state.anchor
    )
    state.anchor = est.mean
    return est


def _weights_now(w: _Work) -> FloatArray:
    """The normalized weights (N,) of the robot's set after resampling."""
    if not w.resampled:
        return w.w
    if w.state.config.clusters is not None:
        return np.exp(w.cloud.log_w)
    n = w.cloud.log_w.shape[0]
    return np.full(n, 1.0 / n)


def _report_modes(
    w: _Work, poses: FloatArray, weights: FloatArray, est: PoseEstimate
) -> PoseEstimate:
    """The estimate of a belief of several clusters (:func:`~.modes.report_modes`), with
    ``w.modes`` the reported mode first, then the others heaviest first."""
    cc = w.state.config.clusters
    assert cc is not None and w.labels is not None
    modes = modes_of(poses, weights, w.labels, w.n_clusters, cc)
    reported, w.modes = report_modes(
        modes, w.state.anchor, keep_within_m=3.0 * cc.cell_m, ess=est.ess
    )
    w.state.anchor = reported.mean
    return reported


def _apply_floor(w: _Work, cloud: Cloud, est: PoseEstimate, *, fresh: bool) -> PoseEstimate:
    """Count the step's evidence into the covariance floor (:mod:`.info_floor`) and, where
    a one-cluster cloud has collapsed past the floor at the reported pose, jitter the
    particles by the deficit and report it: the estimate with the deficit in its
    covariance. A fresh cloud (seeded, re-spread) starts the count over."""
    st, cfg = w.state, w.state.config
    fc = cfg.floor
    assert fc is not None
    counts = info_floor.count_readings(
        st.floor,
        est,
        n_landmarks=st.landmarks.xy.shape[0],
        index=w.index,
        lm_xy=w.lm_xy,
        z=w.z,
        reading=w.reading,
        sensor=cfg.sensor,
        config=fc,
        fresh=fresh,
    )
    if counts is None or w.n_clusters > 1 or float(counts.sum()) < fc.min_counts:
        return est
    k = beacon_strategy.detected_beacon(st, w.detections, near=est.mean) if len(st.beacons) else -1
    D = info_floor.floor_deficit(
        st.floor,
        est,
        st.landmarks.xy,
        counts,
        cfg.sensor,
        fc,
        disc_radius=float(st.beacons.radius[k]) if k >= 0 else None,
    )
    if D is None:
        return est
    cloud.poses, est = info_floor.widen(cloud.poses, est, D, st.rng)
    cloud.cos_sin = None
    return est


def _finish(w: _Work) -> StepResult:
    """The last guard, consistency control (b) and health: the robot's StepResult."""
    st, cfg, det = w.state, w.state.config, w.detections
    est = w.estimate
    assert est is not None
    cloud, reseeded, initialized, cos_sin = w.cloud, w.reseeded, w.initialized, w.cos_sin
    if not finite_estimate(est):  # a last guard: never report a non-finite pose
        reseeded = reseeded or "non-finite estimate"
        cloud, initialized = beacon_strategy.initialize(st, det)
        cos_sin = None
        n = cloud.log_w.shape[0]
        est = _report(st, cloud, estimate_weighted(cloud.poses, np.full(n, 1.0 / n)))
    cloud.cos_sin = cos_sin
    # --- (b) consistency control
    respread = beacon_strategy.consistency_control(
        cloud,
        st,
        est,
        det,
        n_inject=w.n_inject,
        landmarks_explained=w.fit is not None and w.explained,
        reseeded=reseeded is not None,
    )
    if cfg.floor is not None:
        fresh = initialized is not None or respread is not None
        est = _apply_floor(w, cloud, est, fresh=fresh)

    modes = (
        w.modes
        if w.modes and est is w.estimate
        else (Mode(mean=est.mean, cov=est.cov, weight=1.0),)
    )
    health = step_health(
        reseeded=reseeded is not None,
        position_std=est.position_std,
        fit=st.fit_ema,
        ess_fraction=est.ess / max(cloud.log_w.shape[0], 1),
        surprised=st.surprise_streak >= max(cfg.reset_after_frames, 1),
        modes=modes,
        explained=w.explained,
        config=cfg.health,
    )
    region = st.seeding.region
    if health is Health.LOST and cfg.lost_prior is not None and region is not None:
        est = lost_estimate(est, region[0], cfg.lost_prior)
        modes = (Mode(mean=est.mean, cov=est.cov, weight=1.0),)
    return StepResult(
        estimate=est,
        health=health,
        n_particles=int(cloud.log_w.shape[0]),
        fit=w.fit,
        initialized=initialized,
        respread=respread,
        reseeded=reseeded,
        injected=w.n_inject,
        contradicted=None if w.contradicted < 0 else st.beacons.ids[w.contradicted],
        resampled=w.resampled,
        modes=modes,
        agreement=w.summary,
    )
