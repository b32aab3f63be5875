"""EKF-SLAM with point landmarks and a range-bearing sensor (the paper's §3.2, §4.1).

State and covariance, world frame, metres and radians::

    x = [x_r, y_r, θ_r, l1x, l1y, ..., lLx, lLy]      shape (n,), n = 3 + 2L
    P = [[P_rr, P_rl], [P_lr, P_ll]]                  shape (n, n)

Prediction (eq. 3) with the odometry increment u = (dx, dy, dθ) in the robot frame of the
previous pose and noise e ~ N(0, Q) on u (Q from :class:`~server.core.motion.OdometryNoise`)::

    x_r ← f(x_r, u) = x_r ⊕ u,    F = ∂f/∂x_r,  G = ∂f/∂u
    P_rr ← F P_rr Fᵀ + G Q Gᵀ,    P_rl ← F P_rl      (landmark blocks unchanged: O(n))

Correction (eq. 4) with k matched readings stacked into z (2k,), R = diag(σ_r², σ_b²) per
reading (σ_r at the reading's measured range, ``RangeBearingSensor.range_sigmas``),
H = ∂h/∂x (2k, n; only the robot and the k landmark columns are non-zero)::

    ν = wrap(z − h(x)),  S = H P Hᵀ + R,  K = P Hᵀ S⁻¹,  x ← x + K ν
    P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ                  (Joseph form)

S is 2k × 2k; P is never inverted, and the update costs O(n² k) (see :meth:`EkfSlam.update`).

New landmarks come from the inverse observation model l = g(x_r, z), G_x = ∂g/∂x_r,
G_z = ∂g/∂z::

    P_ll = G_x P_rr G_xᵀ + G_z R G_zᵀ,    P_l· = G_x P_r·

Association: a reading with a landmark id ≥ 0 is matched to that landmark (created if new).
For a reading with id -1 the candidates are the landmarks inside the Mahalanobis gate,
d² = νᵀ S⁻¹ ν < ``gate`` (χ²(2)), S the 2 × 2 innovation covariance of each landmark.
The readings of one frame are then assigned jointly (joint compatibility branch and bound):
no two readings claim one landmark, the joint NIS of the pairing must pass χ²(2m), which
accounts for the robot error the readings share, and a reading that equally good
assignments explain differently is ambiguous and stays unmatched. A reading farther than
the larger ``new_landmark_gate`` from every landmark starts a new one; one in between is
rejected. Descriptors, when given, restrict the candidates to landmarks whose descriptor is
close enough.

Robust updates (``robust_d2``): a matched reading whose prior d² exceeds the threshold
enters with its R scaled by d² / threshold, so heavy tails and outliers that carry a wrong
id pull no harder than a reading at the threshold. For clustered landmarks without ids,
``ambiguity_margin`` ranks equally large joint hypotheses by joint NIS and
``exclusive_birth`` starts a landmark from a reading whose plausible matches are all taken
by other readings of its frame (a frame reads a landmark once).

Upkeep: a landmark is *tentative* until it has been sighted ``confirm_after`` times; a
tentative landmark predicted visible in ``delete_after`` frames after its creation without
reaching that count is deleted (its rows and columns leave x and P).

Linearization. With the paper's odometry (2° of heading noise per step) the textbook EKF
is inconsistent: every step re-linearizes the heading columns at a new estimate, the filter
gains spurious information about the global rotation, which is unobservable, and on sparse
maps it diverges (NEES in the hundreds). Three measures keep Q at the declared sigmas
and the filter consistent (each a switch of :class:`EkfSlamConfig`):

* First-Estimates Jacobians (FEJ-EKF; Huang, Mourikis and Roumeliotis, ICRA 2008): the
  heading columns of F, H and G_x are evaluated at the robot position of the last prediction
  and at each landmark's first estimate, so the linearized model keeps the true
  unobservable directions N = [I₂ J p; 0 1; I₂ J l₁; ...] (J the 90° rotation): Φ N_k = N_{k+1}
  and H N = 0 hold exactly.
* FEJ mismatch noise: where a first estimate has drifted, the FEJ heading column differs
  from the best-estimate one by ΔH_θ; the unmodelled term ΔH_θ (θ − θ̂) is added to R as
  ΔH_θ P_θθ ΔH_θᵀ (a rank-one term over the stacked readings).
* An iterated update (Gauss-Newton on the touched states) for the large corrections that
  follow a stretch without landmarks.

Shapes: K readings in a frame, L landmarks in the state, n = 3 + 2L.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .landmark_model import (
    RangeBearingSensor,
    inverse_measure,
    jacobian_inverse_measurement,
    jacobian_measurement,
    measure,
)
from .motion import OdometryNoise, jacobian_motion, motion_model
from .se2 import wrap_angle
from .stats import chi2_cdf, chi2_quantile
from .stats import chi2_interval as chi2_interval  # re-exported (see stats)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]
Descriptor = NDArray[np.float64] | NDArray[np.uint8]
"""A landmark descriptor: a 1-D float array (compared by L2 distance after normalizing each
to unit length) or a 1-D uint8 array (compared by Hamming distance in bits)."""

CHI2_2DOF_99 = 9.21
"""χ²(2) 99% quantile: the default association gate."""

# Reading association outcomes (UpdateResult.kind).
REJECTED = 0
"""Neither matched nor used: ambiguous, gated out, or a second claim on one landmark."""
BY_ID = 1
"""Matched to a landmark through the reading's id."""
BY_GATE = 2
"""Matched by Mahalanobis nearest neighbour inside the gate (id unknown)."""
NEW = 3
"""Started a new landmark."""


@dataclass(frozen=True, kw_only=True)
class EkfSlamConfig:
    """Tuning of :class:`EkfSlam`.

    Association (d² is the squared Mahalanobis distance of a reading's innovation, 2 dof):

    * ``gate``: a reading without id matches a landmark only if d² < gate (9.21: χ²(2) 99%).
    * ``new_landmark_gate``: it starts a landmark only if every candidate has d² above this
      (40: far outside any plausible match); in between it is rejected as ambiguous.
    * ``id_gate``: optional gate on readings *with* an id (outlier rejection); None trusts ids.
    * ``descriptor_max_distance``: a float descriptor keeps a landmark as a candidate if
      their unit-normalized L2 distance is at most this (in [0, 2]).
    * ``descriptor_max_hamming``: the same for uint8 descriptors, in differing bits.
    * ``max_hypotheses``: node budget of the joint-compatibility search per frame.

    Map upkeep: ``confirm_after`` sightings (the creating one included) confirm a landmark;
    a tentative one predicted visible in ``delete_after`` frames after its creation without
    being confirmed is deleted. "Predicted visible" shrinks range and field of view by
    ``visibility_margin`` standard deviations of the predicted range and bearing.

    Estimation: ``iterations`` Gauss-Newton passes of the update (1: plain EKF; 2: iterated
    EKF, re-linearized once at the posterior; P still updates once); ``first_estimates``
    (FEJ) and ``fej_compensation`` (FEJ mismatch noise) as in the module docstring;
    ``odometry_inflation`` multiplies Q (1: the declared sigmas, which are the simulator's).

    Robustness: with ``robust_d2`` set, a matched reading whose d² against the prior exceeds
    it enters the update with its noise R scaled by d² / robust_d2, so that no reading pulls
    harder than one at d² = robust_d2 would (an M-estimator with the Cauchy-like weight
    w = robust_d2 / d²; heavy-tailed real readings and outliers that carry a wrong id). None:
    the plain Gaussian update.

    Clustered landmarks (readings without id): ``ambiguity_margin`` lets the joint search
    decide between equally large hypotheses by their joint NIS: hypotheses more than this
    above the best one are dropped before the pairings they all share are kept (None: every
    equally large hypothesis counts, so any disagreement leaves a reading unmatched).
    ``exclusive_birth``: a frame reads each landmark at most once, so an unmatched reading
    whose every plausible landmark (d² up to ``new_landmark_gate``) is taken by another
    reading of the same frame is of a landmark not yet in the map, and starts one
    (tentative, like any new landmark) instead of being rejected.
    """

    gate: float = CHI2_2DOF_99
    new_landmark_gate: float = 40.0
    id_gate: float | None = None
    confirm_after: int = 3
    delete_after: int = 8
    visibility_margin: float = 2.0
    iterations: int = 2
    odometry_inflation: float = 1.0
    descriptor_max_distance: float = 0.7
    descriptor_max_hamming: int = 64
    first_estimates: bool = True
    fej_compensation: bool = True
    max_hypotheses: int = 2000
    robust_d2: float | None = None
    ambiguity_margin: float | None = None
    exclusive_birth: bool = False

    def __post_init__(self) -> None:
        if not self.gate > 0:
            raise ValueError(f"gate must be > 0, got {self.gate}")
        if not self.new_landmark_gate >= self.gate:
            raise ValueError(
                f"new_landmark_gate ({self.new_landmark_gate}) must be >= gate ({self.gate})"
            )
        if self.id_gate is not None and not self.id_gate > 0:
            raise ValueError(f"id_gate must be > 0 or None, got {self.id_gate}")
        if self.confirm_after < 1:
            raise ValueError(f"confirm_after must be >= 1, got {self.confirm_after}")
        if self.delete_after < 1:
            raise ValueError(f"delete_after must be >= 1, got {self.delete_after}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if not self.odometry_inflation > 0:
            raise ValueError(f"odometry_inflation must be > 0, got {self.odometry_inflation}")
        if self.max_hypotheses < 1:
            raise ValueError(f"max_hypotheses must be >= 1, got {self.max_hypotheses}")
        if self.visibility_margin < 0:
            raise ValueError(f"visibility_margin must be >= 0, got {self.visibility_margin}")
        if self.robust_d2 is not None and not self.robust_d2 > 0:
            raise ValueError(f"robust_d2 must be > 0 or None, got {self.robust_d2}")
        if self.ambiguity_margin is not None and not self.ambiguity_margin >= 0:
            raise ValueError(f"ambiguity_margin must be >= 0 or None, got {self.ambiguity_margin}")


def _as_descriptor(value: object, where: str) -> Descriptor | None:
    if value is None:
        return None
    arr: Descriptor
    if isinstance(value, bytes | bytearray | memoryview):
        arr = np.frombuffer(bytes(value), dtype=np.uint8).copy()
    else:
        raw = np.asarray(value)
        if raw.dtype == np.uint8:
            arr = raw.astype(np.uint8)
        elif raw.dtype.kind in "iuf":
            arr = raw.astype(np.float64)
        else:
            raise ValueError(f"{where}: a descriptor must be bytes or a real numeric array")
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"{where}: a descriptor must be 1-D and non-empty, got shape {arr.shape}")
    if arr.dtype != np.uint8 and not np.isfinite(arr).all():
        raise ValueError(f"{where}: descriptor has non-finite values")
    return arr


@dataclass(frozen=True, init=False)
class SlamReadings:
    """One frame of landmark readings, validated on construction (ValueError).

    ``z``: (K, 2) range (m, ≥ 0) and bearing (rad, robot frame, wrapped on entry);
    ``ids``: (K,) int64, the landmark id or -1 when unknown; ``descriptors``: K entries,
    each None or a descriptor (bytes or a 1-D array, see :data:`Descriptor`).
    """

    z: FloatArray
    ids: IntArray
    descriptors: tuple[Descriptor | None, ...]

    def __init__(
        self,
        z: ArrayLike,
        ids: ArrayLike | None = None,
        descriptors: Sequence[object] | None = None,
    ) -> None:
        zz = np.asarray(z, dtype=np.float64)
        if zz.size == 0 and zz.ndim <= 2:
            zz = zz.reshape(0, 2)
        if zz.ndim != 2 or zz.shape[1] != 2:
            raise ValueError(f"readings z must have shape (K, 2), got {zz.shape}")
        k = zz.shape[0]
        bad = np.flatnonzero(~np.isfinite(zz).all(axis=1))
        if bad.size:
            raise ValueError(
                f"reading {int(bad[0])}: range and bearing must be finite, "
                f"got {zz[bad[0]].tolist()}"
            )
        neg = np.flatnonzero(zz[:, 0] <= 0)
        if neg.size:
            raise ValueError(f"reading {int(neg[0])}: range {zz[neg[0], 0]!r} must be > 0")
        zz = zz.copy()
        zz[:, 1] = wrap_angle(zz[:, 1])
        if ids is None:
            ii = np.full(k, -1, dtype=np.int64)
        else:
            raw = np.asarray(ids)
            if raw.shape != (k,):
                raise ValueError(f"readings ids must have shape ({k},) to match z, got {raw.shape}")
            if k and not np.issubdtype(raw.dtype, np.integer):
                raise ValueError(f"readings ids must be integers, got dtype {raw.dtype}")
            ii = raw.astype(np.int64)
            if (ii < -1).any():
                raise ValueError(f"readings ids must be >= -1 (-1 = unknown), got {ii.min()}")
        if descriptors is None:
            dd: tuple[Descriptor | None, ...] = (None,) * k
        else:
            if len(descriptors) != k:
                raise ValueError(
                    f"readings descriptors must have {k} entries to match z, got {len(descriptors)}"
                )
            dd = tuple(_as_descriptor(d, f"reading {i}") for i, d in enumerate(descriptors))
        object.__setattr__(self, "z", zz)
        object.__setattr__(self, "ids", ii)
        object.__setattr__(self, "descriptors", dd)

    def __len__(self) -> int:
        return int(self.z.shape[0])


@dataclass(frozen=True)
class UpdateResult:
    """What one :meth:`EkfSlam.update` did, per reading and as a whole.

    ``landmark_id``: (K,) id of the landmark each reading was matched to or created, -1 if
    rejected. ``kind``: (K,) one of REJECTED, BY_ID, BY_GATE, NEW. ``d2``: (K,) Mahalanobis
    d² of each matched reading against the prior (NaN otherwise). ``nis``: νᵀ S⁻¹ ν of the
    stacked update (NaN if nothing was matched) with ``dof`` = 2 × matched readings.
    ``deleted``: ids of tentative landmarks removed after this frame.
    """

    landmark_id: IntArray
    kind: NDArray[np.int8]
    d2: FloatArray
    nis: float
    dof: int
    deleted: tuple[int, ...] = ()


@dataclass
class AssociationStats:
    """Running counts of reading outcomes since the filter was made."""

    by_id: int = 0
    by_gate: int = 0
    new: int = 0
    rejected: int = 0
    deleted_landmarks: int = 0


@dataclass(frozen=True)
class LandmarkEstimates:
    """The map part of the state. ``ids``: (L,) int64; ``xy``: (L, 2) world frame;
    ``cov``: (L, 2, 2); ``observations``: (L,) sightings; ``confirmed``: (L,) bool;
    ``descriptors``: L entries (None where unknown)."""

    ids: IntArray
    xy: FloatArray
    cov: FloatArray
    observations: IntArray
    confirmed: BoolArray
    descriptors: tuple[Descriptor | None, ...] = field(default=())

    def __len__(self) -> int:
        return int(self.ids.shape[0])


def _wrap_bearing_rows(v: FloatArray) -> FloatArray:
    """Wrap every odd entry (the bearings) of a stacked (2k,) innovation."""
    v[1::2] = wrap_angle(v[1::2])
    return v


class EkfSlam:
    """EKF-SLAM over a planar robot pose and 2-D point landmarks (see the module docstring).

    ``start_pose``: (3,) world frame; ``start_cov``: (3, 3), default 1e-12 I (a pose that
    anchors the map). The filter never samples, reads clocks or does I/O.
    """

    def __init__(
        self,
        *,
        odometry: OdometryNoise,
        sensor: RangeBearingSensor,
        start_pose: ArrayLike = (0.0, 0.0, 0.0),
        start_cov: ArrayLike | None = None,
        config: EkfSlamConfig | None = None,
    ) -> None:
        pose = np.asarray(start_pose, dtype=np.float64)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise ValueError(f"start_pose must be 3 finite numbers, got {pose.tolist()}")
        cov = np.eye(3) * 1e-12 if start_cov is None else np.asarray(start_cov, dtype=np.float64)
        if cov.shape != (3, 3) or not np.isfinite(cov).all():
            raise ValueError(f"start_cov must be a finite (3, 3) matrix, got shape {cov.shape}")
        if not np.allclose(cov, cov.T) or np.linalg.eigvalsh(cov).min() < 0:
            raise ValueError("start_cov must be symmetric positive semi-definite")
        self.config = config if config is not None else EkfSlamConfig()
        self.odometry = odometry
        self.sensor = sensor
        self.Q = odometry.covariance() * self.config.odometry_inflation
        """Odometry increment noise covariance (3, 3)."""
        self.R = sensor.covariance()
        """Range-bearing noise covariance per reading (2, 2) (at zero range: with
        ``sensor.sigma_range_per_m`` > 0 a reading's own is :meth:`_reading_R`'s)."""
        self._x = np.array([pose[0], pose[1], float(wrap_angle(pose[2]))])
        self._P = cov.copy()
        self._work = np.empty((0, 0))
        """Scratch (n, n) for the covariance update, reused while n stays the same."""
        self._p_lin = self._x[:2].copy()
        """Robot position of the last prediction: the FEJ linearization point, (2,)."""
        self._l_first = np.zeros((0, 2))
        """First estimate of each landmark, (L, 2) (FEJ)."""
        self._ids = np.zeros(0, dtype=np.int64)
        self._obs = np.zeros(0, dtype=np.int64)
        self._expected = np.zeros(0, dtype=np.int64)
        self._confirmed = np.zeros(0, dtype=bool)
        self._descriptors: list[Descriptor | None] = []
        self._desc_cache: dict[
            tuple[bool, int], tuple[IntArray, NDArray[np.float64] | NDArray[np.uint8]]
        ] = {}
        self._row: dict[int, int] = {}
        self._next_id = 0
        self.association_stats = AssociationStats()
        self._gates: dict[int, float] = {}

    # ------------------------------------------------------------------ accessors

    @property
    def n_landmarks(self) -> int:
        return int(self._ids.shape[0])

    @property
    def x(self) -> FloatArray:
        """The state x, shape (n,): a read-only view, valid until the next step."""
        view = self._x.view()
        view.flags.writeable = False
        return view

    @property
    def P(self) -> FloatArray:
        """The covariance P, shape (n, n): a read-only view, valid until the next step."""
        view = self._P.view()
        view.flags.writeable = False
        return view

    @property
    def state(self) -> FloatArray:
        """A copy of x, shape (n,)."""
        return self._x.copy()

    @property
    def covariance(self) -> FloatArray:
        """A copy of P, shape (n, n)."""
        return self._P.copy()

    @property
    def pose(self) -> FloatArray:
        """Robot pose estimate T_world_robot, (3,)."""
        return self._x[:3].copy()

    @property
    def pose_cov(self) -> FloatArray:
        """Covariance of the robot pose P_rr, (3, 3)."""
        return self._P[:3, :3].copy()

    def landmarks(self) -> LandmarkEstimates:
        """Every landmark in the state, tentative ones included (filter by ``confirmed``)."""
        n_l = self.n_landmarks
        rows = 3 + 2 * np.arange(n_l)
        cov = np.empty((n_l, 2, 2))
        cov[:, 0, 0] = self._P[rows, rows]
        cov[:, 0, 1] = self._P[rows, rows + 1]
        cov[:, 1, 0] = self._P[rows + 1, rows]
        cov[:, 1, 1] = self._P[rows + 1, rows + 1]
        return LandmarkEstimates(
            ids=self._ids.copy(),
            xy=self._x[3:].reshape(n_l, 2).copy(),
            cov=cov,
            observations=self._obs.copy(),
            confirmed=self._confirmed.copy(),
            descriptors=tuple(self._descriptors),
        )

    def nees(self, true_pose: ArrayLike) -> float:
        """NEES of the robot pose, eᵀ P_rr⁻¹ e with e = true − x_r (heading wrapped); 3 dof."""
        t = np.asarray(true_pose, dtype=np.float64)
        if t.shape != (3,):
            raise ValueError(f"true_pose must have shape (3,), got {t.shape}")
        e = t - self._x[:3]
        e[2] = wrap_angle(e[2])
        return float(e @ np.linalg.solve(self._P[:3, :3], e))

    # ------------------------------------------------------------------ predict

    def predict(self, u: ArrayLike) -> None:
        """Propagate with the odometry increment ``u`` = (dx, dy, dθ), robot frame of the
        previous pose: x_r ← x_r ⊕ u, P_rr ← F P_rr Fᵀ + G Q Gᵀ, P_rl ← F P_rl. O(n).

        F = ∂f/∂x_r and G = ∂f/∂u from :func:`~server.core.motion.jacobian_motion`; with
        ``first_estimates`` the heading column of F is J (p̂_{k+1|k} − p̂_{k|k−1}), between
        predicted positions, instead of J (p̂_{k+1|k} − p̂_{k|k}).
        """
        d = np.asarray(u, dtype=np.float64)
        if d.shape != (3,) or not np.isfinite(d).all():
            raise ValueError(f"odometry u must be 3 finite numbers (dx, dy, dtheta), got {d!r}")
        F, G = self.motion_jacobians(d)
        self._x[:3] = motion_model(self._x[:3], d)
        self._p_lin = self._x[:2].copy()
        P = self._P
        P[:3, :3] = F @ P[:3, :3] @ F.T + G @ self.Q @ G.T
        if P.shape[0] > 3:
            P_rl = F @ P[:3, 3:]
            P[:3, 3:] = P_rl
            P[3:, :3] = P_rl.T

    # ------------------------------------------------------------------ association

    def _reading_R(self, z: FloatArray) -> FloatArray:
        """R (2, 2) of one reading z (2,): its range sigma at its measured range."""
        if self.sensor.sigma_range_per_m == 0.0:
            return self.R
        return self.sensor.reading_covariances(z[:1])[0]

    def _stacked_R(self, z: FloatArray) -> FloatArray:
        """Block-diagonal R (2k, 2k) of readings z (k, 2)."""
        k = z.shape[0]
        if self.sensor.sigma_range_per_m == 0.0:
            return np.asarray(np.kron(np.eye(k), self.R), dtype=np.float64)
        R = np.zeros((2 * k, 2 * k))
        i = np.arange(k)
        R[2 * i, 2 * i] = self.sensor.range_sigmas(z[:, 0]) ** 2
        R[2 * i + 1, 2 * i + 1] = self.sensor.sigma_bearing**2
        return R

    def _innovation_covariances(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Predicted readings ẑ (L, 2), innovation covariances S (L, 2, 2) and Jacobians
        H (L, 2, 5) of every landmark: S_j = H_j P_j H_jᵀ + R with H_j = [H_x | H_l] at the
        best estimate, P_j the 5 × 5 robot-and-landmark block. Vectorized over L."""
        n_l = self.n_landmarks
        P = self._P
        x_r = self._x[:3]
        lm = self._x[3:].reshape(n_l, 2)
        z_hat = measure(x_r, lm)
        d = lm - x_r[:2]
        q = np.maximum((d * d).sum(axis=1), 1e-18)
        r = np.sqrt(q)
        H = np.zeros((n_l, 2, 5))
        H[:, 0, 0] = -d[:, 0] / r
        H[:, 0, 1] = -d[:, 1] / r
        H[:, 1, 0] = d[:, 1] / q
        H[:, 1, 1] = -d[:, 0] / q
        H[:, 1, 2] = -1.0
        H[:, :, 3:5] = -H[:, :, 0:2]
        rows = 3 + 2 * np.arange(n_l)
        Pj = np.empty((n_l, 5, 5))
        Pj[:, :3, :3] = P[:3, :3]
        P_rl = P[:3, 3:].reshape(3, n_l, 2).transpose(1, 0, 2)  # (L, 3, 2)
        Pj[:, :3, 3:] = P_rl
        Pj[:, 3:, :3] = P_rl.transpose(0, 2, 1)
        Pj[:, 3, 3] = P[rows, rows]
        Pj[:, 3, 4] = P[rows, rows + 1]
        Pj[:, 4, 3] = P[rows + 1, rows]
        Pj[:, 4, 4] = P[rows + 1, rows + 1]
        S = np.einsum("lab,lbc,ldc->lad", H, Pj, H) + self.R
        return z_hat, S, H

    def _descriptor_table(
        self, binary: bool, length: int
    ) -> tuple[IntArray, NDArray[np.float64] | NDArray[np.uint8]]:
        """Rows of the landmarks whose descriptor has this kind and length, and those
        descriptors stacked (float ones normalized to unit length); cached until the map
        changes."""
        key = (binary, length)
        if key not in self._desc_cache:
            rows = [
                j
                for j, d in enumerate(self._descriptors)
                if d is not None and (d.dtype == np.uint8) == binary and d.shape[0] == length
            ]
            table: NDArray[np.float64] | NDArray[np.uint8]
            if binary:
                table = np.array([self._descriptors[j] for j in rows], dtype=np.uint8)
            else:
                f = np.array([self._descriptors[j] for j in rows], dtype=np.float64)
                f = f.reshape(-1, length)
                table = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-300)
            self._desc_cache[key] = (np.array(rows, dtype=np.int64), table.reshape(-1, length))
        return self._desc_cache[key]

    def _descriptor_ok(self, reading: Descriptor | None) -> BoolArray:
        """Which landmarks a reading's descriptor allows as candidates, (L,): those without
        a descriptor, and those whose descriptor is of the same kind and length and close
        enough (unit-normalized L2 for floats, Hamming bits for uint8)."""
        ok = np.ones(self.n_landmarks, dtype=bool)
        if reading is None:
            return ok
        has = np.array([d is not None for d in self._descriptors], dtype=bool)
        ok[has] = False
        binary = reading.dtype == np.uint8
        rows, table = self._descriptor_table(binary, int(reading.shape[0]))
        if rows.size == 0:
            return ok
        if binary:
            bits = np.unpackbits(np.bitwise_xor(table, reading[None, :]), axis=1).sum(axis=1)
            ok[rows] = bits <= self.config.descriptor_max_hamming
        else:
            b = reading / max(float(np.linalg.norm(reading)), 1e-300)
            dist = np.linalg.norm(table - b[None, :], axis=1)
            ok[rows] = dist <= self.config.descriptor_max_distance
        return ok

    def _joint_gate(self, dof: int) -> float:
        """The χ²(dof) quantile at the probability of ``gate`` for 2 dof (memoized)."""
        if dof not in self._gates:
            self._gates[dof] = chi2_quantile(chi2_cdf(self.config.gate, 2), dof)
        return self._gates[dof]

    def _joint_nis(
        self, z: FloatArray, pairs: list[tuple[int, int]], z_hat: FloatArray, H_all: FloatArray
    ) -> float:
        """Joint NIS νᵀ S⁻¹ ν of readings ``z[a]`` paired with landmark rows ``j`` for
        ``(a, j)`` in ``pairs``: S = H P Hᵀ + R over the robot and those landmarks, so the
        common robot error (chiefly heading) is accounted for."""
        m = len(pairs)
        a_idx = np.array([a for a, _ in pairs])
        rows = np.array([j for _, j in pairs], dtype=np.int64)
        cols = self._touched(rows)
        H = np.zeros((2 * m, 3 + 2 * m))
        for b in range(m):
            H[2 * b : 2 * b + 2, :3] = H_all[rows[b], :, :3]
            H[2 * b : 2 * b + 2, 3 + 2 * b : 5 + 2 * b] = H_all[rows[b], :, 3:]
        S = H @ self._P[np.ix_(cols, cols)] @ H.T + self._stacked_R(z[a_idx])
        nu = (z[a_idx] - z_hat[rows]).ravel()
        nu = _wrap_bearing_rows(nu)
        return float(nu @ np.linalg.solve(S, nu))

    def _joint_assignment(
        self,
        z: FloatArray,
        candidates: list[list[int]],
        z_hat: FloatArray,
        H_all: FloatArray,
    ) -> list[int]:
        """Landmark row for each reading ``z`` (K, 2) without id, or -1.

        Joint compatibility branch and bound (Neira and Tardós 2001): the hypotheses pair
        each reading with one of its gated ``candidates`` (at most one reading per landmark)
        or with nothing, and are kept while their joint NIS stays inside the χ²(2m) quantile
        of the gate's probability. Of the hypotheses with the most pairings, only the
        pairings they all share are returned: a reading that several equally good
        hypotheses explain differently is ambiguous and stays unmatched. If the search
        exceeds ``max_hypotheses`` nodes, only readings with a single candidate that no
        other reading shares are matched.
        """
        k = len(candidates)
        out = [-1] * k
        if k == 0 or not any(candidates):
            return out
        flat = [j for c in candidates for j in c]
        if all(len(c) <= 1 for c in candidates) and len(flat) == len(set(flat)):
            pairs = [(a, c[0]) for a, c in enumerate(candidates) if c]
            if self._joint_nis(z, pairs, z_hat, H_all) <= self._joint_gate(2 * len(pairs)):
                for a, j in pairs:
                    out[a] = j
                return out
        best_m = 0
        best: list[tuple[int, ...]] = []
        nodes = 0
        budget = self.config.max_hypotheses
        assign: list[int] = []
        used: set[int] = set()

        def search(a: int, m: int) -> bool:
            """Extend ``assign`` from reading a; False once the node budget is spent."""
            nonlocal best_m, best, nodes
            if a == k:
                if m > best_m:
                    best_m, best = m, [tuple(assign)]
                elif m == best_m and m > 0:
                    best.append(tuple(assign))
                return True
            if m + (k - a) < best_m:
                return True
            for j in candidates[a]:
                if j in used:
                    continue
                nodes += 1
                if nodes > budget:
                    return False
                pairs = [(b, jb) for b, jb in enumerate(assign) if jb >= 0] + [(a, j)]
                if self._joint_nis(z, pairs, z_hat, H_all) <= self._joint_gate(2 * m + 2):
                    assign.append(j)
                    used.add(j)
                    ok = search(a + 1, m + 1)
                    assign.pop()
                    used.discard(j)
                    if not ok:
                        return False
            assign.append(-1)
            ok = search(a + 1, m)
            assign.pop()
            return ok

        if not search(0, 0):
            counts: dict[int, int] = {}
            for j in flat:
                counts[j] = counts.get(j, 0) + 1
            return [c[0] if len(c) == 1 and counts[c[0]] == 1 else -1 for c in candidates]
        margin = self.config.ambiguity_margin
        if margin is not None and len(best) > 1:
            nis = [
                self._joint_nis(z, [(a, j) for a, j in enumerate(h) if j >= 0], z_hat, H_all)
                for h in best
            ]
            lowest = min(nis)
            best = [h for h, v in zip(best, nis, strict=True) if v <= lowest + margin]
        for a in range(k):
            choices = {h[a] for h in best}
            if len(choices) == 1:
                out[a] = choices.pop()
        return out

    def _associate(self, readings: SlamReadings) -> tuple[IntArray, NDArray[np.int8], FloatArray]:
        """Landmark row (or -1) and outcome of each reading, and its d² against the prior."""
        k = len(readings)
        cfg = self.config
        row = np.full(k, -1, dtype=np.int64)
        kind = np.full(k, REJECTED, dtype=np.int8)
        d2_out = np.full(k, np.nan)
        if k == 0:
            return row, kind, d2_out
        n_l = self.n_landmarks
        z_hat, H_all = np.zeros((0, 2)), np.zeros((0, 2, 5))
        if n_l:
            z_hat, S, H_all = self._innovation_covariances()
            det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
            # d²_ij = ν_ijᵀ S_j⁻¹ ν_ij for every reading i and landmark j: (K, L)
            nu_r = readings.z[:, 0, None] - z_hat[None, :, 0]
            nu_b = wrap_angle(readings.z[:, 1, None] - z_hat[None, :, 1])
            s00 = S[None, :, 0, 0]
            if self.sensor.sigma_range_per_m != 0.0:  # R's range term per reading (K, L)
                var_r = self.sensor.range_sigmas(readings.z[:, 0]) ** 2
                s00 = (S[:, 0, 0] - self.R[0, 0])[None, :] + var_r[:, None]
                det = s00 * S[None, :, 1, 1] - (S[:, 0, 1] * S[:, 1, 0])[None, :]
            d2 = (
                S[None, :, 1, 1] * nu_r * nu_r
                - (S[None, :, 0, 1] + S[None, :, 1, 0]) * nu_r * nu_b
                + s00 * nu_b * nu_b
            ) / det
        else:
            d2 = np.zeros((k, 0))
        claimed = np.zeros(n_l, dtype=bool)
        seen_ids: dict[int, int] = {}
        # Readings with ids: matched through the id, one reading per landmark (the nearest).
        for i in np.flatnonzero(readings.ids >= 0).tolist():
            lid = int(readings.ids[i])
            j = self._row.get(lid, -1)
            if j < 0:
                if lid in seen_ids:  # a second reading of a landmark new in this frame
                    continue
                seen_ids[lid] = i
                kind[i] = NEW
                continue
            if cfg.id_gate is not None and d2[i, j] > cfg.id_gate:
                continue
            if claimed[j]:
                other = int(np.flatnonzero((row == j) & (kind == BY_ID))[0])
                if d2[i, j] >= d2[other, j]:
                    continue
                row[other], kind[other], d2_out[other] = -1, REJECTED, np.nan
            claimed[j] = True
            row[i], kind[i], d2_out[i] = j, BY_ID, d2[i, j]
        # Readings without ids: joint compatibility over the candidates inside the gate.
        unknown = np.flatnonzero(readings.ids < 0)
        if unknown.size:
            cand = np.ones((unknown.size, n_l), dtype=bool)
            for a, i in enumerate(unknown.tolist()):
                cand[a] = self._descriptor_ok(readings.descriptors[i])
            du = np.where(cand, d2[unknown], np.inf)
            best = du.min(axis=1) if n_l else np.full(unknown.size, np.inf)
            free = du.copy()
            free[:, claimed] = np.inf
            candidates = []  # gated landmark rows of each reading, nearest first
            for a in range(unknown.size):
                inside = np.flatnonzero(free[a] < cfg.gate)
                candidates.append(inside[np.argsort(free[a, inside])].tolist())
            pairs = self._joint_assignment(readings.z[unknown], candidates, z_hat, H_all)
            taken = claimed.copy()
            taken[[j for j in pairs if j >= 0]] = True
            for a, i in enumerate(unknown.tolist()):
                j = pairs[a]
                if j >= 0:
                    claimed[j] = True
                    row[i], kind[i], d2_out[i] = j, BY_GATE, free[a, j]
                elif best[a] > cfg.new_landmark_gate:
                    kind[i] = NEW
                elif cfg.exclusive_birth and taken[du[a] <= cfg.new_landmark_gate].all():
                    kind[i] = NEW  # every plausible landmark is another reading's
        return row, kind, d2_out

    # ------------------------------------------------------------------ update

    def update(self, readings: SlamReadings) -> UpdateResult:
        """Correct with one frame of readings; initialize new landmarks; upkeep the map.

        Matched readings are stacked into one update (S is 2k × 2k). The covariance uses the
        Joseph form because it holds for any gain K (here the iterated gain with the FEJ
        mismatch noise) and stays symmetric, where P − K H P drifts from symmetry and can
        turn indefinite when 8 mm readings meet a metre-wide prior. With M = P Hᵀ it expands
        to P − K Mᵀ − M Kᵀ + K S Kᵀ, evaluated as one symmetric rank-4k product: O(n² k),
        and no n × n inverse.
        New landmarks are initialized from the posterior robot pose; one created from a
        reading without id gets the next id above every id the filter has seen.
        """
        if not isinstance(readings, SlamReadings):
            raise TypeError(f"readings must be SlamReadings, got {type(readings).__name__}")
        stats = self.association_stats
        row, kind, d2 = self._associate(readings)
        matched = np.flatnonzero(row >= 0)
        nis, dof = math.nan, 2 * int(matched.size)
        if matched.size:
            scale = np.ones(matched.size)
            if self.config.robust_d2 is not None:
                scale = np.maximum(1.0, d2[matched] / self.config.robust_d2)
            nis = self._correct(row[matched], readings.z[matched], scale)
            self._obs[row[matched]] += 1
        landmark_id = np.full(len(readings), -1, dtype=np.int64)
        landmark_id[matched] = self._ids[row[matched]]
        new = np.flatnonzero(kind == NEW)
        if new.size:
            landmark_id[new] = self._add_landmarks(
                readings.z[new],
                readings.ids[new],
                [readings.descriptors[i] for i in new.tolist()],
            )
        stats.by_id += int((kind == BY_ID).sum())
        stats.by_gate += int((kind == BY_GATE).sum())
        stats.new += int(new.size)
        stats.rejected += int((kind == REJECTED).sum())
        seen = np.zeros(self.n_landmarks, dtype=bool)
        seen[row[matched]] = True
        deleted = self._upkeep(seen, created=new.size)
        return UpdateResult(
            landmark_id=landmark_id, kind=kind, d2=d2, nis=nis, dof=dof, deleted=deleted
        )

    def _jacobian(
        self, rows: IntArray, x_c: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Predicted readings h (2k,), Jacobian H (2k, 3 + 2k) restricted to the touched
        entries [robot, landmark rows...] and the FEJ mismatch ΔH_θ (2k,), linearized at the
        touched state ``x_c`` (3 + 2k,).

        H_x, H_l come from :func:`~server.core.landmark_model.jacobian_measurement`. With
        ``first_estimates`` the heading column is ∂h/∂θ = −H_l J (l₁ − p_lin) instead of
        −H_l J (l − p) = (0, −1), where l₁ is the landmark's first estimate.
        """
        k = rows.shape[0]
        H = np.zeros((2 * k, 3 + 2 * k))
        h = np.empty(2 * k)
        dH = np.zeros(2 * k)
        pose = x_c[:3]
        for a in range(k):
            l_a = x_c[3 + 2 * a : 5 + 2 * a]
            H_x, H_l = jacobian_measurement(pose, l_a)
            if self.config.first_estimates:
                d = self._l_first[rows[a]] - self._p_lin
                fej_column = -H_l @ np.array([-d[1], d[0]])
                dH[2 * a : 2 * a + 2] = fej_column - H_x[:, 2]
                H_x[:, 2] = fej_column
            H[2 * a : 2 * a + 2, :3] = H_x
            H[2 * a : 2 * a + 2, 3 + 2 * a : 5 + 2 * a] = H_l
            h[2 * a : 2 * a + 2] = measure(pose, l_a[None])[0]
        return h, H, dH

    def _touched(self, rows: IntArray) -> IntArray:
        """State indices of the robot and landmarks ``rows``: (3 + 2k,)."""
        return np.concatenate([np.arange(3), (3 + 2 * rows[:, None] + np.arange(2)).ravel()])

    def measurement_jacobian(self, landmark_ids: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The filter's stacked readings model at the current state: ``(h (2k,), H (2k, n))``
        for landmarks ``landmark_ids`` (k,), with the FEJ heading columns when enabled."""
        wanted = [int(i) for i in np.asarray(landmark_ids).ravel()]
        missing = [i for i in wanted if i not in self._row]
        if missing:
            raise ValueError(f"no landmark with id {missing[0]} in the state")
        rows = np.array([self._row[i] for i in wanted], dtype=np.int64)
        cols = self._touched(rows)
        h, H_c, _ = self._jacobian(rows, self._x[cols])
        H = np.zeros((2 * rows.shape[0], self._x.shape[0]))
        H[:, cols] = H_c
        return h, H

    def motion_jacobians(self, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """The filter's ``(F, G)`` (each (3, 3)) for odometry ``u`` at the current state."""
        d = np.asarray(u, dtype=np.float64)
        F, G = jacobian_motion(self._x[:3], d)
        if self.config.first_estimates:
            new = motion_model(self._x[:3], d)
            F[0, 2] = -(new[1] - self._p_lin[1])
            F[1, 2] = new[0] - self._p_lin[0]
        return F, G

    def _correct(self, rows: IntArray, z: FloatArray, scale: FloatArray | None = None) -> float:
        """The stacked (iterated) EKF update with readings ``z`` (k, 2) of landmark ``rows``
        (k,), reading a's noise R times ``scale[a]`` (default 1). Returns the NIS νᵀ S⁻¹ ν at
        the prior (with the scaled noise).

        Iterated EKF: x_{i+1} = x₀ + K_i (z − h(x_i) − H_i (x₀ − x_i)), K_i = P H_iᵀ S_i⁻¹;
        only the 3 + 2k touched entries are re-linearized, each pass costs O(n k).
        """
        cols = self._touched(rows)
        P = self._P
        P_c = P[:, cols]  # P Eᵀ (n, 3 + 2k), E selecting the touched entries
        P_cc = P_c[cols]
        x0 = self._x[cols].copy()
        z_flat = z.ravel()
        R = self._stacked_R(z)
        if scale is not None:  # block a times scale[a] (R is block-diagonal)
            R = R * np.repeat(scale, 2)[:, None]
        x_i = x0.copy()
        nis = math.nan
        for it in range(self.config.iterations):
            h, H, dH = self._jacobian(rows, x_i)
            if it == 0 and self.config.first_estimates and self.config.fej_compensation:
                R = R + P[2, 2] * np.outer(dH, dH)
            step = x0 - x_i
            step[2] = float(wrap_angle(step[2]))
            nu = _wrap_bearing_rows(z_flat - h) - H @ step
            M = P_c @ H.T  # P Hᵀ (n, 2k)
            S = H @ P_cc @ H.T + R
            S = 0.5 * (S + S.T)
            w = np.linalg.solve(S, nu)  # S⁻¹ ν
            if it == 0:
                nis = float(nu @ w)
            dx = M @ w  # K ν
            if it + 1 < self.config.iterations:
                x_i = x0 + dx[cols]
                x_i[2] = float(wrap_angle(x_i[2]))
        K = np.linalg.solve(S, M.T).T  # P Hᵀ S⁻¹ (n, 2k)
        self._x += dx
        self._x[2] = float(wrap_angle(self._x[2]))
        # Joseph form, expanded: (I − K H) P (I − K H)ᵀ + K R Kᵀ = P − K Mᵀ − M Kᵀ + K S Kᵀ
        # = P − (K Cᵀ + C Kᵀ) with C = M − ½ K S; one (n × 4k)(4k × n) product, in place.
        C = M - 0.5 * (K @ S)
        n = P.shape[0]
        if self._work.shape != (n, n):
            self._work = np.empty((n, n))
        np.matmul(np.hstack([K, C]), np.hstack([C, K]).T, out=self._work)
        np.subtract(P, self._work, out=P)
        return nis

    # ------------------------------------------------------------------ map upkeep

    def _add_landmarks(
        self, z: FloatArray, ids: IntArray, descriptors: list[Descriptor | None]
    ) -> IntArray:
        """Append m landmarks from readings z (m, 2): l = g(x_r, z),
        P_ll = G_x P_rr G_xᵀ + G_z R G_zᵀ, P_l· = G_x P_r·. Returns their ids (m,)."""
        m = z.shape[0]
        n = self._x.shape[0]
        x_r = self._x[:3].copy()
        G_X = np.empty((2 * m, 3))
        noise = np.zeros((2 * m, 2 * m))
        xy = inverse_measure(x_r, z)
        for a in range(m):
            G_x, G_z = jacobian_inverse_measurement(x_r, z[a])
            if self.config.first_estimates:
                # ∂g/∂θ = J (l − p); FEJ takes p at the linearization point p_lin.
                G_x[0, 2] = -(xy[a, 1] - self._p_lin[1])
                G_x[1, 2] = xy[a, 0] - self._p_lin[0]
            G_X[2 * a : 2 * a + 2] = G_x
            noise[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] = G_z @ self._reading_R(z[a]) @ G_z.T
        P_lx = G_X @ self._P[:3, :]  # (2m, n)
        P_new = np.empty((n + 2 * m, n + 2 * m))
        P_new[:n, :n] = self._P
        P_new[n:, :n] = P_lx
        P_new[:n, n:] = P_lx.T
        ll = P_lx[:, :3] @ G_X.T + noise
        P_new[n:, n:] = 0.5 * (ll + ll.T)
        self._P = P_new
        self._x = np.concatenate([self._x, xy.ravel()])
        self._l_first = np.concatenate([self._l_first, xy])
        new_ids = np.empty(m, dtype=np.int64)
        for a in range(m):
            lid = int(ids[a])
            if lid < 0:
                lid = self._next_id
            self._next_id = max(self._next_id, lid + 1)
            new_ids[a] = lid
        self._ids = np.concatenate([self._ids, new_ids])
        self._obs = np.concatenate([self._obs, np.ones(m, dtype=np.int64)])
        self._expected = np.concatenate([self._expected, np.zeros(m, dtype=np.int64)])
        self._confirmed = np.concatenate(
            [self._confirmed, np.full(m, self.config.confirm_after <= 1)]
        )
        self._descriptors.extend(descriptors)
        self._desc_cache.clear()
        for a in range(m):
            self._row[int(new_ids[a])] = (n - 3) // 2 + a  # n = 3 + 2L before the append
        return new_ids

    def _predicted_visible(self, rows: IntArray) -> BoolArray:
        """Whether landmarks ``rows`` are inside the sensor's view from the current pose,
        shrunk by ``visibility_margin`` standard deviations of range and bearing."""
        lm = self._x[3:].reshape(-1, 2)[rows]
        z_hat = measure(self._x[:3], lm)
        var = self._P[3 + 2 * rows, 3 + 2 * rows] + self._P[4 + 2 * rows, 4 + 2 * rows]
        sd = np.sqrt(var + self._P[0, 0] + self._P[1, 1])
        r = z_hat[:, 0]
        sd_b = np.sqrt(sd * sd / np.maximum(r * r, 1e-18) + self._P[2, 2])
        m = self.config.visibility_margin
        s = self.sensor
        return np.asarray(
            (r - m * sd >= s.min_range)
            & (r + m * sd <= s.max_range)
            & (np.abs(z_hat[:, 1]) + m * sd_b <= s.fov / 2.0)
        )

    def _upkeep(self, seen: BoolArray, *, created: int) -> tuple[int, ...]:
        """Confirm landmarks sighted often enough; delete stale tentative ones."""
        cfg = self.config
        self._confirmed |= self._obs >= cfg.confirm_after
        n_old = self.n_landmarks - created
        tentative = np.flatnonzero(~self._confirmed[:n_old])
        if tentative.size == 0:
            return ()
        vis = self._predicted_visible(tentative)
        self._expected[tentative[vis | seen[tentative]]] += 1
        stale = tentative[self._expected[tentative] >= cfg.delete_after]
        if stale.size == 0:
            return ()
        deleted = tuple(int(i) for i in self._ids[stale])
        self._delete(stale)
        self.association_stats.deleted_landmarks += len(deleted)
        return deleted

    def _delete(self, rows: IntArray) -> None:
        """Remove landmarks ``rows`` and their rows and columns of x and P."""
        keep_lm = np.ones(self.n_landmarks, dtype=bool)
        keep_lm[rows] = False
        keep = np.concatenate([np.ones(3, dtype=bool), np.repeat(keep_lm, 2)])
        self._x = self._x[keep]
        self._P = self._P[np.ix_(keep, keep)]
        self._ids = self._ids[keep_lm]
        self._l_first = self._l_first[keep_lm]
        self._obs = self._obs[keep_lm]
        self._expected = self._expected[keep_lm]
        self._confirmed = self._confirmed[keep_lm]
        self._descriptors = [d for d, k in zip(self._descriptors, keep_lm, strict=True) if k]
        self._desc_cache.clear()
        self._row = {int(lid): j for j, lid in enumerate(self._ids)}
