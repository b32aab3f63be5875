"""The scenario interchange format: round trip, tolerated variations, and every rejection."""

from __future__ import annotations

import json
import math
import tempfile
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from beaconloc.evaluate import prepare
from clients.sim import SimConfig, simulate
from server.protocol.scenario import (
    BeaconDetections,
    Observations,
    Scenario,
    ScenarioError,
    read_scenario,
    write_scenario,
)

# A small valid scenario, written by hand so that line numbers are known (header = line 1).
JSON_DOC = {
    "dt": 0.1,
    "n_steps": 4,
    "room": [0, 0, 10, 8],
    "sensor": {
        "max_range": 6.0,
        "min_range": 0.1,
        "fov_deg": 90.0,
        "sigma_range": 0.008,
        "sigma_bearing_deg": 1.0,
    },
    "odometry": {"sigma_xy": 0.005, "sigma_theta_deg": 2.0},
    "seed": 3,
    "beacon_model": {"ir": {"miss_rate": 0.05}},
}
FILES = {
    "landmarks.csv": "id,x,y,z\n0,1.0,2.0,0.5\n1,3.0,4.0,\n2,5.0,1.0,1.5\n",
    "beacons.csv": "id,x,y,radius,kind\nb0,1,1,1.0,ir\nb1,5,5,2.0,radio\n",
    "groundtruth.csv": (
        "step,t,x,y,theta\n0,0.0,1,1,0.0\n1,0.1,1.1,1,0.01\n2,0.2,1.2,1,-0.01\n3,0.3,1.3,1,0\n"
    ),
    "odometry.csv": "step,dx,dy,dtheta\n0,0,0,0\n1,0.1,0,0.01\n2,0.1,0.001,-0.02\n3,0.1,0,0\n",
    "observations.csv": (
        "step,landmark_id,range,bearing\n0,1,2.5,0.3\n2,0,1.2,-0.4\n1,2,3.0,0.1\n2,1,2.0,0.0\n"
    ),
    "beacon_detections.csv": "step,beacon_id,rssi\n3,b1,-45.5\n0,b0,\n1,b1,-41.25\n",
}


def make_dir(root: Path, **changes: str | None) -> Path:
    """Write the valid scenario into ``root``; ``changes`` maps a file stem to new text
    (``None`` deletes it). ``scenario_json`` is the key for scenario.json."""
    files = {"scenario.json": json.dumps(JSON_DOC, indent=2) + "\n", **FILES}
    for key, text in changes.items():
        name = "scenario.json" if key == "scenario_json" else key.replace("__", ".")
        assert name in files, name
        files[name] = text  # type: ignore[assignment]
    root.mkdir(parents=True, exist_ok=True)
    for name, content in files.items():
        if content is not None:
            (root / name).write_text(content)
    return root


def with_file(tmp_path: Path, name: str, text: str | None) -> Path:
    return make_dir(tmp_path / "s", **{name.replace(".", "__"): text})


def replace_line(text: str, line: int, new: str) -> str:
    lines = text.splitlines()
    lines[line - 1] = new
    return "\n".join(lines) + "\n"


def expect_error(directory: Path, file: str, line: int | None, *fragments: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        read_scenario(directory)
    err = info.value
    message = str(err)
    assert err.file == file, message
    assert err.line == line, message
    where = f"{file} line {line}" if line is not None else file
    assert message.startswith(where + ": "), message
    for fragment in fragments:
        assert fragment in message, message
    return err


# --------------------------------------------------------------------------- valid input


def test_hand_written_scenario_is_read_correctly(tmp_path: Path) -> None:
    s = read_scenario(make_dir(tmp_path / "s"))
    assert s.dt == 0.1 and s.n_steps == 4
    assert s.room == (0.0, 0.0, 10.0, 8.0)
    assert s.sensor.min_range == 0.1 and s.sensor.fov_deg == 90.0
    assert s.odometry_noise.sigma_theta_deg == 2.0
    assert s.meta == {"seed": 3, "beacon_model": {"ir": {"miss_rate": 0.05}}}
    np.testing.assert_array_equal(s.landmarks.ids, [0, 1, 2])
    assert s.landmarks.xyz.shape == (3, 3)
    np.testing.assert_array_equal(s.landmarks.xyz[:, 2], [0.5, np.nan, 1.5])
    assert s.beacons.ids == ("b0", "b1") and s.beacons.kind == ("ir", "radio")
    np.testing.assert_array_equal(s.beacons.radius, [1.0, 2.0])
    np.testing.assert_array_equal(s.odometry[2], [0.1, 0.001, -0.02])
    assert s.groundtruth is not None
    np.testing.assert_array_equal(s.groundtruth.t, [0.0, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(s.groundtruth.poses[1], [1.1, 1.0, 0.01])
    # sorted stably by step: the two step-2 readings keep their file order
    np.testing.assert_array_equal(s.observations.step, [0, 1, 2, 2])
    np.testing.assert_array_equal(s.observations.landmark_id, [1, 2, 0, 1])
    np.testing.assert_array_equal(s.observations.range, [2.5, 3.0, 1.2, 2.0])
    np.testing.assert_array_equal(s.detections.step, [0, 1, 3])
    assert s.detections.beacon_id == ("b0", "b1", "b1")
    np.testing.assert_array_equal(s.detections.rssi, [np.nan, -41.25, -45.5])


def assert_scenarios_equal(a: Scenario, b: Scenario) -> None:
    assert (a.dt, a.n_steps, a.room) == (b.dt, b.n_steps, b.room)
    assert a.sensor == b.sensor and a.odometry_noise == b.odometry_noise
    assert a.meta == b.meta
    np.testing.assert_array_equal(a.landmarks.ids, b.landmarks.ids, strict=True)
    np.testing.assert_array_equal(a.landmarks.xyz, b.landmarks.xyz, strict=True)
    assert (a.landmarks.appearance is None) == (b.landmarks.appearance is None)
    if a.landmarks.appearance is not None and b.landmarks.appearance is not None:
        np.testing.assert_array_equal(a.landmarks.appearance, b.landmarks.appearance, strict=True)
    assert a.beacons.ids == b.beacons.ids and a.beacons.kind == b.beacons.kind
    np.testing.assert_array_equal(a.beacons.xy, b.beacons.xy, strict=True)
    np.testing.assert_array_equal(a.beacons.radius, b.beacons.radius, strict=True)
    np.testing.assert_array_equal(a.odometry, b.odometry, strict=True)
    for name in ("step", "landmark_id", "range", "bearing"):
        np.testing.assert_array_equal(
            getattr(a.observations, name), getattr(b.observations, name), strict=True
        )
    np.testing.assert_array_equal(a.detections.step, b.detections.step, strict=True)
    assert a.detections.beacon_id == b.detections.beacon_id
    np.testing.assert_array_equal(a.detections.rssi, b.detections.rssi, strict=True)
    assert (a.groundtruth is None) == (b.groundtruth is None)
    if a.groundtruth is not None and b.groundtruth is not None:
        np.testing.assert_array_equal(a.groundtruth.t, b.groundtruth.t, strict=True)
        np.testing.assert_array_equal(a.groundtruth.poses, b.groundtruth.poses, strict=True)


@pytest.mark.parametrize("kind", ["ir", "radio"])
def test_simulated_scenario_round_trips_exactly(tmp_path: Path, kind: str) -> None:
    config = SimConfig(n_steps=300, n_landmarks=15, n_beacons=4, beacon_kind=kind)
    original = simulate(config, seed=11)
    assert len(original.observations.step) > 100 and len(original.detections.step) > 5
    write_scenario(tmp_path / "out", original)
    again = read_scenario(tmp_path / "out")
    assert_scenarios_equal(original, again)
    header = (tmp_path / "out" / "beacon_detections.csv").read_text().splitlines()[0]
    assert header == ("step,beacon_id,rssi" if kind == "radio" else "step,beacon_id")
    # and writing what was read gives byte-identical files
    write_scenario(tmp_path / "again", again)
    for name in sorted(p.name for p in (tmp_path / "out").iterdir()):
        assert (tmp_path / "out" / name).read_bytes() == (tmp_path / "again" / name).read_bytes()


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
angles = st.floats(min_value=-math.pi, max_value=math.pi, width=64)


@settings(max_examples=25, deadline=None)
@given(
    odo=st.lists(st.tuples(finite, finite, angles), min_size=1, max_size=6),
    readings=st.lists(
        st.tuples(st.floats(min_value=0.0, max_value=1e300), angles), min_size=0, max_size=6
    ),
    dt=st.floats(min_value=1e-300, max_value=1e300),
)
def test_any_floats_round_trip_exactly(
    odo: list[tuple[float, float, float]], readings: list[tuple[float, float]], dt: float
) -> None:
    base = read_scenario(make_dir(Path(tempfile.mkdtemp()) / "s"))
    odometry = np.array([(0.0, 0.0, 0.0), *odo[1:]], dtype=np.float64)
    n = len(odometry)
    scenario = Scenario(
        dt=dt,
        n_steps=n,
        room=base.room,
        sensor=base.sensor,
        odometry_noise=base.odometry_noise,
        landmarks=base.landmarks,
        beacons=base.beacons,
        odometry=odometry,
        observations=Observations(
            step=np.zeros(len(readings), dtype=np.int64),
            landmark_id=np.ones(len(readings), dtype=np.int64),
            range=np.array([r for r, _ in readings], dtype=np.float64),
            bearing=np.array([b for _, b in readings], dtype=np.float64),
        ),
        detections=BeaconDetections(
            step=np.zeros(0, dtype=np.int64), beacon_id=(), rssi=np.zeros(0)
        ),
        meta={"note": "hypothesis"},
    )
    with tempfile.TemporaryDirectory() as out:
        write_scenario(out, scenario)
        assert_scenarios_equal(scenario, read_scenario(out))


def test_extra_columns_and_files_are_ignored(tmp_path: Path) -> None:
    directory = make_dir(
        tmp_path / "s",
        landmarks__csv="name,id,x,y,z,colour\nA,0,1.0,2.0,0.5,red\nB,1,3.0,4.0,,\nC,2,5.0,1.0,1.5,x\n",
        observations__csv=(
            "step,landmark_id,range,bearing,quality\n0,1,2.5,0.3,abc\n2,0,1.2,-0.4,\n"
            "1,2,3.0,0.1,nan\n2,1,2.0,0.0,1\n"
        ),
    )
    (directory / "notes.txt").write_text("not part of the format")
    (directory / "camera.csv").write_text("garbage,,\n")
    (directory / "images").mkdir()
    plain = read_scenario(make_dir(tmp_path / "plain"))
    assert_scenarios_equal(read_scenario(directory), plain)


def test_column_order_does_not_matter(tmp_path: Path) -> None:
    directory = make_dir(
        tmp_path / "s",
        landmarks__csv="z,y,x,id\n0.5,2.0,1.0,0\n,4.0,3.0,1\n1.5,1.0,5.0,2\n",
        beacons__csv="kind,radius,id,y,x\nir,1.0,b0,1,1\nradio,2.0,b1,5,5\n",
        odometry__csv="dtheta,step,dy,dx\n0,0,0,0\n0.01,1,0,0.1\n-0.02,2,0.001,0.1\n0,3,0,0.1\n",
        observations__csv=(
            "bearing,range,landmark_id,step\n0.3,2.5,1,0\n-0.4,1.2,0,2\n0.1,3.0,2,1\n0.0,2.0,1,2\n"
        ),
        beacon_detections__csv="rssi,beacon_id,step\n-45.5,b1,3\n,b0,0\n-41.25,b1,1\n",
        groundtruth__csv=(
            "theta,y,x,t,step\n0.0,1,1,0.0,0\n0.01,1,1.1,0.1,1\n-0.01,1,1.2,0.2,2\n0,1,1.3,0.3,3\n"
        ),
    )
    assert_scenarios_equal(read_scenario(directory), read_scenario(make_dir(tmp_path / "plain")))


def test_rows_of_odometry_and_groundtruth_may_come_in_any_order(tmp_path: Path) -> None:
    directory = make_dir(
        tmp_path / "s",
        odometry__csv="step,dx,dy,dtheta\n2,0.1,0.001,-0.02\n0,0,0,0\n3,0.1,0,0\n1,0.1,0,0.01\n",
    )
    assert_scenarios_equal(read_scenario(directory), read_scenario(make_dir(tmp_path / "plain")))


def test_optional_files_and_columns_may_be_absent(tmp_path: Path) -> None:
    directory = make_dir(
        tmp_path / "s",
        landmarks__csv="id,x,y\n0,1.0,2.0\n1,3.0,4.0\n2,5.0,1.0\n",
        beacons__csv=None,
        groundtruth__csv=None,
        beacon_detections__csv=None,
    )
    s = read_scenario(directory)
    assert np.isnan(s.landmarks.xyz[:, 2]).all()
    assert s.beacons.ids == () and s.beacons.xy.shape == (0, 2) and s.beacons.radius.shape == (0,)
    assert s.groundtruth is None
    assert len(s.detections.step) == 0 and s.detections.beacon_id == ()


def test_detections_without_rssi_column_have_nan_rssi(tmp_path: Path) -> None:
    directory = make_dir(tmp_path / "s", beacon_detections__csv="beacon_id,step\nb1,2\nb0,0\n")
    s = read_scenario(directory)
    np.testing.assert_array_equal(s.detections.step, [0, 2])
    assert s.detections.beacon_id == ("b0", "b1")
    assert np.isnan(s.detections.rssi).all()


def test_header_only_observations_and_blank_lines_are_valid(tmp_path: Path) -> None:
    directory = make_dir(
        tmp_path / "s",
        observations__csv="step,landmark_id,range,bearing\n",
        landmarks__csv="id,x,y,z\n0,1.0,2.0,0.5\n\n1,3.0,4.0,\n2,5.0,1.0,1.5\n\n",
    )
    s = read_scenario(directory)
    assert s.observations.step.shape == (0,) and s.observations.step.dtype == np.int64
    assert s.observations.range.dtype == np.float64
    assert len(s.landmarks.ids) == 3


def test_angle_tolerance_admits_rounding_beyond_pi(tmp_path: Path) -> None:
    text = replace_line(FILES["observations.csv"], 2, f"0,1,2.5,{math.pi + 5e-10!r}")
    s = read_scenario(with_file(tmp_path, "observations.csv", text))
    assert s.observations.bearing[0] == math.pi + 5e-10


def test_write_always_writes_beacon_files_and_drops_stale_groundtruth(tmp_path: Path) -> None:
    s = read_scenario(make_dir(tmp_path / "in", beacons__csv=None, beacon_detections__csv=None))
    out = tmp_path / "out"
    write_scenario(out, s)
    assert (out / "beacons.csv").read_text() == "id,x,y,radius,kind\n"
    assert (out / "beacon_detections.csv").read_text() == "step,beacon_id\n"
    assert (out / "groundtruth.csv").is_file()
    without_truth = Scenario(**{**s.__dict__, "groundtruth": None})
    write_scenario(out, without_truth)
    assert not (out / "groundtruth.csv").exists()
    assert read_scenario(out).groundtruth is None


def test_write_omits_z_column_when_no_z_is_known(tmp_path: Path) -> None:
    s = read_scenario(make_dir(tmp_path / "in", landmarks__csv="id,x,y\n0,1,2\n1,3,4\n2,5,1\n"))
    write_scenario(tmp_path / "out", s)
    assert (tmp_path / "out" / "landmarks.csv").read_text().splitlines()[0] == "id,x,y"


def test_landmarks_without_appearance_column_are_all_unique(tmp_path: Path) -> None:
    assert read_scenario(make_dir(tmp_path / "s")).landmarks.appearance is None


def test_appearance_column_is_read_and_an_empty_cell_is_the_own_id(tmp_path: Path) -> None:
    text = "id,x,y,appearance\n0,1.0,2.0,7\n1,3.0,4.0,\n2,5.0,1.0,7\n"
    s = read_scenario(make_dir(tmp_path / "s", landmarks__csv=text))
    assert s.landmarks.appearance is not None
    np.testing.assert_array_equal(s.landmarks.appearance, [7, 1, 7], strict=True)
    assert s.landmarks.appearance.dtype == np.int64


def test_appearance_round_trips_and_is_written_only_when_set(tmp_path: Path) -> None:
    text = "id,x,y,z,appearance\n0,1.0,2.0,0.5,1\n1,3.0,4.0,,1\n2,5.0,1.0,1.5,\n"
    s = read_scenario(make_dir(tmp_path / "in", landmarks__csv=text))
    write_scenario(tmp_path / "out", s)
    lines = (tmp_path / "out" / "landmarks.csv").read_text().splitlines()
    assert lines[0] == "id,x,y,z,appearance" and lines[3].endswith(",2")
    assert_scenarios_equal(s, read_scenario(tmp_path / "out"))
    unique = Scenario(**{**s.__dict__, "landmarks": replace(s.landmarks, appearance=None)})
    write_scenario(tmp_path / "plain", unique)
    header = (tmp_path / "plain" / "landmarks.csv").read_text().splitlines()[0]
    assert header == "id,x,y,z"
    assert read_scenario(tmp_path / "plain").landmarks.appearance is None


def test_write_rejects_appearance_of_wrong_length_or_sign(tmp_path: Path) -> None:
    s = read_scenario(make_dir(tmp_path / "in"))
    for bad, match in (([0, 1], "appearance has shape"), ([0, -1, 2], "non-negative")):
        lm = replace(s.landmarks, appearance=np.array(bad, dtype=np.int64))
        with pytest.raises(ValueError, match=match):
            write_scenario(tmp_path / "out", Scenario(**{**s.__dict__, "landmarks": lm}))


def test_a_map_that_differs_from_the_world_is_read_written_and_given_to_the_filter(
    tmp_path: Path,
) -> None:
    # the filter's map lacks landmark 2, has landmark 0 moved and beacon b1 elsewhere
    given = make_dir(tmp_path / "in")
    (given / "map_landmarks.csv").write_text("id,x,y\n0,1.5,2.0\n1,3.0,4.0\n")
    (given / "map_beacons.csv").write_text("id,x,y,radius,kind\nb0,1,1,1.0,ir\nb1,6,5,2.0,radio\n")
    s = read_scenario(given)
    assert s.map_landmarks is not None and s.map_beacons is not None
    np.testing.assert_array_equal(s.filter_landmarks.ids, [0, 1], strict=True)
    assert s.filter_landmarks.xyz[0, 0] == 1.5 and s.landmarks.xyz[0, 0] == 1.0
    assert s.filter_beacons.xy[1, 0] == 6.0 and s.beacons.xy[1, 0] == 5.0
    write_scenario(tmp_path / "out", s)
    back = read_scenario(tmp_path / "out")
    assert back.map_landmarks is not None and back.map_beacons is not None
    np.testing.assert_array_equal(back.map_landmarks.xyz, s.map_landmarks.xyz, strict=True)
    np.testing.assert_array_equal(back.map_beacons.xy, s.map_beacons.xy, strict=True)
    prepared = prepare(s)
    assert prepared.landmarks.indices(np.array([0, 1, 2])).tolist() == [0, 1, -1]
    assert prepared.unknown_landmark_readings == 1  # the one reading of landmark 2
    assert prepared.beacons.xy[1, 0] == 6.0
    # without the map files the filter is given the world; stale ones are removed
    plain = Scenario(**{**s.__dict__, "map_landmarks": None, "map_beacons": None})
    write_scenario(tmp_path / "out", plain)
    assert not (tmp_path / "out" / "map_landmarks.csv").exists()
    assert not (tmp_path / "out" / "map_beacons.csv").exists()
    again = read_scenario(tmp_path / "out")
    assert again.map_landmarks is None and again.filter_landmarks is again.landmarks
    assert prepare(again).unknown_landmark_readings == 0
    bad = make_dir(tmp_path / "bad")
    (bad / "map_landmarks.csv").write_text("id,x,y\n0,1,2\n0,3,4\n")
    expect_error(bad, "map_landmarks.csv", 3, "duplicate landmark id 0")


def test_write_rejects_meta_repeating_a_core_key(tmp_path: Path) -> None:
    s = read_scenario(make_dir(tmp_path / "in"))
    with pytest.raises(ValueError, match="dt"):
        write_scenario(tmp_path / "out", Scenario(**{**s.__dict__, "meta": {"dt": 0.2}}))


def test_write_rejects_odometry_of_wrong_length(tmp_path: Path) -> None:
    s = read_scenario(make_dir(tmp_path / "in"))
    with pytest.raises(ValueError, match="odometry"):
        write_scenario(tmp_path / "out", Scenario(**{**s.__dict__, "odometry": np.zeros((3, 3))}))
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- rejections


@pytest.mark.parametrize(
    "name", ["scenario.json", "landmarks.csv", "odometry.csv", "observations.csv"]
)
def test_missing_required_file(tmp_path: Path, name: str) -> None:
    expect_error(with_file(tmp_path, name, None), name, None, "required file is missing")


def test_not_a_directory(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not a directory"):
        read_scenario(tmp_path / "nope")


@pytest.mark.parametrize(
    ("name", "header", "column"),
    [
        ("landmarks.csv", "id,x,z", "y"),
        ("beacons.csv", "id,x,y,radius", "kind"),
        ("groundtruth.csv", "step,t,x,y", "theta"),
        ("odometry.csv", "step,dx,dy", "dtheta"),
        ("observations.csv", "step,landmark_id,bearing", "range"),
        ("beacon_detections.csv", "step,rssi", "beacon_id"),
    ],
)
def test_missing_required_column(tmp_path: Path, name: str, header: str, column: str) -> None:
    expect_error(
        with_file(tmp_path, name, header + "\n"), name, 1, f"missing required column '{column}'"
    )


def test_empty_csv_file(tmp_path: Path) -> None:
    expect_error(with_file(tmp_path, "odometry.csv", ""), "odometry.csv", 1, "no header")


def test_duplicated_column_in_header(tmp_path: Path) -> None:
    text = "step,dx,dy,dtheta,dx\n0,0,0,0,0\n"
    expect_error(with_file(tmp_path, "odometry.csv", text), "odometry.csv", 1, "'dx' appears twice")


def test_row_with_wrong_number_of_fields(tmp_path: Path) -> None:
    text = replace_line(FILES["observations.csv"], 4, "1,2,3.0")
    expect_error(
        with_file(tmp_path, "observations.csv", text), "observations.csv", 4, "3 fields", "4"
    )


@pytest.mark.parametrize(
    ("name", "line", "row", "reason"),
    [
        ("observations.csv", 4, "1,2,abc,0.1", "column 'range': 'abc' is not a number"),
        ("landmarks.csv", 3, "1,,4.0,", "column 'x': '' is not a number"),
        ("odometry.csv", 3, "1,0.1,0,1e3.5", "column 'dtheta': '1e3.5' is not a number"),
        ("groundtruth.csv", 5, "3,0.3,1.3,1_0,0", "column 'y': '1_0' is not a number"),
        ("beacons.csv", 3, "b1,5,5,two,radio", "column 'radius': 'two' is not a number"),
        ("beacon_detections.csv", 3, "0,b0,loud", "column 'rssi': 'loud' is not a number"),
        ("observations.csv", 2, "0.5,1,2.5,0.3", "column 'step': '0.5' is not an integer"),
        ("observations.csv", 2, "0,x1,2.5,0.3", "column 'landmark_id': 'x1' is not an integer"),
        ("landmarks.csv", 2, "1.0,1.0,2.0,0.5", "column 'id': '1.0' is not an integer"),
    ],
)
def test_non_numeric_value(tmp_path: Path, name: str, line: int, row: str, reason: str) -> None:
    text = replace_line(FILES[name], line, row)
    expect_error(with_file(tmp_path, name, text), name, line, reason)


@pytest.mark.parametrize(
    ("name", "line", "row", "reason"),
    [
        ("observations.csv", 3, "2,0,nan,-0.4", "column 'range': 'nan' is not finite"),
        ("landmarks.csv", 4, "2,inf,1.0,1.5", "column 'x': 'inf' is not finite"),
        ("landmarks.csv", 4, "2,5.0,1.0,-inf", "column 'z': '-inf' is not finite"),
        ("odometry.csv", 4, "2,NaN,0.001,-0.02", "column 'dx': 'NaN' is not finite"),
        ("groundtruth.csv", 2, "0,Infinity,1,1,0.0", "column 't': 'Infinity' is not finite"),
        ("beacons.csv", 2, "b0,1,nan,1.0,ir", "column 'y': 'nan' is not finite"),
        ("beacon_detections.csv", 2, "3,b1,inf", "column 'rssi': 'inf' is not finite"),
    ],
)
def test_non_finite_value(tmp_path: Path, name: str, line: int, row: str, reason: str) -> None:
    text = replace_line(FILES[name], line, row)
    expect_error(with_file(tmp_path, name, text), name, line, reason)


@pytest.mark.parametrize("name", ["odometry.csv", "groundtruth.csv"])
def test_missing_step(tmp_path: Path, name: str) -> None:
    lines = FILES[name].splitlines()
    text = "\n".join(lines[:3] + lines[4:]) + "\n"  # drop step 2
    expect_error(with_file(tmp_path, name, text), name, None, "step 2 missing", "0..3")


def test_several_missing_steps_are_listed(tmp_path: Path) -> None:
    text = "step,dx,dy,dtheta\n0,0,0,0\n1,0.1,0,0.01\n"
    expect_error(
        with_file(tmp_path, "odometry.csv", text), "odometry.csv", None, "steps 2, 3 missing"
    )


@pytest.mark.parametrize("name", ["odometry.csv", "groundtruth.csv"])
def test_duplicated_step(tmp_path: Path, name: str) -> None:
    lines = FILES[name].splitlines()
    text = "\n".join([*lines[:4], lines[2], *lines[4:]]) + "\n"  # step 1 again on line 5
    expect_error(with_file(tmp_path, name, text), name, 5, "step 1 is duplicated (first on line 3)")


@pytest.mark.parametrize("name", ["odometry.csv", "groundtruth.csv"])
def test_step_beyond_n_steps_in_per_step_file(tmp_path: Path, name: str) -> None:
    text = replace_line(FILES[name], 5, "4" + FILES[name].splitlines()[4][1:])
    expect_error(with_file(tmp_path, name, text), name, 5, "step 4 is outside [0, 4)")


def test_odometry_step_zero_not_zeros(tmp_path: Path) -> None:
    text = replace_line(FILES["odometry.csv"], 2, "0,0,0.01,0")
    expect_error(
        with_file(tmp_path, "odometry.csv", text), "odometry.csv", 2, "step 0 must be zeros"
    )


@pytest.mark.parametrize(
    ("name", "line", "row", "bad"),
    [
        ("observations.csv", 3, "4,0,1.2,-0.4", "step 4 is outside [0, 4)"),
        ("observations.csv", 3, "-1,0,1.2,-0.4", "step -1 is outside [0, 4)"),
        ("beacon_detections.csv", 4, "7,b1,-41.25", "step 7 is outside [0, 4)"),
    ],
)
def test_reading_step_out_of_range(
    tmp_path: Path, name: str, line: int, row: str, bad: str
) -> None:
    expect_error(with_file(tmp_path, name, replace_line(FILES[name], line, row)), name, line, bad)


def test_observation_of_unknown_landmark(tmp_path: Path) -> None:
    text = replace_line(FILES["observations.csv"], 5, "2,7,2.0,0.0")
    expect_error(
        with_file(tmp_path, "observations.csv", text),
        "observations.csv",
        5,
        "column 'landmark_id': 7 is not in landmarks.csv",
    )


def test_detection_of_unknown_beacon(tmp_path: Path) -> None:
    text = replace_line(FILES["beacon_detections.csv"], 3, "0,b9,")
    expect_error(
        with_file(tmp_path, "beacon_detections.csv", text),
        "beacon_detections.csv",
        3,
        "column 'beacon_id': 'b9' is not in beacons.csv",
    )


def test_detection_without_beacons_file(tmp_path: Path) -> None:
    expect_error(
        with_file(tmp_path, "beacons.csv", None),
        "beacon_detections.csv",
        2,
        "'b1' is not in beacons.csv, which is absent",
    )


def test_duplicate_landmark_id(tmp_path: Path) -> None:
    text = replace_line(FILES["landmarks.csv"], 4, "0,5.0,1.0,1.5")
    expect_error(
        with_file(tmp_path, "landmarks.csv", text),
        "landmarks.csv",
        4,
        "duplicate landmark id 0 (first on line 2)",
    )


def test_negative_landmark_id(tmp_path: Path) -> None:
    text = replace_line(FILES["landmarks.csv"], 3, "-1,3.0,4.0,")
    expect_error(
        with_file(tmp_path, "landmarks.csv", text), "landmarks.csv", 3, "landmark id -1 is negative"
    )


@pytest.mark.parametrize(
    ("cell", "reason"),
    [
        ("1.5", "column 'appearance': '1.5' is not an integer"),
        ("x", "column 'appearance': 'x' is not an integer"),
        ("-2", "column 'appearance': appearance -2 is negative"),
    ],
)
def test_bad_appearance(tmp_path: Path, cell: str, reason: str) -> None:
    text = f"id,x,y,appearance\n0,1.0,2.0,0\n1,3.0,4.0,{cell}\n2,5.0,1.0,\n"
    expect_error(with_file(tmp_path, "landmarks.csv", text), "landmarks.csv", 3, reason)


def test_duplicate_beacon_id(tmp_path: Path) -> None:
    text = replace_line(FILES["beacons.csv"], 3, "b0,5,5,2.0,radio")
    expect_error(
        with_file(tmp_path, "beacons.csv", text),
        "beacons.csv",
        3,
        "duplicate beacon id 'b0' (first on line 2)",
    )


def test_unknown_beacon_kind(tmp_path: Path) -> None:
    text = replace_line(FILES["beacons.csv"], 3, "b1,5,5,2.0,laser")
    expect_error(
        with_file(tmp_path, "beacons.csv", text),
        "beacons.csv",
        3,
        "column 'kind': 'laser' is not one of 'ir', 'radio'",
    )


@pytest.mark.parametrize("radius", ["0", "-1.5"])
def test_non_positive_beacon_radius(tmp_path: Path, radius: str) -> None:
    text = replace_line(FILES["beacons.csv"], 2, f"b0,1,1,{radius},ir")
    expect_error(
        with_file(tmp_path, "beacons.csv", text), "beacons.csv", 2, "column 'radius'", "must be > 0"
    )


def test_negative_range(tmp_path: Path) -> None:
    text = replace_line(FILES["observations.csv"], 4, "1,2,-0.1,0.1")
    expect_error(
        with_file(tmp_path, "observations.csv", text),
        "observations.csv",
        4,
        "column 'range': -0.1 is negative",
    )


@pytest.mark.parametrize(
    ("name", "line", "row", "column"),
    [
        ("observations.csv", 2, "0,1,2.5,3.2", "bearing"),
        ("observations.csv", 2, "0,1,2.5,-3.1416", "bearing"),
        ("groundtruth.csv", 3, "1,0.1,1.1,1,6.28", "theta"),
        ("odometry.csv", 3, "1,0.1,0,-4", "dtheta"),
    ],
)
def test_angle_not_wrapped(tmp_path: Path, name: str, line: int, row: str, column: str) -> None:
    text = replace_line(FILES[name], line, row)
    expect_error(
        with_file(tmp_path, name, text), name, line, f"column '{column}'", "outside [-pi, pi]"
    )


def test_invalid_json_reports_its_line(tmp_path: Path) -> None:
    text = '{\n  "dt": 0.1,\n  "n_steps": 4\n  "room": [0, 0, 10, 8]\n}\n'
    expect_error(
        with_file(tmp_path, "scenario.json", text), "scenario.json", 4, "invalid JSON", "delimiter"
    )


def test_json_top_level_not_an_object(tmp_path: Path) -> None:
    expect_error(
        with_file(tmp_path, "scenario.json", "[1, 2]\n"), "scenario.json", None, "JSON object"
    )


def _json_without(*path: str) -> Callable[[dict[str, object]], None]:
    def edit(doc: dict[str, object]) -> None:
        target: dict[str, object] = doc
        for key in path[:-1]:
            inner = target[key]
            assert isinstance(inner, dict)
            target = inner
        del target[path[-1]]

    return edit


def _json_set(value: object, *path: str) -> Callable[[dict[str, object]], None]:
    def edit(doc: dict[str, object]) -> None:
        target: dict[str, object] = doc
        for key in path[:-1]:
            inner = target[key]
            assert isinstance(inner, dict)
            target = inner
        target[path[-1]] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "reason"),
    [
        (_json_without("dt"), "missing key 'dt'"),
        (_json_without("n_steps"), "missing key 'n_steps'"),
        (_json_without("room"), "missing key 'room'"),
        (_json_without("sensor"), "missing key 'sensor'"),
        (_json_without("odometry"), "missing key 'odometry'"),
        (_json_without("sensor", "fov_deg"), "missing key sensor 'fov_deg'"),
        (_json_without("odometry", "sigma_xy"), "missing key odometry 'sigma_xy'"),
        (_json_set("0.1", "dt"), "'dt' must be a number, got str"),
        (_json_set(True, "dt"), "'dt' must be a number, got bool"),
        (_json_set(2.5, "n_steps"), "'n_steps' must be an integer, got float"),
        (_json_set("4", "n_steps"), "'n_steps' must be an integer, got str"),
        (_json_set(0, "n_steps"), "'n_steps' must be >= 1"),
        (_json_set(0.0, "dt"), "'dt' must be > 0"),
        (_json_set(-0.1, "dt"), "'dt' must be > 0"),
        (_json_set([10, 0, 10, 8], "room"), "xmin < xmax"),
        (_json_set([11, 0, 10, 8], "room"), "xmin < xmax"),
        (_json_set([0, 8, 10, 8], "room"), "ymin < ymax"),
        (_json_set([0, 0, 10], "room"), "list of 4 numbers"),
        (_json_set([0, 0, "10", 8], "room"), "room 'xmax' must be a number"),
        (_json_set({"xmin": 0}, "room"), "list of 4 numbers"),
        (_json_set([1, 2], "sensor"), "'sensor' must be an object, got list"),
        (_json_set("6", "sensor", "max_range"), "sensor 'max_range' must be a number"),
        (_json_set(0.05, "sensor", "max_range"), "'max_range' must exceed 'min_range'"),
        (_json_set(-1.0, "odometry", "sigma_xy"), "odometry 'sigma_xy' must be >= 0"),
        (
            _json_set(-0.01, "sensor", "sigma_range_per_m"),
            "sensor 'sigma_range_per_m' must be >= 0, got -0.01",
        ),
        (
            _json_set("0.05", "sensor", "sigma_range_per_m"),
            "sensor 'sigma_range_per_m' must be a number, got str",
        ),
        (
            _json_set(True, "sensor", "sigma_range_per_m"),
            "sensor 'sigma_range_per_m' must be a number, got bool",
        ),
    ],
)
def test_bad_scenario_json(
    tmp_path: Path, edit: Callable[[dict[str, object]], None], reason: str
) -> None:
    doc = json.loads(json.dumps(JSON_DOC))
    edit(doc)
    expect_error(
        with_file(tmp_path, "scenario.json", json.dumps(doc, indent=2)),
        "scenario.json",
        None,
        reason,
    )


def test_json_nan_is_rejected_for_core_numbers(tmp_path: Path) -> None:
    text = json.dumps(JSON_DOC).replace('"dt": 0.1', '"dt": NaN')
    expect_error(with_file(tmp_path, "scenario.json", text), "scenario.json", None, "finite")


def test_sigma_range_per_m_is_optional_and_defaults_to_zero(tmp_path: Path) -> None:
    assert read_scenario(make_dir(tmp_path / "s")).sensor.sigma_range_per_m == 0.0


def test_sigma_range_per_m_round_trips_and_is_written_only_when_set(tmp_path: Path) -> None:
    scenario = read_scenario(make_dir(tmp_path / "a"))
    write_scenario(tmp_path / "b", scenario)
    written = json.loads((tmp_path / "b/scenario.json").read_text())
    assert "sigma_range_per_m" not in written["sensor"]
    per_m = replace(scenario, sensor=replace(scenario.sensor, sigma_range_per_m=0.0437))
    write_scenario(tmp_path / "c", per_m)
    doc = json.loads((tmp_path / "c/scenario.json").read_text())
    assert doc["sensor"]["sigma_range_per_m"] == 0.0437
    again = read_scenario(tmp_path / "c")
    assert again.sensor == per_m.sensor


@pytest.mark.parametrize("text", ["NaN", "Infinity", "-Infinity"])
def test_sigma_range_per_m_must_be_finite(tmp_path: Path, text: str) -> None:
    doc = json.dumps(JSON_DOC).replace(
        '"sigma_bearing_deg": 1.0', f'"sigma_bearing_deg": 1.0, "sigma_range_per_m": {text}'
    )
    expect_error(
        with_file(tmp_path, "scenario.json", doc),
        "scenario.json",
        None,
        "sensor 'sigma_range_per_m' must be finite",
    )


@pytest.mark.parametrize("value", [-0.1, math.nan, math.inf])
def test_write_rejects_a_bad_sigma_range_per_m(tmp_path: Path, value: float) -> None:
    scenario = read_scenario(make_dir(tmp_path / "a"))
    bad = replace(scenario, sensor=replace(scenario.sensor, sigma_range_per_m=value))
    with pytest.raises(ValueError, match="sigma_range_per_m must be finite and >= 0"):
        write_scenario(tmp_path / "b", bad)
