"""A map's health: which of its landmarks and beacons the readings of the robots on it
disagree with (:mod:`server.core.agreement`), since when (server clock), and by whom.

Each :class:`~server.service.session.RobotSession` keeps :class:`AgreementRecord` s, one
per landmark or beacon its filter has tallied, updated from each step's bounded summary
(:func:`record_step`); :func:`map_health` merges the records of the sessions bound to a
map. The core knows no clock: the times here are the service's (Unix s).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

from server.core.agreement import AgreementSummary

Key = tuple[str, str]
"""(kind, id): ``("landmark", "11")`` or ``("beacon", "b2")``."""


@dataclass(frozen=True, kw_only=True)
class AgreementRecord:
    """One robot's tally of one landmark or beacon, with the service's times."""

    readings: int
    """Witnessed readings (taken while other landmarks of the frame agreed)."""
    disagreed: int
    share: float
    """The filter's decaying share of disagreeing readings, [0, 1]."""
    disagreeing: bool
    first_s: float
    """When the first witnessed reading was counted (Unix s)."""
    disagreeing_since_s: float | None
    """When it was last called disagreeing (Unix s; None while it agrees)."""


def record_step(
    records: dict[Key, AgreementRecord], summary: AgreementSummary, now: float
) -> dict[Key, AgreementRecord]:
    """The records after one step's summary, at service time ``now``. Returns ``records``
    itself, updated in place, unless a key is new: then a new dict (so that a reader
    iterating the old one in another thread never sees it change size)."""
    out = records
    for e in summary.entries:
        key = (e.kind, str(e.id))
        old = records.get(key)
        if old is None or e.readings < old.readings:  # (new, or the filter started it over)
            if out is records and key not in records:
                out = dict(records)
            out[key] = AgreementRecord(
                readings=e.readings,
                disagreed=e.disagreed,
                share=e.share,
                disagreeing=e.disagreeing,
                first_s=now,
                disagreeing_since_s=now if e.disagreeing else None,
            )
            continue
        since = old.disagreeing_since_s if old.disagreeing else now
        out[key] = replace(
            old,
            readings=e.readings,
            disagreed=e.disagreed,
            share=e.share,
            disagreeing=e.disagreeing,
            disagreeing_since_s=since if e.disagreeing else None,
        )
    return out


@dataclass(frozen=True, kw_only=True)
class EntryHealth:
    """One landmark's or beacon's agreement over the robots of one map."""

    kind: str
    id: str
    readings: int
    disagreed: int
    share: float
    """Of every witnessed reading since ``first_s``, the share that disagreed."""
    disagreeing: bool
    """Some robot's filter calls it disagreeing (and leaves its readings out)."""
    first_s: float
    disagreeing_since_s: float | None
    robots: tuple[str, ...]
    """The robots whose readings of it were counted."""
    disagreeing_robots: tuple[str, ...]
    message: str


def _clock(t: float) -> str:
    return time.strftime("%H:%M", time.gmtime(t))


def message(kind: str, entry_id: str, share: float, first_s: float, *, disagreeing: bool) -> str:
    """The sentence an operator reads: "landmark 11 disagrees with 94 % of the readings of
    it since 10:02 UTC" (or "agrees with ...")."""
    verb = "disagrees with" if disagreeing else "agrees with"
    pct = round(100.0 * (share if disagreeing else 1.0 - share))
    return f"{kind} {entry_id} {verb} {pct} % of the readings of it since {_clock(first_s)} UTC"


def map_health(sessions: Mapping[str, Mapping[Key, AgreementRecord]]) -> list[EntryHealth]:
    """Merge the records of the robots of one map (``sessions``: robot id -> its records):
    counts summed, the earliest times, the disagreeing ones first, then by share."""
    merged: dict[Key, list[tuple[str, AgreementRecord]]] = {}
    for robot, records in sessions.items():
        for key, rec in list(records.items()):
            merged.setdefault(key, []).append((robot, rec))
    out = []
    for (kind, entry_id), recs in merged.items():
        readings = sum(r.readings for _, r in recs)
        disagreed = sum(r.disagreed for _, r in recs)
        share = disagreed / readings if readings else 0.0
        bad = tuple(sorted(robot for robot, r in recs if r.disagreeing))
        since = [r.disagreeing_since_s for _, r in recs if r.disagreeing_since_s is not None]
        first = min(r.first_s for _, r in recs)
        out.append(
            EntryHealth(
                kind=kind,
                id=entry_id,
                readings=readings,
                disagreed=disagreed,
                share=share,
                disagreeing=bool(bad),
                first_s=first,
                disagreeing_since_s=min(since) if since else None,
                robots=tuple(sorted(robot for robot, _ in recs)),
                disagreeing_robots=bad,
                message=message(kind, entry_id, share, first, disagreeing=bool(bad)),
            )
        )
    out.sort(key=lambda e: (not e.disagreeing, -e.share, e.kind, e.id))
    return out
