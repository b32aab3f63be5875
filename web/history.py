"""What the viewer remembers: the newest snapshot of every robot, a ring buffer of recent
ones (for scrubbing back), true poses, beacon detections and, while a robot runs a
mapping session, the EKF's path.

A mapping snapshot carries a copy of the whole landmark map. The newest snapshot always
keeps its own; in the ring buffer, a snapshot within ``mapping_keep_s`` of the last kept
copy shares that copy instead (the map scrubbed back is at most that much older than the
pose), which bounds the buffer's memory at O(landmarks × seconds / mapping_keep_s).

Writers are the service's filter workers (:meth:`History.add_snapshot`) and the bus
threads (truth, detections); each write is O(1) under one short lock and never blocks.
The render thread reads. Times: ``received`` is this process's monotonic clock when the
viewer got the item (what "seconds ago" refers to); ``t`` is the robot's clock, used to
line the true pose up with the estimate of the same instant.
"""

from __future__ import annotations

import bisect
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from server.core.ekf_slam import LandmarkEstimates
from server.service.fleet import RemotePose
from server.service.session import Snapshot
from web.geometry import FloatArray

TruthPose = tuple[float, float, float, float]
"""(t robot time s, x m, y m, theta rad)."""


@dataclass
class _Track:
    snapshots: deque[tuple[float, Snapshot]]
    path: deque[tuple[float, float, float]]
    """(t, x, y) of every estimate, the last ``max_path``."""
    truth: deque[TruthPose]
    index: int
    """Order of appearance (its colour)."""
    mapping_path: deque[tuple[float, float, float]]
    """(t, x, y) of the EKF pose of the current (or last) mapping session."""
    mapping_session: int = -1
    kept_landmarks: LandmarkEstimates | None = None
    kept_at: float = -math.inf


class History:
    """Per-robot ring buffers of the last ``seconds`` of snapshots (at most
    ``max_snapshots`` each), the last ``max_path`` estimated and true positions, and
    beacon detections."""

    def __init__(
        self,
        *,
        seconds: float = 30.0,
        max_snapshots: int = 1500,
        max_path: int = 3000,
        mapping_keep_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.seconds = seconds
        self.mapping_keep_s = mapping_keep_s
        self.max_snapshots = max_snapshots
        self.max_path = max_path
        self.clock = clock
        self._lock = threading.Lock()
        self._latest: dict[str, Snapshot] = {}
        self._tracks: dict[str, _Track] = {}
        self._appeared = 0
        """Tracks made so far (the next one's order of appearance)."""
        self._detections: dict[str, deque[float]] = {}
        self.snapshots_received = 0

    # ----------------------------------------------------------------- writers (O(1))
    def _track(self, robot_id: str) -> _Track:
        track = self._tracks.get(robot_id)
        if track is None:
            track = self._tracks[robot_id] = _Track(
                snapshots=deque(maxlen=self.max_snapshots),
                path=deque(maxlen=self.max_path),
                truth=deque(maxlen=self.max_path),
                index=self._appeared,
                mapping_path=deque(maxlen=self.max_path),
            )
            self._appeared += 1
        return track

    def add_snapshot(self, snap: Snapshot) -> None:
        now = self.clock()
        with self._lock:
            self._latest[snap.robot_id] = snap
            track = self._track(snap.robot_id)
            kept = snap
            m = snap.mapping
            if m is not None:
                if m.session != track.mapping_session:
                    track.mapping_session = m.session
                    track.mapping_path.clear()
                    track.kept_landmarks = None
                track.mapping_path.append((snap.t, float(m.pose[0]), float(m.pose[1])))
                if track.kept_landmarks is None or now - track.kept_at >= self.mapping_keep_s:
                    track.kept_landmarks = m.landmarks
                    track.kept_at = now
                else:
                    kept = replace(snap, mapping=replace(m, landmarks=track.kept_landmarks))
            track.snapshots.append((now, kept))
            track.path.append((snap.t, float(snap.mean[0]), float(snap.mean[1])))
            self.snapshots_received += 1

    def add_remote(self, pose: RemotePose) -> None:
        """Another instance's estimate of a robot: kept as a snapshot with no particles
        (its report carries none) and no mapping session, so the scenes draw its pose,
        modes and path."""
        self.add_snapshot(
            Snapshot(
                robot_id=pose.robot_id,
                seq=pose.seq,
                t=pose.t,
                server_time=pose.server_time,
                mean=pose.mean,
                cov=pose.cov,
                position_std=pose.position_std,
                heading_std=pose.heading_std,
                health=pose.health,
                n_particles=pose.n_particles,
                map_id=pose.map_id,
                particles=np.empty((0, 3)),
                modes=pose.modes,
            )
        )

    def add_truth(self, robot_id: str, t: float, x: float, y: float, theta: float) -> None:
        with self._lock:
            self._track(robot_id).truth.append((t, x, y, theta))

    def add_detections(self, beacon_ids: list[str]) -> None:
        if not beacon_ids:
            return
        now = self.clock()
        with self._lock:
            for bid in beacon_ids:
                times = self._detections.get(bid)
                if times is None:
                    times = self._detections[bid] = deque(maxlen=256)
                times.append(now)

    def forget(self, robot_id: str) -> None:
        """Drop everything kept of ``robot_id`` (a remote robot the fleet forgot)."""
        with self._lock:
            self._latest.pop(robot_id, None)
            self._tracks.pop(robot_id, None)

    # ----------------------------------------------------------------- readers
    def robot_ids(self) -> list[str]:
        """Robots seen, in order of appearance."""
        with self._lock:
            return sorted(self._tracks, key=lambda r: self._tracks[r].index)

    def colour_index(self, robot_id: str) -> int:
        with self._lock:
            track = self._tracks.get(robot_id)
            return 0 if track is None else track.index

    def latest(self, robot_id: str) -> Snapshot | None:
        with self._lock:
            return self._latest.get(robot_id)

    def latest_all(self) -> dict[str, Snapshot]:
        with self._lock:
            return dict(self._latest)

    def at(self, robot_id: str, seconds_ago: float, now: float | None = None) -> Snapshot | None:
        """The state ``seconds_ago`` back: the newest snapshot received at or before
        ``now - seconds_ago`` (the oldest one kept if all are newer; None if none).
        ``seconds_ago <= 0`` is the live state."""
        if seconds_ago <= 0.0:
            return self.latest(robot_id)
        when = (self.clock() if now is None else now) - seconds_ago
        with self._lock:
            track = self._tracks.get(robot_id)
            if track is None or not track.snapshots:
                return None
            items = list(track.snapshots)
        k = bisect.bisect_right(items, when, key=lambda item: item[0])
        return items[max(k - 1, 0)][1]

    def oldest_age(self, now: float | None = None) -> float:
        """Seconds back to the oldest snapshot kept (0 when none)."""
        now = self.clock() if now is None else now
        with self._lock:
            firsts = [tr.snapshots[0][0] for tr in self._tracks.values() if tr.snapshots]
        return max(0.0, now - min(firsts)) if firsts else 0.0

    def truth_at(self, robot_id: str, t: float) -> TruthPose | None:
        """The newest true pose with robot time ≤ ``t`` (+1 ms), or None."""
        with self._lock:
            track = self._tracks.get(robot_id)
            if track is None or not track.truth:
                return None
            if track.truth[-1][0] <= t + 1e-3:
                return track.truth[-1]
            items = list(track.truth)
        k = bisect.bisect_right(items, t + 1e-3, key=lambda item: item[0])
        return items[k - 1] if k > 0 else None

    def truth_path(self, robot_id: str, until_t: float, max_points: int) -> FloatArray:
        """(N, 2) true positions with robot time ≤ ``until_t``, the last ``max_points``."""
        with self._lock:
            track = self._tracks.get(robot_id)
            items = [] if track is None else list(track.truth)
        return _path(items, until_t, max_points)

    def path(self, robot_id: str, until_t: float, max_points: int) -> FloatArray:
        """(N, 2) estimated positions with robot time ≤ ``until_t``, the last ``max_points``."""
        with self._lock:
            track = self._tracks.get(robot_id)
            items = [] if track is None else list(track.path)
        return _path(items, until_t, max_points)

    def mapping_path(self, robot_id: str, until_t: float, max_points: int) -> FloatArray:
        """(N, 2) EKF positions of the robot's latest mapping session with robot time ≤
        ``until_t``, the last ``max_points``."""
        with self._lock:
            track = self._tracks.get(robot_id)
            items = [] if track is None else list(track.mapping_path)
        return _path(items, until_t, max_points)

    def lit(self, window_s: float, seconds_ago: float = 0.0) -> set[str]:
        """Beacons some robot detected within ``window_s`` before ``seconds_ago`` back."""
        until = self.clock() - max(0.0, seconds_ago)
        since = until - window_s
        out = set()
        with self._lock:
            for bid, times in self._detections.items():
                if not times or times[0] > until:
                    continue
                if times[-1] <= until:
                    if times[-1] >= since:
                        out.add(bid)
                    continue
                if any(since <= x <= until for x in times):
                    out.add(bid)
        return out

    def trim(self) -> None:
        """Drop snapshots older than ``seconds`` (keeping each robot's newest)."""
        cutoff = self.clock() - self.seconds
        with self._lock:
            for track in self._tracks.values():
                q = track.snapshots
                while len(q) > 1 and q[0][0] < cutoff:
                    q.popleft()


def _path(items: list[Any], until_t: float, max_points: int) -> FloatArray:
    if not items:
        return np.zeros((0, 2))
    arr = np.asarray([item[:3] for item in items], dtype=np.float64)
    k = int(np.searchsorted(arr[:, 0], until_t + 1e-3, side="right"))
    return arr[max(0, k - max_points) : k, 1:3]
