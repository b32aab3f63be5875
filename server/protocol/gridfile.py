"""Occupancy-grid map files in nav2 map_server's format: a YAML file and a grayscale image.

The YAML file is flat::

    image: intel.pgm            # relative to the YAML's directory (it must stay inside it)
    mode: trinary               # trinary (default), scale or raw
    resolution: 0.05            # metres per cell, in [0.001, 10]
    origin: [-20.0, -15.0, 0.0] # x, y (m) of the image's lower-left corner, yaw (rad)
    negate: 0                   # 0/1 or false/true
    occupied_thresh: 0.65
    free_thresh: 0.196

Only this subset of YAML is read (:func:`parse_map_yaml`): one ``key: value`` per line,
``#`` comments, plain or quoted scalars and a flow list ``[x, y, yaw]`` for ``origin``;
anything else is an error naming the file, the line and the field. Unknown keys are
ignored, as map_server ignores them; a key given twice is an error.

The image is an 8-bit PGM (binary ``P5`` or ascii ``P2``; a maxval below 255 is scaled to
0..255) or an 8-bit grayscale PNG (decoded with :mod:`zlib`, all five row filters, no
interlacing), at most :data:`MAX_CELLS_SIDE` cells a side.

Cell values are map_server's (ROS 1 map_server and nav2 up to Jazzy; nav2 since 2025 makes
both comparisons inclusive, which differs only for a pixel exactly at a threshold): with a
pixel value ``v``, ``p = (255 - v) / 255``, or ``v / 255`` when ``negate``;

- ``trinary``: ``p > occupied_thresh`` → 100, ``p < free_thresh`` → 0, else -1 (unknown);
- ``scale``: the same at both ends, and in between map_server's
  ``rint((p - free_thresh) / (occupied_thresh - free_thresh) * 100)``;
- ``raw``: ``v`` itself if ``v <= 100``, else -1 (``negate`` does not apply).

The image's row 0 is the top of the map; :class:`GridMap` keeps ``cells[0]`` as the
bottom row (y-min), so ``cells[i, j]`` is the cell whose lower-left corner is at
``origin + resolution * (j, i)`` in the grid's frame (rotated by ``origin[2]``).

:func:`write_grid_file` writes as nav2's map_saver does in trinary mode: occupied
(``>= 65``) as 0, free (``<= 25``) as 254, anything else as 205, with
``occupied_thresh: 0.65`` and ``free_thresh: 0.196`` in the YAML (map_saver's values for
trinary files: with 0.25 the unknown pixel 205, ``p = 0.196``, would read back as free).

Standard library and numpy only.
"""

from __future__ import annotations

import io
import math
import os
import re
import struct
import tarfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from . import bounds
from .mapfile import LocatedFileError

MAX_CELLS_SIDE = 4096
"""Width and height of a grid image at most (cells)."""

MAX_YAML_BYTES = 64 * 1024
"""A map YAML file at most: it holds seven short keys."""

MAX_IMAGE_BYTES = 4 * MAX_CELLS_SIDE * MAX_CELLS_SIDE + (1 << 20)
"""An image file at most: an ascii PGM of the largest grid (three digits and a space a
cell) plus room for comments."""

RESOLUTION_M = (0.001, 10.0)
"""Metres per cell: from a millimetre to ten metres."""

MODES = ("trinary", "scale", "raw")

SAVE_OCCUPIED_THRESH = 0.65
SAVE_FREE_THRESH = 0.196
"""The thresholds map_saver writes in a trinary YAML (they separate 0, 205 and 254)."""

SAVE_OCCUPIED_AT = 65
SAVE_FREE_AT = 25
"""map_saver's trinary classes: a cell value ``>= 65`` is written occupied, ``<= 25`` free."""

OCCUPIED, FREE, UNKNOWN = 100, 0, -1
_PIXEL_OCCUPIED, _PIXEL_FREE, _PIXEL_UNKNOWN = 0, 254, 205
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"

Int8Array = NDArray[np.int8]
UInt8Array = NDArray[np.uint8]


class GridFileError(LocatedFileError):
    """A malformed grid map (:class:`~.mapfile.LocatedFileError`)."""


@dataclass(frozen=True, kw_only=True, eq=False)
class GridMap:
    """An occupancy grid as read from (or to be written to) a map file.

    ``cells``: (H, W) int8, row 0 the bottom of the map (y-min), column 0 its left (x-min);
    -1 unknown, 0 free, 100 occupied (``scale`` and ``raw`` maps also hold 1..99).
    ``resolution``: metres per cell. ``origin``: (x, y, yaw), the pose of the lower-left
    corner of cell (0, 0) in the world frame (m, m, rad). ``mode``: how the image was read.
    """

    cells: Int8Array
    resolution: float
    origin: tuple[float, float, float]
    mode: str = "trinary"
    image: str = field(default="", compare=False)
    """The image file's name, as the YAML gave it (empty for a grid not read from a file)."""

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in cells."""
        return (int(self.cells.shape[0]), int(self.cells.shape[1]))


@dataclass(frozen=True, kw_only=True)
class MapYaml:
    """The fields of a map YAML file, checked (see the module docstring)."""

    image: str
    resolution: float
    origin: tuple[float, float, float]
    negate: bool
    occupied_thresh: float
    free_thresh: float
    mode: str = "trinary"


# --------------------------------------------------------------------------- YAML


_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_REQUIRED = ("image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh")


def parse_map_yaml(text: str, *, file: str = "<yaml>") -> MapYaml:
    """The fields of a map YAML document (the flat subset of the module docstring).

    Raises:
        GridFileError: naming ``file``, the line and the field of the first problem.
    """
    raw: dict[str, tuple[int, str | list[str]]] = {}
    for n, line in enumerate(text.splitlines(), start=1):
        body = _strip_comment(line, file, n).strip()
        if not body or body in ("---", "..."):
            continue
        if line[:1] in (" ", "\t"):
            raise GridFileError(file, "indented lines are not supported (a flat mapping)", line=n)
        key, sep, value = body.partition(":")
        key = key.strip()
        if not sep or not _KEY_RE.fullmatch(key):
            raise GridFileError(file, f"expected 'key: value', got {body[:60]!r}", line=n)
        if key in raw:
            raise GridFileError(file, "given twice", field=key, line=n)
        value = value.strip()
        if value.startswith("["):
            if not value.endswith("]"):
                raise GridFileError(file, "a list must close on its line", field=key, line=n)
            inner = value[1:-1].strip()
            items = (
                [] if not inner else [_scalar(v.strip(), file, n, key) for v in inner.split(",")]
            )
            raw[key] = (n, items)
        else:
            raw[key] = (n, _scalar(value, file, n, key))
    missing = [k for k in _REQUIRED if k not in raw]
    if missing:
        raise GridFileError(file, f"missing required field(s): {', '.join(missing)}")

    def text_field(key: str) -> tuple[int, str]:
        n, v = raw[key]
        if isinstance(v, list):
            raise GridFileError(file, "must be a single value, not a list", field=key, line=n)
        return n, v

    def number(key: str, lo: float, hi: float) -> float:
        n, v = text_field(key)
        out = _float(v, file, n, key)
        if not lo <= out <= hi:
            raise GridFileError(file, f"must be in [{lo:g}, {hi:g}], got {v}", field=key, line=n)
        return out

    n_img, image = text_field("image")
    if not image:
        raise GridFileError(file, "must not be empty", field="image", line=n_img)
    resolution = number("resolution", *RESOLUTION_M)
    occupied = number("occupied_thresh", 0.0, 1.0)
    free = number("free_thresh", 0.0, 1.0)
    if not free < occupied:
        n, _ = raw["free_thresh"]
        raise GridFileError(
            file,
            f"must be below occupied_thresh ({occupied:g}), got {free:g}",
            field="free_thresh",
            line=n,
        )
    n_neg, neg = text_field("negate")
    negate_map = {"0": False, "1": True, "false": False, "true": True}
    if neg.lower() not in negate_map:
        raise GridFileError(
            file, f"must be 0, 1, false or true, got {neg!r}", field="negate", line=n_neg
        )
    mode = "trinary"
    if "mode" in raw:
        n_mode, mode = text_field("mode")
        if mode not in MODES:
            raise GridFileError(
                file, f"must be one of {', '.join(MODES)}, got {mode!r}", field="mode", line=n_mode
            )
    n_org, org = raw["origin"]
    if not isinstance(org, list) or len(org) != 3:
        raise GridFileError(
            file, "must be a list [x, y, yaw] of three numbers", field="origin", line=n_org
        )
    xyz = [_float(v, file, n_org, f"origin[{k}]") for k, v in enumerate(org)]
    try:
        origin = bounds.check_pose("origin", xyz)
    except bounds.BoundsError as err:
        raise GridFileError(file, err.reason, field=err.field, line=n_org) from None
    return MapYaml(
        image=image,
        resolution=resolution,
        origin=origin,
        negate=negate_map[neg.lower()],
        occupied_thresh=occupied,
        free_thresh=free,
        mode=mode,
    )


def _strip_comment(line: str, file: str, n: int) -> str:
    """``line`` without a ``#`` comment (one outside quotes, at the start or after a space)."""
    quote = ""
    for k, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (k == 0 or line[k - 1] in " \t"):
            return line[:k]
    if quote:
        raise GridFileError(file, "unterminated quoted string", line=n)
    return line


def _scalar(value: str, file: str, n: int, key: str) -> str:
    if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
        inner = value[1:-1]
        if value[0] == "'":
            return inner.replace("''", "'")
        if "\\" in inner:
            raise GridFileError(
                file, "escapes in double-quoted strings are not supported", field=key, line=n
            )
        return inner
    if value[:1] in ("'", '"', "{", "[", "&", "*", "!", "|", ">"):
        raise GridFileError(file, f"unsupported YAML value {value[:40]!r}", field=key, line=n)
    return value


def _float(value: str, file: str, n: int, key: str) -> float:
    try:
        out = float(value)
    except ValueError:
        raise GridFileError(
            file, f"must be a number, got {value[:40]!r}", field=key, line=n
        ) from None
    if not math.isfinite(out):
        raise GridFileError(file, f"must be finite, got {value[:40]!r}", field=key, line=n)
    return out


# --------------------------------------------------------------------------- images


def decode_pgm(data: bytes, *, file: str = "<pgm>") -> UInt8Array:
    """An 8-bit PGM (``P5`` binary or ``P2`` ascii) as an (H, W) uint8 array, image row 0
    first (the top). A maxval below 255 is scaled to 0..255 (rounded)."""
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise GridFileError(file, f"not a PGM (magic {magic!r}; P5 or P2 expected)")
    pos = 2
    header: list[int] = []
    while len(header) < 3:
        pos = _skip_space_and_comments(data, pos)
        start = pos
        while pos < len(data) and data[pos : pos + 1].isdigit():
            pos += 1
        if start == pos:
            raise GridFileError(file, "malformed PGM header (width, height, maxval expected)")
        header.append(int(data[start:pos]))
    width, height, maxval = header
    _check_size(file, width, height)
    if not 1 <= maxval <= 255:
        raise GridFileError(file, f"PGM maxval must be 1..255 (8-bit), got {maxval}")
    if magic == b"P5":
        if pos >= len(data) or data[pos : pos + 1] not in (b" ", b"\t", b"\n", b"\r"):
            raise GridFileError(file, "malformed PGM header (no whitespace before the pixels)")
        pixels = data[pos + 1 : pos + 1 + width * height]
        if len(pixels) != width * height:
            raise GridFileError(
                file, f"PGM pixels truncated: {len(pixels)} of {width * height} bytes"
            )
        img = np.frombuffer(pixels, dtype=np.uint8).reshape(height, width)
    else:
        body = re.sub(rb"#[^\n]*", b" ", data[pos:])
        tokens = body.split()
        if len(tokens) != width * height:
            raise GridFileError(
                file, f"PGM P2 holds {len(tokens)} values, expected {width * height}"
            )
        try:
            values = np.array(tokens, dtype=np.int64)
        except ValueError:
            raise GridFileError(file, "PGM P2 values must be integers") from None
        if values.size and (values.min() < 0 or values.max() > maxval):
            raise GridFileError(file, f"PGM P2 values must be in 0..{maxval}")
        img = values.astype(np.uint8).reshape(height, width)
    if int(np.max(img, initial=0)) > maxval:
        raise GridFileError(file, f"PGM pixel above maxval {maxval}")
    if maxval != 255:
        img = np.rint(img.astype(np.float64) * (255.0 / maxval)).astype(np.uint8)
    return np.ascontiguousarray(img)


def _skip_space_and_comments(data: bytes, pos: int) -> int:
    while pos < len(data):
        ch = data[pos : pos + 1]
        if ch == b"#":
            end = data.find(b"\n", pos)
            pos = len(data) if end < 0 else end + 1
        elif ch.isspace():
            pos += 1
        else:
            break
    return pos


def encode_pgm(img: UInt8Array) -> bytes:
    """An (H, W) uint8 image (row 0 the top) as a binary ``P5`` PGM."""
    h, w = img.shape
    return f"P5\n{w} {h}\n255\n".encode() + np.ascontiguousarray(img, dtype=np.uint8).tobytes()


def decode_png(data: bytes, *, file: str = "<png>") -> UInt8Array:
    """An 8-bit grayscale, non-interlaced PNG as an (H, W) uint8 array (row 0 the top).
    Chunk CRCs are checked; ancillary chunks are skipped."""
    if not data.startswith(_PNG_SIGNATURE):
        raise GridFileError(file, "not a PNG (bad signature)")
    pos = len(_PNG_SIGNATURE)
    ihdr: tuple[int, ...] | None = None
    idat: list[bytes] = []
    while True:
        if pos + 8 > len(data):
            raise GridFileError(file, "PNG truncated (no IEND chunk)")
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        body = data[pos + 8 : pos + 8 + length]
        crc = data[pos + 8 + length : pos + 12 + length]
        if len(body) != length or len(crc) != 4:
            raise GridFileError(file, f"PNG chunk {kind!r} truncated")
        if zlib.crc32(kind + body) != struct.unpack(">I", crc)[0]:
            raise GridFileError(file, f"PNG chunk {kind!r} has a bad CRC")
        pos += 12 + length
        if kind == b"IHDR":
            if length != 13:
                raise GridFileError(file, "PNG IHDR must be 13 bytes")
            ihdr = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        elif kind == b"PLTE" or not (kind[0] & 0x20):
            raise GridFileError(file, f"PNG critical chunk {kind!r} is not supported")
    if ihdr is None:
        raise GridFileError(file, "PNG has no IHDR chunk")
    width, height, depth, color, compression, filt, interlace = ihdr
    _check_size(file, width, height)
    if depth != 8 or color != 0:
        raise GridFileError(
            file, f"PNG must be 8-bit grayscale (bit depth 8, color type 0), got {depth}/{color}"
        )
    if compression != 0 or filt != 0 or interlace != 0:
        raise GridFileError(file, "PNG must use deflate, filter method 0 and no interlacing")
    expected = height * (width + 1)
    inflater = zlib.decompressobj()
    try:
        raw = inflater.decompress(b"".join(idat), expected + 1)
    except zlib.error as err:
        raise GridFileError(file, f"PNG image data is corrupt: {err}") from None
    if len(raw) != expected:
        raise GridFileError(file, f"PNG image data holds {len(raw)} bytes, expected {expected}")
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(height, width + 1)
    return _unfilter(rows, file)


def _unfilter(rows: UInt8Array, file: str) -> UInt8Array:
    """Undo PNG's per-row filters (one byte per pixel). None, Sub and Up are vectorized;
    Average and Paeth depend on the pixel to the left and run a Python loop per row."""
    height, w1 = rows.shape
    width = w1 - 1
    out = np.zeros((height, width), dtype=np.uint8)
    prior = np.zeros(width, dtype=np.uint8)
    for y in range(height):
        kind = int(rows[y, 0])
        line = rows[y, 1:]
        if kind == 0:
            cur = line.copy()
        elif kind == 1:
            cur = (np.cumsum(line, dtype=np.int64) & 0xFF).astype(np.uint8)
        elif kind == 2:
            cur = line + prior  # uint8 wraps: mod 256
        elif kind in (3, 4):
            cur = _unfilter_sequential(kind, line.tolist(), prior.tolist())
        else:
            raise GridFileError(file, f"PNG row {y} has an unknown filter type {kind}")
        out[y] = cur
        prior = out[y]
    return out


def _unfilter_sequential(kind: int, line: list[int], prior: list[int]) -> UInt8Array:
    cur = [0] * len(line)
    left = 0
    upleft = 0
    for x, f in enumerate(line):
        up = prior[x]
        if kind == 3:
            v = (f + ((left + up) >> 1)) & 0xFF
        else:
            pa = abs(up - upleft)
            pb = abs(left - upleft)
            pc = abs(left + up - 2 * upleft)
            pred = left if pa <= pb and pa <= pc else (up if pb <= pc else upleft)
            v = (f + pred) & 0xFF
        cur[x] = v
        left = v
        upleft = up
    return np.array(cur, dtype=np.uint8)


def encode_png(img: UInt8Array) -> bytes:
    """An (H, W) uint8 image (row 0 the top) as an 8-bit grayscale PNG (filter None)."""
    h, w = img.shape
    rows = np.zeros((h, w + 1), dtype=np.uint8)
    rows[:, 1:] = img

    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return (
        _PNG_SIGNATURE
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


def _check_size(file: str, width: int, height: int) -> None:
    if not (1 <= width <= MAX_CELLS_SIDE and 1 <= height <= MAX_CELLS_SIDE):
        raise GridFileError(
            file,
            f"image must be 1..{MAX_CELLS_SIDE} cells a side, got {width} x {height}",
        )


# --------------------------------------------------------------------------- cells


def cells_from_image(img: UInt8Array, meta: MapYaml) -> Int8Array:
    """map_server's cell values of an (H, W) image (row 0 the top), as an (H, W) int8 grid
    with row 0 the bottom (see the module docstring)."""
    v = img.astype(np.float64)
    if meta.mode == "raw":
        cells = np.where(img <= 100, img.astype(np.int16), UNKNOWN)
    else:
        p = v / 255.0 if meta.negate else (255.0 - v) / 255.0
        cells = np.full(img.shape, UNKNOWN, dtype=np.int16)
        if meta.mode == "scale":
            scaled = np.rint(
                (p - meta.free_thresh) / (meta.occupied_thresh - meta.free_thresh) * 100.0
            )
            cells = np.clip(scaled, 0, 100).astype(np.int16)
        cells[p > meta.occupied_thresh] = OCCUPIED
        cells[p < meta.free_thresh] = FREE
    return np.ascontiguousarray(cells[::-1].astype(np.int8))


def image_from_cells(cells: Int8Array) -> UInt8Array:
    """map_saver's trinary image of an (H, W) grid (row 0 the bottom): (H, W) uint8 with
    row 0 the top; occupied (``>= 65``) 0, free (``0..25``) 254, anything else 205."""
    c = np.asarray(cells).astype(np.int16)
    img = np.full(c.shape, _PIXEL_UNKNOWN, dtype=np.uint8)
    img[(c >= 0) & (c <= SAVE_FREE_AT)] = _PIXEL_FREE
    img[(c >= SAVE_OCCUPIED_AT) & (c <= 100)] = _PIXEL_OCCUPIED
    return np.ascontiguousarray(img[::-1])


# --------------------------------------------------------------------------- files


def read_grid_file(path: str | Path) -> GridMap:
    """Read a map YAML and its image (PGM or PNG, told apart by their first bytes).

    Raises:
        GridFileError: a malformed or oversized YAML or image, or an image path that leaves
            the YAML's directory.
        OSError: a file that cannot be read.
    """
    yaml_path = Path(path)
    file = str(yaml_path)
    meta = decode_map_yaml(_read_capped(yaml_path, MAX_YAML_BYTES, file), file=file)
    image_path = _image_path(yaml_path, meta.image, file)
    data = _read_capped(image_path, MAX_IMAGE_BYTES, str(image_path))
    return grid_from_image(meta, data, file=str(image_path))


def decode_map_yaml(data: bytes, *, file: str = "<yaml>") -> MapYaml:
    """The fields of a map YAML file's bytes (UTF-8, at most :data:`MAX_YAML_BYTES`)."""
    if len(data) > MAX_YAML_BYTES:
        raise GridFileError(file, f"file is larger than {MAX_YAML_BYTES} bytes")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise GridFileError(file, f"not UTF-8 text: {err.reason} at byte {err.start}") from None
    return parse_map_yaml(text, file=file)


def grid_from_image(meta: MapYaml, data: bytes, *, file: str = "<image>") -> GridMap:
    """The grid of a parsed map YAML and its image file's bytes (PGM or PNG, told apart
    by their first bytes); ``file`` names the image in errors. The one decoding of a map
    file's image, for files on disk and uploads alike."""
    if len(data) > MAX_IMAGE_BYTES:
        raise GridFileError(file, f"file is larger than {MAX_IMAGE_BYTES} bytes")
    if data.startswith(_PNG_SIGNATURE):
        img = decode_png(data, file=file)
    else:
        img = decode_pgm(data, file=file)
    return GridMap(
        cells=cells_from_image(img, meta),
        resolution=meta.resolution,
        origin=meta.origin,
        mode=meta.mode,
        image=meta.image,
    )


def check_grid(grid: GridMap, *, file: str = "grid") -> GridMap:
    """``grid`` if it holds what a map file can: (H, W) int8 cells of -1..100, 1 to
    :data:`MAX_CELLS_SIDE` a side, a resolution in :data:`RESOLUTION_M`, a finite origin
    within the coordinate bounds and a mode of :data:`MODES`; else ``GridFileError``
    naming ``file`` and the field."""
    cells = np.asarray(grid.cells)
    if cells.ndim != 2:
        raise GridFileError(file, f"must be (H, W), got shape {cells.shape}", field="cells")
    if cells.dtype != np.int8:
        raise GridFileError(file, f"must be int8, got {cells.dtype}", field="cells")
    _check_size(file, int(cells.shape[1]), int(cells.shape[0]))
    lo, hi = int(cells.min()), int(cells.max())
    if lo < UNKNOWN or hi > OCCUPIED:
        raise GridFileError(
            file, f"values must be -1 (unknown) or 0..100, got {lo}..{hi}", field="cells"
        )
    try:
        bounds.check_range("resolution", grid.resolution, *RESOLUTION_M, "m")
        bounds.check_pose("origin", grid.origin)
    except bounds.BoundsError as err:
        raise GridFileError(file, err.reason, field=err.field) from None
    if grid.mode not in MODES:
        raise GridFileError(
            file, f"must be one of {', '.join(MODES)}, got {grid.mode!r:.40}", field="mode"
        )
    return grid


def is_trinary(cells: Int8Array) -> bool:
    """Whether every cell is -1, 0 or 100 (a map_saver trinary image keeps it exactly)."""
    c = np.asarray(cells)
    return bool(np.isin(c, (UNKNOWN, FREE, OCCUPIED)).all())


def encode_grid_file(
    grid: GridMap, image_name: str, *, image_format: str = "pgm", lossless: bool = False
) -> tuple[str, bytes]:
    """The map YAML (text) and the image file (bytes) of ``grid``, the YAML naming the
    image ``image_name``. As map_saver writes in trinary mode; with ``lossless``, a grid
    whose cells are not all -1, 0 and 100 is written in ``raw`` mode instead (pixel = cell
    value, 255 for unknown), which reads back cell for cell."""
    if image_format not in ("pgm", "png"):
        raise ValueError(f"image_format must be 'pgm' or 'png', got {image_format!r}")
    cells = np.asarray(grid.cells)
    if cells.ndim != 2:
        raise ValueError(f"cells must be (H, W), got shape {cells.shape}")
    _check_size(image_name, int(cells.shape[1]), int(cells.shape[0]))
    res = bounds.check_range("resolution", grid.resolution, *RESOLUTION_M, "m")
    x, y, yaw = bounds.check_pose("origin", grid.origin)
    raw = lossless and not is_trinary(cells)
    if raw:
        c = cells.astype(np.int16)
        img = np.ascontiguousarray(np.where(c < 0, 255, c).astype(np.uint8)[::-1])
    else:
        img = image_from_cells(cells)
    body = encode_pgm(img) if image_format == "pgm" else encode_png(img)
    text = (
        f"image: {image_name}\n"
        f"mode: {'raw' if raw else 'trinary'}\n"
        f"resolution: {res!r}\n"
        f"origin: [{x!r}, {y!r}, {yaw!r}]\n"
        "negate: 0\n"
        f"occupied_thresh: {SAVE_OCCUPIED_THRESH}\n"
        f"free_thresh: {SAVE_FREE_THRESH}\n"
    )
    return text, body


def _read_capped(path: Path, cap: int, file: str) -> bytes:
    with path.open("rb") as fh:
        data = fh.read(cap + 1)
    if len(data) > cap:
        raise GridFileError(file, f"file is larger than {cap} bytes")
    return data


def _image_path(yaml_path: Path, image: str, file: str) -> Path:
    """The image file, which must lie inside the YAML's directory (symbolic links resolved)."""
    if os.path.isabs(image) or image.startswith("~"):
        raise GridFileError(file, "must be a path relative to the YAML's directory", field="image")
    base = yaml_path.resolve().parent
    target = (base / image).resolve()
    if not target.is_relative_to(base):
        raise GridFileError(file, f"{image!r} leaves the YAML's directory", field="image")
    return target


def write_grid_file(path: str | Path, grid: GridMap, *, image_format: str = "pgm") -> Path:
    """Write ``grid`` as map_saver does in trinary mode: ``path`` (the YAML) and its image
    beside it, named after the YAML with the suffix ``.pgm`` or ``.png``. Each file is
    written to a temporary name and renamed. Returns the image's path."""
    if image_format not in ("pgm", "png"):
        raise ValueError(f"image_format must be 'pgm' or 'png', got {image_format!r}")
    yaml_path = Path(path)
    image_path = yaml_path.with_name(yaml_path.name.rsplit(".", 1)[0] + "." + image_format)
    text, body = encode_grid_file(grid, image_path.name, image_format=image_format)
    _write_atomic(image_path, body)
    _write_atomic(yaml_path, text.encode())
    return image_path


def _write_atomic(target: Path, data: bytes) -> None:
    tmp = target.with_name(f".{target.name}.tmp{os.getpid()}")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


# --------------------------------------------------------------------------- archives

MAX_ARCHIVE_MEMBERS = 16
"""Members of a map archive at most (a YAML, its image and a few stray files)."""

MAX_ARCHIVE_BYTES = MAX_YAML_BYTES + MAX_IMAGE_BYTES + (1 << 20)
"""A map archive at most, after gzip (a YAML, the largest image and tar's headers)."""

_GZIP_MAGIC = b"\x1f\x8b"


def read_grid_archive(data: bytes, *, file: str = "<archive>") -> GridMap:
    """The grid of a tar archive (plain or gzip-compressed) that holds one map YAML
    (``*.yaml`` or ``*.yml``) and the image it names, as ``tar c map.yaml map.pgm`` of
    map_saver's output makes it. Folders in member names are ignored (``maps/lab.yaml``
    names ``lab.pgm`` beside it). Nothing is written to disk; sizes are checked before
    anything is inflated or read (:data:`MAX_ARCHIVE_BYTES`, :data:`MAX_YAML_BYTES`,
    :data:`MAX_IMAGE_BYTES`, :data:`MAX_ARCHIVE_MEMBERS`).

    Raises:
        GridFileError: naming the archive (and the member) and what is wrong.
    """
    if data.startswith(_GZIP_MAGIC):
        inflater = zlib.decompressobj(16 + zlib.MAX_WBITS)
        try:
            plain = inflater.decompress(data, MAX_ARCHIVE_BYTES + 1)
        except zlib.error as err:
            raise GridFileError(file, f"gzip data is corrupt: {err}") from None
        if len(plain) > MAX_ARCHIVE_BYTES:
            raise GridFileError(file, f"archive inflates past {MAX_ARCHIVE_BYTES} bytes")
    else:
        plain = data
    if len(plain) > MAX_ARCHIVE_BYTES:
        raise GridFileError(file, f"archive is larger than {MAX_ARCHIVE_BYTES} bytes")
    members: dict[str, tarfile.TarInfo] = {}
    try:
        with tarfile.open(fileobj=io.BytesIO(plain), mode="r:") as tar:
            for n, info in enumerate(tar):
                if n >= MAX_ARCHIVE_MEMBERS:
                    raise GridFileError(
                        file, f"more than {MAX_ARCHIVE_MEMBERS} members (a YAML and its image)"
                    )
                if not info.isfile():
                    continue
                name = info.name.rsplit("/", 1)[-1]
                if name.startswith("._"):
                    continue  # macOS resource forks beside the real files
                if name in members:
                    raise GridFileError(file, f"holds two files named {name!r}")
                members[name] = info
            yamls = [m for m in members if m.endswith((".yaml", ".yml"))]
            if len(yamls) != 1:
                found = ", ".join(sorted(members)[:8]) or "no files"
                raise GridFileError(
                    file, f"must hold exactly one map YAML (*.yaml), found {len(yamls)} ({found})"
                )
            yaml_name = yamls[0]
            meta = decode_map_yaml(
                _member(tar, members[yaml_name], MAX_YAML_BYTES, f"{file}: {yaml_name}"),
                file=f"{file}: {yaml_name}",
            )
            image_name = meta.image.rsplit("/", 1)[-1]
            if image_name not in members:
                raise GridFileError(
                    f"{file}: {yaml_name}",
                    f"names {meta.image!r}, which the archive does not hold",
                    field="image",
                )
            where = f"{file}: {image_name}"
            image = _member(tar, members[image_name], MAX_IMAGE_BYTES, where)
    except tarfile.TarError as err:
        raise GridFileError(file, f"not a tar archive: {err}") from None
    return grid_from_image(meta, image, file=where)


def _member(tar: tarfile.TarFile, info: tarfile.TarInfo, cap: int, file: str) -> bytes:
    if info.size > cap:
        raise GridFileError(file, f"file is larger than {cap} bytes")
    fh = tar.extractfile(info)
    if fh is None:
        raise GridFileError(file, "cannot be read from the archive")
    return fh.read(cap + 1)


def grid_archive(grid: GridMap, name: str, *, image_format: str = "pgm") -> bytes:
    """A tar archive of ``grid`` as map files: ``<name>.yaml`` and ``<name>.pgm`` (or
    ``.png``), written losslessly (:func:`encode_grid_file`); ``tar xf`` gives files that
    nav2's map_server and :func:`read_grid_file` read."""
    image_name = f"{name}.{image_format}"
    text, image = encode_grid_file(grid, image_name, image_format=image_format, lossless=True)
    out = io.BytesIO()
    with tarfile.open(fileobj=out, mode="w:", format=tarfile.USTAR_FORMAT) as tar:
        for member, body in ((f"{name}.yaml", text.encode()), (image_name, image)):
            info = tarfile.TarInfo(member)
            info.size = len(body)
            info.mode = 0o644
            tar.addfile(info, io.BytesIO(body))
    return out.getvalue()
