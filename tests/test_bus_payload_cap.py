"""Payload caps on the bus: a sample over the bus's ``max_payload_bytes`` is dropped by the
subscription before its payload is copied (Zenoh) or reaches the callback, and reported to
``on_oversize``; the bridge counts it as rejected ``oversize`` and never queues it. The
default cap is well above the largest valid message."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import pytest

from server.bus.bridge import BusBridge
from server.bus.memory import InMemoryBus
from server.bus.zenoh_bus import ZenohBus
from server.protocol import bounds
from server.protocol.keys import Keys
from server.protocol.messages import (
    DESCRIPTOR_SIZE,
    MAX_FEATURES,
    MAX_READINGS,
    BeaconObservations,
    LandmarkObservations,
    LaserScan,
    VisualFeatures,
    encode,
    f32,
    f64,
    i64,
)
from server.settings import Settings
from tests.test_bus import Inbox, router, sync, wait_for

__all__ = ["router"]  # the fixture, shared with tests/test_bus.py

CAP = 1000
KEYS = Keys()


@pytest.fixture(params=["memory", "zenoh"])
def capped(request: pytest.FixtureRequest) -> tuple[Any, Any]:
    """(publisher, subscriber bus with a CAP-byte payload cap)."""
    if request.param == "memory":
        pub = InMemoryBus()
        sub = pub.peer(max_payload_bytes=CAP)
    else:
        endpoint = request.getfixturevalue("router")
        pub = ZenohBus.open([endpoint])
        request.addfinalizer(pub.close)
        sub = ZenohBus.open([endpoint], max_payload_bytes=CAP)
    request.addfinalizer(sub.close)
    request.addfinalizer(pub.close)
    return pub, sub


def test_a_payload_over_the_cap_is_dropped_and_reported(capped: tuple[Any, Any]) -> None:
    pub, sub = capped
    got = Inbox()
    oversize: list[tuple[str, int]] = []
    lock = threading.Lock()

    def on_oversize(key: str, size: int) -> None:
        with lock:
            oversize.append((key, size))

    sub.subscribe("cap/**", got, on_oversize=on_oversize)
    plain = Inbox()
    sub.subscribe("cap/**", plain)  # no handler: dropped all the same, quietly
    sync(pub, sub)
    pub.publish("cap/big", b"x" * (CAP + 1))
    pub.publish("cap/huge", b"y" * (8 << 20))
    pub.publish("cap/fits", b"z" * CAP)
    assert wait_for(lambda: len(got.items) == 1 and len(plain.items) == 1, 30.0)
    assert [(s.key, len(s.payload)) for s in got.items] == [("cap/fits", CAP)]
    assert [s.key for s in plain.items] == ["cap/fits"]
    assert wait_for(lambda: len(oversize) == 2, 30.0)
    assert oversize == [("cap/big", CAP + 1), ("cap/huge", 8 << 20)]
    assert sub.dropped_oversize == 4  # two samples, each dropped by two subscriptions


class _Service:
    """What the bridge calls on the service, recorded."""

    def __init__(self) -> None:
        self.ingested: list[tuple[str, str, int]] = []
        self.rejected: list[tuple[str, str, str]] = []

    def ingest(self, robot_id: str, topic: str, payload: bytes) -> None:
        self.ingested.append((robot_id, topic, len(payload)))

    def reject(self, reason: str, kind: str, detail: str) -> None:
        self.rejected.append((reason, kind, detail))

    def add_listener(self, callback: object) -> None:
        pass

    def robot_liveliness(self, robot_id: str, alive: bool) -> None:
        pass

    def robot_ids(self) -> list[str]:
        return []


def _largest_valid_messages() -> dict[str, bytes]:
    k = MAX_READINGS
    longest_ids = [f"b{i:063d}" for i in range(k)]  # ids of the longest allowed length
    return {
        "landmarks": encode(
            LandmarkObservations(
                robot_id="r" * 64,
                seq=2**62,
                t=1e9,
                ids=i64(np.arange(k)),
                ranges=f64(np.ones(k)),
                bearings=f64(np.zeros(k)),
            )
        ),
        "beacons": encode(
            BeaconObservations(
                robot_id="r" * 64, seq=2**62, t=1e9, ids=longest_ids, rssi=f64(np.ones(k))
            )
        ),
        "features": encode(
            VisualFeatures(
                robot_id="r" * 64,
                seq=2**62,
                t=1e9,
                points=np.zeros((MAX_FEATURES, 3), "<f4").tobytes(),
                descriptors=np.zeros((MAX_FEATURES, DESCRIPTOR_SIZE), np.uint8).tobytes(),
            )
        ),
        "scan": encode(
            LaserScan(
                robot_id="r" * 64,
                seq=2**62,
                t=1e9,
                ranges=f32(np.ones(bounds.MAX_SCAN_BEAMS)),
                angle_min=-np.pi,
                angle_increment=2 * np.pi / bounds.MAX_SCAN_BEAMS,
                range_min=0.0,
                range_max=bounds.MAX_SCAN_RANGE_M,
                sensor_x=0.0,
                sensor_y=0.0,
                sensor_theta=0.0,
            )
        ),
    }


def test_the_bridge_counts_oversize_and_never_queues_it_and_valid_messages_fit() -> None:
    cap = Settings().zenoh_max_payload_bytes
    largest = _largest_valid_messages()
    assert max(len(b) for b in largest.values()) * 2 < cap, {k: len(b) for k, b in largest.items()}
    server_bus = InMemoryBus(max_payload_bytes=cap)
    robot_bus = server_bus.peer()
    service = _Service()
    bridge = BusBridge(server_bus, service, keys=KEYS, instance="test")  # type: ignore[arg-type]
    try:
        for topic, payload in largest.items():
            robot_bus.publish(KEYS.robot("r1", topic), payload)
        robot_bus.publish(KEYS.robot("r1", "odom"), b"\x00" * (8 << 20))
        robot_bus.publish(KEYS.robot("r2", "features"), b"\x00" * (cap + 1))
    finally:
        bridge.close()
        robot_bus.close()
        server_bus.close()
    assert service.ingested == [("r1", t, len(b)) for t, b in largest.items()]
    assert [(r, k) for r, k, _ in service.rejected] == [
        ("oversize", "odom"),
        ("oversize", "features"),
    ]
    assert f"payload of {8 << 20} bytes" in service.rejected[0][2]
    assert "beaconloc/robot/r1/odom" in service.rejected[0][2]
