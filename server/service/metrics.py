"""The service's counters at one moment, for ``/metrics``."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from server.service.session import RobotSession


@dataclass(frozen=True, kw_only=True)
class ServiceMetrics:
    """A snapshot of the service's counters (copies: safe to keep).

    ``messages_received``: by topic; ``messages_rejected``: by reason;
    ``messages_rejected_by_kind``: by (reason, kind); ``session_counters``: every
    session's :class:`~server.service.session.Counters`, summed by name;
    ``worker_busy_seconds``: one per worker; ``filter_update_seconds_sum``: time in
    filter updates (s) over ``filter_updates`` of them.
    """

    messages_received: dict[str, int]
    messages_rejected: dict[str, int]
    messages_rejected_by_kind: dict[tuple[str, str], int]
    robots_forgotten: int
    robots_online: int
    robots_offline: int
    filter_updates: int
    filter_update_seconds_sum: float
    queue_depth: int
    worker_busy_seconds: list[float]
    session_counters: dict[str, int]
    stored_records_invalid: int
    laser_scans_unused: int = 0
    """Laser scans validated and held for the viewer only: their robot's map has no
    occupancy grid (the scans a filter uses count in ``messages_received["scan"]``)."""


def sum_counters(sessions: Iterable[RobotSession]) -> dict[str, int]:
    """The sessions' counters summed by name."""
    total: dict[str, int] = {}
    for s in sessions:
        for k, v in s.counters.as_dict().items():
            total[k] = total.get(k, 0) + v
    return total
