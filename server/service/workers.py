"""The service's worker threads: each robot belongs to one (by a hash of its id).

Only a robot's worker touches its :class:`~server.service.session.RobotSession`, so a
filter step needs no lock, and one robot's burst or bad data delays only the robots
sharing its worker. A worker takes typed items from its inbox: a raw bus payload
(:class:`Payload`), a function to run on the worker (:class:`Call`, its result or error
set on the call's future) or :class:`Stop`. Between items, every ``hold_s``, it ticks:
releases the frames that waited long enough (once its inbox is empty), marks silent
robots offline and forgets robots offline for too long.

A worker is handed callables (:class:`WorkerHooks`), not the service.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TypeVar

from server.service.batching import StepDone, WorkerBatch
from server.service.session import RobotSession, Snapshot

log = logging.getLogger("beaconloc.service")
T = TypeVar("T")


@dataclass(frozen=True)
class Payload:
    """One raw bus payload of ``robot_id`` on ``topic``, received at ``received``
    (the service clock, Unix s)."""

    robot_id: str
    topic: str
    payload: bytes
    received: float


@dataclass(frozen=True)
class Call:
    """Run ``fn(worker)`` on the worker; its result (or exception) goes to ``future``."""

    fn: Callable[[Worker], object]
    future: Future[object]


@dataclass(frozen=True)
class Stop:
    """End the worker's loop."""


WorkItem = Payload | Call | Stop


@dataclass(frozen=True)
class WorkerHooks:
    """What a worker calls back: ``process(worker, payload)`` for a payload; ``applied``
    with the snapshots its hold timer released and the ``perf_counter()`` they began at;
    ``forget(robot_id)`` for a session it dropped; ``clock()`` the service clock."""

    process: Callable[[Worker, Payload], None]
    applied: Callable[[Sequence[Snapshot], float], None]
    forget: Callable[[str], None]
    clock: Callable[[], float]


@dataclass(frozen=True)
class WorkerTiming:
    """``hold_s``: the tick period (and how long a frame waits for its parts);
    ``offline_after_s``, ``forget_after_s``: silences that mark a robot offline and
    then forget it."""

    hold_s: float
    offline_after_s: float
    forget_after_s: float
    batch_window_s: float = 0.0
    """How long a ready frame may wait for other robots' to be stepped with them in one
    batch (:mod:`server.service.batching`); 0: every frame is stepped as soon as ready
    (a batch of one, the same path)."""


class Worker(threading.Thread):
    """One worker thread with its inbox and the sessions of its robots."""

    def __init__(self, index: int, hooks: WorkerHooks, timing: WorkerTiming) -> None:
        super().__init__(name=f"beaconloc-worker-{index}", daemon=True)
        self.hooks = hooks
        self.timing = timing
        self.inbox: queue.SimpleQueue[WorkItem] = queue.SimpleQueue()
        self.sessions: dict[str, RobotSession] = {}
        self.busy_s = 0.0
        self.batch = WorkerBatch(timing.batch_window_s, self._done)
        """Where its sessions' filter updates are stepped (the only place they are)."""

    def run(self) -> None:
        tick = self.timing.hold_s
        next_tick = time.monotonic() + tick
        batch = self.batch
        while True:
            wake = next_tick if not batch else min(next_tick, batch.due())
            timeout = max(0.0, wake - time.monotonic())
            item: WorkItem | None
            try:
                item = self.inbox.get(timeout=timeout)
            except queue.Empty:
                item = None
            t0 = time.perf_counter()
            if batch and self._flush_before(item):
                self._flush()
            if isinstance(item, Stop):
                return
            if item is not None:
                try:
                    self._handle(item)
                except Exception:  # one robot's failure must not stop the others
                    log.exception("worker failed on %s", _describe(item))
            if time.monotonic() >= next_tick:
                self._tick()
                next_tick = time.monotonic() + tick
            if batch and time.monotonic() >= batch.due():
                self._flush()
            self.busy_s += time.perf_counter() - t0

    def _flush_before(self, item: WorkItem | None) -> bool:
        """Whether the batch must be stepped before ``item``: a call or a stop (they may
        read or change any session), a payload of a robot in the batch."""
        if isinstance(item, Payload):
            session = self.sessions.get(item.robot_id)
            return session is not None and self.batch.holds(session.robot_id)
        return item is not None

    def _flush(self) -> None:
        try:
            self.batch.flush()
        except Exception:  # a listener's failure is logged by the service
            log.exception("worker failed on a batched step")

    def _done(self, steps: Sequence[StepDone], t0: float) -> None:
        """Hand each step's result to its robot's session, then publish the snapshots."""
        snaps = []
        for d in steps:
            session = self.sessions.get(d.robot_id)
            if session is not None:  # (a session is dropped only after a flush)
                snaps.append(session.finish(d.result, d.inputs.t, d.inputs.now))
        self.hooks.applied(snaps, t0)

    def _handle(self, item: Payload | Call) -> None:
        if isinstance(item, Payload):
            self.hooks.process(self, item)
        else:
            try:
                item.future.set_result(item.fn(self))
            except Exception as err:
                item.future.set_exception(err)

    def _tick(self) -> None:
        now = self.hooks.clock()
        # A frame's missing part may be among the messages still queued (a busy machine
        # falls behind by more than hold_s): frames wait until the inbox is empty.
        release = self.inbox.empty()
        for session in self.sessions.values():
            if release and session.pending_frames():
                session.release(now)
            if session.online and now - session.last_seen > self.timing.offline_after_s:
                session.online = False
                log.info(
                    "robot %s is offline (silent for %.1f s)",
                    session.robot_id,
                    now - session.last_seen,
                )
        self._flush()  # the frames the hold timer released, in one batch
        forget = self.timing.forget_after_s
        stale = [
            rid
            for rid, session in self.sessions.items()
            if not session.online and now - session.last_seen > forget and session.mapper is None
        ]
        for rid in stale:
            del self.sessions[rid]
            self.hooks.forget(rid)


def _describe(item: Payload | Call) -> str:
    if isinstance(item, Payload):
        return f"a payload of {item.robot_id!r} on {item.topic!r}"
    return f"a call of {getattr(item.fn, '__qualname__', item.fn)!r}"


def per_worker_limit(max_robots: int, workers: int) -> int:
    """Each of ``workers`` holds its share of ``max_robots`` (sessions are per worker)."""
    return -(-max_robots // max(1, workers))


class WorkerPool:
    """``n`` workers; a robot's work goes to ``workers[crc32(robot_id) % n]``."""

    def __init__(self, n: int, hooks: WorkerHooks, timing: WorkerTiming) -> None:
        self.workers = [Worker(i, hooks, timing) for i in range(max(1, n))]

    def start(self) -> None:
        for w in self.workers:
            w.start()

    def stop(self, timeout: float = 5.0) -> None:
        for w in self.workers:
            w.inbox.put(Stop())
        for w in self.workers:
            w.join(timeout=timeout)

    def of(self, robot_id: str) -> Worker:
        """The worker that owns ``robot_id``."""
        return self.workers[zlib.crc32(robot_id.encode()) % len(self.workers)]

    def put(self, item: Payload) -> None:
        """Queue a payload to its robot's worker (thread-safe, returns at once)."""
        self.of(item.robot_id).inbox.put(item)

    def post(self, robot_id: str, fn: Callable[[Worker], object]) -> Future[object]:
        """Queue ``fn(worker)`` to ``robot_id``'s worker; returns its future."""
        fut: Future[object] = Future()
        self.of(robot_id).inbox.put(Call(fn, fut))
        return fut

    def call(self, robot_id: str, fn: Callable[[Worker], T], timeout: float = 10.0) -> T:
        """Run ``fn(worker)`` on ``robot_id``'s worker and return its result (re-raising
        its error; TimeoutError after ``timeout`` s)."""
        result: T = self.post(robot_id, fn).result(timeout=timeout)  # type: ignore[assignment]
        return result

    def on_every(self, fn: Callable[[Worker], None], *, wait: bool, timeout: float = 10.0) -> None:
        """Queue ``fn(worker)`` to every worker; with ``wait``, return once all have run it
        (re-raising the first error; TimeoutError after ``timeout`` s in all)."""
        futures: list[Future[object]] = []
        for w in self.workers:
            fut: Future[object] = Future()
            w.inbox.put(Call(fn, fut))
            futures.append(fut)
        if wait:
            end = time.monotonic() + timeout
            for fut in futures:
                fut.result(timeout=max(0.0, end - time.monotonic()))

    def queue_depth(self) -> int:
        return sum(w.inbox.qsize() for w in self.workers)

    def busy_seconds(self) -> list[float]:
        return [w.busy_s for w in self.workers]
