"""A procedural textured indoor scene matching the simulator's room (see ``clients.sim``).

Frames: world x right, y up (the simulator's), z up from the floor, metres.

The scene is the room box (four walls of ``height``, floor, ceiling), posters painted on
the walls, and interior objects (cabinets, shelves, pillars) standing on the floor. Every
rendered surface is a :class:`Face`: a vertical rectangle over the floor segment
``p0 -> p1`` and heights ``[z0, z1]``, seen from its front side (the side of
:attr:`Rect.normal`), with a texture whose column 0 is at ``p0`` and row 0 at ``z1``.
Horizontal surfaces are the floor (z = 0) and the ceiling (z = ``height``), textured by
periodic tiles. Objects reach the floor and are taller than the camera, so their tops are
never seen.

Everything is generated from one seed (no downloaded assets). Objects keep
``path_clearance`` metres clear of the driven path, and :func:`make_scene` adds objects
ahead of the robot wherever, along the path, fewer than ``min_visible`` textured patches
would be in view within the sensor range.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from clients.camera import textures
from clients.sim.config import PAPER_ROOM, PAPER_WAYPOINTS, SimConfig
from clients.sim.trajectory import drive
from server.protocol.angles import wrap_angle
from server.protocol.types import FloatArray

Image = NDArray[np.uint8]

LIGHT_DIRECTION = (0.6, 0.8)
"""Horizontal direction the room's light comes from; a face's brightness is
``0.8 + 0.2 * (normal · LIGHT_DIRECTION)`` (baked into its texture)."""


@dataclass(frozen=True, kw_only=True)
class Rect:
    """A vertical rectangle: above the floor segment ``p0 -> p1`` (world x, y) between
    heights ``z0 < z1``. Its front side is :attr:`normal`; seen from the front, ``p0`` is on
    the left. ``kind`` is 'wall', 'poster' or 'object'."""

    name: str
    kind: str
    p0: tuple[float, float]
    p1: tuple[float, float]
    z0: float
    z1: float

    @property
    def length(self) -> float:
        return math.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1])

    @property
    def direction(self) -> FloatArray:
        """Unit vector p0 -> p1, shape (2,)."""
        d = np.subtract(self.p1, self.p0).astype(np.float64)
        return np.asarray(d / np.linalg.norm(d), dtype=np.float64)

    @property
    def normal(self) -> FloatArray:
        """Unit front normal (horizontal), shape (3,): the right of p0 -> p1 seen from above."""
        d = self.direction
        return np.array([d[1], -d[0], 0.0])

    @property
    def center(self) -> FloatArray:
        """Shape (3,), world frame."""
        return np.array(
            [
                0.5 * (self.p0[0] + self.p1[0]),
                0.5 * (self.p0[1] + self.p1[1]),
                0.5 * (self.z0 + self.z1),
            ]
        )

    @property
    def corners(self) -> FloatArray:
        """Shape (4, 3): bottom-left, bottom-right, top-right, top-left seen from the front."""
        (x0, y0), (x1, y1) = self.p0, self.p1
        return np.array(
            [[x0, y0, self.z0], [x1, y1, self.z0], [x1, y1, self.z1], [x0, y0, self.z1]]
        )

    def local(self, points: FloatArray) -> FloatArray:
        """World points (N, 3) -> (N, 3) of (u along p0 -> p1, height z, signed distance in
        front of the plane), metres."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rel = p[:, :2] - np.asarray(self.p0)
        d = self.direction
        return np.column_stack([rel @ d, p[:, 2], rel @ self.normal[:2]])

    def distance(self, points: FloatArray) -> FloatArray:
        """Euclidean distance (N,) from world points (N, 3) to the rectangle (not its plane)."""
        loc = self.local(points)
        du = np.maximum(np.maximum(-loc[:, 0], loc[:, 0] - self.length), 0.0)
        dz = np.maximum(np.maximum(self.z0 - loc[:, 1], loc[:, 1] - self.z1), 0.0)
        return np.asarray(np.sqrt(du**2 + dz**2 + loc[:, 2] ** 2), dtype=np.float64)


@dataclass(frozen=True, kw_only=True, eq=False)
class Face:
    """A rendered vertical surface: ``rect`` and its texture, (h, w, 3) uint8 at
    ``texels_per_m``, covering [0, rect.length] × [rect.z0, rect.z1] (row 0 at z1)."""

    rect: Rect
    texture: Image


@dataclass(frozen=True, kw_only=True, eq=False)
class Scene:
    """The textured room. ``faces``: walls then object faces (what is rendered);
    ``patches``: the high-texture rectangles (posters and object faces) with their true
    geometry; ``floor``/``ceiling``: square periodic tiles of ``tile_m`` metres."""

    seed: int
    room: tuple[float, float, float, float]
    height: float
    texels_per_m: float
    faces: tuple[Face, ...]
    patches: tuple[Rect, ...]
    floor: Image
    ceiling: Image
    tile_m: float

    @property
    def posters(self) -> tuple[Rect, ...]:
        return tuple(p for p in self.patches if p.kind == "poster")

    @property
    def objects(self) -> tuple[Rect, ...]:
        return tuple(p for p in self.patches if p.kind == "object")

    def patch(self, name: str) -> Rect:
        """The patch called ``name`` (KeyError if none)."""
        for p in self.patches:
            if p.name == name:
                return p
        raise KeyError(name)


def driven_path(
    room: tuple[float, float, float, float], waypoints: Sequence[tuple[float, float]]
) -> FloatArray:
    """Positions (n, 2) of 2500 steps of the simulator's (never kidnapped) trajectory."""
    config = SimConfig(room=room, waypoints=tuple(waypoints), n_steps=2500)
    poses, _ = drive(config, np.random.default_rng(0))  # the rng draws kidnaps only: none
    return np.asarray(poses[:, :2], dtype=np.float64)


def _shade(texture: Image, rect: Rect) -> Image:
    factor = 0.8 + 0.2 * float(rect.normal[:2] @ np.asarray(LIGHT_DIRECTION))
    return np.asarray(np.clip(texture.astype(np.float32) * factor, 0, 255), dtype=np.uint8)


def _texture_size(length: float, height: float, res: float) -> tuple[int, int]:
    """(rows, cols) of a face texture; one spare row so z = z0 still indexes inside."""
    return math.ceil(height * res) + 1, math.ceil(length * res) + 1


def _pattern(rng: np.random.Generator, h: int, w: int, names: Sequence[str]) -> Image:
    name = str(rng.choice(list(names)))
    return textures.PATTERNS[name](rng, h, w)


def _walls(
    rng: np.random.Generator, room: tuple[float, float, float, float], height: float, res: float
) -> tuple[list[Face], list[Rect]]:
    """The four walls (clockwise seen from above, so their normals face inward) with
    posters painted on; returns the faces and the poster rectangles."""
    xmin, ymin, xmax, ymax = room
    corners = [(xmin, ymin), (xmin, ymax), (xmax, ymax), (xmax, ymin)]
    faces: list[Face] = []
    posters: list[Rect] = []
    for i in range(4):
        p0, p1 = corners[i], corners[(i + 1) % 4]
        wall = Rect(name=f"wall{i}", kind="wall", p0=p0, p1=p1, z0=0.0, z1=height)
        rows, cols = _texture_size(wall.length, height, res)
        tex = textures.paint(rng, rows, cols)
        d = wall.direction
        u = float(rng.uniform(0.3, 1.0))
        while True:
            width = float(rng.uniform(0.5, 1.3))
            tall = float(rng.uniform(0.4, 1.1))
            if u + width > wall.length - 0.3:
                break
            bottom = float(rng.uniform(0.1, height - 0.1 - tall))
            c0, c1 = round(u * res), round((u + width) * res)
            r0, r1 = round((height - bottom - tall) * res), round((height - bottom) * res)
            art = _pattern(rng, r1 - r0, c1 - c0, ("blobs", "patchwork", "noise", "text"))
            tex[r0:r1, c0:c1] = textures.framed(art, rng)
            q0 = (p0[0] + d[0] * c0 / res, p0[1] + d[1] * c0 / res)
            q1 = (p0[0] + d[0] * c1 / res, p0[1] + d[1] * c1 / res)
            posters.append(
                Rect(
                    name=f"poster{len(posters)}",
                    kind="poster",
                    p0=(float(q0[0]), float(q0[1])),
                    p1=(float(q1[0]), float(q1[1])),
                    z0=height - r1 / res,
                    z1=height - r0 / res,
                )
            )
            u += width + float(rng.uniform(0.3, 1.4))
        faces.append(Face(rect=wall, texture=_shade(tex, wall)))
    return faces, posters


@dataclass(frozen=True)
class _Box:
    """An object's footprint: centre, half sizes along its yaw axes, yaw, height."""

    cx: float
    cy: float
    hw: float
    hd: float
    yaw: float
    height: float

    @property
    def radius(self) -> float:
        return math.hypot(self.hw, self.hd)

    def corners(self) -> list[tuple[float, float]]:
        """Counter-clockwise seen from above (so each edge's right side is outward)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = [(-self.hw, -self.hd), (self.hw, -self.hd), (self.hw, self.hd), (-self.hw, self.hd)]
        return [(self.cx + c * a - s * b, self.cy + s * a + c * b) for a, b in local]

    def distance(self, xy: FloatArray) -> FloatArray:
        """Distance (n,) from points (n, 2) to the footprint (0 inside)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        dx, dy = xy[:, 0] - self.cx, xy[:, 1] - self.cy
        a, b = np.abs(c * dx + s * dy) - self.hw, np.abs(-s * dx + c * dy) - self.hd
        return np.asarray(np.hypot(np.maximum(a, 0.0), np.maximum(b, 0.0)), dtype=np.float64)


def _random_box(rng: np.random.Generator, cx: float, cy: float, height: float) -> _Box:
    if rng.random() < 0.2:  # a pillar, floor to ceiling
        half = float(rng.uniform(0.18, 0.28))
        return _Box(cx, cy, half, half, float(rng.uniform(0, math.pi)), height)
    return _Box(
        cx,
        cy,
        float(rng.uniform(0.3, 0.75)),
        float(rng.uniform(0.18, 0.4)),
        float(rng.uniform(0, math.pi)),
        float(rng.uniform(0.9, 2.2)),
    )


def _fits(
    box: _Box,
    boxes: list[_Box],
    path: FloatArray,
    room: tuple[float, float, float, float],
    clearance: float,
) -> bool:
    xmin, ymin, xmax, ymax = room
    margin = 0.15
    for x, y in box.corners():
        if not (xmin + margin <= x <= xmax - margin and ymin + margin <= y <= ymax - margin):
            return False
    for other in boxes:
        if math.hypot(box.cx - other.cx, box.cy - other.cy) < box.radius + other.radius + 0.3:
            return False
    near = np.abs(path - (box.cx, box.cy)).max(axis=1) < box.radius + clearance + 0.1
    return not near.any() or float(box.distance(path[near]).min()) >= clearance


def _visible_counts(
    poses: FloatArray, centers: FloatArray, normals: FloatArray, max_range: float
) -> NDArray[np.int64]:
    """Per pose (n, 3), how many patches (centres (m, 2), normals (m, 2)) face it from
    within [0.8, max_range - 0.5] m and +-40 deg of its heading (occlusion ignored)."""
    if len(centers) == 0:
        return np.zeros(len(poses), dtype=np.int64)
    rel = centers[None, :, :] - poses[:, None, :2]
    rng_ = np.hypot(rel[..., 0], rel[..., 1])
    bearing = np.arctan2(rel[..., 1], rel[..., 0]) - poses[:, None, 2]
    bearing = np.abs(wrap_angle(bearing))
    facing = (rel * normals[None, :, :]).sum(axis=2) < 0
    ok = (rng_ >= 0.8) & (rng_ <= max_range - 0.5) & (bearing <= math.radians(40)) & facing
    return np.asarray(ok.sum(axis=1), dtype=np.int64)


def make_scene(
    seed: int = 0,
    *,
    room: tuple[float, float, float, float] = PAPER_ROOM,
    waypoints: Sequence[tuple[float, float]] = PAPER_WAYPOINTS,
    height: float = 3.0,
    texels_per_m: float = 128.0,
    n_objects: int = 10,
    path_clearance: float = 0.6,
    min_visible: int = 2,
    max_range: float = 6.0,
) -> Scene:
    """The scene of ``seed`` (deterministic in all arguments).

    ``n_objects`` objects are first tried at uniform positions; then, walking along the
    driven path (every ~0.4 m, looking along it), wherever fewer than ``min_visible``
    patches would be in view an object is added 2-4.5 m ahead. Objects keep
    ``path_clearance`` m from the path, 0.3 m from each other, 0.15 m from the walls.
    """
    if height <= 0.8:
        raise ValueError(f"height must exceed 0.8 m (objects are taller than the camera): {height}")
    rng = np.random.default_rng(seed)
    res = float(texels_per_m)
    wall_faces, posters = _walls(rng, room, height, res)
    path = driven_path(room, waypoints)
    xmin, ymin, xmax, ymax = room

    boxes: list[_Box] = []
    for _ in range(n_objects * 30):
        if len(boxes) >= n_objects:
            break
        cand = _random_box(
            rng, float(rng.uniform(xmin, xmax)), float(rng.uniform(ymin, ymax)), height
        )
        if _fits(cand, boxes, path, room, path_clearance):
            boxes.append(cand)

    # Coverage along the path, looking along it.
    step = max(1, round(0.4 / max(float(np.hypot(*(path[1] - path[0]))), 1e-6)))
    sample = path[::step]
    heading = np.arctan2(np.gradient(path[:, 1])[::step], np.gradient(path[:, 0])[::step])
    view = np.column_stack([sample, heading])

    def patch_arrays(rects: list[Rect]) -> tuple[FloatArray, FloatArray]:
        if not rects:
            return np.zeros((0, 2)), np.zeros((0, 2))
        return (
            np.array([r.center[:2] for r in rects]),
            np.array([r.normal[:2] for r in rects]),
        )

    def box_rects(box: _Box, index: int) -> list[Rect]:
        c = box.corners()
        return [
            Rect(
                name=f"object{index}.{k}",
                kind="object",
                p0=c[k],
                p1=c[(k + 1) % 4],
                z0=0.0,
                z1=box.height,
            )
            for k in range(4)
        ]

    for _ in range(4):
        rects = posters + [r for i, b in enumerate(boxes) for r in box_rects(b, i)]
        counts = _visible_counts(view, *patch_arrays(rects), max_range)
        poor = np.flatnonzero(counts < min_visible)
        if len(poor) == 0:
            break
        for k in poor:
            rects = posters + [r for j, b in enumerate(boxes) for r in box_rects(b, j)]
            if _visible_counts(view[k : k + 1], *patch_arrays(rects), max_range)[0] >= min_visible:
                continue
            x, y, th = view[k]
            for _ in range(60):
                r = float(rng.uniform(2.0, 4.5))
                b = th + float(rng.uniform(-0.6, 0.6))
                cand = _random_box(rng, x + r * math.cos(b), y + r * math.sin(b), height)
                if _fits(cand, boxes, path, room, path_clearance):
                    boxes.append(cand)
                    break

    object_faces: list[Face] = []
    object_rects: list[Rect] = []
    for i, box in enumerate(boxes):
        names = ("shelf", "blobs", "patchwork", "noise", "text")
        for rect in box_rects(box, i):
            rows, cols = _texture_size(rect.length, rect.z1 - rect.z0, res)
            tex = _pattern(rng, rows, cols, names)
            object_faces.append(Face(rect=rect, texture=_shade(tex, rect)))
            object_rects.append(rect)

    tile_m = 4.0
    tile_px = 256  # 64 texels/m: the floor and ceiling are low-texture anyway
    floor = textures.floor_tile(rng, tile_px, 8)
    ceiling = textures.floor_tile(rng, tile_px, 4, brightness=(215, 240))
    return Scene(
        seed=seed,
        room=room,
        height=height,
        texels_per_m=res,
        faces=tuple(wall_faces + object_faces),
        patches=tuple(posters + object_rects),
        floor=floor,
        ceiling=ceiling,
        tile_m=tile_m,
    )
