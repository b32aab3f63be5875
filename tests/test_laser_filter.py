"""The laser as a sensor of the particle filter: a scan per step weighed on the map's grid,
a uniform start over the grid's free space, and landmark-only runs left as they were."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from clients.sim.walls import rasterize
from server.core.grid import OccupancyGrid
from server.core.laser_map import laser_map, uniform_in_free
from server.core.laser_model import LaserScan, LikelihoodFieldConfig
from server.core.localizer import (
    BeaconReadings,
    LandmarkReadings,
    Localizer,
    LocalizerConfig,
    config_for_strategy,
)
from server.core.maps import BeaconMap, LandmarkMap
from server.core.motion import OdometryNoise
from server.protocol.messages import scan_frame
from server.service.session import core_scan
from tests import laser_robot
from tests.laser_robot import ROOM


def _grid() -> OccupancyGrid:
    """The laser robot's room (:mod:`tests.laser_robot`) as the filter's occupancy grid."""
    g = rasterize(laser_robot.world(), resolution=0.05)
    return OccupancyGrid(cells=g.data, resolution=g.resolution, origin=g.origin)


@pytest.fixture(scope="module")
def run_data() -> tuple[OccupancyGrid, np.ndarray, np.ndarray, list[LaserScan]]:
    """The laser robot's loop: the grid, the truth, the odometry and the scans, validated
    and converted from the bus messages as the service does (``scan_frame``, ``core_scan``)."""
    run = laser_robot.laser_run(300, seed=11)
    scans = [core_scan(scan_frame(m)) for m in run.scans]
    return _grid(), run.truth, run.odometry, scans


def _config(strategy: str = "none", n: int = 500) -> LocalizerConfig:
    base = LocalizerConfig(
        odometry=OdometryNoise(sigma_xy=0.02, sigma_theta=0.02),
        laser=LikelihoodFieldConfig(max_beams=30, sigma_hit=0.1),
    )
    return config_for_strategy(strategy, n, base=base)  # type: ignore[arg-type]


def _run(
    grid: OccupancyGrid,
    odo: np.ndarray,
    scans: list[LaserScan],
    config: LocalizerConfig,
    *,
    seed: int,
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, list[str | None]]:
    rng = np.random.default_rng(seed)
    loc = Localizer(
        config,
        landmarks=LandmarkMap.from_arrays(np.zeros(0, dtype=np.int64), np.zeros((0, 2))),
        beacons=BeaconMap.empty(),
        room=ROOM,
        rng=rng,
        grid=grid,
    )
    if start is not None:
        poses = start + rng.normal(0.0, 1.0, (config.n_particles, 3)) * [0.1, 0.1, 0.05]
        loc.reset(poses)
    means, seeded = [], []
    for k, scan in enumerate(scans):
        res = loc.step(
            odo[k] if k else None,
            LandmarkReadings.no_frame(),
            BeaconReadings.none_detected(0),
            scan,
        )
        means.append(res.estimate.mean)
        seeded.append(res.initialized)
    return np.array(means), seeded


def _errors(means: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.hypot(*(means[:, :2] - truth[: len(means), :2]).T)


@pytest.mark.parametrize("strategy", ["none", "full"])
def test_tracking_from_a_known_start_stays_within_a_decimetre(run_data, strategy) -> None:
    grid, truth, odo, scans = run_data
    means, _ = _run(grid, odo, scans, _config(strategy), seed=2, start=truth[0])
    err = _errors(means, truth)
    assert err.max() < 0.15, (float(err.mean()), float(err.max()))
    assert err.mean() < 0.06


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_uniform_start_over_free_space_converges(run_data, seed) -> None:
    grid, truth, odo, scans = run_data
    means, seeded = _run(grid, odo, scans, _config("full", 2000), seed=seed)
    assert seeded[0] == "free space"
    err = _errors(means, truth)
    assert err[-100:].max() < 0.2, (int(np.argmax(err < 0.2)), float(err[-100:].max()))


def test_free_space_seeding_never_draws_an_occupied_or_unknown_cell() -> None:
    rng = np.random.default_rng(5)
    cells = rng.choice(np.array([-1, 0, 0, 0, 50, 100], dtype=np.int8), size=(37, 23))
    for origin in [(0.0, 0.0, 0.0), (-3.3, 1.7, 0.7), (2.0, -1.0, -2.5)]:
        grid = OccupancyGrid(cells=cells, resolution=0.07, origin=origin)
        lmap = laser_map(grid)
        poses = uniform_in_free(lmap, 20000, np.random.default_rng(1))
        uv = np.floor(grid.world_to_grid(poses[:, :2])).astype(np.int64)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < 23) & (uv[:, 1] >= 0) & (uv[:, 1] < 37)
        assert inside.all()
        assert (cells[uv[:, 1], uv[:, 0]] == 0).all()
        assert np.all(np.abs(poses[:, 2]) <= np.pi)
        # every free cell is reachable: about uniform over them
        hits = np.bincount(uv[:, 1] * 23 + uv[:, 0], minlength=37 * 23)
        assert (hits[(cells == 0).ravel()] > 0).mean() > 0.99


def test_a_filter_with_a_grid_seeds_in_free_space_and_one_without_in_the_room() -> None:
    cells = np.full((40, 60), -1, dtype=np.int8)
    cells[10:20, 30:50] = 0  # free only here: x in [1.5, 2.5), y in [0.5, 1.0)
    grid = OccupancyGrid(cells=cells, resolution=0.05)
    cfg = _config("paper", 3000)
    for g, label in ((grid, "free space"), (None, "room")):
        loc = Localizer(
            cfg,
            landmarks=LandmarkMap.from_arrays(np.zeros(0, dtype=np.int64), np.zeros((0, 2))),
            beacons=BeaconMap.empty(),
            room=(0.0, 0.0, 3.0, 2.0),
            rng=np.random.default_rng(0),
            grid=g,
        )
        res = loc.step(None, LandmarkReadings.no_frame(), BeaconReadings.none_detected(0))
        assert res.initialized == label
        p = loc.poses
        assert p is not None
        if g is not None:
            assert p[:, 0].min() >= 1.5 and p[:, 0].max() < 2.5
            assert p[:, 1].min() >= 0.5 and p[:, 1].max() < 1.0


def test_the_beacon_strategy_still_seeds_in_a_detected_beacons_disc_with_a_grid(run_data) -> None:
    grid, _, _odo, scans = run_data
    beacons = BeaconMap.from_arrays(["b"], [[3.0, 2.0]], [0.5], ["ir"])
    loc = Localizer(
        _config("paper", 1000),
        landmarks=LandmarkMap.from_arrays(np.zeros(0, dtype=np.int64), np.zeros((0, 2))),
        beacons=beacons,
        room=ROOM,
        rng=np.random.default_rng(0),
        grid=grid,
    )
    det = BeaconReadings(detected=np.array([True]), rssi=np.array([np.nan]))
    res = loc.step(None, LandmarkReadings.no_frame(), det, scans[0])
    assert res.initialized == "beacon:b"
    p = loc.poses
    assert p is not None
    assert np.hypot(p[:, 0] - 3.0, p[:, 1] - 2.0).max() <= 0.5 + 1e-9


def test_a_scan_changes_nothing_without_a_grid_or_a_laser_config(run_data) -> None:
    grid, _, odo, scans = run_data
    landmarks = LandmarkMap.from_arrays([1, 2, 3], [[1.0, 1.0], [5.0, 3.0], [2.0, 3.5]])
    beacons = BeaconMap.empty()
    readings = LandmarkReadings(index=np.array([0, 1]), z=np.array([[2.0, 0.3], [2.5, -1.0]]))
    cfg = replace(config_for_strategy("full", 300), laser=None)
    out = []
    for scan_on, g, c in (
        (False, None, cfg),
        (True, None, replace(cfg, laser=LikelihoodFieldConfig())),
        (True, grid, cfg),
    ):
        loc = Localizer(
            c, landmarks=landmarks, beacons=beacons, room=ROOM, rng=np.random.default_rng(4), grid=g
        )
        means = []
        for k in range(20):
            res = loc.step(
                odo[k] if k else None,
                readings,
                BeaconReadings.none_detected(0),
                scans[k] if scan_on else None,
            )
            means.append(res.estimate.mean)
        out.append(np.array(means))
    np.testing.assert_array_equal(out[0], out[1])
    # (a grid without a laser config still seeds in free space, so only the readings'
    # weighting is compared: the same as the room's start would give is not expected)
    assert np.isfinite(out[2]).all()


def test_bench_laser_twins_runs(capsys: pytest.CaptureFixture) -> None:
    from beaconloc.cli import main

    args = ["bench", "laser-twins", "--seeds", "1", "--seconds", "6", "--particles", "200"]
    assert main([*args, "--json"]) == 0
    import json

    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"no beacons", "one beacon per room"}
    assert doc["no beacons"]["summary"]["runs"] == 1


@pytest.mark.parametrize("seed", [3, 6])
def test_twin_rooms_a_beacon_overrules_a_cloud_sure_of_the_wrong_room(seed) -> None:
    """Two identical rooms, one IR beacon in each: on these seeds the filter is sure of the
    wrong room before the first detection; the detection's injection, picked by the scan,
    resolves it within 5 s (drawn blindly in the disc, it did not on either)."""
    from beaconloc.bench.laser_twins import run_seed

    out = run_seed(seed, beacons=True, particles=2000, seconds=60.0)
    assert out["first_detection_s"] is not None
    assert out["confidently_wrong_fraction"] > 0.1  # (wrong before the detection)
    assert out["resolved_after_detection_s"] is not None
    assert out["resolved_after_detection_s"] <= 5.0
