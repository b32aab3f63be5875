"""The viewer behind the REST API's token and an Origin allow-list (issue 11, item 1),
tested the way an attacker would try it: a real viewer (viser) on a free port over a
service with a real SQLite file, and a real websocket client (the ``websockets`` library)
that speaks viser's protocol and presses the buttons a browser would press, plus ones
it cannot see."""

from __future__ import annotations

import base64
import contextlib
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any, TypeVar

import msgspec
import pytest
import viser
import zstandard
from viser import _messages as vm
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Origin, Subprotocol

from server.bus.base import Sample
from server.bus.memory import InMemoryBus
from server.protocol.keys import Keys
from server.protocol.messages import RobotCommand, decode
from server.service.service import LocalizationService, ServiceConfig
from server.store.base import BeaconRecord, LandmarkRecord, MapRecord
from server.store.sqlite import SqliteStore
from tests.test_viewer import feed_robot
from web.auth import MAX_FAILED_UNLOCKS, ViewerAuth, default_origins, guard_origins
from web.viewer import Viewer, ViewerConfig

KEYS = Keys()
MAP = "lab"
TOKEN = "s3cret-token-for-the-viewer"
WRITE_BUTTONS = {
    "relocalize (global)",
    "relocalize in circle: click floor",
    "kidnap (random pose)",
    "place beacon: click floor",
}
TIMEOUT = 30.0
T = TypeVar("T")


# --------------------------------------------------------------------------- the wire


def decode_frame(frame: bytes) -> list[dict[str, Any]]:
    """One server → client websocket frame of viser: 8 bytes msgpack length, 8 bytes
    compressed length, zstd-compressed msgpack ``{"messages": [...]}``, raw buffers."""
    size = int.from_bytes(frame[0:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        frame[16 : 16 + compressed], max_output_size=size
    )
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(inner)["messages"]
    return messages


def notice_text(message: dict[str, Any]) -> str:
    props = message["props"]
    return f"{props['title']}: {props['body']}"


class WireClient:
    """A browser's side of viser's websocket, without the browser: reads every message
    the server sends (in a thread) and sends the messages a browser sends."""

    def __init__(self, url: str, origin: str | None) -> None:
        self.ws: ClientConnection = connect(
            url.replace("http://", "ws://"),
            subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
            origin=None if origin is None else Origin(origin),
            max_size=None,
            open_timeout=TIMEOUT,
        )
        self.messages: list[dict[str, Any]] = []
        self.closed: ConnectionClosed | None = None
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            while True:
                frame = self.ws.recv()
                assert isinstance(frame, bytes)
                got = decode_frame(frame)
                with self._cond:
                    self.messages += got
                    self._cond.notify_all()
        except ConnectionClosed as err:
            with self._cond:
                self.closed = err
                self._cond.notify_all()

    def close(self) -> None:
        self.ws.close()
        self._thread.join(timeout=TIMEOUT)

    # --- waiting on what the server sent
    def until(self, find: Callable[[], T | None], what: str) -> T:
        """Wait until ``find()`` (called with the messages locked) returns something."""
        end = time.monotonic() + TIMEOUT
        with self._cond:
            while True:
                found = find()
                if found is not None:
                    return found
                left = end - time.monotonic()
                if left <= 0 or self.closed is not None:
                    raise AssertionError(f"no {what} (closed: {self.closed})")
                self._cond.wait(left)

    def wait(self, pred: Callable[[dict[str, Any]], bool], what: str, start: int = 0) -> int:
        """The index of the first message from ``start`` on that matches."""

        def find() -> int | None:
            return next(
                (i for i in range(start, len(self.messages)) if pred(self.messages[i])), None
            )

        return self.until(find, what)

    def wait_closed(self) -> ConnectionClosed:
        end = time.monotonic() + TIMEOUT
        with self._cond:
            while self.closed is None:
                left = end - time.monotonic()
                assert left > 0, "the server did not close the connection"
                self._cond.wait(left)
            return self.closed

    def replayed(self) -> None:
        """Wait until the shared scene and panel have arrived."""
        self.wait(lambda m: m["type"] == "ReplayDoneMessage", "end of the replay")

    def shown(self) -> dict[str, dict[str, Any]]:
        """The GUI elements shown now (added and not removed), by uuid."""
        with self._cond:
            shown: dict[str, dict[str, Any]] = {}
            for m in self.messages:
                if m["type"].startswith("Gui") and "props" in m and "uuid" in m:
                    shown[m["uuid"]] = m
                elif m["type"] == "GuiRemoveMessage":
                    shown.pop(m["uuid"], None)
            return shown

    def element(self, label: str, kind: str = "GuiButtonMessage") -> str:
        """The uuid of the GUI element ``label`` shown in this connection's panel (the
        newest, once it is there)."""

        def find() -> str | None:
            found = [
                uuid
                for uuid, m in self.shown().items()
                if m["type"] == kind and m["props"].get("label") == label
            ]
            return found[-1] if found else None

        return self.until(find, f"{kind} {label!r}")

    def buttons(self) -> set[str]:
        """The labels of the buttons shown now."""
        return {
            m["props"]["label"] for m in self.shown().values() if m["type"] == "GuiButtonMessage"
        }

    def notification(self, start: int = 0, saying: str = "") -> str:
        """The first notification from message ``start`` on (that says ``saying``):
        its title and body."""

        def said(m: dict[str, Any]) -> bool:
            return m["type"] == "NotificationShowMessage" and saying in notice_text(m)

        return notice_text(self.messages[self.wait(said, f"notification {saying!r}", start)])

    def mark(self) -> int:
        with self._cond:
            return len(self.messages)

    # --- sending what a browser sends
    def send(self, message: Any) -> None:
        self.ws.send(msgspec.msgpack.encode(message.as_serializable_dict()))

    def hello(self) -> None:
        """The browser's first camera message: viser counts the client as connected."""
        self.send(
            vm.ViewerCameraMessage(
                wxyz=(1.0, 0.0, 0.0, 0.0),
                position=(5.0, -3.0, 6.0),
                fov=1.0,
                near=0.01,
                far=1000.0,
                image_height=600,
                image_width=800,
                look_at=(5.0, 4.0, 0.0),
                up_direction=(0.0, 0.0, 1.0),
            )
        )

    def set(self, uuid: str, value: Any) -> None:
        self.send(vm.GuiUpdateMessage(uuid=uuid, updates={"value": value}))

    def press(self, uuid: str) -> None:
        self.set(uuid, True)

    def floor_click(self, x: float, y: float) -> None:
        self.send(
            vm.ScenePointerMessage(
                event_type="click",
                ray_origin=(x, y, 10.0),
                ray_direction=(0.0, 0.0, -1.0),
                screen_pos=((0.5, 0.5),),
                modifier=None,
            )
        )

    def sign_in(self, token: str) -> str:
        """Type ``token`` into this connection's sign-in field and press sign in; the
        notification it got."""
        mark = self.mark()
        self.set(self.element("API token", "GuiTextMessage"), token)
        self.press(self.element("sign in"))
        return self.notification(mark, "signed in")


def masked_frame(payload: bytes, opcode: int = 0x2) -> bytes:
    """One client → server websocket frame (RFC 6455: clients mask their frames)."""
    mask = os.urandom(4)
    n = len(payload)
    head = bytes([0x80 | opcode])
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 1 << 16:
        head += bytes([0x80 | 126]) + n.to_bytes(2, "big")
    else:
        head += bytes([0x80 | 127]) + n.to_bytes(8, "big")
    return head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload))


def handshake_with_messages(port: int, origin: str, messages: list[Any]) -> bytes:
    """An attacker's client: the upgrade request and viser messages in one write, so the
    server holds the messages before it has looked at the handshake; returns every byte
    the server sent until it closed the socket."""
    key = base64.b64encode(os.urandom(16)).decode()
    request = (
        f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
        f"Sec-WebSocket-Protocol: viser-v{viser.__version__}\r\nOrigin: {origin}\r\n\r\n"
    ).encode()
    frames = b"".join(
        masked_frame(msgspec.msgpack.encode(m.as_serializable_dict())) for m in messages
    )
    with socket.create_connection(("127.0.0.1", port), timeout=TIMEOUT) as sock:
        sock.sendall(request + frames)
        got = b""
        with contextlib.suppress(ConnectionResetError):
            while chunk := sock.recv(65536):
                got += chunk
                if b"\r\n\r\n" in got and got.split(b"\r\n\r\n", 1)[1][:1] == b"\x88":
                    break  # the close frame
    return got


# --------------------------------------------------------------------------- the stack


class Stack:
    """A service over SQLite with robot r1, the in-memory bus (kidnap commands land in
    ``commands``), a viewer, the websocket clients opened on it, and a relocalize spy."""

    def __init__(self, tmp: Path, monkeypatch: pytest.MonkeyPatch, token: str | None) -> None:
        self.store = SqliteStore(tmp / "viewer.sqlite")
        self.service = LocalizationService(
            self.store, ServiceConfig(n_particles=300, default_map=MAP, seed=1)
        )
        self.service.create_map(
            MapRecord(id=MAP, name="lab", room=(0.0, 0.0, 10.0, 8.0)),
            [LandmarkRecord(id=0, x=1.0, y=1.0, z=1.2), LandmarkRecord(id=1, x=8.0, y=6.0)],
        )
        self.service.create_beacon(
            MAP, BeaconRecord(id="b0", x=2.0, y=2.0, z=2.5, radius=1.0, kind="ir")
        )
        self.service.start()
        self.relocalized: list[tuple[Any, ...]] = []
        real = self.service.relocalize

        def spy(robot_id: str, mode: Any, **kw: Any) -> None:
            self.relocalized.append((robot_id, mode, kw))
            real(robot_id, mode, **kw)

        monkeypatch.setattr(self.service, "relocalize", spy)
        self.bus = InMemoryBus()
        self.commands: list[RobotCommand] = []
        self.bus.subscribe(KEYS.all_robots("cmd"), self._on_cmd)
        self.viewer = Viewer(
            self.service, ViewerConfig(port=0, render_thread=False), api_token=token
        )
        self.viewer.start()
        self.viewer.connect_bus(self.bus.peer(), KEYS)
        feed_robot(self.service, "r1", 3)
        end = time.monotonic() + TIMEOUT
        while self.viewer.history.latest("r1") is None:
            assert time.monotonic() < end, "no snapshot of r1"
            time.sleep(0.01)
        self.viewer.render_once()  # the robot selector picks r1
        assert self.viewer.selected_robot == "r1"
        self.clients: list[WireClient] = []
        self._cond = threading.Condition()

    def _on_cmd(self, sample: Sample) -> None:
        with self._cond:
            self.commands.append(decode(RobotCommand, sample.payload))
            self._cond.notify_all()

    @property
    def origin(self) -> str:
        return f"http://127.0.0.1:{self.viewer.port}"

    def client(self, origin: str | None = "") -> WireClient:
        """A connection from ``origin`` ("": the viewer's own page), said hello, with the
        shared panel received (unless refused)."""
        c = WireClient(self.viewer.url, self.origin if origin == "" else origin)
        self.clients.append(c)
        return c

    def browser(self) -> WireClient:
        c = self.client()
        c.hello()
        c.replayed()
        return c

    def beacons(self) -> set[str]:
        return {b.id for b in self.store.list_beacons(MAP)}

    def wait_commands(self, n: int) -> list[RobotCommand]:
        end = time.monotonic() + TIMEOUT
        with self._cond:
            while len(self.commands) < n:
                left = end - time.monotonic()
                assert left > 0, f"{len(self.commands)} kidnap commands, {n} expected"
                self._cond.wait(left)
            return list(self.commands)

    def close(self) -> None:
        for c in self.clients:
            c.close()
        self.viewer.stop()
        self.service.stop()
        self.bus.close()
        self.store.close()


@pytest.fixture
def stack(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Stack]:
    s = Stack(tmp_path, monkeypatch, TOKEN)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def open_stack(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Stack]:
    s = Stack(tmp_path, monkeypatch, None)
    try:
        yield s
    finally:
        s.close()


def wait_armed(viewer: Viewer, action: str) -> None:
    end = time.monotonic() + TIMEOUT
    while viewer.armed != action:
        assert time.monotonic() < end, f"{action} was not armed"
        time.sleep(0.01)


def place_a_beacon(c: WireClient, viewer: Viewer, bid: str, x: float, y: float) -> str:
    """Through c's beacon form: id, then place, then a floor click; the notification."""
    c.set(c.element("id (blank: auto)", "GuiTextMessage"), bid)
    c.press(c.element("place beacon: click floor"))
    wait_armed(viewer, "beacon")
    mark = c.mark()
    c.floor_click(x, y)
    return c.notification(mark, bid)


# --------------------------------------------------------------------------- (a) (b) (c)


def test_with_a_token_a_connection_that_has_not_signed_in_cannot_write(stack: Stack) -> None:
    a = stack.browser()
    assert not WRITE_BUTTONS & a.buttons(), "write controls in the shared panel"
    for label in WRITE_BUTTONS & a.buttons():  # (on the old code: they work)
        a.press(a.element(label))
    a.floor_click(5.0, 4.0)
    # A wrong token: refused, still read-only.
    assert "wrong token" in a.sign_in("not-" + TOKEN)
    assert not WRITE_BUTTONS & a.buttons()
    assert stack.beacons() == {"b0"}
    assert stack.relocalized == [] and stack.commands == []
    assert stack.viewer.armed is None


def test_a_signed_in_connection_relocalizes_kidnaps_and_places_beacons(
    stack: Stack, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    a = stack.browser()
    assert "unlocked" in a.sign_in(TOKEN)
    assert "signed in" in caplog.text and TOKEN not in caplog.text
    a.wait(lambda m: m["type"] == "GuiButtonMessage" and m["props"]["label"] in WRITE_BUTTONS, "")
    assert a.buttons() >= WRITE_BUTTONS and "sign in" not in a.buttons()
    (form,) = stack.viewer.client_gui.values()
    assert form["token"].value == ""  # the typed token is not kept
    mark = a.mark()
    a.press(a.element("relocalize (global)"))
    assert "relocalizing globally" in a.notification(mark)
    assert stack.relocalized == [("r1", "global", {})]
    mark = a.mark()
    a.press(a.element("kidnap (random pose)"))
    a.notification(mark, "kidnap sent")
    (cmd,) = stack.wait_commands(1)
    assert cmd.robot_id == "r1" and cmd.kind == "kidnap"
    assert "placed" in place_a_beacon(a, stack.viewer, "b-wire", 4.0, 3.0)
    assert stack.store.get_beacon(MAP, "b-wire").x == pytest.approx(4.0)
    # Signing out hides the write controls and refuses their presses.
    kidnap = a.element("kidnap (random pose)")
    mark = a.mark()
    a.press(a.element("sign out"))
    a.notification(mark, "signed out")
    a.element("sign in")  # the sign-in folder is back
    assert not WRITE_BUTTONS & a.buttons()
    a.press(kidnap)  # a hidden button, pressed by hand
    assert "wrong token" in a.sign_in("nope")  # a later message: the press was handled
    assert len(stack.commands) == 1


def test_another_connection_stays_read_only_while_one_is_signed_in(stack: Stack) -> None:
    a, b = stack.browser(), stack.browser()
    assert "unlocked" in a.sign_in(TOKEN)
    hidden = {label: a.element(label) for label in WRITE_BUTTONS}
    assert not WRITE_BUTTONS & b.buttons()  # b never got a's controls
    for uuid in hidden.values():  # b presses a's buttons by hand
        b.press(uuid)
    # a arms a beacon placement; b's floor click is refused and the action stays a's.
    a.set(a.element("id (blank: auto)", "GuiTextMessage"), "b-a")
    a.press(hidden["place beacon: click floor"])
    wait_armed(stack.viewer, "beacon")
    mark = b.mark()
    b.floor_click(6.0, 2.0)
    assert "read-only" in b.notification(mark)
    assert "wrong token" in b.sign_in("guess")  # after b's presses were handled
    assert stack.beacons() == {"b0"}
    assert stack.relocalized == [] and stack.commands == []
    assert stack.viewer.armed == "beacon"
    assert TOKEN not in repr(b.messages)  # what a typed never reached b
    mark = a.mark()
    a.floor_click(6.0, 2.0)
    assert "placed" in a.notification(mark, "b-a")
    assert stack.beacons() == {"b0", "b-a"}


class FakeClock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_wrong_tokens_are_limited_per_connection(stack: Stack) -> None:
    clock = FakeClock()
    stack.viewer.auth.clock = clock
    a = stack.browser()
    for _ in range(MAX_FAILED_UNLOCKS):
        assert "wrong token" in a.sign_in("guess")
    said = a.sign_in(TOKEN)  # this connection has had its tries
    assert "too many wrong tokens" in said and "reconnect" in said
    assert not WRITE_BUTTONS & a.buttons()
    b = stack.browser()  # a new connection may try again, after its address's backoff
    assert "try again in 1 s" in b.sign_in(TOKEN)
    clock.now += 1.0
    assert "unlocked" in b.sign_in(TOKEN)


def test_reconnecting_does_not_buy_more_guesses(
    stack: Stack, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    """The attack: 5 guesses per connection, then a new connection, again and again.
    Beyond the address's 5 misses, guesses wait a doubling backoff, and one refused by
    it is never compared with the token; the warnings are rate-limited."""
    clock = FakeClock()
    auth = stack.viewer.auth
    auth.clock = clock
    compared: list[bytes] = []
    real = __import__("hmac").compare_digest

    def counting(a: bytes, b: bytes) -> bool:
        compared.append(a)
        return real(a, b)

    monkeypatch.setattr("web.auth.hmac.compare_digest", counting)
    caplog.set_level(logging.WARNING, logger="beaconloc.viewer")
    said = []
    for _ in range(4):  # 4 connections x 5 guesses, as fast as the wire allows
        c = stack.browser()
        said += [c.sign_in(f"guess{i}") for i in range(5)]
        c.close()
    assert len(compared) == 5 and auth.compared == 5 and auth.refused == 15
    assert all("too many wrong tokens" in t for t in said[5:]), said
    clock.now += 1.0  # the first backoff has passed: one more guess is compared ...
    c = stack.browser()
    assert "wrong token" in c.sign_in("guess")
    assert len(compared) == 6
    assert "try again in 2 s" in c.sign_in(TOKEN)  # ... then the backoff doubles
    clock.now += 2.0
    assert "unlocked" in c.sign_in(TOKEN) and len(compared) == 7
    lines = [r for r in caplog.records if "token" in r.getMessage()]
    assert 1 <= len(lines) <= 2, [r.getMessage() for r in lines]  # not one per guess


def test_misses_from_every_address_together_are_limited() -> None:
    from web.auth import SignInLimits

    clock = FakeClock()
    auth = ViewerAuth(TOKEN, SignInLimits(per_address=5, global_misses=8), clock=clock)
    for cid in range(8):  # 8 addresses, one miss each
        auth.remember_address(cid, f"10.0.0.{cid}")
        assert not auth.sign_in(cid, "guess").limited
    auth.remember_address(99, "10.0.1.1")
    refused = auth.sign_in(99, TOKEN)  # a ninth address, even with the token: wait
    assert refused.limited and 0 < refused.retry_after_s <= 60 and auth.compared == 8
    clock.now += refused.retry_after_s
    assert auth.sign_in(99, TOKEN).ok


def test_the_address_table_is_bounded() -> None:
    from web.auth import SignInLimits

    auth = ViewerAuth(TOKEN, SignInLimits(addresses=3, global_misses=10**6))
    for cid in range(100):
        auth.remember_address(cid, f"10.0.{cid // 256}.{cid % 256}")
        auth.sign_in(cid, "guess")
    assert len(auth._by_address) == 3


def test_a_rate_limited_log_says_how_many_lines_it_left_out(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from server.logs import RateLimitedLog

    clock = FakeClock()
    out = RateLimitedLog(logging.getLogger("beaconloc.test"), every_s=10.0, clock=clock)
    caplog.set_level(logging.WARNING, logger="beaconloc.test")
    assert out.warning("miss %d", 1) and not out.warning("miss %d", 2)
    assert not out.warning("miss %d", 3)
    clock.now += 10.0
    assert out.warning("miss %d", 4)
    assert [r.getMessage() for r in caplog.records] == [
        "miss 1",
        "miss 4 (2 similar lines left out)",
    ]


def test_a_rate_limited_log_limits_each_key_alone(caplog: pytest.LogCaptureFixture) -> None:
    from server.logs import RateLimitedLog

    clock = FakeClock()
    out = RateLimitedLog(logging.getLogger("beaconloc.test"), every_s=10.0, clock=clock, max_keys=2)
    caplog.set_level(logging.WARNING, logger="beaconloc.test")
    assert out.warning("a %d", 1, key="a") and out.warning("b %d", 1, key="b")
    assert not out.warning("a %d", 2, key="a")  # a flood of a hides no b
    assert out.warning("c %d", 1, key="c")  # a third key forgets the oldest (a)
    assert out.warning("a %d", 3, key="a")  # so a is logged again, its count forgotten
    assert [r.getMessage() for r in caplog.records] == ["a 1", "b 1", "c 1", "a 3"]


def test_a_disconnected_client_forgets_its_sign_in(stack: Stack) -> None:
    a = stack.browser()
    assert "unlocked" in a.sign_in(TOKEN)
    (cid,) = stack.viewer.client_gui
    assert stack.viewer.auth.allows(cid)
    a.close()
    end = time.monotonic() + TIMEOUT
    while stack.viewer.client_gui:
        assert time.monotonic() < end, "the closed connection was not forgotten"
        time.sleep(0.01)
    assert not stack.viewer.auth.allows(cid)


# --------------------------------------------------------------------------- (d) Origin


def test_a_websocket_from_a_foreign_origin_is_refused_before_it_gets_anything(
    open_stack: Stack,
) -> None:
    viewer = open_stack.viewer
    kidnap = viewer.gui["kidnap"]._impl.uuid  # the shared (open) panel's button
    for origin in ("http://evil.example", f"http://127.0.0.1:{viewer.port + 1}", None):
        c = open_stack.client(origin)
        with contextlib.suppress(ConnectionClosed):  # sent at once: buffered, if not
            c.hello()  # refused yet, before the server looks at the connection
            c.press(kidnap)
        closed = c.wait_closed()
        assert closed.rcvd is not None and closed.rcvd.code == 1008, closed
        assert c.messages == []  # not the scene, not the panel
    # Messages that reached the server with the handshake, before it could look at it.
    hello = vm.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(5.0, -3.0, 6.0),
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=600,
        image_width=800,
        look_at=(5.0, 4.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    )
    press = vm.GuiUpdateMessage(uuid=kidnap, updates={"value": True})
    got = handshake_with_messages(viewer.port, "http://evil.example", [hello, press, press])
    head, _, frames = got.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 101"), head
    assert frames[:1] == b"\x88" and frames[2:4] == (1008).to_bytes(2, "big"), frames[:40]
    assert viewer.server.get_clients() == {}
    ok = open_stack.browser()  # the viewer's own page still connects ...
    ok.press(ok.element("kidnap (random pose)"))
    assert len(open_stack.wait_commands(1)) == 1  # ... and only its press got through
    assert len(viewer.server.get_clients()) == 1


def test_the_loopback_names_of_the_viewer_are_allowed(open_stack: Stack) -> None:
    port = open_stack.viewer.port
    assert set(open_stack.viewer.origins) == {
        f"http://127.0.0.1:{port}",
        f"http://localhost:{port}",
        f"http://[::1]:{port}",
    }
    c = open_stack.client(f"http://LOCALHOST:{port}/")
    c.hello()
    c.replayed()
    assert c.closed is None


def test_the_origin_guard_refuses_to_start_if_viser_internals_changed() -> None:
    with pytest.raises(RuntimeError, match="viser's internals changed"):
        guard_origins(SimpleNamespace(), lambda origin: True)
    with pytest.raises(RuntimeError, match="viser's internals changed"):
        guard_origins(SimpleNamespace(_websock_server=SimpleNamespace()), lambda origin: True)


def test_configured_origins_replace_the_default(tmp_path: Path) -> None:
    assert {
        "http://127.0.0.1:8081",
        "http://localhost:8081",
        "http://[::1]:8081",
    } <= set(default_origins("0.0.0.0", 8081))
    assert default_origins("::1", 9)[0] == "http://[::1]:9"
    store = SqliteStore(tmp_path / "o.sqlite")
    try:
        v = Viewer(
            LocalizationService(store, ServiceConfig()),
            ViewerConfig(port=0, render_thread=False, origins=("https://viewer.example",)),
        )
        v.start()
        try:
            assert v.origins == ("https://viewer.example",)
            good = WireClient(v.url, "https://viewer.example")
            bad = WireClient(v.url, f"http://127.0.0.1:{v.port}")
            try:
                code = bad.wait_closed().rcvd
                assert code is not None and code.code == 1008
                good.hello()
                good.replayed()
            finally:
                good.close()
                bad.close()
        finally:
            v.stop()
    finally:
        store.close()


# --------------------------------------------------------------------------- (e) no token


def test_without_a_token_the_viewer_is_open_as_before(open_stack: Stack) -> None:
    a = open_stack.browser()
    assert a.buttons() >= WRITE_BUTTONS
    assert "sign in" not in a.buttons()
    mark = a.mark()
    a.press(a.element("relocalize (global)"))
    assert "relocalizing globally" in a.notification(mark)
    assert open_stack.relocalized == [("r1", "global", {})]
    mark = a.mark()
    a.press(a.element("kidnap (random pose)"))
    a.notification(mark, "kidnap sent")
    assert open_stack.wait_commands(1)[0].kind == "kidnap"
    assert "placed" in place_a_beacon(a, open_stack.viewer, "b-open", 3.0, 5.0)
    assert open_stack.beacons() == {"b0", "b-open"}


# --------------------------------------------------------------------------- (f) bounds


@pytest.mark.parametrize("radius", [-5.0, 1e308])
def test_a_signed_in_relocalize_circle_out_of_bounds_is_refused_with_the_service_message(
    stack: Stack, radius: float
) -> None:
    # The service's bounds (issue 11, branch ``bounds``): until they are merged the
    # service accepts these radii; this test runs as soon as they are there.
    pytest.importorskip("server.protocol.bounds")
    a = stack.browser()
    assert "unlocked" in a.sign_in(TOKEN)
    with pytest.raises(ValueError) as err:  # what the REST API's service call says
        stack.service.relocalize("r1", "circle", center=(5.0, 4.0), radius=radius)
    stack.relocalized.clear()
    a.set(a.element("circle radius (m)", "GuiNumberMessage"), radius)
    a.press(a.element("relocalize in circle: click floor"))
    wait_armed(stack.viewer, "relocalize")
    mark = a.mark()
    a.floor_click(5.0, 4.0)
    said = a.notification(mark, "relocalize")
    assert "failed" in said and str(err.value) in said
    assert stack.relocalized == [("r1", "circle", {"center": (5.0, 4.0), "radius": radius})]
    snap = stack.service.pose("r1")
    assert snap is not None and all(map(float.__eq__, snap.mean, snap.mean))  # finite


def test_the_gui_number_inputs_have_sane_limits(stack: Stack) -> None:
    a = stack.browser()
    assert "unlocked" in a.sign_in(TOKEN)
    for label in ("circle radius (m)", "radius (m)", "mount height (m)"):
        i = a.wait(
            lambda m, label=label: m["type"] == "GuiNumberMessage" and m["props"]["label"] == label,
            label,
        )
        props = a.messages[i]["props"]
        assert props["min"] is not None and props["max"] is not None, label
        assert 0.0 <= props["min"] < props["max"] <= 100.0, (label, props)


# --------------------------------------------------------------------------- units


def test_viewer_auth() -> None:
    open_ = ViewerAuth(None)
    assert not open_.required and open_.allows(None) and open_.allows(3)
    auth = ViewerAuth(TOKEN)
    assert auth.required and not auth.allows(None) and not auth.allows(1)
    assert not auth.unlock(1, TOKEN[:-1]) and not auth.allows(1)
    assert auth.unlock(1, TOKEN) and auth.allows(1) and not auth.allows(2)
    auth.lock(1)
    assert not auth.allows(1)
    assert auth.unlock(1, TOKEN)
    auth.forget(1)
    assert not auth.allows(1)


def test_the_runner_wires_the_token_and_origins_into_the_viewer(tmp_path: Path) -> None:
    from beaconloc.runner import _start_viewer
    from server.settings import Settings

    settings = Settings(
        viewer_port=0,
        api_token=TOKEN,  # type: ignore[arg-type]
        viewer_origins="https://a.example, https://b.example:8443",  # type: ignore[arg-type]
    )
    store = SqliteStore(tmp_path / "r.sqlite")
    try:
        viewer = _start_viewer(settings, LocalizationService(store, ServiceConfig()))
        assert viewer is not None
        try:
            assert viewer.auth.required and viewer.auth.unlock(7, TOKEN)
            assert viewer.origins == ("https://a.example", "https://b.example:8443")
            assert TOKEN not in repr(viewer.config)
        finally:
            viewer.stop()
    finally:
        store.close()


def test_the_runner_does_not_serve_the_viewer_when_reads_need_the_token(tmp_path: Path) -> None:
    from beaconloc.runner import _start_viewer
    from server.settings import Settings

    settings = Settings(viewer_port=0, api_token=TOKEN, protect_reads=True)  # type: ignore[arg-type]
    store = SqliteStore(tmp_path / "p.sqlite")
    try:
        assert _start_viewer(settings, LocalizationService(store, ServiceConfig())) is None
    finally:
        store.close()


def test_an_empty_token_leaves_rest_and_the_viewer_open_alike() -> None:
    """Compose passes ``${BEACONLOC_API_TOKEN:-}``: an empty token is no token for both
    REST and the viewer (never a password that an empty sign-in would match)."""
    from pydantic import SecretStr

    from beaconloc.runner import api_token
    from server.settings import Settings

    assert api_token(Settings(api_token=SecretStr(""))) is None
    assert api_token(Settings(api_token=None)) is None
    assert api_token(Settings(api_token=SecretStr("s3cret"))) == "s3cret"
    empty = ViewerAuth("")
    assert not empty.required
    assert ViewerAuth("s3cret").required
