"""Several server instances sharing the fleet on one bus (server.bus.shards, the bridge's
ownership, the hand-over from the published pose), on the in-memory bus."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import msgspec
import numpy as np
import pytest

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.bridge import BusBridge, pose_report
from server.bus.memory import InMemoryBus
from server.core.modes import Mode
from server.protocol.keys import Keys
from server.protocol.messages import PoseReport, ProtocolError, decode, encode, f64, f64_array
from server.protocol.rendezvous import owner
from server.protocol.scenario import Scenario
from server.service.fleet import remote_pose
from server.service.service import LocalizationService, ServiceConfig
from tests.reliability.support import Robot
from tests.support import make_store, wait_for

KEYS = Keys()
ROBOTS = [f"r{i}" for i in range(8)]


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=400), 11)


class Server:
    """One instance: a service on its own SQLite file and a bridge on ``bus``."""

    def __init__(
        self,
        tmp: Path,
        world: Scenario,
        bus: InMemoryBus,
        name: str,
        cluster: str,
        per_robot: bool = False,
    ):
        self.store = make_store(tmp / f"{name}.sqlite", world)
        cfg = ServiceConfig(n_particles=300, seed=1, default_map="paper")
        self.service = LocalizationService(self.store, cfg)
        self.service.start()
        self.bus = bus
        self.bridge = BusBridge(
            bus, self.service, keys=KEYS, instance=name, cluster=cluster, per_robot=per_robot
        )

    def close(self) -> None:
        self.bridge.close()
        self.service.stop()
        self.bus.close()
        self.store.close()


@contextlib.contextmanager
def servers(
    tmp: Path, world: Scenario, names: list[str], cluster: str = "default", per_robot: bool = False
) -> Iterator[tuple[InMemoryBus, list[Server]]]:
    hub = InMemoryBus()
    started: list[Server] = []
    try:
        for name in names:
            started.append(Server(tmp, world, hub.peer(), name, cluster, per_robot))
        yield hub, started
    finally:
        for s in started:
            if not s.bus.closed:
                s.close()
        hub.close()


class Poses:
    """Every pose report seen on ``bus``, by robot."""

    def __init__(self, bus: InMemoryBus) -> None:
        self.by_robot: dict[str, list[PoseReport]] = {}
        bus.subscribe(KEYS.all_robots("pose"), self._on)

    def _on(self, sample: object) -> None:
        report = decode(PoseReport, sample.payload)  # type: ignore[attr-defined]
        self.by_robot.setdefault(report.robot_id, []).append(report)

    def last(self, robot_id: str) -> PoseReport | None:
        got = self.by_robot.get(robot_id)
        return got[-1] if got else None


def run(robots: list[Robot], steps: int) -> None:
    for _ in range(steps):
        for r in robots:
            r.step(r.k)
            r.k += 1


def settle(servers: list[Server]) -> None:
    for s in servers:
        s.service.wait_idle()


# -- protocol ---------------------------------------------------------------------------------


def report(**fields: object) -> PoseReport:
    base: dict[str, object] = {
        "robot_id": "r1",
        "seq": 1,
        "t": 2.0,
        "mean": f64([1.0, 2.0, 0.5]),
        "cov": f64((np.eye(3) * 0.01).ravel()),
        "position_std": 0.1,
        "heading_std": 0.1,
        "health": "tracking",
        "n_particles": 300,
        "map_id": "paper",
        "server_time": 1.0,
    }
    return PoseReport(**{**base, **fields})  # type: ignore[arg-type]


def test_a_pose_report_without_shard_and_epoch_still_decodes() -> None:
    old = msgspec.msgpack.encode(
        {k: v for k, v in msgspec.structs.asdict(report()).items() if k not in ("shard", "epoch")}
    )
    got = decode(PoseReport, old)
    assert got.shard == "" and got.epoch == 0
    new = report(shard="a", epoch=5)
    assert decode(PoseReport, encode(new)) == new


def test_a_snapshots_modes_cross_the_bus_and_come_back() -> None:
    """Snapshot → PoseReport (the bridge) → bytes → Snapshot (the fleet directory's
    conversion): the modes, their order and their arrays survive."""
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.0], [0.0, 0.0, 0.02]])
    modes = (
        Mode(mean=np.array([1.0, 2.0, 0.5]), cov=cov, weight=0.6),
        Mode(mean=np.array([7.0, 2.0, -0.5]), cov=2 * cov, weight=0.4),
    )
    snap = remote_pose(report())
    assert snap.modes == ()  # a report without modes
    snap = replace(snap, health="ambiguous", modes=modes)
    back = remote_pose(decode(PoseReport, encode(pose_report(snap, shard="a", epoch=3))))
    assert back.health == "ambiguous" and [m.weight for m in back.modes] == [0.6, 0.4]
    for got, want in zip(back.modes, modes, strict=True):
        np.testing.assert_array_equal(got.mean, want.mean)
        np.testing.assert_array_equal(got.cov, want.cov)


@pytest.mark.parametrize(
    ("fields", "match"), [({"shard": "a/b"}, "'shard'"), ({"epoch": -1}, "'epoch'")]
)
def test_a_bad_shard_or_epoch_is_refused(fields: dict, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        decode(PoseReport, encode(report(**fields)))


def test_cluster_keys() -> None:
    assert KEYS.cluster_member("c1", "a") == "beaconloc/cluster/c1/a"
    assert KEYS.cluster_members("c1") == "beaconloc/cluster/c1/*"
    assert KEYS.parse_cluster_member("c1", "beaconloc/cluster/c1/a") == "a"
    assert KEYS.parse_cluster_member("c2", "beaconloc/cluster/c1/a") is None
    with pytest.raises(ValueError, match="cluster id"):
        KEYS.cluster_members("a/b")


# -- ownership --------------------------------------------------------------------------------


def test_a_lone_instance_owns_every_robot_and_stamps_its_poses(tmp_path, world) -> None:
    with servers(tmp_path, world, ["solo"]) as (hub, (solo,)):
        poses = Poses(hub)
        robots = [Robot(hub, r, world) for r in ROBOTS[:3]]
        run(robots, 5)
        settle([solo])
        assert solo.service.robot_ids() == ROBOTS[:3]
        wait_for(lambda: all(poses.last(r) for r in ROBOTS[:3]))
        last = poses.last("r0")
        assert last is not None and last.shard == "solo" and last.epoch > 0
        assert solo.bridge.not_owned == 0 and solo.bridge.shards.members() == ["solo"]


def test_two_instances_split_the_robots_by_rendezvous(tmp_path, world) -> None:
    with servers(tmp_path, world, ["a", "b"]) as (hub, (a, b)):
        assert a.bridge.shards.members() == b.bridge.shards.members() == ["a", "b"]
        robots = [Robot(hub, r, world) for r in ROBOTS]
        run(robots, 5)
        settle([a, b])
        mine = {s: [r for r in ROBOTS if owner(r, ["a", "b"]) == s] for s in ("a", "b")}
        assert mine["a"] and mine["b"]  # the 8 robots are not all on one side
        assert a.service.robot_ids() == mine["a"]
        assert b.service.robot_ids() == mine["b"]
        # The pose queryable answers only for owned robots: one reply per robot in all.
        replies = hub.get(KEYS.all_robots("pose"))
        assert sorted(decode(PoseReport, s.payload).robot_id for s in replies) == ROBOTS
        shards = {
            decode(PoseReport, s.payload).robot_id: decode(PoseReport, s.payload).shard
            for s in replies
        }
        assert shards == {r: owner(r, ["a", "b"]) for r in ROBOTS}


def test_another_cluster_on_the_same_bus_stays_apart(tmp_path, world) -> None:
    with servers(tmp_path, world, ["a"], cluster="east") as (hub, (a,)):
        b = Server(tmp_path, world, hub.peer(), "b", "west")
        try:
            assert a.bridge.shards.members() == ["a"] and b.bridge.shards.members() == ["b"]
            run([Robot(hub, r, world) for r in ROBOTS[:4]], 3)
            settle([a, b])
            assert a.service.robot_ids() == b.service.robot_ids() == ROBOTS[:4]
        finally:
            b.close()


def test_a_dead_instances_robots_start_from_their_last_published_pose(tmp_path, world) -> None:
    with servers(tmp_path, world, ["a", "b"]) as (hub, (a, b)):
        poses = Poses(hub)
        robots = [Robot(hub, r, world) for r in ROBOTS]
        run(robots, 150)
        settle([a, b])
        moved = [r for r in ROBOTS if owner(r, ["a", "b"]) == "b"]
        before = {r: poses.last(r) for r in moved}
        assert all(p is not None and p.shard == "b" for p in before.values())
        b.close()  # its tokens vanish, as when the process dies
        assert a.bridge.shards.members() == ["a"]
        settle([a])
        for r in moved:  # sessions seeded from the published pose, not yet stepped
            snap_particles = _particles(a.service, r)
            last = before[r]
            assert last is not None
            mean = f64_array("mean", last.mean)
            assert np.hypot(*(snap_particles[:, :2].mean(axis=0) - mean[:2])) < 0.2
        run(robots, 1)
        settle([a])
        for r in moved:
            first = poses.last(r)
            last = before[r]
            assert first is not None and last is not None
            assert first.shard == "a" and first.epoch > last.epoch
            gap = np.hypot(*(f64_array("mean", first.mean) - f64_array("mean", last.mean))[:2])
            assert gap < 0.3, (r, gap)
        assert sorted(a.service.robot_ids()) == ROBOTS


def _particles(service: LocalizationService, robot_id: str) -> np.ndarray:
    def read(worker: object) -> np.ndarray:
        return np.array(worker.sessions[robot_id].localizer.poses, copy=True)  # type: ignore[attr-defined]

    return service._pool.call(robot_id, read)  # type: ignore[arg-type]


def test_a_joining_instance_takes_its_robots_from_the_others_poses(tmp_path, world) -> None:
    with servers(tmp_path, world, ["a"]) as (hub, (a,)):
        poses = Poses(hub)
        robots = [Robot(hub, r, world) for r in ROBOTS]
        run(robots, 100)
        settle([a])
        assert a.service.robot_ids() == ROBOTS
        b = Server(tmp_path, world, hub.peer(), "b", "default")
        try:
            settle([a, b])
            theirs = [r for r in ROBOTS if owner(r, ["a", "b"]) == "b"]
            assert a.service.robot_ids() == [r for r in ROBOTS if r not in theirs]
            assert b.service.robot_ids() == theirs
            last = {r: poses.last(r) for r in theirs}
            run(robots, 1)
            settle([a, b])
            for r in theirs:
                first, before = poses.last(r), last[r]
                assert first is not None and before is not None and first.shard == "b"
                assert first.epoch > before.epoch
                gap = np.hypot(
                    *(f64_array("mean", first.mean) - f64_array("mean", before.mean))[:2]
                )
                assert gap < 0.3, (r, gap)
        finally:
            b.close()
        settle([a])
        assert a.bridge.shards.members() == ["a"]
        assert a.service.robot_ids() == ROBOTS  # back on the survivor


def test_a_higher_epoch_from_another_shard_puts_the_owners_past_it(tmp_path, world) -> None:
    with servers(tmp_path, world, ["solo"]) as (hub, (solo,)):
        run([Robot(hub, "r0", world)], 2)
        shards = solo.bridge.shards
        mine = shards.epoch("r0")
        assert mine > 0
        hub.publish(
            KEYS.robot("r0", "pose"), encode(report(robot_id="r0", shard="x", epoch=mine + 10))
        )
        assert shards.epoch("r0") == mine + 11
        assert shards.report("r0") is not None and shards.report("r0").epoch == mine + 10  # type: ignore[union-attr]


def test_adopting_from_a_pose_the_checks_refuse_keeps_a_global_spread(tmp_path, world) -> None:
    store = make_store(tmp_path / "db.sqlite", world)
    service = LocalizationService(
        store, ServiceConfig(n_particles=200, seed=1, default_map="paper")
    )
    service.start()
    try:
        huge = np.eye(3) * 1e9
        assert service.adopt("r1", [1.0, 1.0, 0.0], huge.tolist()).result(10) is False
        assert service.robot_ids() == ["r1"]  # a session all the same, spread globally
        ok = service.adopt("r2", [1.0, 1.0, 0.0], (np.eye(3) * 0.01).tolist()).result(10)
        assert ok is True
        assert service.drop("r2").result(10) is True and service.robot_ids() == ["r1"]
        assert service.drop("r2").result(10) is False
    finally:
        service.stop()
        store.close()


def test_per_robot_subscriptions_follow_ownership_and_tokens(tmp_path, world) -> None:
    with servers(tmp_path, world, ["a", "b"], per_robot=True) as (hub, (a, b)):
        with_token = ROBOTS[:6]
        tokens = {r: hub.liveliness_token(KEYS.robot(r, "alive")) for r in with_token}
        subs = {s: s.bridge.robot_subs for s in (a, b)}
        mine = {
            s: [r for r in with_token if owner(r, ["a", "b"]) == s.bridge.instance] for s in (a, b)
        }
        for s, rs in subs.items():
            assert rs is not None
            wait_for(lambda rs=rs, s=s: rs.subscribed() == mine[s] and not rs.pending())
        robots = [Robot(hub, r, world) for r in ROBOTS]  # r6, r7 hold no token
        run(robots, 3)
        settle([a, b])
        assert a.service.robot_ids() == mine[a] and b.service.robot_ids() == mine[b]
        assert a.bridge.not_owned == b.bridge.not_owned == 0  # nobody else's traffic came
        tokens[mine[a][0]].close()  # a token goes: its subscriptions go
        rs_a = subs[a]
        assert rs_a is not None
        wait_for(lambda: rs_a.subscribed() == mine[a][1:] and not rs_a.pending())
        b.close()  # b's robots move to a, with their subscriptions
        wait_for(lambda: rs_a.subscribed() == sorted(mine[a][1:] + mine[b]) and not rs_a.pending())
        for t in tokens.values():
            t.close()


def test_a_robot_its_owner_had_lost_is_not_seeded_from_that_pose(tmp_path, world) -> None:
    with servers(tmp_path, world, ["a", "b"]) as (hub, (a, b)):
        theirs = [r for r in ROBOTS if owner(r, ["a", "b"]) == "b"]
        lost_one, tracked_one = theirs[0], theirs[1]
        for rid, health in ((lost_one, "lost"), (tracked_one, "tracking")):
            hub.publish(
                KEYS.robot(rid, "pose"),
                encode(report(robot_id=rid, shard="b", epoch=7, health=health)),
            )
        adopted: list[str] = []
        real = a.service.adopt
        a.service.adopt = lambda rid, *args, **kw: adopted.append(rid) or real(rid, *args, **kw)  # type: ignore[method-assign]
        b.close()
        settle([a])
        assert adopted == [tracked_one]
