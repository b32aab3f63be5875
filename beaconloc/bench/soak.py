"""``beaconloc bench soak``: the whole stack under a steady load for a long time.

Router, server and one process simulating N robots at 10 Hz, all on this machine over
loopback (``beaconloc.stack``), for ``--duration`` seconds after a warm-up. This
command subscribes to every robot's ``landmarks`` and ``pose`` keys and measures, per
observation frame, the time from the landmark message to the server's pose for the same
robot and robot time (as ``bench service`` does). Every ``--sample`` seconds it records
each process's resident memory (VmRSS from /proc) and the server's ``/metrics``. At the
end it reports latency p50/p99/max over the whole run and per minute, frames without a
pose (dropped), RSS at start (after the warm-up), end and its maximum, the server's
growth between the two halves of the run, and errors: processes that died, ERROR lines
and tracebacks in the logs, messages the server rejected or dropped.

The verdict (exit status 0 either way; ``--json`` for machines): p99 ≤ 20 ms, ≤ 0.1%
dropped, no error, and the server's RSS at the end within ``--rss-bound-mb`` of its RSS
after the warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from beaconloc.bench.common import cpu_seconds
from beaconloc.bench.service import LatencyProbe, start_server_and_robots
from beaconloc.http_client import http
from beaconloc.stack import LocalStack

P99_TARGET_MS = 20.0
DROPPED_TARGET_PCT = 0.1


def rss_mb(pid: int) -> float:
    """Resident memory of a process (MB), from /proc/<pid>/status."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def machinecpu_seconds() -> float:
    """CPU seconds spent busy on the whole machine (all cores), from /proc/stat."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _metric_values(text: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            try:
                out[name] = float(value)
            except ValueError:
                continue
    return out


@dataclass
class SoakResult:
    robots: int
    rate_hz: float
    particles: int
    duration_s: float
    frames: int
    poses: int
    dropped: int
    dropped_pct: float
    p50_ms: float
    p99_ms: float
    max_ms: float
    per_minute_p99_ms: list[float]
    rss_mb_start: dict[str, float]
    rss_mb_end: dict[str, float]
    rss_mb_max: dict[str, float]
    server_rss_growth_second_half_mb: float
    rss_samples: list[dict[str, float]]
    cpu_pct: dict[str, float]
    other_cpu_pct: float
    """CPU used meanwhile by processes outside the stack (100 = one core): a shared
    machine's other load, which the figures above had to live with."""
    errors: list[str]
    rejected: float
    dropped_by_server: float
    pose_before_landmarks: int
    """Frames whose pose reached this command before their landmark message did: this
    command's own callbacks lagged (a loaded machine), or the server applied the frame
    after hold_s without its landmarks. Counted as answered, left out of the latency."""
    robots_online_end: float
    rss_bound_mb: float
    verdict: dict[str, bool] = field(default_factory=dict)

    @property
    def meets_target(self) -> bool:
        return all(self.verdict.values())


def _log_errors(name: str, text: str) -> list[str]:
    bad = [
        line.strip()
        for line in text.splitlines()
        if re.search(r"\b(ERROR|CRITICAL)\b|Traceback \(most recent", line)
    ]
    return [f"{name}: {line[:200]}" for line in bad[:20]] + (
        [f"{name}: ... {len(bad) - 20} more"] if len(bad) > 20 else []
    )


def soak(
    n_robots: int,
    *,
    duration: float,
    warmup: float = 10.0,
    rate_hz: float = 10.0,
    particles: int = 1000,
    workers: int = 1,
    sample_s: float = 5.0,
    rss_bound_mb: float = 64.0,
    tmp: Path,
    progress: bool = True,
) -> SoakResult:
    stack = LocalStack(
        tmp,
        extra_env={
            "BEACONLOC_PARTICLES": str(particles),
            "BEACONLOC_WORKERS": str(workers),
            "BEACONLOC_VIEWER": "false",
        },
    )
    samples: list[dict[str, float]] = []
    errors: list[str] = []
    probe = None
    metrics: dict[str, float] = {}
    try:
        stack.start_router()
        probe = LatencyProbe(stack.endpoint)
        start_server_and_robots(stack, n_robots, rate_hz)
        time.sleep(warmup)
        pids = {name: p.pid for name, p in stack.procs.items()}
        cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items()}
        me0, machine0 = cpu_seconds(os.getpid()), machinecpu_seconds()
        w0 = time.monotonic()
        t0 = time.perf_counter()
        probe.measuring.set()
        next_sample = w0
        while True:
            now = time.monotonic()
            for name, p in stack.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited ({p.returncode}): {stack.log(name)}")
            if now >= next_sample:
                row = {"t_s": round(now - w0, 1)}
                row.update({f"rss_{n}": round(rss_mb(pid), 1) for n, pid in pids.items()})
                samples.append(row)
                if progress:
                    print(
                        f"  [{row['t_s']:.0f} s] "
                        + ", ".join(
                            f"{k[4:]} {v:.0f} MB" for k, v in row.items() if k.startswith("rss_")
                        ),
                        file=sys.stderr,
                        flush=True,
                    )
                next_sample += sample_s
            if now - w0 >= duration:
                break
            time.sleep(min(0.5, max(0.0, next_sample - time.monotonic())))
        probe.measuring.clear()
        wall = time.monotonic() - w0
        cpu = {n: 100.0 * (cpu_seconds(pid) - cpu0[n]) / wall for n, pid in pids.items()}
        cpu["bench"] = 100.0 * (cpu_seconds(os.getpid()) - me0) / wall
        other = 100.0 * (machinecpu_seconds() - machine0) / wall - sum(cpu.values())
        end_row = {"t_s": round(wall, 1)}
        end_row.update({f"rss_{n}": round(rss_mb(pid), 1) for n, pid in pids.items()})
        samples.append(end_row)
        time.sleep(2.0)  # the last poses
        status, text = 0, ""
        try:
            import urllib.request

            with urllib.request.urlopen(f"{stack.base}/metrics", timeout=5.0) as resp:
                status, text = resp.status, resp.read().decode()
        except OSError as err:
            errors.append(f"/metrics unreachable: {err}")
        if status == 200:
            metrics = _metric_values(text)
        if http("GET", f"{stack.base}/readyz")[0] != 200:
            errors.append("server not ready at the end")
        seen = probe.pairs()
    finally:
        if probe is not None:
            probe.close()
        stack.close()
    for name in ("server", "router", "robots"):
        errors += _log_errors(name, _full_log(tmp / f"{name}.log"))

    lat, when = seen.latency_s, seen.seen_at - t0
    if len(lat) == 0:
        lat, when = np.array([np.inf]), np.array([0.0])
    per_minute = []
    for m0 in np.arange(0.0, max(when.max(), 1e-9), 60.0):
        sel = (when >= m0) & (when < m0 + 60.0)
        if sel.any():
            per_minute.append(round(float(np.percentile(lat[sel], 99) * 1e3), 1))
    names = [k for k in samples[0] if k.startswith("rss_")]
    start = {k[4:]: samples[0][k] for k in names}
    end = {k[4:]: samples[-1][k] for k in names}
    peak = {k[4:]: max(s[k] for s in samples) for k in names}
    half = [s["rss_server"] for s in samples if s["t_s"] >= wall / 2]
    growth = (half[-1] - half[0]) if len(half) >= 2 else 0.0
    rejected = sum(v for k, v in metrics.items() if k.startswith("beaconloc_messages_rejected"))
    dropped_server = metrics.get("beaconloc_messages_dropped_total", float("nan"))
    p50, p99, worst = seen.percentiles_ms()
    result = SoakResult(
        robots=n_robots,
        rate_hz=rate_hz,
        particles=particles,
        duration_s=round(wall, 1),
        frames=seen.frames,
        poses=seen.answered,
        dropped=seen.frames - seen.answered,
        dropped_pct=seen.dropped_pct,
        p50_ms=p50,
        p99_ms=p99,
        max_ms=worst,
        per_minute_p99_ms=per_minute,
        rss_mb_start=start,
        rss_mb_end=end,
        rss_mb_max=peak,
        server_rss_growth_second_half_mb=round(growth, 1),
        rss_samples=samples,
        cpu_pct={k: round(v, 1) for k, v in cpu.items()},
        other_cpu_pct=round(max(0.0, other), 1),
        errors=errors,
        rejected=rejected,
        dropped_by_server=dropped_server,
        pose_before_landmarks=seen.pose_first,
        robots_online_end=metrics.get('beaconloc_robots{state="online"}', float("nan")),
        rss_bound_mb=rss_bound_mb,
    )
    result.verdict = {
        "p99_ms<=20": result.p99_ms <= P99_TARGET_MS,
        "dropped<=0.1%": result.dropped_pct <= DROPPED_TARGET_PCT,
        "no_errors": not errors and rejected == 0,
        "rss_bounded": end.get("server", 0.0) - start.get("server", 0.0) <= rss_bound_mb,
    }
    return result


def _full_log(path: Path) -> str:
    return path.read_text(errors="replace") if path.exists() else ""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robots", type=int, nargs="+", default=[100], help="robot counts (one run each)"
    )
    p.add_argument("--duration", type=float, default=600.0, help="measured seconds per run")
    p.add_argument("--warmup", type=float, default=10.0, help="seconds before measuring")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second per robot")
    p.add_argument("--particles", type=int, default=1000, help="particles per robot")
    p.add_argument("--workers", type=int, default=1, help="server filter worker threads")
    p.add_argument("--sample", type=float, default=5.0, help="seconds between RSS samples")
    p.add_argument(
        "--rss-bound-mb",
        type=float,
        default=64.0,
        help="allowed growth of the server's RSS from the end of the warm-up to the end",
    )
    p.add_argument("--json", action="store_true", help="print the results as JSON")


def run(args: argparse.Namespace) -> int:
    if min(args.robots) < 1 or args.duration <= 0 or args.rate <= 0 or args.particles < 10:
        print("error: --robots ≥ 1, --duration > 0, --rate > 0, --particles ≥ 10", file=sys.stderr)
        return 2
    results = []
    with tempfile.TemporaryDirectory(prefix="beaconloc-soak-") as tmp:
        for n in args.robots:
            print(
                f"bench soak: {n} robots at {args.rate:g} Hz, {args.particles} particles, "
                f"{args.duration:g} s after {args.warmup:g} s warm-up",
                file=sys.stderr,
                flush=True,
            )
            results.append(
                soak(
                    n,
                    duration=args.duration,
                    warmup=args.warmup,
                    rate_hz=args.rate,
                    particles=args.particles,
                    workers=args.workers,
                    sample_s=args.sample,
                    rss_bound_mb=args.rss_bound_mb,
                    tmp=Path(tmp) / f"n{n}",
                )
            )
    if args.json:
        print(
            json.dumps([{**asdict(r), "meets_target": r.meets_target} for r in results], indent=1)
        )
        return 0
    print(
        "| robots | duration s | frames | p50 ms | p99 ms | max ms | dropped | server RSS MB "
        "start → end (max) | 2nd-half growth MB | CPU % server / router / robots / other "
        "| errors "
        "| target |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        cpu = " / ".join(f"{r.cpu_pct.get(k, 0.0):.0f}" for k in ("server", "router", "robots"))
        cpu += f" / {r.other_cpu_pct:.0f}"
        print(
            f"| {r.robots} | {r.duration_s:.0f} | {r.frames} | {r.p50_ms:.1f} | {r.p99_ms:.1f} "
            f"| {r.max_ms:.1f} | {r.dropped} ({r.dropped_pct:.2f}%) "
            f"| {r.rss_mb_start['server']:.0f} → {r.rss_mb_end['server']:.0f} "
            f"({r.rss_mb_max['server']:.0f}) | {r.server_rss_growth_second_half_mb:+.1f} | {cpu} "
            f"| {len(r.errors) + int(r.rejected)} | {'met' if r.meets_target else 'missed'} |"
        )
        print(f"  per-minute p99 ms: {r.per_minute_p99_ms}")
        print(
            f"  server: {r.dropped_by_server:.0f} messages not applied (late, duplicate or "
            f"rejected); {r.pose_before_landmarks} poses seen before their landmark message"
        )
        for e in r.errors:
            print(f"  error: {e}")
        failed = [k for k, ok in r.verdict.items() if not ok]
        if failed:
            print(f"  missed: {', '.join(failed)}")
    return 0
