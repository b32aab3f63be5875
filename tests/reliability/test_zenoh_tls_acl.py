"""The deployment router config ``deploy/zenoh/router-tls-acl.json5`` in a real router:
TLS with mutual authentication and access control by certificate name. A temporary CA
(openssl) signs the router's, the server's and two robots' certificates; the server side
connects through ``server.bus.zenoh_bus`` (the settings' TLS files), the robots through
``clients.transport`` (the BEACONLOC_ZENOH_TLS_* variables)."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from beaconloc.stack import free_port
from server.bus.zenoh_bus import TlsFiles, ZenohBus
from tests.support import wait_for

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")

CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "router-tls-acl.json5"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


def _certificates(d: Path) -> None:
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca-key.pem", "-out",
             "ca.pem", "-days", "2", "-subj", "/CN=beaconloc-test-ca", cwd=d)  # fmt: skip
    (d / "ext-router.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    (d / "ext-client.cnf").write_text("extendedKeyUsage=clientAuth\n")
    for name, cn, ext in [
        ("router", "localhost", "ext-router.cnf"),
        ("server", "beaconloc-server", "ext-client.cnf"),
        ("robot-r1", "robot-r1", "ext-client.cnf"),
        ("robot-r2", "robot-r2", "ext-client.cnf"),
        ("stranger", "stranger", "ext-client.cnf"),
        ("operator", "beaconloc-operator", "ext-client.cnf"),
    ]:
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}-key.pem", "-out",
                 f"{name}.csr", "-subj", f"/CN={cn}", cwd=d)  # fmt: skip
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey",
                 "ca-key.pem", "-CAcreateserial", "-out", f"{name}.pem", "-days", "2",
                 "-extfile", ext, cwd=d)  # fmt: skip


class Inbox:
    def __init__(self) -> None:
        self.keys: list[str] = []
        self.lock = threading.Lock()

    def __call__(self, sample: object) -> None:
        with self.lock:
            self.keys.append(str(getattr(sample, "key", getattr(sample, "key_expr", ""))))

    def count(self, key: str) -> int:
        with self.lock:
            return self.keys.count(key)

    def wait(self, key: str) -> bool:
        wait_for(lambda: self.count(key) > 0, what=lambda: f"{key} (got {self.keys})")
        return True


def wait_count(inbox: Inbox, key: str, n: int, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with inbox.lock:
            if inbox.keys.count(key) >= n:
                return True
        time.sleep(0.05)
    return False


def _robot_session(d: Path, name: str, endpoint: str, monkeypatch: pytest.MonkeyPatch):
    from clients.transport import client_config

    monkeypatch.setenv("BEACONLOC_ZENOH_TLS_ROOT_CA", str(d / "ca.pem"))
    monkeypatch.setenv("BEACONLOC_ZENOH_TLS_CERT", str(d / f"{name}.pem"))
    monkeypatch.setenv("BEACONLOC_ZENOH_TLS_KEY", str(d / f"{name}-key.pem"))
    cfg = client_config([endpoint], wait=False)
    return zenoh.open(cfg)


def test_the_tls_acl_router_config_admits_and_confines(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _certificates(tmp_path)
    port = free_port()
    text = CONFIG.read_text().replace("/etc/zenoh/tls/", f"{tmp_path}/")
    text = text.replace('"tls/0.0.0.0:7447"', f'"tls/127.0.0.1:{port}"')
    assert str(tmp_path) in text and str(port) in text
    router = zenoh.open(zenoh.Config.from_json5(text))
    endpoint = f"tls/127.0.0.1:{port}"
    opened = []
    try:
        server = ZenohBus.open(
            connect=[endpoint],
            wait_for_router=False,
            tls=TlsFiles(
                root_ca=str(tmp_path / "ca.pem"),
                cert=str(tmp_path / "server.pem"),
                key=str(tmp_path / "server-key.pem"),
            ),
        )
        opened.append(server)
        at_server = Inbox()
        for topic in ("odom", "landmarks", "beacons", "pose"):
            server.subscribe(f"beaconloc/robot/*/{topic}", at_server)
        r1 = _robot_session(tmp_path, "robot-r1", endpoint, monkeypatch)
        opened.append(r1)
        at_r1 = Inbox()
        r1.declare_subscriber("beaconloc/robot/r1/pose", at_r1)
        r1.declare_subscriber("beaconloc/robot/r2/pose", at_r1)  # denied: not its own
        # A robot publishes its own readings; the server gets them. Resent until one
        # arrives (declarations travel): r1's subscriptions, declared before, are then in
        # place too.
        odom = "beaconloc/robot/r1/odom"
        wait_for(lambda: r1.put(odom, b"o") or at_server.count(odom), what="odom", every=0.1)
        # It cannot speak for another robot, nor forge a pose.
        r1.put("beaconloc/robot/r2/odom", b"forged")
        r1.put("beaconloc/robot/r1/pose", b"forged")
        # The server's pose reaches its robot, and not the robot's neighbour's subscription.
        server.publish("beaconloc/robot/r1/pose", b"p1")
        server.publish("beaconloc/robot/r2/pose", b"p2")
        assert at_r1.wait("beaconloc/robot/r1/pose"), at_r1.keys
        r1.put("beaconloc/robot/r1/landmarks", b"l")  # a marker: what came before has arrived
        assert at_server.wait("beaconloc/robot/r1/landmarks"), at_server.keys
        odom_sent = at_server.count(odom)  # every resent one has arrived too
        time.sleep(0.5)
        assert "beaconloc/robot/r2/odom" not in at_server.keys, at_server.keys
        assert at_server.keys.count("beaconloc/robot/r1/pose") == 1  # the server's own only
        assert "beaconloc/robot/r2/pose" not in at_r1.keys, at_r1.keys

        # A certificate from the CA but unknown to the ACL may connect and do nothing.
        stranger = _robot_session(tmp_path, "stranger", endpoint, monkeypatch)
        opened.append(stranger)
        stranger.put("beaconloc/robot/r1/odom", b"x")
        stranger.put("beaconloc/robot/r1/beacons", b"x")
        r1.put("beaconloc/robot/r1/beacons", b"marker")
        assert at_server.wait("beaconloc/robot/r1/beacons")
        time.sleep(0.5)
        assert at_server.count(odom) == odom_sent, at_server.keys  # the stranger's: none
        assert at_server.keys.count("beaconloc/robot/r1/beacons") == 1, at_server.keys

        # Commands (robot/<id>/cmd, the kidnap): only the server and the operator may send
        # them; a robot receives its own only and can send none, not even to itself.
        at_r1_cmd, at_r2_cmd = Inbox(), Inbox()
        r1.declare_subscriber("beaconloc/robot/r1/cmd", at_r1_cmd)
        r1.declare_subscriber("beaconloc/robot/r2/cmd", at_r1_cmd)  # denied: not its own
        r2 = _robot_session(tmp_path, "robot-r2", endpoint, monkeypatch)
        opened.append(r2)
        r2.declare_subscriber("beaconloc/robot/r2/cmd", at_r2_cmd)
        operator = _robot_session(tmp_path, "operator", endpoint, monkeypatch)
        opened.append(operator)
        # (Another session with r1's certificate: a session delivers its own puts to its
        # own subscribers without the router, which is no one's business but its own.)
        r1_forger = _robot_session(tmp_path, "robot-r1", endpoint, monkeypatch)
        opened.append(r1_forger)
        time.sleep(1.0)  # declarations travel
        r1_forger.put("beaconloc/robot/r2/cmd", b"forged by r1")
        r1_forger.put("beaconloc/robot/r1/cmd", b"forged by r1")
        stranger.put("beaconloc/robot/r1/cmd", b"forged by a stranger")
        operator.put("beaconloc/robot/r1/odom", b"forged by the operator")
        operator.put("beaconloc/robot/r2/cmd", b"kidnap r2")
        server.publish("beaconloc/robot/r1/cmd", b"kidnap r1")
        assert at_r2_cmd.wait("beaconloc/robot/r2/cmd"), at_r2_cmd.keys
        assert at_r1_cmd.wait("beaconloc/robot/r1/cmd"), at_r1_cmd.keys
        r1.put("beaconloc/robot/r1/odom", b"marker")  # what came before it has arrived
        # r1's own odometry so far (resent above until one arrived) and this marker; the
        # operator's forged one must not be among them.
        assert wait_count(at_server, odom, odom_sent + 1), at_server.keys
        time.sleep(0.5)
        assert at_r1_cmd.keys == ["beaconloc/robot/r1/cmd"], at_r1_cmd.keys  # the server's
        assert at_r2_cmd.keys == ["beaconloc/robot/r2/cmd"], at_r2_cmd.keys  # the operator's
        assert at_server.count(odom) == odom_sent + 1, at_server.keys
        server_cmds = Inbox()
        server.subscribe("beaconloc/robot/*/cmd", server_cmds)
        sync_marker = "beaconloc/robot/r1/beacons"
        time.sleep(1.0)
        r2.put("beaconloc/robot/r2/cmd", b"forged by r2")
        r1.put(sync_marker, b"marker")
        assert wait_count(at_server, sync_marker, 2), at_server.keys
        time.sleep(0.5)
        assert server_cmds.keys == [], server_cmds.keys

        # Without a client certificate, or without TLS, no session at all.
        for connect, tls in [
            (endpoint, TlsFiles(root_ca=str(tmp_path / "ca.pem"))),
            (f"tcp/127.0.0.1:{port}", None),
        ]:
            with pytest.raises(zenoh.ZError):
                opened.append(ZenohBus.open(connect=[connect], wait_for_router=False, tls=tls))
    finally:
        for s in reversed(opened):
            s.close()
        router.close()
