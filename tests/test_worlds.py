"""Generated worlds (clients.sim.worlds) and the scoring of ``beaconloc bench worlds``."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from beaconloc.bench.worlds import (
    Run,
    false_locks,
    floor_sources,
    informative_steps,
    per_world,
    run_job,
    score,
    trust_row,
)
from beaconloc.cli import main
from clients.sim.worlds import (
    BEACON_KINDS,
    LANDMARK_LAYOUTS,
    SHAPES,
    TRAJECTORIES,
    WAYPOINT_MARGIN,
    draw_world,
    generate,
    in_free,
    with_kidnap,
)
from server.protocol.scenario import read_scenario, write_scenario

SPECS = [draw_world(seed) for seed in range(80)]


def test_worlds_vary_as_stated() -> None:
    assert {s.shape for s in SPECS} == set(SHAPES)
    assert {s.landmark_layout for s in SPECS} == set(LANDMARK_LAYOUTS)
    assert {s.trajectory for s in SPECS} == set(TRAJECTORIES)
    assert {s.beacon_kind for s in SPECS} == set(BEACON_KINDS)
    assert {s.beacon_layout for s in SPECS} == {"path", "uniform", "corners"}
    counts = [s.n_landmarks for s in SPECS]
    assert min(counts) >= 10 and max(counts) <= 100 and max(counts) - min(counts) > 50
    radii = [r for s in SPECS for r in s.beacon_radius]
    assert min(radii) >= 0.5 and max(radii) <= 3.0 and max(radii) - min(radii) > 2.0
    assert {s.n_beacons for s in SPECS} >= {0, 10}
    for name, top in (
        ("miss_rate", 0.15),
        ("false_rate", 0.01),
        ("outlier_rate", 0.05),
        ("dropout_rate", 0.2),
        ("clutter_rate", 0.1),
    ):
        values = [getattr(s, name) for s in SPECS]
        assert min(values) >= 0.0 and max(values) <= top and max(values) > top / 2
    # only rectangular rooms alias, and some do
    assert all(s.shape == "rect" for s in SPECS if s.aliasing)
    assert any(s.aliasing for s in SPECS)


def test_every_world_of_the_first_two_hundred_generates() -> None:
    # world 70 once asked for 87 landmarks along 56 m of wall, more than fit 0.5 m apart
    for seed in range(200):
        spec = draw_world(seed, n_steps=100)
        assert len(generate(spec, 0).landmarks.ids) == spec.n_landmarks


@pytest.mark.parametrize("seed", [0, 1, 2, 5, 13])
def test_a_world_is_a_valid_scenario_inside_its_free_space(seed: int, tmp_path: Path) -> None:
    spec = draw_world(seed, n_steps=1200)
    sc = generate(spec, 3)
    write_scenario(tmp_path, sc)
    back = read_scenario(tmp_path)
    assert back.n_steps == 1200 and back.meta["world_seed"] == seed
    assert np.array_equal(back.observations.landmark_id, sc.observations.landmark_id)
    assert back.groundtruth is not None and sc.groundtruth is not None
    assert np.allclose(back.groundtruth.poses, sc.groundtruth.poses)
    poses = sc.groundtruth.poses
    # the robot stays in free space (a turn may take it a little past a waypoint margin)
    assert in_free(poses[:, :2], spec.free, 0.0).all()
    assert in_free(sc.landmarks.xyz[:, :2], spec.free, 0.0).all()
    assert in_free(sc.beacons.xy, spec.free, 0.0).all()
    assert len(sc.landmarks.ids) == spec.n_landmarks
    assert len(sc.beacons.ids) == spec.n_beacons
    assert sc.room == spec.room


def test_worlds_are_deterministic_and_a_shorter_run_is_a_prefix() -> None:
    spec = draw_world(21)
    a, b = generate(spec, 4), generate(spec, 4)
    assert a.groundtruth is not None and b.groundtruth is not None
    assert np.array_equal(a.groundtruth.poses, b.groundtruth.poses)
    assert np.array_equal(a.odometry, b.odometry)
    short = generate(replace(spec, n_steps=900), 4)
    assert short.groundtruth is not None
    assert np.array_equal(short.groundtruth.poses, a.groundtruth.poses[:900])
    assert np.array_equal(short.landmarks.xyz, a.landmarks.xyz)
    assert np.array_equal(short.beacons.xy, a.beacons.xy)
    other = generate(spec, 5)  # another noise seed: same world, other noise
    assert np.array_equal(other.landmarks.xyz, a.landmarks.xyz)
    assert not np.array_equal(other.odometry, a.odometry)


def test_stops_and_spins_stand_still_while_turning() -> None:
    spec = next(s for s in (draw_world(w, trajectory="stops") for w in range(40)))
    sc = generate(spec, 0)
    assert sc.groundtruth is not None
    poses = sc.groundtruth.poses
    moved = np.hypot(*np.diff(poses[:, :2], axis=0).T)
    turned = np.abs(np.angle(np.exp(1j * np.diff(poses[:, 2]))))
    assert (moved < 1e-9).sum() > 20  # stops and spins
    assert ((moved < 1e-9) & (turned > 0.05)).sum() > 10  # spins in place


def test_a_kidnap_jumps_and_the_odometry_reports_the_driven_motion() -> None:
    spec = with_kidnap(draw_world(3, n_steps=1000), 600)
    sc = generate(spec, 0)
    assert sc.groundtruth is not None
    poses = sc.groundtruth.poses
    assert np.hypot(*(poses[600, :2] - poses[599, :2])) > 1.0
    assert abs(sc.odometry[600, 0]) < 0.1  # one step of driving, not the jump
    assert sc.meta["kidnap_steps"] == [600]
    assert in_free(poses[600:601, :2], spec.free, WAYPOINT_MARGIN).all()
    with pytest.raises(ValueError, match="kidnap step"):
        with_kidnap(spec, 0)


def test_a_symmetric_world_pairs_landmarks_by_appearance() -> None:
    spec = draw_world(0, landmark_layout="symmetric", shape="rect")
    sc = generate(spec, 0)
    xy, half = sc.landmarks.xyz[:, :2], spec.n_landmarks // 2
    x0, y0, x1, y1 = spec.room
    assert np.allclose(xy[:half] + xy[half:], [x0 + x1, y0 + y1])  # 180° about the centre
    appearance = sc.landmarks.appearance
    assert appearance is not None
    assert np.array_equal(appearance[:half], appearance[half:])
    assert len(set(appearance.tolist())) == half
    with pytest.raises(ValueError, match="rectangular"):
        draw_world(0, landmark_layout="symmetric", shape="L")


def test_bad_world_arguments_are_refused() -> None:
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="world seed"):
            draw_world(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        draw_world(0, shape="round")
    with pytest.raises(ValueError, match="noise seed"):
        generate(draw_world(0), -2)


# --------------------------------------------------------------------------- scoring


def test_a_false_lock_is_a_fast_jump_on_an_informative_step() -> None:
    dt = 0.1
    errors = np.full(300, 0.05)
    errors[100:120] = 3.0  # a jump of 3 m from a good track: a false lock
    errors[200:260] = np.linspace(0.05, 2.0, 60)  # a drift over 6 s: not a lock
    informative = np.ones(300, dtype=bool)
    assert false_locks(errors, informative, dt=dt, kidnaps=[]) == [100]
    # not on an uninformative step (nothing told the filter where it was)
    quiet = informative.copy()
    quiet[95:125] = False
    assert false_locks(errors, quiet, dt=dt, kidnaps=[]) == []
    # not in the 10 s after a kidnap
    assert false_locks(errors, informative, dt=dt, kidnaps=[50]) == []
    s = score(errors, informative, dt=dt, kidnaps=[])
    assert s["false_locks"] == 1 and s["max"] == 3.0
    # confident: the filter reported a spread of at most 0.5 m at the lock step
    spread = np.full(300, 0.2)
    assert (
        score(errors, informative, dt=dt, kidnaps=[], spread=spread)["confident_false_locks"] == 1
    )
    spread[100] = 0.8
    assert (
        score(errors, informative, dt=dt, kidnaps=[], spread=spread)["confident_false_locks"] == 0
    )
    assert s["over_1"] == pytest.approx((20 + (errors[200:260] > 1.0).sum()) / 300)


def test_informative_steps_count_landmarks_truly_in_view_and_beacon_scopes() -> None:
    sc = generate(draw_world(1, n_steps=600), 0)
    with_b = informative_steps(sc, beacons=True)
    without = informative_steps(sc, beacons=False)
    assert without.any()
    assert (with_b | ~without).all()  # beacons only add informative steps
    counts = np.bincount(sc.observations.step, minlength=sc.n_steps)
    assert not without[counts < 2].any()


def test_a_rows_trust_averages_coverage_over_worlds_and_counts_overconfident_runs() -> None:
    world_a = [
        {"coverage95": 0.9, "overconfident_s": 0.0, "overconfident_tracking_s": 0.0},
        {"coverage95": 0.7, "overconfident_s": 1.5, "overconfident_tracking_s": 0.5},
    ]  # mean over its seeds 0.8
    # 1.0 s is not more than 1 s
    world_b = [{"coverage95": 0.95, "overconfident_s": 1.0, "overconfident_tracking_s": 1.0}]
    # nothing scored: no coverage; a run without the tracking figure counts all of it
    world_c = [{"coverage95": None, "overconfident_s": 4.0}]
    row = trust_row([world_a, world_b, world_c])
    assert row["coverage95"] == pytest.approx(0.875)
    assert row["coverage95_min"] == pytest.approx(0.8)
    assert row["overconfident_runs"] == 2 and row["overconfident_s_max"] == 4.0
    assert row["overconfident_tracking_runs"] == 1
    assert row["overconfident_tracking_s_max"] == 4.0
    assert trust_row([[{"mean": 1.0}]]) == {}  # the floor's minimum row has none


def test_full_stands_in_for_full_nb_only_on_a_world_without_beacons() -> None:
    """Withholding beacons from a world that has none changes nothing, so its full run
    is its full-nb run; a world with beacons whose full-nb was left out (``--only full``)
    has no full-nb row, not full's figures under the no-beacons label."""
    runs = [
        {"world": 1, "key": "full", "mean": 0.2, "beacons_on_map": 0},
        {"world": 2, "key": "full", "mean": 0.3, "beacons_on_map": 4},
    ]
    worlds = per_world(runs)
    assert worlds[1]["full-nb"] is worlds[1]["full"]
    assert "full-nb" not in worlds[2]


# --------------------------------------------------------------------------- the filter


@pytest.mark.parametrize("world", [1004, 1011, 1013])
def test_beacons_never_make_full_worse_than_no_beacons(world: int) -> None:
    """The issue's rule, world by world: the mean error over 3 seeds with beacons is at
    most 5 % or 0.01 m (the larger) above the mean without. Before the fixes of issue 12
    these three were worse with beacons (2500 steps, filter seed 0: 0.167 vs 0.015,
    0.213 vs 0.118 and 0.141 vs 0.048 m)."""
    with_b = np.mean(
        [run_job(world, Run("b", "full", 2000, True, s), 1500)["mean"] for s in range(3)]
    )
    without = np.mean(
        [run_job(world, Run("n", "full", 2000, False, s), 1500)["mean"] for s in range(3)]
    )
    assert with_b <= max(1.05 * without, without + 0.01), (with_b, without)


def test_a_world_built_to_alias_does_not_false_lock_with_beacons() -> None:
    """World 1138: 56 landmarks in mirrored pairs that look alike, 10 IR beacons. Without
    beacons the filter settles on the mirror half the time (nothing tells the two apart);
    with them it must find the truth and keep it."""
    assert draw_world(1138).aliasing
    out = run_job(1138, Run("full", "full", 2000, True), 2500)
    assert out["false_locks"] == 0
    assert out["p95"] < 0.1


def test_bench_worlds_command_writes_its_table(tmp_path: Path) -> None:
    out = tmp_path / "w"
    rc = main(
        [
            "bench",
            "worlds",
            "--count",
            "2",
            "--seed",
            "5",
            "--seeds",
            "1",
            "--steps",
            "300",
            "--ekf-floor-only",
            "--jobs",
            "1",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    table = (out / "worlds.md").read_text()
    assert "full, 2000, beacons" in table and "floor (b)" in table
    assert "coverage95 (worst world)" in table
    data = json.loads((out / "worlds.json").read_text())
    assert data["count"] == 2 and data["summary"]["worlds"]["full"]["worlds"] >= 1
    for run in data["runs"]:
        assert 0.0 <= run["coverage95"] <= 1.0 and run["overconfident_s"] >= 0.0
    for key in ("full", "floor-ekf"):
        row = data["summary"]["worlds"][key]
        assert row["coverage95_min"] <= row["coverage95"] <= 1.0
        assert row["overconfident_runs"] <= 2 * len(data["worlds"])
    assert "overconfident_runs" in data["summary"]["kidnap"]["kidnap-full"]
    assert (out / "worlds_mean_error.png").stat().st_size > 1000
    assert list((out / "floor-cache").glob("floor-ekf-w5-*.json"))
    assert main(["bench", "worlds", "--count", "0", "--out", str(out)]) == 2
    assert main(["bench", "worlds", "--set", "nonsense=1", "--out", str(out)]) == 2


def test_bench_worlds_runs_the_presets_with_the_settings_it_is_given(tmp_path: Path) -> None:
    out = tmp_path / "set"
    args = ["bench", "worlds", "--count", "1", "--seeds", "1", "--steps", "200", "--no-floor",
            "--no-plots", "--jobs", "1", "--only", "full", "--out", str(out)]  # fmt: skip
    assert main([*args, "--set", "beacon_evidence=off", "--set", "unseen=on"]) == 0
    data = json.loads((out / "worlds.json").read_text())
    assert data["overrides"] == ["beacon_evidence=off", "unseen=on"]
    assert "--set beacon_evidence=off --set unseen=on" in (out / "worlds.md").read_text()
    changed = [r["mean"] for r in data["runs"]]
    assert main(args) == 0
    data = json.loads((out / "worlds.json").read_text())
    assert data["overrides"] == [] and [r["mean"] for r in data["runs"]] != changed


def test_the_floor_digest_follows_the_imports_of_the_floor_runs() -> None:
    root = Path(__file__).resolve().parents[1]
    names = {p.relative_to(root).as_posix() for p in floor_sources(root)}
    # what a floor run executes: both estimators, the scenario format, the generator
    assert {
        "server/core/localizer.py",
        "server/core/ekf_localizer.py",
        "server/core/recovery.py",
        "server/protocol/scenario.py",
        "clients/sim/worlds.py",
        "clients/sim/sensors.py",
        "server/core/__init__.py",
    } <= names
    # and not what it never imports (a SLAM change must not recompute every floor)
    assert not [n for n in names if n.startswith("server/core/ekf_slam")]  # the package
    assert "beaconloc/commands/map_build.py" not in names
