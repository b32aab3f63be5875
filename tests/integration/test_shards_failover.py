"""Two server instances share the robots over a real router; one is killed (SIGKILL) and
the survivor takes its robots from their last published poses."""

from __future__ import annotations

import numpy as np
import pytest

from beaconloc.http_client import http
from beaconloc.stack import LocalStack
from clients.sim.config import SimConfig
from server.bus.zenoh_bus import ZenohBus
from tests.integration.fleet import FleetRecorder, Pose, TwoShards
from tests.support import WAIT_S, wait_for

pytestmark = pytest.mark.slow


def _near(robot_dt: float) -> float:
    """How far (m) a hand-over's first pose may be from the pose it was handed: 1 m, plus
    what the robot can have driven in ``robot_dt`` s of its own clock meanwhile."""
    return 1.0 + SimConfig().speed * max(robot_dt, 0.0)


@pytest.mark.parametrize("subscriptions", ["wildcard", "per_robot"])
def test_a_killed_shards_robots_have_poses_again_from_the_survivor(
    stack: LocalStack, subscriptions: str
) -> None:
    fleet = TwoShards(stack, 6, subscriptions=subscriptions)
    fleet.start()
    survivor, victim = fleet.names
    bus = ZenohBus.open(connect=[stack.endpoint])
    rec = FleetRecorder(bus)
    try:
        moved = fleet.owned_by(victim)
        kept = fleet.owned_by(survivor)
        assert moved and kept

        def logs() -> str:
            return "\n".join(f"{n}: {stack.log(n)}" for n in (*fleet.names, "robots"))

        # Each robot is localized by its owner, and only by it.
        wait_for(
            lambda: all(len(rec.of(r)) >= 60 for r in fleet.robots),
            3 * WAIT_S,
            lambda: f"60 poses per robot: {logs()}",
            every=0.2,
        )
        for r in fleet.robots:
            shards = {p.shard for p in rec.of(r)}
            assert shards == {fleet_owner(fleet, r)}, (r, shards)
        for name, robots in ((survivor, kept), (victim, moved)):
            listed = http("GET", f"{fleet.api(name)}/robots")[1]["items"]  # the whole fleet
            assert sorted(x["robot_id"] for x in listed) == sorted(fleet.robots), name
            assert sorted(x["robot_id"] for x in listed if x["shard"] == name) == sorted(robots)

        last = {r: rec.of(r)[-1] for r in moved}
        fleet.kill(victim)

        def first_from_survivor(r: str) -> Pose | None:
            return next((p for p in rec.of(r) if p.shard == survivor and p.t > last[r].t), None)

        wait_for(
            lambda: all(first_from_survivor(r) for r in moved),
            WAIT_S,
            lambda: f"poses of {moved} from {survivor}: {logs()}",
            every=0.05,
        )
        for r in moved:
            first = first_from_survivor(r)
            assert first is not None
            newest_before = max(p.epoch for p in rec.of(r) if p.shard == victim)
            assert first.epoch > newest_before
            # Started from the published pose, not a global re-spread: near where it was,
            # give or take how far the robot drove meanwhile (robot time, at the sim's
            # speed: the failover takes longer on a busy machine, which is not the point).
            gap = float(np.hypot(*(first.xy - last[r].xy)))
            assert gap < _near(first.t - last[r].t), (r, gap, first.t - last[r].t, logs())
        # The survivor holds every robot now; the fleet keeps tracking.
        listed = http("GET", f"{fleet.api(survivor)}/robots")[1]["items"]
        assert sorted(x["robot_id"] for x in listed if x["shard"] == survivor) == sorted(
            fleet.robots
        )
        wait_for(
            lambda: all(len([p for p in rec.of(r) if p.t > last[r].t]) >= 30 for r in moved),
            3 * WAIT_S,
            lambda: f"30 poses after the hand-over: {logs()}",
            every=0.2,
        )
        after = [
            e
            for r in moved
            for p in rec.of(r)
            if p.t > last[r].t and (e := rec.error(r, p)) is not None
        ]
        assert after and float(np.median(after)) < 0.5, np.median(after)
    finally:
        rec.close()
        bus.close()


def test_a_joining_shard_takes_its_robots_from_their_published_poses(stack: LocalStack) -> None:
    fleet = TwoShards(stack, 6)
    first, joiner = fleet.names
    fleet.start(servers=(first,))
    bus = ZenohBus.open(connect=[stack.endpoint])
    rec = FleetRecorder(bus)
    try:

        def logs() -> str:
            return "\n".join(f"{n}: {stack.log(n)}" for n in (*fleet.names, "robots"))

        wait_for(
            lambda: all(len(rec.of(r)) >= 60 for r in fleet.robots),
            3 * WAIT_S,
            lambda: f"60 poses per robot from {first}: {logs()}",
            every=0.2,
        )
        assert {p.shard for r in fleet.robots for p in rec.of(r)} == {first}
        moving = fleet.owned_by(joiner)
        fleet.start_server(joiner)

        def from_joiner(r: str) -> Pose | None:
            return next((p for p in rec.of(r) if p.shard == joiner), None)

        wait_for(
            lambda: all(from_joiner(r) for r in moving),
            WAIT_S,
            lambda: f"poses of {moving} from {joiner}: {logs()}",
            every=0.05,
        )
        for r in moving:
            got = from_joiner(r)
            assert got is not None
            assert got.epoch > max(p.epoch for p in rec.of(r) if p.shard == first)
            # The hand-over's source: the first shard's last pose before the joiner's first
            # (the joiner may gain the robot while start_server still waits for it).
            before = [p for p in rec.of(r) if p.shard == first and p.received < got.received]
            gap = float(np.hypot(*(got.xy - before[-1].xy)))
            assert gap < _near(got.t - before[-1].t), (r, gap, got.t - before[-1].t, logs())
        wait_for(
            lambda: (
                sorted(
                    x["robot_id"]
                    for x in http("GET", f"{fleet.api(first)}/robots")[1]["items"]
                    if x["shard"] == first
                )
                == sorted(fleet.owned_by(first))
            ),
            WAIT_S,
            lambda: f"{first} drops the robots that moved: {logs()}",
            every=0.1,
        )
    finally:
        rec.close()
        bus.close()


def fleet_owner(fleet: TwoShards, robot_id: str) -> str:
    return fleet.names[0] if robot_id in fleet.owned_by(fleet.names[0]) else fleet.names[1]
