"""nav2 map_server grid files: YAML + PGM/PNG round trips, map_server's cell semantics
(negate, trinary, scale, raw, the image flip), hand-made files, and malformed ones."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from server.protocol.gridfile import (
    MAX_CELLS_SIDE,
    GridFileError,
    GridMap,
    decode_pgm,
    decode_png,
    encode_png,
    parse_map_yaml,
    read_grid_file,
    write_grid_file,
)

YAML = """\
image: {image}
mode: {mode}
resolution: 0.05
origin: [-1.5, 2.0, 0.0]
negate: {negate}
occupied_thresh: 0.65
free_thresh: 0.196
"""


def trinary_cells(seed: int, shape: tuple[int, int] = (7, 11)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.choice(np.array([-1, 0, 100], dtype=np.int8), size=shape)


@pytest.mark.parametrize("image_format", ["pgm", "png"])
def test_trinary_round_trip_is_exact(tmp_path: Path, image_format: str) -> None:
    cells = trinary_cells(1)
    grid = GridMap(cells=cells, resolution=0.05, origin=(-12.5, 3.25, 0.1))
    image = write_grid_file(tmp_path / "lab.yaml", grid, image_format=image_format)
    assert image == tmp_path / f"lab.{image_format}"
    back = read_grid_file(tmp_path / "lab.yaml")
    np.testing.assert_array_equal(back.cells, cells)
    assert back.cells.dtype == np.int8
    assert back.resolution == 0.05 and back.origin == (-12.5, 3.25, 0.1)
    assert back.mode == "trinary" and back.image == f"lab.{image_format}"


def test_writer_follows_map_saver(tmp_path: Path) -> None:
    # cells: row 0 is the bottom; the image's row 0 is the top
    cells = np.array([[100, 0, -1], [25, 26, 65]], dtype=np.int8)
    write_grid_file(tmp_path / "m.yaml", GridMap(cells=cells, resolution=0.1, origin=(0, 0, 0)))
    data = (tmp_path / "m.pgm").read_bytes()
    assert data.startswith(b"P5\n3 2\n255\n")
    img = np.frombuffer(data[len(b"P5\n3 2\n255\n") :], dtype=np.uint8).reshape(2, 3)
    np.testing.assert_array_equal(img, [[254, 205, 0], [0, 254, 205]])
    text = (tmp_path / "m.yaml").read_text()
    assert "mode: trinary" in text and "negate: 0" in text
    assert "occupied_thresh: 0.65" in text and "free_thresh: 0.196" in text
    meta = parse_map_yaml(text)
    assert meta.image == "m.pgm" and meta.origin == (0.0, 0.0, 0.0)


def write_p2(path: Path, rows: list[list[int]], maxval: int = 255) -> None:
    body = "\n".join(" ".join(str(v) for v in r) for r in rows)
    path.write_text(f"P2\n# a comment\n{len(rows[0])} {len(rows)}\n{maxval}\n{body}\n")


def test_hand_made_p2_trinary_and_flip(tmp_path: Path) -> None:
    # Top row of the image: black (occupied), white (free), mid gray 205 (unknown), 128.
    write_p2(tmp_path / "hand.pgm", [[0, 255, 205, 128], [254, 254, 0, 0]])
    (tmp_path / "hand.yaml").write_text(
        "# written by hand\n"
        "image: 'hand.pgm'   # quoted\n"
        "resolution: 0.5\n"
        "origin: [ 1 , -2.5,0 ]\n"
        "negate: 0\n"
        "occupied_thresh: 0.65\n"
        "free_thresh: 0.196\n"
        "extra_key: ignored\n"
    )
    g = read_grid_file(tmp_path / "hand.yaml")
    # p = (255 - v) / 255: 0 → 1 (occupied), 254 → 0.004 (free), 205 → 0.196 (unknown:
    # not below 0.196), 128 → 0.498 (unknown)
    np.testing.assert_array_equal(g.cells, [[0, 0, 100, 100], [100, 0, -1, -1]])
    assert g.origin == (1.0, -2.5, 0.0) and g.resolution == 0.5


def test_negate_inverts_the_shades(tmp_path: Path) -> None:
    write_p2(tmp_path / "n.pgm", [[0, 255, 205]])
    (tmp_path / "n.yaml").write_text(YAML.format(image="n.pgm", mode="trinary", negate="1"))
    # p = v / 255: 0 → free, 255 → occupied, 205 → 0.80 → occupied
    np.testing.assert_array_equal(read_grid_file(tmp_path / "n.yaml").cells, [[0, 100, 100]])
    (tmp_path / "n.yaml").write_text(YAML.format(image="n.pgm", mode="trinary", negate="false"))
    np.testing.assert_array_equal(read_grid_file(tmp_path / "n.yaml").cells, [[100, 0, -1]])


def test_scale_and_raw_modes(tmp_path: Path) -> None:
    write_p2(tmp_path / "s.pgm", [[0, 255, 150, 100, 50]])
    (tmp_path / "s.yaml").write_text(YAML.format(image="s.pgm", mode="scale", negate="0"))
    # 150: p = 0.4118 → rint((0.4118 - 0.196) / (0.65 - 0.196) * 100) = 48; 100: p = 0.608 → 91
    np.testing.assert_array_equal(
        read_grid_file(tmp_path / "s.yaml").cells, [[100, 0, 48, 91, 100]]
    )
    (tmp_path / "s.yaml").write_text(YAML.format(image="s.pgm", mode="raw", negate="1"))
    np.testing.assert_array_equal(read_grid_file(tmp_path / "s.yaml").cells, [[0, -1, -1, 100, 50]])


def test_pgm_maxval_below_255_is_scaled() -> None:
    img = decode_pgm(b"P2 2 1 15 0 15")
    np.testing.assert_array_equal(img, [[0, 255]])


def _png_with_filters(img: np.ndarray, filters: list[int]) -> bytes:
    """A grayscale PNG whose row y uses filter ``filters[y]`` (an independent encoder)."""
    h, w = img.shape
    out = bytearray()
    prior = [0] * w
    for y in range(h):
        row = [int(v) for v in img[y]]
        f = filters[y]
        out.append(f)
        for x in range(w):
            a = row[x - 1] if x else 0
            b = prior[x]
            c = prior[x - 1] if x else 0
            if f == 0:
                pred = 0
            elif f == 1:
                pred = a
            elif f == 2:
                pred = b
            elif f == 3:
                pred = (a + b) // 2
            else:
                p = a + b - c
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
            out.append((row[x] - pred) % 256)
        prior = row

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + body))
        return struct.pack(">I", len(body)) + kind + body + crc

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
        + chunk(b"tEXt", b"Comment\x00ancillary")
        + chunk(b"IDAT", zlib.compress(bytes(out)))
        + chunk(b"IEND", b"")
    )


def test_png_decoder_undoes_every_filter() -> None:
    rng = np.random.default_rng(7)
    img = rng.integers(0, 256, size=(10, 13), dtype=np.uint8)
    data = _png_with_filters(img, [0, 1, 2, 3, 4, 4, 3, 2, 1, 0])
    np.testing.assert_array_equal(decode_png(data), img)
    np.testing.assert_array_equal(decode_png(encode_png(img)), img)


def test_png_with_a_bad_crc_or_colour_is_refused() -> None:
    img = np.zeros((2, 2), dtype=np.uint8)
    data = bytearray(encode_png(img))
    data[-20] ^= 0xFF  # inside the IDAT chunk
    with pytest.raises(GridFileError, match="bad CRC"):
        decode_png(bytes(data))
    rgb = bytearray(encode_png(img))
    ihdr = struct.pack(">IIBBBBB", 2, 2, 8, 2, 0, 0, 0)
    rgb[16:29] = ihdr
    rgb[29:33] = struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    with pytest.raises(GridFileError, match="8-bit grayscale"):
        decode_png(bytes(rgb))


def _good_yaml(**changes: str) -> str:
    fields = {
        "image": "m.pgm",
        "resolution": "0.05",
        "origin": "[0, 0, 0]",
        "negate": "0",
        "occupied_thresh": "0.65",
        "free_thresh": "0.196",
    }
    fields.update(changes)
    return "".join(f"{k}: {v}\n" for k, v in fields.items())


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"resolution": "0"}, "line 2: resolution: must be in [0.001, 10]"),
        ({"resolution": "nan"}, "line 2: resolution: must be finite"),
        ({"resolution": "fast"}, "line 2: resolution: must be a number"),
        ({"origin": "[0, 0]"}, "line 3: origin: must be a list [x, y, yaw]"),
        ({"origin": "[0, inf, 0]"}, "line 3: origin[1]: must be finite"),
        ({"origin": "[1e9, 0, 0]"}, "line 3: origin[0]: must be <= 10000 m"),
        ({"negate": "2"}, "line 4: negate: must be 0, 1, false or true"),
        ({"occupied_thresh": "1.5"}, "line 5: occupied_thresh: must be in [0, 1]"),
        ({"free_thresh": "0.7"}, "line 6: free_thresh: must be below occupied_thresh"),
        ({"mode": "fancy"}, "line 7: mode: must be one of trinary, scale, raw"),
        ({"image": ""}, "line 1: image: must not be empty"),
        ({"image": "'m.pgm"}, "line 1: unterminated quoted string"),
    ],
)
def test_bad_fields_name_the_line_and_the_field(changes: dict[str, str], message: str) -> None:
    with pytest.raises(GridFileError) as err:
        parse_map_yaml(_good_yaml(**changes), file="map.yaml")
    assert str(err.value).startswith("map.yaml ") and message in str(err.value)


def test_yaml_structure_errors() -> None:
    with pytest.raises(GridFileError, match="missing required field"):
        parse_map_yaml("image: m.pgm\n", file="m.yaml")
    with pytest.raises(GridFileError, match="line 7: resolution: given twice"):
        parse_map_yaml(_good_yaml() + "resolution: 0.1\n", file="m.yaml")
    with pytest.raises(GridFileError, match="line 2: indented lines"):
        parse_map_yaml("origin:\n  - 0\n", file="m.yaml")
    with pytest.raises(GridFileError, match="line 1: expected 'key: value'"):
        parse_map_yaml("just text\n", file="m.yaml")


def test_image_path_must_stay_in_the_yaml_directory(tmp_path: Path) -> None:
    inner = tmp_path / "maps"
    inner.mkdir()
    write_p2(tmp_path / "outside.pgm", [[0]])
    for image in ("../outside.pgm", str(tmp_path / "outside.pgm"), "~/x.pgm"):
        (inner / "m.yaml").write_text(_good_yaml(image=image))
        with pytest.raises(GridFileError, match="image"):
            read_grid_file(inner / "m.yaml")
    (inner / "link.pgm").symlink_to(tmp_path / "outside.pgm")
    (inner / "m.yaml").write_text(_good_yaml(image="link.pgm"))
    with pytest.raises(GridFileError, match="leaves the YAML's directory"):
        read_grid_file(inner / "m.yaml")


def test_oversize_images_and_files_are_refused(tmp_path: Path) -> None:
    side = MAX_CELLS_SIDE + 1
    with pytest.raises(GridFileError, match=f"1..{MAX_CELLS_SIDE} cells a side"):
        decode_pgm(f"P5\n{side} 1\n255\n".encode() + bytes(side))
    with pytest.raises(GridFileError, match="cells a side"):
        write_grid_file(
            tmp_path / "big.yaml",
            GridMap(cells=np.zeros((1, side), np.int8), resolution=0.05, origin=(0, 0, 0)),
        )
    (tmp_path / "m.yaml").write_text(_good_yaml() + "#" * (64 * 1024))
    with pytest.raises(GridFileError, match="larger than"):
        read_grid_file(tmp_path / "m.yaml")
    with pytest.raises(GridFileError, match="truncated"):
        decode_pgm(b"P5\n4 4\n255\n" + bytes(10))
    with pytest.raises(GridFileError, match="P2 holds 3 values, expected 4"):
        decode_pgm(b"P2\n2 2\n255\n0 0 0\n")


def test_yaml_with_a_bom_and_crlf_reads_and_binary_does_not(tmp_path: Path) -> None:
    write_p2(tmp_path / "m.pgm", [[0, 254]])
    (tmp_path / "m.yaml").write_bytes(b"\xef\xbb\xbf" + _good_yaml().replace("\n", "\r\n").encode())
    np.testing.assert_array_equal(read_grid_file(tmp_path / "m.yaml").cells, [[100, 0]])
    (tmp_path / "m.yaml").write_bytes(b"image: \xff\n")
    with pytest.raises(GridFileError, match="not UTF-8 text"):
        read_grid_file(tmp_path / "m.yaml")
