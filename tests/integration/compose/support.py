"""Helpers of the compose suite: the target stack, HTTP, polling, and a truth/pose tracker."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.bus.zenoh_bus import ZenohBus
from server.demo import http
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, Truth, decode, f64_array

from .local import LocalCompose

KEYS = Keys()


@dataclass
class Target:
    api: str
    zenoh: str
    robots: list[str]
    map_id: str
    stack: LocalCompose | None
    viewer: str = ""

    @property
    def base(self) -> str:
        return self.api[: -len("/api/v1")] if self.api.endswith("/api/v1") else self.api

    @property
    def local(self) -> bool:
        return self.stack is not None


def wait_for(check: Callable[[], Any], timeout: float, what: str, every: float = 0.2) -> Any:
    """Poll ``check`` until it returns something truthy; AssertionError after ``timeout``."""
    end = time.monotonic() + timeout
    last: Any = None
    while True:
        try:
            last = check()
        except OSError as err:  # the server restarting, say
            last = err
        if last and not isinstance(last, Exception):
            return last
        if time.monotonic() >= end:
            raise AssertionError(f"{what}: not within {timeout:g} s (last: {last!r})")
        time.sleep(every)


class Tracker:
    """Every robot's truth and pose on the bus; errors matched on the robot's clock."""

    def __init__(self, bus: ZenohBus) -> None:
        self._lock = threading.Lock()
        self.truth: dict[str, dict[float, np.ndarray]] = {}
        self.poses: dict[str, dict[float, np.ndarray]] = {}
        self._subs = [
            bus.subscribe(KEYS.all_robots("truth"), self._on_truth),
            bus.subscribe(KEYS.all_robots("pose"), self._on_pose),
        ]

    def _on_truth(self, sample: Any) -> None:
        m = decode(Truth, sample.payload)
        with self._lock:
            self.truth.setdefault(m.robot_id, {})[round(m.t, 6)] = np.array([m.x, m.y])

    def _on_pose(self, sample: Any) -> None:
        m = decode(PoseReport, sample.payload)
        with self._lock:
            self.poses.setdefault(m.robot_id, {})[round(m.t, 6)] = f64_array("mean", m.mean)[:2]

    def errors(self, robot_id: str, since: float = -np.inf) -> list[tuple[float, float]]:
        """(t, position error m) of every pose whose truth arrived, oldest first."""
        with self._lock:
            truth = dict(self.truth.get(robot_id, {}))
            poses = dict(self.poses.get(robot_id, {}))
        common = sorted(t for t in poses.keys() & truth.keys() if t >= since)
        return [(t, float(np.hypot(*(poses[t] - truth[t])))) for t in common]

    def latest_truth(self, robot_id: str) -> tuple[float, np.ndarray] | None:
        with self._lock:
            truth = self.truth.get(robot_id, {})
            if not truth:
                return None
            t = max(truth)
            return t, truth[t].copy()

    def truths_since(self, robot_id: str, since: float) -> list[tuple[float, np.ndarray]]:
        with self._lock:
            truth = dict(self.truth.get(robot_id, {}))
        return sorted((t, p) for t, p in truth.items() if t >= since)

    def tracking(self, robot_id: str, below: float, n: int, since: float = -np.inf) -> bool:
        """Whether the last ``n`` matched errors (after ``since``) are all below ``below``."""
        errs = self.errors(robot_id, since)
        return len(errs) >= n and all(e < below for _, e in errs[-n:])

    def close(self) -> None:
        for s in self._subs:
            s.close()


__all__ = ["KEYS", "Target", "Tracker", "http", "wait_for"]
