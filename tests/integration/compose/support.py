"""Helpers of the compose suite: the target stack, HTTP, polling, and a truth/pose tracker."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from beaconloc.http_client import http
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, Truth, decode, f64_array
from server.settings import Settings
from tests import support
from tests.support import WAIT_S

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
    proxy_api: str = ""
    """The REST API through the proxy (empty when the proxy does not run here)."""
    proxy_viewer: str = ""

    @property
    def base(self) -> str:
        return self.api[: -len("/api/v1")] if self.api.endswith("/api/v1") else self.api

    @property
    def local(self) -> bool:
        return self.stack is not None


def wait_for(
    check: Callable[[], Any],
    timeout: float = WAIT_S,
    what: str | Callable[[], str] = "condition",
    every: float = 0.2,
) -> Any:
    """Poll ``check`` until it returns something truthy (an OSError, the server restarting
    say, counts as not yet); AssertionError after ``timeout``. The suite's one
    :func:`tests.support.wait_for`, polling less often (these checks are HTTP or Zenoh)."""
    return support.wait_for(check, timeout, what, every=every, retry=(OSError,))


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


def assert_oversize_body_refused(api: str, token: str | None = None) -> None:
    """A POST to ``api``/maps with a body over the server's limit (BEACONLOC_MAX_BODY_BYTES,
    16 MiB by default, which the stacks run) is refused with 413 and the server's own JSON
    error, word for word (server/api/http.py), whether the server or a proxy in front of it
    refuses it (not nginx's HTML page, nor a 502 from a reset)."""
    limit = Settings.model_fields["max_body_bytes"].default
    body = b'{"id": "' + b"x" * (limit + 1024) + b'"}'
    req = urllib.request.Request(f"{api}/maps", data=body, method="POST")
    req.add_header("content-type", "application/json")
    if token is not None:
        req.add_header("authorization", f"Bearer {token}")
    try:
        urllib.request.urlopen(req, timeout=60.0)
    except urllib.error.HTTPError as err:
        assert err.code == 413, err.code
        assert err.headers.get_content_type() == "application/json"
        assert json.loads(err.read()) == {"detail": f"request body over the limit of {limit} bytes"}
    else:
        raise AssertionError(f"an oversize body to {api}/maps was accepted")


__all__ = [
    "KEYS",
    "WAIT_S",
    "Target",
    "Tracker",
    "assert_oversize_body_refused",
    "http",
    "wait_for",
]
