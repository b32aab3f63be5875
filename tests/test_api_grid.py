"""``/api/v1/maps/{id}/grid``: nav2 map_server files in and out of the REST API over a real
SQLite store, cell for cell; the same token, body limit and error shapes as every map
write; a grid already stored is replaced only by naming its revision (``If-Match``)."""

from __future__ import annotations

import gzip
import io
import tarfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from server.api.app import create_app
from server.protocol import gridfile
from server.service.service import LocalizationService, ServiceConfig
from server.store.sqlite import SqliteStore

API = "/api/v1"
TOKEN = "s3cret-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
def service(tmp_path: Path) -> Iterator[LocalizationService]:
    store = SqliteStore(tmp_path / "api.sqlite")
    svc = LocalizationService(store, ServiceConfig(n_particles=100, seed=0))
    svc.start()
    yield svc
    svc.stop()
    store.close()


@pytest.fixture
def client(service: LocalizationService) -> Iterator[TestClient]:
    with TestClient(create_app(service, api_token=TOKEN, max_body_bytes=4 << 20)) as c:
        r = c.post(f"{API}/maps", json={"id": "lab", "name": "Lab"}, headers=AUTH)
        assert r.status_code == 201, r.text
        yield c


def cells_of(seed: int = 0, h: int = 60, w: int = 80, *, trinary: bool = True) -> np.ndarray:
    rng = np.random.default_rng(seed)
    values = [-1, 0, 100] if trinary else list(range(-1, 101))
    return rng.choice(np.array(values, np.int8), size=(h, w)).astype(np.int8)


def map_files(
    tmp_path: Path, cells: np.ndarray, *, name: str = "map", fmt: str = "pgm"
) -> tuple[Path, Path]:
    """map_saver's output for ``cells``: ``name.yaml`` and its image."""
    grid = gridfile.GridMap(cells=cells, resolution=0.05, origin=(-2.0, -1.5, 0.0))
    image = gridfile.write_grid_file(tmp_path / f"{name}.yaml", grid, image_format=fmt)
    return tmp_path / f"{name}.yaml", image


def tar_of(*files: tuple[str, bytes], compress: bool = False) -> bytes:
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w:") as tar:
        for name, body in files:
            info = tarfile.TarInfo(name)
            info.size = len(body)
            tar.addfile(info, io.BytesIO(body))
    data = out.getvalue()
    return gzip.compress(data) if compress else data


def archive(tmp_path: Path, cells: np.ndarray, **kw: object) -> bytes:
    compress = bool(kw.pop("compress", False))
    yaml_path, image = map_files(tmp_path, cells, **kw)  # type: ignore[arg-type]
    return tar_of(
        (yaml_path.name, yaml_path.read_bytes()),
        (image.name, image.read_bytes()),
        compress=compress,
    )


def put(client: TestClient, body: bytes, **headers: str) -> httpx.Response:
    return client.put(
        f"{API}/maps/lab/grid",
        content=body,
        headers={**AUTH, "Content-Type": "application/x-tar", **headers},
    )


def test_map_saver_output_round_trips_byte_for_byte(client: TestClient, tmp_path: Path) -> None:
    cells = cells_of()
    yaml_path, image = map_files(tmp_path, cells)
    r = put(
        client, tar_of((yaml_path.name, yaml_path.read_bytes()), (image.name, image.read_bytes()))
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["width"], body["height"], body["resolution"]) == (80, 60, 0.05)
    assert body["origin"] == [-2.0, -1.5, 0.0] and body["mode"] == "trinary"
    assert r.headers["etag"] == f'"{body["revision"]}"'

    got = client.get(f"{API}/maps/lab/grid")
    assert got.status_code == 200 and got.headers["content-type"] == "application/x-tar"
    assert got.headers["etag"] == f'"{body["revision"]}"'
    assert 'filename="lab.tar"' in got.headers["content-disposition"]
    out = tmp_path / "out"
    out.mkdir()
    with tarfile.open(fileobj=io.BytesIO(got.content)) as tar:
        assert sorted(tar.getnames()) == ["lab.pgm", "lab.yaml"]
        tar.extractall(out, filter="data")
    back = gridfile.read_grid_file(out / "lab.yaml")
    np.testing.assert_array_equal(back.cells, cells)
    assert back.resolution == 0.05 and back.origin == (-2.0, -1.5, 0.0)
    # the image is map_saver's own: the very bytes that were uploaded
    assert (out / "lab.pgm").read_bytes() == image.read_bytes()

    pgm = client.get(f"{API}/maps/lab/grid", params={"format": "pgm"})
    assert pgm.headers["content-type"] == "image/x-portable-graymap"
    assert pgm.content == image.read_bytes()
    text = client.get(f"{API}/maps/lab/grid", params={"format": "yaml"}).text
    assert "image: lab.pgm\n" in text and "resolution: 0.05\n" in text
    png = client.get(f"{API}/maps/lab/grid", params={"format": "png"}).content
    np.testing.assert_array_equal(gridfile.decode_png(png), gridfile.decode_pgm(pgm.content))

    summary = client.get(f"{API}/maps/lab").json()
    assert summary["grid"]["revision"] == body["revision"] and summary["grid"]["width"] == 80


def test_scale_maps_png_and_gzip_keep_every_cell(client: TestClient, tmp_path: Path) -> None:
    cells = cells_of(3, trinary=False)
    grid = gridfile.GridMap(cells=cells, resolution=0.1, origin=(1.0, 2.0, 0.5), mode="raw")
    text, image = gridfile.encode_grid_file(grid, "m.png", image_format="png", lossless=True)
    r = put(client, tar_of(("maps/m.yaml", text.encode()), ("maps/m.png", image), compress=True))
    assert r.status_code == 200, r.text
    assert r.json()["mode"] == "raw"
    got = client.get(f"{API}/maps/lab/grid")
    with tarfile.open(fileobj=io.BytesIO(got.content)) as tar:
        tar.extractall(tmp_path / "x", filter="data")
    np.testing.assert_array_equal(gridfile.read_grid_file(tmp_path / "x/lab.yaml").cells, cells)


def test_a_stored_grid_is_replaced_only_by_naming_its_revision(
    client: TestClient, tmp_path: Path
) -> None:
    first = put(client, archive(tmp_path, cells_of(1)))
    rev = first.json()["revision"]
    r = put(client, archive(tmp_path, cells_of(2)))
    assert r.status_code == 409
    assert f'If-Match: \\"{rev}\\"' in r.text
    r = put(client, archive(tmp_path, cells_of(2)), **{"If-Match": '"1"'})
    assert r.status_code == 412 and "read it again" in r.json()["detail"]
    r = put(client, archive(tmp_path, cells_of(2)), **{"If-Match": "soon"})
    assert r.status_code == 422 and "If-Match" in r.json()["detail"]
    pgm = client.get(f"{API}/maps/lab/grid", params={"format": "pgm"}).content
    assert np.array_equal(gridfile.decode_pgm(pgm)[::-1] == 0, cells_of(1) == 100)  # unchanged
    r = put(client, archive(tmp_path, cells_of(2)), **{"If-Match": f'"{rev}"'})
    assert r.status_code == 200 and r.json()["revision"] > rev
    new = r.json()["revision"]
    r = client.delete(f"{API}/maps/lab/grid", headers={**AUTH, "If-Match": f'"{rev}"'})
    assert r.status_code == 412
    assert (
        client.delete(f"{API}/maps/lab/grid", headers={**AUTH, "If-Match": f'"{new}"'}).status_code
        == 204
    )
    r = client.get(f"{API}/maps/lab/grid")
    assert r.status_code == 404 and r.json() == {"detail": "map 'lab' has no grid"}
    assert client.get(f"{API}/maps/lab").json()["grid"] is None
    assert client.delete(f"{API}/maps/lab/grid", headers=AUTH).status_code == 404


def test_writes_need_the_token_like_every_map_write(client: TestClient, tmp_path: Path) -> None:
    body = archive(tmp_path, cells_of())
    r = client.put(f"{API}/maps/lab/grid", content=body)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = client.put(f"{API}/maps/lab/grid", content=body, headers={"Authorization": "Bearer no"})
    assert r.status_code == 403
    assert client.delete(f"{API}/maps/lab/grid").status_code == 401
    assert client.get(f"{API}/maps/lab").json()["grid"] is None


def test_an_oversized_body_is_refused_before_it_is_read(client: TestClient) -> None:
    r = client.put(
        f"{API}/maps/lab/grid",
        content=b"\0" * ((4 << 20) + 1),
        headers={**AUTH, "Content-Type": "application/x-tar"},
    )
    assert r.status_code == 413 and "over the limit of 4194304 bytes" in r.json()["detail"]


@pytest.mark.parametrize(
    ("files", "detail"),
    [
        ([("a.txt", b"hello")], "must hold exactly one map YAML (*.yaml), found 0 (a.txt)"),
        (
            [("m.yaml", b"image: m.pgm\nresolution: 0.05\n")],
            "m.yaml: missing required field(s): origin, negate",
        ),
        (
            [
                (
                    "m.yaml",
                    b"image: other.pgm\nresolution: 0.05\norigin: [0,0,0]\nnegate: 0\n"
                    b"occupied_thresh: 0.65\nfree_thresh: 0.196\n",
                )
            ],
            "m.yaml: image: names 'other.pgm', which the archive does not hold",
        ),
        (
            [
                (
                    "m.yaml",
                    b"image: m.pgm\nresolution: 50\norigin: [0,0,0]\nnegate: 0\n"
                    b"occupied_thresh: 0.65\nfree_thresh: 0.196\n",
                ),
                ("m.pgm", b"P5\n2 2\n255\n\0\0\0\0"),
            ],
            "m.yaml line 2: resolution: must be in [0.001, 10], got 50",
        ),
        (
            [
                (
                    "m.yaml",
                    b"image: m.pgm\nresolution: 0.05\norigin: [0,0,0]\nnegate: 0\n"
                    b"occupied_thresh: 0.65\nfree_thresh: 0.196\n",
                ),
                ("m.pgm", b"P5\n5000 2\n255\n"),
            ],
            "m.pgm: image must be 1..4096 cells a side, got 5000 x 2",
        ),
    ],
)
def test_bad_uploads_are_refused_naming_the_file_and_field(
    client: TestClient, files: list[tuple[str, bytes]], detail: str
) -> None:
    r = put(client, tar_of(*files))
    assert r.status_code == 422, r.text
    assert detail in r.json()["detail"]
    assert r.json()["detail"].startswith("grid upload")
    assert client.get(f"{API}/maps/lab").json()["grid"] is None


def test_not_an_archive_says_what_to_send(client: TestClient, tmp_path: Path) -> None:
    r = put(client, b"image: m.pgm\n")
    assert r.status_code == 422
    assert "grid upload: not a tar archive" in r.json()["detail"]
    yaml_path, image = map_files(tmp_path, cells_of())
    r = client.put(
        f"{API}/maps/lab/grid",
        files={"yaml": yaml_path.read_bytes(), "image": image.read_bytes()},
        headers=AUTH,
    )
    assert r.status_code == 422 and "not a multipart form" in r.json()["detail"]
    assert "tar c map.yaml map.pgm" in r.json()["detail"]


def test_a_gzip_bomb_stops_at_the_cap(client: TestClient) -> None:
    bomb = gzip.compress(b"\0" * (gridfile.MAX_ARCHIVE_BYTES + 10), compresslevel=9)
    assert len(bomb) < 4 << 20
    r = put(client, bomb)
    assert r.status_code == 422 and "inflates past" in r.json()["detail"]


def test_unknown_maps_are_404_and_the_route_is_documented(client: TestClient) -> None:
    r = client.put(f"{API}/maps/nope/grid", content=b"x", headers=AUTH)
    assert r.status_code == 404 and r.json() == {"detail": "map 'nope' not found"}
    assert client.get(f"{API}/maps/nope/grid").status_code == 404
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/api/v1/maps/{map_id}/grid"]
    assert set(op) == {"put", "get", "delete"}
    assert "application/x-tar" in op["put"]["requestBody"]["content"]
    assert "412" in op["put"]["responses"] and "413" in op["put"]["responses"]
    assert "application/x-tar" in op["get"]["responses"]["200"]["content"]
