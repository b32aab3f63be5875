"""The stack as local processes on loopback: router, server and robots, each started from
the ``beaconloc`` command exactly as a user would start it. Used by the integration tests
and the service benchmark."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from beaconloc.http_client import http


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class LocalStack:
    """Processes of one stack; their logs go to ``<tmp>/<name>.log``."""

    tmp: Path
    router_port: int = field(default_factory=free_port)
    http_port: int = field(default_factory=free_port)
    extra_env: dict[str, str] = field(default_factory=dict)
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.router_port}"

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def api(self) -> str:
        return f"{self.base}/api/v1"

    def env(self) -> dict[str, str]:
        return {
            **os.environ,
            "BEACONLOC_ZENOH_CONNECT": self.endpoint,
            "BEACONLOC_HTTP_PORT": str(self.http_port),
            "BEACONLOC_DB_PATH": str(self.tmp / "beaconloc.db"),
            "BEACONLOC_DB_URL": "",  # its own SQLite file unless a test sets a URL
            "BEACONLOC_DEFAULT_MAP": "paper-world",
            "BEACONLOC_SEED": "7",
            **self.extra_env,
        }

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        """Start ``beaconloc <args>`` as process ``name``."""
        self.tmp.mkdir(parents=True, exist_ok=True)
        with open(self.tmp / f"{name}.log", "ab") as log:
            p = subprocess.Popen(
                [sys.executable, "-m", "beaconloc", *args], env=self.env(), stdout=log, stderr=log
            )
        self.procs[name] = p
        return p

    def start_router(self) -> None:
        self.start("router", "router", "--listen", self.endpoint)

    def start_server(self) -> None:
        self.start("server", "server")
        self.wait_ready()

    def wait_ready(self, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            p = self.procs.get("server")
            if p is not None and p.poll() is not None:
                raise RuntimeError(f"server exited: {self.log('server')}")
            try:
                if http("GET", f"{self.base}/readyz", timeout=1.0)[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"server not ready: {self.log('server')}")

    def stop(self, name: str, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
        p = self.procs.pop(name)
        if p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return int(p.returncode)

    def log(self, name: str) -> str:
        path = self.tmp / f"{name}.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def close(self) -> None:
        order = ["robots", "robot", "server", "router"]
        for name in [*order, *[n for n in list(self.procs) if n not in order]]:
            if name in self.procs:
                self.stop(name)
