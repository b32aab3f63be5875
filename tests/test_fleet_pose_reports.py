"""Pose reports read from the bus by another instance (the fleet directory, REST reads,
the viewer) on the in-memory bus: a forged report is dropped and counted, never a 422 of
the fleet list; the viewer draws the directory's highest-epoch report and prunes the
robots it forgets."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from server.bus.forward import BusFleet
from server.protocol.messages import PoseMode, PoseReport, encode, f64, f64_array
from server.protocol.scenario import Scenario
from tests.fleet_support import KEYS, instances, make_world, robot_owned_by
from web.viewer import Viewer, ViewerConfig

MEMBERS = ["a", "b"]


def replace(report: PoseReport, **fields: object) -> PoseReport:
    return msgspec.structs.replace(report, **fields)


@pytest.fixture(scope="module")
def world() -> Scenario:
    return make_world()


def _forged(good: PoseReport, robot_id: str, **fields: object) -> bytes:
    """``good`` as ``robot_id``'s report with ``fields`` changed (no validation on encode)."""
    return encode(replace(good, robot_id=robot_id, **fields))


def test_forged_reports_are_dropped_and_the_fleet_list_still_answers(tmp_path, world) -> None:
    with instances(tmp_path, world) as (hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.feed(rid, 4)
        good = b.bridge.shards.report(rid)
        assert good is not None
        forger = hub.peer()
        forged = {
            robot_owned_by(a, MEMBERS, skip=1): {"health": "exploded"},
            robot_owned_by(a, MEMBERS, skip=2): {"mean": f64([math.nan, 0.0, 0.0])},
            robot_owned_by(a, MEMBERS, skip=3): {"map_id": "m" * 100_000},
            rid: {"health": "bogus", "epoch": good.epoch + 5},  # never displaces the good one
        }
        for victim, fields in forged.items():
            forger.publish(KEYS.robot(victim, "pose"), _forged(good, victim, **fields))
        assert b.service.rejected["bad_pose_report"] == len(forged)
        listed = b.client.get("/api/v1/robots")
        assert listed.status_code == 200, listed.text
        assert [r["robot_id"] for r in listed.json()["items"]] == [rid]
        assert listed.json()["items"][0]["health"] == good.health
        for victim in forged:
            got = b.client.get(f"/api/v1/robots/{victim}/pose")
            assert got.status_code == (200 if victim == rid else 404), got.text
        forger.close()


def _mode(x: float, weight: float) -> PoseMode:
    cov = f64(np.diag([0.04, 0.04, 0.01]).ravel())
    return PoseMode(mean=f64([x, 2.0, 0.3]), cov=cov, weight=weight)


def test_an_ambiguous_report_is_served_with_its_modes_and_a_forged_mode_never(
    tmp_path, world
) -> None:
    with instances(tmp_path, world) as (hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.feed(rid, 4)
        good = b.bridge.shards.report(rid)
        assert good is not None and len(good.modes) == 1  # the owner's filter: one mode today
        own = a.client.get(f"/api/v1/robots/{rid}/pose").json()
        assert b.client.get(f"/api/v1/robots/{rid}/pose").json()["modes"] == own["modes"]
        ambiguous, forged = (robot_owned_by(a, MEMBERS, skip=k) for k in (1, 2))
        forger = hub.peer()
        two = (_mode(2.0, 0.5), _mode(8.0, 0.5))
        forger.publish(
            KEYS.robot(ambiguous, "pose"), _forged(good, ambiguous, health="ambiguous", modes=two)
        )
        heavy = (_mode(2.0, 0.5), _mode(8.0, 0.6))  # the weights sum to 1.1
        forger.publish(KEYS.robot(forged, "pose"), _forged(good, forged, modes=heavy))
        assert b.service.rejected["bad_pose_report"] == 1
        got = b.client.get(f"/api/v1/robots/{ambiguous}/pose")
        assert got.status_code == 200, got.text
        pose = got.json()
        assert pose["health"] == "ambiguous" and pose["shard"] == good.shard
        assert [(m["x"], m["weight"]) for m in pose["modes"]] == [(2.0, 0.5), (8.0, 0.5)]
        assert pose["modes"][0]["covariance"] == np.diag([0.04, 0.04, 0.01]).tolist()
        listed = {r["robot_id"]: r for r in b.client.get("/api/v1/robots").json()["items"]}
        assert listed[ambiguous]["health"] == "ambiguous" and forged not in listed
        assert b.client.get(f"/api/v1/robots/{forged}/pose").status_code == 404
        forger.close()


def test_an_unconvertible_report_is_skipped_in_the_list_and_a_500_when_read(
    tmp_path, world
) -> None:
    with instances(tmp_path, world) as (_hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        a.feed(rid, 3)
        good = b.bridge.shards.report(rid)
        assert good is not None
        bad_id = robot_owned_by(a, MEMBERS, skip=1)
        # Past the decoder (a report some future field lets through): the directory holds it.
        b.bridge.shards.on_pose(replace(good, robot_id=bad_id, health="bogus"))
        listed = b.client.get("/api/v1/robots")
        assert listed.status_code == 200, listed.text
        assert [r["robot_id"] for r in listed.json()["items"]] == [rid]
        assert listed.json()["total"] == 2
        assert b.service.rejected["bad_pose_report"] == 1
        read = b.client.get(f"/api/v1/robots/{bad_id}/pose")
        assert read.status_code == 500, read.text  # server-side data, not the caller's input
        assert "internal error" in read.json()["detail"]


def test_the_viewer_draws_the_highest_epoch_and_prunes_a_forgotten_robot(tmp_path, world) -> None:
    with instances(tmp_path, world) as (hub, (a, b)):
        rid = robot_owned_by(a, MEMBERS)
        now = [0.0]
        fleet = BusFleet(
            b.bus,
            KEYS,
            b.bridge.shards,
            b.fleet.execute,
            forget_after_s=10.0,
            clock=lambda: now[0],
        )
        viewer = Viewer(b.service, ViewerConfig(port=0, render_thread=False), fleet=fleet)
        viewer.start()
        try:
            viewer.connect_bus(b.bus, KEYS)
            a.feed(rid, 5)
            good = b.bridge.shards.report(rid)
            assert good is not None and good.epoch > 0
            now[0] = good.server_time + 1.0
            viewer.render_once()
            drawn = viewer.robot_scene.robots[rid].handles["pose"]
            assert np.allclose(drawn.position[:2], f64_array("mean", good.mean)[:2])
            # A stale owner's report (a lower epoch), newer in time: not drawn.
            stale = replace(
                good,
                seq=good.seq + 1,
                server_time=good.server_time + 0.5,
                epoch=good.epoch - 1,
                mean=f64([9.0, 9.0, 0.0]),
            )
            hub.peer().publish(KEYS.robot(rid, "pose"), encode(stale))
            viewer.render_once()
            assert np.allclose(drawn.position[:2], f64_array("mean", good.mean)[:2])
            assert viewer.history.latest(rid) is not None
            assert viewer.history.latest(rid).seq == good.seq  # type: ignore[union-attr]
            # Silent past forget_after_s: the directory forgets it, the viewer prunes it.
            now[0] = good.server_time + 11.0
            viewer.render_once()
            assert rid not in viewer.robot_scene.robots
            assert rid not in viewer.robot_scene.remote
            assert rid not in viewer.history.robot_ids()
            assert not [n for n in viewer.nodes if f"/{rid}/" in n]
        finally:
            viewer.stop()
            fleet.close()
