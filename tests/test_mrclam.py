"""The UTIAS MRCLAM importer: parsing and its errors, the barcode mapping, exact integration
of irregular commands, ground-truth interpolation, noise, and the real dataset 6."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from beaconloc.cli import main
from server.protocol.mrclam import (
    MAD_TO_SIGMA,
    NOMINAL_SIGMA_BEARING_DEG,
    NOMINAL_SIGMA_RANGE_M,
    NOMINAL_SIGMA_RANGE_PER_M,
    MrclamError,
    range_noise_terms,
    read_mrclam,
)
from server.protocol.scenario import read_scenario
from tests.support import MRCLAM_DIR, needs_mrclam

HEADER = "# UTIAS Multi-Robot Cooperative Localization and Mapping Dataset\r\n# test data\r\n"
"""Two comment lines: the first data line of every synthetic file is line 3."""

BARCODES = {1: 5, 2: 14, 6: 63, 7: 81, 8: 7}  # subject -> barcode
LANDMARKS = {6: (2.0, 1.0), 7: (-1.0, 3.0), 8: (0.5, -2.0)}
ODOMETRY = [  # irregular stamps; the command changes at 0.40 s (0.37 s after the first)
    (0.03, 0.2, 0.5),
    (0.11, 0.2, 0.5),
    (0.262, 0.2, 0.5),
    (0.40, 0.1, -0.2),
    (0.517, 0.1, -0.2),
    (0.771, 0.1, -0.2),
    (1.05, 0.0, 0.0),
]
T0 = 0.03  # the later of the first odometry (0.03) and the first ground truth (0.0)


def truth_at(t: float) -> tuple[float, float, float]:
    """The synthetic ground truth: linear in x, y and in the heading, which passes pi."""
    theta = 3.0 + 1.0 * t
    return 1.0 + 0.5 * t, 2.0 - t, math.atan2(math.sin(theta), math.cos(theta))


def exact_reading(t: float, subject: int) -> tuple[float, float]:
    x, y, th = truth_at(t)
    lx, ly = LANDMARKS[subject]
    b = math.atan2(ly - y, lx - x) - th
    return math.hypot(lx - x, ly - y), math.atan2(math.sin(b), math.cos(b))


def reading_rows() -> list[tuple[float, int, float, float]]:
    """(time, barcode, range, bearing): landmark readings with range residuals of exactly
    +-0.05 m, two robot readings, one unknown barcode, one before the time span."""
    rows: list[tuple[float, int, float, float]] = []
    for i, t in enumerate([0.079, 0.081, 0.2, 0.35, 0.35, 0.5, 0.64, 0.9]):
        subject = (6, 7, 8)[i % 3]
        r, b = exact_reading(t, subject)
        rows.append((t, BARCODES[subject], r + (0.05 if i % 2 == 0 else -0.05), b))
    rows += [(0.3, 14, 1.5, 0.1), (0.6, 5, 2.0, -0.1), (0.7, 99, 1.0, 0.0), (-0.05, 63, 1.0, 0.0)]
    return sorted(rows, key=lambda row: row[0])


def write(path: Path, lines: list[str]) -> None:
    path.write_bytes((HEADER + "".join(f"{line} \r\n" for line in lines)).encode())


def make_dataset(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    write(root / "Barcodes.dat", [f"  {s} \t {b}" for s, b in BARCODES.items()])
    write(
        root / "Landmark_Groundtruth.dat",
        [f"{s}\t{x}\t{y}\t0.0001\t0.0002" for s, (x, y) in LANDMARKS.items()],
    )
    write(root / "Robot1_Odometry.dat", [f"{t:.3f}\t{v}\t{w}" for t, v, w in ODOMETRY])
    write(
        root / "Robot1_Measurement.dat",
        [f"{t:.3f}\t{code}\t{r!r}\t{b!r}" for t, code, r, b in reading_rows()],
    )
    gt_lines = []
    for k in range(25):  # 0.0 .. 1.2 s every 0.05 s
        x, y, th = truth_at(0.05 * k)
        gt_lines.append(f"{0.05 * k:.3f}\t{x!r}\t{y!r}\t{th!r}")
    write(root / "Robot1_Groundtruth.dat", gt_lines)
    return root


@pytest.fixture
def dataset(tmp_path: Path) -> Path:
    return make_dataset(tmp_path / "MRCLAM_Test")


# --------------------------------------------------------------------------- the format


def test_time_base_barcodes_and_dropped_readings(dataset: Path) -> None:
    sc, report = read_mrclam(dataset, 1)
    # steps every 0.1 s from 0.03 s to the last odometry time 1.05 s (ground truth runs on)
    assert sc.n_steps == 11 and report.n_steps == 11
    assert report.duration_s == pytest.approx(1.0)
    assert sc.groundtruth is not None
    np.testing.assert_allclose(sc.groundtruth.t, 0.1 * np.arange(11))
    assert sc.meta["source"]["t0_unix_s"] == pytest.approx(T0)
    # landmarks keep their subject numbers; barcodes 63/81/7 became subjects 6/7/8
    assert sc.landmarks.ids.tolist() == [6, 7, 8]
    assert set(sc.observations.landmark_id.tolist()) == {6, 7, 8}
    assert report.readings_kept == 8 == len(sc.observations.step)
    assert report.robot_readings_dropped == 2
    assert report.unknown_readings_dropped == 1
    assert report.outside_span_dropped == 1
    assert sc.meta["import"]["robot_readings_dropped"] == 2
    # nearest step: 0.079 s -> step 0, 0.081 s -> step 1, 0.35 s -> step 3, 0.9 s -> step 9
    assert sc.observations.step.tolist() == [0, 1, 2, 3, 3, 5, 6, 9]
    first = reading_rows()[1]  # (0.079, 63, ...) after the one before the span
    assert sc.observations.range[0] == first[2] and sc.observations.bearing[0] == first[3]
    # command gaps: 0.138 s, 0.254 s and 0.279 s are not over 0.5 s
    assert report.command_gaps == 0 and report.longest_command_gap_s == pytest.approx(0.279)


def test_irregular_commands_integrate_to_the_hand_computed_arc(dataset: Path) -> None:
    sc, _ = read_mrclam(dataset, 1)
    odo = sc.odometry
    assert odo[0].tolist() == [0.0, 0.0, 0.0]
    # step 1, [0.03, 0.13]: one arc of v=0.2, w=0.5 for 0.1 s
    r = 0.2 / 0.5
    np.testing.assert_allclose(
        odo[1], [r * math.sin(0.05), r * (1 - math.cos(0.05)), 0.05], atol=1e-12
    )
    # step 4, [0.33, 0.43]: 0.07 s of (0.2, 0.5), then 0.03 s of (0.1, -0.2) from heading 0.035
    th1 = 0.5 * 0.07
    dx1, dy1 = r * math.sin(th1), r * (1 - math.cos(th1))
    th2 = th1 - 0.2 * 0.03
    r2 = 0.1 / -0.2
    dx2, dy2 = r2 * (math.sin(th2) - math.sin(th1)), r2 * (math.cos(th1) - math.cos(th2))
    np.testing.assert_allclose(odo[4], [dx1 + dx2, dy1 + dy2, th2], atol=1e-12)
    # an Euler step of the same commands is wrong by far more than the tolerance above
    euler = [0.2 * 0.07 + 0.1 * 0.03, 0.0, th2]
    assert abs(odo[4][1] - euler[1]) > 1e-4
    # step 10, [0.93, 1.03]: still (0.1, -0.2) until the last stamp at 1.05 s
    r3 = 0.1 / -0.2
    np.testing.assert_allclose(
        odo[10], [r3 * math.sin(-0.02), r3 * (1 - math.cos(-0.02)), -0.02], atol=1e-12
    )


def test_composed_increments_equal_the_whole_arc(dataset: Path) -> None:
    sc, _ = read_mrclam(dataset, 1)
    x = y = th = 0.0
    for dx, dy, dth in sc.odometry[1:]:
        x, y = x + math.cos(th) * dx - math.sin(th) * dy, y + math.sin(th) * dx + math.cos(th) * dy
        th += dth
    # 0.37 s of (0.2, 0.5) then 0.63 s of (0.1, -0.2): two arcs from t0 to the last step
    a = 0.5 * 0.37
    x_ref, y_ref = 0.4 * math.sin(a), 0.4 * (1 - math.cos(a))
    b = a - 0.2 * 0.63
    x_ref += -0.5 * (math.sin(b) - math.sin(a))
    y_ref += -0.5 * (math.cos(a) - math.cos(b))
    np.testing.assert_allclose([x, y, th], [x_ref, y_ref, b], atol=1e-12)


def test_ground_truth_is_interpolated_across_the_heading_wrap(dataset: Path) -> None:
    sc, _ = read_mrclam(dataset, 1)
    assert sc.groundtruth is not None
    expected = np.array([truth_at(T0 + 0.1 * k) for k in range(sc.n_steps)])
    np.testing.assert_allclose(sc.groundtruth.poses[:, :2], expected[:, :2], atol=1e-9)
    dtheta = np.angle(np.exp(1j * (sc.groundtruth.poses[:, 2] - expected[:, 2])))
    np.testing.assert_allclose(dtheta, 0.0, atol=1e-9)
    assert (np.abs(sc.groundtruth.poses[:, 2]) <= math.pi).all()
    assert sc.groundtruth.poses[:, 2].min() < -3.0 < 3.0 < sc.groundtruth.poses[:, 2].max()


def test_room_is_the_landmarks_and_truth_box_with_a_metre_margin(dataset: Path) -> None:
    sc, _ = read_mrclam(dataset, 1)
    assert sc.groundtruth is not None
    xy = np.vstack([list(LANDMARKS.values()), sc.groundtruth.poses[:, :2]])
    np.testing.assert_allclose(sc.room, [*(xy.min(axis=0) - 1.0), *(xy.max(axis=0) + 1.0)])


def test_default_noise_is_nominal_and_estimated_noise_says_so(
    dataset: Path, tmp_path: Path
) -> None:
    sc, _ = read_mrclam(dataset, 1)
    assert sc.meta["noise"] == "nominal"
    assert sc.sensor.sigma_range == NOMINAL_SIGMA_RANGE_M
    assert sc.sensor.sigma_range_per_m == NOMINAL_SIGMA_RANGE_PER_M == 0.05
    assert sc.meta["noise_detail"]["range_sigma_per_m"] == NOMINAL_SIGMA_RANGE_PER_M
    assert sc.sensor.sigma_bearing_deg == NOMINAL_SIGMA_BEARING_DEG
    est, _ = read_mrclam(dataset, 1, estimate_noise=True)
    assert est.meta["noise"] == "estimated against ground truth"
    # the range residuals are exactly +-0.05 m: median 0, MAD 0.05; 8 readings make one
    # range bin, so no range-proportional term
    assert est.sensor.sigma_range == pytest.approx(MAD_TO_SIGMA * 0.05, rel=1e-6)
    assert est.sensor.sigma_range_per_m == 0.0
    assert len(est.meta["noise_detail"]["range_bins"]) == 1
    assert est.sensor.sigma_bearing_deg < 1e-4  # bearings exact
    assert est.meta["citation"].startswith("K. Y. K. Leung")
    out = tmp_path / "est"
    assert (
        main(["import", "mrclam", str(dataset), "--robot", "1", str(out), "--estimate-noise"]) == 0
    )
    doc = json.loads((out / "scenario.json").read_text())
    assert doc["noise"] == "estimated against ground truth"
    assert doc["source"] == {
        "format": "UTIAS MRCLAM",
        "dataset": "MRCLAM_Test",
        "robot": 1,
        "t0_unix_s": pytest.approx(T0),
    }
    back = read_scenario(out)
    assert back.sensor.sigma_range == pytest.approx(MAD_TO_SIGMA * 0.05, rel=1e-6)
    nominal = tmp_path / "nominal"
    assert main(["import", "mrclam", str(dataset), "--robot", "1", str(nominal)]) == 0
    assert json.loads((nominal / "scenario.json").read_text())["sensor"][
        "sigma_range_per_m"
    ] == pytest.approx(NOMINAL_SIGMA_RANGE_PER_M)
    assert read_scenario(nominal).sensor.sigma_range_per_m == NOMINAL_SIGMA_RANGE_PER_M


@pytest.mark.parametrize(
    ("a", "b", "tol_a"),
    # over 20 seeds the intercept is off by up to 0.036, 0.041, 0.004 and 0.023 (it is
    # poorly determined where the range term dominates), the per-metre term by < 0.0025
    [(0.05, 0.04, 0.045), (0.0, 0.06, 0.05), (0.08, 0.0, 0.006), (0.10, 0.05, 0.03)],
)
def test_range_noise_terms_recover_a_range_proportional_noise(
    a: float, b: float, tol_a: float
) -> None:
    rng = np.random.default_rng(17)
    r = rng.uniform(0.8, 7.0, 20000)
    res = 0.03 + rng.standard_normal(r.size) * np.hypot(a, b * r)  # a constant bias is ignored
    sigma_range, per_m, bins = range_noise_terms(r, res)
    assert len(bins) == 10 and sum(x["count"] for x in bins) == r.size
    assert sigma_range == pytest.approx(a, abs=tol_a)
    assert per_m == pytest.approx(b, abs=0.004)
    assert sigma_range >= 0 and per_m >= 0


def _replace_line(path: Path, line: int, text: str) -> None:
    lines = path.read_bytes().decode().split("\r\n")
    lines[line - 1] = text
    path.write_bytes("\r\n".join(lines).encode())


@pytest.mark.parametrize(
    ("change", "expected"),
    [
        (lambda d: (d / "Barcodes.dat").unlink(), "Barcodes.dat: required file is missing"),
        (
            lambda d: (d / "Robot1_Measurement.dat").unlink(),
            "Robot1_Measurement.dat: required file is missing",
        ),
        (
            lambda d: _replace_line(d / "Robot1_Odometry.dat", 5, "0.262\t0.2\tfast"),
            "Robot1_Odometry.dat line 5: field 3: 'fast' is not a number",
        ),
        (
            lambda d: _replace_line(d / "Robot1_Measurement.dat", 4, "0.081\t63\t1.2"),
            "Robot1_Measurement.dat line 4: 3 fields, expected 4",
        ),
        (
            lambda d: _replace_line(d / "Robot1_Groundtruth.dat", 6, "0.01\t1.0\t2.0\t0.0"),
            "Robot1_Groundtruth.dat line 6: time goes backwards (0.01 after 0.1 on line 5)",
        ),
        (
            lambda d: _replace_line(d / "Robot1_Odometry.dat", 4, "0.01\t0.2\t0.5"),
            "Robot1_Odometry.dat line 4: time goes backwards",
        ),
        (
            lambda d: (d / "Landmark_Groundtruth.dat").write_text("# nothing\r\n\r\n"),
            "Landmark_Groundtruth.dat: no data lines",
        ),
        (
            lambda d: (d / "Robot1_Measurement.dat").write_text(HEADER),
            "Robot1_Measurement.dat: no data lines",
        ),
        (
            lambda d: _replace_line(d / "Barcodes.dat", 7, "8\t63"),
            "Barcodes.dat line 7: barcode 63 listed twice",
        ),
        (
            lambda d: _replace_line(d / "Landmark_Groundtruth.dat", 5, "9\t0.5\t-2.0\t0\t0"),
            "Landmark_Groundtruth.dat line 5: subject 9 has no barcode in Barcodes.dat",
        ),
        (
            lambda d: _replace_line(d / "Landmark_Groundtruth.dat", 5, "2\t0.5\t-2.0\t0\t0"),
            "Landmark_Groundtruth.dat line 5: subject 2 is a robot",
        ),
        (
            lambda d: _replace_line(d / "Robot1_Measurement.dat", 3, "-0.050\t63\t-1.0\t0.0"),
            "Robot1_Measurement.dat line 3: range -1.0 is negative",
        ),
        (
            lambda d: _replace_line(d / "Robot1_Measurement.dat", 3, "-0.050\t63.5\t1.0\t0.0"),
            "Robot1_Measurement.dat line 3: barcode 63.5 is not an integer",
        ),
    ],
)
def test_malformed_dataset_names_file_line_and_problem(
    dataset: Path, change: object, expected: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert callable(change)
    change(dataset)
    with pytest.raises(MrclamError) as err:
        read_mrclam(dataset, 1)
    assert str(err.value).startswith(expected), str(err.value)
    out = dataset.parent / "out"
    assert main(["import", "mrclam", str(dataset), "--robot", "1", str(out)]) == 2
    assert f"error: {expected}" in capsys.readouterr().err
    assert not (out / "scenario.json").exists()


def test_a_robot_absent_from_the_dataset_is_named(
    dataset: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(MrclamError, match=r"Robot2_Odometry.dat: robot 2 is not in this dataset"):
        read_mrclam(dataset, 2)
    with pytest.raises(ValueError, match="robot must be 1-5"):
        read_mrclam(dataset, 7)
    with pytest.raises(MrclamError, match="not a directory"):
        read_mrclam(dataset / "nope", 1)
    assert main(["import", "mrclam", str(dataset), "--robot", "2", str(dataset / "o")]) == 2
    assert "robots present: 1" in capsys.readouterr().err


def test_import_refuses_to_overwrite_without_force(
    dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sc"
    args = ["import", "mrclam", str(dataset), "--robot", "1", str(out)]
    assert main(args) == 0
    summary = capsys.readouterr().out
    assert summary.count("\n") == 1
    assert "11 steps" in summary and "8 readings kept" in summary
    assert "2 robot readings dropped" in summary and "1 unknown-barcode" in summary
    assert main(args) == 2
    assert "already holds a scenario; pass --force" in capsys.readouterr().err
    assert main([*args, "--force", "--dt", "0.2"]) == 0
    assert read_scenario(out).n_steps == 6
    assert main([*args, "--force", "--dt", "0"]) == 2
    assert "--dt must be a positive" in capsys.readouterr().err


def test_too_short_an_overlap_is_an_error(dataset: Path) -> None:
    write(dataset / "Robot1_Odometry.dat", ["2.0\t0.1\t0.0", "2.05\t0.1\t0.0"])
    with pytest.raises(MrclamError, match="overlap for less than one step"):
        read_mrclam(dataset, 1)


# --------------------------------------------------------------------------- the real data


REAL = MRCLAM_DIR


@needs_mrclam
@pytest.mark.parametrize("robot", [1, 2])
def test_real_dataset_6_imports_into_a_valid_scenario(robot: int, tmp_path: Path) -> None:
    out = tmp_path / f"robot{robot}"
    assert main(["import", "mrclam", str(REAL), "--robot", str(robot), str(out)]) == 0
    sc = read_scenario(out)
    report = sc.meta["import"]
    assert sc.meta["noise"] == "nominal" and sc.meta["source"]["robot"] == robot
    assert sc.n_steps > 7000 and sc.groundtruth is not None  # over 12 minutes at 10 Hz
    assert set(sc.landmarks.ids.tolist()) == set(range(6, 21))
    assert set(sc.observations.landmark_id.tolist()) <= set(range(6, 21))
    assert report["robot_readings_dropped"] > 100  # the robots see each other
    assert report["readings_kept"] == len(sc.observations.step) > 1000
    # the integrated commands follow Vicon: the per-step and 1 s residuals are millimetres
    est, _ = read_mrclam(REAL, robot, estimate_noise=True)
    assert est.meta["noise"] == "estimated against ground truth"
    assert est.odometry_noise.sigma_xy < 0.005
    assert 0.03 < est.sensor.sigma_range < 0.3 and est.sensor.sigma_bearing_deg < 3.0
    # the camera's range noise grows with range (robot 1 about 1 cm/m, robot 2 about 5 cm/m)
    assert 0.005 < est.sensor.sigma_range_per_m < 0.1
