"""A newcomer follows the README: the demo command, then its curl steps, as written."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from beaconloc.http_client import http
from beaconloc.stack import free_port
from tests.support import WAIT_S, wait_for

ROOT = Path(__file__).resolve().parents[2]


def readme_steps() -> list[str]:
    text = (ROOT / "README.md").read_text()
    m = re.search(r"<!-- newcomer-steps -->\s*```sh\n(.*?)```", text, re.S)
    assert m, "README has no newcomer-steps block"
    commands, current = [], ""
    for line in m.group(1).splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        current += line.rstrip("\\").rstrip() + " "
        if not line.endswith("\\"):
            commands.append(current.strip())
            current = ""
    return commands


def test_readme_names_the_two_setup_commands_first() -> None:
    text = (ROOT / "README.md").read_text()
    first_block = re.search(r"```sh\n(.*?)```", text, re.S)
    assert first_block is not None
    lines = [ln.split("#")[0].strip() for ln in first_block.group(1).splitlines() if ln.strip()]
    assert lines[:2] == ["make demo", "make test"]
    assert "make test" in (ROOT / ".ci" / "run").read_text()


@pytest.mark.skipif(
    subprocess.run(["which", "curl"], capture_output=True).returncode != 0,
    reason="curl is not installed",
)
def test_demo_then_the_readme_curl_steps_work(tmp_path: Path) -> None:
    port, router_port, viewer_port = free_port(), free_port(), free_port()
    demo = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "beaconloc",
            "demo",
            "--port",
            str(port),
            "--router-port",
            str(router_port),
            "--viewer-port",
            str(viewer_port),
            "--data",
            str(tmp_path / "data"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out: list[str] = []
    up = threading.Event()

    def read_output() -> None:  # all of it: a full pipe would block the demo
        assert demo.stdout is not None
        for line in demo.stdout:
            out.append(line)
            if "Ctrl-C stops everything" in line:
                up.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    try:
        wait_for(
            lambda: up.is_set() or demo.poll() is not None, 3 * WAIT_S, "the demo up", every=0.2
        )
        assert up.is_set(), "demo did not come up:\n" + "".join(out)
        # the robots have published a few frames: r1 has a pose
        pose_url = f"http://127.0.0.1:{port}/api/v1/robots/r1/pose"
        wait_for(lambda: http("GET", pose_url)[0] == 200, what=pose_url, retry=(OSError,))
        steps = readme_steps()
        assert len(steps) >= 2
        results = []
        for cmd in steps:
            cmd = cmd.replace("8080", str(port))
            r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, f"{cmd}\n{r.stderr}"
            results.append(json.loads(r.stdout))
        pose = results[0]
        assert pose["robot_id"] == "r1" and {"x", "y", "theta", "cov", "health"} <= pose.keys()
        beacon = results[1]
        assert beacon.get("id") == "b-door", beacon
    finally:
        demo.send_signal(signal.SIGINT)
        try:
            demo.wait(timeout=WAIT_S)
        except subprocess.TimeoutExpired:
            demo.kill()
            demo.wait()
        reader.join(timeout=WAIT_S)
    assert demo.returncode == 0, "".join(out)[-4000:]
