"""The maps the filter localizes on: point landmarks and artificial beacons (world frame)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .types import BoolArray, FloatArray, IntArray


@dataclass(frozen=True)
class LandmarkMap:
    """Point landmarks. ``ids``: (L,) int64; ``xy``: (L, 2) world frame, metres."""

    ids: IntArray
    xy: FloatArray
    _index: dict[int, int] = field(init=False, repr=False, compare=False)
    _sorted: tuple[IntArray, IntArray] = field(init=False, repr=False, compare=False)
    """The ids sorted (stably) and the row of each: the vectorized look-up of :meth:`indices`."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {int(i): k for k, i in enumerate(self.ids)})
        order = np.argsort(self.ids, kind="stable")
        object.__setattr__(self, "_sorted", (self.ids[order], order.astype(np.int64)))

    @classmethod
    def from_arrays(cls, ids: ArrayLike, xy: ArrayLike) -> LandmarkMap:
        return cls(np.asarray(ids, dtype=np.int64), np.asarray(xy, dtype=np.float64)[:, :2])

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def indices(self, ids: ArrayLike) -> IntArray:
        """Row index of each id (K,); -1 where the id is not in the map (an id the map
        holds twice: its last row). One binary search for all K integer ids; a handful
        (K ≤ 8, a range-bearing frame's usual count) by the dict, which is cheaper there
        (measured: K = 4, 3.3 µs by the dict, 5.9 µs searched; K = 100, 25 / 6.8 µs;
        K = 2000, 401 / 44 µs)."""
        q = np.asarray(ids)
        if q.dtype.kind not in "iu" or q.ndim != 1 or q.shape[0] <= 8:
            return np.array([self._index.get(int(i), -1) for i in q.ravel()], dtype=np.int64)
        keys, rows = self._sorted
        if keys.shape[0] == 0:
            return np.full(q.shape[0], -1, dtype=np.int64)
        pos = np.searchsorted(keys, q, side="right") - 1  # the last key ≤ q (-1: none)
        hit = keys[pos] == q  # (pos -1 reads the last key, which is > q: no hit)
        return np.where(hit, rows[pos], -1)


@dataclass(frozen=True)
class BeaconMap:
    """Artificial beacons with circular scopes.

    ``ids``: B names; ``xy``: (B, 2) mount positions projected on the floor (world frame);
    ``radius``: (B,) scope radius in metres; ``is_radio``: (B,) True for radio (RSSI)
    beacons, False for IR beacons (a detection disc). ``radio_params``: (B, 3) per-beacon
    RSSI model (tx power at 1 m in dBm, path-loss exponent, sigma in dB); NaN entries take
    the filter's :class:`~server.core.beacon_model.RadioBeaconModel` defaults.
    """

    ids: tuple[str, ...]
    xy: FloatArray
    radius: FloatArray
    is_radio: BoolArray
    radio_params: FloatArray | None = None
    _index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_index", {b: k for k, b in enumerate(self.ids)})
        if self.radio_params is None:
            object.__setattr__(self, "radio_params", np.full((len(self.ids), 3), np.nan))

    @classmethod
    def empty(cls) -> BeaconMap:
        return cls((), np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool))

    @classmethod
    def from_arrays(
        cls,
        ids: tuple[str, ...],
        xy: ArrayLike,
        radius: ArrayLike,
        kind: tuple[str, ...],
        radio_params: ArrayLike | None = None,
    ) -> BeaconMap:
        return cls(
            tuple(ids),
            np.asarray(xy, dtype=np.float64).reshape(-1, 2),
            np.asarray(radius, dtype=np.float64).reshape(-1),
            np.array([k == "radio" for k in kind], dtype=bool),
            None
            if radio_params is None
            else np.asarray(radio_params, dtype=np.float64).reshape(-1, 3),
        )

    def __len__(self) -> int:
        return len(self.ids)

    def index(self, beacon_id: str) -> int:
        """Row of ``beacon_id``, or -1 if it is not on the map."""
        return self._index.get(beacon_id, -1)
