"""Worlds with walls: floor plans as line segments, generated layouts, and their occupancy grid.

A :class:`WallWorld` is a building: an ``outline`` rectangle (what lies outside it is
unknown to a map), the ``spaces`` inside it (rooms, corridors: axis-aligned rectangles a
robot, a person or a piece of furniture may stand in) and its walls, ``segments`` of shape
(S, 4), rows ``(x0, y0, x1, y1)`` in metres, world frame (x right, y up). Walls have no
thickness: a lidar beam stops where it meets the segment.

Three generated layouts, each drawn from a ``numpy.random.Generator`` (one world per seed):

- :func:`rooms_layout`: a building of 2-3 × 1-2 rooms of different sizes, a door (0.9-1.2 m)
  at a random place in every wall between two neighbouring rooms;
- :func:`corridor_layout`: a long corridor (1.8-2.6 m wide) along a row of 4-8 identical
  offices, each office's door at the same place in its wall: seen from the corridor, every
  door looks the same;
- :func:`twin_rooms_layout`: two identical rooms joined by a door in the middle of their
  shared wall, each with a pillar, the whole plan unchanged by a half turn about its
  centre: a robot in one room sees what it would see at the turned pose in the other.

Lengths are multiples of :data:`LAYOUT_STEP` (0.1 m), so that the walls run along the
centres of a grid of 0.05 or 0.1 m cells. :func:`rasterize` turns a world into the occupancy
array a map server holds (:class:`OccupancyGrid`); the simulator draws its lidar beams
against the same segments (:mod:`clients.sim.lidar`), so the two agree.

No code is shared with the estimator: this module imports numpy and ``server.protocol``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from server.protocol.types import FloatArray, Room

Rect = Room
"""(xmin, ymin, xmax, ymax), metres, world frame."""

LAYOUT_STEP = 0.1
"""Every generated length and position is a multiple of this (m)."""
DOOR_WIDTH_M = (0.9, 1.2)
"""A door's width is drawn in this range (m)."""
DOOR_JAMB_M = 0.4
"""A door keeps at least this much wall (m) between it and a corner."""

FREE, OCCUPIED, UNKNOWN = 0, 100, -1
"""The cell values of an :class:`OccupancyGrid` (nav2 map_server's trinary values)."""


@dataclass(frozen=True, eq=False)
class WallWorld:
    """A floor plan.

    ``name``: the layout ("rooms", "corridor", "twin-rooms", "box"). ``segments``: (S, 4)
    float64, rows ``(x0, y0, x1, y1)`` m, world frame, the mapped walls. ``outline``: the
    building's bounds (outside it, a map knows nothing). ``spaces``: the rooms and corridors
    (free rectangles within the outline; mapped obstacles such as pillars stand in them
    and are walls too).
    """

    name: str
    segments: FloatArray
    outline: Rect
    spaces: tuple[Rect, ...]

    def __post_init__(self) -> None:
        seg = np.asarray(self.segments, dtype=np.float64)
        if seg.ndim != 2 or seg.shape[1] != 4 or not np.isfinite(seg).all():
            raise ValueError(f"segments must be a finite (S, 4) array, got shape {seg.shape}")
        xmin, ymin, xmax, ymax = self.outline
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(f"outline needs xmin < xmax and ymin < ymax: {self.outline}")
        seg.flags.writeable = False
        object.__setattr__(self, "segments", seg)


def box_walls(rect: Rect) -> FloatArray:
    """The four walls of an axis-aligned rectangle, counter-clockwise from (xmin, ymin):
    shape (4, 4)."""
    x0, y0, x1, y1 = rect
    return np.array(
        [[x0, y0, x1, y0], [x1, y0, x1, y1], [x1, y1, x0, y1], [x0, y1, x0, y0]], dtype=np.float64
    )


def box_world(room: Rect) -> WallWorld:
    """One empty rectangular room: its four walls (the paper world's room, for instance)."""
    return WallWorld(name="box", segments=box_walls(room), outline=room, spaces=(room,))


def wall_with_doors(
    start: tuple[float, float], end: tuple[float, float], doors: list[tuple[float, float]]
) -> FloatArray:
    """A straight wall from ``start`` to ``end`` with door openings: ``doors`` are
    ``(centre, width)`` in metres along the wall from ``start``. Returns the (k, 4)
    segments of wall left between the openings (the openings in order, not overlapping)."""
    (x0, y0), (x1, y1) = start, end
    length = math.hypot(x1 - x0, y1 - y0)
    ux, uy = (x1 - x0) / length, (y1 - y0) / length
    cuts = [0.0]
    for centre, width in sorted(doors):
        lo, hi = centre - width / 2.0, centre + width / 2.0
        if not (cuts[-1] <= lo < hi <= length):
            raise ValueError(f"door at {centre} m (width {width} m) does not fit the wall")
        cuts += [lo, hi]
    cuts.append(length)
    pieces = [
        (x0 + a * ux, y0 + a * uy, x0 + b * ux, y0 + b * uy)
        for a, b in zip(cuts[::2], cuts[1::2], strict=True)
        if b - a > 1e-9
    ]
    return np.array(pieces, dtype=np.float64).reshape(-1, 4)


def _q(value: float) -> float:
    """``value`` rounded to a multiple of :data:`LAYOUT_STEP`."""
    return round(value / LAYOUT_STEP) * LAYOUT_STEP


def _uniform_q(rng: np.random.Generator, lo: float, hi: float) -> float:
    return _q(float(rng.uniform(lo, hi)))


def _door(rng: np.random.Generator, length: float) -> tuple[float, float]:
    """A door ``(centre, width)`` at a random place along a wall of ``length`` m, at least
    :data:`DOOR_JAMB_M` from either end."""
    width = _uniform_q(rng, *DOOR_WIDTH_M)
    lo, hi = DOOR_JAMB_M + width / 2.0, length - DOOR_JAMB_M - width / 2.0
    return (_uniform_q(rng, lo, hi) if hi > lo else _q(length / 2.0), width)


def rooms_layout(
    rng: np.random.Generator, *, columns: int | None = None, rows: int | None = None
) -> WallWorld:
    """A building of ``columns`` × ``rows`` rooms (drawn: 2-3 × 1-2 when None), column
    widths and row heights each drawn in 3.5-6 m, with one door at a random place in every
    wall between two neighbouring rooms (so every room can be reached). Closed outside."""
    nx = int(rng.integers(2, 4)) if columns is None else columns
    ny = int(rng.integers(1, 3)) if rows is None else rows
    if nx < 1 or ny < 1 or nx * ny < 2:
        raise ValueError(f"need at least two rooms, got {nx} x {ny}")
    xs = np.concatenate([[0.0], np.cumsum([_uniform_q(rng, 3.5, 6.0) for _ in range(nx)])])
    ys = np.concatenate([[0.0], np.cumsum([_uniform_q(rng, 3.5, 6.0) for _ in range(ny)])])
    xs, ys = np.round(xs, 6), np.round(ys, 6)
    outline = (0.0, 0.0, float(xs[-1]), float(ys[-1]))
    walls = [box_walls(outline)]
    for i in range(1, nx):  # walls between columns i-1 and i, one piece per row
        for j in range(ny):
            height = float(ys[j + 1] - ys[j])
            start, end = (float(xs[i]), float(ys[j])), (float(xs[i]), float(ys[j + 1]))
            walls.append(wall_with_doors(start, end, [_door(rng, height)]))
    for j in range(1, ny):  # walls between rows j-1 and j, one piece per column
        for i in range(nx):
            width = float(xs[i + 1] - xs[i])
            start, end = (float(xs[i]), float(ys[j])), (float(xs[i + 1]), float(ys[j]))
            walls.append(wall_with_doors(start, end, [_door(rng, width)]))
    spaces = tuple(
        (float(xs[i]), float(ys[j]), float(xs[i + 1]), float(ys[j + 1]))
        for j in range(ny)
        for i in range(nx)
    )
    return WallWorld(name="rooms", segments=np.vstack(walls), outline=outline, spaces=spaces)


def corridor_layout(rng: np.random.Generator, *, n_doors: int | None = None) -> WallWorld:
    """A corridor along a row of ``n_doors`` identical offices (drawn: 4-8 when None).

    The corridor is y in [0, w] (w drawn in 1.8-2.6 m), x in [0, n · a] (office width a
    drawn in 3-4 m); the offices stand side by side above it, y in [w, w + d] (depth d in
    3-4.5 m). Office i's door is at x = i · a + c (c and the door width drawn once, for
    all): along the corridor, every door and the wall between two doors look the same.
    """
    n = int(rng.integers(4, 9)) if n_doors is None else n_doors
    if n < 1:
        raise ValueError(f"need at least one door, got {n}")
    w = _uniform_q(rng, 1.8, 2.6)
    a = _uniform_q(rng, 3.0, 4.0)
    d = _uniform_q(rng, 3.0, 4.5)
    offset, width = _door(rng, a)
    length, top = round(n * a, 6), round(w + d, 6)
    outline = (0.0, 0.0, length, top)
    doors = [(round(i * a + offset, 6), width) for i in range(n)]
    walls = [box_walls(outline), wall_with_doors((0.0, w), (length, w), doors)]
    walls += [np.array([[round(i * a, 6), w, round(i * a, 6), top]]) for i in range(1, n)]
    offices = [(round(i * a, 6), w, round((i + 1) * a, 6), top) for i in range(n)]
    spaces = ((0.0, 0.0, length, w), *offices)
    return WallWorld(name="corridor", segments=np.vstack(walls), outline=outline, spaces=spaces)


def twin_rooms_layout(rng: np.random.Generator) -> WallWorld:
    """Two identical rooms side by side (each w × h, w drawn in 4-7 m, h in 3.6-6 m)
    joined by a door in the middle of their shared wall x = w, and a square pillar
    (0.4-0.8 m, a mapped obstacle) in each: at (px, py) in the left room and at the half
    turn of it, (2w − px, h − py), in the right one. The plan is unchanged by the half turn
    about its centre (w, h/2), and by nothing else: the door breaks each room's own
    symmetry, so two poses, one per room, explain every scan."""
    w = _uniform_q(rng, 4.0, 7.0)
    h = 2.0 * _uniform_q(rng, 1.8, 3.0)  # an even number of steps: the door centres on h/2
    width = _uniform_q(rng, *DOOR_WIDTH_M)
    side = 2.0 * _uniform_q(rng, 0.2, 0.4)  # even: its edges fall on the layout step
    margin = 1.0 + side / 2.0
    px = _uniform_q(rng, margin, w - margin)
    py = _uniform_q(rng, margin, h - margin)
    outline = (0.0, 0.0, round(2 * w, 6), h)
    half = side / 2.0
    pillar_a = (px - half, py - half, px + half, py + half)
    cx, cy = w, h / 2.0
    pillar_b = (
        2 * cx - pillar_a[2],
        2 * cy - pillar_a[3],
        2 * cx - pillar_a[0],
        2 * cy - pillar_a[1],
    )
    walls = [
        box_walls(outline),
        wall_with_doors((w, 0.0), (w, h), [(h / 2.0, width)]),
        box_walls(pillar_a),
        box_walls(pillar_b),
    ]
    spaces = ((0.0, 0.0, w, h), (w, 0.0, round(2 * w, 6), h))
    return WallWorld(name="twin-rooms", segments=np.vstack(walls), outline=outline, spaces=spaces)


LAYOUTS = ("rooms", "corridor", "twin-rooms")
"""The generated layouts, by name (:func:`draw_layout`)."""


def draw_layout(name: str, rng: np.random.Generator) -> WallWorld:
    """The generated layout ``name`` (one of :data:`LAYOUTS`) drawn from ``rng``."""
    if name == "rooms":
        return rooms_layout(rng)
    if name == "corridor":
        return corridor_layout(rng)
    if name == "twin-rooms":
        return twin_rooms_layout(rng)
    raise ValueError(f"unknown layout {name!r}; expected one of {LAYOUTS}")


# ----------------------------------------------------------------------------- geometry


def distance_to_walls(segments: FloatArray, xy: FloatArray) -> FloatArray:
    """Distance (m) from each point to the nearest segment. ``segments``: (S, 4);
    ``xy``: (N, 2) world frame. Returns (N,) (inf when there are no segments)."""
    pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if len(segments) == 0:
        return np.full(len(pts), np.inf)
    p0, e = segments[:, 0:2], segments[:, 2:4] - segments[:, 0:2]
    rel = pts[:, None, :] - p0[None, :, :]  # (N, S, 2)
    e2 = np.maximum((e * e).sum(axis=1), 1e-300)
    s = np.clip((rel * e[None]).sum(axis=2) / e2[None], 0.0, 1.0)
    gap = rel - s[..., None] * e[None]
    out: FloatArray = np.sqrt((gap * gap).sum(axis=2)).min(axis=1)
    return out


def sample_free_points(
    world: WallWorld, rng: np.random.Generator, n: int, *, clearance: float = 0.5
) -> FloatArray:
    """``n`` points uniform over the world's spaces (area-weighted) at least ``clearance``
    m from every wall; shape (n, 2). Raises ValueError if no space leaves room for one."""
    rects = np.array(
        [
            (x0 + clearance, y0 + clearance, x1 - clearance, y1 - clearance)
            for x0, y0, x1, y1 in world.spaces
        ]
    )
    area = np.clip(rects[:, 2] - rects[:, 0], 0, None) * np.clip(rects[:, 3] - rects[:, 1], 0, None)
    if not area.sum() > 0:
        raise ValueError(f"no space of {world.name!r} is wider than 2 x {clearance} m")
    out = np.empty((0, 2))
    for _ in range(1000):
        if len(out) >= n:
            break
        m = max(2 * (n - len(out)), 8)
        pick = rng.choice(len(rects), size=m, p=area / area.sum())
        r = rects[pick]
        cand = np.column_stack([rng.uniform(r[:, 0], r[:, 2]), rng.uniform(r[:, 1], r[:, 3])])
        out = np.vstack([out, cand[distance_to_walls(world.segments, cand) >= clearance]])
    if len(out) < n:
        raise ValueError(f"could not place {n} points {clearance} m clear of the walls")
    return out[:n]


# ----------------------------------------------------------------------------- the grid


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """An occupancy grid as a map server holds it.

    ``data``: (H, W) int8, row 0 at y-min (row i covers y in ``origin_y + [i, i+1) *
    resolution``, column j x in ``origin_x + [j, j+1) * resolution``), values
    :data:`FREE` (0), :data:`OCCUPIED` (100) and :data:`UNKNOWN` (-1). ``resolution``: m
    per cell. ``origin``: (x, y, theta) of the lower-left corner of cell (0, 0), world
    frame (theta is 0: the grid is axis-aligned). nav2's map_server writes an image top row
    first, so a PGM writer flips the rows.
    """

    data: NDArray[np.int8]
    resolution: float
    origin: tuple[float, float, float]

    @property
    def shape(self) -> tuple[int, int]:
        h, w = self.data.shape
        return (int(h), int(w))

    def cell_of(self, xy: FloatArray) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """``(rows, cols)`` of the cells holding points ``xy`` (N, 2), world frame (they may
        fall outside the grid: check against :attr:`shape`)."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        cols = np.floor((pts[:, 0] - self.origin[0]) / self.resolution).astype(np.int64)
        rows = np.floor((pts[:, 1] - self.origin[1]) / self.resolution).astype(np.int64)
        return rows, cols

    def cell_centres(self) -> tuple[FloatArray, FloatArray]:
        """``(x, y)`` of the cell centres: (W,) and (H,), world frame."""
        h, w = self.shape
        r = self.resolution
        return (
            self.origin[0] + (np.arange(w) + 0.5) * r,
            self.origin[1] + (np.arange(h) + 0.5) * r,
        )


def rasterize(world: WallWorld, *, resolution: float = 0.05, pad_cells: int = 2) -> OccupancyGrid:
    """The occupancy grid of ``world``: every cell a wall segment touches is occupied
    (the segment meets the closed cell square), the other cells whose centre lies within
    the outline are free, the rest unknown.

    The grid covers the outline plus ``pad_cells`` cells of unknown on every side, offset
    by half a cell so that walls on multiples of ``resolution`` run along cell centres
    (one cell thick, and the grid of a plan with a symmetry has the same symmetry). Pillars
    are hollow squares of occupied cells (the beams never see inside them).
    """
    if not (resolution > 0 and math.isfinite(resolution)):
        raise ValueError(f"resolution must be a positive number of metres, got {resolution!r}")
    if pad_cells < 0:
        raise ValueError(f"pad_cells must be >= 0, got {pad_cells}")
    xmin, ymin, xmax, ymax = world.outline
    r = resolution
    ox, oy = xmin - (pad_cells + 0.5) * r, ymin - (pad_cells + 0.5) * r
    w = math.ceil((xmax - xmin) / r - 1e-9) + 2 * pad_cells + 1
    h = math.ceil((ymax - ymin) / r - 1e-9) + 2 * pad_cells + 1
    grid = OccupancyGrid(data=np.empty((h, w), np.int8), resolution=r, origin=(ox, oy, 0.0))
    cx, cy = grid.cell_centres()
    tol = 1e-9 * max(1.0, abs(xmin), abs(xmax), abs(ymin), abs(ymax))
    inside = ((cy >= ymin - tol) & (cy <= ymax + tol))[:, None] & (
        (cx >= xmin - tol) & (cx <= xmax + tol)
    )[None, :]
    data = np.where(inside, np.int8(FREE), np.int8(UNKNOWN)).astype(np.int8)
    half = 0.5 * r + tol
    for x0, y0, x1, y1 in world.segments.tolist():
        j0 = max(math.floor((min(x0, x1) - ox) / r) - 1, 0)
        j1 = min(math.floor((max(x0, x1) - ox) / r) + 2, w)
        i0 = max(math.floor((min(y0, y1) - oy) / r) - 1, 0)
        i1 = min(math.floor((max(y0, y1) - oy) / r) + 2, h)
        if j0 >= j1 or i0 >= i1:
            continue
        bx, by = cx[None, j0:j1], cy[i0:i1, None]
        # Separating axes of a segment and a square: x, y and the segment's normal.
        nx, ny = -(y1 - y0), x1 - x0
        hit = (
            (bx + half >= min(x0, x1))
            & (bx - half <= max(x0, x1))
            & (by + half >= min(y0, y1))
            & (by - half <= max(y0, y1))
            & (np.abs(nx * (bx - x0) + ny * (by - y0)) <= half * (abs(nx) + abs(ny)))
        )
        data[i0:i1, j0:j1][hit] = OCCUPIED
    data.flags.writeable = False
    return OccupancyGrid(data=data, resolution=r, origin=(ox, oy, 0.0))


__all__ = [
    "FREE",
    "LAYOUTS",
    "LAYOUT_STEP",
    "OCCUPIED",
    "UNKNOWN",
    "OccupancyGrid",
    "Rect",
    "WallWorld",
    "box_walls",
    "box_world",
    "corridor_layout",
    "distance_to_walls",
    "draw_layout",
    "rasterize",
    "rooms_layout",
    "sample_free_points",
    "twin_rooms_layout",
    "wall_with_doors",
]
