"""``beaconloc bench rest``: the REST API under load, on ``GET /api/v1/robots/{id}/pose``.

Starts a router, the server and one simulated robot (so the pose changes under the
load, 10 Hz) on this machine, then runs a bounded load against the pose route and
reports requests per second, latency percentiles and non-2xx answers. The load tool is
``wrk`` (Debian: ``apt-get install wrk``) with ``--tool wrk`` (the default); without it
the command says so and stops. ``--tool python`` uses a built-in closed-loop client
(threads with keep-alive connections), which shares the machine's cores with the server
and so understates what the server can do.
"""

from __future__ import annotations

import argparse
import http.client
import json
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass
class RestResult:
    tool: str
    connections: int
    threads: int
    duration_s: float
    requests: int
    requests_per_s: float
    p50_ms: float
    p90_ms: float
    p99_ms: float
    max_ms: float
    non_2xx: int
    errors: int
    server_cpu_pct: float


_UNIT = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def _ms(text: str) -> float:
    m = re.fullmatch(r"([\d.]+)(us|ms|s)", text.strip())
    if m is None:
        raise ValueError(f"not a wrk duration: {text!r}")
    return float(m.group(1)) * _UNIT[m.group(2)]


def parse_wrk(out: str) -> dict[str, float]:
    """Requests/s, percentiles (ms), totals and errors from ``wrk --latency`` output."""
    res: dict[str, float] = {}
    for pct in ("50", "90", "99"):
        m = re.search(rf"^\s+{pct}%\s+(\S+)", out, re.M)
        if m:
            res[f"p{pct}_ms"] = _ms(m.group(1))
    m = re.search(r"^\s+Latency\s+\S+\s+\S+\s+(\S+)", out, re.M)
    if m:
        res["max_ms"] = _ms(m.group(1))
    m = re.search(r"Requests/sec:\s+([\d.]+)", out)
    if m:
        res["requests_per_s"] = float(m.group(1))
    m = re.search(r"(\d+) requests in", out)
    if m:
        res["requests"] = int(m.group(1))
    m = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    res["non_2xx"] = int(m.group(1)) if m else 0
    m = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    res["errors"] = sum(int(g) for g in m.groups()) if m else 0
    return res


def _python_load(
    host: str, port: int, path: str, connections: int, duration: float
) -> dict[str, float]:
    lat: list[list[float]] = [[] for _ in range(connections)]
    bad = [0] * connections
    errs = [0] * connections
    end = time.perf_counter() + duration

    def worker(i: int) -> None:
        conn = http.client.HTTPConnection(host, port, timeout=10)
        while time.perf_counter() < end:
            t0 = time.perf_counter()
            try:
                conn.request("GET", path)
                resp = conn.getresponse()
                resp.read()
            except (OSError, http.client.HTTPException):
                errs[i] += 1
                conn.close()
                conn = http.client.HTTPConnection(host, port, timeout=10)
                continue
            lat[i].append(time.perf_counter() - t0)
            if resp.status // 100 != 2:
                bad[i] += 1
        conn.close()

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(connections)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    all_lat = np.array([x for xs in lat for x in xs]) * 1e3
    if all_lat.size == 0:
        all_lat = np.array([np.inf])
    return {
        "requests": int(sum(len(x) for x in lat)),
        "requests_per_s": sum(len(x) for x in lat) / wall,
        "p50_ms": float(np.percentile(all_lat, 50)),
        "p90_ms": float(np.percentile(all_lat, 90)),
        "p99_ms": float(np.percentile(all_lat, 99)),
        "max_ms": float(all_lat.max()),
        "non_2xx": sum(bad),
        "errors": sum(errs),
    }


def bench(*, tool: str, connections: int, threads: int, duration: float, tmp: Path) -> RestResult:
    from beaconloc.bench.common import cpu_seconds
    from beaconloc.demo import register_world
    from beaconloc.http_client import http as http_json
    from beaconloc.stack import LocalStack

    stack = LocalStack(tmp, extra_env={"BEACONLOC_VIEWER": "false"})
    try:
        stack.start_router()
        stack.start_server()
        register_world(stack.api, 20, 6)
        stack.start("robots", "robots", "--count", "1", "--connect", stack.endpoint)
        path = "/api/v1/robots/r1/pose"
        end = time.monotonic() + 30
        while http_json("GET", stack.base + path)[0] != 200:
            if time.monotonic() > end:
                raise RuntimeError(f"no pose for r1: {stack.log('server')}")
            time.sleep(0.2)
        pid = stack.procs["server"].pid
        cpu0, w0 = cpu_seconds(pid), time.monotonic()
        if tool == "wrk":
            cmd = ["wrk", f"-t{threads}", f"-c{connections}", f"-d{duration:g}s", "--latency"]
            out = subprocess.run(
                [*cmd, stack.base + path], capture_output=True, text=True, check=True
            ).stdout
            res = parse_wrk(out)
        else:
            res = _python_load("127.0.0.1", stack.http_port, path, connections, duration)
        cpu = 100.0 * (cpu_seconds(pid) - cpu0) / (time.monotonic() - w0)
        if stack.procs["server"].poll() is not None:
            raise RuntimeError(f"the server died under load: {stack.log('server')}")
    finally:
        stack.close()
    return RestResult(
        tool=tool,
        connections=connections,
        threads=threads if tool == "wrk" else connections,
        duration_s=duration,
        requests=int(res.get("requests", 0)),
        requests_per_s=round(res.get("requests_per_s", 0.0), 1),
        p50_ms=round(res.get("p50_ms", float("nan")), 2),
        p90_ms=round(res.get("p90_ms", float("nan")), 2),
        p99_ms=round(res.get("p99_ms", float("nan")), 2),
        max_ms=round(res.get("max_ms", float("nan")), 2),
        non_2xx=int(res.get("non_2xx", 0)),
        errors=int(res.get("errors", 0)),
        server_cpu_pct=round(cpu, 1),
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tool", choices=["wrk", "python"], default="wrk", help="load generator")
    p.add_argument(
        "--connections", type=int, nargs="+", default=[1, 8, 32], help="open connections"
    )
    p.add_argument("--threads", type=int, default=1, help="wrk threads")
    p.add_argument("--duration", type=float, default=15.0, help="seconds per run")
    p.add_argument("--json", action="store_true", help="print the results as JSON")


def run(args: argparse.Namespace) -> int:
    if args.tool == "wrk" and shutil.which("wrk") is None:
        print(
            "error: wrk is not installed (Debian/Ubuntu: apt-get install wrk); "
            "or run with --tool python (a built-in client that shares the cores)",
            file=sys.stderr,
        )
        return 2
    if min(args.connections) < 1 or args.duration <= 0 or args.threads < 1:
        print("error: --connections ≥ 1, --threads ≥ 1, --duration > 0", file=sys.stderr)
        return 2
    results = []
    with tempfile.TemporaryDirectory(prefix="beaconloc-rest-") as tmp:
        for c in args.connections:
            results.append(
                bench(
                    tool=args.tool,
                    connections=c,
                    threads=min(args.threads, c),
                    duration=args.duration,
                    tmp=Path(tmp) / f"c{c}",
                )
            )
    if args.json:
        print(json.dumps([asdict(r) for r in results], indent=1))
        return 0
    print(f"bench rest: GET /api/v1/robots/r1/pose, {args.tool}, {args.duration:g} s per run")
    print("| connections | requests/s | p50 ms | p90 ms | p99 ms | max ms | non-2xx | errors "
          "| server CPU % |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(
            f"| {r.connections} | {r.requests_per_s:.0f} | {r.p50_ms:.2f} | {r.p90_ms:.2f} "
            f"| {r.p99_ms:.2f} | {r.max_ms:.2f} | {r.non_2xx} | {r.errors} "
            f"| {r.server_cpu_pct:.0f} |"
        )
    return 0
