"""The ``beaconloc.map/1`` map file: round trip, REST-API compatibility, malformed files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from server.api.schemas import MapFile as ApiMapFile
from server.protocol.mapfile import (
    FORMAT,
    MapFile,
    MapFileError,
    MapLandmark,
    read_map_file,
    write_map_file,
)


def sample(**overrides: Any) -> MapFile:
    fields: dict[str, Any] = dict(
        id="lab-1",
        name="lab, first floor",
        room=(0.0, 0.0, 16.0, 12.0),
        source="runs/r1",
        landmarks=(
            MapLandmark(
                id=0, x=3.1, y=1.2, z=None, cov=((1e-4, 2e-6), (2e-6, 3e-4)), observations=42
            ),
            MapLandmark(id=7, x=-0.1 / 3, y=12.0, z=1.5, cov=None, observations=0),
            MapLandmark(
                id=2**40,
                x=5.0,
                y=5.0,
                cov=((1.0, 0.0), (0.0, 1.0)),
                observations=3,
                descriptor=bytes(range(128)),  # a uint8 SIFT descriptor
            ),
        ),
    )
    fields.update(overrides)
    return MapFile(**fields)


def test_round_trip_is_exact(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    m = sample()
    write_map_file(path, m)
    back = read_map_file(path)
    assert back == m
    assert back.landmarks[1].x == -0.1 / 3  # repr precision
    doc = json.loads(path.read_text())
    assert doc["format"] == FORMAT and doc["created_by"] == "beaconloc map build"
    assert doc["landmarks"][0]["cov"] == [[1e-4, 2e-6], [2e-6, 3e-4]]
    assert "descriptor" not in doc["landmarks"][0]  # absent when null
    assert doc["landmarks"][2]["descriptor"] == (
        "AAECAwQFBgcICQoLDA0ODxAREhMUFRYXGBkaGxwdHh8gISIjJCUmJygpKissLS4vMDEyMzQ1Njc4OTo7PD0+P0BB"
        "QkNERUZHSElKS0xNTk9QUVJTVFVWV1hZWltcXV5fYGFiY2RlZmdoaWprbG1ub3BxcnN0dXZ3eHl6e3x9fn8="
    )
    # "{", 7 header fields, '"landmarks": [', one line per landmark, "]", "}"
    assert len(path.read_text().splitlines()) == 1 + 7 + 1 + 3 + 2
    assert not list(tmp_path.glob(".*tmp*"))  # atomic write leaves no temporary


def test_from_arrays_and_back(tmp_path: Path) -> None:
    cov = np.array([np.eye(2) * 1e-4, [[2e-4, 1e-5], [1e-5, 3e-4]]])
    m = MapFile.from_arrays(
        id="m",
        ids=[4, 9],
        xy=[[1.0, 2.0], [3.0, 4.0]],
        cov=cov,
        observations=[5, 6],
        z=[np.nan, 2.0],
    )
    write_map_file(tmp_path / "a.json", m)
    ids, xy, cov_back = read_map_file(tmp_path / "a.json").arrays()
    assert ids.tolist() == [4, 9] and np.array_equal(xy, [[1.0, 2.0], [3.0, 4.0]])
    assert np.array_equal(cov_back, cov)
    assert [lm.z for lm in m.landmarks] == [None, 2.0]


def test_the_rest_api_accepts_a_map_without_descriptors(tmp_path: Path) -> None:
    landmarks = tuple(lm for lm in sample().landmarks if lm.descriptor is None)
    write_map_file(tmp_path / "m.json", sample(landmarks=landmarks))
    body = ApiMapFile.model_validate(json.loads((tmp_path / "m.json").read_text()))
    assert body.id == "lab-1" and len(body.landmarks) == 2
    assert body.landmarks[0].cov == [[1e-4, 2e-6], [2e-6, 3e-4]]
    assert body.landmarks[0].observations == 42


def _doc() -> dict[str, Any]:
    return {
        "format": FORMAT,
        "id": "m1",
        "name": "",
        "frame": "world",
        "room": [0, 0, 4, 3],
        "source": "",
        "created_by": "test",
        "landmarks": [{"id": 1, "x": 1.0, "y": 2.0, "cov": [[1, 0], [0, 1]], "observations": 2}],
    }


def _lm(**change: Any) -> dict[str, Any]:
    d = _doc()
    d["landmarks"][0].update(change)
    return d


def _drop(key: str) -> dict[str, Any]:
    d = _doc()
    del d[key]
    return d


@pytest.mark.parametrize(
    ("doc", "field", "reason"),
    [
        ([1, 2], None, "top level must be a JSON object"),
        (_drop("format"), "format", "missing"),
        ({**_doc(), "format": "beaconloc.map/2"}, "format", "is not 'beaconloc.map/1'"),
        (_drop("id"), "id", "missing"),
        ({**_doc(), "id": "a b"}, "id", "1-64 characters"),
        ({**_doc(), "frame": "odom"}, "frame", "not supported"),
        ({**_doc(), "room": [0, 0, 1]}, "room", "null or [xmin"),
        ({**_doc(), "room": [0, 5, 1, 1]}, "room", "ymin < ymax"),
        ({**_doc(), "room": [0, "a", 1, 1]}, "room[1]", "must be a number"),
        (_drop("landmarks"), "landmarks", "missing"),
        ({**_doc(), "landmarks": {}}, "landmarks", "must be a list"),
        ({**_doc(), "landmarks": [3]}, "landmarks[0]", "must be an object"),
        ({**_doc(), "name": 3}, "name", "must be a string"),
        (_lm(x="1.0"), "landmarks[0].x", "must be a number, got a string"),
        (_lm(y=True), "landmarks[0].y", "must be a number, got a boolean"),
        (_lm(z="high"), "landmarks[0].z", "must be a number"),
        (_lm(id=-1), "landmarks[0].id", "must be in [0, "),
        (_lm(id=1.5), "landmarks[0].id", "must be an integer"),
        (_lm(observations=-3), "landmarks[0].observations", "must be >= 0"),
        (_lm(cov=[[1, 0]]), "landmarks[0].cov", "2×2 matrix"),
        (_lm(cov=[[1, 0.5], [0, 1]]), "landmarks[0].cov", "must be symmetric"),
        (_lm(cov=[[1, 2], [2, 1]]), "landmarks[0].cov", "positive semi-definite"),
        (_lm(cov=[[1, 0], [0, None]]), "landmarks[0].cov[1][1]", "must be a number, got null"),
        (_lm(descriptor="not base64!"), "landmarks[0].descriptor", "not valid base64"),
        (_lm(obsevations=2), "landmarks[0]", "unknown field 'obsevations'"),
    ],
)
def test_malformed_documents_name_the_field(
    tmp_path: Path, doc: object, field: str | None, reason: str
) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError) as info:
        read_map_file(path)
    err = info.value
    assert err.field == field and reason in err.reason, str(err)
    assert str(err).startswith(str(path))


def test_missing_x_and_duplicate_ids(tmp_path: Path) -> None:
    d = _doc()
    del d["landmarks"][0]["x"]
    (tmp_path / "a.json").write_text(json.dumps(d))
    with pytest.raises(MapFileError, match=r"landmarks\[0\]: missing field 'x'"):
        read_map_file(tmp_path / "a.json")
    d = _doc()
    d["landmarks"].append(dict(d["landmarks"][0]))
    (tmp_path / "b.json").write_text(json.dumps(d))
    with pytest.raises(MapFileError, match=r"landmarks\[1\].id: duplicate id 1 \(first at"):
        read_map_file(tmp_path / "b.json")


def test_syntax_errors_give_the_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text('{\n  "format": "beaconloc.map/1",\n  "id": "m1",,\n}\n')
    with pytest.raises(MapFileError) as info:
        read_map_file(path)
    assert info.value.line == 3 and "invalid JSON" in info.value.reason
    assert f"{path} line 3: invalid JSON" in str(info.value)
    path.write_text(json.dumps(_doc()).replace("1.0", "NaN"))
    with pytest.raises(MapFileError, match="NaN is not a valid JSON number"):
        read_map_file(path)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(MapFileError, match="no such file"):
        read_map_file(tmp_path / "absent.json")
    with pytest.raises(MapFileError, match="is a directory"):
        read_map_file(tmp_path)
    (tmp_path / "bin.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(MapFileError, match="not UTF-8"):
        read_map_file(tmp_path / "bin.json")


def test_unknown_top_level_keys_are_kept_aside(tmp_path: Path) -> None:
    (tmp_path / "m.json").write_text(json.dumps({**_doc(), "comment": "hi"}))
    m = read_map_file(tmp_path / "m.json")
    assert m.extra == {"comment": "hi"} and m.created_by == "test"


def test_the_writer_refuses_what_the_reader_would_reject(tmp_path: Path) -> None:
    bad = sample(landmarks=(MapLandmark(id=0, x=float("nan"), y=0.0),))
    with pytest.raises(MapFileError, match=r"landmarks\[0\].x: must be finite"):
        write_map_file(tmp_path / "m.json", bad)
    assert not list(tmp_path.iterdir())
    with pytest.raises(MapFileError, match="id"):
        write_map_file(tmp_path / "m.json", sample(id=""))


@pytest.mark.parametrize(
    ("doc", "field", "reason"),
    [
        (_lm(x=1e308), "landmarks[0].x", "within ±10000 m"),
        (_lm(z=-2e4), "landmarks[0].z", "within ±10000 m"),
        ({**_doc(), "room": [-1e308, -1e308, 1e308, 1e308]}, "room[0]", "within ±10000 m"),
        (_lm(descriptor="AAAA"), "landmarks[0].descriptor", "got 3"),
        (_lm(observations=2**63), "landmarks[0].observations", "2**63-1"),
        (_lm(cov=[[1e12, 0], [0, 1e12]]), "landmarks[0].cov", "variances must be <="),
        ({**_doc(), "name": "n" * 1_000_000}, "name", "at most 200 characters"),
        ({**_doc(), "source": "s" * 1001}, "source", "at most 1000 characters"),
    ],
)
def test_map_files_hold_the_same_bounds_as_the_rest_import(
    tmp_path: Path, doc: object, field: str, reason: str
) -> None:
    """Issue 11: the map tools refuse what ``POST /maps/import`` refuses (one set of bounds)."""
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(MapFileError) as info:
        read_map_file(path)
    assert info.value.field == field and reason in info.value.reason, str(info.value)
