"""The simulated Kinect-like RGB-D camera: :class:`CameraModel` and :func:`render`.

Frames. World: x right, y up, z up from the floor (the simulator's). Robot: x forward,
y left, z up, origin on the floor under the robot's centre. The camera sits at
(0, 0, ``mount_height``) in the robot frame, looking along robot +x, not tilted. Image:
pixel (u, v) = (column, row), row 0 at the top, pixel centres at integer coordinates, the
principal point at the image centre ((w - 1) / 2, (h - 1) / 2). A robot-frame point
(x, y, z) with x > 0 projects to u = cx - fx * y / x, v = cy - fy * (z - mount_height) / x,
and its depth is x (the distance along the optical axis, as a Kinect reports).

Rendering is ray casting, vectorised in numpy. Every image column is one vertical plane
of rays: it is intersected with every vertical face (walls and object sides) once; the
hits, nearest first, are "layers" each covering the rows below its top edge (a face
reaches the floor, so it hides everything below its top); the floor and the ceiling are
planes whose depth depends on the row only. Textures are looked up by the hit's (u, v)
on the face (nearest texel of a mip level chosen by the pixel's footprint, per column
for faces and per row for the floor and ceiling), so distant textures are not aliased.
"""

from __future__ import annotations

import functools
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from clients.camera.scene import Scene
from server.protocol.types import FloatArray

F32 = NDArray[np.float32]

DEPTH_SIGMA_A = 0.0012
DEPTH_SIGMA_B = 0.0019
DEPTH_SIGMA_Z0 = 0.4
"""Kinect depth noise (Khoshelham & Elberink 2012): sigma_z = A + B * (z - Z0)², metres."""

MAX_MIP_LEVELS = 7


def depth_sigma(z: FloatArray | F32 | float) -> FloatArray:
    """Standard deviation (m) of the depth reading at true depth ``z`` (m), any shape."""
    z = np.asarray(z, dtype=np.float64)
    return np.asarray(DEPTH_SIGMA_A + DEPTH_SIGMA_B * (z - DEPTH_SIGMA_Z0) ** 2)


@dataclass(frozen=True, kw_only=True)
class CameraModel:
    """A pinhole RGB-D camera on the robot (see the module docstring for the frames).

    ``hfov_deg`` is the full horizontal field of view (90 = the paper's +-45 deg); fx = fy.
    Depth is reported within [``min_range``, ``max_range``] (true depth along the axis),
    0 elsewhere. ``rgb_noise_sigma``: sensor noise on each 8-bit channel, in grey levels;
    ``depth_noise``: whether :func:`depth_sigma` noise is added.
    """

    width: int = 640
    height: int = 480
    hfov_deg: float = 90.0
    mount_height: float = 0.5
    min_range: float = 0.3
    max_range: float = 6.0
    rgb_noise_sigma: float = 2.0
    depth_noise: bool = True

    def __post_init__(self) -> None:
        if self.width < 8 or self.height < 8:
            raise ValueError(f"image too small: {self.width} x {self.height}")
        if not 1.0 <= self.hfov_deg < 179.0:
            raise ValueError(f"hfov_deg must be in [1, 179): {self.hfov_deg}")
        if not 0.0 < self.min_range < self.max_range:
            raise ValueError(f"need 0 < min_range < max_range: {self.min_range}, {self.max_range}")
        if self.mount_height <= 0.0:
            raise ValueError(f"mount_height must be > 0: {self.mount_height}")
        if self.rgb_noise_sigma < 0.0:
            raise ValueError(f"rgb_noise_sigma must be >= 0: {self.rgb_noise_sigma}")

    @property
    def fx(self) -> float:
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return 0.5 * (self.width - 1)

    @property
    def cy(self) -> float:
        return 0.5 * (self.height - 1)

    def backproject(self, pixels: FloatArray | F32, depth: FloatArray | F32) -> FloatArray:
        """Robot-frame points (N, 3) of pixels (N, 2) = (u, v) at depths (N,) metres."""
        px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth, dtype=np.float64).reshape(-1)
        return np.column_stack(
            [
                z,
                -(px[:, 0] - self.cx) * z / self.fx,
                self.mount_height - (px[:, 1] - self.cy) * z / self.fy,
            ]
        )

    def project(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Pixels (N, 2) and depths (N,) of robot-frame points (N, 3) (depth <= 0: behind)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        x = p[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.cx - self.fx * p[:, 1] / x
            v = self.cy - self.fy * (p[:, 2] - self.mount_height) / x
        return np.column_stack([u, v]), x


@dataclass(frozen=True, kw_only=True)
class Lighting:
    """Regional lighting: each dark region (xmin, ymin, xmax, ymax, gain) scales the
    brightness of every surface point whose world (x, y) lies inside it by ``gain``
    (regions multiply where they overlap); elsewhere the gain is ``ambient``."""

    dark_regions: tuple[tuple[float, float, float, float, float], ...] = ()
    ambient: float = 1.0

    def __post_init__(self) -> None:
        for region in self.dark_regions:
            if len(region) != 5:
                raise ValueError(f"a dark region is (xmin, ymin, xmax, ymax, gain): {region}")
            xmin, ymin, xmax, ymax, gain = region
            if not (xmin < xmax and ymin < ymax):
                raise ValueError(f"dark region needs xmin < xmax and ymin < ymax: {region}")
            if not 0.0 <= gain <= 1.0:
                raise ValueError(f"dark region gain must be in [0, 1]: {region}")
        if self.ambient < 0.0:
            raise ValueError(f"ambient must be >= 0: {self.ambient}")

    @classmethod
    def dark(cls, regions: Sequence[Sequence[float]], *, default_gain: float = 0.08) -> Lighting:
        """From regions of 4 numbers (gain ``default_gain``) or 5 (with their gain)."""
        full = []
        for r in regions:
            values = [float(v) for v in r]
            if len(values) == 4:
                values.append(default_gain)
            if len(values) != 5:
                raise ValueError(f"a dark region is xmin,ymin,xmax,ymax[,gain]: {list(r)}")
            full.append((values[0], values[1], values[2], values[3], values[4]))
        return cls(dark_regions=tuple(full))

    def gain(self, x: F32 | FloatArray, y: F32 | FloatArray) -> F32:
        """Brightness gain (same shape as ``x``) at world points (x, y)."""
        g = np.full(np.shape(x), self.ambient, dtype=np.float32)
        for xmin, ymin, xmax, ymax, gain in self.dark_regions:
            inside = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
            g[inside] *= np.float32(gain)
        return g


# --------------------------------------------------------------------------- textures


@dataclass(frozen=True, eq=False)
class _Atlas:
    """Every texture and its mip levels flattened into one (N, 3) uint8 array.

    Faces: ``face_offset[f, l]``, ``face_width[f, l]`` (texels per row) of level l, whose
    resolution is ``texels_per_m / 2**l``; ``face_levels[f]`` levels. Floor and ceiling:
    square power-of-two tiles, ``tile_offset[which, l]`` and ``tile_size[which, l]``
    (which = 0 floor, 1 ceiling)."""

    texels: NDArray[np.uint32]
    """One RGBA texel per uint32 (little-endian bytes R, G, B, unused)."""
    face_offset: NDArray[np.int64]
    face_width: NDArray[np.int64]
    face_levels: NDArray[np.int64]
    tile_offset: NDArray[np.int64]
    tile_size: NDArray[np.int64]
    tile_levels: int
    p0: FloatArray
    edge: FloatArray
    normal: FloatArray
    length: FloatArray
    z1: FloatArray
    full_height: NDArray[np.bool_]


def _mips(img: NDArray[np.uint8], max_levels: int) -> list[NDArray[np.uint8]]:
    levels = [img]
    while len(levels) < max_levels and min(levels[-1].shape[:2]) >= 8:
        prev = levels[-1]
        h, w = (prev.shape[0] + 1) // 2, (prev.shape[1] + 1) // 2
        levels.append(np.asarray(cv2.resize(prev, (w, h), interpolation=cv2.INTER_AREA)))
    return levels


def _build_atlas(scene: Scene) -> _Atlas:
    chunks: list[NDArray[np.uint8]] = []
    total = 0
    n = len(scene.faces)
    face_offset = np.zeros((n, MAX_MIP_LEVELS), np.int64)
    face_width = np.ones((n, MAX_MIP_LEVELS), np.int64)
    face_levels = np.zeros(n, np.int64)
    for f, face in enumerate(scene.faces):
        levels = _mips(face.texture, MAX_MIP_LEVELS)
        face_levels[f] = len(levels)
        for lv, img in enumerate(levels):
            face_offset[f, lv] = total
            face_width[f, lv] = img.shape[1]
            chunks.append(img.reshape(-1, 3))
            total += img.shape[0] * img.shape[1]
    tile_offset = np.zeros((2, MAX_MIP_LEVELS), np.int64)
    tile_size = np.ones((2, MAX_MIP_LEVELS), np.int64)
    n_tile_levels = MAX_MIP_LEVELS
    for which, tile in enumerate((scene.floor, scene.ceiling)):
        size = tile.shape[0]
        if tile.shape[0] != tile.shape[1] or size & (size - 1):
            raise ValueError(f"floor/ceiling tiles must be square powers of two: {tile.shape}")
        levels = _mips(tile, MAX_MIP_LEVELS)
        n_tile_levels = min(n_tile_levels, len(levels))
        for lv, img in enumerate(levels):
            tile_offset[which, lv] = total
            tile_size[which, lv] = img.shape[0]
            chunks.append(img.reshape(-1, 3))
            total += img.shape[0] * img.shape[1]
    rects = [face.rect for face in scene.faces]
    if total >= 2**31:
        raise ValueError(f"scene textures too large: {total} texels")
    rgba = np.zeros((total, 4), np.uint8)
    rgba[:, :3] = np.concatenate(chunks)
    return _Atlas(
        texels=rgba.view(np.uint32).reshape(-1),
        face_offset=face_offset,
        face_width=face_width,
        face_levels=face_levels,
        tile_offset=tile_offset,
        tile_size=tile_size,
        tile_levels=n_tile_levels,
        p0=np.array([r.p0 for r in rects], dtype=np.float64).reshape(-1, 2),
        edge=np.array([np.subtract(r.p1, r.p0) for r in rects], dtype=np.float64).reshape(-1, 2),
        normal=np.array([r.normal[:2] for r in rects], dtype=np.float64).reshape(-1, 2),
        length=np.array([r.length for r in rects], dtype=np.float64),
        z1=np.array([r.z1 for r in rects], dtype=np.float64),
        full_height=np.array([r.z1 >= scene.height - 1e-9 for r in rects], dtype=bool),
    )


_ATLASES: weakref.WeakKeyDictionary[Scene, _Atlas] = weakref.WeakKeyDictionary()


def _atlas(scene: Scene) -> _Atlas:
    atlas = _ATLASES.get(scene)
    if atlas is None:
        atlas = _ATLASES[scene] = _build_atlas(scene)
    return atlas


@functools.cache
def _normal_quantiles(bits: int) -> F32:
    """Standard-normal quantiles at (i + 0.5) / 2**bits, i = 0 .. 2**bits - 1.

    Indexing this table with uniform random integers draws a normal variate quantised to
    2**bits equiprobable values (tails cut at +-2.7 sigma for 8 bits, +-4.3 for 16): a
    fraction of the cost of ``standard_normal`` per sample."""
    x = np.linspace(-7.0, 7.0, 140_001)
    cdf = 0.5 * (1.0 + np.array([math.erf(v / math.sqrt(2.0)) for v in x]))
    p = (np.arange(2**bits) + 0.5) / 2**bits
    return np.asarray(np.interp(p, cdf, x), dtype=np.float32)


@functools.cache
def _rgb_noise_tables(sigma: float) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """Lookup tables (256,) uint8 of the positive and negative parts of
    round(sigma * N(0, 1)) (8-bit quantiles): adding one and subtracting the other with
    saturation adds integer Gaussian noise to an 8-bit image."""
    noise = np.rint(sigma * _normal_quantiles(8)).astype(np.int64)
    pos = np.clip(noise, 0, 255).astype(np.uint8)
    neg = np.clip(-noise, 0, 255).astype(np.uint8)
    return pos, neg


def _add_rgb_noise(rgb: NDArray[np.uint8], sigma: float, rng: np.random.Generator) -> None:
    """Add N(0, sigma²) grey levels to every channel of ``rgb`` in place, rounded and
    saturated (the image is 8-bit, so the sum of an integer image and rounded noise is
    exactly the rounded noisy image)."""
    pos, neg = _rgb_noise_tables(float(sigma))
    draw = rng.integers(0, 256, size=rgb.shape, dtype=np.uint8)
    cv2.add(rgb, cv2.LUT(draw, pos), dst=rgb)
    cv2.subtract(rgb, cv2.LUT(draw, neg), dst=rgb)


def _depth_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> F32:
    """Standard-normal variates (16-bit quantiles), float32."""
    draw = rng.integers(0, 2**16, size=shape, dtype=np.uint16)
    return np.asarray(np.take(_normal_quantiles(16), draw), dtype=np.float32)


# --------------------------------------------------------------------------- rendering


@dataclass(frozen=True, kw_only=True)
class _Views:
    """Per-column ray directions of a camera (cached by camera)."""

    a: FloatArray = field(repr=False)
    """Column slopes -(u - cx) / fx, shape (W,): a ray of column u is (1, a[u]) robot frame."""
    vrel: F32 = field(repr=False)
    """(v - cy), shape (H, 1)."""


@functools.cache
def _views(camera: CameraModel) -> _Views:
    u = np.arange(camera.width, dtype=np.float64)
    v = np.arange(camera.height, dtype=np.float32)
    return _Views(
        a=-(u - camera.cx) / camera.fx,
        vrel=(v - np.float32(camera.cy))[:, None],
    )


DEFAULT_CAMERA = CameraModel()


def render(
    scene: Scene,
    pose_xytheta: Sequence[float] | FloatArray,
    rng: np.random.Generator,
    lighting: Lighting | None = None,
    *,
    camera: CameraModel = DEFAULT_CAMERA,
) -> tuple[NDArray[np.uint8], F32]:
    """Render the camera of a robot at world pose (x, y, theta).

    Returns ``rgb``, (H, W, 3) uint8, with ``camera.rgb_noise_sigma`` Gaussian sensor noise
    and 8-bit quantisation; and ``depth``, (H, W) float32 metres along the optical axis
    with Kinect noise (:func:`depth_sigma`), 0 where the true depth is outside
    [min_range, max_range]. All noise is drawn from ``rng``.
    """
    atlas = _atlas(scene)
    views = _views(camera)
    x, y, theta = (float(v) for v in pose_xytheta)
    w_img, h_img = camera.width, camera.height
    h_cam = camera.mount_height
    fy = camera.fy
    cols = np.arange(w_img)

    # --- per column: ray (forward component 1, so a hit's parameter is its depth) ---
    c, s = math.cos(theta), math.sin(theta)
    dx = c - views.a * s
    dy = s + views.a * c
    ex, ey = atlas.edge[:, 0:1], atlas.edge[:, 1:2]
    wx, wy = atlas.p0[:, 0:1] - x, atlas.p0[:, 1:2] - y
    denom = dx[None, :] * ey - dy[None, :] * ex
    with np.errstate(divide="ignore", invalid="ignore"):
        hit_s = (wx * ey - wy * ex) / denom
        hit_t = (wx * dy[None, :] - wy * dx[None, :]) / denom
    front = (dx[None, :] * atlas.normal[:, 0:1] + dy[None, :] * atlas.normal[:, 1:2]) < 0
    valid = front & (hit_s > 1e-6) & (hit_t >= 0.0) & (hit_t <= 1.0)
    depth_hits = np.where(valid, hit_s, np.inf)
    order = np.argsort(depth_hits, axis=0)
    sorted_s = np.take_along_axis(depth_hits, order, axis=0)
    full = atlas.full_height[order] & np.isfinite(sorted_s)
    n_layers = int(full.argmax(axis=0).max()) + 1 if full.any() else len(order)
    face = order[:n_layers]
    layer_s = sorted_s[:n_layers]
    layer_t = np.take_along_axis(hit_t, face, axis=0)
    finite = np.isfinite(layer_s)
    safe_s = np.where(finite, layer_s, 1.0)

    # Each layer covers the rows at and below its top edge, unless a nearer layer does.
    vtop = np.where(finite, camera.cy - (atlas.z1[face] - h_cam) * fy / safe_s, np.inf)
    bound = np.minimum.accumulate(vtop, axis=0)
    rows_above = np.clip(np.ceil(np.minimum(bound, h_img)), 0, h_img).astype(np.int64)
    hist = np.zeros((h_img + 1, w_img), np.int8 if n_layers < 127 else np.int16)
    np.add.at(hist, (rows_above, np.broadcast_to(cols, rows_above.shape)), 1)
    layer_of_pixel = np.cumsum(hist[::-1], axis=0, dtype=hist.dtype)[:h_img][::-1]

    # Texture addressing per (layer, column), plus a sentinel layer "no face".
    ray_len = np.hypot(dx, dy)[None, :]
    fp_h = safe_s / camera.fx * ray_len
    cos_inc = np.abs(dx[None, :] * atlas.normal[face, 0] + dy[None, :] * atlas.normal[face, 1])
    cos_inc /= ray_len
    footprint = np.maximum(fp_h / np.maximum(cos_inc, 0.05), safe_s / fy) * scene.texels_per_m
    level = np.clip(np.rint(np.log2(np.maximum(footprint, 1e-9))), 0, atlas.face_levels[face] - 1)
    level = level.astype(np.int64)
    res_l = scene.texels_per_m / (2.0**level)
    width_l = atlas.face_width[face, level]
    tex_col = np.clip((layer_t * atlas.length[face] * res_l).astype(np.int64), 0, width_l - 1)
    n1 = n_layers + 1
    col_base = np.zeros((n1, w_img), np.int32)
    col_base[:n_layers] = atlas.face_offset[face, level] + tex_col
    row_w = np.zeros((n1, w_img), np.int32)
    row_w[:n_layers] = width_l
    row_a = np.zeros((n1, w_img), np.float32)
    row_a[:n_layers] = (atlas.z1[face] - h_cam) * res_l
    row_b = np.zeros((n1, w_img), np.float32)
    row_b[:n_layers] = np.where(finite, layer_s, 0.0) * res_l / fy
    layer_depth = np.full((n1, w_img), np.inf, np.float32)
    layer_depth[:n_layers] = layer_s

    flat = layer_of_pixel.astype(np.int32) * np.int32(w_img) + cols[None, :].astype(np.int32)
    face_depth = np.take(layer_depth, flat)
    tex_row = (np.take(row_a, flat) + np.take(row_b, flat) * views.vrel).astype(np.int32)
    face_index = np.take(col_base, flat) + tex_row * np.take(row_w, flat)

    # --- floor (rows below the centre) and ceiling (rows above): depth by row ---
    vrel = views.vrel[:, 0].astype(np.float64)
    plane_h = np.where(vrel > 0, h_cam, scene.height - h_cam)
    with np.errstate(divide="ignore"):
        plane_s = plane_h * fy / np.abs(vrel)
    plane_fp = np.maximum(plane_s / camera.fx, plane_s**2 / (plane_h * fy)) * (
        atlas.tile_size[0, 0] / scene.tile_m
    )
    plane_level = np.clip(np.rint(np.log2(plane_fp)), 0, atlas.tile_levels - 1).astype(np.int64)
    which = (vrel <= 0).astype(np.int64)  # 0 floor, 1 ceiling
    size = atlas.tile_size[which, plane_level]  # (H,)
    scale = (size / scene.tile_m).astype(np.float32)[:, None]
    mask = (size - 1).astype(np.int32)[:, None]
    plane_s32 = np.minimum(plane_s, 1e6).astype(np.float32)[:, None]
    px = np.float32(x) + plane_s32 * dx.astype(np.float32)[None, :]
    py = np.float32(y) + plane_s32 * dy.astype(np.float32)[None, :]
    tu = np.floor(px * scale).astype(np.int32) & mask
    tv = np.floor(py * scale).astype(np.int32) & mask
    plane_index = (
        atlas.tile_offset[which, plane_level].astype(np.int32)[:, None]
        + tv * size.astype(np.int32)[:, None]
        + tu
    )

    use_plane = plane_s32 < face_depth
    true_depth = np.where(use_plane, plane_s32, face_depth)
    index = np.where(use_plane, plane_index, face_index)
    np.clip(index, 0, len(atlas.texels) - 1, out=index)

    # --- colour: texture × lighting, 8-bit, + sensor noise ---
    rgba = np.take(atlas.texels, index).view(np.uint8).reshape(h_img, w_img, 4)
    rgb = np.asarray(cv2.cvtColor(rgba, cv2.COLOR_RGBA2RGB), dtype=np.uint8)
    if lighting is not None and (lighting.dark_regions or lighting.ambient != 1.0):
        hit_x = np.zeros((n1, w_img), np.float32)
        hit_y = np.zeros((n1, w_img), np.float32)
        hit_x[:n_layers] = x + safe_s * dx[None, :]
        hit_y[:n_layers] = y + safe_s * dy[None, :]
        wxs = np.where(use_plane, px, np.take(hit_x, flat))
        wys = np.where(use_plane, py, np.take(hit_y, flat))
        gain = lighting.gain(wxs, wys)[..., None]
        rgb = np.asarray(np.clip(rgb * gain + np.float32(0.5), 0, 255), dtype=np.uint8)
    if camera.rgb_noise_sigma > 0:
        _add_rgb_noise(rgb, camera.rgb_noise_sigma, rng)

    # --- depth: Kinect noise, 0 outside the working range ---
    in_range = (true_depth >= camera.min_range) & (true_depth <= camera.max_range)
    depth = np.where(in_range, true_depth, np.float32(0.0)).astype(np.float32)
    if camera.depth_noise:
        sigma = (
            np.float32(DEPTH_SIGMA_A)
            + np.float32(DEPTH_SIGMA_B) * (depth - np.float32(DEPTH_SIGMA_Z0)) ** 2
        )
        depth += sigma * _depth_noise(rng, depth.shape)
        depth[~in_range] = 0.0
        np.maximum(depth, 0.0, out=depth)
    return rgb, depth
