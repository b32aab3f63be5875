"""Range-bearing landmark measurement model ``p(z | x, m)`` (the paper's eq. 1).

A reading ``z = (r, b)`` of landmark ``l = (lx, ly)`` from pose ``x = (px, py, theta)``:

    r = ‖l - p‖,   b = atan2(ly - py, lx - px) - theta    (wrapped)

The sensor is the paper's RGB-D camera (§5.1): r ≤ 6 m, |b| ≤ 45 deg, sigma_r = 0.008 m,
sigma_b = 1 deg (the bearing term in von Mises form, κ = 1/σ_b²). A real camera's range
noise grows with range; ``sigma_range_per_m`` models that: a reading of measured range r
has range sigma ``hypot(sigma_range, sigma_range_per_m * r)`` (evaluated at the measured
range, so one value per reading, the same for every particle). The likelihood is a
mixture of that Gaussian with a uniform floor over the sensor's range × field of view,
so that a wrong match or a clutter reading costs a bounded amount instead of
annihilating every particle.

A reading whose landmark is ambiguous (it looks like several landmarks of the map: the
same poster twice) has one row per candidate landmark; its likelihood is the equal-weight
mixture over those rows, ``p(z | x) = (1/C) Σ_c p(z | x, l_c)`` (see
:func:`mixture_log_likelihood`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .se2 import wrap_angle
from .types import BoolArray, FloatArray, IntArray

_TWO_PI = 2.0 * np.pi


@dataclass(frozen=True, kw_only=True)
class RangeBearingSensor:
    """Sensor geometry and noise. ``fov`` is the full horizontal field of view (rad).

    ``outlier_prob`` is the weight of the uniform component of the likelihood mixture.
    ``sigma_range_per_m``: the range-proportional part of the range noise (m per m); a
    reading of measured range r has range sigma ``hypot(sigma_range, sigma_range_per_m
    * r)`` (see :meth:`range_sigmas`). 0, the default, is a fixed ``sigma_range``.
    """

    max_range: float = 6.0
    min_range: float = 0.0
    fov: float = float(np.deg2rad(90.0))
    sigma_range: float = 0.008
    sigma_bearing: float = float(np.deg2rad(1.0))
    outlier_prob: float = 0.05
    sigma_range_per_m: float = 0.0

    def blurred(self, sigma_m: float, sigma_rad: float) -> RangeBearingSensor:
        """This sensor seen at a coarser resolution: range sigma ``hypot(sigma_range,
        sigma_m)``, bearing sigma ``hypot(sigma_bearing, sigma_rad)``, all else the same (a
        likelihood that compares poses decimetres apart by more than which one happens to
        sit millimetres closer)."""
        return replace(
            self,
            sigma_range=float(np.hypot(self.sigma_range, sigma_m)),
            sigma_bearing=float(np.hypot(self.sigma_bearing, sigma_rad)),
        )

    def covariance(self) -> FloatArray:
        """Measurement noise covariance R of (r, b) at zero range, shape (2, 2) (the
        covariance of every reading when ``sigma_range_per_m`` is 0)."""
        return np.diag([self.sigma_range**2, self.sigma_bearing**2])

    def range_sigmas(self, measured_range: ArrayLike) -> FloatArray:
        """Range sigma of readings of measured range r (any shape, m): ``hypot(sigma_range,
        sigma_range_per_m * r)``, the same shape; exactly ``sigma_range`` when
        ``sigma_range_per_m`` is 0."""
        r = np.asarray(measured_range, dtype=np.float64)
        return np.asarray(np.hypot(self.sigma_range, self.sigma_range_per_m * r))

    def reading_covariances(self, measured_range: ArrayLike) -> FloatArray:
        """Covariance R of (r, b) of readings of measured range r (K,): shape (K, 2, 2)."""
        sr = self.range_sigmas(np.reshape(measured_range, -1))
        out = np.zeros((sr.shape[0], 2, 2))
        out[:, 0, 0] = sr * sr
        out[:, 1, 1] = self.sigma_bearing**2
        return out

    def uniform_log_density(self) -> float:
        """Log density of the uniform clutter component over range × bearing."""
        return float(-np.log((self.max_range - self.min_range) * self.fov))


def measure(pose: ArrayLike, landmarks_xy: ArrayLike) -> FloatArray:
    """Noise-free readings ``h(x, l)``: shape (..., K, 2) of (range, bearing).

    pose: (..., 3); landmarks_xy: (K, 2). Leading axes of ``pose`` broadcast.
    """
    x = np.asarray(pose, dtype=np.float64)
    lm = np.asarray(landmarks_xy, dtype=np.float64)
    dx = lm[:, 0] - x[..., 0, None]
    dy = lm[:, 1] - x[..., 1, None]
    r = np.hypot(dx, dy)
    b = wrap_angle(np.arctan2(dy, dx) - x[..., 2, None])
    return np.stack([r, b], axis=-1)


def visible(pose: ArrayLike, landmarks_xy: ArrayLike, sensor: RangeBearingSensor) -> BoolArray:
    """Which landmarks the sensor can see from ``pose`` (3,): shape (K,) bool."""
    z = measure(pose, landmarks_xy)
    return np.asarray(
        (z[:, 0] >= sensor.min_range)
        & (z[:, 0] <= sensor.max_range)
        & (np.abs(z[:, 1]) <= sensor.fov / 2.0)
    )


def jacobian_measurement(pose: ArrayLike, landmark_xy: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of ``h`` for one pose and one landmark: ``(H_x (2, 3), H_l (2, 2))``.

    With d = l - p, q = ‖d‖², r = √q:
    H_x = [[-dx/r, -dy/r, 0], [dy/q, -dx/q, -1]],  H_l = [[dx/r, dy/r], [-dy/q, dx/q]].
    """
    x = np.asarray(pose, dtype=np.float64)
    lm = np.asarray(landmark_xy, dtype=np.float64)
    dx, dy = float(lm[0] - x[0]), float(lm[1] - x[1])
    q = dx * dx + dy * dy
    r = np.sqrt(q)
    H_x = np.array([[-dx / r, -dy / r, 0.0], [dy / q, -dx / q, -1.0]])
    H_l = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    return H_x, H_l


def pose_jacobians(pose: FloatArray, landmarks_xy: FloatArray) -> FloatArray:
    """:func:`jacobian_measurement`'s H_x for one pose (3,) and every landmark (K, 2):
    (K, 2, 3). A landmark at the pose itself is taken as 1e-6 m away."""
    dx = landmarks_xy[:, 0] - pose[0]
    dy = landmarks_xy[:, 1] - pose[1]
    q = np.maximum(dx * dx + dy * dy, 1e-12)
    r = np.sqrt(q)
    H = np.zeros((landmarks_xy.shape[0], 2, 3))
    H[:, 0, 0], H[:, 0, 1] = -dx / r, -dy / r
    H[:, 1, 0], H[:, 1, 1], H[:, 1, 2] = dy / q, -dx / q, -1.0
    return H


def inverse_measure(pose: ArrayLike, z: ArrayLike) -> FloatArray:
    """Landmark position ``g(x, z) = p + r (cos(θ+b), sin(θ+b))``: shape (..., 2)."""
    x = np.asarray(pose, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    phi = x[..., 2] + zz[..., 1]
    return np.stack(
        [x[..., 0] + zz[..., 0] * np.cos(phi), x[..., 1] + zz[..., 0] * np.sin(phi)], axis=-1
    )


def jacobian_inverse_measurement(pose: ArrayLike, z: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Jacobians of :func:`inverse_measure` at one pose/reading: ``(G_x (2, 3), G_z (2, 2))``."""
    x = np.asarray(pose, dtype=np.float64)
    zz = np.asarray(z, dtype=np.float64)
    phi = float(x[2] + zz[1])
    r = float(zz[0])
    c, s = np.cos(phi), np.sin(phi)
    G_x = np.array([[1.0, 0.0, -r * s], [0.0, 1.0, r * c]])
    G_z = np.array([[c, -r * s], [s, r * c]])
    return G_x, G_z


def _mahalanobis_sq(
    poses: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    cos_sin: tuple[FloatArray, FloatArray] | None,
) -> NDArray[np.float32]:
    """Squared normalized residuals ``d² = (Δr/σ_r)² + 2κ(1 - cos Δb)``, shape (K, N), float32.

    The bearing term is the von Mises form of the Gaussian (κ = 1/σ_b²): it equals
    (Δb/σ_b)² to within Δb²/12 relative, needs no atan2 and no angle wrapping, and stays
    bounded (4κ) for a reading behind the particle. ``cos Δb`` is the cosine between the
    predicted direction to the landmark, rotated into the particle's frame, and the
    observed one. Evaluated in float32 with readings along the first axis, which is ~3.5×
    faster than float64 here and changes a log-likelihood by < 0.01 nats.
    """
    c, s = (np.cos(poses[:, 2]), np.sin(poses[:, 2])) if cos_sin is None else cos_sin
    if sensor.sigma_range_per_m == 0.0:
        factor: Scale = np.float32(1.0 / sensor.sigma_range**2)
    else:  # one sigma per reading, at its measured range
        factor = (1.0 / sensor.range_sigmas(z[:, 0]) ** 2).astype(np.float32)[None, :, None]
    kappa2 = np.float32(2.0 / sensor.sigma_bearing**2)
    return mahalanobis_sq_batch(
        poses.T[None], c[None], s[None], landmarks_xy[None], z[None], factor, kappa2
    )[0]


Scale = np.float32 | NDArray[np.float32]
"""A float32 constant of the likelihood: one scalar, or one per robot and reading (R, K, 1)
or per robot (R, 1, 1) (broadcast against the (R, K, N) residuals)."""


def mahalanobis_sq_batch(
    poses: FloatArray,
    cos: FloatArray,
    sin: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    inv_range_var: Scale,
    kappa2: Scale,
) -> NDArray[np.float32]:
    """:func:`_mahalanobis_sq` of R robots at once: shape (R, K, N), float32.

    poses (R, 3, N) (coordinate rows, world frame) with the cos and sin (R, N) of their
    headings; landmarks_xy (R, K, 2) and z (R, K, 2) each robot's matched landmarks and
    readings; ``inv_range_var`` 1/σ_r² and ``kappa2`` 2/σ_b² (see :data:`Scale`).
    """
    f32 = np.float32
    x = poses[:, 0].astype(f32)[:, None, :]
    y = poses[:, 1].astype(f32)[:, None, :]
    c = cos.astype(f32)[:, None, :]
    s = sin.astype(f32)[:, None, :]
    lm = landmarks_xy.astype(f32)
    zr = z[:, :, 0].astype(f32)[:, :, None]
    cb = np.cos(z[:, :, 1]).astype(f32)[:, :, None]
    sb = np.sin(z[:, :, 1]).astype(f32)[:, :, None]
    dx = lm[:, :, 0, None] - x
    dy = lm[:, :, 1, None] - y
    r = np.sqrt(dx * dx + dy * dy)
    # Robot-frame direction (u, v) = R(theta)^T d; cos Δb = (u cb + v sb) / r.
    u = dx * c
    u += dy * s
    v = dy * c
    v -= dx * s
    cos_e = u * cb
    cos_e += v * sb
    cos_e /= np.maximum(r, f32(1e-9))
    er = r - zr
    d2 = er * er
    d2 *= inv_range_var
    one_minus = f32(1.0) - cos_e
    one_minus *= kappa2
    d2 += one_minus
    return d2


def mixture_log_batch(
    d2: NDArray[np.float32], shift: Scale, log_floor: Scale
) -> NDArray[np.float32]:
    """``log((1-ε) N + ε U)`` of squared residuals d² (R, K, N): (R, K, N) float32, given
    ``shift`` = log peak - log floor and the log floor (see :data:`Scale`)."""
    # log(g e^{-d²/2} + f) = log f + log1p((g/f) e^{-d²/2}); the shift keeps float32 in range.
    t = d2 * np.float32(-0.5)
    t += shift
    np.exp(t, out=t)
    np.log1p(t, out=t)
    t += log_floor
    return t


def log_terms(
    sensor: RangeBearingSensor, measured_range: FloatArray | None = None
) -> tuple[float | FloatArray, float | None]:
    """log of the Gaussian's peak density (times 1-ε) and of the uniform floor (or None).

    The peak is a float, or with ``sigma_range_per_m`` > 0 and ``measured_range`` (K,)
    given, one per reading (K,) (its range sigma depends on its measured range). The
    floats of a sensor are memoized (every step asks them of the same sensor).
    """
    if sensor.sigma_range_per_m == 0.0 or measured_range is None:
        got = _LOG_TERMS.get(sensor)
        if got is None:
            got = _log_terms(sensor, None)
            if len(_LOG_TERMS) >= _MEMO_MAX:
                _LOG_TERMS.clear()
            _LOG_TERMS[sensor] = got
        return got
    return _log_terms(sensor, measured_range)


_LOG_TERMS: dict[RangeBearingSensor, tuple[float | FloatArray, float | None]] = {}
"""The memo of :func:`log_terms` by sensor (a frozen dataclass: its fields are the key)."""
_MEMO_MAX = 256
"""A memo of this module is cleared when it reaches this many sensors."""


def _log_terms(
    sensor: RangeBearingSensor, measured_range: FloatArray | None
) -> tuple[float | FloatArray, float | None]:
    """:func:`log_terms`, computed."""
    log_norm = np.log1p(-sensor.outlier_prob)
    if sensor.sigma_range_per_m == 0.0 or measured_range is None:
        log_gauss: float | FloatArray = float(
            log_norm - np.log(_TWO_PI * sensor.sigma_range * sensor.sigma_bearing)
        )
    else:
        sr = sensor.range_sigmas(measured_range)
        log_gauss = np.asarray(log_norm - np.log(_TWO_PI * sr * sensor.sigma_bearing))
    if sensor.outlier_prob <= 0.0:
        return log_gauss, None
    return log_gauss, float(np.log(sensor.outlier_prob) + sensor.uniform_log_density())


def _per_reading_log(
    d2: NDArray[np.float32], sensor: RangeBearingSensor, measured_range: FloatArray
) -> NDArray[np.float32]:
    """``log((1-ε) N + ε U)`` per entry of d² (K, N), float32; ``measured_range`` (K,)."""
    log_gauss, log_floor = log_terms(sensor, measured_range)
    if log_floor is None:
        out = d2 * np.float32(-0.5)
        out += _column(log_gauss)
        return out
    return mixture_log_batch(d2[None], _column(log_gauss - log_floor), np.float32(log_floor))[0]


def _column(value: float | FloatArray) -> np.float32 | NDArray[np.float32]:
    """A float32 scalar, or a per-reading (K,) array as a float32 column (K, 1)."""
    if isinstance(value, float):
        return np.float32(value)
    return np.asarray(value, dtype=np.float32)[:, None]


def log_likelihood_matrix(
    poses: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    *,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Per-reading log-likelihoods, shape (N, K).

    poses: (N, 3) particles; landmarks_xy: (K, 2) the map landmark each reading is matched
    to; z: (K, 2) the readings (range, bearing). Each entry is
    ``log((1-ε) N(z; h(x, l), R) + ε U)`` with ε = ``sensor.outlier_prob`` (bearing noise
    in von Mises form, see :func:`_mahalanobis_sq`). ``cos_sin`` may pass precomputed
    cos and sin of the headings, each (N,).
    """
    d2 = _mahalanobis_sq(poses, landmarks_xy, z, sensor, cos_sin)
    return _per_reading_log(d2, sensor, z[:, 0]).T.astype(np.float64)


def log_likelihood(
    poses: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    sensor: RangeBearingSensor,
    *,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> FloatArray:
    """Joint log-likelihood of K independent readings for each particle: shape (N,)."""
    if z.shape[0] == 0:
        return np.zeros(poses.shape[0])
    d2 = _mahalanobis_sq(poses, landmarks_xy, z, sensor, cos_sin)
    return np.asarray(_per_reading_log(d2, sensor, z[:, 0]).sum(axis=0, dtype=np.float64))


def peak_log_likelihood(sensor: RangeBearingSensor) -> float:
    """Log-likelihood of one reading at zero residual (the mixture's maximum), with the
    range sigma ``sigma_range`` (a reading at zero range; every reading when
    ``sigma_range_per_m`` is 0; memoized by sensor)."""
    got = _PEAKS.get(sensor)
    if got is None:
        log_gauss, log_floor = log_terms(sensor)
        assert isinstance(log_gauss, float)
        got = log_gauss if log_floor is None else float(np.logaddexp(log_gauss, log_floor))
        if len(_PEAKS) >= _MEMO_MAX:
            _PEAKS.clear()
        _PEAKS[sensor] = got
    return got


_PEAKS: dict[RangeBearingSensor, float] = {}
"""The memo of :func:`peak_log_likelihood` by sensor."""


def peak_log_likelihoods(sensor: RangeBearingSensor, measured_range: ArrayLike) -> FloatArray:
    """:func:`peak_log_likelihood` of readings of measured range r (K,): shape (K,)."""
    r = np.reshape(np.asarray(measured_range, dtype=np.float64), -1)
    if sensor.sigma_range_per_m == 0.0:
        return np.full(r.shape[0], peak_log_likelihood(sensor))
    log_gauss, log_floor = log_terms(sensor, r)
    return np.asarray(log_gauss if log_floor is None else np.logaddexp(log_gauss, log_floor))


def group_rows(reading: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Rows grouped by the reading they belong to: ``(order (M,), starts (G,), counts (G,))``.

    ``reading``: (M,) any integers; rows with equal values are one reading. After sorting
    the rows by ``order`` (stable), reading g is rows ``starts[g] : starts[g] + counts[g]``;
    readings come in increasing value of ``reading``.
    """
    # argsort and flatnonzero return the platform's index type (intp); the contract is int64
    # (a no-op view where intp is int64). Each group ends where the next starts, the last at M.
    order = np.argsort(reading, kind="stable").astype(np.int64, copy=False)
    ordered = reading[order]
    if ordered.shape[0] == 0:
        return order, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    is_start = np.concatenate([[True], ordered[1:] != ordered[:-1]])
    starts = np.flatnonzero(is_start).astype(np.int64, copy=False)
    ends = np.concatenate([starts[1:], np.array([ordered.shape[0]], dtype=np.int64)])
    return order, starts, ends - starts


def group_log_mean_exp(ll: FloatArray, starts: IntArray, counts: IntArray) -> FloatArray:
    """``log(mean(exp(ll)))`` over each group of columns: (N, M) -> (N, G).

    ``ll``'s columns are sorted by group (see :func:`group_rows`); stable for any finite
    values (the group's maximum is factored out), -inf where a group is all -inf."""
    mx = np.maximum.reduceat(ll, starts, axis=1)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    column_group = np.repeat(np.arange(starts.shape[0]), counts)
    total = np.add.reduceat(np.exp(ll - mx[:, column_group]), starts, axis=1)
    with np.errstate(divide="ignore"):
        return np.asarray(mx + np.log(total) - np.log(counts))


def mixture_log_likelihood(
    poses: FloatArray,
    landmarks_xy: FloatArray,
    z: FloatArray,
    reading: IntArray,
    sensor: RangeBearingSensor,
    *,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, int]:
    """Joint log-likelihood of readings with ambiguous landmarks: ``((N,), G readings)``.

    Rows (M of them) are as in :func:`log_likelihood`; rows sharing a value of ``reading``
    (M,) are the hypotheses of one reading (the same z, different candidate landmarks).
    Each reading contributes ``log((1/C) Σ_c p(z | x, l_c))`` over its C rows; readings are
    independent. With every value distinct this is :func:`log_likelihood` (computed by
    it, so bit for bit).
    """
    order, starts, counts = group_rows(reading)
    if starts.shape[0] == reading.shape[0]:
        return log_likelihood(poses, landmarks_xy, z, sensor, cos_sin=cos_sin), z.shape[0]
    llm = log_likelihood_matrix(poses, landmarks_xy[order], z[order], sensor, cos_sin=cos_sin)
    return group_log_mean_exp(llm, starts, counts).sum(axis=1), int(starts.shape[0])
