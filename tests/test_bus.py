"""The bus: one behavioural suite run against InMemoryBus and a real ZenohBus pair (two
client sessions on an in-process router), plus key-expression matching."""

from __future__ import annotations

import itertools
import json
import logging
import socket
import threading
import time
import uuid
from collections.abc import Iterator

import pytest
import zenoh

from server.bus import Bus, PublisherOptions, Sample
from server.bus import keyexpr as kx
from server.bus.memory import InMemoryBus
from server.bus.router import DEFAULT_LISTEN, ENV_LISTEN, listen_endpoints, run_router
from server.bus.zenoh_bus import ZenohBus, zenoh_config
from tests.support import WAIT_S, wait_for

AnyBus = InMemoryBus | ZenohBus
WAIT = WAIT_S  # the longest any poll waits; normally a few milliseconds


def sync(publisher: Bus, subscriber: Bus) -> None:
    """Wait until what ``subscriber`` declared so far is routed to ``publisher``'s samples.

    Zenoh propagates declarations asynchronously, in order: once a probe subscriber
    declared last receives a probe, the earlier declarations are in place too.
    """
    key = f"test/sync/{uuid.uuid4().hex}"
    seen = threading.Event()
    probe = subscriber.subscribe(key, lambda _s: seen.set())
    try:
        deadline = time.monotonic() + WAIT
        while not seen.is_set():
            assert time.monotonic() < deadline, "subscription never propagated"
            publisher.publish(key, b"")
            seen.wait(0.01)
    finally:
        probe.close()


class Inbox:
    """A thread-safe list of what a callback received."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[Sample] = []

    def __call__(self, sample: Sample) -> None:
        with self._lock:
            self._items.append(sample)

    @property
    def items(self) -> list[Sample]:
        with self._lock:
            return list(self._items)

    def seen_keys(self) -> list[str]:
        return [s.key for s in self.items]

    def wait_count(self, n: int) -> list[Sample]:
        wait_for(lambda: len(self.items) >= n, what=lambda: f"{n} samples (got {self.seen_keys()})")
        return self.items


class Events:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._items: list[tuple[str, bool]] = []

    def __call__(self, key: str, alive: bool) -> None:
        with self._lock:
            self._items.append((key, alive))

    @property
    def items(self) -> list[tuple[str, bool]]:
        with self._lock:
            return list(self._items)

    def wait_for(self, event: tuple[str, bool]) -> None:
        wait_for(lambda: event in self.items, what=lambda: f"{event} (got {self.items})")


# -- fixtures -------------------------------------------------------------------------------


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


@pytest.fixture(scope="module")
def router() -> Iterator[str]:
    """A zenoh router on a free port of 127.0.0.1, in a background thread."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop, opened = threading.Event(), threading.Event()
    failure: list[BaseException] = []

    def serve() -> None:
        try:
            run_router([endpoint], stop=stop, on_open=lambda _eps: opened.set())
        except BaseException as err:  # reported by the fixture
            failure.append(err)
            opened.set()

    thread = threading.Thread(target=serve, name="test-router", daemon=True)
    thread.start()
    assert opened.wait(10), "router did not open"
    assert not failure, failure
    yield endpoint
    stop.set()
    thread.join(5)
    assert not thread.is_alive(), "router thread did not stop"


@pytest.fixture(params=["memory", "zenoh"])
def pair(request: pytest.FixtureRequest) -> tuple[AnyBus, AnyBus]:
    """Two buses that see each other: (a, b)."""
    a: AnyBus
    b: AnyBus
    if request.param == "memory":
        a = InMemoryBus()
        b = a.peer()
    else:
        endpoint = request.getfixturevalue("router")
        a = ZenohBus.open([endpoint])
        request.addfinalizer(a.close)  # closing twice is fine
        b = ZenohBus.open([endpoint])
    request.addfinalizer(a.close)
    request.addfinalizer(b.close)
    return a, b


# -- behaviour shared by both buses -----------------------------------------------------------


def test_wildcard_subscription_gets_matching_keys_only(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    every_odom, r2_odom, poses, everything = Inbox(), Inbox(), Inbox(), Inbox()
    b.subscribe("beaconloc/robot/*/odom", every_odom)
    b.subscribe("beaconloc/robot/r2/odom", r2_odom)
    b.subscribe("beaconloc/robot/*/pose", poses)
    b.subscribe("beaconloc/**", everything)
    sync(a, b)
    received0 = b.received
    published0 = a.published

    enc = "application/msgpack;beaconloc.Odometry/1"
    a.publish("beaconloc/robot/r1/odom", b"\x00one\xff", encoding=enc)
    a.publish("beaconloc/robot/r2/odom", b"two", encoding=enc)
    a.publish("beaconloc/robot/r1/landmarks", b"lm")
    a.publish("beaconloc/robot/r1/odom/extra", b"deeper")  # * is exactly one chunk
    a.publish("other/robot/r1/odom", b"elsewhere")
    # End markers: once each subscriber has its marker, it has everything before it.
    a.publish("beaconloc/robot/zz/odom", b"end")
    a.publish("beaconloc/robot/zz/pose", b"end")

    got = every_odom.wait_count(3)
    assert [(s.key, s.payload, s.encoding) for s in got] == [
        ("beaconloc/robot/r1/odom", b"\x00one\xff", enc),
        ("beaconloc/robot/r2/odom", b"two", enc),
        ("beaconloc/robot/zz/odom", b"end", ""),
    ]
    assert [s.payload for s in r2_odom.wait_count(1)] == [b"two"]
    assert poses.wait_count(1) and poses.seen_keys() == ["beaconloc/robot/zz/pose"]
    assert len(everything.wait_count(6)) == 6
    assert "other/robot/r1/odom" not in everything.seen_keys()
    time.sleep(0.05)  # nothing else trickles in
    assert len(every_odom.items) == 3 and len(r2_odom.items) == 1 and len(poses.items) == 1
    assert a.published - published0 == 7
    assert wait_for(lambda: b.received - received0 == 3 + 1 + 1 + 6)


def test_one_publishers_samples_on_several_subscriptions_arrive_in_publication_order(
    pair: tuple[AnyBus, AnyBus],
) -> None:
    """A robot publishes odom, landmarks and beacons of a step in that order; the server has
    one subscription per topic. Their callbacks must see the samples in publication order
    across the subscriptions (zenoh-python's default runs each subscription's callback on
    a thread of its own, which reordered them under load: a step's beacons handled after
    the next step's odometry, dropped as late)."""
    a, b = pair
    order: list[bytes] = []
    lock = threading.Lock()

    def record(sample: Sample) -> None:
        with lock:
            order.append(sample.payload)

    for topic in ("odom", "landmarks", "beacons"):
        b.subscribe(f"order/robot/r1/{topic}", record)
    sync(a, b)
    sent = []
    for step in range(600):
        for topic in ("odom", "landmarks", "beacons"):
            payload = f"{step}:{topic}".encode()
            a.publish(f"order/robot/r1/{topic}", payload)
            sent.append(payload)
    assert wait_for(lambda: len(order) == len(sent))
    assert order == sent


def test_a_history_subscription_gets_a_cached_publishers_latest_samples_at_once(
    pair: tuple[AnyBus, AnyBus],
) -> None:
    """A publisher with a cache (rmw_zenoh's TRANSIENT_LOCAL) answers a subscription
    declared after its samples with the latest ``cache`` of them, attachments included;
    one declared with ``history`` but no cache behind it, or without ``history``, gets
    nothing old."""
    a, b = pair
    cached = a.declare_publisher("hist/r1/pose", PublisherOptions(cache=2, heartbeat_s=0.5))
    plain = a.declare_publisher("hist/r1/cloud", PublisherOptions(reliable=False, block=False))
    early = Inbox()
    b.subscribe("hist/r1/**", early)
    sync(a, b)
    for i in range(5):
        cached.put(f"pose {i}".encode(), attachment=bytes([i]))
        plain.put(f"cloud {i}".encode())
    # every sample has gone past the router before the late subscriptions are declared
    early.wait_count(10)
    late, live, cloud = Inbox(), Inbox(), Inbox()
    b.subscribe("hist/r1/pose", late, history=2)
    b.subscribe("hist/r1/cloud", cloud, history=2)
    got = late.wait_count(2)
    assert [(s.payload, s.attachment) for s in got] == [(b"pose 3", b"\x03"), (b"pose 4", b"\x04")]
    b.subscribe("hist/r1/pose", live)
    sync(a, b)
    cached.put(b"pose 5")
    plain.put(b"cloud 5")
    assert [s.payload for s in late.wait_count(3)][-1] == b"pose 5"
    assert [s.payload for s in live.wait_count(1)] == [b"pose 5"]
    assert [s.payload for s in cloud.wait_count(1)] == [b"cloud 5"]
    cached.close()
    cached.close()  # idempotent
    with pytest.raises(RuntimeError):
        cached.put(b"after close")


def test_closed_subscription_stops_delivery(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    kept, dropped = Inbox(), Inbox()
    b.subscribe("t/x", kept)
    sub = b.subscribe("t/x", dropped)
    sync(a, b)
    a.publish("t/x", b"1")
    dropped.wait_count(1)
    sub.close()
    sub.close()  # idempotent
    a.publish("t/x", b"2")
    kept.wait_count(2)
    time.sleep(0.05)
    assert [s.payload for s in dropped.items] == [b"1"]


def test_callback_that_raises_does_not_stop_later_deliveries(
    pair: tuple[AnyBus, AnyBus], caplog: pytest.LogCaptureFixture
) -> None:
    a, b = pair
    inbox = Inbox()

    def fragile(sample: Sample) -> None:
        inbox(sample)
        if sample.payload == b"boom":
            raise RuntimeError("boom")

    b.subscribe("t/fragile", fragile)
    sync(a, b)
    with caplog.at_level(logging.ERROR, logger="beaconloc.bus"):
        for payload in (b"boom", b"ok", b"boom", b"still ok"):
            a.publish("t/fragile", payload)
        got = inbox.wait_count(4)

        def logged() -> list[logging.LogRecord]:
            return [r for r in caplog.records if r.name == "beaconloc.bus" and r.exc_info]

        assert wait_for(lambda: len(logged()) == 2)
    assert [s.payload for s in got] == [b"boom", b"ok", b"boom", b"still ok"]
    assert "boom" in logged()[0].getMessage() + repr(logged()[0].exc_info)


def test_queryable_answers_wildcard_get_with_several_replies(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    asked: list[str] = []
    poses = {f"beaconloc/robot/{r}/pose": r.encode() for r in ("r1", "r2")}
    enc = "application/msgpack;beaconloc.PoseReport/1"

    def latest(key_expr: str) -> list[Sample]:
        asked.append(key_expr)
        return [Sample(k, v, enc) for k, v in poses.items() if kx.matches(key_expr, k)]

    b.queryable("beaconloc/robot/*/pose", latest)
    b.queryable("beaconloc/robot/r3/pose", lambda _k: [Sample("beaconloc/robot/r3/pose", b"r3")])

    def wildcard_get() -> list[Sample]:
        return sorted(a.get("beaconloc/robot/*/pose", timeout=WAIT), key=lambda s: s.key)

    assert wait_for(lambda: len(wildcard_get()) == 3)
    assert [(s.key, s.payload, s.encoding) for s in wildcard_get()] == [
        ("beaconloc/robot/r1/pose", b"r1", enc),
        ("beaconloc/robot/r2/pose", b"r2", enc),
        ("beaconloc/robot/r3/pose", b"r3", ""),
    ]
    assert set(asked) == {"beaconloc/robot/*/pose"}

    # A concrete query reaches the wildcard queryable, which sees the concrete key.
    one = a.get("beaconloc/robot/r2/pose", timeout=WAIT)
    assert [s.payload for s in one] == [b"r2"]
    assert asked[-1] == "beaconloc/robot/r2/pose"

    # Nobody answers: an empty list, without waiting for the timeout.
    t0 = time.monotonic()
    assert a.get("beaconloc/robot/*/odom", timeout=WAIT) == []
    assert time.monotonic() - t0 < WAIT / 2


def test_failing_query_handler_does_not_hide_other_replies(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair

    def broken(_key_expr: str) -> list[Sample]:
        raise ValueError("no pose yet")

    b.queryable("q/*/pose", broken)
    b.queryable("q/r1/pose", lambda _k: [Sample("q/r1/pose", b"p"), Sample("elsewhere", b"x")])
    assert wait_for(lambda: [s.payload for s in a.get("q/*/pose", timeout=WAIT)] == [b"p"])


def test_a_queryable_with_workers_replies_off_its_thread_beside_a_slow_query(
    pair: tuple[AnyBus, AnyBus],
) -> None:
    """Zenoh's callback hands each query to a pool thread that replies after the callback
    returned (zenoh-python keeps the Query alive until it is dropped): a fast query is
    answered while a slow one holds a worker; a full pool answers ``busy`` at once."""
    a, b = pair
    gate, started = threading.Event(), threading.Event()

    def handler(key: str, payload: bytes) -> list[Sample]:
        if payload == b"slow":
            started.set()
            assert gate.wait(WAIT)
        return [Sample(key, b"done:" + payload)]

    b.queryable_with_payload(
        "w/q", handler, workers=2, backlog=0, busy=lambda k, _p: [Sample(k, b"busy")]
    )
    assert wait_for(lambda: a.get("w/q", timeout=WAIT, payload=b"ping") != [])
    slow: list[list[Sample]] = []
    t = threading.Thread(target=lambda: slow.append(a.get("w/q", timeout=WAIT, payload=b"slow")))
    t.start()
    try:
        assert started.wait(WAIT)
        assert [s.payload for s in a.get("w/q", timeout=WAIT, payload=b"fast")] == [b"done:fast"]
        started.clear()
        t2 = threading.Thread(target=lambda: a.get("w/q", timeout=WAIT, payload=b"slow"))
        t2.start()
        assert started.wait(WAIT)  # both workers held now
        assert [s.payload for s in a.get("w/q", timeout=WAIT, payload=b"x")] == [b"busy"]
    finally:
        gate.set()
    t.join(WAIT)
    t2.join(WAIT)
    assert [s.payload for s in slow[0]] == [b"done:slow"]


def test_error_replies_are_returned_when_asked_for(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair

    def broken(_key: str, _payload: bytes) -> list[Sample]:
        raise ValueError("no pose yet")

    b.queryable_with_payload("e/q", broken)
    got = wait_for(lambda: a.get("e/q", timeout=WAIT, with_errors=True))
    assert [(s.error, s.key) for s in got] == [(True, "e/q")]
    assert got[0].payload == b"ValueError: no pose yet"
    assert a.get("e/q", timeout=WAIT) == []  # without: logged and left out


def test_liveliness_history_appearance_and_disappearance(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    a.liveliness_token("beaconloc/robot/r1/alive")  # before anyone watches
    a.liveliness_token("beaconloc/server/s1/alive")  # not watched
    events = Events()
    b.watch_liveliness("beaconloc/robot/*/alive", events)
    events.wait_for(("beaconloc/robot/r1/alive", True))

    # From another session, as a robot's token comes: one declared on the watching session
    # itself may reach it twice through Zenoh (locally and back through the router), and
    # under load the second pair came after the first (seen in 2 of 6 loaded runs).
    r2 = a.liveliness_token("beaconloc/robot/r2/alive")
    events.wait_for(("beaconloc/robot/r2/alive", True))
    r2.close()
    events.wait_for(("beaconloc/robot/r2/alive", False))
    r2.close()  # idempotent

    a.close()  # withdraws a's tokens
    events.wait_for(("beaconloc/robot/r1/alive", False))
    time.sleep(0.05)  # room for a stray event to show up (none may)
    assert events.items == [
        ("beaconloc/robot/r1/alive", True),
        ("beaconloc/robot/r2/alive", True),
        ("beaconloc/robot/r2/alive", False),
        ("beaconloc/robot/r1/alive", False),
    ]


def test_liveliness_callback_that_raises_is_contained(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    events = Events()

    def fragile(key: str, alive: bool) -> None:
        events(key, alive)
        raise RuntimeError("watcher bug")

    b.watch_liveliness("l/*", fragile)
    a.liveliness_token("l/1")
    events.wait_for(("l/1", True))
    a.liveliness_token("l/2")
    events.wait_for(("l/2", True))


def test_close_is_idempotent_and_final(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    sub = a.subscribe("t/close", Inbox())
    token = a.liveliness_token("t/token")
    a.publish("t/close", b"x")
    a.close()
    a.close()
    sub.close()  # after the bus: a no-op
    token.close()
    with pytest.raises(RuntimeError, match="closed"):
        a.publish("t/close", b"y")
    with pytest.raises(RuntimeError, match="closed"):
        a.subscribe("t/close", Inbox())
    with pytest.raises(RuntimeError, match="closed"):
        a.get("t/close")
    # The other bus carries on.
    inbox = Inbox()
    b.subscribe("t/still", inbox)
    b.publish("t/still", b"z")
    assert inbox.wait_count(1)[0].payload == b"z"


def test_invalid_key_expressions_are_rejected(pair: tuple[AnyBus, AnyBus]) -> None:
    a, _b = pair
    with pytest.raises(ValueError):
        a.publish("beaconloc/robot/*/odom", b"")  # publishing needs a concrete key
    for bad in ("", "a//b", "/a", "a/", "a*", "a/?x", "a/#", "a/**/**"):
        with pytest.raises(ValueError):
            a.subscribe(bad, Inbox())
    with pytest.raises(ValueError):
        a.get("a//b")


def test_get_passes_selector_parameters_through(pair: tuple[AnyBus, AnyBus]) -> None:
    a, b = pair
    b.queryable("p/*", lambda k: [Sample("p/1", k.encode())])
    assert wait_for(lambda: [s.payload for s in a.get("p/*?since=0", timeout=WAIT)] == [b"p/*"])


# -- the in-memory bus specifically -----------------------------------------------------------


def test_memory_delivery_is_synchronous_and_reentrant() -> None:
    a = InMemoryBus()
    b = a.peer()
    inbox = Inbox()

    def relay(sample: Sample) -> None:  # publishes from inside a callback
        b.publish("out/" + sample.key.split("/")[1], sample.payload)

    b.subscribe("in/*", relay)
    a.subscribe("out/*", inbox)
    a.publish("in/x", b"1")
    assert inbox.seen_keys() == ["out/x"]  # no waiting: delivered before publish returned
    assert (a.published, b.published, a.received, b.received) == (1, 1, 1, 1)
    events = Events()
    a.liveliness_token("l/x")
    a.watch_liveliness("l/*", events)
    assert events.items == [("l/x", True)]
    assert a.hub.alive() == ["l/x"]
    a.close()
    b.close()
    assert a.hub.alive() == []


def test_memory_callback_may_close_its_own_bus() -> None:
    a = InMemoryBus()
    b = a.peer()
    events = Events()
    b.watch_liveliness("**", events)
    a.liveliness_token("k/1")
    a.subscribe("k", lambda _s: a.close())
    a.publish("k", b"")
    assert a.closed
    assert events.items == [("k/1", True), ("k/1", False)]


def test_memory_tokens_on_one_key_are_counted() -> None:
    a = InMemoryBus()
    b = a.peer()
    events = Events()
    b.watch_liveliness("k/*", events)
    t1 = a.liveliness_token("k/1")
    t2 = b.liveliness_token("k/1")
    t1.close()
    assert events.items == [("k/1", True)]  # still alive through t2, as with zenoh
    t2.close()
    assert events.items == [("k/1", True), ("k/1", False)]


def test_memory_bus_is_thread_safe() -> None:
    a = InMemoryBus()
    b = a.peer()
    inbox = Inbox()
    b.subscribe("t/*", inbox)
    events = Events()
    b.watch_liveliness("l/**", events)

    def worker(i: int) -> None:
        for j in range(200):
            a.publish(f"t/{i}", j.to_bytes(2, "little"))
            if j % 20 == 0:
                tok = a.liveliness_token(f"l/{i}/{j}")
                extra = b.subscribe(f"t/{i}", lambda _s: None)
                tok.close()
                extra.close()

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(inbox.items) == 8 * 200
    for i in range(8):  # per publisher, order is kept
        mine = [int.from_bytes(s.payload, "little") for s in inbox.items if s.key == f"t/{i}"]
        assert mine == list(range(200))
    final: dict[str, bool] = {}
    for key, alive in events.items:
        assert final.get(key, False) != alive, f"{key} reported {alive} twice in a row"
        final[key] = alive
    assert len(final) == 8 * 10 and not any(final.values())
    assert a.hub.alive() == []


# -- zenoh configuration ------------------------------------------------------------------------


def test_zenoh_config_is_explicit() -> None:
    cfg = zenoh_config(connect=["tcp/10.0.0.5:7447"])
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.0.0.5:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("connect/timeout_ms")) == -1
    no_wait = zenoh_config(connect=["tcp/10.0.0.5:7447"], wait_for_router=False)
    assert json.loads(no_wait.get_json("connect/timeout_ms")) != -1
    router_cfg = zenoh_config(mode="router", listen=["tcp/0.0.0.0:7447"])
    assert json.loads(router_cfg.get_json("mode")) == "router"
    assert json.loads(router_cfg.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    assert json.loads(router_cfg.get_json("scouting/multicast/enabled")) is False
    with pytest.raises(ValueError, match="mode"):
        zenoh_config(mode="server", connect=["tcp/h:7447"])
    with pytest.raises(ValueError, match="connect"):
        zenoh_config(mode="client")


def _as_json(cfg: zenoh.Config, keys: list[str]) -> dict[str, object]:
    return {k: json.loads(cfg.get_json(k)) for k in keys}


CONFIG_KEYS = [
    "mode",
    "connect/endpoints",
    "listen/endpoints",
    "scouting/multicast/enabled",
    "scouting/gossip/enabled",
    "connect/timeout_ms",
    "connect/exit_on_failure",
    "connect/retry",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/connect_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/enable_mtls",
]


def test_server_and_clients_build_one_zenoh_client_config(monkeypatch: pytest.MonkeyPatch) -> None:
    # The two copies had diverged: only the clients turned gossip scouting off and
    # stopped exiting on failure while waiting; only the server retried a lost router
    # when not waiting. Both now apply server.protocol.zenoh_config.session_config.
    from clients.transport import client_config
    from server.bus.zenoh_bus import TlsFiles

    for env in (
        "BEACONLOC_ZENOH_TLS_ROOT_CA",
        "BEACONLOC_ZENOH_TLS_CERT",
        "BEACONLOC_ZENOH_TLS_KEY",
    ):
        monkeypatch.delenv(env, raising=False)
    for wait in (True, False):
        server = zenoh_config(connect=["tcp/10.0.0.5:7447"], wait_for_router=wait)
        client = client_config(["tcp/10.0.0.5:7447"], wait=wait)
        assert _as_json(server, CONFIG_KEYS) == _as_json(client, CONFIG_KEYS)
        assert json.loads(server.get_json("scouting/gossip/enabled")) is False
        retry = json.loads(server.get_json("connect/retry"))
        assert (retry["period_init_ms"], retry["period_max_ms"]) == (200, 1000)
    assert json.loads(client_config(["tcp/h:7447"]).get_json("connect/exit_on_failure")) is False
    monkeypatch.setenv("BEACONLOC_ZENOH_TLS_ROOT_CA", "/tls/ca.pem")
    monkeypatch.setenv("BEACONLOC_ZENOH_TLS_CERT", "/tls/r1.pem")
    monkeypatch.setenv("BEACONLOC_ZENOH_TLS_KEY", "/tls/r1-key.pem")
    tls = TlsFiles(root_ca="/tls/ca.pem", cert="/tls/r1.pem", key="/tls/r1-key.pem")
    server = zenoh_config(connect=["tls/h:7447"], tls=tls)
    client = client_config(["tls/h:7447"])
    assert _as_json(server, CONFIG_KEYS) == _as_json(client, CONFIG_KEYS)
    assert json.loads(client.get_json("transport/link/tls/enable_mtls")) is True
    # A certificate without its key: the server's TlsFiles always refused it; the
    # clients used to send the certificate with mTLS on and no key (the server's rule won).
    monkeypatch.delenv("BEACONLOC_ZENOH_TLS_KEY")
    with pytest.raises(ValueError, match="needs its key"):
        client_config(["tls/h:7447"])


def test_zenoh_router_config_keeps_gossip() -> None:
    router_cfg = zenoh_config(mode="router", listen=["tcp/0.0.0.0:7447"])
    default = zenoh.Config()
    assert router_cfg.get_json("scouting/gossip/enabled") == default.get_json(
        "scouting/gossip/enabled"
    )


def test_zenoh_open_without_router_fails_fast_when_not_waiting() -> None:
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        ZenohBus.open([f"tcp/127.0.0.1:{free_tcp_port()}"], wait_for_router=False)
    assert time.monotonic() - t0 < 2.0


def test_router_listen_endpoints(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV_LISTEN, raising=False)
    assert listen_endpoints(None) == [DEFAULT_LISTEN] == ["tcp/127.0.0.1:7447"]
    monkeypatch.setenv(ENV_LISTEN, "tcp/0.0.0.0:7447, tcp/[::]:7448")
    assert listen_endpoints(None) == ["tcp/0.0.0.0:7447", "tcp/[::]:7448"]
    assert listen_endpoints(["tcp/1.2.3.4:1"]) == ["tcp/1.2.3.4:1"]


def test_router_port_in_use_raises(router: str) -> None:
    with pytest.raises(zenoh.ZError):
        run_router([router], stop=threading.Event())


# -- key expressions ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key_expr", "key", "expected"),
    [
        ("beaconloc/robot/*/pose", "beaconloc/robot/r1/pose", True),
        ("beaconloc/robot/*/pose", "beaconloc/robot/r1/odom", False),
        ("beaconloc/robot/*/pose", "beaconloc/robot/pose", False),  # * is one chunk
        ("beaconloc/robot/*/pose", "beaconloc/robot/a/b/pose", False),
        ("beaconloc/**", "beaconloc", True),  # ** may be zero chunks
        ("beaconloc/**", "beaconloc/robot/r1/pose", True),
        ("beaconloc/**", "beaconlocx/robot", False),
        ("**/pose", "pose", True),
        ("**/pose", "a/b/c/pose", True),
        ("**/pose", "a/b/c/pose/x", False),
        ("a/**/b", "a/b", True),
        ("a/**/b", "a/x/y/b", True),
        ("a/**/b", "a/x/y/c", False),
        ("**", "anything/at/all", True),
        ("*", "one", True),
        ("*", "one/two", False),
        ("a/*/**", "a", False),  # * still needs its chunk
        ("a/*/**", "a/b", True),
        ("r$*", "r", True),
        ("r$*", "robot", True),
        ("r$*", "xr", False),
        ("a/$*b/c", "a/xyzb/c", True),
        ("a/b", "a/b", True),
        ("a/b", "a/bc", False),
    ],
)
def test_matches(key_expr: str, key: str, expected: bool) -> None:
    assert kx.matches(key_expr, key) is expected
    assert zenoh.KeyExpr(key_expr).intersects(key) is expected  # same as zenoh


@pytest.mark.parametrize(
    ("a", "b", "expected"),
    [
        ("beaconloc/robot/*/pose", "beaconloc/robot/*/pose", True),
        ("beaconloc/robot/*/pose", "beaconloc/robot/r1/pose", True),
        ("beaconloc/robot/r1/pose", "beaconloc/robot/r2/pose", False),
        ("beaconloc/robot/*/pose", "beaconloc/robot/*/odom", False),
        ("beaconloc/**", "beaconloc/robot/*/pose", True),
        ("**/pose", "beaconloc/**", True),
        ("a/*", "a/**", True),
        ("a/*", "*/b", True),
        ("a/*/c", "*/b", False),
        ("a/**/c", "a/*/*/*/c", True),
        ("a/**", "b/**", False),
        ("*/**", "a", True),
        ("a$*", "$*b", True),  # e.g. "ab"
        ("a$*c", "$*b", False),
        ("**", "x/y", True),
    ],
)
def test_intersects(a: str, b: str, expected: bool) -> None:
    assert kx.intersects(a, b) is expected
    assert kx.intersects(b, a) is expected
    assert zenoh.KeyExpr(a).intersects(b) is expected


def test_intersects_agrees_with_zenoh_exhaustively() -> None:
    chunks = ["a", "b", "*", "**", "a$*", "$*b"]
    exprs = []
    for n in (1, 2, 3):
        for combo in itertools.product(chunks, repeat=n):
            text = "/".join(combo)
            try:
                zenoh.KeyExpr(text)
            except zenoh.ZError:
                with pytest.raises(ValueError):
                    kx.validate(text)
                continue
            exprs.append(text)
    assert len(exprs) > 150
    for x in exprs:
        zx = zenoh.KeyExpr(x)
        for y in exprs:
            assert kx.intersects(x, y) == zx.intersects(y), (x, y)


@pytest.mark.parametrize(
    "bad",
    [
        "",
        "/",
        "a//b",
        "/a",
        "a/",
        "a*",
        "*a",
        "a/**x",
        "a/?b",
        "a#",
        "$x",
        "a/$*",
        "**/**",
        "a/**/*",
        "a$*$*",
    ],
)
def test_validate_rejects_what_zenoh_rejects(bad: str) -> None:
    with pytest.raises(ValueError):
        kx.validate(bad)
    if bad:
        with pytest.raises(zenoh.ZError):
            zenoh.KeyExpr(bad)


def test_matches_needs_a_concrete_key_and_split_selector() -> None:
    with pytest.raises(ValueError, match="concrete"):
        kx.matches("a/*", "a/*")
    assert kx.is_concrete("a/b") and not kx.is_concrete("a/*")
    assert kx.split_selector("a/*?x=1;y=2") == ("a/*", "x=1;y=2")
    assert kx.split_selector("a/b") == ("a/b", "")


def test_router_runs_on_a_zenohd_config_file_as_the_stand_in_image_does(tmp_path) -> None:
    """``beaconloc router --config FILE`` (deploy/images/zenoh/): the stack's router.json5 is
    read as zenohd reads it; here on a loopback port instead of 0.0.0.0:7447."""
    from pathlib import Path

    from server.bus.router import config_file

    stack_file = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "router.json5"
    assert config_file(str(stack_file))[1] == ["tcp/0.0.0.0:7447"]
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    text = stack_file.read_text().replace("tcp/0.0.0.0:7447", endpoint)
    path = tmp_path / "router.json5"
    path.write_text(text)
    config, endpoints = config_file(str(path))
    assert endpoints == [endpoint]
    stop, opened = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=run_router,
        args=(endpoints,),
        kwargs={"stop": stop, "on_open": lambda _eps: opened.set(), "config": config},
        daemon=True,
    )
    thread.start()
    try:
        assert opened.wait(10), "router did not open"
        got: list[bytes] = []
        with ZenohBus.open([endpoint]) as a, ZenohBus.open([endpoint]) as b:
            b.subscribe("t/config", lambda s: got.append(bytes(s.payload)))
            wait_for(lambda: a.publish("t/config", b"x") or got, WAIT_S, "a sample via the router")
    finally:
        stop.set()
        thread.join(5)
    (tmp_path / "peer.json5").write_text(text.replace('"router"', '"peer"'))
    with pytest.raises(ValueError, match="not 'router'"):
        config_file(str(tmp_path / "peer.json5"))
