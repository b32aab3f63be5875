"""Several server instances sharing the fleet: membership, ownership, epochs and the
latest published pose of every robot.

Membership. Each instance of cluster ``c`` holds the liveliness token
``<prefix>/cluster/<c>/<instance>`` and a queryable on the same key, and watches
``<prefix>/cluster/<c>/*``. Starting, it asks the queryables who is there
(``bus.get``: it returns once every member has answered) and waits, a bounded time, for
its liveliness watcher to report them, so that it does not claim the robots of members
it has not heard of yet; only then does it declare its own token. Instances of another
cluster on the same router are invisible to it.

Authentication. With a cluster key (``auth``), a token is only a claim: an instance is
counted as a member once it has answered a challenge with the key
(:mod:`server.protocol.cluster_auth`) on its ``<prefix>/cluster/<c>/<instance>/auth``
queryable, asked on this object's own thread (never Zenoh's), again with a backoff while
it fails and its token lives. Without a key, a token is trusted (``trusted=True``: a bus
the deployment vouches for) or, if not trusted, another instance is never counted (this
one stays alone, owning every robot, and says why). Pose reports count only if signed
with the key (when there is one), and only with an epoch and a time that are not from
the future (:func:`~server.protocol.cluster_auth.check_epoch`).

Alone, an instance owns every robot: exactly the behaviour of a server without shards.

Ownership. A robot belongs to :func:`server.protocol.rendezvous.owner` of the live
members. When the members change, every robot this instance knows of (from its
liveliness token, its messages or its poses on the bus) is assigned again: a robot
*gained* is handed to ``on_gained(robot_id, report)`` with the newest pose report seen
for it (None if none), one *lost* to ``on_lost(robot_id)``. Both run under this
object's lock, so a sample that :meth:`Shards.owns` lets through comes after the gained
robot's hand-over has been queued.

Epochs. Each robot owned here carries an ownership epoch: on gain, the larger of the
clock in milliseconds and one more than the newest epoch seen for it on the bus; and if
another shard publishes the robot with an epoch at least ours (a member we do not see
yet, or a partition), ours goes one past it. Consumers keep the report of the highest
epoch (:meth:`Shards.on_pose` does, for the hand-over cache).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from server.bus.base import Bus, Closeable, Sample, close_all
from server.protocol.cluster_auth import ClusterKey, challenge, check_epoch, next_epoch
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport
from server.protocol.rendezvous import owner

log = logging.getLogger("beaconloc.shards")

SETTLE_S = 2.0
"""How long a starting instance waits for its watcher to report the members that
answered its query (a member that died meanwhile never is)."""

CHALLENGE_TIMEOUT_S = 2.0
"""How long a challenge waits for the member's answer."""
CHALLENGE_RETRY_S = (0.5, 10.0)
"""The first and the longest pause before a failed challenge is asked again (doubling)."""


def auth_key(keys: Keys, cluster: str, instance: str) -> str:
    """The key of ``instance``'s challenge queryable (one chunk below its membership key,
    so membership queries never reach it)."""
    return keys.cluster_member(cluster, instance) + "/auth"


class Shards:
    """The membership and ownership view of one instance (thread-safe).

    Args:
        bus: the bus (its callbacks may run on any thread).
        keys: the key expressions.
        cluster: the cluster id shared by the instances of one deployment.
        instance: this instance's name (unique in the cluster).
        on_gained: called with ``(robot_id, newest report or None)`` when a robot becomes
            this instance's, under the lock: queue work, do not block.
        on_lost: called with ``robot_id`` when a robot moves to another instance.
        clock: the wall clock (Unix s), for epochs.
        auth: the cluster key (None: members and reports are not authenticated).
        trusted: without ``auth``, whether other instances' tokens are believed (True) or
            never counted (False: this instance stays alone).
    """

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        *,
        cluster: str,
        instance: str,
        on_gained: Callable[[str, PoseReport | None], None],
        on_lost: Callable[[str], None],
        clock: Callable[[], float] = time.time,
        auth: ClusterKey | None = None,
        trusted: bool = True,
    ) -> None:
        self.auth = auth
        self.trusted = trusted
        self.bus = bus
        self.keys = keys
        self.cluster = cluster
        self.instance = instance
        self.on_gained = on_gained
        self.on_lost = on_lost
        self.clock = clock
        self._lock = threading.RLock()
        self._seen = threading.Condition(self._lock)
        self._members: set[str] = {instance}
        self._owner: dict[str, str] = {}
        """Every known robot → its owner under the current members."""
        self._reports: dict[str, PoseReport] = {}
        self._epochs: dict[str, int] = {}
        """The robots owned here → their epoch."""
        self._ready = False
        self._decls: list[Closeable] = []
        self.moves = 0
        """Robots gained or lost since the start (not counting the first assignment)."""
        self._tokens: dict[str, int] = {}
        """Instances whose token is alive → the generation of that appearance."""
        self._generation = 0
        self._challenges: queue.Queue[tuple[str, int] | None] = queue.Queue()
        self._checker: threading.Thread | None = None
        self.refused_members = 0
        """Challenges that failed (no answer, or a wrong one) and untrusted tokens."""
        self.refused_reports = 0
        """Pose reports not taken: unsigned or forged (with a key), or from the future."""
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def start(self, settle_s: float = SETTLE_S) -> None:
        """Watch the members, wait for the ones already there, then join (see the module
        doc); from then on robots are assigned."""
        if self.auth is not None:
            self._checker = threading.Thread(
                target=self._check_members, name="beaconloc-members", daemon=True
            )
            self._checker.start()
            auth = self.auth
            cluster, instance = self.cluster, self.instance
            akey = auth_key(self.keys, cluster, instance)

            def answer(_ke: str, payload: bytes) -> list[Sample]:
                try:
                    return [Sample(akey, auth.answer(cluster, instance, payload))]
                except ValueError:
                    return []

            self._decls.append(self.bus.queryable_with_payload(akey, answer))
        self._decls.append(
            self.bus.watch_liveliness(self.keys.cluster_members(self.cluster), self._on_member)
        )
        me = self.keys.cluster_member(self.cluster, self.instance)
        answered = {
            inst
            for s in self.bus.get(self.keys.cluster_members(self.cluster), timeout=settle_s)
            if (inst := self.keys.parse_cluster_member(self.cluster, s.key)) is not None
        }
        answered.discard(self.instance)
        if self.auth is None and not self.trusted:
            answered.clear()  # never counted: nothing to wait for
        end = time.monotonic() + settle_s
        with self._seen:
            while not answered <= self._members and time.monotonic() < end:
                self._seen.wait(max(0.0, end - time.monotonic()))
            missing = answered - self._members
        if missing:
            log.warning("members %s answered but their tokens were not seen", sorted(missing))
        self._decls.append(self.bus.queryable(me, lambda _ke: [Sample(me, b"")]))
        self._decls.append(self.bus.liveliness_token(me))
        with self._lock:
            self._ready = True
            self._reassign(initial=True)
            members = sorted(self._members)
        log.info("cluster %s: instance %s joined; members %s", self.cluster, self.instance, members)

    def close(self) -> None:
        self._closed = True
        close_all(self._decls, log)
        self._challenges.put(None)
        if self._checker is not None and self._checker is not threading.current_thread():
            self._checker.join(CHALLENGE_TIMEOUT_S + 1.0)

    # ------------------------------------------------------------------ reads
    def members(self) -> list[str]:
        """The live instances of the cluster (this one included), sorted."""
        with self._lock:
            return sorted(self._members)

    def owner_of(self, robot_id: str) -> str:
        """The robot's owner under the current members (it becomes known here)."""
        with self._lock:
            who = self._owner.get(robot_id)
            if who is None:
                who = self._see(robot_id)
            return who

    def owns(self, robot_id: str) -> bool:
        """Whether this instance owns ``robot_id`` (False until :meth:`start` is done)."""
        with self._lock:
            who = self.owner_of(robot_id)  # a robot seen first becomes known
            return self._ready and who == self.instance

    def epoch(self, robot_id: str) -> int:
        """The robot's ownership epoch here (0 if it is not owned here)."""
        with self._lock:
            return self._epochs.get(robot_id, 0)

    def report(self, robot_id: str) -> PoseReport | None:
        """The newest pose report of ``robot_id`` seen on the bus (highest epoch)."""
        with self._lock:
            return self._reports.get(robot_id)

    def reported(self) -> list[str]:
        """The robots whose pose reports were seen on the bus, sorted."""
        with self._lock:
            return sorted(self._reports)

    # ------------------------------------------------------------------ inputs
    def on_pose(self, report: PoseReport) -> str | None:
        """A pose report from the bus (any shard's, this one's too): cached if its epoch is
        at least the cached one's; a higher epoch than ours for a robot we own puts ours
        past it. Refused, with the reason returned, if it is not signed with the cluster
        key (when there is one) or its epoch or time is from the future."""
        why = self.refusal(report)
        if why is not None:
            with self._lock:
                self.refused_reports += 1
            return why
        rid = report.robot_id
        with self._lock:
            cached = self._reports.get(rid)
            if cached is None or report.epoch >= cached.epoch:
                self._reports[rid] = report
            mine = self._epochs.get(rid)
            if mine is not None and report.shard != self.instance and report.epoch >= mine:
                self._epochs[rid] = next_epoch(report.epoch)
                log.warning(
                    "robot %s: shard %r publishes it at epoch %d; this instance owns it, "
                    "now at epoch %d",
                    rid,
                    report.shard,
                    report.epoch,
                    self._epochs[rid],
                )
            if rid not in self._owner:
                self._see(rid)
        return None

    def refusal(self, report: PoseReport) -> str | None:
        """Why ``report`` may not be taken here, or None (see :meth:`on_pose`)."""
        if self.auth is not None and not self.auth.verify(report):
            return "forged" if report.mac else "unsigned"
        return check_epoch(report.epoch, report.server_time, self.clock())

    def sign(self, report: PoseReport) -> PoseReport:
        """``report`` signed with the cluster key (unchanged without one)."""
        return report if self.auth is None else self.auth.sign(report)

    def _on_member(self, key: str, alive: bool) -> None:
        inst = self.keys.parse_cluster_member(self.cluster, key)
        if inst is None or inst == self.instance:
            return
        with self._seen:
            if alive:
                if inst in self._tokens:
                    return
                self._generation += 1
                self._tokens[inst] = self._generation
                if self.auth is not None:
                    self._challenges.put((inst, self._generation))
                    return
                if not self.trusted:
                    self.refused_members += 1
                    log.error(
                        "cluster %s: instance %s appeared, but this server has no cluster key "
                        "(BEACONLOC_CLUSTER_KEY) and the bus is not declared trusted "
                        "(BEACONLOC_TRUSTED_BUS): it is not counted; this instance keeps "
                        "every robot",
                        self.cluster,
                        inst,
                    )
                    return
            else:
                self._tokens.pop(inst, None)
            self._member(inst, alive)

    def _member(self, inst: str, alive: bool) -> None:
        """Count ``inst`` in or out (under the lock)."""
        with self._seen:
            if alive == (inst in self._members):
                return
            if alive:
                self._members.add(inst)
            else:
                self._members.discard(inst)
            log.info(
                "cluster %s: instance %s %s; members %s",
                self.cluster,
                inst,
                "joined" if alive else "left",
                sorted(self._members),
            )
            self._seen.notify_all()
            if self._ready:
                self._reassign(initial=False)

    def _check_members(self) -> None:
        """The challenges, on this object's thread: a token's instance is counted once it
        proves it holds the key; asked again, with a growing pause, while it fails."""
        retry: dict[str, float] = {}  # instance -> its next pause
        later: list[tuple[float, str, int]] = []
        while not self._closed:
            now = time.monotonic()
            for _, inst, gen in [x for x in later if x[0] <= now]:
                self._challenges.put((inst, gen))
            later = [x for x in later if x[0] > now]
            timeout = min((t - now for t, _, _ in later), default=None)
            try:
                item = self._challenges.get(timeout=timeout)
            except queue.Empty:
                continue
            if item is None:
                return
            inst, gen = item
            with self._lock:
                if self._tokens.get(inst) != gen or inst in self._members:
                    continue
            if self._challenge(inst):
                retry.pop(inst, None)
                with self._lock:
                    if self._tokens.get(inst) == gen:  # its token still lives
                        self._member(inst, True)
                continue
            with self._lock:
                self.refused_members += 1
            pause = retry.get(inst, CHALLENGE_RETRY_S[0])
            retry[inst] = min(2 * pause, CHALLENGE_RETRY_S[1])
            log.warning(
                "cluster %s: instance %s holds a token but did not prove the cluster key "
                "(not counted; asked again in %.1f s)",
                self.cluster,
                inst,
                pause,
            )
            later.append((time.monotonic() + pause, inst, gen))

    def _challenge(self, inst: str) -> bool:
        assert self.auth is not None
        nonce, payload = challenge(self.instance)
        try:
            replies = self.bus.get(
                auth_key(self.keys, self.cluster, inst),
                timeout=CHALLENGE_TIMEOUT_S,
                payload=payload,
            )
        except Exception as err:
            log.warning("challenging instance %s failed: %s", inst, err)
            return False
        return any(
            self.auth.check_answer(self.cluster, inst, self.instance, nonce, r.payload)
            for r in replies
        )

    # ------------------------------------------------------------------ internals
    def _see(self, robot_id: str) -> str:
        """A robot first known here: assign it (gained, if ours and we are ready)."""
        who = owner(robot_id, self._members)
        self._owner[robot_id] = who
        if who == self.instance and self._ready:
            self._gain(robot_id)
        return who

    def _reassign(self, *, initial: bool) -> None:
        for rid in list(self._owner):
            was, now = self._owner[rid], owner(rid, self._members)
            self._owner[rid] = now
            if now == self.instance and (initial or was != self.instance):
                self._gain(rid)
                self.moves += not initial
            elif was == self.instance and now != self.instance and not initial:
                self._epochs.pop(rid, None)
                self.moves += 1
                try:
                    self.on_lost(rid)
                except Exception:
                    log.exception("on_lost(%s) failed", rid)

    def _gain(self, robot_id: str) -> None:
        report = self._reports.get(robot_id)
        floor = 1 if report is None else next_epoch(report.epoch)
        self._epochs[robot_id] = max(int(self.clock() * 1000), floor)
        try:
            self.on_gained(robot_id, report)
        except Exception:
            log.exception("on_gained(%s) failed", robot_id)
