"""8 MiB payloads on the robots' keys against a real server process (real router): each is
dropped by the bus before decoding, counted as rejected ``oversize`` by topic, and the
server's memory does not grow with them: RSS after 60 of them stays within +20 MB of its
value after the warm-up (which, with a few big payloads, lets zenoh's own receive buffers
reach their size)."""

from __future__ import annotations

import re
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from beaconloc.stack import LocalStack
from server.bus.zenoh_bus import ZenohBus
from server.protocol.keys import Keys
from tests.support import wait_for

pytestmark = pytest.mark.slow

KEYS = Keys()
BIG = 8 << 20
TOPICS = ("odom", "landmarks", "beacons", "features")


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def _rejected(stack: LocalStack) -> Counter[tuple[str, str]]:
    with urllib.request.urlopen(f"{stack.base}/metrics", timeout=10) as resp:
        text = resp.read().decode()
    pattern = r'^beaconloc_messages_rejected_total\{reason="([^"]+)",kind="([^"]+)"\} (\d+)$'
    return Counter({(m[1], m[2]): int(m[3]) for m in re.finditer(pattern, text, re.M)})


def test_big_payloads_are_dropped_before_decoding_and_memory_stays_flat(
    stack: LocalStack,
) -> None:
    stack.extra_env.update({"BEACONLOC_VIEWER": "false", "BEACONLOC_LOG_LEVEL": "INFO"})
    stack.start_router()
    stack.start_server()
    pid = stack.procs["server"].pid
    rng = np.random.default_rng(11)
    fuzzer = ZenohBus.open(connect=[stack.endpoint])
    expected: Counter[tuple[str, str]] = Counter()

    def send(n: int, size: int) -> None:
        for i in range(n):
            topic = TOPICS[i % len(TOPICS)]
            fuzzer.publish(KEYS.robot(f"r{i % 2 + 1}", topic), rng.bytes(size))
            reason = "oversize" if size > (1 << 20) else "malformed"
            expected[reason, topic if reason == "oversize" else "undecodable"] += 1

        def counted() -> bool:
            got = _rejected(stack)
            oversize = {k: v for k, v in got.items() if k[0] == "oversize"}
            malformed = sum(v for k, v in got.items() if k[0] == "malformed")
            want = {k: v for k, v in expected.items() if k[0] == "oversize"}
            n_malformed = sum(v for k, v in expected.items() if k[0] == "malformed")
            return oversize == want and malformed == n_malformed

        wait_for(counted, 300.0, f"the server to count {expected}")

    try:
        send(200, 64)  # warm-up: small junk (undecodable or invalid), then a few big ones
        send(8, BIG)
        warm = _rss_mb(pid)
        send(60, BIG)
        after = _rss_mb(pid)
    finally:
        fuzzer.close()
    got = _rejected(stack)
    print(f"server RSS {warm:.1f} MB after the warm-up, {after:.1f} MB after 60 x 8 MiB")
    assert {k: v for k, v in got.items() if k[0] == "oversize"} == {
        ("oversize", t): 68 // len(TOPICS) for t in TOPICS
    }
    # Never decoded: the 468 MiB of junk add nothing to the malformed counts.
    assert sum(v for k, v in got.items() if k[0] == "malformed") == 200
    assert after - warm <= 20.0, (warm, after)
    assert stack.procs["server"].poll() is None, stack.log("server")
    log = stack.log("server")
    assert "rejected oversize/odom" in (stack.tmp / "server.log").read_text(), log
