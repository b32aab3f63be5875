"""Data faults of generated worlds (clients.sim.worlds): a map that differs from the world
the robot senses, and bursts of misread landmark ids; each recorded as injected; and their
rows in ``beaconloc bench worlds --faults``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from beaconloc.bench.worlds import burst_jumps, fault_times, score
from beaconloc.evaluate import prepare
from clients.sim.worlds import BURST_MAX_MISREADS, FAULTS, draw_world, generate
from server.protocol.scenario import Scenario, read_scenario, write_scenario

STEPS = 800
WORLDS = (0, 2, 7)


def pair(world: int, fault: str) -> tuple[Scenario, Scenario]:
    """The clean world and the same world with ``fault``, same noise seed."""
    return (
        generate(draw_world(world, n_steps=STEPS), 0),
        generate(draw_world(world, n_steps=STEPS, fault=fault), 0),
    )


def assert_same_world(a: Scenario, b: Scenario, *, readings: bool = True) -> None:
    """What the robot senses is the same in both (the landmark ids of the readings too,
    unless ``readings`` is False)."""
    assert a.groundtruth is not None and b.groundtruth is not None
    np.testing.assert_array_equal(a.groundtruth.poses, b.groundtruth.poses)
    np.testing.assert_array_equal(a.odometry, b.odometry)
    np.testing.assert_array_equal(a.landmarks.ids, b.landmarks.ids)
    np.testing.assert_array_equal(a.landmarks.xyz, b.landmarks.xyz)
    np.testing.assert_array_equal(a.beacons.xy, b.beacons.xy)
    assert a.detections.beacon_id == b.detections.beacon_id
    for name in ("step", "range", "bearing") + (("landmark_id",) if readings else ()):
        np.testing.assert_array_equal(getattr(a.observations, name), getattr(b.observations, name))


def beacon_world() -> int:
    return next(w for w in range(50) if draw_world(w).n_beacons >= 2)


def test_the_same_seed_without_a_fault_is_the_clean_world() -> None:
    spec = draw_world(3, n_steps=STEPS)
    assert spec.fault is None
    clean = generate(spec, 0)
    assert clean.meta["faults"] == []
    assert clean.map_landmarks is None and clean.map_beacons is None
    for fault in FAULTS:
        faulty = draw_world(3, n_steps=STEPS, fault=fault)
        assert faulty.fault == fault and faulty.describe().endswith(f"fault {fault}")
        # everything else of the spec is the clean world's
        assert faulty.__dict__ | {"fault": None} == spec.__dict__


@pytest.mark.parametrize("world", WORLDS)
def test_two_swapped_landmarks_differ_from_the_world_exactly_where_recorded(world: int) -> None:
    clean, sc = pair(world, "map-swap")
    assert_same_world(clean, sc)
    (record,) = sc.meta["faults"]
    assert record["kind"] == "map-swap" and sc.map_beacons is None
    assert sc.map_landmarks is not None
    np.testing.assert_array_equal(sc.map_landmarks.ids, sc.landmarks.ids)
    differ = np.flatnonzero((sc.map_landmarks.xyz[:, :2] != sc.landmarks.xyz[:, :2]).any(axis=1))
    a, b = record["landmarks"]
    assert sorted(differ.tolist()) == sorted([a, b])  # ids are rows in generated worlds
    np.testing.assert_array_equal(sc.map_landmarks.xyz[a, :2], sc.landmarks.xyz[b, :2])
    np.testing.assert_array_equal(sc.map_landmarks.xyz[b, :2], sc.landmarks.xyz[a, :2])
    assert record["world_xy"] == sc.landmarks.xyz[[a, b], :2].tolist()
    assert record["map_xy"] == sc.map_landmarks.xyz[[a, b], :2].tolist()
    assert np.hypot(*(sc.landmarks.xyz[a, :2] - sc.landmarks.xyz[b, :2])) >= 1.0
    assert (clean.observations.landmark_id == a).sum() > 0  # the robot reads it
    # the filter is given the wrong map
    prepared = prepare(sc)
    np.testing.assert_array_equal(prepared.landmarks.xy[a], sc.landmarks.xyz[b, :2])


@pytest.mark.parametrize("world", WORLDS)
def test_a_moved_landmark_is_one_to_two_metres_off_in_the_map(world: int) -> None:
    clean, sc = pair(world, "map-moved")
    assert_same_world(clean, sc)
    (record,) = sc.meta["faults"]
    assert sc.map_landmarks is not None
    differ = np.flatnonzero((sc.map_landmarks.xyz != sc.landmarks.xyz).any(axis=1))
    assert differ.tolist() == record["landmarks"]
    (a,) = record["landmarks"]
    off = float(np.hypot(*(sc.map_landmarks.xyz[a, :2] - sc.landmarks.xyz[a, :2])))
    assert 1.0 <= off <= 2.0 and off == pytest.approx(record["offset_m"])
    assert record["map_xy"] == [sc.map_landmarks.xyz[a, :2].tolist()]
    assert (clean.observations.landmark_id == a).sum() >= 10


@pytest.mark.parametrize("world", WORLDS)
def test_missing_landmarks_are_still_read_and_their_readings_are_unknown(world: int) -> None:
    clean, sc = pair(world, "map-missing")
    assert_same_world(clean, sc)
    (record,) = sc.meta["faults"]
    gone = record["landmarks"]
    assert 1 <= len(gone) <= 2
    assert sc.map_landmarks is not None
    assert sorted(set(sc.landmarks.ids.tolist()) - set(sc.map_landmarks.ids.tolist())) == gone
    kept = np.isin(sc.landmarks.ids, gone, invert=True)
    np.testing.assert_array_equal(sc.map_landmarks.xyz, sc.landmarks.xyz[kept])
    named = int(np.isin(sc.observations.landmark_id, gone).sum())
    assert named >= record["readings"] >= 10  # true readings, and maybe clutter naming them
    assert prepare(sc).unknown_landmark_readings == named
    assert prepare(clean).unknown_landmark_readings == 0


def test_a_beacon_registered_off_its_true_position_by_one_metre() -> None:
    world = beacon_world()
    clean, sc = pair(world, "beacon-off")
    assert_same_world(clean, sc)
    (record,) = sc.meta["faults"]
    assert sc.map_landmarks is None and sc.map_beacons is not None
    assert sc.map_beacons.ids == sc.beacons.ids and sc.map_beacons.kind == sc.beacons.kind
    differ = [
        sc.beacons.ids[j] for j in np.flatnonzero((sc.map_beacons.xy != sc.beacons.xy).any(axis=1))
    ]
    assert differ == [record["beacon"]]
    j = sc.beacons.ids.index(record["beacon"])
    assert np.hypot(*(sc.map_beacons.xy[j] - sc.beacons.xy[j])) == pytest.approx(1.0)
    assert record["beacon"] in sc.detections.beacon_id  # a beacon the robot detects
    assert prepare(sc).beacons.xy[j].tolist() == record["map_xy"][0]
    with pytest.raises(ValueError, match="no beacon"):
        draw_world(next(w for w in range(50) if draw_world(w).n_beacons == 0), fault="beacon-off")


@pytest.mark.parametrize("world", WORLDS)
def test_misread_bursts_carry_the_wrong_ids_at_the_recorded_steps(world: int) -> None:
    clean, sc = pair(world, "id-burst")
    assert_same_world(clean, sc, readings=False)
    assert sc.map_landmarks is None and sc.map_beacons is None
    (record,) = sc.meta["faults"]
    bursts = record["bursts"]
    assert 2 <= len(bursts) <= 4
    rows = np.flatnonzero(clean.observations.landmark_id != sc.observations.landmark_id)
    found = {
        (int(clean.observations.step[r]), int(clean.observations.landmark_id[r])): int(
            sc.observations.landmark_id[r]
        )
        for r in rows
    }
    recorded = {}
    for burst in bursts:
        assert burst["end"] - burst["start"] == round(2.0 / sc.dt)
        assert 1 <= len(burst["readings"]) <= BURST_MAX_MISREADS
        for m in burst["readings"]:
            assert burst["start"] <= m["step"] < burst["end"]
            assert m["reported_id"] != m["true_id"] and m["reported_id"] in sc.landmarks.ids
            recorded[(m["step"], m["true_id"])] = m["reported_id"]
    assert found == recorded and len(rows) == len(recorded)
    starts = [b["start"] for b in bursts]
    assert starts == sorted(starts) and np.diff(starts).min() >= 2 * round(2.0 / sc.dt)


def test_faults_are_drawn_from_the_world_seed_and_survive_the_scenario_files(
    tmp_path: Path,
) -> None:
    spec = draw_world(beacon_world(), n_steps=STEPS, fault="map-swap")
    assert generate(spec, 0).meta["faults"] == generate(spec, 0).meta["faults"]
    # the noise seed changes the readings, not what a map fault changes
    for fault in ("map-swap", "map-moved", "map-missing", "beacon-off"):
        fspec = draw_world(spec.seed, n_steps=STEPS, fault=fault)
        a, b = generate(fspec, 0), generate(fspec, 1)
        assert not np.array_equal(a.odometry, b.odometry)
        ra, rb = ({k: v for k, v in s.meta["faults"][0].items() if k != "readings"} for s in (a, b))
        assert ra == rb
    others = {
        str(generate(draw_world(w, n_steps=STEPS, fault="map-swap"), 0).meta["faults"])
        for w in WORLDS
    }
    assert len(others) == len(WORLDS)
    for fault in ("map-missing", "beacon-off", "id-burst"):
        sc = generate(draw_world(spec.seed, n_steps=STEPS, fault=fault), 0)
        write_scenario(tmp_path / fault, sc)
        back = read_scenario(tmp_path / fault)
        assert back.meta["faults"] == sc.meta["faults"]
        assert back.meta["world"]["fault"] == fault
        assert prepare(back).unknown_landmark_readings == prepare(sc).unknown_landmark_readings
        np.testing.assert_array_equal(prepare(back).beacons.xy, prepare(sc).beacons.xy)
        np.testing.assert_array_equal(back.observations.landmark_id, sc.observations.landmark_id)
    with pytest.raises(ValueError, match="fault must be one of"):
        draw_world(0, fault="map-upside-down")


def test_simulate_writes_a_world_with_a_fault(tmp_path: Path) -> None:
    from beaconloc.cli import main

    out = tmp_path / "w"
    assert main(["simulate", str(out), "--world", "2", "--world-fault", "map-moved"]) == 0
    back = read_scenario(out)
    assert back.map_landmarks is not None and back.meta["faults"][0]["kind"] == "map-moved"
    assert main(["simulate", str(out), "--force", "--world", "2"]) == 0
    assert not (out / "map_landmarks.csv").exists() and read_scenario(out).meta["faults"] == []
    assert main(["simulate", str(tmp_path / "p"), "--world-fault", "map-moved"]) == 2


# --------------------------------------------------------------------------- the bench rows


def test_a_burst_jump_is_an_error_past_one_metre_within_two_seconds_of_a_burst() -> None:
    dt = 0.1
    errors = np.full(400, 0.1)
    errors[105:110] = 1.7  # 0.5 s after the burst at 100: a jump
    errors[230] = 2.5  # 3 s after the burst at 200: too late to be its doing
    errors[290:310] = 0.8
    errors[310:315] = 1.4  # the burst at 310 starts from 0.8 m: not from a held track
    errors[350:355] = 0.9  # under 1 m: no jump
    starts = [100, 200, 310, 350]
    assert burst_jumps(errors, starts, dt=dt) == [1.7]
    s = score(errors, np.ones(400, dtype=bool), dt=dt, kidnaps=[], bursts=starts)
    assert (s["bursts"], s["burst_jumps"], s["burst_jump_max"]) == (4, 1, 1.7)
    assert s["burst_steps"] == starts
    meta = generate(draw_world(0, n_steps=STEPS, fault="id-burst"), 0).meta
    assert fault_times(meta) == [b["start"] for b in meta["faults"][0]["bursts"]]
    assert fault_times(generate(draw_world(0, n_steps=STEPS), 0).meta) == []


def test_bench_worlds_runs_the_fault_rows_against_the_clean_world(tmp_path: Path) -> None:
    from beaconloc.cli import main

    out = tmp_path / "f"
    base = ["bench", "worlds", "--count", "2", "--seed", "0", "--seeds", "1", "--steps", "300",
            "--no-floor", "--no-plots", "--jobs", "1", "--out", str(out)]  # fmt: skip
    assert draw_world(0).n_beacons and draw_world(1).n_beacons  # beacon-off runs on both
    assert main([*base, "--faults", "--only", "full", *FAULTS]) == 0
    data = json.loads((out / "worlds.json").read_text())
    table = (out / "worlds.md").read_text()
    faults = data["summary"]["faults"]
    assert list(faults) == list(FAULTS)
    for key, row in faults.items():
        assert f"| {key} | 2 |" in table
        assert row["worlds"] == 2 and row["clean_worlds"] == 2
        runs = [r for r in data["runs"] if r["key"] == key]
        clean = [r for r in data["runs"] if r["key"] == "full"]
        assert row["mean"] == pytest.approx(np.mean([r["mean"] for r in runs]))
        assert row["clean_mean"] == pytest.approx(np.mean([r["mean"] for r in clean]))
        assert row["mean_over_clean"] == pytest.approx(row["mean"] / row["clean_mean"])
        assert 0.0 <= row["coverage95_min"] <= row["coverage95"] <= 1.0
        assert 0 <= row["overconfident_runs"] <= 2
        assert all(r["fault"] == key for r in runs)
    assert faults["map-missing"]["unknown_landmark_readings"] > 0
    assert faults["map-swap"]["unknown_landmark_readings"] == 0
    burst = faults["id-burst"]
    assert burst["bursts"] >= 4 and 0 <= burst["burst_jumps"] <= burst["bursts"]
    for r in (r for r in data["runs"] if r["key"] == "id-burst"):
        meta = generate(draw_world(r["world"], n_steps=300, fault="id-burst"), 0).meta
        assert r["burst_steps"] == fault_times(meta)
    assert "burst jumps past 1 m" in table
    # off by default: the same command without --faults runs no fault row
    assert main([*base, "--only", "full", *FAULTS]) == 0
    data = json.loads((out / "worlds.json").read_text())
    assert "faults" not in data["summary"] and {r["key"] for r in data["runs"]} == {"full"}
