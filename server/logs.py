"""Log lines that a flood cannot multiply: :class:`RateLimitedLog`, the one rate limiter
the service's ingest (refused messages) and the viewer (refused sign-ins) log through."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable


class RateLimitedLog:
    """At most one log line per ``every_s`` for each key (the first at once), then the
    count of that key's lines left out, so that a flood of refusals cannot fill the log
    and one kind of refusal cannot hide another.

    Args:
        logger: where the lines go.
        every_s: the shortest time between two lines of one key.
        clock: monotonic seconds.
        max_keys: keys remembered at most (the oldest is forgotten first), so that keys
            made from what a sender controls cannot grow the memory without bound.
    """

    def __init__(
        self,
        logger: logging.Logger,
        every_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
        max_keys: int = 256,
    ) -> None:
        self.logger = logger
        self.every_s = every_s
        self.clock = clock
        self.max_keys = max_keys
        self._next: dict[str, float] = {}
        self._left_out: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, msg: str, *args: object, key: str = "") -> bool:
        """Log ``msg % args`` as a warning unless a line of ``key`` was logged within
        ``every_s``; whether it was."""
        with self._lock:
            now = self.clock()
            if now < self._next.get(key, -float("inf")):
                self._left_out[key] = self._left_out.get(key, 0) + 1
                return False
            left_out = self._left_out.pop(key, 0)
            self._next.pop(key, None)
            self._next[key] = now + self.every_s  # (re-inserted: the newest key)
            while len(self._next) > self.max_keys:
                oldest = next(iter(self._next))
                del self._next[oldest]
                self._left_out.pop(oldest, None)
        if left_out:
            msg += f" ({left_out} similar lines left out)"
        self.logger.warning(msg, *args)
        return True
