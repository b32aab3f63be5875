"""The load benchmarks' own logic: wrk's report parsed right, and a short soak of the
real stack that reports every figure (no speed is asserted: speed is for the commands)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from beaconloc.bench.rest import parse_wrk
from beaconloc.bench.soak import soak
from beaconloc.cli import build_parser, main

WRK_OUTPUT = """Running 10s test @ http://127.0.0.1:41235/api/v1/robots/r1/pose
  1 threads and 8 connections
  Thread Stats   Avg      Stdev     Max   +/- Stdev
    Latency     1.23ms  456.00us  12.34ms   90.00%
    Req/Sec     6.50k   300.00     7.00k    70.00%
  Latency Distribution
     50%  850.00us
     75%    1.30ms
     90%    1.60ms
     99%    3.20ms
  64712 requests in 10.00s, 40.00MB read
  Socket errors: connect 0, read 2, write 0, timeout 1
  Non-2xx or 3xx responses: 3
Requests/sec:   6471.20
Transfer/sec:      4.00MB
"""


def test_wrk_report_is_parsed() -> None:
    r = parse_wrk(WRK_OUTPUT)
    assert r["p50_ms"] == pytest.approx(0.85) and r["p99_ms"] == pytest.approx(3.2)
    assert r["p90_ms"] == pytest.approx(1.6) and r["max_ms"] == pytest.approx(12.34)
    assert r["requests_per_s"] == pytest.approx(6471.2) and r["requests"] == 64712
    assert r["non_2xx"] == 3 and r["errors"] == 3
    clean = parse_wrk(WRK_OUTPUT.replace("  Non-2xx or 3xx responses: 3\n", "").replace(
        "  Socket errors: connect 0, read 2, write 0, timeout 1\n", ""))  # fmt: skip
    assert clean["non_2xx"] == 0 and clean["errors"] == 0


def test_bench_commands_are_registered() -> None:
    parser = build_parser()
    for name in ("soak", "rest"):
        args = parser.parse_args(["bench", name, "--duration", "1"])
        assert callable(args._run) and args.duration == 1.0


def test_bench_rest_says_when_wrk_is_missing(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("PATH", "/nonexistent")
    assert main(["bench", "rest", "--tool", "wrk", "--duration", "1"]) == 2
    assert "wrk is not installed" in capsys.readouterr().err


@pytest.mark.slow
def test_a_short_soak_reports_every_figure(tmp_path: Path) -> None:
    r = soak(2, duration=4.0, warmup=3.0, sample_s=1.0, tmp=tmp_path, progress=False)
    assert r.frames >= 40 and r.poses >= r.frames - 4  # 2 robots × 10 Hz × 4 s
    assert r.errors == [] and r.rejected == 0
    assert set(r.rss_mb_start) == {"router", "server", "robots"}
    assert all(v > 10 for v in r.rss_mb_end.values())
    assert len(r.rss_samples) >= 4 and r.per_minute_p99_ms
    assert set(r.verdict) == {"p99_ms<=20", "dropped<=0.1%", "no_errors", "rss_bounded"}
    json.dumps(argparse.Namespace(**{"x": r.p99_ms}).__dict__)  # the figures are plain floats


def test_bench_store_replaces_and_deletes_while_reading(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(["bench", "store", "--landmarks", "3000", "--runs", "1", "--name-bytes", "5000"]) == 0
    )
    out = capsys.readouterr().out
    row = [line for line in out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(row) == 1, out
    replace, validate, delete, worst, reads = (float(c) for c in row[0].strip("|").split("|"))
    assert replace >= validate > 0 and delete > 0 and worst > 0 and reads >= 1, out


def test_bench_merge_reports_each_size_and_the_merge_keeps_every_map_landmark(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["bench", "merge", "--runs", "1"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert len(rows) == 3, out
    for row in rows:
        n_map, n_session, ms, matched, added, kept = (
            float(c.replace(",", "")) for c in row.strip("|").split("|")
        )
        assert ms > 0, out
        assert matched + added == n_session, out  # every session landmark fused or added
        assert matched + kept == n_map, out  # every map landmark fused or kept
        assert matched >= n_session // 2 * 0.9, out  # the noisy copies are found again
