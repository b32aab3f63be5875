"""Zenoh fuzz: over 10,000 malformed payloads (a few of 8 MiB, over the bus's payload cap)
on robot keys while two real simulated robots localize through a real router and a real
server process.

The server must stay up, count every bad message that reached it in ``/metrics`` by
reason and kind (exactly), log each kind once per 10 s at most, and the real robots'
localization must not change: no fuzz message reaches their filters (their session
counters say so) and their error against the truth stays where it was.
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections import Counter

import msgspec
import numpy as np
import pytest

from beaconloc.demo import register_world
from beaconloc.http_client import http
from beaconloc.stack import LocalStack
from server.bus.keyexpr import intersects
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from server.protocol.messages import (
    MAX_READINGS,
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    PoseReport,
    ProtocolError,
    Truth,
    decode,
    encode,
    f64,
    f64_array,
    i64,
)
from server.protocol.topics import INPUT_TOPICS
from tests.support import WAIT_S, wait_for

pytestmark = pytest.mark.slow

KEYS = Keys()
ROBOTS = ("r1", "r2")
N_FUZZ = 10_500
RANDOM = ("malformed", "*")
WILD_KEYS = (
    "beaconloc/robot//odom",
    "/beaconloc/robot/r1/odom",
    "beaconloc/robot/*/odom",
    "beaconloc/robot/**",
    "beaconloc/robot/r1/$*",
    "beaconloc/**/odom",
)  # random bytes: undecodable or well-formed but wrong fields


def _fuzz_cases(
    rng: np.random.Generator, n: int, now: dict[str, float]
) -> list[tuple[str, bytes, tuple[str, str]]]:
    """(key, payload, expected (reason, kind)) — every one bad, every one on a key the
    server subscribes to."""
    out: list[tuple[str, bytes, tuple[str, str]]] = []
    raw = msgspec.msgpack.encode
    topics = ("odom", "landmarks", "beacons")
    for i in range(n):
        rid = ROBOTS[i % 2]
        topic = topics[int(rng.integers(3))]
        key = KEYS.robot(rid, topic)
        seq = int(rng.integers(0, 1 << 40))
        t_real = now[rid] + float(rng.uniform(-5, 5))  # a time on the robot's own clock
        base = {"robot_id": rid, "seq": seq, "t": t_real}
        kind = i % 14
        if kind == 0:
            out.append((key, rng.bytes(int(rng.integers(0, 200))), RANDOM))
        elif kind == 1:
            good = encode(Odometry(**base, dx=0.01, dy=0.0, dtheta=0.0))
            out.append((key, good[: int(rng.integers(0, len(good)))], ("malformed", "undecodable")))
        elif kind == 2:
            msg = {**base, "v": int(rng.choice([0, 2, 99, -1])), "dx": 0, "dy": 0, "dtheta": 0}
            out.append((KEYS.robot(rid, "odom"), raw(msg), ("malformed", "bad_version")))
        elif kind == 3:
            bad = float(rng.choice([math.nan, math.inf, -math.inf]))
            msg = Odometry(**base, dx=bad, dy=0.0, dtheta=0.0)
            out.append((KEYS.robot(rid, "odom"), encode(msg), ("malformed", "non_finite")))
        elif kind == 4:
            r = f64([1.0, math.nan, 2.0])
            msg = LandmarkObservations(
                **base, ids=i64([0, 1, 2]), ranges=r, bearings=f64([0.0] * 3)
            )
            out.append((KEYS.robot(rid, "landmarks"), encode(msg), ("malformed", "non_finite")))
        elif kind == 5:
            k = MAX_READINGS + int(rng.integers(1, 50))
            msg = LandmarkObservations(
                **base, ids=i64(np.zeros(k)), ranges=f64(np.ones(k)), bearings=f64(np.zeros(k))
            )
            out.append(
                (KEYS.robot(rid, "landmarks"), encode(msg), ("malformed", "too_many_readings"))
            )
        elif kind == 6:  # a huge array: 512 KiB of ranges for three ids
            msg = LandmarkObservations(
                **base, ids=i64([0, 1, 2]), ranges=b"\x00" * (1 << 19), bearings=f64([0.0] * 3)
            )
            if i % 1400 == 6:  # 8 MiB: over the bus's payload cap, dropped before decoding
                out.append((key, rng.bytes(8 << 20), ("oversize", topic)))
            elif i % 140 == 6:  # a few of these (they are large); the rest short
                out.append(
                    (KEYS.robot(rid, "landmarks"), encode(msg), ("malformed", "length_mismatch"))
                )
            else:
                short = LandmarkObservations(
                    **base, ids=i64([0, 1]), ranges=f64([1.0]), bearings=f64([0.0, 0.0])
                )
                out.append(
                    (KEYS.robot(rid, "landmarks"), encode(short), ("malformed", "length_mismatch"))
                )
        elif kind == 7:
            n_ids = int(rng.integers(1, 5))
            msg = BeaconObservations(**base, ids=["b0"] * n_ids, rssi=f64([-50.0] * (n_ids + 1)))
            out.append((KEYS.robot(rid, "beacons"), encode(msg), ("malformed", "length_mismatch")))
        elif kind == 8:
            far = float(rng.choice([1.0, -1.0])) * float(10 ** rng.uniform(4, 15))
            msg = Odometry(**{**base, "t": t_real + far}, dx=0.0, dy=0.0, dtheta=0.0)
            out.append(
                (
                    KEYS.robot(rid, "odom"),
                    encode(msg),
                    ("clock_jump", "forward" if far > 0 else "backward"),
                )
            )
        elif kind == 9:
            far = float(rng.choice([1.0, -1.0])) * float(10 ** rng.uniform(4, 15))
            msg = LandmarkObservations(
                **{**base, "t": t_real + far}, ids=i64([0]), ranges=f64([2.0]), bearings=f64([0.1])
            )
            out.append(
                (
                    KEYS.robot(rid, "landmarks"),
                    encode(msg),
                    ("clock_jump", "forward" if far > 0 else "backward"),
                )
            )
        elif kind == 10:  # over the 5 m step, under the decoder's 10 km cap
            msg = Odometry(**base, dx=float(rng.uniform(10, 1e4)), dy=0.0, dtheta=0.0)
            out.append((KEYS.robot(rid, "odom"), encode(msg), ("implausible", "odometry_step")))
        elif kind == 11:  # an unknown robot: valid messages, but the server is full
            ghost = f"ghost-{int(rng.integers(20))}"
            msg = Odometry(robot_id=ghost, seq=seq, t=t_real, dx=0.0, dy=0.0, dtheta=0.0)
            out.append((KEYS.robot(ghost, "odom"), encode(msg), ("robot_limit", "odom")))
        elif kind == 12:  # a message claiming another robot's id
            msg = Odometry(**{**base, "robot_id": "intruder"}, dx=0.0, dy=0.0, dtheta=0.0)
            out.append((KEYS.robot(rid, "odom"), encode(msg), ("robot_id_mismatch", "odom")))
        else:  # a key whose robot chunk is not a valid id
            bad_id = ["r.1", "r%1", "x" * 80, "r1 ", "é"][int(rng.integers(5))]
            msg = Odometry(**base, dx=0.0, dy=0.0, dtheta=0.0)
            out.append((f"beaconloc/robot/{bad_id}/odom", encode(msg), ("bad_key", "robot_key")))
    return out


def _metrics(stack: LocalStack) -> dict[tuple[str, str], int]:
    import urllib.request

    with urllib.request.urlopen(f"{stack.base}/metrics", timeout=WAIT_S) as resp:
        text = resp.read().decode()
    out = {}
    for m in re.finditer(
        r'^beaconloc_messages_rejected_total\{reason="([^"]+)",kind="([^"]+)"\} (\d+)$', text, re.M
    ):
        out[m.group(1), m.group(2)] = int(m.group(3))
    return out


def _robot(stack: LocalStack, rid: str) -> dict:
    status, body = http("GET", f"{stack.api}/robots/{rid}")
    assert status == 200, body
    return body


def test_fuzzing_the_bus_harms_no_one(stack: LocalStack) -> None:
    stack.extra_env.update(
        {"BEACONLOC_MAX_ROBOTS": "2", "BEACONLOC_VIEWER": "false", "BEACONLOC_LOG_LEVEL": "INFO"}
    )
    stack.start_router()
    stack.start_server()
    register_world(stack.api, 20, 6)
    truths: dict[tuple[str, float], np.ndarray] = {}
    poses: dict[tuple[str, float], tuple[float, np.ndarray]] = {}
    lock = threading.Lock()

    def on_truth(sample) -> None:
        try:
            m = decode(Truth, sample.payload)
        except ProtocolError:
            return
        with lock:
            truths[m.robot_id, round(m.t, 6)] = np.array([m.x, m.y])

    def on_pose(sample) -> None:
        try:
            m = decode(PoseReport, sample.payload)
        except ProtocolError:  # the fuzzer's wildcard puts reach this subscriber too
            return
        with lock:
            poses[m.robot_id, round(m.t, 6)] = (time.monotonic(), f64_array("mean", m.mean)[:2])

    bus = ZenohBus.open(connect=[stack.endpoint])
    fuzzer = ZenohBus.open(connect=[stack.endpoint])
    subs = [
        bus.subscribe(KEYS.all_robots("truth"), on_truth),
        bus.subscribe(KEYS.all_robots("pose"), on_pose),
    ]
    try:
        stack.start("robots", "robots", "--count", "2", "--connect", stack.endpoint, "--rate", "1")

        def matched_since(r: str, t0: float) -> list[tuple[float, float]]:
            """(arrival, error) of ``r``'s poses that arrived since ``t0``, oldest first."""
            with lock:
                return sorted(
                    (seen, float(np.hypot(*(mean - truths[rr, t]))))
                    for (rr, t), (seen, mean) in poses.items()
                    if rr == r and seen >= t0 and (rr, t) in truths
                )

        # converge, then a clean window: 8 s at 10 steps/s, however long that takes here
        wait_for(
            lambda: all(len(matched_since(r, -math.inf)) >= 80 for r in ROBOTS),
            3 * WAIT_S,
            lambda: f"80 matched poses of each robot: {stack.log('server')}",
            every=0.2,
        )
        fuzz_start = time.monotonic()
        before = {r: _robot(stack, r)["counters"] for r in ROBOTS}
        assert _metrics(stack) == {}, "rejections before the fuzz"

        clocks = {r: http("GET", f"{stack.api}/robots/{r}/pose")[1]["t"] for r in ROBOTS}
        cases = _fuzz_cases(np.random.default_rng(20261215), N_FUZZ, clocks)
        for key, payload, _ in cases:
            fuzzer.publish(key, payload)
        # Bad key expressions: Zenoh refuses malformed ones at the source; wildcard puts
        # are legal in Zenoh and fan out to every subscription they intersect, so they
        # reach the server once per input subscription (and must be counted there).
        refused, wild, wild_poses = 0, Counter(), 0
        for key in WILD_KEYS:
            try:
                fuzzer.session.put(key, b"x")
            except Exception:  # zenoh.ZError: not a key expression
                refused += 1
                continue
            for topic in INPUT_TOPICS:
                if intersects(key, KEYS.all_robots(topic)):
                    wild["bad_key", "robot_key"] += 1
            if intersects(key, KEYS.all_robots("pose")):  # the bridge's pose-report cache
                wild_poses += 1
        assert refused >= 2, refused
        fuzz_end = time.monotonic()
        # the window after: 6 s of poses at 10 steps/s, however long that takes here
        wait_for(
            lambda: all(len(matched_since(r, fuzz_end)) >= 60 for r in ROBOTS),
            3 * WAIT_S,
            "60 matched poses of each robot after the fuzz",
            every=0.2,
        )

        expected = Counter(exp for _, _, exp in cases) + wild
        n_random = expected.pop(RANDOM)
        n_sent = len(cases) + sum(wild.values()) + wild_poses
        deadline = time.monotonic() + WAIT_S
        while True:
            got = _metrics(stack)
            total = sum(got.values())
            if total >= n_sent or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert stack.procs["server"].poll() is None, stack.log("server")
        assert http("GET", f"{stack.base}/readyz")[0] == 200
        assert total == n_sent, (total, n_sent, got)
        # A wildcard put onto the pose topic is a forged pose report: dropped, counted.
        assert sum(n for (reason, _), n in got.items() if reason == "bad_pose_report") == (
            wild_poses
        ), (wild_poses, got)
        for key, n in expected.items():
            if key == ("malformed", "undecodable"):
                continue  # random bytes land here too
            assert got.get(key, 0) == n, (key, got.get(key), n)
        random_kinds = got.get(("malformed", "undecodable"), 0) + got.get(
            ("malformed", "invalid_field"), 0
        )
        assert random_kinds == n_random + expected[("malformed", "undecodable")]

        # Logged once per kind per 10 s at most, and every kind at least once.
        log = (stack.tmp / "server.log").read_text(errors="replace")
        lines = Counter(re.findall(r"WARNING beaconloc\.service: rejected (\w+/\w+):", log))
        assert set(lines) == {f"{r}/{k}" for r, k in got}, lines
        limit = math.ceil((time.monotonic() - fuzz_start) / 10.0) + 1
        assert max(lines.values()) <= limit, lines

        # The robots' filters never saw a fuzz message, and their error did not move.
        for r in ROBOTS:
            c = _robot(stack, r)["counters"]
            assert c["duplicates"] == 0 and c["out_of_order"] == 0, c
            # Under the flood a frame may wait past hold_s and go without its beacons; the
            # beacon message is then late. That is load, not fuzz content: it is bounded
            # by the frames released incomplete.
            assert c["late_observations"] <= c["incomplete_frames"], c
            print(f"{r}: frames released incomplete under the flood: {c['incomplete_frames']}")
            assert c["clock_resets"] == 0, c
            assert c["clock_jumps"] == sum(
                n
                for (key, _, exp) in cases
                if exp[0] == "clock_jump" and f"/{r}/" in key
                for n in [1]
            )
            assert c["applied_frames"] > before[r]["applied_frames"] + 50, (c, before[r])
        for r in ROBOTS:
            before_fuzz = [e for seen, e in matched_since(r, -math.inf) if seen < fuzz_start]
            clean = before_fuzz[-60:]  # the last 6 s (at 10 steps/s) before the fuzz
            during = [e for seen, e in matched_since(r, fuzz_start) if seen <= fuzz_end]
            fuzzed = during + [e for _, e in matched_since(r, fuzz_end)][:60]  # and 6 s after
            assert len(clean) > 30 and len(fuzzed) > 30, (r, len(clean), len(fuzzed))
            print(
                f"{r}: mean error {np.mean(clean):.3f} m before, {np.mean(fuzzed):.3f} m during "
                f"and after {len(cases)} fuzz messages in {fuzz_end - fuzz_start:.1f} s"
            )
            assert np.mean(fuzzed) <= 0.15, (r, np.mean(fuzzed))
            assert np.mean(fuzzed) <= np.mean(clean) + 0.05, (r, np.mean(clean), np.mean(fuzzed))
    finally:
        for s in subs:
            s.close()
        fuzzer.close()
        bus.close()
