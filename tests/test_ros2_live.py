"""A live ROS 2 path through a real Zenoh router, checked with an rmw_zenoh implementation
the project did not write: zenoh-ros2-sdk's publishers (nav_msgs/Odometry and the
beaconloc_msgs readings, with its own type hashes, keys, attachments and liveliness
tokens) drive the service, and its subscribers (listening on the keys it computes itself)
receive and decode BeaconLoc's PoseWithCovarianceStamped and TFMessage; its graph
discovery lists the beaconloc node's topics."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from beaconloc.runner import _ros2_adapter
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.bus.zenoh_bus import ZenohBus
from server.protocol.ros2 import convert, wire
from server.protocol.ros2 import interfaces as it
from server.protocol.ros2.typehash import type_hash
from server.protocol.scenario import Scenario
from server.service.service import LocalizationService, ServiceConfig, UnknownRobot
from server.settings import Settings
from tests.integration.ros2_robot import sdk_publish_step
from tests.support import make_store, wait_for
from tests.test_bus import free_tcp_port
from tests.test_ros2_protocol import sdk_definitions

pytestmark = pytest.mark.slow

ROBOT, NS, T0, STEPS = "robot1", "/robot1", 2000.0, 150


@pytest.fixture
def endpoint() -> Iterator[str]:
    """A Zenoh router on a free loopback port (opened from Python, mode "router")."""
    port = free_tcp_port()
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    config.insert_json5("scouting/multicast/enabled", "false")
    router = zenoh.open(config)
    try:
        yield f"tcp/127.0.0.1:{port}"
    finally:
        router.close()


@pytest.fixture
def sdk(tmp_path: Path, endpoint: str) -> Iterator[Any]:
    """zenoh-ros2-sdk on the router, its message registry on a directory of .msg files
    (it would fetch them with git otherwise); its process-wide singletons reset."""
    import zenoh_ros2_sdk
    from zenoh_ros2_sdk import message_registry
    from zenoh_ros2_sdk.session import ZenohSession

    msgs = tmp_path / "msgs"
    for type_name in (
        it.ODOMETRY,
        it.LANDMARK_READINGS,
        it.BEACON_DETECTIONS,
        it.TF_MESSAGE,
        it.POSE_WITH_COVARIANCE_STAMPED,
    ):
        for name, text in sdk_definitions(type_name).items():
            pkg, _, short = name.split("/")
            path = msgs / pkg / "msg" / f"{short}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    ZenohSession._instance = None
    message_registry._registry = None
    message_registry.get_registry(str(msgs))
    port = int(endpoint.rsplit(":", 1)[1])
    session = ZenohSession.get_instance("127.0.0.1", port)
    try:
        yield zenoh_ros2_sdk, port
    finally:
        session.close()
        ZenohSession._instance = None
        message_registry._registry = None


@pytest.fixture(scope="module")
def world() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=STEPS), 11)


def pose_of(service: LocalizationService) -> Any:
    try:
        return service.pose(ROBOT)
    except UnknownRobot:
        return None


def test_sdk_robot_drives_the_filter_and_hears_pose_and_tf(tmp_path, endpoint, sdk, world) -> None:
    lib, port = sdk
    store = make_store(tmp_path / "db.sqlite", world)
    service = LocalizationService(
        store, ServiceConfig(n_particles=500, seed=1, default_map="paper", hold_s=5.0)
    )
    service.start()
    bus = ZenohBus.open([endpoint])
    settings = Settings(ros2_namespaces=[NS], ros2_domain=0)
    adapter = _ros2_adapter(settings, service, bus)
    poses: list[Any] = []
    tfs: list[Any] = []
    ends: list[Any] = []
    common = {"router_ip": "127.0.0.1", "router_port": port, "domain_id": 0}
    try:
        ends.append(
            lib.ROS2Subscriber(
                "/robot1/amcl_pose",
                it.POSE_WITH_COVARIANCE_STAMPED,
                poses.append,
                node_name="rviz",
                **common,
            )
        )
        ends.append(
            lib.ROS2Subscriber("/robot1/tf", it.TF_MESSAGE, tfs.append, node_name="rviz", **common)
        )
        odom = lib.ROS2Publisher(
            "/robot1/odom", it.ODOMETRY, node_name="driver", namespace=NS, **common
        )
        landmarks = lib.ROS2Publisher(
            "/robot1/landmarks", it.LANDMARK_READINGS, node_name="driver", namespace=NS, **common
        )
        beacons = lib.ROS2Publisher(
            "/robot1/beacons", it.BEACON_DETECTIONS, node_name="driver", namespace=NS, **common
        )
        ends += [odom, landmarks, beacons]
        # the SDK computed the same type hashes, so its keys are the adapter's
        for pub, topic, type_name in (
            (odom, "/robot1/odom", it.ODOMETRY),
            (landmarks, "/robot1/landmarks", it.LANDMARK_READINGS),
            (beacons, "/robot1/beacons", it.BEACON_DETECTIONS),
        ):
            assert pub.keyexpr == wire.topic_key(0, topic, type_name, type_hash(type_name))
        # its odometry publisher's liveliness token, parsed by the adapter: robot online
        wait_for(
            lambda: ROBOT in service.robot_ids() and service.robot(ROBOT).online,
            what="the robot online from its publisher token",
        )
        pose = (0.0, 0.0, 0.0)
        odom_poses: dict[float, tuple[float, float, float]] = {}
        for k in range(STEPS):
            t = T0 + k * world.dt
            pose = sdk_publish_step(world, k, t, pose, odom, landmarks, beacons)
            odom_poses[round(t, 6)] = pose
            time.sleep(0.002)
        last = T0 + (STEPS - 1) * world.dt
        wait_for(
            lambda: (s := pose_of(service)) is not None and s.t >= last - 1e-6,
            what=lambda: f"the last estimate (rejected {service.rejected})",
        )
        wait_for(
            lambda: len(poses) >= STEPS and len(tfs) >= STEPS,
            what=lambda: f"{STEPS} poses and transforms (got {len(poses)}, {len(tfs)})",
        )
        assert service.rejected == {}
        # the SDK decoded BeaconLoc's estimates: they track the truth
        assert world.groundtruth is not None
        err = []
        for msg in poses:
            assert msg.header.frame_id == "map"
            k = round((convert.stamp_seconds(msg.header.stamp) - T0) / world.dt)
            x, y, _ = convert.planar(msg.pose.pose)
            err.append(
                math.hypot(x - world.groundtruth.poses[k, 0], y - world.groundtruth.poses[k, 1])
            )
            cov = np.asarray(msg.pose.covariance).reshape(6, 6)
            assert cov[0, 0] > 0 and cov[5, 5] > 0 and cov[2, 2] == 0
        steady = float(np.mean(err[len(err) // 5 :]))
        print(f"{len(poses)} poses, {len(tfs)} transforms, steady error {steady:.4f} m")
        assert steady <= 0.2, f"steady-state mean error {steady:.3f} m"
        # and the map → odom transforms, post-dated by amcl's transform_tolerance (1 s),
        # put the odometry pose on the estimate: each estimate's transform is stamped at
        # least 1 s after it (later when the robot's next odometry, republishing the one
        # before, came first: stamps only increase)
        tolerance = settings.ros2_transform_tolerance
        assert tolerance == 1.0

        def placed_on_estimates() -> bool:
            stamped = []
            for tf in list(tfs):
                (tr,) = tf.transforms
                assert (tr.header.frame_id, tr.child_frame_id) == ("map", "odom")
                corr = (
                    tr.transform.translation.x,
                    tr.transform.translation.y,
                    convert.yaw_of(tr.transform.rotation),
                )
                stamped.append((convert.stamp_seconds(tr.header.stamp), corr))
            for m in poses[-20:]:
                t = convert.stamp_seconds(m.header.stamp)
                est = convert.planar(m.pose.pose)
                placed = [
                    convert.compose(c, odom_poses[round(t, 6)])
                    for st, c in stamped
                    if st >= t + tolerance - 1e-6
                ]
                if not any(p == pytest.approx(est, abs=1e-6) for p in placed):
                    return False
            return True

        # the last estimates' transforms may come after their poses (other publishers)
        wait_for(placed_on_estimates, what="each estimate's map → odom")
        # RViz's "2D Pose Estimate": an initialpose from the SDK relocalizes the robot
        rviz = lib.ROS2Publisher(
            "/robot1/initialpose", it.POSE_WITH_COVARIANCE_STAMPED, node_name="rviz2", **common
        )
        ends.append(rviz)
        truth = tuple(world.groundtruth.poses[STEPS - 1])
        ip = convert.pose_with_covariance_stamped(last, "map", truth, np.diag([0.01, 0.01, 0.005]))
        rviz.publish(header=ip.header, pose=ip.pose)
        wait_for(lambda: adapter.initial_poses == 1, what="the initial pose applied")
        # the SDK's graph discovery parses the adapter's tokens
        topics = dict(
            lib.get_topic_names_and_types(
                domain_id=0, router_ip="127.0.0.1", router_port=port, timeout=2.0
            )
        )
        assert topics["/robot1/amcl_pose"] == [it.POSE_WITH_COVARIANCE_STAMPED]
        assert topics["/robot1/particle_cloud"] == [it.PARTICLE_CLOUD]
        assert topics["/robot1/tf"] == [it.TF_MESSAGE]  # nav2 bringup's <ns>/tf
        assert topics["/robot1/initialpose"] == [it.POSE_WITH_COVARIANCE_STAMPED]
        assert topics["/robot1/landmarks"] == [it.LANDMARK_READINGS]
    finally:
        for end in ends:
            end.close()
        adapter.close()
        bus.close()
        service.stop()
        store.close()
