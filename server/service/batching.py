"""A worker's batch of filter steps: the frames of its robots that became ready within
``batch_window_ms`` of each other, stepped in ONE :func:`server.core.step_batch` call.

A session whose batch is set does not step its filter when a frame is ready: it prepares
the step's inputs (:class:`StepInputs`) and adds them here. Its odometry increments wait
here too (:meth:`WorkerBatch.add_odometry`): the increment before a frame is that frame's
step's motion update (``step_batch`` gives a robot's increment and step, taken together,
exactly what ``Localizer.predict`` then ``Localizer.step`` give), and one that no frame
follows is applied alone, in one batched motion update, when the batch is flushed. The
worker flushes the batch once the window since its first entry has passed, before it runs
any call (control, reads, ``wait_idle``), before a payload of a robot whose frame is in the
batch, on its hold tick and when it stops; a session flushes it itself before anything
else touches its filter (another odometry increment, another frame, a new map). So each
robot's updates keep their time order, and since ``step_batch`` gives each robot bit for
bit the result it gets stepped alone, a robot's poses do not depend on the batch it was
stepped in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from server.core.batch import predict_batch, step_batch
from server.core.localizer import BeaconReadings, LandmarkReadings
from server.core.localizer_io import StepResult
from server.core.types import FloatArray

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


@dataclass
class _Entry:
    """A session's part of the batch: the odometry increment (3,) that its step starts
    with (None: none), and the frame's step (None: the increment alone)."""

    session: RobotSession
    odometry: FloatArray | None = None
    step: StepInputs | None = None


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
        self._entries: dict[int, _Entry] = {}
        """By ``id(session)``, in the order added."""
        self.opened = 0.0
        """``time.monotonic()`` when the first entry of the current batch was added."""
        self.batches = 0
        """Flushes that stepped frames."""
        self.stepped = 0
        """Frames stepped."""
        self.moved = 0
        """Odometry increments applied in a flush (with their frame's step or alone)."""
        self.failed = 0
        """Frames (or increments alone) lost to a robot's step that failed even alone."""

    def _entry(self, session: RobotSession) -> _Entry:
        if not self._entries:
            self.opened = time.monotonic()
        entry = self._entries.get(id(session))
        if entry is None:
            entry = self._entries[id(session)] = _Entry(session)
        return entry

    def add_odometry(self, session: RobotSession, odometry: FloatArray) -> None:
        """Defer ``session``'s motion update by ``odometry`` (3,), a finite increment (dx,
        dy, dθ) in the robot frame of the previous pose, to its next frame's step or the
        flush (the session settles before adding a second)."""
        entry = self._entry(session)
        assert entry.odometry is None and entry.step is None, "settle the session first"
        entry.odometry = odometry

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
        entry = self._entry(session)
        assert entry.step is None, "settle the session first"
        entry.step = StepInputs(readings=readings, beacons=beacons, t=t, now=now)

    def take_odometry(self, session: RobotSession) -> FloatArray | None:
        """Take back ``session``'s increment that no frame has joined yet (None if there is
        none, or a frame waits too): the session applies it alone before its next one, so
        that a robot whose odometry outpaces its frames does not flush the whole batch."""
        entry = self._entries.get(id(session))
        if entry is None or entry.step is not None:
            return None
        del self._entries[id(session)]
        return entry.odometry

    def holds(self, session: RobotSession) -> bool:
        """Whether a frame of ``session`` waits in the batch (an increment alone joins
        the frame that follows it)."""
        entry = self._entries.get(id(session))
        return entry is not None and entry.step is not None

    def involves(self, session: RobotSession) -> bool:
        """Whether anything of ``session`` (a frame or an increment) waits in the batch."""
        return id(session) in self._entries

    def __len__(self) -> int:
        return len(self._entries)

    def due(self) -> float:
        """The ``time.monotonic()`` at which the batch must be flushed."""
        return self.opened + self.window_s

    def flush(self) -> None:
        """Step every deferred frame in one ``step_batch`` call (each with the increment
        before it), apply the increments no frame followed in one ``predict_batch`` call,
        and hand the snapshots to ``applied``. If that fails, each robot is stepped again
        alone (a batch of one, the same path), so only a robot whose own step fails loses
        its frame (logged, counted in :attr:`failed`); a robot whose particles the failed
        call had moved already is stepped without its increment (not moved twice)."""
        entries = list(self._entries.values())
        if not entries:
            return
        self._entries = {}
        t0 = time.perf_counter()
        before = [e.session.localizer.poses for e in entries]
        try:
            done = self._step(entries)
        except Exception:
            robots = ", ".join(e.session.robot_id for e in entries)
            log.exception(
                "batched step of %d robots failed (%s); stepping each alone",
                len(entries),
                robots[:300],
            )
            done = []
            for e, poses in zip(entries, before, strict=True):
                untouched = e.session.localizer.poses is poses
                retry = _Entry(e.session, e.odometry if untouched else None, e.step)
                if retry.odometry is None and retry.step is None:
                    continue  # its increment alone, applied by the failed call
                try:
                    done += self._step([retry])
                except Exception:
                    self.failed += 1
                    log.exception(
                        "the step of robot %s failed: its %s is lost",
                        e.session.robot_id,
                        "increment" if e.step is None else "frame",
                    )
        if not done:
            return
        self.batches += 1
        self.stepped += len(done)
        self.applied([e.session.finish(r, e.step.t, e.step.now) for e, r in done], t0)  # type: ignore[union-attr]

    def _step(self, entries: list[_Entry]) -> list[tuple[_Entry, StepResult]]:
        """The increments alone in one ``predict_batch`` call, then the frames in one
        ``step_batch`` call: the entries with frames and their results."""
        alone = [e for e in entries if e.step is None]
        items = [e for e in entries if e.step is not None]
        if alone:
            predict_batch([e.session.localizer for e in alone], [e.odometry for e in alone])  # type: ignore[misc]
            self.moved += len(alone)
        if not items:
            return []
        results = step_batch(
            [e.session.localizer for e in items],
            [e.odometry for e in items],
            [e.step.readings for e in items],  # type: ignore[union-attr]
            [e.step.beacons for e in items],  # type: ignore[union-attr]
        )
        self.moved += sum(e.odometry is not None for e in items)
        return list(zip(items, results, strict=True))
