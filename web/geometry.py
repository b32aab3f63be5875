"""Pure NumPy geometry and colours of the viewer's scene (no viser, no threads).

Frames and units: world frame, metres, radians, z up (the floor is z = 0). Line segments
are ``(N, 2, 3)`` float32 arrays (start and end of each segment); colours are uint8 RGB.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import NDArray

from server.core.se2 import wrap_angle
from server.core.types import FloatArray, Room

F32 = NDArray[np.float32]
U8 = NDArray[np.uint8]
RGB = tuple[int, int, int]

ROBOT_PALETTE: tuple[RGB, ...] = (
    (66, 165, 245),  # blue
    (239, 83, 80),  # red
    (102, 187, 106),  # green
    (38, 198, 218),  # cyan
    (236, 64, 122),  # pink
    (205, 220, 57),  # lime
    (0, 150, 136),  # teal
    (255, 112, 67),  # deep orange
    (121, 134, 203),  # indigo
    (161, 136, 127),  # brown
)
"""Robot colours, in order of appearance (cycled). Amber and violet are the beacons'."""

BEACON_COLOURS: dict[str, RGB] = {"ir": (255, 193, 7), "radio": (179, 136, 255)}
"""Beacon colour by kind: IR amber, radio violet (the lit colour; unlit is dimmed)."""

HEALTH_COLOURS: dict[str, RGB] = {
    "tracking": (102, 187, 106),
    "uncertain": (255, 193, 7),
    "ambiguous": (255, 145, 0),
    "lost": (239, 83, 80),
}
HEALTH_MARKS: dict[str, str] = {
    "tracking": "🟢",
    "uncertain": "🟡",
    "ambiguous": "🟠",
    "lost": "🔴",
}

POSITION_95_SIGMA = math.sqrt(-2.0 * math.log(0.05))
"""The Mahalanobis radius of a 2-D Gaussian's 95 % region (≈ 2.448): the squared radius
r² of a 2-D Gaussian is χ² with 2 degrees of freedom, P(r² ≤ k) = 1 − exp(−k/2), so
k = −2 ln 0.05 ≈ 5.991."""

HEADING_HEIGHT_M = 2.0
"""Fig. 8 mode: a heading of -π is drawn at z = 0, +π at this height."""


def robot_colour(index: int) -> RGB:
    return ROBOT_PALETTE[index % len(ROBOT_PALETTE)]


def dim(colour: RGB, factor: float) -> RGB:
    """``colour`` scaled towards black by ``factor`` (0 black, 1 unchanged)."""
    r, g, b = (round(c * factor) for c in colour)
    return (r, g, b)


def lighten(colour: RGB, amount: float) -> RGB:
    """``colour`` mixed with white by ``amount`` (0 unchanged, 1 white)."""
    r, g, b = (round(c + (255 - c) * amount) for c in colour)
    return (r, g, b)


def dim_array(colours: U8, factor: float) -> U8:
    """(N, 3) uint8 colours scaled towards black by ``factor``."""
    scaled = np.asarray(colours, dtype=np.float64) * factor
    return np.clip(np.round(scaled), 0, 255).astype(np.uint8)


def yaw_wxyz(theta: float) -> tuple[float, float, float, float]:
    """The quaternion (w, x, y, z) of a rotation by ``theta`` about +z."""
    return (math.cos(theta / 2.0), 0.0, 0.0, math.sin(theta / 2.0))


def polyline_segments(xy: FloatArray, z: float) -> F32:
    """Segments joining consecutive points of an (N, 2) polyline at height z: (N-1, 2, 3)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    out = np.empty((max(n - 1, 0), 2, 3), dtype=np.float32)
    if n >= 2:
        out[:, 0, :2] = pts[:-1]
        out[:, 1, :2] = pts[1:]
        out[:, :, 2] = z
    return out


def closed_segments(xy: FloatArray, z: float) -> F32:
    """Segments of a closed polygon (the last point joins the first): (N, 2, 3)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    return polyline_segments(np.vstack([pts, pts[:1]]), z)


def circle_xy(center: tuple[float, float], radius: float, n: int = 64) -> FloatArray:
    """(n, 2) points on a circle."""
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return np.column_stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)])


def room_xy(room: Room) -> FloatArray:
    xmin, ymin, xmax, ymax = room
    return np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]], dtype=np.float64)


def ellipse_xy(mean: FloatArray, cov: FloatArray, n_sigma: float = 2.0, n: int = 48) -> FloatArray:
    """(n, 2) points of the ``n_sigma`` ellipse of the xy block of a 3×3 (or 2×2) covariance."""
    c = np.asarray(cov, dtype=np.float64)[:2, :2]
    c = 0.5 * (c + c.T)
    values, vectors = np.linalg.eigh(c)
    axes = n_sigma * np.sqrt(np.clip(values, 0.0, None))
    a = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    unit = np.vstack([np.cos(a), np.sin(a)])  # (2, n)
    pts = (vectors * axes) @ unit
    return np.asarray(mean, dtype=np.float64)[:2, None].T + pts.T


def mode_ellipse_segments(mean: FloatArray, cov: FloatArray, z: float, n: int = 48) -> F32:
    """The 95 % position ellipse of one mode as closed segments at height z: (n, 2, 3)
    float32, world frame.

    Args:
        mean: (3,) or (2,) the mode's mean (x, y[, θ]); m.
        cov: (3, 3) or (2, 2) its covariance; only the x–y block is drawn (m²).
        z: The height of the drawing (m).
        n: Segments of the ellipse.
    """
    return closed_segments(ellipse_xy(mean, cov, POSITION_95_SIGMA, n), z)


def mode_colour(colour: RGB, weight: float) -> RGB:
    """A mode's ellipse colour: the robot's, lightened, and dimmed towards the dark
    background as the mode's weight falls (line segments have no opacity): weight 1 is
    the full colour, weight 0 a third of it."""
    w = min(max(float(weight), 0.0), 1.0)
    return dim(lighten(colour, 0.3), 1.0 / 3.0 + (2.0 / 3.0) * w)


def weight_text(weight: float) -> str:
    """A mode's weight as a label, e.g. ``"50 %"`` (below 1 %: ``"<1 %"``)."""
    pct = round(100.0 * float(weight))
    return "<1 %" if pct < 1 else f"{pct} %"


def ellipses_segments(
    xy: FloatArray, cov: FloatArray, z: float, n_sigma: float = 2.0, n: int = 24
) -> F32:
    """The ``n_sigma`` ellipses of L 2-D Gaussians (means (L, 2), covariances (L, 2, 2))
    as one array of segments, ``n`` per ellipse: (L·n, 2, 3). Vectorized (one batched
    eigen-decomposition)."""
    mean = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    c = np.asarray(cov, dtype=np.float64).reshape(-1, 2, 2)
    count = mean.shape[0]
    out = np.empty((count * n, 2, 3), dtype=np.float32)
    if count == 0:
        return out
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    values, vectors = np.linalg.eigh(c)  # (L, 2), (L, 2, 2)
    axes = n_sigma * np.sqrt(np.clip(values, 0.0, None))
    a = np.linspace(0.0, 2.0 * np.pi, n + 1)
    unit = np.stack([np.cos(a), np.sin(a)])  # (2, n+1)
    pts = np.einsum("lij,lj,jk->lki", vectors, axes, unit) + mean[:, None, :]  # (L, n+1, 2)
    seg = out.reshape(count, n, 2, 3)
    seg[:, :, 0, :2] = pts[:, :-1]
    seg[:, :, 1, :2] = pts[:, 1:]
    seg[:, :, :, 2] = z
    return out


def disc_mesh(
    center: tuple[float, float], radius: float, z: float, n: int = 48
) -> tuple[F32, NDArray[np.uint32]]:
    """A flat disc as a triangle fan: vertices (n+1, 3), faces (n, 3)."""
    ring = circle_xy(center, radius, n)
    vertices = np.empty((n + 1, 3), dtype=np.float32)
    vertices[0] = (center[0], center[1], z)
    vertices[1:, :2] = ring
    vertices[1:, 2] = z
    k = np.arange(n, dtype=np.uint32)
    faces = np.column_stack([np.zeros(n, dtype=np.uint32), 1 + k, 1 + (k + 1) % n])
    return vertices, faces.astype(np.uint32)


def arrow_mesh(
    length: float = 0.5, width: float = 0.36, height: float = 0.1
) -> tuple[F32, NDArray[np.uint32]]:
    """A flat arrowhead pointing along +x, centred on the origin, ``height`` thick."""
    tip, back, notch = 0.6 * length, -0.4 * length, -0.15 * length
    outline = np.array(
        [[tip, 0.0], [back, width / 2.0], [notch, 0.0], [back, -width / 2.0]], dtype=np.float64
    )
    bottom = np.column_stack([outline, np.zeros(4)])
    top = np.column_stack([outline, np.full(4, height)])
    vertices = np.vstack([bottom, top]).astype(np.float32)
    faces = [(4, 5, 6), (4, 6, 7), (0, 2, 1), (0, 3, 2)]  # top, bottom
    for i in range(4):
        j = (i + 1) % 4
        faces += [(i, j, 4 + j), (i, 4 + j, 4 + i)]
    return vertices, np.asarray(faces, dtype=np.uint32)


def arrow_outline(length: float = 0.5, width: float = 0.36) -> FloatArray:
    """The arrowhead's outline (4, 2) pointing along +x (for the true pose)."""
    tip, back, notch = 0.6 * length, -0.4 * length, -0.15 * length
    return np.array(
        [[tip, 0.0], [back, width / 2.0], [notch, 0.0], [back, -width / 2.0]], dtype=np.float64
    )


def particle_points(particles: FloatArray, z: float, heading_height: bool) -> F32:
    """(M, 3) float32 points of (M, 3) poses: at height z, or heading as height (Fig. 8)."""
    p = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    out = np.empty((p.shape[0], 3), dtype=np.float32)
    out[:, :2] = p[:, :2]
    if heading_height:
        out[:, 2] = (wrap_angle(p[:, 2]) + np.pi) * (HEADING_HEIGHT_M / (2.0 * np.pi))
    else:
        out[:, 2] = z
    return out


def heading_segments(particles: FloatArray, z: float, length: float, max_count: int) -> F32:
    """Short heading arrows (as segments) of an evenly spaced subsample of the poses."""
    p = np.asarray(particles, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] > max_count:
        p = p[np.linspace(0, p.shape[0] - 1, max_count).astype(np.int64)]
    out = np.empty((p.shape[0], 2, 3), dtype=np.float32)
    out[:, 0, :2] = p[:, :2]
    out[:, 1, 0] = p[:, 0] + length * np.cos(p[:, 2])
    out[:, 1, 1] = p[:, 1] + length * np.sin(p[:, 2])
    out[:, :, 2] = z
    return out


def density_colours(xy: FloatArray, colour: RGB, cell: float = 0.25) -> U8:
    """Per-point colours: ``colour`` shaded by the local density of the points (counts in
    ``cell``-sized bins): sparse points dark, the densest ones lightened. O(N)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    n = pts.shape[0]
    if n == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    inv = 1.0 / cell
    ix = ((pts[:, 0] - pts[:, 0].min()) * inv).astype(np.int64)  # ≥ 0: truncation is floor
    iy = ((pts[:, 1] - pts[:, 1].min()) * inv).astype(np.int64)
    np.minimum(ix, 255, out=ix)  # a far outlier must not blow up the bin count
    np.minimum(iy, 255, out=iy)
    flat = ix * (int(iy.max()) + 1) + iy
    per_point = np.bincount(flat)[flat]
    level = np.sqrt(per_point * (1.0 / per_point.max()))
    return shade_ramp(colour)[(level * 255.0).astype(np.int64)]


@functools.lru_cache(maxsize=64)
def shade_ramp(colour: RGB) -> U8:
    """(256, 3) colours from ``colour`` darkened (0) to ``colour`` lightened (255)."""
    base = np.asarray(colour, dtype=np.float64)[None, :]
    s = np.linspace(0.0, 1.0, 256)[:, None]
    dark = base * 0.45
    bright = base + (255.0 - base) * 0.35
    return np.clip(dark + (bright - dark) * s, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- grids, scans

GRID_OCCUPIED_AT = 65
"""A cell value at or above this is drawn occupied (map_saver's trinary class)."""


def occupied_cell_points(
    cells: NDArray[np.int8],
    resolution: float,
    origin: tuple[float, float, float],
    *,
    z: float = 0.0,
    max_points: int = 200_000,
) -> tuple[F32, float]:
    """The centres of the occupied cells of a grid, in the world frame, for a point cloud.

    Args:
        cells: (H, W) int8, row 0 the bottom (y-min) of the map, as
            :class:`server.protocol.gridfile.GridMap` holds them; ``>= 65`` is occupied.
        resolution: metres per cell.
        origin: ``(x, y, yaw)`` of the lower-left corner of cell (0, 0) in the world frame.
        z: the points' height (m).
        max_points: at most this many points: past it, blocks of k × k cells (k the
            smallest that fits) are drawn as one point where any of their cells is
            occupied.

    Returns:
        ``(points, cell)``: (N, 3) float32 world positions and the drawn cell's side (m).
    """
    occ = np.asarray(cells) >= GRID_OCCUPIED_AT
    k = 1
    while int(occ.sum()) > max_points and k < max(occ.shape):
        k *= 2
        h, w = occ.shape
        ph, pw = -h % 2, -w % 2
        padded = np.pad(occ, ((0, ph), (0, pw)))
        occ = np.asarray(
            padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2).any(axis=(1, 3))
        )
    rows, cols = np.nonzero(occ)
    cell = float(resolution) * k
    gx = (cols.astype(np.float64) + 0.5) * cell
    gy = (rows.astype(np.float64) + 0.5) * cell
    x0, y0, yaw = (float(v) for v in origin)
    c, s = math.cos(yaw), math.sin(yaw)
    pts = np.empty((len(rows), 3), dtype=np.float32)
    pts[:, 0] = x0 + c * gx - s * gy
    pts[:, 1] = y0 + s * gx + c * gy
    pts[:, 2] = z
    return pts, cell


def grid_extent(
    shape: tuple[int, int], resolution: float, origin: tuple[float, float, float]
) -> Room:
    """The world-frame bounding box ``(xmin, ymin, xmax, ymax)`` of a grid of ``shape``
    (H, W) cells (its four corners, rotated by the origin's yaw)."""
    h, w = shape
    x0, y0, yaw = (float(v) for v in origin)
    c, s = math.cos(yaw), math.sin(yaw)
    gx = np.array([0.0, w, 0.0, w]) * resolution
    gy = np.array([0.0, 0.0, h, h]) * resolution
    xs, ys = x0 + c * gx - s * gy, y0 + s * gx + c * gy
    return (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max()))


def scan_points(
    ranges: NDArray[np.float32],
    angles: NDArray[np.float32],
    range_min: float,
    range_max: float,
    sensor_pose: tuple[float, float, float],
    robot_pose: tuple[float, float, float],
    z: float = 0.05,
) -> F32:
    """The ends of a laser scan's beams in the world frame, drawn at ``z``.

    Args:
        ranges: (B,) metres along each beam; beams without a return (above ``range_max``,
            +inf) or below ``range_min`` are left out.
        angles: (B,) beam directions in the sensor frame (rad).
        range_min, range_max: the sensor's limits (m).
        sensor_pose: ``(x, y, theta)`` of the sensor in the robot frame.
        robot_pose: ``(x, y, theta)`` of the robot in the world frame (the estimate).
        z: the points' height (m).

    Returns:
        (N, 3) float32 world positions, N the beams with a return.
    """
    r = np.asarray(ranges, dtype=np.float64)
    a = np.asarray(angles, dtype=np.float64)
    ok = np.isfinite(r) & (r >= range_min) & (r <= range_max)
    r, a = r[ok], a[ok]
    sx, sy, st = (float(v) for v in sensor_pose)
    px, py, pt = (float(v) for v in robot_pose)
    bx = sx + r * np.cos(st + a)  # robot frame
    by = sy + r * np.sin(st + a)
    c, s = math.cos(pt), math.sin(pt)
    pts = np.empty((len(r), 3), dtype=np.float32)
    pts[:, 0] = px + c * bx - s * by
    pts[:, 1] = py + s * bx + c * by
    pts[:, 2] = z
    return pts
