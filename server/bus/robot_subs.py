"""Per-robot inbound subscriptions, declared and undeclared on a thread of their own.

The bridge's ``per_robot`` mode: instead of the wildcards ``robot/*/<topic>``, an
instance subscribes to ``robot/<id>/<topic>`` (every inbound topic) of each robot it
owns that holds a liveliness token, so it receives only its own robots' traffic. The
requests come from bus callbacks (a robot gained or lost, a token seen or gone), which
must not block on a declaration: they are queued, and one thread brings the declared
subscriptions to the latest wanted state of each robot.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable

from server.bus.base import Bus, Closeable, OversizeHandler, Sample, close_all
from server.protocol.keys import Keys
from server.protocol.topics import INPUT_TOPICS

log = logging.getLogger("beaconloc.bridge")


class RobotSubscriptions:
    """The inbound subscriptions of the robots :meth:`want`-ed, kept by one thread.

    Args:
        bus: the bus to subscribe on.
        keys: the key expressions.
        callback: receives every inbound sample (the bridge's ``_on_sample``).
        on_oversize: the oversize handler of each topic.
    """

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        callback: Callable[[Sample], None],
        on_oversize: Callable[[str], OversizeHandler],
    ) -> None:
        self.bus = bus
        self.keys = keys
        self.callback = callback
        self.on_oversize = on_oversize
        self._wanted: dict[str, bool] = {}
        self._declared: dict[str, list[Closeable]] = {}
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="beaconloc-robot-subs", daemon=True)
        self._thread.start()

    def want(self, robot_id: str, wanted: bool) -> None:
        """Ask for ``robot_id``'s subscriptions to be declared (or undeclared); returns at
        once."""
        with self._lock:
            self._wanted[robot_id] = wanted
        self._queue.put(robot_id)

    def subscribed(self) -> list[str]:
        """The robots whose subscriptions are declared now, sorted."""
        with self._lock:
            return sorted(self._declared)

    def pending(self) -> bool:
        """Whether requests wait to be applied."""
        with self._lock:
            return any(w != (r in self._declared) for r, w in self._wanted.items())

    def _run(self) -> None:
        while True:
            robot_id = self._queue.get()
            if robot_id is None:
                return
            with self._lock:
                wanted = self._wanted.get(robot_id, False)
                has = robot_id in self._declared
            try:
                if wanted and not has:
                    subs = [
                        self.bus.subscribe(
                            self.keys.robot(robot_id, topic),
                            self.callback,
                            on_oversize=self.on_oversize(topic),
                        )
                        for topic in INPUT_TOPICS
                    ]
                    with self._lock:
                        self._declared[robot_id] = subs
                elif has and not wanted:
                    with self._lock:
                        subs = self._declared.pop(robot_id)
                    for sub in subs:
                        sub.close()
            except Exception:  # a closed bus, say: the robot stays as it was
                log.exception("(un)subscribing robot %s failed", robot_id)

    def close(self) -> None:
        """Stop the thread, then undeclare every subscription."""
        self._queue.put(None)
        self._thread.join(timeout=5.0)
        with self._lock:
            declared = list(self._declared.values())
            self._declared.clear()
        for subs in declared:
            close_all(subs, log)
