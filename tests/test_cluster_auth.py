"""The cluster key (server.protocol.cluster_auth) and what it guards, on the in-memory
bus: membership after a challenge, signed pose reports, bounded epochs, command nonces,
and the rule that a cluster without a key refuses to run unless its bus is trusted.
tests/integration/test_cluster_attacks.py runs the same attacks on real processes."""

from __future__ import annotations

import os
import subprocess
import sys

import msgspec
import numpy as np
import pytest
from pydantic import SecretStr

from beaconloc.runner import check_cluster_settings, cluster_key
from server.bus.base import Sample
from server.bus.forward import FleetCommand, FleetReply
from server.bus.memory import InMemoryBus
from server.bus.shards import Shards, auth_key
from server.protocol.cluster_auth import (
    MAX_CLOCK_SKEW_S,
    ClusterKey,
    NonceCache,
    challenge,
    check_epoch,
    next_epoch,
)
from server.protocol.keys import Keys
from server.protocol.map_events import MapChanged
from server.protocol.messages import PoseReport, f64
from server.settings import Settings
from tests.support import CLUSTER_KEY, wait_for

KEYS = Keys()
KEY = ClusterKey(CLUSTER_KEY)
WRONG = ClusterKey("not-the-cluster-key-at-all")
NOW = 1_766_000_000.0


def shards(bus: InMemoryBus, name: str, **kw: object) -> Shards:
    s = Shards(
        bus,
        KEYS,
        cluster="c",
        instance=name,
        on_gained=lambda _r, _rep: None,
        on_lost=lambda _r: None,
        **kw,  # type: ignore[arg-type]
    )
    s.start(settle_s=0.2)
    return s


def report(**kw: object) -> PoseReport:
    fields: dict[str, object] = {
        "robot_id": "r1",
        "seq": 1,
        "t": 1.0,
        "mean": f64([1.0, 2.0, 0.0]),
        "cov": f64(np.eye(3).reshape(9) * 0.01),
        "position_std": 0.1,
        "heading_std": 0.1,
        "health": "tracking",
        "n_particles": 100,
        "map_id": "m",
        "server_time": NOW,
        "shard": "a",
        "epoch": int(NOW * 1000),
        **kw,
    }
    return PoseReport(**fields)  # type: ignore[arg-type]


# ---------------------------------------------------------------------- the key
def test_a_short_key_is_refused_and_the_key_is_never_printed() -> None:
    with pytest.raises(ValueError, match="at least 16"):
        ClusterKey("short")
    assert CLUSTER_KEY not in repr(KEY)


def test_the_mac_covers_every_field_and_each_type_has_its_own_context() -> None:
    signed = KEY.sign(report())
    assert len(signed.mac) == 32 and KEY.verify(signed) and not WRONG.verify(signed)
    for change in ({"epoch": signed.epoch + 1}, {"shard": "b"}, {"mean": f64([9.0, 2.0, 0.0])}):
        assert not KEY.verify(msgspec.structs.replace(signed, **change)), change
    assert not KEY.verify(report())  # unsigned
    # the same MAC on another message type never verifies
    cmd = FleetCommand(robot_id="r1", op="relocalize", body=b"null", deadline=NOW)
    rep = FleetReply(status=200, body=b"null", mac=KEY.sign(cmd).mac)
    assert not KEY.verify(rep)
    ann = KEY.sign(
        MapChanged(cluster="c", origin="a", map_id="m", revision=1, kind="map_created", t=0.0)
    )
    assert KEY.verify(ann) and not KEY.verify(msgspec.structs.replace(ann, revision=2))


def test_a_challenge_answer_binds_the_cluster_the_member_and_the_challenger() -> None:
    nonce, payload = challenge("a")
    answer = KEY.answer("c", "b", payload)
    assert KEY.check_answer("c", "b", "a", nonce, answer)
    assert not KEY.check_answer("c", "evil", "a", nonce, answer)
    assert not KEY.check_answer("c2", "b", "a", nonce, answer)
    assert not KEY.check_answer("c", "b", "x", nonce, answer)
    assert not KEY.check_answer("c", "b", "a", challenge("a")[0], answer)
    assert not KEY.check_answer("c", "b", "a", nonce, WRONG.answer("c", "b", payload))
    with pytest.raises(ValueError):
        KEY.answer("c", "b", b"\x93garbage")


@pytest.mark.parametrize(
    ("epoch", "server_time", "says"),
    [
        (2**63 - 1, NOW, "epoch"),
        (2**63, NOW, "outside"),
        (-1, NOW, "outside"),
        (int((NOW + MAX_CLOCK_SKEW_S + 5) * 1000), NOW, "epoch"),
        (int(NOW * 1000), NOW + 3600, "server_time"),
        (int(NOW * 1000), float("inf"), "finite"),
    ],
)
def test_epochs_and_times_from_the_future_are_refused(
    epoch: int, server_time: float, says: str
) -> None:
    why = check_epoch(epoch, server_time, NOW)
    assert why is not None and says in why


def test_epochs_within_the_skew_allowance_are_taken_and_never_overflow() -> None:
    assert check_epoch(int((NOW + MAX_CLOCK_SKEW_S - 1) * 1000), NOW + 10, NOW) is None
    assert check_epoch(0, 0.0, NOW) is None
    assert next_epoch(2**63 - 1) == 2**63 - 1 and next_epoch(5) == 6


def test_a_nonce_runs_once_memory_is_bounded_and_expired_nonces_go() -> None:
    clock = [NOW]
    cache = NonceCache(capacity=3, clock=lambda: clock[0])
    assert cache.add(b"n1", NOW + 10) is True
    assert cache.add(b"n1", NOW + 10) is False  # a replay
    assert cache.add(b"n2", NOW + 20) and cache.add(b"n3", NOW + 5)
    assert cache.add(b"n4", NOW + 10) is None  # full of live nonces: refused, none forgotten
    assert cache.add(b"n1", NOW + 10) is False
    clock[0] = NOW + 11  # n1 and n3 expired
    assert cache.add(b"n4", NOW + 30) is True  # room again: n1 is gone
    assert cache.add(b"n5", NOW + 30) is True and len(cache) == 3  # n3 too, once needed


# ---------------------------------------------------------------------- membership
def test_only_members_that_prove_the_key_are_counted() -> None:
    hub = InMemoryBus()
    a = shards(hub.peer(), "a", auth=KEY)
    b = shards(hub.peer(), "b", auth=KEY)
    evil_bus = hub.peer()
    fake = evil_bus.liveliness_token(KEYS.cluster_member("c", "zz-fake"))  # a token alone
    guesser = shards(hub.peer(), "guesser", auth=WRONG)  # a token and a wrong key
    # a queryable that answers with what it was sent (the nonce), not with the key's MAC
    echo = evil_bus.queryable_with_payload(
        auth_key(KEYS, "c", "zz-echo"), lambda k, p: [Sample(k, p[-32:])]
    )
    echo_token = evil_bus.liveliness_token(KEYS.cluster_member("c", "zz-echo"))
    try:
        wait_for(lambda: a.members() == ["a", "b"] and b.members() == ["a", "b"], what="a, b")
        wait_for(lambda: a.refused_members >= 3 and b.refused_members >= 3, what="refusals")
        assert a.members() == ["a", "b"] and b.members() == ["a", "b"]
        assert guesser.members() == ["guesser"]  # it counts nobody either
    finally:
        for d in (echo_token, echo, fake):
            d.close()
        for s in (guesser, b, a):
            s.close()


def test_a_member_that_leaves_while_challenged_is_not_counted() -> None:
    hub = InMemoryBus()
    a = shards(hub.peer(), "a", auth=KEY)
    b = shards(hub.peer(), "b", auth=KEY)
    wait_for(lambda: a.members() == ["a", "b"], what="b counted")
    b.close()
    wait_for(lambda: a.members() == ["a"], what="b gone")
    a.close()


def test_without_a_key_an_untrusted_server_counts_no_other_member() -> None:
    hub = InMemoryBus()
    a = shards(hub.peer(), "a", trusted=False)
    b = shards(hub.peer(), "b", trusted=False)
    try:
        wait_for(lambda: a.refused_members == 1 and b.refused_members == 1, what="refusals")
        assert a.members() == ["a"] and b.members() == ["b"]
        assert a.owns("r1") and b.owns("r1")  # each keeps every robot, as alone
    finally:
        b.close()
        a.close()


def test_without_a_key_a_trusted_bus_counts_tokens_as_before() -> None:
    hub = InMemoryBus()
    a = shards(hub.peer(), "a")
    token = hub.peer().liveliness_token(KEYS.cluster_member("c", "b"))
    try:
        wait_for(lambda: a.members() == ["a", "b"], what="b counted on its token")
    finally:
        token.close()
        a.close()


# ---------------------------------------------------------------------- pose reports
def test_only_signed_reports_from_the_present_count() -> None:
    hub = InMemoryBus()
    a = shards(hub.peer(), "a", auth=KEY, clock=lambda: NOW)
    try:
        assert a.owns("r1")
        mine = a.epoch("r1")
        top = 2**63 - 1
        assert a.on_pose(report(shard="evil", epoch=top)) == "unsigned"
        assert a.on_pose(WRONG.sign(report(shard="evil", epoch=top))) == "forged"
        why = a.on_pose(KEY.sign(report(shard="evil", epoch=top)))
        assert why is not None and "epoch" in why
        why = a.on_pose(KEY.sign(report(shard="a", server_time=NOW + 3600)))
        assert why is not None and "server_time" in why
        assert a.report("r1") is None and a.epoch("r1") == mine and a.refused_reports == 4
        later = KEY.sign(report(shard="b", epoch=mine + 5))  # a real member ahead of us
        assert a.on_pose(later) is None
        assert a.report("r1") == later and a.epoch("r1") == mine + 6
    finally:
        a.close()


def test_without_a_key_reports_are_taken_unsigned_but_still_bounded() -> None:
    hub = InMemoryBus()
    a = shards(hub.peer(), "a", clock=lambda: NOW)
    try:
        assert a.on_pose(report()) is None
        assert a.on_pose(report(epoch=2**63 - 1)) is not None
    finally:
        a.close()


# ---------------------------------------------------------------------- the settings
def test_the_demo_and_a_lone_sqlite_server_need_no_key() -> None:
    assert check_cluster_settings(Settings()) is None
    assert cluster_key(Settings()) is None
    assert cluster_key(Settings(cluster_key=SecretStr(""))) is None  # compose's empty default


def test_a_postgresql_server_without_a_key_is_refused_unless_the_bus_is_trusted() -> None:
    url = SecretStr("postgresql://u@db:5432/fleet")
    why = check_cluster_settings(Settings(db_url=url))
    assert why is not None and "BEACONLOC_CLUSTER_KEY" in why and "BEACONLOC_TRUSTED_BUS" in why
    assert check_cluster_settings(Settings(db_url=url, trusted_bus=True)) is None
    assert check_cluster_settings(Settings(db_url=url, cluster_key=SecretStr(CLUSTER_KEY))) is None
    why = check_cluster_settings(Settings(cluster_key=SecretStr("short")))
    assert why is not None and "at least 16" in why


def test_the_server_process_refuses_to_start_saying_why(tmp_path) -> None:
    env = {
        **os.environ,
        "BEACONLOC_DB_URL": "postgresql://u@127.0.0.1:1/fleet",
        "BEACONLOC_CLUSTER_KEY": "",
        "BEACONLOC_TRUSTED_BUS": "0",
        "BEACONLOC_CONFIG_FILE": "",
    }
    proc = subprocess.run(
        [sys.executable, "-m", "beaconloc", "server"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "BEACONLOC_CLUSTER_KEY" in proc.stderr and "BEACONLOC_TRUSTED_BUS" in proc.stderr
