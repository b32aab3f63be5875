"""Any instance answers any robot REST call (server.api.robots over the fleet directory),
on the in-memory bus: reads of another instance's robot come from its pose reports,
commands are forwarded to the owner and its reply comes back unchanged; alone, the
directory is the local service (today's behaviour); the viewer draws the whole fleet."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.bus.base import Sample
from server.bus.forward import NOT_OWNER, REPLY_ENCODING, BusFleet, command_key, encode_reply
from server.protocol.messages import f64_array
from server.protocol.rendezvous import owner
from server.protocol.scenario import Scenario
from server.service.fleet import FleetHandle, LocalFleet, Owner, Reply
from tests.fleet_support import KEYS, instances, make_world, robot_owned_by
from tests.support import wait_for
from web.viewer import Viewer, ViewerConfig

MEMBERS = ["a", "b"]


@pytest.fixture(scope="module")
def world() -> Scenario:
    return make_world()


def test_alone_the_directory_is_the_local_service() -> None:
    fleet = LocalFleet()
    assert fleet.owner("r1") == Owner(local=True)
    assert fleet.report("r1") is None and fleet.remote_robots() == []
    assert fleet.forward("r1", "relocalize", b"{}").status == 503
    handle = FleetHandle()
    assert handle.owner("r1").local  # local until the bus attaches its directory
    handle.attach(_Remote())
    assert handle.owner("r1") == Owner(local=False, instance="z")
    handle.detach()
    assert handle.owner("r1").local


class _Remote(LocalFleet):
    def owner(self, robot_id: str) -> Owner:
        return Owner(local=False, instance="z")


def test_reads_on_the_non_owner_come_from_the_owners_pose_reports(tmp_path, world) -> None:
    with instances(tmp_path, world) as (_hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.feed(rid, 8)
        assert b.service.robot_ids() == []  # b never localizes it
        own = a.client.get(f"/api/v1/robots/{rid}/pose").json()
        got = b.client.get(f"/api/v1/robots/{rid}/pose")
        assert got.status_code == 200, got.text
        pose = got.json()
        assert pose["shard"] == "a" and pose["epoch"] > 0
        for k in ("x", "y", "theta", "cov", "t", "health", "map_id", "n_particles", "modes"):
            assert pose[k] == own[k], k
        robot = b.client.get(f"/api/v1/robots/{rid}").json()
        assert robot["shard"] == "a" and robot["online"] and robot["counters"] == {}
        assert robot["pose"]["x"] == own["x"]
        listed = b.client.get("/api/v1/robots").json()
        assert [r["robot_id"] for r in listed["items"]] == [rid] and listed["total"] == 1
        # The owner's own view says which shard it is, with its counters.
        mine = a.client.get(f"/api/v1/robots/{rid}").json()
        assert mine["shard"] == "a" and mine["counters"]["applied_odometry"] == 8
        # Owner-only reads are forwarded: the trajectory and particles come from a.
        traj = b.client.get(f"/api/v1/robots/{rid}/trajectory", params={"limit": 3})
        assert traj.status_code == 200 and len(traj.json()["points"]) == 3
        assert traj.json() == a.client.get(f"/api/v1/robots/{rid}/trajectory?limit=3").json()
        parts = b.client.get(f"/api/v1/robots/{rid}/particles", params={"n": 50}).json()
        assert len(parts["particles"]) == 50
        # A robot nobody has seen: 404 on both, naming the owner on the non-owner.
        ghost_a = robot_owned_by(a, MEMBERS, skip=5)
        for inst in (a, b):
            r = inst.client.get(f"/api/v1/robots/{ghost_a}/pose")
            assert r.status_code == 404, r.text
        assert "instance 'a'" in b.client.get(f"/api/v1/robots/{ghost_a}").json()["detail"]
        # A robot silent for longer than forget_after_s is no longer listed or read.
        rep = b.bridge.shards.report(rid)
        assert rep is not None
        for later, known in ((5.0, True), (11.0, False)):
            aged = BusFleet(
                b.bus,
                KEYS,
                b.bridge.shards,
                b.fleet.execute,
                forget_after_s=10.0,
                clock=lambda later=later: rep.server_time + later,
            )
            try:
                assert (aged.report(rid) is not None) is known
                assert aged.remote_robots() == ([rid] if known else [])
            finally:
                aged.close()


def test_commands_on_the_non_owner_run_on_the_owner(tmp_path, world) -> None:
    with instances(tmp_path, world) as (_hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.feed(rid, 5)
        r = b.client.post(
            f"/api/v1/robots/{rid}/relocalize",
            json={"mode": "circle", "circle": {"x": 5.0, "y": 4.0, "radius": 0.4}},
        )
        assert r.status_code == 202 and r.json() == {"status": "relocalizing", "mode": "circle"}
        poses = a.service._worker_of(rid).sessions[rid].localizer.poses
        assert np.all(np.hypot(poses[:, 0] - 5.0, poses[:, 1] - 4.0) <= 0.4 + 1e-9)
        # The owner's own refusal (a circle off the map), its status and message unchanged.
        far = {"mode": "circle", "circle": {"x": 900.0, "y": 900.0, "radius": 1.0}}
        direct = a.client.post(f"/api/v1/robots/{rid}/relocalize", json=far)
        forwarded = b.client.post(f"/api/v1/robots/{rid}/relocalize", json=far)
        assert direct.status_code == forwarded.status_code == 422
        assert forwarded.json() == direct.json() and "circle" in direct.json()["detail"]
        # The REST schema refuses on the entry instance, before anything is forwarded.
        executed = a.fleet.executed
        bad = b.client.post(f"/api/v1/robots/{rid}/relocalize", json={"mode": "teleport"})
        assert bad.status_code == 422 and a.fleet.executed == executed
        # Mapping sessions: start, status and cancel through the non-owner.
        start = b.client.post(
            "/api/v1/mapping", json={"robot_id": rid, "map_id": "fleet-map", "name": "via b"}
        )
        assert start.status_code == 201, start.text
        assert a.service.mapping_sessions() == {rid: "fleet-map"}
        again = b.client.post("/api/v1/mapping", json={"robot_id": rid, "map_id": "fleet-map"})
        assert again.status_code == 409  # the owner's Conflict
        assert b.client.get(f"/api/v1/mapping/{rid}").json()["map_id"] == "fleet-map"
        assert b.client.delete(f"/api/v1/mapping/{rid}").status_code == 200
        assert a.service.mapping_sessions() == {}
        assert b.client.get(f"/api/v1/mapping/{rid}").status_code == 404
        # Set map: to a map only the owner's store lacks, the owner's 404.
        r = b.client.put(f"/api/v1/robots/{rid}/map", json={"map_id": "nowhere"})
        assert r.status_code == 404 and "nowhere" in r.json()["detail"]
        r = b.client.put(f"/api/v1/robots/{rid}/map", json={"map_id": "paper"})
        assert r.status_code == 200 and r.json()["map_id"] == "paper"
        # A command for a robot nobody has seen: the owner's 404.
        ghost = robot_owned_by(a, MEMBERS, skip=5)
        r = b.client.post(f"/api/v1/robots/{ghost}/relocalize", json={"mode": "global"})
        assert r.status_code == 404 and ghost in r.json()["detail"]


def test_an_owner_that_does_not_answer_is_504_and_one_that_left_is_asked_no_more(
    tmp_path, world
) -> None:
    with instances(tmp_path, world) as (hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.fleet.close()  # a is a member still, but its command queryable is gone
        r = b.client.post(f"/api/v1/robots/{rid}/relocalize", json={"mode": "global"})
        assert r.status_code == 504
        assert "instance 'a'" in r.json()["detail"] and rid in r.json()["detail"]
        # Every member answering "not mine" (a hand-over that never settles): 503.
        stale = hub.peer()
        stale.queryable_with_payload(command_key(KEYS, "default", "a"), _not_owner)
        r = b.client.post(f"/api/v1/robots/{rid}/relocalize", json={"mode": "global"})
        assert r.status_code == 503 and "retry" in r.json()["detail"]
        # Once a leaves, b owns the robot and runs the command itself.
        a.bridge.close()
        wait_for(lambda: b.fleet.owner(rid).local)
        r = b.client.post(f"/api/v1/robots/{rid}/relocalize", json={"mode": "global"})
        assert r.status_code == 404  # b has not seen it: its own service's answer


def _not_owner(key: str, _payload: bytes) -> list[Sample]:
    """A command queryable that answers every command with "not the owner"."""
    reply = encode_reply(Reply(NOT_OWNER, {"detail": "not mine"}), "a")
    return [Sample(key, reply, REPLY_ENCODING)]


def test_the_viewer_draws_the_other_instances_robots_and_forwards_their_relocalize(
    tmp_path, world
) -> None:
    with instances(tmp_path, world) as (_hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        viewer = Viewer(b.service, ViewerConfig(port=0, render_thread=False), fleet=b.fleet)
        viewer.start()
        try:
            viewer.connect_bus(b.bus, KEYS)
            a.feed(rid, 6)  # waits for b's directory to hold a's report of it
            viewer.render_once()
            rep = b.bridge.shards.report(rid)
            assert rep is not None
            nodes = viewer.robot_scene.robots[rid]
            assert nodes.label == f"{rid} · {rep.health} · on a"
            assert np.allclose(nodes.handles["pose"].position[:2], f64_array("mean", rep.mean)[:2])
            assert viewer.selected_robot == rid
            viewer.relocalize_radius = 0.5
            viewer.arm("relocalize")
            result = viewer.floor_click(5.0, 4.0)
            assert result.ok and "on a" in result.message, result.message
            poses = a.service._worker_of(rid).sessions[rid].localizer.poses
            assert np.all(np.hypot(poses[:, 0] - 5.0, poses[:, 1] - 4.0) <= 0.5 + 1e-9)
            viewer.relocalize_radius = -1.0  # the owner's schema refuses it
            viewer.arm("relocalize")
            refused = viewer.floor_click(5.0, 4.0)
            assert not refused.ok and "radius" in refused.message, refused.message
        finally:
            viewer.stop()


def test_a_lone_app_without_a_directory_answers_as_before(tmp_path, world) -> None:
    with instances(tmp_path, world, names=("solo",)) as (_hub, (solo,)):
        solo.feed("r1", 3)
        plain = TestClient(create_app(solo.service))  # no fleet: LocalFleet
        body = plain.get("/api/v1/robots/r1").json()
        assert body["shard"] is None and body["counters"]["applied_odometry"] == 3
        assert plain.get("/api/v1/robots/r9/pose").status_code == 404
        assert owner("r1", ["solo"]) == "solo"
        plain.close()


def test_a_map_in_use_on_another_instance_is_not_deleted_without_force(tmp_path, world) -> None:
    with instances(tmp_path, world) as (_hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.feed(rid, 5)  # localizes on 'paper' on a; b sees it in a's pose reports
        r = b.client.delete("/api/v1/maps/paper")
        assert r.status_code == 409 and repr(rid) in r.json()["detail"], r.text
        assert b.client.get("/api/v1/maps/paper").status_code == 200  # nothing deleted
        assert b.client.delete("/api/v1/maps/no-such-map").status_code == 404
        r = b.client.delete("/api/v1/maps/paper", params={"force": "true"})
        assert r.status_code == 204 and b.client.get("/api/v1/maps/paper").status_code == 404
