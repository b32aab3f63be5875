"""A worker's batch of filter steps: the frames of its robots that became ready within
``batch_window_ms`` of each other, stepped in ONE :func:`server.core.step_batch` call.

A session whose batch is set does not step its filter when a frame is ready: it prepares
the step's inputs (:class:`StepInputs`) and adds them here. The
worker flushes the batch once the window since its first frame has passed, before it runs
any call (control, reads, ``wait_idle``), before a payload of a robot already in the
batch, on its hold tick and when it stops; a session flushes it itself before anything
else touches its filter (odometry, another frame, a new map). So each robot's updates keep
their time order, and since ``step_batch`` gives each robot bit for bit the result it gets
stepped alone, a robot's poses do not depend on the batch it was stepped in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from server.core.batch import step_batch
from server.core.localizer import BeaconReadings, LandmarkReadings

if TYPE_CHECKING:
    from server.service.session import RobotSession, Snapshot

log = logging.getLogger("beaconloc.service")


@dataclass(frozen=True)
class StepInputs:
    """One frame's filter step, prepared and waiting in a batch: the landmark readings and
    beacon detections for the step, the frame's robot time ``t`` and the service time
    ``now`` it was released at."""

    readings: LandmarkReadings
    beacons: BeaconReadings
    t: float
    now: float


class WorkerBatch:
    """The steps one worker has deferred, flushed together.

    Args:
        window_s: how long (s, monotonic) the first step added may wait for others.
        applied: counts and publishes a flush's snapshots (with the ``perf_counter()``
            the step began at), as for a step taken at once.
    """

    def __init__(
        self, window_s: float, applied: Callable[[Sequence[Snapshot], float], None]
    ) -> None:
        self.window_s = window_s
        self.applied = applied
        self._items: list[tuple[RobotSession, StepInputs]] = []
        self._members: set[int] = set()
        self.opened = 0.0
        """``time.monotonic()`` when the first step of the current batch was added."""
        self.batches = 0
        self.stepped = 0

    def add(
        self,
        session: RobotSession,
        readings: LandmarkReadings,
        beacons: BeaconReadings,
        *,
        t: float,
        now: float,
    ) -> None:
        """Defer ``session``'s step for its frame of robot time ``t`` (released at service
        time ``now``), at most one per session (it settles before adding another).

        Args:
            session: the robot's session (this worker's).
            readings: the step's landmark readings, ``index`` (K,) rows of the session's
                landmark map and ``z`` (K, 2) range and bearing, robot frame.
            beacons: the step's detections, (B,) in the order of the session's beacons.
            t: the frame's robot time (s).
            now: the service time (Unix s) the frame was released at.
        """
        inputs = StepInputs(readings=readings, beacons=beacons, t=t, now=now)
        if not self._items:
            self.opened = time.monotonic()
        self._items.append((session, inputs))
        self._members.add(id(session))

    def holds(self, session: RobotSession) -> bool:
        return id(session) in self._members

    def __len__(self) -> int:
        return len(self._items)

    def due(self) -> float:
        """The ``time.monotonic()`` at which the batch must be flushed."""
        return self.opened + self.window_s

    def flush(self) -> None:
        """Step every deferred robot in one ``step_batch`` call and hand the snapshots to
        ``applied``. If the step fails, the batch's frames are lost (logged)."""
        items = self._items
        if not items:
            return
        self._items = []
        self._members = set()
        t0 = time.perf_counter()
        try:
            results = step_batch(
                [s.localizer for s, _ in items],
                [None] * len(items),
                [inp.readings for _, inp in items],
                [inp.beacons for _, inp in items],
            )
        except Exception:
            robots = ", ".join(s.robot_id for s, _ in items)
            log.exception("batched step of %d robots failed (%s)", len(items), robots[:300])
            return
        self.batches += 1
        self.stepped += len(items)
        snaps = [s.finish(r, inp.t, inp.now) for (s, inp), r in zip(items, results, strict=True)]
        self.applied(snaps, t0)
