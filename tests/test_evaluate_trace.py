"""``beaconloc evaluate --trace``: the CSV holds enough to recompute the trust figures of
``--json`` outside the project, with an implementation of their own."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from beaconloc.cli import main
from beaconloc.evaluate import TRACE_COLUMNS

CHI2_95 = 5.991  # chi-square, 2 dof, 95 %


@pytest.fixture(scope="module")
def scenario_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sc") / "run"
    args = ["simulate", str(out), "--landmarks", "20", "--beacons", "3", "--seed", "1"]
    assert main([*args, "--steps", "150"]) == 0
    return out


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == TRACE_COLUMNS
        return list(reader)


def _in_ellipse(px: float, py: float, mode: dict[str, object]) -> bool:
    """(p - mu)^T P^-1 (p - mu) <= 5.991 with the 2x2 inverse written out."""
    cov = mode["cov"]
    assert isinstance(cov, list)
    a, b, d = cov[0][0], cov[0][1], cov[1][1]
    det = a * d - b * b
    assert det > 0  # the filters' clouds are never flat here
    dx, dy = px - float(mode["x"]), py - float(mode["y"])  # type: ignore[arg-type]
    return (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det <= CHI2_95


def _recompute(rows: list[dict[str, str]]) -> tuple[float, float, float]:
    """(coverage95, overconfident_s, overconfident_tracking_s) from the trace's columns
    alone."""
    t = [float(r["t"]) for r in rows]
    first = next(k for k, r in enumerate(rows) if r["informative"] == "1")
    covered = scored = 0
    over = silent = 0.0
    gaps = sorted(t[k + 1] - t[k] for k in range(len(t) - 1))
    median = (gaps[(len(gaps) - 1) // 2] + gaps[len(gaps) // 2]) / 2
    for k, r in enumerate(rows):
        modes = json.loads(r["modes"])
        assert len(modes) == int(r["n_modes"]) >= 1
        tx, ty = float(r["truth_x"]), float(r["truth_y"])
        if t[k] >= t[first] + 1.0:
            scored += 1
            covered += any(_in_ellipse(tx, ty, m) for m in modes)
        err = math.hypot(float(r["x"]) - tx, float(r["y"]) - ty)
        (a, b), (_, d) = modes[0]["cov"][0][:2], modes[0]["cov"][1][:2]
        spread = math.sqrt((a + d) / 2 + math.sqrt(((a - d) / 2) ** 2 + b * b))
        if err > 1.0 and err > 3.0 * spread:
            lasts = t[k + 1] - t[k] if k + 1 < len(t) else median
            over += lasts
            # (the EKF reports no health: it never raises a flag)
            silent += lasts if r["health"] in ("tracking", "") else 0.0
    return covered / scored, over, silent


@pytest.mark.parametrize("strategy", ["none", "full", "ekf"])
def test_the_trace_recomputes_the_json_figures(
    scenario_dir: Path, tmp_path: Path, strategy: str, capsys: pytest.CaptureFixture[str]
) -> None:
    trace = tmp_path / "trace.csv"
    args = ["evaluate", str(scenario_dir), "--particles", "300", "--strategy", strategy]
    assert main([*args, "--json", "--trace", str(trace)]) == 0
    metrics = json.loads(capsys.readouterr().out)
    rows = _rows(trace)
    assert len(rows) == metrics["steps"] == 150
    coverage, over, silent = _recompute(rows)
    assert metrics["coverage95"] == pytest.approx(coverage, abs=1e-12)
    assert metrics["overconfident_s"] == pytest.approx(over, abs=1e-9)
    assert metrics["overconfident_tracking_s"] == pytest.approx(silent, abs=1e-9)
    assert 0.0 <= metrics["coverage95"] <= 1.0
    first = next(r for r in rows if r["informative"] == "1")
    assert metrics["coverage95_from_s"] >= float(first["t"]) + 1.0 - 1e-9
    # the reported covariance's six entries, and the estimate beside the truth
    r = rows[-1]
    assert float(r["cxx"]) > 0 and float(r["cyy"]) > 0 and float(r["ctt"]) > 0
    if strategy == "ekf":
        assert r["health"] == ""
        assert abs(float(r["x"]) - float(r["truth_x"])) < 0.5
    else:
        assert r["health"] in ("tracking", "uncertain", "lost", "ambiguous")


def test_a_trace_that_cannot_be_written_is_a_clear_error(
    scenario_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "absent" / "trace.csv"
    args = ["evaluate", str(scenario_dir), "--particles", "50", "--strategy", "none"]
    assert main([*args, "--trace", str(bad)]) == 2
    assert "--trace" in capsys.readouterr().err
    assert main(["evaluate", str(scenario_dir), "--pipeline", "visual", "--trace", "x.csv"]) == 2
