"""Recovery from a wrong or lost estimate: augmented MCL and sensor resetting.

Augmented MCL (Thrun, Burgard & Fox, *Probabilistic Robotics*, Table 8.3) tracks a slow
and a fast average of the measurement likelihood and injects random particles with
probability ``max(0, 1 - w_fast / w_slow)``. Here the "likelihood" is the per-reading
*fit* (see :func:`observation_fit`), which, unlike a raw product of densities, does not
change scale with the number of readings in view.

Sensor resetting (Lenser & Veloso 2000; Mixture-MCL, Thrun et al. 2001) draws new
particles from the poses that the current readings allow: one landmark seen at range r
and bearing b puts the robot on a circle of radius r around it with heading fixed by b;
a second reading (or a beacon's scope) picks the right arc. A reading of an ambiguous
landmark (several look alike) puts the robot on a circle around each of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .landmark_model import (
    RangeBearingSensor,
    group_log_mean_exp,
    group_rows,
    log_likelihood_matrix,
    measure,
    peak_log_likelihood,
    peak_log_likelihoods,
    pose_jacobians,
)
from .particles import uniform_headings
from .resampling import normalize_log_weights, systematic_resample
from .se2 import wrap_angle
from .stats import chi2_quantile
from .types import BoolArray, FloatArray, IntArray


def observation_fit(
    joint_log_likelihood: FloatArray,
    n_readings: int,
    sensor: RangeBearingSensor,
    *,
    measured_range: FloatArray | None = None,
    reading: IntArray | None = None,
) -> float:
    """Per-reading fit q in (0, 1] of the best particle to this step's readings.

    ``q = exp((max_i log p(z | x_i) - Σ_k log p_peak,k) / K)``: the geometric-mean ratio of
    the best particle's likelihood to the best one the readings can have. With a
    range-dependent range sigma (``sensor.sigma_range_per_m`` > 0) a reading's peak depends
    on its measured range: pass ``measured_range`` (M,) of the rows (and ``reading`` (M,)
    for ambiguous rows, see :func:`~.landmark_model.mixture_log_likelihood`: a reading's
    rows share its z, so its peak is their mean); without it every peak is
    :func:`~.landmark_model.peak_log_likelihood`'s. Near e^-1 to e^-3 when
    some particle sits at the true pose (each residual 1-2σ); about e^-12 for the paper's
    sensor when every reading falls on the uniform floor, i.e. when no particle explains
    them. Using the best particle rather than the weighted mean keeps q independent of
    the cloud's width, which after a landmark-free stretch is far wider than the sensor's
    noise although the cloud still holds the truth.
    """
    best = float(np.max(joint_log_likelihood))
    if measured_range is None or sensor.sigma_range_per_m == 0.0:
        peak = n_readings * peak_log_likelihood(sensor)
    else:
        rows = peak_log_likelihoods(sensor, measured_range)
        if reading is None:
            peak = float(rows.sum())
        else:
            order, starts, counts = group_rows(reading)
            peak = float((np.add.reduceat(rows[order], starts) / counts).sum())
    return float(np.exp((best - peak) / n_readings))


GATE_D2 = 13.8155
"""The 99.9 % quantile of the chi-square distribution with 2 degrees of freedom."""


def explained_by_pose(
    pose: FloatArray, landmarks_xy: FloatArray, z: FloatArray, sensor: RangeBearingSensor
) -> BoolArray:
    """Which readings (K, 2) one pose (3,) predicts within the 99.9 % gate of the sensor
    noise (:data:`GATE_D2`; each reading's range sigma at its measured range): (K,) bool."""
    return explained_by_pose_batch(pose[None], landmarks_xy[None], z[None], [sensor])[0]


def explained_by_pose_batch(
    poses: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensors: Sequence[RangeBearingSensor],
) -> BoolArray:
    """:func:`explained_by_pose` for R robots at once.

    Args:
        poses: (R, 3) one pose per robot (its best particle), world frame.
        landmarks_xy: (R, K, 2) each robot's matched landmarks, world frame (padded rows
            give values to ignore).
        z: (R, K, 2) its readings: range (m), bearing (rad, robot frame).
        sensors: R sensor models.

    Returns:
        (R, K) bool: which readings each pose predicts within the gate.
    """
    # z - measure(pose, landmarks_xy), per robot
    dx = landmarks_xy[..., 0] - poses[:, 0, None]
    dy = landmarks_xy[..., 1] - poses[:, 1, None]
    nu_r = z[..., 0] - np.hypot(dx, dy)
    nu_b = wrap_angle(z[..., 1] - wrap_angle(np.arctan2(dy, dx) - poses[:, 2, None]))
    first = sensors[0]
    if all(s is first or s == first for s in sensors):
        sr: FloatArray | float = first.range_sigmas(z[..., 0])
        sb: FloatArray | float = first.sigma_bearing
    else:
        sr = np.stack([s.range_sigmas(z[r, :, 0]) for r, s in enumerate(sensors)])
        sb = np.array([s.sigma_bearing for s in sensors])[:, None]
    d2 = (nu_r / sr) ** 2 + (nu_b / sb) ** 2
    return np.asarray(d2 <= GATE_D2)


def explained_by_gaussian(
    mean: FloatArray,
    cov: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
) -> BoolArray:
    """Which readings (K, 2) a Gaussian belief (``mean`` (3,), ``cov`` (3, 3)) predicts
    within the gate: innovation ν = z - h(mean) against S = H cov Hᵀ + R, R per reading
    (:meth:`~.landmark_model.RangeBearingSensor.reading_covariances`). (K,) bool.

    With :func:`explained_by_pose` of the cloud's best particle this tells which readings
    the cloud explains: the pose test serves a compact cloud, this one a cloud decimetres
    wide (after a stretch without landmarks no particle need sit within the sensor's
    centimetres of the truth, yet the belief holds it). A clutter reading or a misread is
    one unexplained reading among explained ones; a cloud that explains none of a frame's
    readings is not where the robot is.
    """
    nu, H = _innovations(mean, landmarks_xy, z)
    S = H @ cov @ H.transpose(0, 2, 1) + sensor.reading_covariances(z[:, 0])
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
    d2 = (
        S[:, 1, 1] * nu[:, 0] ** 2
        - 2.0 * S[:, 0, 1] * nu[:, 0] * nu[:, 1]
        + S[:, 0, 0] * nu[:, 1] ** 2
    ) / np.maximum(det, 1e-300)
    return np.asarray(d2 <= GATE_D2)


def _innovations(
    mean: FloatArray, landmarks_xy: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The readings' innovations ν = z - h(mean) (K, 2), bearing wrapped, and the
    measurement's Jacobians at ``mean`` (K, 2, 3) (:func:`~.landmark_model.pose_jacobians`)."""
    nu = z - measure(mean, landmarks_xy)
    nu[:, 1] = wrap_angle(nu[:, 1])
    return nu, pose_jacobians(mean, landmarks_xy)


def jointly_explained_by_gaussian(
    mean: FloatArray,
    cov: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    *,
    mass: float = 0.999,
) -> bool:
    """Whether a Gaussian belief (``mean`` (3,), ``cov`` (3, 3)) predicts the readings
    (K, 2) *together*: the stacked innovation ν (2K,) against S = H cov Hᵀ + R (2K × 2K)
    within the ``mass`` quantile of χ²(2K).

    :func:`explained_by_gaussian` asks each reading alone, and a belief a metre wide
    explains every reading alone from metres away: each needs the pose to have moved a
    different way, which the one pose cannot do. Together they are one question about
    the pose. S⁻¹ by the Woodbury identity: R⁻¹ − R⁻¹H (cov⁻¹ + HᵀR⁻¹H)⁻¹ HᵀR⁻¹, with
    cov regularized (a cloud collapsed in heading is still a Gaussian)."""
    k = z.shape[0]
    nu, H = _innovations(mean, landmarks_xy, z)
    R = sensor.reading_covariances(z[:, 0])
    Ri = np.linalg.inv(R)  # (K, 2, 2)
    RiH = Ri @ H  # (K, 2, 3)
    Rinu = np.einsum("kij,kj->ki", Ri, nu)  # (K, 2)
    HtRiH = np.einsum("kia,kib->ab", H, RiH)
    HtRinu = np.einsum("kia,ki->a", H, Rinu)
    P = cov + np.diag([1e-6, 1e-6, 1e-8])
    M = np.linalg.inv(P) + HtRiH
    d2 = float(np.einsum("ki,ki->", nu, Rinu) - HtRinu @ np.linalg.solve(M, HtRinu))
    return d2 <= _chi2_gate(mass, 2 * k)


_CHI2_GATES: dict[tuple[float, int], float] = {}


def _chi2_gate(mass: float, dof: int) -> float:
    """χ²(dof)'s ``mass`` quantile, computed once per pair (a bisection)."""
    key = (mass, dof)
    gate = _CHI2_GATES.get(key)
    if gate is None:
        gate = _CHI2_GATES[key] = chi2_quantile(mass, dof)
    return gate


@dataclass
class AugmentedMcl:
    """Slow/fast fit averages; :meth:`update` returns the injection fraction.

    Thrun's rule injects ``max(0, 1 - w_fast/w_slow)``, which with a noisy per-step fit
    trickles random particles in all the time. Here the ratio must fall below
    ``ratio_threshold`` first: the fraction is ``max(0, 1 - (w_fast/w_slow)/ratio_threshold)``
    (``ratio_threshold = 1`` gives Thrun's rule).
    """

    alpha_slow: float = 0.001
    alpha_fast: float = 0.1
    ratio_threshold: float = 0.5
    w_slow: float = 0.0
    w_fast: float = 0.0

    def update(self, fit: float) -> float:
        if self.w_slow == 0.0:
            self.w_slow = self.w_fast = fit
        else:
            self.w_slow += self.alpha_slow * (fit - self.w_slow)
            self.w_fast += self.alpha_fast * (fit - self.w_fast)
        if self.w_slow <= 0.0:
            return 0.0
        return max(0.0, 1.0 - (self.w_fast / self.w_slow) / self.ratio_threshold)


def reading_candidates(
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    n_candidates: int,
    rng: np.random.Generator,
    *,
    reading: IntArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Candidate poses (M, 3) drawn from the readings, with importance log-weights (M,).

    landmarks_xy: (K, 2) the map landmark of each reading; z: (K, 2) (range, bearing).
    Each candidate picks one reading k at random (the *anchor*), perturbs its range and
    bearing by the sensor noise (the range sigma at its measured range) and a uniform
    world bearing phi, which gives the position ``l_k - r (cos phi, sin phi)`` and the
    heading ``phi - b``. In pose space that proposal has density ``(1/K) Σ_k p(z_k | x) /
    (2π r_k)`` (the Jacobian of (r, phi, b) → (x, y, theta) is r), so the importance weight
    towards ``Π_k p(z_k | x)`` is

        log w = Σ_k log p(z_k | x) - logsumexp_k(log p(z_k | x) - log r_k)   (+ const).

    With one reading the weights are uniform. The caller may add log-weights for other
    cues (a beacon's scope, the room) before normalizing and resampling.

    Ambiguous landmarks: with ``reading`` (K,), rows sharing a value are the C_g candidate
    landmarks of one reading g (G readings in all), whose likelihood is the mixture
    ``m_g(x) = (1/C_g) Σ_{c∈g} p(z_c | x, l_c)``. A candidate then picks a reading g
    uniformly, one of its rows c uniformly, and proceeds from l_c as above, so the
    proposal density is ``(1/G) Σ_g (1/C_g) Σ_{c∈g} p(z_c | x, l_c) / (2π r_c)``
    (``= (1/2πG) Σ_g m_g(x) / r_g`` when a reading's rows share z), and the weight towards
    ``Π_g m_g(x)`` is

        log w = Σ_g log m_g(x) - logsumexp_rows(log p(z_c | x, l_c) - log r_c - log C_g(c))

    (+ const). Every value distinct is the case above (and draws exactly as it does).
    """
    if reading is not None:
        order, starts, counts = group_rows(reading)
        if starts.shape[0] < reading.shape[0]:
            return _ambiguous_candidates(
                landmarks_xy[order], z[order], starts, counts, sensor, n_candidates, rng
            )
    k = z.shape[0]
    poses = _poses_from_anchors(landmarks_xy, z, rng.integers(0, k, size=n_candidates), sensor, rng)
    if k == 1:
        return poses, np.zeros(n_candidates)
    llm = log_likelihood_matrix(poses, landmarks_xy, z, sensor)
    log_proposal = llm - np.log(np.maximum(z[:, 0], 1e-3))
    mx = log_proposal.max(axis=1)
    log_proposal_sum = mx + np.log(np.exp(log_proposal - mx[:, None]).sum(axis=1))
    return poses, llm.sum(axis=1) - log_proposal_sum


def _ambiguous_candidates(
    landmarks_xy: FloatArray,
    z: FloatArray,
    starts: IntArray,
    counts: IntArray,
    sensor: RangeBearingSensor,
    m: int,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """:func:`reading_candidates` for rows sorted by reading (see :func:`group_rows`)."""
    g = rng.integers(0, starts.shape[0], size=m)
    anchor = starts[g] + rng.integers(0, counts[g])
    poses = _poses_from_anchors(landmarks_xy, z, anchor, sensor, rng)
    if starts.shape[0] == 1:
        return poses, np.zeros(m)
    llm = log_likelihood_matrix(poses, landmarks_xy, z, sensor)
    row_count = np.repeat(counts, counts)
    log_proposal = llm - np.log(np.maximum(z[:, 0], 1e-3)) - np.log(row_count)
    mx = log_proposal.max(axis=1)
    log_proposal_sum = mx + np.log(np.exp(log_proposal - mx[:, None]).sum(axis=1))
    return poses, group_log_mean_exp(llm, starts, counts).sum(axis=1) - log_proposal_sum


def _poses_from_anchors(
    landmarks_xy: FloatArray,
    z: FloatArray,
    anchor: IntArray,
    sensor: RangeBearingSensor,
    rng: np.random.Generator,
) -> FloatArray:
    """Poses (M, 3), one from each anchor row (M,) of the readings: its range and bearing
    perturbed by the sensor noise (the range sigma at its measured range) and a uniform
    world bearing phi from the robot to the row's landmark give the position
    ``l - r (cos phi, sin phi)`` and the heading ``phi - b``."""
    m = anchor.shape[0]
    r_z = z[anchor, 0]
    r = np.maximum(r_z + sensor.range_sigmas(r_z) * rng.standard_normal(m), 0.0)
    b = z[anchor, 1] + sensor.sigma_bearing * rng.standard_normal(m)
    phi = uniform_headings(m, rng)  # world bearing from robot to landmark
    poses = np.empty((m, 3))
    poses[:, 0] = landmarks_xy[anchor, 0] - r * np.cos(phi)
    poses[:, 1] = landmarks_xy[anchor, 1] - r * np.sin(phi)
    poses[:, 2] = wrap_angle(phi - b)
    return poses


def sample_poses_from_readings(
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    n: int,
    rng: np.random.Generator,
    *,
    extra_log_weight: Callable[[FloatArray], FloatArray] | None = None,
    n_candidates: int = 4096,
    reading: IntArray | None = None,
    min_support: float = 0.0,
) -> FloatArray:
    """Draw n poses (n, 3) from ``p(x | z) ∝ p(z | x)`` under a uniform prior.

    ``extra_log_weight(candidates (M, 3)) -> (M,)`` adds other cues (e.g. the scope of a
    detected beacon, or -inf outside the room). ``reading``: which rows are hypotheses of
    one reading (see :func:`reading_candidates`).

    ``min_support``: the share of the readings' candidates that the other cues support,
    ``Σ q·e^extra / Σ q`` (the cues are log-probabilities, at most about 0), below which
    the readings contradict those cues (a clutter reading far from a detected beacon's
    scope): then no pose is drawn and a (0, 3) array is returned.
    """
    poses, log_q = reading_candidates(landmarks_xy, z, sensor, n_candidates, rng, reading=reading)
    if extra_log_weight is not None:
        extra = extra_log_weight(poses)
        if min_support > 0.0:
            q = np.exp(normalize_log_weights(log_q))
            support = float(q @ np.exp(np.minimum(extra, 0.0)))
            if not support >= min_support:
                return np.zeros((0, 3))
        log_q = log_q + extra
    w = np.exp(normalize_log_weights(log_q))
    return poses[systematic_resample(w, n, rng)]
