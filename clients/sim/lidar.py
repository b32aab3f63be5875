"""A simulated 2-D lidar: ray casting against walls and unmapped obstacles, with noise.

:func:`cast_rays` is the exact geometry: the distance along each beam from one origin to
the nearest wall segment or circle, vectorized over beams × obstacles. :class:`Lidar`
adds the sensor: B beams over a field of view from a mount on the robot, and the noise of
a real scanner, all drawn from the ``numpy.random.Generator`` it is given:

- range noise N(0, σ(r)) with σ(r) = ``sigma_floor`` + ``sigma_per_m`` · r (a floor for the
  time-of-flight electronics, a share of the range for the spot size and the angle of
  incidence); a noisy range below 0 reads 0;
- no return (reported as +inf, or as ``range_max`` with ``no_return="range_max"``, as some
  drivers do) when nothing lies within ``range_max``, when the noisy range passes
  ``range_max``, and at random with probability ``dropout_rate`` (black or glass surfaces,
  a beam that glances off);
- short readings from what the map does not hold: people (circles, walking back and
  forth) and moved furniture (boxes), :class:`Clutter`.

Every draw is made for every beam whatever the rates (B normals, then B uniforms per
scan), so that changing a rate changes which beams it affects, not the noise of others.
:meth:`Scan.message` makes the bus's :class:`~server.protocol.messages.LaserScan`.

Frames: the world frame (x right, y up); the robot frame (x forward, y left); the sensor
frame, at ``mount = (x, y, theta)`` in the robot frame, beams counter-clockwise from its +x.
No code is shared with the estimator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from clients.sim.walls import WallWorld, box_walls, distance_to_walls, sample_free_points
from server.protocol import bounds
from server.protocol.messages import LaserScan, f32
from server.protocol.types import FloatArray

MAX_LEG_ATTEMPTS = 100
"""Draws of a person's walk before :func:`draw_clutter` gives up on a crowded space."""

NO_RETURN = ("inf", "range_max")
"""How a beam without a return is reported: +inf, or ``range_max`` itself."""

_PARALLEL = 1e-12
"""|cross(beam, segment)| / |segment| below this: the beam runs along the segment."""
_END = 1e-9
"""A beam through a segment's end point hits it even when rounding puts the crossing this
far (a share of the segment's length) beyond the end."""


def cast_rays(
    origin: Sequence[float] | FloatArray,
    angles: FloatArray,
    segments: FloatArray,
    circles: tuple[FloatArray, FloatArray] | None = None,
    *,
    max_range: float = math.inf,
) -> FloatArray:
    """The distance from ``origin`` along each beam to the first segment or circle it meets.

    Args:
        origin: (2,) the beams' common start, world frame, m.
        angles: (B,) each beam's direction, world frame, rad counter-clockwise from +x.
        segments: (S, 4) rows ``(x0, y0, x1, y1)``, world frame, m (closed: a beam through
            an end point hits). A beam that runs along a segment's line meets it at its
            nearer end (or at 0 when it starts on it).
        circles: ``(centres (C, 2), radii (C,))`` world frame, m, or None. A beam that
            starts inside a circle meets it at 0.
        max_range: distances beyond this (m) are no hit.

    Returns:
        (B,) float64 distances in m, +inf where nothing is hit within ``max_range``.
    """
    ox, oy = float(origin[0]), float(origin[1])
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    dx, dy = np.cos(a)[:, None], np.sin(a)[:, None]  # (B, 1)
    best = np.full(len(a), np.inf)
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 4)
    if len(seg):
        px, py = seg[:, 0] - ox, seg[:, 1] - oy  # segment start, from the origin (S,)
        ex, ey = seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]
        length = np.maximum(np.hypot(ex, ey), 1e-300)
        denom = dx * ey - dy * ex  # cross(d, e), (B, S)
        cross_pd = px * dy - py * dx  # cross(p, d)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (px * ey - py * ex) / denom  # along the beam
            s = cross_pd / denom  # along the segment
        crossing = (
            (np.abs(denom) > _PARALLEL * length) & (t >= 0.0) & (s >= -_END) & (s <= 1.0 + _END)
        )
        dist = np.where(crossing, t, np.inf)
        # Along the segment's own line: the nearer end ahead, 0 if the origin is on it.
        along = (np.abs(denom) <= _PARALLEL * length) & (np.abs(cross_pd) <= 1e-9 * length)
        if along.any():
            t0 = px * dx + py * dy
            t1 = t0 + ex * dx + ey * dy
            near = np.where(
                np.minimum(t0, t1) >= 0.0,
                np.minimum(t0, t1),
                np.where(np.maximum(t0, t1) >= 0.0, 0.0, np.inf),
            )
            dist = np.where(along, near, dist)
        best = np.minimum(best, dist.min(axis=1))
    if circles is not None and len(circles[0]):
        centres, radii = (np.asarray(c, dtype=np.float64) for c in circles)
        fx, fy = ox - centres[:, 0], oy - centres[:, 1]  # (C,)
        b = dx * fx + dy * fy  # (B, C)
        c = fx * fx + fy * fy - radii * radii  # < 0: the origin is inside
        disc = b * b - c
        with np.errstate(invalid="ignore"):
            t_near = -b - np.sqrt(disc)
        hit = np.where(c < 0.0, 0.0, np.where((disc >= 0.0) & (t_near >= 0.0), t_near, np.inf))
        best = np.minimum(best, hit.min(axis=1))
    best[best > max_range] = np.inf
    return best


@dataclass(frozen=True, kw_only=True)
class LidarSpec:
    """A scanner: ``n_beams`` over ``fov_deg`` (360: a full turn, beams 360/B° apart from
    −180°; less: from −fov/2 to +fov/2 inclusive), ``range_min`` < ``range_max`` (m), the
    sensor's ``mount`` (x m, y m, theta rad) in the robot frame, and its noise (see the
    module docstring). Validated against the bus's bounds on construction (ValueError)."""

    n_beams: int = 360
    fov_deg: float = 360.0
    range_min: float = 0.05
    range_max: float = 12.0
    mount: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma_floor: float = 0.01
    """Range noise standard deviation at range 0, m."""
    sigma_per_m: float = 0.005
    """Added range noise standard deviation per metre of range (0.005: 0.5 %)."""
    dropout_rate: float = 0.002
    """Probability that a beam returns nothing whatever it points at."""
    no_return: str = "inf"
    """How a beam without a return is reported: "inf" or "range_max"."""

    def __post_init__(self) -> None:
        _require(
            1 <= self.n_beams <= bounds.MAX_SCAN_BEAMS,
            f"n_beams must be in [1, {bounds.MAX_SCAN_BEAMS}]",
        )
        _require(0.0 < self.fov_deg <= 360.0, "fov_deg must be in (0, 360]")
        _require(
            0.0 <= self.range_min < self.range_max <= bounds.MAX_SCAN_RANGE_M,
            f"need 0 <= range_min < range_max <= {bounds.MAX_SCAN_RANGE_M:g} m",
        )
        mx, my, mt = self.mount
        _require(
            all(math.isfinite(v) for v in self.mount)
            and max(abs(mx), abs(my)) <= bounds.MAX_SENSOR_OFFSET_M
            and abs(mt) <= bounds.MAX_SCAN_ANGLE_RAD,
            f"mount must be finite, within {bounds.MAX_SENSOR_OFFSET_M:g} m and 2π rad",
        )
        _require(self.sigma_floor >= 0 and self.sigma_per_m >= 0, "noise sigmas must be >= 0")
        _require(0.0 <= self.dropout_rate <= 1.0, "dropout_rate must be in [0, 1]")
        _require(self.no_return in NO_RETURN, f"no_return must be one of {NO_RETURN}")

    @property
    def angle_min(self) -> float:
        """The first beam's direction, sensor frame, rad."""
        if self.n_beams == 1:
            return 0.0
        return -math.pi if self.fov_deg == 360.0 else -math.radians(self.fov_deg) / 2.0

    @property
    def angle_increment(self) -> float:
        """Between two beams, rad (> 0: counter-clockwise)."""
        fov = math.radians(self.fov_deg)
        if self.n_beams == 1:
            return fov
        return fov / self.n_beams if self.fov_deg == 360.0 else fov / (self.n_beams - 1)

    def angles(self) -> FloatArray:
        """(B,) the beams' directions, sensor frame, rad."""
        return self.angle_min + self.angle_increment * np.arange(self.n_beams, dtype=np.float64)

    def sensor_pose(self, pose: Sequence[float] | FloatArray) -> tuple[float, float, float]:
        """The sensor's (x, y, theta) in the world frame for the robot at ``pose``."""
        x, y, theta = (float(v) for v in pose[:3])
        mx, my, mt = self.mount
        c, s = math.cos(theta), math.sin(theta)
        return (x + c * mx - s * my, y + s * mx + c * my, theta + mt)

    def sigma(self, true_range: FloatArray) -> FloatArray:
        """σ(r) = sigma_floor + sigma_per_m · r, m, for each finite true range."""
        out: FloatArray = self.sigma_floor + self.sigma_per_m * true_range
        return out


@dataclass(frozen=True, eq=False)
class Scan:
    """One simulated scan: ``ranges`` (B,) float32 m (no return: as ``spec.no_return``
    says), ``true_ranges`` (B,) float64 m, the noiseless distances (+inf: nothing within
    range), taken by the scanner ``spec``."""

    ranges: NDArray[np.float32]
    true_ranges: FloatArray
    spec: LidarSpec

    def message(self, *, robot_id: str, seq: int, t: float) -> LaserScan:
        """The bus message of this scan, taken at robot time ``t``."""
        spec = self.spec
        mx, my, mt = spec.mount
        return LaserScan(
            robot_id=robot_id,
            seq=seq,
            t=t,
            ranges=f32(self.ranges),
            angle_min=spec.angle_min,
            angle_increment=spec.angle_increment,
            range_min=spec.range_min,
            range_max=spec.range_max,
            sensor_x=mx,
            sensor_y=my,
            sensor_theta=mt,
        )


@dataclass(frozen=True, eq=False)
class Clutter:
    """What the map does not hold: people walking back and forth and furniture moved since
    the map was made.

    Person k walks from ``start[k]`` to ``end[k]`` and back at ``speed[k]`` m/s, a circle of
    ``radius[k]`` m, ``phase[k]`` (in [0, 2)) of the way round at time 0. ``boxes``: (F, 4)
    axis-aligned ``(xmin, ymin, xmax, ymax)`` rectangles, world frame, m.
    """

    start: FloatArray
    end: FloatArray
    speed: FloatArray
    radius: FloatArray
    phase: FloatArray
    boxes: FloatArray

    @staticmethod
    def empty() -> Clutter:
        z = np.zeros(0)
        return Clutter(
            start=np.zeros((0, 2)),
            end=np.zeros((0, 2)),
            speed=z,
            radius=z,
            phase=z,
            boxes=np.zeros((0, 4)),
        )

    def people_at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """``(centres (P, 2), radii (P,))`` of the people at time ``t`` (s)."""
        leg = np.maximum(np.hypot(*(self.end - self.start).T), 1e-9)
        u = np.mod(self.phase + t * self.speed / leg, 2.0)
        s = np.where(u <= 1.0, u, 2.0 - u)[:, None]
        return self.start + s * (self.end - self.start), self.radius

    def box_segments(self) -> FloatArray:
        """The boxes' sides, (4F, 4) segment rows."""
        if len(self.boxes) == 0:
            return np.zeros((0, 4))
        return np.vstack([box_walls((b[0], b[1], b[2], b[3])) for b in self.boxes.tolist()])


def draw_clutter(
    world: WallWorld,
    rng: np.random.Generator,
    *,
    n_people: int = 2,
    n_boxes: int = 2,
    clearance: float = 0.6,
) -> Clutter:
    """People and boxes in ``world``'s spaces, drawn from ``rng``.

    A person walks between two points of one space at 0.5-1.4 m/s, the whole straight leg
    at least ``clearance`` m from the walls (pillars included), a circle of radius 0.2-0.3 m
    (a body seen at lidar height). A box is 0.4-1.2 m by 0.4-0.8 m, either way round, its
    centre at least ``clearance`` + 0.6 m from the walls (so its sides, not always its
    corners, keep ``clearance``). Raises ValueError when a space is too crowded for it."""
    starts, ends = [], []
    along = np.linspace(0.0, 1.0, 50)[:, None]
    for _ in range(n_people):
        for _attempt in range(MAX_LEG_ATTEMPTS):
            a = sample_free_points(world, rng, 1, clearance=clearance)[0]
            space = next(r for r in world.spaces if r[0] <= a[0] <= r[2] and r[1] <= a[1] <= r[3])
            inner = replace(world, spaces=(space,))
            b = sample_free_points(inner, rng, 1, clearance=clearance)[0]
            leg = a + along * (b - a)  # clear of mapped obstacles in the space (pillars)
            if distance_to_walls(world.segments, leg).min() >= clearance:
                break
        else:
            raise ValueError(f"no clear walk for a person in {world.name!r}")
        starts.append(a)
        ends.append(b)
    people_start = np.array(starts).reshape(-1, 2)
    people_end = np.array(ends).reshape(-1, 2)
    speed = rng.uniform(0.5, 1.4, n_people)
    radius = rng.uniform(0.2, 0.3, n_people)
    phase = rng.uniform(0.0, 2.0, n_people)
    centres = sample_free_points(world, rng, n_boxes, clearance=clearance + 0.6)
    size = np.column_stack([rng.uniform(0.4, 1.2, n_boxes), rng.uniform(0.4, 0.8, n_boxes)])
    turned = rng.random(n_boxes) < 0.5
    size[turned] = size[turned][:, ::-1]
    boxes = np.column_stack([centres - size / 2.0, centres + size / 2.0])
    return Clutter(
        start=people_start, end=people_end, speed=speed, radius=radius, phase=phase, boxes=boxes
    )


class Lidar:
    """The scanner ``spec`` in ``world`` with ``clutter`` (None: none): :meth:`scan` at a
    robot pose and time. ``world``'s segments are what a map of it holds; the clutter is
    seen but never mapped."""

    def __init__(self, spec: LidarSpec, world: WallWorld, clutter: Clutter | None = None) -> None:
        self.spec = spec
        self.world = world
        self.clutter = clutter if clutter is not None else Clutter.empty()
        self._segments = np.vstack([world.segments, self.clutter.box_segments()])
        self._angles = spec.angles()

    def true_ranges(self, pose: Sequence[float] | FloatArray, t: float = 0.0) -> FloatArray:
        """(B,) noiseless distances (m; +inf past ``range_max``) from the sensor of the robot
        at ``pose`` (x, y, theta, world frame) at time ``t`` (s, for the people)."""
        sx, sy, st = self.spec.sensor_pose(pose)
        return cast_rays(
            (sx, sy),
            st + self._angles,
            self._segments,
            self.clutter.people_at(t),
            max_range=self.spec.range_max,
        )

    def scan(
        self, pose: Sequence[float] | FloatArray, rng: np.random.Generator, t: float = 0.0
    ) -> Scan:
        """One noisy scan from the robot at ``pose`` at time ``t`` (see the module
        docstring); draws B normals, then B uniforms from ``rng``."""
        spec = self.spec
        true = self.true_ranges(pose, t)
        noise = rng.standard_normal(len(true))
        u = rng.random(len(true))
        hit = np.isfinite(true)
        safe = np.where(hit, true, 0.0)
        r = np.maximum(safe + spec.sigma(safe) * noise, 0.0)
        lost = ~hit | (u < spec.dropout_rate) | (r > spec.range_max)
        r[lost] = math.inf if spec.no_return == "inf" else spec.range_max
        return Scan(ranges=r.astype(np.float32), true_ranges=true, spec=spec)


class LiveLidar:
    """A live robot's lidar (:class:`clients.sim.live.LiveRobot`): ``lidar`` scans on every
    ``scan_every``-th step from step ``phase``, its noise from ``rng`` (one stream of its
    own, :func:`lidar_rng`: the robot's other streams do not change with it)."""

    def __init__(
        self, lidar: Lidar, rng: np.random.Generator, *, scan_every: int = 1, phase: int = 0
    ) -> None:
        if scan_every < 1:
            raise ValueError(f"scan_every must be >= 1, got {scan_every}")
        self.lidar = lidar
        self.scan_every = scan_every
        self.phase = phase
        self._rng = rng

    def due(self, k: int) -> bool:
        """Whether step ``k`` takes a scan."""
        return (k - self.phase) % self.scan_every == 0

    def capture(self, true_pose: Sequence[float] | FloatArray, t: float) -> Scan:
        """A scan from the robot at ``true_pose`` (x, y, theta, world frame) at sim time
        ``t`` (s)."""
        return self.lidar.scan(true_pose, self._rng, t)


def scan_period(rate_hz: float, dt: float) -> int:
    """Steps of ``dt`` s between scans at ``rate_hz`` (at least 1: at most one scan a
    step); ValueError if the rate is not a positive number."""
    if not (rate_hz > 0 and math.isfinite(rate_hz)):
        raise ValueError(f"lidar rate must be a positive number of Hz, got {rate_hz!r}")
    return max(1, round(1.0 / (rate_hz * dt)))


def lidar_rng(seed: int) -> np.random.Generator:
    """The lidar noise stream of noise seed ``seed``: the 6th child of
    ``SeedSequence(seed)``, independent of the simulator's four and the camera's fifth."""
    return np.random.default_rng(np.random.SeedSequence(seed).spawn(6)[5])


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)


__all__ = [
    "NO_RETURN",
    "Clutter",
    "Lidar",
    "LidarSpec",
    "LiveLidar",
    "Scan",
    "cast_rays",
    "draw_clutter",
    "lidar_rng",
    "scan_period",
]
