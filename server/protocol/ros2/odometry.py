"""From a robot's ``nav_msgs/msg/Odometry`` poses to BeaconLoc's odometry increments,
aligned with the stamps of its readings.

A ROS robot publishes its pose in its ``odom`` frame at its own rate; BeaconLoc's filter
takes *increments* (the motion from the previous odometry message's pose, in the robot
frame of that pose) and applies a frame of readings at the pose odometry has reached at
the frame's time. :class:`OdometryAligner` bridges the two:

* the first odometry message gives a zero increment at its stamp (it starts the count);
* every later one gives the increment from the last pose handed on to its own pose, at
  its stamp; but first, for each reading stamp that lies between the previous odometry
  message and this one, the increment to the pose *interpolated* at that stamp (positions
  linearly, the heading along the shorter turn), so that the readings are applied at the
  pose the robot had when it took them;
* a reading stamped at or before the latest odometry message (it came late) is applied
  at the latest odometry pose, as the service does for its native clients;
* an odometry message not newer than the previous one is ignored (counted in
  :attr:`OdometryAligner.stale`).

Poses are ``(x, y, θ)`` in the odometry frame; increments ``(dx, dy, dθ)``.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, field

from .convert import between, interpolate

Pose = tuple[float, float, float]
T_EPS = 1e-9
"""Stamps this close are one time (nanosecond stamps as float seconds)."""


@dataclass(frozen=True)
class Increment:
    """The odometry motion from the previous increment's end to the pose at ``t``."""

    t: float
    dx: float
    dy: float
    dtheta: float


@dataclass
class OdometryAligner:
    """One robot's odometry stream, turned into :class:`Increment` s (see the module)."""

    history: int = 512
    """Odometry-frame poses kept for :meth:`pose_at` (the increments' ends)."""
    stale: int = 0
    _last: tuple[float, Pose] | None = None
    _sent: tuple[float, Pose] | None = None
    _pending: list[float] = field(default_factory=list)
    _poses: deque[tuple[float, Pose]] = field(default_factory=deque)

    def reading(self, t: float) -> None:
        """A reading stamped ``t`` was received: the next odometry message past ``t``
        ends an increment at ``t``."""
        if self._last is not None and t <= self._last[0] + T_EPS:
            return  # odometry is past it already: applied at the latest pose
        i = bisect.bisect_left(self._pending, t - T_EPS)
        if i < len(self._pending) and abs(self._pending[i] - t) <= T_EPS:
            return
        self._pending.insert(i, t)
        if len(self._pending) > self.history:  # readings without odometry: keep the newest
            del self._pending[0]

    def odometry(self, t: float, pose: Pose) -> list[Increment]:
        """The increments up to the odometry pose ``pose`` stamped ``t``."""
        if self._last is None:
            self._last = self._sent = (t, pose)
            self._pending = [s for s in self._pending if s > t + T_EPS]
            self._remember(t, pose)
            return [Increment(t, 0.0, 0.0, 0.0)]
        t0, p0 = self._last
        if t <= t0 + T_EPS:
            self.stale += 1
            return []
        assert self._sent is not None
        out: list[Increment] = []
        sent_t, sent = self._sent
        while self._pending and self._pending[0] <= t + T_EPS:
            s = self._pending.pop(0)
            if s <= sent_t + T_EPS or s >= t - T_EPS:
                continue  # at the previous end, or this message's own stamp
            at = interpolate(p0, pose, (s - t0) / (t - t0))
            out.append(Increment(s, *between(sent, at)))
            sent_t, sent = s, at
            self._remember(s, at)
        out.append(Increment(t, *between(sent, pose)))
        self._last = self._sent = (t, pose)
        self._remember(t, pose)
        return out

    def _remember(self, t: float, pose: Pose) -> None:
        self._poses.append((t, pose))
        while len(self._poses) > self.history:
            self._poses.popleft()

    def pose_at(self, t: float) -> Pose | None:
        """The odometry-frame pose an increment ended at, at ``t`` (the latest one at or
        before ``t``; None before the first)."""
        best: Pose | None = None
        for s, pose in reversed(self._poses):
            if s <= t + T_EPS:
                best = pose
                break
        return best

    @property
    def latest(self) -> tuple[float, Pose] | None:
        """``(t, pose)`` of the newest odometry message."""
        return self._last
