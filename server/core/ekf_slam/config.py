"""Tuning of the EKF-SLAM filter: :class:`EkfSlamConfig` (see the :mod:`server.core.ekf_slam`
docstring for the model its switches select)."""

from __future__ import annotations

from dataclasses import dataclass

CHI2_2DOF_99 = 9.21
"""χ²(2) 99% quantile: the default association gate."""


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
