"""One frame of readings for :class:`~server.core.ekf_slam.EkfSlam`, and what an update did.

:class:`SlamReadings` validates a frame (ranges, bearings, ids, descriptors);
:class:`UpdateResult` and the outcome codes (REJECTED, BY_ID, BY_GATE, NEW) say what one
update did with each reading; :class:`AssociationStats` counts the outcomes;
:class:`LandmarkEstimates` is the map part of the state.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..se2 import wrap_angle
from ..types import BoolArray, FloatArray, IntArray

Descriptor = NDArray[np.float64] | NDArray[np.uint8]
"""A landmark descriptor: a 1-D float array (compared by L2 distance after normalizing each
to unit length) or a 1-D uint8 array (compared by Hamming distance in bits)."""

# Reading association outcomes (UpdateResult.kind).
REJECTED = 0
"""Neither matched nor used: ambiguous, gated out, or a second claim on one landmark."""
BY_ID = 1
"""Matched to a landmark through the reading's id."""
BY_GATE = 2
"""Matched by Mahalanobis nearest neighbour inside the gate (id unknown)."""
NEW = 3
"""Started a new landmark."""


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

    Args:
        z: Range (m, > 0) and bearing (rad, robot frame; wrapped on entry) of K readings,
            finite. Shape (K, 2); stored as float64.
        ids: The landmark id of each reading, or -1 when unknown. Shape (K,), integers
            ≥ -1, stored as int64; None: every id unknown.
        descriptors: K entries, each None or a descriptor (bytes or a 1-D array, see
            :data:`Descriptor`), stored as a tuple; None: no descriptors.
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
