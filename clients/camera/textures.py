"""Procedural textures for the simulated scene: every pattern is drawn from a passed Generator.

All functions return ``uint8`` RGB images of shape (h, w, 3), row 0 at the top. The
high-texture patterns (posters and furniture fronts) are :data:`PATTERNS`; the room's
paint, floor and ceiling are deliberately low in texture, so that features come from the
posters and objects (as in the paper's office, where beacons help where texture is poor).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]

_ALPHABET = np.array(list("ABCDEFGHJKLMNPQRSTUVWXYZ0123456789abdefghkmnpqrstuy#%&+=?"))
_FONTS = (
    cv2.FONT_HERSHEY_SIMPLEX,
    cv2.FONT_HERSHEY_DUPLEX,
    cv2.FONT_HERSHEY_COMPLEX,
    cv2.FONT_HERSHEY_TRIPLEX,
)


def _color(rng: np.random.Generator, lo: int = 0, hi: int = 256) -> tuple[int, int, int]:
    c = rng.integers(lo, hi, 3)
    return (int(c[0]), int(c[1]), int(c[2]))


def smooth_noise(rng: np.random.Generator, h: int, w: int, scale_px: float) -> NDArray[np.float32]:
    """Band-limited noise in about [-1, 1], shape (h, w): random values on a grid of
    ``scale_px`` texels, upsampled bicubically."""
    gh = max(2, int(np.ceil(h / scale_px)) + 1)
    gw = max(2, int(np.ceil(w / scale_px)) + 1)
    grid = rng.uniform(-1.0, 1.0, (gh, gw)).astype(np.float32)
    return np.asarray(cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC), dtype=np.float32)


def blobs(rng: np.random.Generator, h: int, w: int) -> Image:
    """Filled ellipses of random colours and sizes on a random background."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = _color(rng, 40, 230)
    n = int(rng.integers(25, 60) * (h * w) / 90**2 / 8) + 20
    size = min(h, w)
    for _ in range(n):
        center = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        axes = (int(rng.uniform(0.03, 0.16) * size) + 2, int(rng.uniform(0.03, 0.16) * size) + 2)
        angle = float(rng.uniform(0, 180))
        cv2.ellipse(img, center, axes, angle, 0, 360, _color(rng), -1, cv2.LINE_AA)
    return img


def patchwork(rng: np.random.Generator, h: int, w: int) -> Image:
    """Irregular checkers: a grid of random column widths and row heights, a random colour
    per cell (non-periodic, so every corner has a distinct neighbourhood)."""
    cell = max(6, min(h, w) // 8)

    def cuts(n: int) -> NDArray[np.int64]:
        sizes = rng.integers(cell // 2, cell * 2, n // (cell // 2) + 2)
        return np.concatenate(([0], np.cumsum(sizes)))

    rows, cols = cuts(h), cuts(w)
    img = np.empty((h, w, 3), np.uint8)
    for r0, r1 in itertools.pairwise(rows):
        if r0 >= h:
            break
        for c0, c1 in itertools.pairwise(cols):
            if c0 >= w:
                break
            img[r0:r1, c0:c1] = _color(rng)
    return img


def colored_noise(rng: np.random.Generator, h: int, w: int) -> Image:
    """Multi-scale (fractal) noise, each channel its own mix of octaves, contrast-stretched."""
    out = np.empty((h, w, 3), np.float32)
    base = float(rng.uniform(4.0, 8.0))
    for ch in range(3):
        acc = np.zeros((h, w), np.float32)
        for octave in range(4):
            acc += smooth_noise(rng, h, w, base * 2**octave) * (0.6 ** (3 - octave))
        lo, hi = np.percentile(acc, [2, 98])
        out[..., ch] = (acc - lo) / max(hi - lo, 1e-6)
    return np.asarray(np.clip(out * 255.0, 0, 255), dtype=np.uint8)


def text_lines(rng: np.random.Generator, h: int, w: int) -> Image:
    """Rows of random "words" in Hershey fonts, dark ink on a light sheet, with a title."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = _color(rng, 200, 256)
    ink = _color(rng, 0, 90)
    y = int(rng.integers(4, 10))
    title_scale = max(h, w) / 260.0
    while y < h:
        big = y < h // 5
        scale = title_scale * (rng.uniform(1.2, 1.8) if big else rng.uniform(0.45, 0.8))
        thickness = max(1, round(scale * (2.5 if big else 1.6)))
        font = int(rng.choice(_FONTS))
        (_, th), _ = cv2.getTextSize("Ag", font, scale, thickness)
        y += th + int(rng.integers(2, 6))
        x = int(rng.integers(2, 12))
        while x < w:
            word = "".join(rng.choice(_ALPHABET, int(rng.integers(2, 8))))
            cv2.putText(img, word, (x, y), font, scale, ink, thickness, cv2.LINE_AA)
            (tw, _), _ = cv2.getTextSize(word, font, scale, thickness)
            x += tw + int(rng.integers(6, 16))
        y += int(rng.integers(2, 8))
    return img


def shelf(rng: np.random.Generator, h: int, w: int) -> Image:
    """A bookshelf front: shelf boards and book spines of random widths, heights and
    colours, with a few labels."""
    img = np.empty((h, w, 3), np.uint8)
    img[:] = _color(rng, 60, 140)
    board = _color(rng, 90, 200)
    n_shelves = max(2, int(h / max(w, 1) * 2.5) + int(rng.integers(1, 3)))
    edges = np.linspace(0, h, n_shelves + 1).astype(int)
    for top, bottom in itertools.pairwise(edges):
        x = int(rng.integers(0, 8))
        while x < w:
            bw = int(rng.integers(max(3, w // 60), max(6, w // 14)))
            bh = int((bottom - top) * rng.uniform(0.55, 0.92))
            color = _color(rng)
            cv2.rectangle(img, (x, bottom - bh), (x + bw - 1, bottom - 1), color, -1)
            if bw > 8 and rng.random() < 0.5:
                cy = bottom - bh // 2
                cv2.line(img, (x + 2, cy), (x + bw - 3, cy), _color(rng), 1, cv2.LINE_AA)
            x += bw + int(rng.integers(0, 3))
        thick = max(2, (bottom - top) // 12)
        cv2.rectangle(img, (0, bottom - thick), (w - 1, bottom - 1), board, -1)
    return img


PATTERNS: dict[str, Callable[[np.random.Generator, int, int], Image]] = {
    "blobs": blobs,
    "patchwork": patchwork,
    "noise": colored_noise,
    "text": text_lines,
    "shelf": shelf,
}
"""The high-texture patterns, by name."""


def framed(img: Image, rng: np.random.Generator) -> Image:
    """``img`` with a thin frame of a random dark or light colour (a poster's border)."""
    out = img.copy()
    t = max(2, min(img.shape[:2]) // 30)
    color = _color(rng, 0, 60) if rng.random() < 0.5 else _color(rng, 200, 256)
    cv2.rectangle(out, (0, 0), (img.shape[1] - 1, img.shape[0] - 1), color, t)
    return out


def paint(rng: np.random.Generator, h: int, w: int, *, amplitude: float = 6.0) -> Image:
    """Low-texture paint: a pastel colour with faint low-frequency mottling."""
    color = rng.uniform(150, 225, 3).astype(np.float32)
    mottle = smooth_noise(rng, h, w, 60.0) * amplitude
    img = color[None, None, :] + mottle[..., None]
    return np.asarray(np.clip(img, 0, 255), dtype=np.uint8)


def floor_tile(
    rng: np.random.Generator, size: int, tiles: int, *, brightness: tuple[float, float] = (110, 160)
) -> Image:
    """A square, seamlessly periodic floor (or ceiling) texture: ``tiles`` × ``tiles``
    slightly varied tiles with faint grout lines (low texture)."""
    img = np.empty((size, size, 3), np.float32)
    img[:] = rng.uniform(*brightness, 3)
    step = size // tiles
    for i in range(tiles):
        for j in range(tiles):
            img[i * step : (i + 1) * step, j * step : (j + 1) * step] += rng.uniform(-6, 6)
    img[::step, :] -= 8.0
    img[:, ::step] -= 8.0
    return np.asarray(np.clip(img, 0, 255), dtype=np.uint8)
