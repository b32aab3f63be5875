"""The CARMEN log reader on hand-made logs of both kinds (corrected: odometry rebuilt from
the restarting ODOM lines; raw ``.clf``: odometry from the FLASER fields), gzipped or not,
its refusals, and the real Intel log."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from server.protocol.carmen import (
    MAX_BEAMS,
    MAX_LINE_CHARS,
    CarmenError,
    beam_geometry,
    read_carmen,
)
from tests.support import INTEL_LOG, needs_intel

HALF_PI = math.pi / 2

# C0 = (1, 1, 0), C1 = (2.1, 1.1, 0.1), C2 = (2.1, 1.1, 0.1 + π/2). Before scan 0 the raw
# odometry reaches (0.5, 0, 0); between scans 0 and 1 the ODOM lines are C0 ⊕ (1, 0, 0);
# between 1 and 2, C1 ⊕ (0, 0, π/2).
CORRECTED = f"""\
# message formats defined: PARAM SYNC ODOM FLASER RLASER TRUEPOS
PARAM robot_frontlaser_offset 0.1 nohost 0
ODOM 0 0 0 0 0 0 0.1 pippo 0.1
ODOM 0.5 0 0 0 0 0 0.2 pippo 0.2
FLASER 4 1.0 2.0 3.0 81.83 1 1 0 1 1 0 0.3 pippo 0.3
ODOM 1 1 0 0 0 0 0 pippo 0
NEFF 15
ODOM 1.5 1 0 0 0 0 0.35 pippo 0.35
ODOM 2 1 0 0 0 0 0.4 pippo 0.4
FLASER 4 1.5 2.5 3.5 4.5 2.1 1.1 0.1 2.1 1.1 0.1 0.5 pippo 0.5
ODOM 2.1 1.1 0.1 0 0 0 0 pippo 0
NEFF 14.5
ODOM 2.1 1.1 {0.1 + HALF_PI!r} 0 0 0 0.6 pippo 0.6
FLASER 4 1 1 1 1 2.1 1.1 {0.1 + HALF_PI!r} 2.1 1.1 {0.1 + HALF_PI!r} 0.7 pippo 0.7
"""

# x y theta and odom_* differ (a raw log's localized pose and odometry); ODOM lines move on.
RAW = """\
FLASER 3 1 2 3 0.5 0.0 0.1 0.4 0.0 0.1 10.0 host 10.0
ODOM 0.45 0 0.1 0.1 0 0 10.05 host 10.05
ODOM 0.5 0 0.12 0.1 0 0 10.1 host 10.1
RLASER 3 1 1 1 0 0 0 0 0 0 10.1 host 10.1
FLASER 3 4 5 6 0.6 0.1 0.2 0.55 0.05 0.15 10.2 host 10.2
ODOM 0.6 0.05 0.15 0.1 0 0 10.25 host 10.25
"""


def write(tmp_path: Path, name: str, text: str, *, gz: bool = False) -> Path:
    path = tmp_path / name
    if gz:
        with gzip.open(path, "wt") as fh:
            fh.write(text)
    else:
        path.write_text(text)
    return path


@pytest.mark.parametrize("gz", [False, True])
def test_corrected_log_rebuilds_the_raw_odometry(tmp_path: Path, gz: bool) -> None:
    log = read_carmen(write(tmp_path, "intel.log.gz" if gz else "intel.log", CORRECTED, gz=gz))
    assert log.kind == "corrected" and log.n_scans == 3
    assert log.reference is not None
    np.testing.assert_allclose(
        log.reference, [[1, 1, 0], [2.1, 1.1, 0.1], [2.1, 1.1, 0.1 + HALF_PI]]
    )
    np.testing.assert_allclose(
        log.odometry, [[0.5, 0, 0], [1.5, 0, 0], [1.5, 0, HALF_PI]], atol=1e-12
    )
    assert log.ranges.dtype == np.float32 and log.ranges.shape == (3, 4)
    np.testing.assert_array_equal(log.ranges[0], np.float32([1, 2, 3, 81.83]))
    np.testing.assert_allclose(log.times, [0.3, 0.5, 0.7])
    np.testing.assert_array_equal(log.lines, [5, 10, 14])
    assert log.sensor_pose == (0.1, 0.0, 0.0)
    assert log.params["robot_frontlaser_offset"] == "0.1"
    assert log.odom_messages == 7 and log.ignored == {"NEFF": 2}
    assert log.angle_min == -HALF_PI and log.angle_increment == pytest.approx(math.pi / 3)
    np.testing.assert_allclose(log.angles[[0, -1]], [-HALF_PI, HALF_PI])


def test_no_odom_between_scans_means_no_motion(tmp_path: Path) -> None:
    text = (
        "FLASER 2 1 1 0 0 0 0 0 0 1.0 h 1.0\n"
        "ODOM 0 0 0 0 0 0 0 h 0\n"
        "FLASER 2 1 1 1 0 0.5 1 0 0.5 2.0 h 2.0\n"
        "FLASER 2 1 1 2 0 0.5 2 0 0.5 3.0 h 3.0\n"
    )
    log = read_carmen(write(tmp_path, "c.log", text), kind="corrected")
    np.testing.assert_allclose(log.odometry, np.zeros((3, 3)))
    assert log.reference is not None and log.reference[2, 0] == 2.0


def test_raw_log_takes_the_odometry_from_the_scans(tmp_path: Path) -> None:
    log = read_carmen(write(tmp_path, "robot.clf", RAW))
    assert log.kind == "raw" and log.reference is None
    np.testing.assert_allclose(log.poses, [[0.5, 0.0, 0.1], [0.6, 0.1, 0.2]])
    np.testing.assert_allclose(log.odometry, [[0.4, 0.0, 0.1], [0.55, 0.05, 0.15]])
    assert log.ignored == {"RLASER": 1} and log.odom_messages == 3
    assert log.sensor_pose == (0.0, 0.0, 0.0)
    # a corrected log read as raw keeps its FLASER fields, and the other way round
    assert read_carmen(write(tmp_path, "c.log", CORRECTED), kind="raw").reference is None
    forced = read_carmen(write(tmp_path, "r.clf", RAW), kind="corrected")
    assert forced.reference is not None


def test_beam_geometry_of_carmen_front_lasers() -> None:
    assert beam_geometry(180) == (-HALF_PI, math.pi / 180)
    assert beam_geometry(361) == (-HALF_PI, math.pi / 360)
    lo, inc = beam_geometry(5)
    assert lo == -HALF_PI and lo + 4 * inc == pytest.approx(HALF_PI)


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("FLASER x 1 2", "FLASER needs a beam count"),
        (f"FLASER {MAX_BEAMS + 1} 1", f"beam count must be 1..{MAX_BEAMS}"),
        ("FLASER 2 1 2 0 0 0 0 0 0", "needs 9 numbers after the count, got 8"),
        ("FLASER 2 1 nan 0 0 0 0 0 0 1 h 1", "range 1 must be finite"),
        ("FLASER 2 1 -1 0 0 0 0 0 0 1 h 1", "range 1 must be finite and in [0"),
        ("FLASER 2 1 1 0 zero 0 0 0 0 1 h 1", "FLASER pose: not a number: 'zero'"),
        ("FLASER 2 1 1 1e9 0 0 0 0 0 1 h 1", "FLASER pose[0]: must be <= 10000 m"),
        ("FLASER 2 1 1 0 0 0 0 0 0 inf h 1", "FLASER timestamp: must be finite"),
        ("ODOM 0 0 0", "ODOM needs 7 numbers, got 3"),
        ("PARAM lonely", "PARAM needs a name and a value"),
        ("FLASER 3 1 1 1 0 0 0 0 0 0 1 h 1", "FLASER has 3 ranges, the log's first scan 2"),
    ],
)
def test_malformed_lines_are_refused_by_line(tmp_path: Path, line: str, message: str) -> None:
    good = "# header\nFLASER 2 1 1 0 0 0 0 0 0 0.5 h 0.5\n"
    path = write(tmp_path, "bad.log", good + line + "\n")
    with pytest.raises(CarmenError) as err:
        read_carmen(path)
    assert str(err.value).startswith(f"{path} line 3: ") and message in str(err.value)


def test_bounds_on_the_whole_log(tmp_path: Path) -> None:
    with pytest.raises(CarmenError, match="no FLASER scan"):
        read_carmen(write(tmp_path, "empty.log", "# nothing\nODOM 0 0 0 0 0 0 0 h 0\n"))
    long = "FLASER 1 " + "1" * (MAX_LINE_CHARS + 5) + "\n"
    with pytest.raises(CarmenError, match=f"line 1: longer than {MAX_LINE_CHARS}"):
        read_carmen(write(tmp_path, "long.log", long))
    with pytest.raises(CarmenError, match="line 1: not ASCII"):
        read_carmen(write(tmp_path, "bin.log", "FLASER \u00e9\n"))


@needs_intel
def test_the_intel_log() -> None:
    log = read_carmen(INTEL_LOG)
    assert log.kind == "corrected" and log.n_scans == 910 and log.ranges.shape == (910, 180)
    assert log.ignored == {"NEFF": 910}
    assert log.reference is not None
    np.testing.assert_array_equal(log.poses, log.reference)
    assert 2640 < log.times[-1] - log.times[0] < 2660
    # The README's figure: rebuilt this way the odometry drifts 62 m and 2.6 rad by the end
    # (the start of both aligned).
    ref, odo = log.reference, log.odometry
    c, s = math.cos(ref[0, 2] - odo[0, 2]), math.sin(ref[0, 2] - odo[0, 2])
    d = odo[:, :2] - odo[0, :2]
    aligned = ref[0, :2] + np.column_stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]])
    heading = np.angle(np.exp(1j * (odo[-1, 2] - odo[0, 2] + ref[0, 2] - ref[-1, 2])))
    assert 58 < np.hypot(*(aligned[-1] - ref[-1, :2])) < 66
    assert 2.4 < abs(heading) < 2.8
    # no-return beams, and nothing else, are at or beyond range_max
    assert (log.ranges >= log.range_max).sum() == 4172
