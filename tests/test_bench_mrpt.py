"""``beaconloc bench mrpt``: the MRPT rawlog writer, the missing-MRPT message, and (where
Debian's mrpt-apps is installed) one small comparison checked against kf-slam's own
error line."""

from __future__ import annotations

import argparse
import gzip
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest

from beaconloc.bench import mrpt as bm
from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.protocol.scenario import Scenario


@pytest.fixture(scope="module")
def small() -> Scenario:
    return simulate(SimConfig(n_landmarks=20, n_steps=150), 4)


class _Reader:
    """Reads back what :class:`bm._Archive` writes (the subset of MRPT's format we use)."""

    def __init__(self, data: bytes) -> None:
        self.data, self.i = data, 0

    def take(self, fmt: str) -> tuple[float | int, ...]:
        out = struct.unpack_from("<" + fmt, self.data, self.i)
        self.i += struct.calcsize("<" + fmt)
        return out

    def begin(self) -> tuple[str, int]:
        (n,) = self.take("B")
        assert int(n) & 0x80
        size = int(n) & 0x7F
        name = self.data[self.i : self.i + size].decode()
        self.i += size
        (version,) = self.take("B")
        return name, int(version)

    def end(self) -> None:
        assert self.take("B") == (0x88,)


def test_the_rawlog_holds_one_action_and_frame_per_step(tmp_path: Path, small: Scenario) -> None:
    path = tmp_path / "s.rawlog"
    written = bm.write_rawlog(path, small, turn=0.5)
    r = _Reader(gzip.decompress(path.read_bytes()))
    odometry, readings = [], []
    while r.i < len(r.data):
        assert r.begin() == ("CActionCollection", 0)
        assert r.take("I") == (1,)
        assert r.begin() == ("CActionRobotMovement2D", 7)
        assert r.take("I") == (0,)  # emOdometry
        assert r.begin() == ("CPose2D", 1)
        odometry.append(r.take("3d"))
        r.end()
        model = r.take("I6f")
        r.take("I6f")
        assert r.take("BBQ")[:2] == (0, 0)
        r.end()
        r.end()
        assert r.begin() == ("CSensoryFrame", 2)
        assert r.take("I") == (1,)
        assert r.begin() == ("CObservationBearingRange", 3)
        r.take("4f")
        assert r.begin() == ("CPose3D", 2)
        r.take("7d")
        r.end()
        r.take("QB3f")
        (n,) = r.take("I")
        readings.append([r.take("3fi") for _ in range(int(n))])
        assert r.take("I") == (0,)
        r.end()
        r.end()
        if len(odometry) > 2:  # a step's declared odometry noise
            assert model[5] == pytest.approx(small.odometry_noise.sigma_xy)
    # The anchor pair, then one pair per step; step 0 turns the robot, without noise.
    assert len(odometry) == small.n_steps + 1
    assert odometry[0] == (0.0, 0.0, 0.0) and odometry[1] == (0.0, 0.0, 0.5)
    np.testing.assert_allclose(np.array(odometry[2:]), small.odometry[1:])
    assert [row[3] for row in readings[0]] == [bm.ANCHOR_ID]
    flat = [row for frame in readings[1:] for row in frame]
    obs = small.observations
    assert [row[3] for row in flat] == obs.landmark_id.tolist()
    np.testing.assert_allclose([row[0] for row in flat], obs.range, atol=1e-6)
    np.testing.assert_allclose([row[1] for row in flat], obs.bearing, atol=1e-6)
    assert written.ids.tolist() == [bm.ANCHOR_ID, *obs.landmark_id.tolist()]


def test_it_says_so_when_mrpt_apps_is_missing(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(bm.shutil, "which", lambda _name: None)
    p = argparse.ArgumentParser()
    bm.add_arguments(p)
    assert bm.run(p.parse_args([])) == 2
    assert "mrpt-apps" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which(bm.KF_SLAM) is None, reason="mrpt-apps is not installed")
def test_kf_slam_runs_and_our_reading_of_its_map_matches_its_own_error(
    tmp_path: Path, small: Scenario
) -> None:
    exe = shutil.which(bm.KF_SLAM)
    assert exe is not None
    result = bm.compare(exe, tmp_path, small)
    assert result["mrpt_landmarks_mapped"] >= 5
    assert result["mrpt_readings_dropped"] == 0
    # kf-slam prints its mean error to 6 decimals; ours comes from 4-decimal ellipses.
    assert result["mrpt_reported_mean_error_m"] is not None
    assert result["mrpt_landmark_mean_error_m"] == pytest.approx(
        result["mrpt_reported_mean_error_m"], abs=2e-4
    )
    assert result["mrpt_landmark_rmse_m"] < 1.0  # a working filter, not noise
