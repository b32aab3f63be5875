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

import math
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
    return np.diag(_prior_diagonal(config))


def _prior_diagonal(config: FloorConfig) -> list[float]:
    """The diagonal of :func:`_prior_information` (the same floats)."""
    return [config.prior_std_m**-2, config.prior_std_m**-2, config.prior_std_rad**-2]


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


_REG_DIAGONAL = (1e-8, 1e-8, 1e-10)
_REG = np.diag(_REG_DIAGONAL)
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
        ok = _counted_fast(est.mean, est.cov, lm_xy, z, sensor, config)
        if ok is None:  # (a reading at the gate, or too many for floats: NumPy decides)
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
    exact: FloatArray | None = None
    seen: IntArray | None = None
    if counts.shape[0] <= FAST_MAX_ROWS:  # (a small map: in floats first, as it is)
        rough = _information_fast(est.mean, landmarks_xy, counts, sensor, memory.seed)
    else:
        seen = np.flatnonzero(counts > 1e-3)
        if seen.shape[0] <= FAST_MAX_ROWS:  # (a few landmarks counted: likewise)
            rough = _information_fast(
                est.mean, landmarks_xy[seen], counts[seen], sensor, memory.seed
            )
        else:
            exact = memory.seed + information(est.mean, landmarks_xy[seen], counts[seen], sensor)
            rough = exact.tolist()
    if disc_radius is not None and disc_radius > 0.0:
        rough[0][0] += 4.0 / disc_radius**2
        rough[1][1] += 4.0 / disc_radius**2
    if _surely_not_collapsed(rough, est.cov, config):
        return None  # (the usual step: the cloud is far wider than the floor)
    if exact is None:
        seen = np.flatnonzero(counts > 1e-3) if seen is None else seen
        exact = memory.seed + information(est.mean, landmarks_xy[seen], counts[seen], sensor)
    J = exact
    if disc_radius is not None:
        J = J + disc_information(disc_radius)
    return deficit(floor_covariance(J, config), est.cov, config)


FAST_MAX_ROWS = 16
"""Up to this many rows (readings to gate, landmarks to count), the floor's usual answers
are first found in Python floats (:func:`_counted_fast`, :func:`_surely_not_collapsed`): a
few rows cost more in NumPy calls than in arithmetic. They decide only where rounding
cannot change the answer; elsewhere NumPy does, as it always did, so the results are the
same floats."""


def _counted_fast(
    pose: FloatArray, cov: FloatArray, lm_xy: FloatArray, z: FloatArray,
    sensor: RangeBearingSensor, config: FloorConfig,
) -> BoolArray | None:  # fmt: skip
    """:func:`counted` in Python floats, or None where it might not agree: more than
    :data:`FAST_MAX_ROWS` readings, a landmark at the pose, a bearing innovation within
    1e-6 rad of ±π (where wrapping could flip its sign), an innovation covariance S that
    is nearly singular, or a normalized innovation within 1e-5 (relative) of the gate. The
    same formulas as :func:`normalized_innovations` in another order of rounding: each
    differs from NumPy's by far less than that margin."""
    if z.shape[0] > FAST_MAX_ROWS:
        return None
    px, py, pt = pose.tolist()
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = cov.tolist()
    sigma_r, per_m, var_b = sensor.sigma_range, sensor.sigma_range_per_m, sensor.sigma_bearing**2
    gate = config.gate_chi2
    out = []
    for (lx, ly), (zr, zb) in zip(lm_xy.tolist(), z.tolist(), strict=True):
        dx, dy = lx - px, ly - py
        q = dx * dx + dy * dy
        if not q > 1e-12:
            return None
        r = math.sqrt(q)
        h0, h1 = -dx / r, -dy / r  # H = [[h0, h1, 0], [g0, g1, -1]]
        g0, g1 = dy / q, -dx / q
        s00 = h0 * (c00 * h0 + c01 * h1) + h1 * (c10 * h0 + c11 * h1)
        s01 = h0 * (c00 * g0 + c01 * g1 - c02) + h1 * (c10 * g0 + c11 * g1 - c12)
        s10 = g0 * (c00 * h0 + c01 * h1) + g1 * (c10 * h0 + c11 * h1) - (c20 * h0 + c21 * h1)
        s11 = (
            g0 * (c00 * g0 + c01 * g1 - c02)
            + g1 * (c10 * g0 + c11 * g1 - c12)
            - (c20 * g0 + c21 * g1 - c22)
        )
        sr = math.hypot(sigma_r, per_m * zr)
        s00 += sr * sr
        s11 += var_b
        nu0 = zr - r
        nu1 = (zb - (math.atan2(dy, dx) - pt) + math.pi) % (2.0 * math.pi) - math.pi
        det = s00 * s11 - s01 * s10
        if not (abs(nu1) < math.pi - 1e-6 and det > 1e-8 * s00 * s11):
            return None
        d2 = (s11 * nu0 * nu0 - 2.0 * s01 * nu0 * nu1 + s00 * nu1 * nu1) / det
        if not abs(d2 - gate) > 1e-5 * (gate + abs(d2)):
            return None  # (NaN too)
        out.append(d2 <= gate)
    return np.array(out, dtype=bool)


def _information_fast(
    pose: FloatArray,
    lm_xy: FloatArray,
    counts: FloatArray,
    sensor: RangeBearingSensor,
    base: FloatArray,
) -> list[list[float]]:
    """``base`` (3, 3) plus :func:`information` of a few landmarks, those whose count is
    above 1e-3 (as :func:`floor_deficit` takes them), in Python floats (3 × 3 nested
    lists; rounded otherwise than NumPy's)."""
    px, py = float(pose[0]), float(pose[1])
    sigma_r, per_m = sensor.sigma_range, sensor.sigma_range_per_m
    var_b = sensor.sigma_bearing**2
    (j00, j01, j02), (_, j11, j12), (_, _, j22) = base.tolist()
    for (lx, ly), n in zip(lm_xy.tolist(), counts.tolist(), strict=True):
        if not n > 1e-3:
            continue
        dx, dy = lx - px, ly - py
        q = max(dx * dx + dy * dy, 1e-12)
        sr = math.hypot(sigma_r, per_m * math.sqrt(q))
        g_r = n / (q * sr * sr)
        g_b = n / var_b
        g_bq = g_b / q
        g_bqq = g_bq / q
        j00 += g_r * dx * dx + g_bqq * dy * dy
        j11 += g_r * dy * dy + g_bqq * dx * dx
        j01 += (g_r - g_bqq) * dx * dy
        j02 -= g_bq * dy
        j12 += g_bq * dx
        j22 += g_b
    return [[j00, j01, j02], [j01, j11, j12], [j02, j12, j22]]


def _cholesky3(
    a00: float, a10: float, a11: float, a20: float, a21: float, a22: float
) -> tuple[float, float, float, float, float, float] | None:
    """The lower Cholesky factor (l00, l10, l11, l20, l21, l22) of the symmetric 3 × 3
    matrix of lower triangle ``a``, or None unless it is clearly positive definite (a
    pivot not above 1e-12 of its diagonal entry, or not finite)."""
    if not (a00 > 0.0 and math.isfinite(a00)):
        return None
    l00 = math.sqrt(a00)
    l10 = a10 / l00
    l20 = a20 / l00
    p11 = a11 - l10 * l10
    if not (p11 > 1e-12 * a11 and math.isfinite(p11)):
        return None
    l11 = math.sqrt(p11)
    l21 = (a21 - l20 * l10) / l11
    p22 = a22 - l20 * l20 - l21 * l21
    if not (p22 > 1e-12 * a22 and math.isfinite(p22)):
        return None
    return l00, l10, l11, l20, l21, math.sqrt(p22)


def _lower_inverse(
    l00: float, l10: float, l11: float, l20: float, l21: float, l22: float
) -> tuple[float, ...]:
    """The inverse (i00, i10, i11, i20, i21, i22) of a lower triangular 3 × 3 matrix."""
    i00, i11, i22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    i10 = -l10 * i00 * i11
    i21 = -l21 * i11 * i22
    i20 = -(l20 * i00 + l21 * i10) * i22
    return i00, i10, i11, i20, i21, i22


def _surely_not_collapsed(J: list[list[float]], C: FloatArray, config: FloorConfig) -> bool:
    """Whether :func:`deficit` of the floor of information ``J`` (3 × 3 lists, without the
    weak prior) and the cloud's covariance ``C`` (3, 3) is certainly None, found in floats:
    the sum of the λ_i, trace(Cr⁻¹ P) = ‖Lc⁻¹ Lm⁻ᵀ‖²_F (Cr = Lc Lcᵀ the regularized C,
    P⁻¹ = Lm Lmᵀ = J + prior), a sum of squares that rounding moves by far less than the
    factor 2 asked of it here (at most half of ``ratio``; a tracking cloud is at about 3,
    the bench's at 0.03). False where that is not certain (or a factor is not clearly
    positive definite): then NumPy decides, as it always did."""
    p0, p1, p2 = _prior_diagonal(config)
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = C.tolist()
    r0, r1, r2 = _REG_DIAGONAL
    lc = _cholesky3(
        c00 + r0, 0.5 * (c10 + c01), c11 + r1, 0.5 * (c20 + c02), 0.5 * (c21 + c12), c22 + r2
    )
    lm = _cholesky3(J[0][0] + p0, J[1][0], J[1][1] + p1, J[2][0], J[2][1], J[2][2] + p2)
    if lc is None or lm is None:
        return False
    a00, a10, a11, a20, a21, a22 = _lower_inverse(*lc)
    b00, b10, b11, b20, b21, b22 = _lower_inverse(*lm)
    # X = Lc⁻¹ (Lm⁻¹)ᵀ: X_ij = Σ_k a_ik b_jk (both lower triangular); t = ‖X‖²_F
    x11 = a10 * b10 + a11 * b11
    x12 = a10 * b20 + a11 * b21
    x21 = a20 * b10 + a21 * b11
    x22 = a20 * b20 + a21 * b21 + a22 * b22
    t = (
        (a00 * b00) ** 2 + (a00 * b10) ** 2 + (a00 * b20) ** 2
        + (a10 * b00) ** 2 + x11 * x11 + x12 * x12
        + (a20 * b00) ** 2 + x21 * x21 + x22 * x22
    )  # fmt: skip
    return t <= 0.5 * config.ratio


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
