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

The package: :mod:`.filter` (:class:`EkfSlam`: prediction, update, Jacobians),
:mod:`.state` (x, P, the constructor and accessors), :mod:`.association` (gates, descriptors,
joint compatibility), :mod:`.upkeep` (new, confirmed and deleted landmarks),
:mod:`.readings` (:class:`SlamReadings` in, :class:`UpdateResult` out) and :mod:`.config`
(:class:`EkfSlamConfig`). The χ² helpers are in :mod:`server.core.stats`.
"""

from .config import CHI2_2DOF_99, EkfSlamConfig
from .filter import EkfSlam
from .readings import (
    BY_GATE,
    BY_ID,
    NEW,
    REJECTED,
    AssociationStats,
    Descriptor,
    LandmarkEstimates,
    SlamReadings,
    UpdateResult,
)

__all__ = [
    "BY_GATE",
    "BY_ID",
    "CHI2_2DOF_99",
    "NEW",
    "REJECTED",
    "AssociationStats",
    "Descriptor",
    "EkfSlam",
    "EkfSlamConfig",
    "LandmarkEstimates",
    "SlamReadings",
    "UpdateResult",
]
