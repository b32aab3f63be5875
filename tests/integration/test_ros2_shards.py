"""ROS 2 robots with shards, as real processes: a router, two ``beaconloc server`` shards
configured with the same ROS namespaces, and ROS-only robots publishing rmw_zenoh samples
from this process. Each robot is served by exactly one shard (its ``amcl_pose`` comes
from one node, and the graph tokens of its topics name that shard's node); after one
shard is killed (SIGKILL), its robots get ``amcl_pose`` again from the other, started
near their last published pose."""

from __future__ import annotations

import time

import numpy as np
import pytest

from beaconloc.http_client import http
from beaconloc.stack import LocalStack
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.zenoh_bus import ZenohBus
from server.protocol.rendezvous import owner
from tests.integration.fleet import TwoShards
from tests.integration.ros2_robot import Driver, RosGraph, odom_token, stamp, world_error, xy
from tests.support import WAIT_S, wait_for
from tests.test_ros2_adapter import T0, RosRobot
from tests.test_ros2_shards import ENDPOINTS

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("stop", ["kill", "close"])
def test_each_shard_serves_its_ros_robots_and_the_other_takes_them_over(
    stack: LocalStack, stop: str
) -> None:
    fleet = TwoShards(stack, 4)  # robots r1..r4; two shard names that each own one or more
    spaces = {r: f"/{r}" for r in fleet.robots}
    stack.extra_env.update(
        {"BEACONLOC_ROS2_NAMESPACES": ",".join(spaces.values()), "BEACONLOC_PARTICLES": "300"}
    )
    stack.start_router()
    for name in fleet.names:
        fleet.start_server(name)
    survivor, victim = fleet.names
    node = {name: f"beaconloc_{name}" for name in fleet.names}
    owner_of = {r: owner(r, fleet.names) for r in fleet.robots}
    moved = fleet.owned_by(victim)
    assert moved and fleet.owned_by(survivor)
    bus = ZenohBus.open(connect=[stack.endpoint])
    graph = RosGraph(bus, list(spaces.values()))
    worlds = {r: simulate(SimConfig(n_steps=1500), seed) for seed, r in enumerate(fleet.robots)}
    robots = [RosRobot(bus, worlds[r], ns=ns) for r, ns in spaces.items()]
    tokens = [odom_token(bus, ns, i + 1) for i, ns in enumerate(spaces.values())]

    def logs() -> str:
        return "\n".join(f"{n}: {stack.log(n)}" for n in fleet.names)

    def served_by(r: str, name: str) -> bool:
        ends = graph.endpoint_nodes(spaces[r])
        mine = {
            t.removeprefix(spaces[r] + "/") for t, nodes in ends.items() if nodes == {node[name]}
        }
        return mine == ENDPOINTS and len(ends) == len(ENDPOINTS)

    driver = Driver(robots, rate=10.0)
    try:
        # both shards up and settled: each robot's topics declared by its owner alone
        wait_for(
            lambda: all(served_by(r, owner_of[r]) for r in fleet.robots),
            WAIT_S,
            lambda: f"every robot served by its owner in the graph: {logs()}",
        )
        driver.start()
        wait_for(
            lambda: all(len(graph.of(ns)) >= 40 for ns in spaces.values()),
            3 * WAIT_S,
            lambda: f"40 amcl_pose per robot: {logs()}",
            every=0.2,
        )
        assert graph.nodes() == sorted(node.values())
        for r, ns in spaces.items():  # served by its owner only, in data and in the graph
            assert {n for n, _, _ in graph.of(ns)} == {node[owner_of[r]]}, r
            assert served_by(r, owner_of[r]), (r, graph.endpoint_nodes(ns))
        for name in fleet.names:  # every shard lists every namespace; robots: its own
            listing = http("GET", f"{fleet.api(name)}/ros2/namespaces")[1]
            assert [x["namespace"] for x in listing["items"]] == list(spaces.values())
            assert listing["node_name"] == node[name]
            robots_of = http("GET", f"{fleet.api(name)}/robots")[1]["items"]  # the whole fleet
            assert sorted(x["robot_id"] for x in robots_of) == sorted(spaces)
            mine = sorted(x["robot_id"] for x in robots_of if x["shard"] == name)
            assert mine == fleet.owned_by(name)

        stopped_at = time.monotonic()
        if stop == "kill":
            fleet.kill(victim)
        else:
            stack.stop(victim)  # SIGINT: a graceful stop undeclares its tokens

        def from_survivor(r: str) -> list[tuple[str, float, object]]:
            return [p for p in graph.of(spaces[r]) if p[0] == node[survivor]]

        wait_for(
            lambda: all(from_survivor(r) for r in moved),
            WAIT_S,
            lambda: f"amcl_pose of {moved} after the {stop}: {logs()}",
            every=0.05,
        )
        for r in moved:
            got = graph.of(spaces[r])
            senders = [n for n, _, _ in got]
            i = senders.index(node[survivor])  # one shard, then the other: no interleaving
            assert set(senders[:i]) == {node[victim]} and set(senders[i:]) == {node[survivor]}
            last, first = got[i - 1][2], got[i][2]
            assert stamp(first) > stamp(last)
            # started from the published pose, not a global re-spread: near where it was
            gap = float(np.hypot(*(xy(first) - xy(last))))
            assert gap < 1.0, (r, gap, logs())
        back = max(p[1] for r in moved for p in from_survivor(r)[:1]) - stopped_at
        print(f"{stop}: {len(moved)} ROS robots' amcl_pose from {survivor} after {back:.2f} s")
        wait_for(
            lambda: (
                graph.nodes() == [node[survivor]]
                and all(served_by(r, survivor) for r in fleet.robots)
            ),
            WAIT_S,
            lambda: f"the graph has {survivor}'s node alone: {graph.nodes()}",
        )
        wait_for(
            lambda: all(len(from_survivor(r)) >= 30 for r in moved),
            3 * WAIT_S,
            lambda: f"30 amcl_pose per moved robot: {logs()}",
            every=0.2,
        )
        errors = [world_error(worlds[r], T0, p[2]) for r in moved for p in from_survivor(r)]
        assert float(np.median(errors)) < 0.5, np.median(errors)
        listed = http("GET", f"{fleet.api(survivor)}/robots")[1]["items"]
        assert sorted(x["robot_id"] for x in listed) == fleet.robots
    finally:
        driver.stop()
        for t in tokens:
            t.close()
        graph.close()
        bus.close()
