"""Map and beacon writes announced on the bus and applied by every instance of a cluster.

Out. Every write the catalogue commits (map created or deleted, landmarks replaced,
beacon created, updated or deleted) reaches :meth:`MapEvents._announce` through the
catalogue's write hook, which publishes one
:class:`~server.protocol.map_events.MapChanged` (map id, the store's revision after the
write, the kind of change, this instance) on ``<prefix>/cluster/<c>/events/maps``.

In. Announcements of the other instances are decoded on the bus's thread and only
queued (coalesced per map: a burst of writes to one map is one re-read); a thread of this
object re-reads each queued map from the store (:meth:`MapCatalogue.reload`) and applies
it as a local write is applied. The payload is never trusted beyond "map X changed":

- its own announcements (``origin`` is this instance) and those naming another cluster
  are ignored;
- a revision no newer than what every filter here has (:meth:`MapCatalogue.known_maps`)
  is *stale* and skipped without a store query (but a ``map_deleted``, which carries no
  revision, always asks the store);
- with a cluster key (``auth``), announcements are signed, and one that is not signed
  with the key is counted (:attr:`MapEventCounts.unauthenticated`) and dropped;
- each map is re-checked at most once every :data:`MIN_RECHECK_S` whatever asks for it
  (announcements, resyncs): what arrives meanwhile is coalesced into the next check, so
  a flood of announcements costs at most ``held maps / MIN_RECHECK_S`` cheap store
  queries (``revision(map_id)``) per second, and if the store disagrees nothing changes;
- a malformed one is counted (:attr:`MapEventCounts.malformed`) and logged once.

Missed announcements. Zenoh drops what is published while a session is cut off from the
router, so announcements alone could leave an instance stale forever. Hence a *resync*:
every map this instance holds a model of, or has robots assigned to, is re-checked by
revision (one primary-key query per map) when this object starts (writes made while the
bus was not connected), whenever a member of the cluster appears (an instance joining, or
the others' tokens coming back after this session reconnects or a partition heals), and
every ``resync_s`` (default :data:`RESYNC_S`) as the bound on staleness for anything else.
A map not held here needs nothing: the next read of it goes to the store.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Literal

from server.bus.base import Bus, Closeable, Sample, close_all
from server.protocol.cluster_auth import ClusterKey
from server.protocol.keys import Keys
from server.protocol.map_events import (
    MAP_CHANGED_ENCODING,
    MapChanged,
    MapChangeKind,
    decode_map_changed,
    encode_map_changed,
)
from server.protocol.messages import ProtocolError
from server.service.catalogue import MapCatalogue, ReloadOutcome
from server.store.base import StoreError

log = logging.getLogger("beaconloc.map_events")

RESYNC_S = 5.0
"""Seconds between two re-checks of every held map by revision: the longest an instance
stays stale after a missed announcement (with N held maps, N cheap queries per period)."""

MIN_RECHECK_S = 0.25
"""The shortest time between two re-checks of one map (announcements and resyncs coalesce
into the next one): at most 4 store queries per held map per second."""

MAX_PENDING = 4096
"""Distinct maps queued for a re-read at most; past it an announcement is dropped
(counted) and a resync is asked for instead."""


@dataclass
class MapEventCounts:
    """What this instance's map events did since the start (read without a lock: each
    field is only ever increased by one thread, or under the object's lock)."""

    published: int = 0
    publish_failed: int = 0
    received: int = 0
    own: int = 0
    other_cluster: int = 0
    malformed: int = 0
    unauthenticated: int = 0
    deferred: int = 0
    dropped: int = 0
    stale: int = 0
    applied: int = 0
    deleted: int = 0
    current: int = 0
    unused: int = 0
    store_errors: int = 0
    errors: int = 0
    resyncs: int = 0

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


ReloadListener = Callable[[str, ReloadOutcome], None]
"""``listener(map_id, outcome)``, called on this object's thread after each re-read."""


class MapEvents:
    """Announces this instance's map writes and applies the other instances' (see the
    module doc) until :meth:`close`.

    Args:
        bus: the bus (its callbacks may run on any thread).
        catalogue: this instance's map catalogue (its write hook is taken here).
        keys: the key expressions.
        cluster: the cluster id shared by the instances on one store.
        instance: this instance's name (the ``origin`` of its announcements).
        resync_s: seconds between two re-checks of every held map by revision.
        clock: the wall clock (Unix s) stamped on announcements.
        on_reload: called with ``(map_id, outcome)`` after each re-read (tests, figures).
        auth: the cluster key: announcements signed, and only signed ones taken (None:
            neither).
    """

    def __init__(
        self,
        bus: Bus,
        catalogue: MapCatalogue,
        *,
        keys: Keys,
        cluster: str,
        instance: str,
        resync_s: float = RESYNC_S,
        clock: Callable[[], float] = time.time,
        on_reload: ReloadListener | None = None,
        auth: ClusterKey | None = None,
    ) -> None:
        self.auth = auth
        if not resync_s > 0:
            raise ValueError(f"resync_s must be > 0, got {resync_s!r}")
        self.bus = bus
        self.catalogue = catalogue
        self.cluster = cluster
        self.instance = instance
        self.keys = keys
        self.key = keys.cluster_map_events(cluster)
        self.resync_s = resync_s
        self.clock = clock
        self.on_reload = on_reload
        self.counts = MapEventCounts()
        self._cond = threading.Condition()
        self._pending: dict[str, int | None] = {}
        """Map → the newest revision announced for it (None: a deletion, always re-read)."""
        self._resync = True  # once at the start: writes made before the bus connected
        self._closed = False
        self._decls: list[Closeable] = [
            bus.subscribe(self.key, self._on_sample),
            bus.watch_liveliness(keys.cluster_members(cluster), self._on_member),
        ]
        self._remove_hook = catalogue.add_write_hook(self._announce)
        self._thread = threading.Thread(target=self._run, name="beaconloc-map-events", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ out
    def _announce(self, map_id: str, revision: int, kind: MapChangeKind) -> None:
        """The catalogue's write hook (on the writer's thread): publish, never raise."""
        if self._closed:
            return
        msg = MapChanged(
            cluster=self.cluster,
            origin=self.instance,
            map_id=map_id,
            revision=revision,
            kind=kind,
            t=self.clock(),
        )
        if self.auth is not None:
            msg = self.auth.sign(msg)
        try:
            self.bus.publish(self.key, encode_map_changed(msg), encoding=MAP_CHANGED_ENCODING)
        except Exception as err:  # the bus is closing, say: the others' resync catches up
            first = self._count_first("publish_failed")
            say = log.warning if first else log.debug
            say("announcing %s of map %s failed: %s", kind, map_id, err)
            return
        with self._cond:
            self.counts.published += 1

    def _count_first(
        self, counter: Literal["publish_failed", "malformed", "unauthenticated"]
    ) -> bool:
        """Add one to ``counts.<counter>``; whether it was the first (said at warning
        level, the later ones only counted)."""
        with self._cond:
            n = getattr(self.counts, counter) + 1
            setattr(self.counts, counter, n)
        return n == 1

    # ------------------------------------------------------------------ in
    def _on_sample(self, sample: Sample) -> None:
        """An announcement (on the bus's thread): checked and queued, nothing more."""
        with self._cond:
            self.counts.received += 1
        try:
            msg = decode_map_changed(sample.payload)
        except ProtocolError as err:
            if self._count_first("malformed"):
                log.warning(
                    "instance %s: malformed map announcement on %s (ignored; later ones are "
                    "only counted): %s",
                    self.instance,
                    sample.key[:200],
                    err,
                )
            return
        if self.auth is not None and not self.auth.verify(msg):
            if self._count_first("unauthenticated"):
                log.warning(
                    "instance %s: a map announcement not signed with the cluster key, from "
                    "%r (ignored; later ones are only counted)",
                    self.instance,
                    msg.origin,
                )
            return
        with self._cond:
            if msg.origin == self.instance:
                self.counts.own += 1
                return
            if msg.cluster != self.cluster:
                self.counts.other_cluster += 1
                return
            revision: int | None = None if msg.kind == "map_deleted" else msg.revision
            if msg.map_id in self._pending:
                queued = self._pending[msg.map_id]
                self._pending[msg.map_id] = (
                    None if queued is None or revision is None else max(queued, revision)
                )
            elif len(self._pending) >= MAX_PENDING:
                self.counts.dropped += 1
                self._resync = True
            else:
                self._pending[msg.map_id] = revision
            self._cond.notify()

    def _on_member(self, key: str, alive: bool) -> None:
        member = self.keys.parse_cluster_member(self.cluster, key)
        if not alive or member is None or member == self.instance:
            return
        with self._cond:
            self._resync = True
            self._cond.notify()

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        next_resync = time.monotonic() + self.resync_s
        checked: dict[str, float] = {}  # map -> when it was last re-checked (monotonic)
        deferred: dict[str, int | None] = {}  # maps asked for too soon after their check
        while True:
            with self._cond:
                while True:
                    now = time.monotonic()
                    due = min(
                        (checked[m] + MIN_RECHECK_S for m in deferred if m in checked),
                        default=math.inf,
                    )
                    if self._closed or self._pending or self._resync or due <= now:
                        break
                    left = next_resync - now
                    if left <= 0:
                        self._resync = True
                        break
                    self._cond.wait(min(left, due - now))
                if self._closed:
                    return
                batch, self._pending = self._pending, {}
                # overdue while announcements kept the wait above from timing out
                resync = self._resync or time.monotonic() >= next_resync
                self._resync = False
            held = self.catalogue.known_maps()
            if resync:
                next_resync = time.monotonic() + self.resync_s
                self.counts.resyncs += 1
                for map_id in held:
                    batch.setdefault(map_id, None)
            for map_id, revision in deferred.items():
                _merge(batch, map_id, revision)
            deferred = {}
            now = time.monotonic()
            for m in [m for m, t in checked.items() if now - t >= MIN_RECHECK_S]:
                del checked[m]  # (bounded: only maps checked within the last interval)
            for map_id, revision in batch.items():
                if self._closed:
                    return
                if revision is not None and map_id in held and revision <= held[map_id]:
                    self.counts.stale += 1
                    continue
                if map_id in checked:  # checked a moment ago: once more when its time comes
                    self.counts.deferred += 1
                    _merge(deferred, map_id, revision)
                    continue
                checked[map_id] = time.monotonic()
                self._reload(map_id)

    def _reload(self, map_id: str) -> None:
        """Re-check ``map_id`` against the store (one revision query; a re-read if newer)."""
        try:
            outcome = self.catalogue.reload(map_id)
        except StoreError as err:
            self.counts.store_errors += 1
            log.warning("map %s not re-read (the next resync retries): %s", map_id, err)
            return
        except Exception:  # e.g. a worker that did not take the new model in time
            self.counts.errors += 1
            log.exception("applying the change of map %s failed", map_id)
            return
        setattr(self.counts, outcome, getattr(self.counts, outcome) + 1)
        if outcome in ("applied", "deleted"):
            log.info("map %s changed elsewhere: %s here", map_id, outcome)
        if self.on_reload is not None:
            try:
                self.on_reload(map_id, outcome)
            except Exception:
                log.exception("the reload listener failed")

    # ------------------------------------------------------------------ lifecycle
    def resync(self) -> None:
        """Re-check every held map by revision now (as after a reconnect)."""
        with self._cond:
            self._resync = True
            self._cond.notify()

    def close(self, timeout: float = 5.0) -> None:
        """Stop announcing and applying (idempotent); waits up to ``timeout`` s for a
        re-read in progress."""
        self._remove_hook()
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify()
        close_all(self._decls, log)
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)


def _merge(into: dict[str, int | None], map_id: str, revision: int | None) -> None:
    """Coalesce a request to re-check ``map_id`` at ``revision`` (None: whatever the
    revision, as a deletion or a resync asks) into ``into``."""
    if map_id in into:
        queued = into[map_id]
        into[map_id] = None if queued is None or revision is None else max(queued, revision)
    else:
        into[map_id] = revision
