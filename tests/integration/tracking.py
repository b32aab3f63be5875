"""Records one robot's true and estimated positions from the bus (integration tests)."""

from __future__ import annotations

import threading

import numpy as np

from server.bus.base import Sample
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, Truth, decode, f64_array

KEYS = Keys()


class TrackRecorder:
    """Subscribes to ``robot_id``'s ``truth`` and ``pose`` through ``bus`` and pairs them
    by robot time. Close it before the bus."""

    def __init__(self, bus: ZenohBus, robot_id: str) -> None:
        self.truths: dict[float, np.ndarray] = {}
        self.poses: dict[float, np.ndarray] = {}
        self._lock = threading.Lock()
        self._subs = [
            bus.subscribe(KEYS.robot(robot_id, "truth"), self._on_truth),
            bus.subscribe(KEYS.robot(robot_id, "pose"), self._on_pose),
        ]

    def _on_truth(self, sample: Sample) -> None:
        m = decode(Truth, sample.payload)
        with self._lock:
            self.truths[round(m.t, 6)] = np.array([m.x, m.y])

    def _on_pose(self, sample: Sample) -> None:
        m = decode(PoseReport, sample.payload)
        with self._lock:
            self.poses[round(m.t, 6)] = f64_array("mean", m.mean)[:2]

    def errors(self) -> np.ndarray:
        """Position error (m) at every robot time seen in both streams, oldest first."""
        with self._lock:
            common = sorted(set(self.truths) & set(self.poses))
            return np.array([np.hypot(*(self.poses[t] - self.truths[t])) for t in common])

    def close(self) -> None:
        for sub in self._subs:
            sub.close()
