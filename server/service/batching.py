"""A worker's batch of filter steps: the frames of its robots that became ready within
``batch_window_ms`` of each other, stepped in ONE :func:`server.core.step_batch` call.

This is the one stepping path: a session never steps its filter itself. When a frame is
ready it prepares the step's inputs (:class:`StepInputs`) and adds them here, through the
narrow :class:`StepPort` it is handed (it never sees the batch); the step's result comes
back to it through the worker (``RobotSession.finish``). A window of 0 steps a frame or an
increment as soon as it is added (a batch of one). Its odometry increments wait here too
(:meth:`WorkerBatch.add_odometry`): the increment before a frame is that frame's
step's motion update (``step_batch`` gives a robot's increment and step, taken together,
exactly what ``Localizer.predict`` then ``Localizer.step`` give), and one that no frame
follows is applied alone, in one batched motion update, when the batch is flushed. The
worker flushes the batch once the window since its first entry has passed, before it runs
any call (control, reads, ``wait_idle``), before a payload of a robot whose frame is in the
batch, on its hold tick and when it stops; a session has it flushed
(:meth:`StepPort.settle`) before anything else touches its filter (another frame, a new
map), and a robot's next increment flushes it if a frame of that robot waits. So each
robot's updates keep their time order, and since ``step_batch`` gives each robot bit for
bit the result it gets stepped alone, a robot's poses do not depend on the batch it was
stepped in.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from server.core.batch import predict_batch, step_batch
from server.core.laser_model import LaserScan
from server.core.localizer import BeaconReadings, LandmarkReadings, Localizer
from server.core.localizer_io import StepResult
from server.core.types import FloatArray

log = logging.getLogger("beaconloc.service")


@dataclass(frozen=True)
class StepInputs:
    """One frame's filter step, prepared and waiting in a batch: the landmark readings and
    beacon detections for the step, the frame's robot time ``t``, the service time
    ``now`` it was released at, and the frame's laser scan (sensor frame; None: none, or
    the robot's map has no grid)."""

    readings: LandmarkReadings
    beacons: BeaconReadings
    t: float
    now: float
    scan: LaserScan | None = None


@dataclass(frozen=True)
class StepDone:
    """A frame's step taken: the robot's id, the step's inputs and its result."""

    robot_id: str
    inputs: StepInputs
    result: StepResult


class StepPort(Protocol):
    """What a session may do with its worker's batch (:class:`WorkerBatch`): defer its
    filter's updates, and have its own deferred updates stepped before it touches its
    filter again. Keyed by robot id; the localizer is the robot's
    filter, which the step reads and writes."""

    def add_odometry(self, robot_id: str, localizer: Localizer, odometry: FloatArray) -> None:
        """Defer a motion update (see :meth:`WorkerBatch.add_odometry`)."""

    def add(self, robot_id: str, localizer: Localizer, step: StepInputs) -> None:
        """Defer a frame's step (see :meth:`WorkerBatch.add`)."""

    def settle(self, robot_id: str, *, frame_only: bool = False) -> None:
        """Step the batch if it holds anything of the robot (with ``frame_only``: a frame)."""


@dataclass
class _Entry:
    """A robot's part of the batch: its filter, the odometry increment (3,) that its step
    starts with (None: none), and the frame's step (None: the increment alone)."""

    robot_id: str
    localizer: Localizer
    odometry: FloatArray | None = None
    step: StepInputs | None = None


class WorkerBatch:
    """The steps one worker has deferred, flushed together (a :class:`StepPort`).

    Args:
        window_s: how long (s, monotonic) the first step added may wait for others; 0:
            a frame's step is taken as soon as it is added.
        done: takes a flush's steps (with the ``perf_counter()`` the flush began at); the
            worker hands each result to its robot's session and publishes the snapshots.
    """

    def __init__(self, window_s: float, done: Callable[[Sequence[StepDone], float], None]) -> None:
        self.window_s = window_s
        self.done = done
        self._entries: dict[str, _Entry] = {}
        """By robot id, in the order added."""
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

    def _entry(self, robot_id: str, localizer: Localizer) -> _Entry:
        if not self._entries:
            self.opened = time.monotonic()
        entry = self._entries.get(robot_id)
        if entry is None:
            entry = self._entries[robot_id] = _Entry(robot_id, localizer)
        assert entry.localizer is localizer, "one filter per robot"
        return entry

    def add_odometry(self, robot_id: str, localizer: Localizer, odometry: FloatArray) -> None:
        """Defer the motion update of ``robot_id``'s filter by ``odometry`` (3,), a finite
        increment (dx, dy, dθ) in the robot frame of the previous pose, to its next frame's
        step or the flush; with a window of 0 it is applied at once. A frame of the robot
        waiting here is stepped first (the batch is flushed); an increment of it that no
        frame has joined is applied alone first, so that a robot whose odometry outpaces
        its frames does not flush the whole batch."""
        entry = self._entries.get(robot_id)
        if entry is not None and entry.step is not None:
            self.flush()
        elif entry is not None and entry.odometry is not None:
            del self._entries[robot_id]
            predict_batch([entry.localizer], [entry.odometry])  # (not a flush's: not counted)
        entry = self._entry(robot_id, localizer)
        entry.odometry = odometry
        if self.window_s <= 0:
            self.flush()

    def add(self, robot_id: str, localizer: Localizer, step: StepInputs) -> None:
        """Defer the step of ``robot_id``'s filter for one frame, at most one per robot
        (its session settles before adding another); with a window of 0 it is taken at
        once (with the increment before it).

        Args:
            robot_id: the robot (one of this worker's).
            localizer: the robot's filter.
            step: the step's readings (``index`` (K,) rows of the session's landmark map,
                ``z`` (K, 2) range and bearing, robot frame), its detections ((B,), in the
                order of the session's beacons), its scan (or None), the frame's robot
                time and release time.
        """
        entry = self._entry(robot_id, localizer)
        assert entry.step is None, "settle the session first"
        entry.step = step
        if self.window_s <= 0:
            self.flush()

    def holds(self, robot_id: str) -> bool:
        """Whether a frame of ``robot_id`` waits in the batch (an increment alone joins
        the frame that follows it)."""
        entry = self._entries.get(robot_id)
        return entry is not None and entry.step is not None

    def involves(self, robot_id: str) -> bool:
        """Whether anything of ``robot_id`` (a frame or an increment) waits in the batch."""
        return robot_id in self._entries

    def settle(self, robot_id: str, *, frame_only: bool = False) -> None:
        """Flush the batch if it holds a frame of ``robot_id`` or (unless ``frame_only``)
        an increment of it: a session calls this before anything else touches its filter,
        so that its updates keep their time order."""
        if self.holds(robot_id) if frame_only else self.involves(robot_id):
            self.flush()

    def __len__(self) -> int:
        return len(self._entries)

    def due(self) -> float:
        """The ``time.monotonic()`` at which the batch must be flushed."""
        return self.opened + self.window_s

    def flush(self) -> None:
        """Step every deferred frame in one ``step_batch`` call (each with the increment
        before it), apply the increments no frame followed in one ``predict_batch`` call,
        and hand the steps to ``done``. If that fails, each robot is stepped again
        alone (a batch of one, the same path), so only a robot whose own step fails loses
        its frame (logged, counted in :attr:`failed`); a robot whose particles the failed
        call had moved already is stepped without its increment (not moved twice)."""
        entries = list(self._entries.values())
        if not entries:
            return
        self._entries = {}
        t0 = time.perf_counter()
        before = [e.localizer.poses for e in entries]
        try:
            done = self._step(entries)
        except Exception:
            robots = ", ".join(e.robot_id for e in entries)
            log.exception(
                "batched step of %d robots failed (%s); stepping each alone",
                len(entries),
                robots[:300],
            )
            done = []
            for e, poses in zip(entries, before, strict=True):
                untouched = e.localizer.poses is poses
                retry = _Entry(e.robot_id, e.localizer, e.odometry if untouched else None, e.step)
                if retry.odometry is None and retry.step is None:
                    continue  # its increment alone, applied by the failed call
                try:
                    done += self._step([retry])
                except Exception:
                    self.failed += 1
                    log.exception(
                        "the step of robot %s failed: its %s is lost",
                        e.robot_id,
                        "increment" if e.step is None else "frame",
                    )
        if not done:
            return
        self.batches += 1
        self.stepped += len(done)
        self.done([StepDone(e.robot_id, e.step, r) for e, r in done], t0)  # type: ignore[arg-type]

    def _step(self, entries: list[_Entry]) -> list[tuple[_Entry, StepResult]]:
        """The increments alone in one ``predict_batch`` call, then the frames in one
        ``step_batch`` call: the entries with frames and their results."""
        if self.window_s <= 0 and len(entries) == 1:
            # no window: the filter's own methods, which are these calls on a batch of one
            (e,) = entries
            if e.step is None:
                e.localizer.predict(e.odometry)  # type: ignore[arg-type]
                self.moved += 1
                return []
            result = e.localizer.step(e.odometry, e.step.readings, e.step.beacons, e.step.scan)
            self.moved += e.odometry is not None
            return [(e, result)]
        alone = [e for e in entries if e.step is None]
        items = [e for e in entries if e.step is not None]
        if alone:
            predict_batch([e.localizer for e in alone], [e.odometry for e in alone])  # type: ignore[misc]
            self.moved += len(alone)
        if not items:
            return []
        results = step_batch(
            [e.localizer for e in items],
            [e.odometry for e in items],
            [e.step.readings for e in items],  # type: ignore[union-attr]
            [e.step.beacons for e in items],  # type: ignore[union-attr]
            [e.step.scan for e in items],  # type: ignore[union-attr]
        )
        self.moved += sum(e.odometry is not None for e in items)
        return list(zip(items, results, strict=True))
