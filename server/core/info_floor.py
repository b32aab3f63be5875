"""A floor under a particle cloud's covariance: what the readings so far can have taught.

A particle filter's cloud can be far tighter than its evidence allows. Two landmarks
0.18 m apart read from 6.5 m fix a robot's pose to an arc; the readings say almost nothing
about where on the arc it is, yet resampling step after step leaves the cloud on a few
ancestors at one point of it, 3 cm wide, wherever those happened to be (MRCLAM dataset 6,
robot 1: 2 m and 17° off with a reported spread of 0.03 m). Nothing in the cloud can tell
that it is over-confident: the spread it has lost is the spread it would need.

The floor is a second account of the same evidence: the Fisher information that the
recent readings carry about the pose, each landmark's readings counted (with a memory of
``memory_frames`` frames) and all of them linearized anew at the pose the filter reports
now, plus a detected beacon's disc as one position reading of its radius. Its inverse P is
the Cramér-Rao bound of the linearized problem: no consistent belief is narrower. (An
extended Kalman filter's covariance run beside the cloud is not: its linearization point
jumps with the cloud, and the information it took along one direction at the old point
is counted along another at the new one; measured: 2.2 m to 0.1 m along the arc above in
one step.) Where the cloud's covariance C is much smaller than P in some direction, the
cloud has collapsed further than the readings justify: :func:`deficit` is the part of P
that C lacks there, which the filter adds to the reported covariance and as jitter to its
particles (regularization, Musso, Oudjane and Le Gland 2001, with the bandwidth the
evidence sets rather than the cloud's own), so that the cloud again spans the poses the
readings allow and later readings can choose among them.

Frames and units: P (3, 3) over (x, y, θ), world frame, metres and radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .landmark_model import RangeBearingSensor, pose_jacobians
from .particles import PoseEstimate, position_spread
from .se2 import wrap_angle
from .types import BoolArray, FloatArray, IntArray

CHI2_2DOF_999 = 13.815510557964274
"""The 0.999 quantile of χ²(2): readings past it do not count as evidence."""


@dataclass(frozen=True, kw_only=True)
class FloorConfig:
    """When the cloud counts as collapsed, and how long the floor remembers."""

    ratio: float = 9.0
    """The cloud is collapsed along a direction where the floor's variance is more than
    this times the cloud's (a spread under a third of what the readings allow; at 4, a
    half, the floor also fired on clouds that were right to be that narrow and cost
    accuracy on generated worlds with beacons: 0.353 m against 0.285 m over worlds
    3000-3009)."""
    min_deficit_m: float = 0.05
    """A deficit of less than this (m of position std; the heading's in proportion, see
    ``min_deficit_rad``) is left alone: tracking clouds differ from the Gaussian by that
    much anyway."""
    min_deficit_rad: float = float(np.deg2rad(1.0))
    memory_frames: float = 200.0
    """Each landmark's readings count with a memory of this many frames that teach
    something (each such frame multiplies the counts by 1 - 1/memory_frames; a frame
    without a usable reading leaves them): the readings of one landmark are not
    independent forever (a biased landmark repeats its bias), and information taken at
    poses left behind is worth less at this one. (30 made the floor narrower than a
    cloud that had rightly integrated a few hundred frames, and it jittered good tracks.)"""
    min_counts: float = 10.0
    """The floor applies once the counted readings (their decayed counts, summed) reach
    this: before, it would be the weak prior more than evidence, and a cloud narrowed by
    evidence the floor does not count (beacon non-detections, a reading the gate
    refused) would be jittered by metres."""
    max_deficit_m: float = 1.0
    """At most this much position std is added in one step (the deficit scaled down to
    it): the floor widens a collapsed cloud, it never throws it across the room (a robot
    of the demo stack was jittered past 2 m, reported ``lost``, and its hand-over to
    another shard started over from the whole room)."""
    prior_std_m: float = 5.0
    prior_std_rad: float = float(np.pi)
    """A weak prior (std) so that P exists before any reading."""
    gate_chi2: float = CHI2_2DOF_999


def information(
    pose: FloatArray,
    lm_xy: FloatArray,
    counts: FloatArray,
    sensor: RangeBearingSensor,
) -> FloatArray:
    """Σ_l n_l H_lᵀ R_l⁻¹ H_l (3, 3): the information of ``counts`` (L,) readings of the
    landmarks ``lm_xy`` (L, 2) about a pose at ``pose`` (3,), each with the sensor's noise
    at the range it would be read from there (H is :func:`jacobian_measurement`'s)."""
    dx = lm_xy[:, 0] - pose[0]
    dy = lm_xy[:, 1] - pose[1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    # R is diagonal: J = Σ n (H_rᵀ H_r / σ_r² + H_bᵀ H_b / σ_b²), H_r = (-dx, -dy, 0) / r
    # and H_b = (dy / q, -dx / q, -1), written out (the 3 × 3 products of K small rows
    # cost more in NumPy calls than in arithmetic)
    g_r = counts / (q * sensor.range_sigmas(r) ** 2)
    g_b = counts / sensor.sigma_bearing**2
    g_bq = g_b / q
    g_bqq = g_bq / q
    xy = float(np.dot(g_r - g_bqq, dx * dy))
    J = np.empty((3, 3))
    J[0, 0] = np.dot(g_r, dx * dx) + np.dot(g_bqq, dy * dy)
    J[1, 1] = np.dot(g_r, dy * dy) + np.dot(g_bqq, dx * dx)
    J[2, 2] = np.sum(g_b)
    J[0, 1] = J[1, 0] = xy
    J[0, 2] = J[2, 0] = -np.dot(g_bq, dy)
    J[1, 2] = J[2, 1] = np.dot(g_bq, dx)
    return J


def disc_information(radius: float) -> FloatArray:
    """The information (3, 3) of a detection that puts the robot in a disc of ``radius``
    (m): a position reading of std radius/2 along x and y (a uniform disc's spread)."""
    if not radius > 0.0:
        return np.zeros((3, 3))
    return np.diag([4.0 / radius**2, 4.0 / radius**2, 0.0])


def _prior_information(config: FloorConfig) -> FloatArray:
    """The weak prior's information (3, 3): ``prior_std_m`` along x and y, ``prior_std_rad``
    of heading."""
    return np.diag([config.prior_std_m**-2, config.prior_std_m**-2, config.prior_std_rad**-2])


def seed_information(cov: FloatArray, config: FloorConfig) -> FloatArray:
    """What a freshly seeded cloud of covariance ``cov`` (3, 3) knows: its inverse, less
    the weak prior (so that a cloud seeded over the room knows nothing)."""
    reg = 0.5 * (cov + cov.T) + np.diag([1e-8, 1e-8, 1e-10])
    J = np.linalg.inv(reg) - _prior_information(config)
    vals, vecs = np.linalg.eigh(0.5 * (J + J.T))
    return np.asarray((vecs * np.maximum(vals, 0.0)) @ vecs.T)


def floor_covariance(J: FloatArray, config: FloorConfig) -> FloatArray:
    """The floor P (3, 3): the inverse of the information ``J`` (3, 3) and the weak prior."""
    P = np.linalg.inv(J + _prior_information(config))
    return np.asarray(0.5 * (P + P.T))


def normalized_innovations(
    pose: FloatArray,
    cov: FloatArray,
    lm_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
) -> FloatArray:
    """Each reading's normalized innovation squared (K,) under a belief N(``pose``,
    ``cov``): νᵀ S⁻¹ ν with ν = z - h(pose) (bearing wrapped) and S = H cov Hᵀ + R, R the
    sensor's at the measured range; χ²(2)-distributed when the belief and the sensor
    model are right. A landmark at the pose itself has no bearing: +inf.

    Args:
        pose: (3,) and cov: (3, 3), world frame; lm_xy: (K, 2) the landmarks read;
        z: (K, 2) the readings (range m, bearing rad, robot frame).
    """
    dx = lm_xy[:, 0] - pose[0]
    dy = lm_xy[:, 1] - pose[1]
    q = dx * dx + dy * dy
    ok = q > 1e-12
    r = np.sqrt(np.where(ok, q, 1.0))
    H = pose_jacobians(pose, lm_xy)
    S = H @ cov @ H.transpose(0, 2, 1) + sensor.reading_covariances(z[:, 0])
    nu0 = z[:, 0] - r
    nu1 = wrap_angle(z[:, 1] - (np.arctan2(dy, dx) - pose[2]))
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    d2 = (S[:, 1, 1] * nu0**2 - 2.0 * S[:, 0, 1] * nu0 * nu1 + S[:, 0, 0] * nu1**2) / det
    return np.where(ok, d2, np.inf)


def counted(
    pose: FloatArray, cov: FloatArray, lm_xy: FloatArray, z: FloatArray,
    sensor: RangeBearingSensor, config: FloorConfig,
) -> BoolArray:  # fmt: skip
    """Which readings (K,) count as evidence: those that a belief N(``pose``, ``cov``)
    explains within the gate (a misread or a clutter reading teaches nothing; a row of an
    ambiguous reading that names another candidate fails it too)."""
    return np.asarray(normalized_innovations(pose, cov, lm_xy, z, sensor) <= config.gate_chi2)


_REG = np.diag([1e-8, 1e-8, 1e-10])
"""Added to a cloud's covariance before it is whitened (a cloud of identical particles has
a singular one)."""


def deficit(P: FloatArray, C: FloatArray, config: FloorConfig) -> FloatArray | None:
    """What the cloud's covariance ``C`` (3, 3) lacks of the floor ``P`` (3, 3) where it
    has collapsed, or None where it has not.

    In the coordinates that whiten C, P's eigenvalues λ_i say how many times wider the
    evidence allows the belief to be along each direction; the directions with
    λ_i > ``ratio`` get (λ_i - 1) of C's variance there, mapped back: D (3, 3), PSD, with
    C + D equal to P along them. None if no direction is collapsed, or if D is below
    ``min_deficit_m`` and ``min_deficit_rad``."""
    # whiten C (regularized: a cloud of identical particles has a singular C)
    Cr = 0.5 * (C + C.T) + _REG
    # The λ_i are the eigenvalues of Cr⁻¹ P (all positive): none exceeds their sum, so a
    # cloud that is nowhere collapsed (a tracking one: the sum is about 3) costs one solve.
    if float(np.trace(np.linalg.solve(Cr, P))) <= config.ratio:
        return None
    vals, vecs = np.linalg.eigh(Cr)
    W = vecs / np.sqrt(vals)  # C^-1/2 = W Wᵀ-ish: Wᵀ C W = I
    Pw = W.T @ P @ W
    lam, U = np.linalg.eigh(0.5 * (Pw + Pw.T))
    over = lam > config.ratio
    if not over.any():
        return None
    B = np.linalg.inv(W.T)  # maps whitened coordinates back: B Bᵀ = C
    V = B @ U[:, over]
    D = (V * (lam[over] - 1.0)) @ V.T
    D = 0.5 * (D + D.T)
    pos = position_spread(D)
    head = float(np.sqrt(max(float(D[2, 2]), 0.0)))
    if pos < config.min_deficit_m and head < config.min_deficit_rad:
        return None
    if pos > config.max_deficit_m:
        D = D * (config.max_deficit_m / pos) ** 2
    return D


@dataclass(eq=False)
class FloorMemory:
    """What the floor has counted since the cloud was seeded (one robot's, mutable)."""

    counts: FloatArray | None = None
    """Per landmark row (L,), the decayed count of its readings that taught something;
    None until the first step after a seed."""
    seed: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))
    """The information (3, 3) the cloud was seeded with (its covariance, inverted)."""


def count_readings(
    memory: FloorMemory,
    est: PoseEstimate,
    *,
    n_landmarks: int,
    index: IntArray | None,
    lm_xy: FloatArray | None,
    z: FloatArray | None,
    reading: IntArray | None,
    sensor: RangeBearingSensor,
    config: FloorConfig,
    fresh: bool,
) -> FloatArray | None:
    """Count a step's readings into ``memory``: the counts (L,) once there are any, or
    None on a fresh cloud (seeded, re-spread), which starts the count over with its own
    covariance ``est.cov`` as what it knew (a cloud seeded at a given pose knows that
    pose).

    Args:
        est: The step's estimate (world frame), at which the readings are gated.
        n_landmarks: L, the rows of the landmark map.
        index: (K,) the map rows read; lm_xy: (K, 2) their positions; z: (K, 2) the
            readings (range m, bearing rad, robot frame); reading: (K,) or None, the rows
            of ambiguous readings (one counts where exactly one candidate fits).
    """
    counts = memory.counts
    if fresh or counts is None or counts.shape[0] != n_landmarks:
        memory.counts = np.zeros(n_landmarks)
        memory.seed = seed_information(est.cov, config)
        return None
    if z is not None and z.shape[0] > 0 and lm_xy is not None and index is not None:
        ok = counted(est.mean, est.cov, lm_xy, z, sensor, config)
        if reading is not None:  # an ambiguous reading counts where one candidate fits
            _, inverse = np.unique(reading, return_inverse=True)
            fits = np.bincount(inverse.reshape(-1), weights=ok.astype(np.float64))
            ok &= fits[inverse.reshape(-1)] == 1.0
        if ok.any():  # (a frame that teaches nothing leaves the memory as it is)
            counts *= 1.0 - 1.0 / config.memory_frames
            np.add.at(counts, index[ok], 1.0)
    return counts


def floor_deficit(
    memory: FloorMemory,
    est: PoseEstimate,
    landmarks_xy: FloatArray,
    counts: FloatArray,
    sensor: RangeBearingSensor,
    config: FloorConfig,
    *,
    disc_radius: float | None,
) -> FloatArray | None:
    """The deficit (3, 3) of the cloud's covariance ``est.cov`` under the floor of what
    ``memory`` has counted (``counts`` (L,) of the landmarks ``landmarks_xy`` (L, 2), the
    seed's information, and a detected beacon's disc of ``disc_radius`` m), or None where
    the cloud has not collapsed past it (:func:`deficit`)."""
    seen = np.flatnonzero(counts > 1e-3)
    J = memory.seed + information(est.mean, landmarks_xy[seen], counts[seen], sensor)
    if disc_radius is not None:
        J = J + disc_information(disc_radius)
    return deficit(floor_covariance(J, config), est.cov, config)


def widen(
    poses: FloatArray, est: PoseEstimate, D: FloatArray, rng: np.random.Generator
) -> tuple[FloatArray, PoseEstimate]:
    """Widen a collapsed cloud by the deficit ``D`` (3, 3): its particles ``poses`` (N, 3)
    jittered by N(0, D) (headings wrapped), and the estimate ``est`` with ``D`` added to
    its covariance (and its spreads)."""
    vals, vecs = np.linalg.eigh(D)
    root = vecs * np.sqrt(np.maximum(vals, 0.0))
    moved = poses + rng.standard_normal((poses.shape[0], 3)) @ root.T
    moved[:, 2] = wrap_angle(moved[:, 2])
    cov = est.cov + D
    return moved, replace(
        est,
        cov=cov,
        position_std=position_spread(cov),
        heading_std=float(np.sqrt(est.heading_std**2 + float(D[2, 2]))),
    )
