"""What one :meth:`~server.core.localizer.Localizer.step` takes (:class:`LandmarkReadings`,
:class:`BeaconReadings`) and returns (:class:`StepResult`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .agreement import AgreementSummary
from .health import Health
from .modes import Mode
from .particles import PoseEstimate
from .types import BoolArray, FloatArray, IntArray


@dataclass(frozen=True, kw_only=True)
class LandmarkReadings:
    """One step's landmark readings. ``index``: (K,) rows of the LandmarkMap; ``z``: (K, 2).

    ``reading``: (K,) or None. None: each row is a reading of its own landmark. Set: rows
    with equal values are the hypotheses of one reading whose landmark is ambiguous (it
    looks like several landmarks of the map), each with the same z and one candidate
    landmark; the reading's likelihood is the equal-weight mixture over them.

    ``observed``: whether the landmark sensor took this frame at all. A frame that read
    nothing is evidence (the landmarks in view were not read: :mod:`.unseen`); a step
    without one (beacons only, :meth:`no_frame`) is not.
    """

    index: IntArray
    z: FloatArray
    reading: IntArray | None = None
    observed: bool = True

    def __post_init__(self) -> None:
        if self.reading is not None and np.shape(self.reading) != np.shape(self.index):
            raise ValueError(
                f"LandmarkReadings.reading has shape {np.shape(self.reading)}, "
                f"expected {np.shape(self.index)} (one value per row of index)"
            )

    @classmethod
    def empty(cls) -> LandmarkReadings:
        """A frame that read no landmark."""
        return cls(index=np.zeros(0, dtype=np.int64), z=np.zeros((0, 2)))

    @classmethod
    def no_frame(cls) -> LandmarkReadings:
        """No frame of the landmark sensor on this step (it says nothing about landmarks)."""
        return cls(index=np.zeros(0, dtype=np.int64), z=np.zeros((0, 2)), observed=False)


@dataclass(frozen=True, kw_only=True)
class BeaconReadings:
    """One step's beacon readings: ``detected`` (B,) bool; ``rssi`` (B,) dBm, NaN if none."""

    detected: BoolArray
    rssi: FloatArray

    @classmethod
    def none_detected(cls, n_beacons: int) -> BeaconReadings:
        return cls(detected=np.zeros(n_beacons, dtype=bool), rssi=np.full(n_beacons, np.nan))


@dataclass(frozen=True, kw_only=True)
class StepResult:
    """What one step produced. ``estimate`` is the reported pose (see the module doc)."""

    estimate: PoseEstimate
    health: Health
    n_particles: int
    fit: float | None
    """Per-reading fit of this step's landmark readings (None without readings)."""
    initialized: str | None = None
    """'room' or 'beacon:<id>' on the step that seeded the particles."""
    respread: str | None = None
    """'<beacon id>' when consistency control re-spread the particles this step."""
    reseeded: str | None = None
    """Why the particle set was unusable this step (non-finite, empty, all weights zero)
    and was re-seeded (``initialized`` says where); the step then reports ``lost``."""
    injected: int = 0
    """Particles replaced by sensor resetting or random injection."""
    contradicted: str | None = None
    """'<beacon id>' when that beacon's detections contradicted the cloud enough this step
    to inject a competing hypothesis (:mod:`.beacon_evidence`)."""
    resampled: bool = False
    modes: tuple[Mode, ...] = ()
    """The belief's hypotheses (at most :data:`~.modes.MAX_MODES`): the mode reported
    first (``estimate`` is its mean, with a covariance that covers them all; it is the
    heaviest unless the mode reported last is still at least half as heavy), then the
    others heaviest first."""
    agreement: AgreementSummary | None = None
    """What the step learnt about the data (:mod:`.agreement`): the landmarks and beacons
    whose readings disagree with the belief, and the readings left out; None where the
    strategy keeps no tallies."""
