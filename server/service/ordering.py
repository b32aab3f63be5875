"""Per-robot ordering guards of a session: sequence numbers seen on a topic
(:class:`SeqTracker`) and the robot's clock (:class:`RobotClock`)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class SeqTracker:
    """Recent sequence numbers of one topic (duplicates and reordering)."""

    last: int = -1
    recent: deque[int] = field(default_factory=lambda: deque(maxlen=64))
    recent_set: set[int] = field(default_factory=set)

    def classify(self, seq: int) -> str:
        """'new', 'duplicate' or 'out_of_order' (and records the seq)."""
        if seq in self.recent_set:
            return "duplicate"
        if len(self.recent) == self.recent.maxlen:
            self.recent_set.discard(self.recent[0])
        self.recent.append(seq)
        self.recent_set.add(seq)
        if seq < self.last:
            return "out_of_order"
        self.last = seq
        return "new"


@dataclass
class RobotClock:
    """Guards a session against a robot clock that jumps.

    A message whose ``t`` lies more than ``max_jump_s`` from the latest accepted time
    (either way) is a *jump* and is rejected. A robot whose clock really was reset (a
    reboot, a resync) keeps sending in its new time base: once ``adopt_after`` messages
    in a row, spanning at least ``adopt_wall_s`` of wall time, agree with each other and
    no message of the old time base came in between, the new time base is adopted (a
    *reset*). A live robot's own messages cancel any candidate, so stray or forged
    timestamps can never move its clock.
    """

    max_jump_s: float = 30.0
    adopt_after: int = 20
    adopt_wall_s: float = 1.0
    last_t: float | None = None
    _cand_t: float | None = None
    _cand_n: int = 0
    _cand_since: float = 0.0

    def check(self, t: float, now: float) -> str | None:
        """None (accept), "forward"/"backward" (reject: a jump) or "reset" (adopt t)."""
        if self.last_t is None or abs(t - self.last_t) <= self.max_jump_s:
            self.last_t = t if self.last_t is None else max(self.last_t, t)
            self._cand_t, self._cand_n = None, 0
            return None
        if self._cand_t is not None and abs(t - self._cand_t) <= self.max_jump_s:
            self._cand_n += 1
            self._cand_t = max(self._cand_t, t)
        else:
            self._cand_t, self._cand_n, self._cand_since = t, 1, now
        if self._cand_n >= self.adopt_after and now - self._cand_since >= self.adopt_wall_s:
            self.last_t, self._cand_t, self._cand_n = self._cand_t, None, 0
            return "reset"
        return "forward" if t > self.last_t else "backward"
