"""The tuning of :class:`~server.core.localizer.Localizer` (:class:`LocalizerConfig`) and the
strategy presets the experiments compare (:func:`config_for_strategy`; the strategies are
described in the :mod:`server.core.localizer` docstring)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np

from .agreement import AgreementConfig
from .beacon_evidence import BeaconEvidenceConfig
from .beacon_model import IrBeaconModel, RadioBeaconModel
from .clusters import ClusterConfig
from .health import HealthConfig
from .info_floor import FloorConfig
from .kld import KldConfig
from .landmark_model import RangeBearingSensor
from .laser_model import LikelihoodFieldConfig
from .motion import OdometryNoise
from .unseen import UnseenConfig

Strategy = Literal["none", "paper", "full"]
STRATEGIES: tuple[Strategy, ...] = ("none", "paper", "full")


@dataclass(frozen=True, kw_only=True)
class LocalizerConfig:
    """Every tunable of the filter. Defaults are the ``paper`` preset at 1000 particles."""

    n_particles: int = 1000
    odometry: OdometryNoise = field(default_factory=OdometryNoise)
    odometry_inflation: float = 1.0
    """The particles move with the odometry's covariance times this (its sigmas times the
    square root). 1: the declared sigmas. A cloud resampled every step holds fewer
    distinct poses than the belief it stands for, and so spreads less than the odometry
    does; and a stretch without landmarks ends wherever the odometry's random walk took
    it, its worst excursion over the stretch well past the 2 σ the cloud holds at its
    end. A little more spread than declared keeps the truth inside the cloud's tail."""
    sensor: RangeBearingSensor = field(default_factory=RangeBearingSensor)
    laser: LikelihoodFieldConfig | None = None
    """If set, a step's laser scan is weighed by the likelihood field of the filter's grid
    (:mod:`.laser_map`, :mod:`.laser_model`) and counts as a frame of readings, as a
    landmark frame does (see :mod:`server.core.batch`). None, or a filter without a grid:
    scans are ignored."""
    ir: IrBeaconModel = field(default_factory=IrBeaconModel)
    radio: RadioBeaconModel = field(default_factory=RadioBeaconModel)
    resample_ess_fraction: float = 0.5
    """Resample when ESS < this fraction of the particle count."""

    beacon_init: bool = True
    """(a) initialize inside a detected beacon's disc."""
    beacon_respread: bool = True
    """(b) consistency control: re-spread inside a detected beacon's scope."""
    respread_threshold: float = 0.5
    """(b) fires when position_std > respread_threshold × the beacon's radius."""
    respread_max_inside: float | None = None
    """If set, (b) also needs the cloud to contradict the detection: at most this fraction
    of the weight inside the beacon's scope (and no injection on the same step). None is
    the paper's rule."""

    beacon_likelihood: bool = False
    """Weight particles by beacon detections and non-detections."""
    augmented_mcl: bool = False
    alpha_slow: float = 0.001
    alpha_fast: float = 0.1
    sensor_resetting: bool = False
    reset_fit_threshold: float = float(np.exp(-6.0))
    """Sensor resetting replaces particles while the per-reading fit is below this."""
    max_reset_fraction: float = 0.5
    injection_min_support: float = 0.0
    """Sensor resetting from a frame of one reading draws nothing when less than this share
    of the reading's candidate poses is supported by the beacon cues (see
    :func:`sample_poses_from_readings`): a clutter reading that no pose inside the detected
    beacon's scope explains does not re-seed the cloud. Two or more readings are not
    checked: when they agree on a pose they overrule a (false) detection. 0 disables it."""
    reset_blur: tuple[float, float] | None = None
    """If set, ``(m, rad)``: sensor resetting weighs its candidate poses with the sensor
    blurred by these sigmas (:meth:`~.landmark_model.RangeBearingSensor.blurred`) instead of
    the sensor itself. With a sensor of millimetres the candidates' importance weights have
    an effective sample size of about one, and the injected particles are copies of the one
    candidate that happened to fall closest: one point of the ring that a single reading
    allows, or one of two mirror poses that ambiguous readings allow equally. Blurred, the
    injected set spans every pose the readings allow at that resolution, and the frames
    that follow (tempered, see ``temper_ess_fraction``) choose among them. None: the
    sensor's own sigmas (the published strategies)."""
    joint_gate: bool = False
    """Whether the readings that the cloud's Gaussian explains one by one (and its best
    particle does not) must also be explained *together*
    (:func:`~.recovery.jointly_explained_by_gaussian`) for the frame to count as
    explained: two or more landmarks that each fit a belief a metre wide from metres
    away, each by a different shift of the pose, say the belief is not where the robot
    is."""
    reset_after_frames: int = 1
    """Particles are injected (sensor resetting, augmented MCL) only once this many
    consecutive frames with readings were *surprising*: the best particle explains fewer
    than half of the frame's readings (each within the 99.9 % gate of the sensor noise).
    1 reacts to a single frame -- to one clutter reading too."""
    respread_after: int = 1
    """(b) fires only once its condition has held on this many consecutive steps."""
    respread_fraction: float = 1.0
    """(b) re-draws this fraction of the particles in the scope (the rest are resampled
    from the cloud); 1.0 is the paper's rule (all of them)."""
    temper_ess_fraction: float | None = None
    """If set, a step whose likelihood would leave an ESS below this fraction of the
    particles is tempered (progressive correction, Oudjane & Musso 2000): its
    log-likelihood is scaled by the β in (0, 1] that keeps the ESS at that fraction. A
    sensor of centimetres on a cloud of metres (after a stretch without landmarks)
    otherwise collapses the cloud onto the few particles nearest the truth, offset and
    over-confident; the readings of the next steps finish the correction."""
    temper_ess_fraction_diffuse: float | None = None
    """If set (above ``temper_ess_fraction``), the ESS fraction that tempering keeps
    instead on a step whose prior cloud is diffuse: its position spread (major axis) above
    ``diffuse_spread_m``. A cloud of metres read by a sensor of millimetres needs more
    steps to settle than a tracking cloud: kept at 5 % ESS, it coalesced onto one point of
    the ring a single reading allows, or onto one of two mirror poses, within about a
    second, and reported that point as certain; a tracking cloud tempered as much loses
    precision (on worlds 5000-5099, 50 % on every step: median error 0.081 m against 0.069
    m with 50 % only past 0.3 m of spread)."""
    diffuse_spread_m: float = 0.3
    """The prior spread (m) past which ``temper_ess_fraction_diffuse`` applies."""
    respread_yields_to_landmarks: bool = False
    """(b) does not fire on a step whose landmark readings the cloud explains."""
    kld: KldConfig | None = None
    clusters: ClusterConfig | None = None
    """If set, the belief is several hypotheses (:mod:`.clusters`): resampling draws inside
    each cluster of particles and keeps its weight, and every step reports the modes with
    a covariance that covers them all. None: one cloud, resampled as one (the published
    ``paper`` and ``none``, and ``full`` until the clustered belief is at least as good
    on every figure of ``bench worlds`` (not yet: see the README); :func:`with_clusters`
    turns it on)."""
    floor: FloorConfig | None = None
    """If set, an EKF's covariance run on the same evidence is a floor under the cloud's
    (:mod:`.info_floor`): where the cloud has collapsed past it, the deficit is added to
    the reported covariance and as jitter to the particles. None: the cloud alone."""
    agreement: AgreementConfig | None = None
    """If set, the readings' agreement with the belief is kept per landmark and per beacon
    (:mod:`.agreement`): a landmark or beacon that persistently disagrees is left out, a
    single reading the frame's other landmarks contradict is gated out, and a trusted
    cloud is re-seeded only when several landmarks or a beacon disagree with it. None: every
    reading counts as it comes (the published ``paper`` and ``none``)."""
    unseen: UnseenConfig | None = None
    """If set, a frame weighs each particle by the landmarks it expects in view and the
    frame did not read (:mod:`.unseen`, negative information). None: only what is read
    counts (the published ``paper`` and ``none``)."""
    beacon_evidence: BeaconEvidenceConfig | None = None
    """If set, beacon detections that the whole cloud contradicts are summed per beacon
    (:mod:`.beacon_evidence`), and a competing hypothesis is injected where the readings
    and the beacons agree once they outweigh a false detection. None: a detection far from
    every particle changes nothing (the published ``paper`` and ``none``)."""
    mode_estimate: bool = False
    """Report the mean of the densest mode instead of the global mean when spread."""
    lost_prior: float | None = None
    """If set, ε in (0, 1): a step whose health is ``lost`` reports its belief as the
    mixture of the cloud (weight 1 - ε) and the uniform prior over the seeding region
    (weight ε) -- the same pose, with the mixture's covariance about it, never narrower
    than the cloud's (:func:`~.health.lost_estimate`). A filter that says it is lost says so in its
    covariance too: the cloud it has is, by its own health, likely to be wrong, and a
    consumer that reads only the covariance (nav2 reads ``amcl_pose``'s) would otherwise
    take a tight cloud at the wrong place for a sure pose. The particles are not touched.
    ``full`` uses 0.5: on held-out generated worlds 70 % of ``lost`` steps are more than
    1 m off, and 0.1 left lost clouds 3 × their spread from the truth after a kidnap.
    None: the cloud's own covariance (the published ``paper`` and ``none``)."""
    health: HealthConfig = field(default_factory=HealthConfig)
    max_coordinate: float = 1e6
    """A particle with a coordinate (m; rad for the heading) larger than this in magnitude
    is invalid, as is a room or beacon reaching past it: far beyond any indoor map, and
    small enough that the cloud's covariance never overflows."""

    def __post_init__(self) -> None:
        if self.lost_prior is not None and not 0.0 < self.lost_prior < 1.0:
            raise ValueError(f"lost_prior must be in (0, 1) or None, got {self.lost_prior}")


def config_for_strategy(
    strategy: Strategy, n_particles: int, *, base: LocalizerConfig | None = None
) -> LocalizerConfig:
    """The preset for ``strategy`` (see the module docstring) with ``n_particles``."""
    cfg = replace(base or LocalizerConfig(), n_particles=n_particles)
    if strategy == "none":
        return replace(cfg, beacon_init=False, beacon_respread=False, beacon_likelihood=False)
    if strategy == "paper":
        return replace(cfg, beacon_init=True, beacon_respread=True, beacon_likelihood=False)
    if strategy == "full":
        return replace(
            cfg,
            beacon_init=True,
            beacon_respread=True,
            beacon_likelihood=True,
            augmented_mcl=True,
            sensor_resetting=True,
            mode_estimate=True,
            floor=FloorConfig(),
            respread_max_inside=0.5,
            reset_after_frames=3,
            joint_gate=True,
            odometry_inflation=1.25**2,
            respread_after=2,
            respread_fraction=0.5,
            respread_yields_to_landmarks=True,
            temper_ess_fraction=0.05,
            temper_ess_fraction_diffuse=0.5,
            injection_min_support=0.05,
            reset_blur=(0.1, float(np.deg2rad(2.0))),
            agreement=AgreementConfig(),
            beacon_evidence=BeaconEvidenceConfig(),
            lost_prior=0.5,
        )
    raise ValueError(f"unknown strategy {strategy!r}; expected one of {STRATEGIES}")


def with_clusters(
    config: LocalizerConfig, clusters: ClusterConfig | None = None
) -> LocalizerConfig:
    """``config`` holding several hypotheses (:mod:`.clusters`): the clusters report the
    modes, so the single cloud's mode-seeking estimate is off, and sensor resetting weighs
    its candidates with the sensor itself (``reset_blur`` None: on the symmetric world of
    ``tests/test_ambiguous_readings.py`` the blurred candidates left the truth's cluster
    0.05, 1.0 and 0.16 of the weight on seeds 0-2, against 0.2-0.5 without) and tempers
    every step alike (``temper_ess_fraction_diffuse`` None: a belief of two modes metres
    apart is "diffuse" on every step, and so tempered, its modes collapsed to one on seed
    1 there)."""
    return replace(
        config,
        clusters=clusters or ClusterConfig(),
        mode_estimate=False,
        reset_blur=None,
        temper_ess_fraction_diffuse=None,
    )
