"""The robot-side visual front end: SIFT keypoints and descriptors, lifted to 3-D by depth.

Frames: see :mod:`clients.camera.render`. Points are in the robot frame (x forward, y left,
z up, origin on the floor under the robot's centre); pixels are full-resolution (u, v).

Pipeline of :func:`extract`:

1. grey image; by default downscaled 2× (area average), because OpenCV's SIFT doubles its
   input before the first octave: on the half-size image the first octave runs at the
   camera's native resolution, which is what the 35 ms budget allows (see
   :data:`DEFAULT_OPTIONS` and ``beaconloc bench camera`` for the measured costs);
2. ``cv2.SIFT.create(...).detect`` (the typed name of ``cv2.SIFT_create``); keypoints
   mapped back to full-resolution pixels;
3. depth of each keypoint: the median of the valid (non-zero) depths of the 3 × 3 window
   around its pixel; keypoints without one are dropped, and so are repeated detections of
   one location (SIFT reports one per dominant orientation; the strongest is kept);
4. at most ``max_features`` kept, spread over the image: the image is cut into a grid,
   and keypoints are taken by rank within their cell (every cell's best first, then every
   cell's second best, ...), ties by response, so that strong texture in one corner does
   not take the whole budget and the same physical points are re-detected frame to frame;
5. 128-D descriptors of the kept keypoints only (``compute``), then the 3-D points.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from clients.camera.render import CameraModel
from server.protocol.types import FloatArray

F32 = NDArray[np.float32]

DESCRIPTOR_SIZE = 128


@dataclass(frozen=True, kw_only=True)
class SiftOptions:
    """How SIFT is run. ``downscale``: 1 (full image) or 2 (half size, see the module
    docstring); the others are ``cv2.SIFT_create``'s parameters; ``grid``: (columns, rows)
    of the bucketing grid."""

    downscale: int = 2
    n_octave_layers: int = 3
    contrast_threshold: float = 0.04
    edge_threshold: float = 10.0
    sigma: float = 1.6
    grid: tuple[int, int] = (8, 6)

    def __post_init__(self) -> None:
        if self.downscale not in (1, 2):
            raise ValueError(f"downscale must be 1 or 2: {self.downscale}")
        if self.n_octave_layers < 1:
            raise ValueError(f"n_octave_layers must be >= 1: {self.n_octave_layers}")
        if self.grid[0] < 1 or self.grid[1] < 1:
            raise ValueError(f"grid must be at least 1 x 1: {self.grid}")


DEFAULT_OPTIONS = SiftOptions()
"""Half-size input, 3 layers per octave, OpenCV's default thresholds (chosen by
``beaconloc bench camera --compare``: the only option within budget that keeps the
standard detector; see the README for the figures)."""


@dataclass(frozen=True, eq=False)
class Features:
    """The features of one RGB-D frame, N of them, strongest first within each grid rank.

    ``points``: (N, 3) float64, robot frame, metres. ``descriptors``: (N, 128) float32,
    OpenCV's SIFT scaling (integers 0-255). ``pixels``: (N, 2) float32 full-resolution
    (u, v). ``responses``: (N,) float32, the detector's response (contrast)."""

    points: FloatArray
    descriptors: F32
    pixels: F32
    responses: F32

    def __len__(self) -> int:
        return len(self.points)

    @property
    def range(self) -> FloatArray:
        """Horizontal distance (N,) from the robot's centre, metres."""
        return np.asarray(np.hypot(self.points[:, 0], self.points[:, 1]), dtype=np.float64)

    @property
    def bearing(self) -> FloatArray:
        """Bearing (N,), radians, counter-clockwise from the robot's heading."""
        return np.asarray(np.arctan2(self.points[:, 1], self.points[:, 0]), dtype=np.float64)

    @property
    def elevation(self) -> FloatArray:
        """Elevation (N,), radians, of each point above the robot-frame origin's horizontal
        plane (the floor): atan2(z, range)."""
        return np.asarray(np.arctan2(self.points[:, 2], self.range), dtype=np.float64)

    def range_bearing(self) -> FloatArray:
        """(N, 2) of (range, bearing), the layout of the landmark sensor's readings."""
        return np.column_stack([self.range, self.bearing])

    def descriptors_uint8(self) -> NDArray[np.uint8]:
        """(N, 128) uint8: the descriptors rounded and clipped (lossless for OpenCV's)."""
        return np.asarray(np.clip(np.rint(self.descriptors), 0, 255), dtype=np.uint8)

    @classmethod
    def empty(cls) -> Features:
        return cls(
            points=np.zeros((0, 3)),
            descriptors=np.zeros((0, DESCRIPTOR_SIZE), np.float32),
            pixels=np.zeros((0, 2), np.float32),
            responses=np.zeros(0, np.float32),
        )


_LOCAL = threading.local()


def _sift(options: SiftOptions) -> cv2.SIFT:
    """One detector per thread and options (OpenCV objects are not shared across threads)."""
    cache: dict[SiftOptions, cv2.SIFT] = getattr(_LOCAL, "sift", None) or {}
    _LOCAL.sift = cache
    if options not in cache:
        cache[options] = cv2.SIFT.create(  # = cv2.SIFT_create
            nfeatures=0,
            nOctaveLayers=options.n_octave_layers,
            contrastThreshold=options.contrast_threshold,
            edgeThreshold=options.edge_threshold,
            sigma=options.sigma,
        )
    return cache[options]


def window_depth(depth: F32, pixels: F32 | FloatArray) -> F32:
    """Median of the valid (> 0) depths in the 3 × 3 window around each pixel (N, 2) =
    (u, v); 0 where the window holds none. Shape (N,)."""
    h, w = depth.shape
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    u = np.clip(np.rint(px[:, 0]).astype(np.int64), 1, w - 2)
    v = np.clip(np.rint(px[:, 1]).astype(np.int64), 1, h - 2)
    offsets = np.array([-1, 0, 1])
    rows = (v[:, None, None] + offsets[None, :, None]).repeat(3, axis=2).reshape(len(u), 9)
    cols = (u[:, None, None] + offsets[None, None, :]).repeat(3, axis=1).reshape(len(u), 9)
    window = depth[rows, cols].astype(np.float32)
    window[window <= 0] = np.nan
    out = np.zeros(len(u), np.float32)
    ok = np.isfinite(window).any(axis=1)
    if ok.any():
        out[ok] = np.nanmedian(window[ok], axis=1)
    return out


def _bucket_order(
    pixels: F32, responses: F32, size: tuple[int, int], grid: tuple[int, int]
) -> NDArray[np.int64]:
    """Indices of keypoints ordered by (rank in their grid cell, -response)."""
    w, h = size
    gx, gy = grid
    cx = np.clip((pixels[:, 0] * gx / w).astype(np.int64), 0, gx - 1)
    cy = np.clip((pixels[:, 1] * gy / h).astype(np.int64), 0, gy - 1)
    cell = cy * gx + cx
    by_cell = np.lexsort((-responses, cell))  # by cell, strongest first within
    sorted_cell = cell[by_cell]
    first = np.searchsorted(sorted_cell, sorted_cell, side="left")
    rank = np.empty(len(cell), np.int64)
    rank[by_cell] = np.arange(len(cell)) - first
    return np.lexsort((-responses, rank))


def extract(
    rgb: NDArray[np.uint8],
    depth: F32,
    camera: CameraModel,
    *,
    max_features: int = 150,
    options: SiftOptions = DEFAULT_OPTIONS,
) -> Features:
    """SIFT features of one aligned RGB-D frame, with 3-D points in the robot frame.

    ``rgb``: (H, W, 3) uint8; ``depth``: (H, W) float32 metres, 0 = no reading; both of
    ``camera``'s size. At most ``max_features`` (>= 0) are returned (see the module
    docstring for the order). A frame without texture or without depth gives no features.
    """
    if rgb.shape != (camera.height, camera.width, 3) or rgb.dtype != np.uint8:
        raise ValueError(
            f"rgb must be ({camera.height}, {camera.width}, 3) uint8, got {rgb.shape} {rgb.dtype}"
        )
    if depth.shape != (camera.height, camera.width):
        raise ValueError(f"depth must be ({camera.height}, {camera.width}), got {depth.shape}")
    if max_features < 0:
        raise ValueError(f"max_features must be >= 0: {max_features}")
    if max_features == 0:
        return Features.empty()
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    scale = options.downscale
    if scale == 2:
        image = cv2.resize(
            gray, (camera.width // 2, camera.height // 2), interpolation=cv2.INTER_AREA
        )
    else:
        image = gray
    sift = _sift(options)
    keypoints = sift.detect(image, None)
    if not keypoints:
        return Features.empty()
    pts = np.array([kp.pt for kp in keypoints], dtype=np.float32)
    responses = np.array([kp.response for kp in keypoints], dtype=np.float32)
    pixels = pts * np.float32(scale) + np.float32(0.5 * (scale - 1))

    z = window_depth(depth, pixels)
    keep = np.flatnonzero(z > 0)
    if len(keep) == 0:
        return Features.empty()
    # One keypoint per location (SIFT repeats a location once per dominant orientation).
    strongest = keep[np.argsort(-responses[keep], kind="stable")]
    key = np.rint(pixels[strongest] * 2.0).astype(np.int64)
    _, first = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_index=True)
    keep = strongest[np.sort(first)]
    order = keep[
        _bucket_order(pixels[keep], responses[keep], (camera.width, camera.height), options.grid)
    ][:max_features]

    described, descriptors = sift.compute(image, [keypoints[i] for i in order])
    if descriptors is None or len(described) == 0:
        return Features.empty()
    if len(described) != len(order):  # not seen with SIFT, but compute() may drop keypoints
        index = {(keypoints[i].pt, keypoints[i].size, keypoints[i].angle): i for i in order}
        order = np.array([index[(kp.pt, kp.size, kp.angle)] for kp in described], dtype=np.int64)
    points = camera.backproject(pixels[order], z[order])
    return Features(
        points=points,
        descriptors=np.asarray(descriptors, dtype=np.float32).reshape(-1, DESCRIPTOR_SIZE),
        pixels=np.ascontiguousarray(pixels[order]),
        responses=np.ascontiguousarray(responses[order]),
    )
