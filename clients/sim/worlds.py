"""Randomized worlds: what the paper world fixes, drawn from a seed (issue 12).

:func:`draw_world` turns a world seed into a :class:`WorldSpec`; :func:`generate` turns a
spec and a noise seed into a :class:`~server.protocol.scenario.Scenario` (the documented
scenario format, so ``beaconloc evaluate`` and every tool read it). The sensor and odometry
noise stay the paper's (0.008 m, 1 deg; 0.005 m, 2 deg per step); everything else varies:

- **Free space**, a union of axis-aligned rectangles (the scenario's ``room`` is their
  bounding box, which is all a filter is told): a rectangular room (12-24 m a side), an
  L-shaped room (two wings 5-7 m wide, 14-22 m long), or a ring corridor (3-4 m wide bands
  around a block, 18-26 m by 12-18 m).
- **Landmarks** (10-100): ``uniform`` over the free space; ``clustered`` (2-5 Gaussian
  clusters of sd 0.6-1.5 m); ``walls`` (0.2-0.5 m inside a wall, at most 1.2 per metre
  of wall); ``sparse`` (uniform on one
  side of a random line only, so the robot crosses long stretches with nothing in view);
  ``symmetric`` (rectangular rooms only: pairs placed 180 deg apart about the room's centre
  -- a world built to alias; the layout name says so, see :attr:`WorldSpec.aliasing`).
  At least 0.5 m apart, z in [0.3, 2.5] m.
- **Trajectory**: ``loop`` (4-7 waypoints driven round and round), ``waypoints`` (a random
  walk of waypoints, never repeated), ``stops`` (a random walk with 2-6 s stops and
  in-place spins of 180-540 deg at some waypoints). Waypoints keep 0.8 m from the walls;
  consecutive ones share a rectangle, so the straight leg between them stays in free space.
  The unicycle of :mod:`clients.sim.trajectory`, at 0.3-0.5 m/s.
- **Beacons** (0-10, radius 0.5-3 m, one radius per world or one per beacon): kind ``ir``,
  ``radio`` or ``mixed``; laid out along the path, uniformly in free space, or at the
  rectangles' corners; with probability 1/2 one is above the start.
- **Faults**: IR miss rate 0-15 %, false-detection rate 0-1 % per beacon and step, landmark
  outliers 0-5 %, dropouts 0-20 %, clutter (false readings that name a map landmark not in
  view) 0-0.1 per step.
- **Kidnaps**: :func:`draw_world` with ``kidnap=True`` adds one at a random step in the middle
  half of the run; the robot lands at a random free pose and drives on.
- **Data faults** (:data:`FAULTS`; :func:`draw_world` with ``fault=``, off by default): evidence
  about the data, not about the pose. The map the filter is given (the scenario's
  ``map_landmarks`` / ``map_beacons``) differs from the world the robot senses: two landmarks'
  positions swapped (``map-swap``), one moved 1-2 m (``map-moved``), one or two missing, whose
  readings keep ids the map lacks (``map-missing``), one beacon registered 1 m off its true
  position (``beacon-off``); or the sensor misreads ids in bursts (``id-burst``): 2-4 bursts,
  each up to 5 readings within 2 s reported with the id of another map landmark. Which
  landmarks, how far and when come from the world seed alone (a stream of their own: the
  clean world of the same seed is the same world, reading for reading); the scenario's
  ``faults`` entry records what was injected and when (:func:`inject_fault`).

The stream of each part comes from ``SeedSequence(seed).spawn``, so a world does not change
when another part's ranges are edited. No code is shared with the estimator.

One file over 500 lines on purpose: a world is defined by the order in which one RNG stream
is drawn (layout, landmarks, beacons, faults, trajectory), and the benchmark's floors are
cached per world; keeping the whole draw in one file keeps that order readable top to
bottom."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from clients.sim.config import SimConfig
from clients.sim.geometry import FloatArray, relative_pose
from clients.sim.sensors import beacon_detections, landmark_readings, noisy_odometry
from clients.sim.world import odometry_spec, sensor_spec
from server.protocol.angles import wrap_angle, wrap_scalar
from server.protocol.scenario import (
    Beacons,
    GroundTruth,
    Landmarks,
    Observations,
    Scenario,
)

Rect = tuple[float, float, float, float]
"""(xmin, ymin, xmax, ymax), metres."""

SHAPES = ("rect", "L", "corridor")
LANDMARK_LAYOUTS = ("uniform", "clustered", "walls", "sparse", "symmetric")
TRAJECTORIES = ("loop", "waypoints", "stops")
BEACON_LAYOUTS = ("path", "uniform", "corners")
BEACON_KINDS = ("ir", "radio", "mixed")
FAULTS = ("map-swap", "map-moved", "map-missing", "beacon-off", "id-burst")
"""Data faults a world may carry (see the module docstring)."""
BURST_S = 2.0
"""A misread burst lasts this long (s)."""
BURST_MAX_MISREADS = 5
FAULT_MIN_READINGS = 10
"""A landmark a map fault picks is in view from at least this many true poses (if any is)."""

GENERATOR = "beaconloc worlds"
WAYPOINT_MARGIN = 0.8
"""Waypoints and kidnap poses keep this far from the walls (m): the 0.5 m turn radius at
0.4 m/s and 0.8 rad/s, plus the 0.3 m waypoint tolerance."""
MIN_LANDMARK_SPACING = 0.5
MAX_TURN_RATE = 0.8
HEADING_GAIN = 2.0
WAYPOINT_TOLERANCE = 0.3
SPIN_RATE = 0.8
"""Turn rate of an in-place spin, rad/s."""


@dataclass(frozen=True, kw_only=True)
class WorldSpec:
    """Everything that defines one generated world except the noise seed."""

    seed: int
    shape: str
    free: tuple[Rect, ...]
    n_landmarks: int
    landmark_layout: str
    trajectory: str
    speed: float
    n_beacons: int
    beacon_layout: str
    beacon_kind: str
    beacon_radius: tuple[float, ...]
    """One radius per beacon, m."""
    beacon_at_start: bool
    miss_rate: float
    false_rate: float
    outlier_rate: float
    dropout_rate: float
    clutter_rate: float
    """Mean number of false readings per step (Poisson), each naming a map landmark that is
    not in view, at a uniform range and bearing in the field of view."""
    n_steps: int = 2500
    dt: float = 0.1
    kidnap_steps: tuple[int, ...] = ()
    fault: str | None = None
    """One of :data:`FAULTS`, or None: the clean world."""

    @property
    def aliasing(self) -> bool:
        """Whether the world is built to alias (its layout is symmetric)."""
        return self.landmark_layout == "symmetric"

    @property
    def room(self) -> Rect:
        """Bounding box of the free space: the room a map declares."""
        r = np.asarray(self.free)
        return (
            float(r[:, 0].min()),
            float(r[:, 1].min()),
            float(r[:, 2].max()),
            float(r[:, 3].max()),
        )

    def describe(self) -> str:
        """One line, e.g. ``'L room, 40 clustered landmarks, stops, 6 mixed beacons r 0.5-2.1'``."""
        radii = self.beacon_radius
        r = (
            ""
            if not radii
            else f" r {min(radii):.1f}" + ("" if max(radii) == min(radii) else f"-{max(radii):.1f}")
        )
        return (
            f"{self.shape} room, {self.n_landmarks} {self.landmark_layout} landmarks, "
            f"{self.trajectory}, {self.n_beacons} {self.beacon_kind} beacons{r}"
            + ("" if self.fault is None else f", fault {self.fault}")
        )


# --------------------------------------------------------------------------- drawing


def draw_world(
    seed: int,
    *,
    n_steps: int = 2500,
    kidnap: bool = False,
    shape: str | None = None,
    landmark_layout: str | None = None,
    trajectory: str | None = None,
    fault: str | None = None,
) -> WorldSpec:
    """The world of ``seed`` (>= 0); the keyword arguments pin one dimension. ``fault`` (one
    of :data:`FAULTS`) adds a data fault, drawn by :func:`generate` from the seed; the same
    seed without it is the clean world."""
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"world seed must be a non-negative integer, got {seed!r}")
    if n_steps < 100:
        raise ValueError(f"n_steps must be >= 100, got {n_steps}")
    for name, value, allowed in (
        ("shape", shape, SHAPES),
        ("landmark_layout", landmark_layout, LANDMARK_LAYOUTS),
        ("trajectory", trajectory, TRAJECTORIES),
        ("fault", fault, FAULTS),
    ):
        if value is not None and value not in allowed:
            raise ValueError(f"{name} must be one of {allowed}, got {value!r}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 12]))
    shape = shape or str(rng.choice(SHAPES, p=[0.5, 0.25, 0.25]))
    free = _draw_free_space(shape, rng)
    layouts = [lay for lay in LANDMARK_LAYOUTS if shape == "rect" or lay != "symmetric"]
    weights = np.array([3.0, 2.0, 2.0, 2.0, 1.0][: len(layouts)])
    layout = landmark_layout or str(rng.choice(layouts, p=weights / weights.sum()))
    if layout == "symmetric" and shape != "rect":
        raise ValueError("the symmetric (aliasing) layout needs a rectangular room")
    area = sum((r[2] - r[0]) * (r[3] - r[1]) for r in free)
    n_landmarks = int(np.clip(round(float(rng.uniform(10, 100)) * min(1.0, area / 200.0)), 10, 100))
    if layout == "symmetric":
        n_landmarks += n_landmarks % 2
    if layout == "walls":  # what the wall bands hold at MIN_LANDMARK_SPACING (about 1.5 / m)
        n_landmarks = min(n_landmarks, int(WALL_LANDMARKS_PER_M * _wall_length(free)))
    n_beacons = int(rng.integers(0, 11))
    one_radius = bool(rng.random() < 0.6)
    radii = (
        (round(float(rng.uniform(0.5, 3.0)), 2),) * n_beacons
        if one_radius
        else tuple(round(float(r), 2) for r in rng.uniform(0.5, 3.0, n_beacons))
    )
    spec = WorldSpec(
        seed=seed,
        shape=shape,
        free=free,
        n_landmarks=n_landmarks,
        landmark_layout=layout,
        trajectory=trajectory or str(rng.choice(TRAJECTORIES)),
        speed=round(float(rng.uniform(0.3, 0.5)), 3),
        n_beacons=n_beacons,
        beacon_layout=str(rng.choice(BEACON_LAYOUTS)),
        beacon_kind=str(rng.choice(BEACON_KINDS, p=[0.5, 0.25, 0.25])),
        beacon_radius=radii,
        beacon_at_start=bool(rng.random() < 0.5),
        miss_rate=round(float(rng.uniform(0.0, 0.15)), 3),
        false_rate=round(float(rng.uniform(0.0, 0.01)), 4),
        outlier_rate=round(float(rng.uniform(0.0, 0.05)), 3),
        dropout_rate=round(float(rng.uniform(0.0, 0.2)), 3),
        clutter_rate=round(float(rng.uniform(0.0, 0.1)), 3),
        n_steps=n_steps,
    )
    if kidnap:  # drawn last: a kidnap changes nothing else of the world
        spec = replace(spec, kidnap_steps=(int(rng.integers(n_steps // 4, 3 * n_steps // 4)),))
    return with_fault(spec, fault) if fault is not None else spec


WALL_LANDMARKS_PER_M = 1.2
"""At most this many landmarks per metre of wall in the ``walls`` layout (random placement
0.5 m apart in a 0.3 m band jams at about 1.5 per metre)."""


def _wall_length(free: tuple[Rect, ...]) -> float:
    return sum(2.0 * ((r[2] - r[0]) + (r[3] - r[1])) for r in free)


def _draw_free_space(shape: str, rng: np.random.Generator) -> tuple[Rect, ...]:
    if shape == "rect":
        w, h = (round(float(v), 1) for v in rng.uniform(12.0, 24.0, 2))
        return ((0.0, 0.0, w, h),)
    if shape == "L":
        a, b = (round(float(v), 1) for v in rng.uniform(14.0, 22.0, 2))
        wa, wb = (round(float(v), 1) for v in rng.uniform(5.0, 7.0, 2))
        return ((0.0, 0.0, a, wa), (0.0, 0.0, wb, b))
    w, h = (round(float(v), 1) for v in (rng.uniform(18.0, 26.0), rng.uniform(12.0, 18.0)))
    c = round(float(rng.uniform(3.0, 4.0)), 1)
    return ((0.0, 0.0, w, c), (0.0, h - c, w, h), (0.0, 0.0, c, h), (w - c, 0.0, w, h))


# --------------------------------------------------------------------------- free space


def in_free(xy: FloatArray, free: tuple[Rect, ...], margin: float = 0.0) -> np.ndarray:
    """Whether each point (N, 2) lies in some rectangle shrunk by ``margin``: (N,) bool."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    ok = np.zeros(len(xy), dtype=bool)
    for x0, y0, x1, y1 in free:
        ok |= (
            (xy[:, 0] >= x0 + margin)
            & (xy[:, 0] <= x1 - margin)
            & (xy[:, 1] >= y0 + margin)
            & (xy[:, 1] <= y1 - margin)
        )
    return ok


def _uniform_free(
    free: tuple[Rect, ...], rng: np.random.Generator, margin: float
) -> tuple[float, float]:
    """A point uniform over the free space shrunk by ``margin`` (rejection from the box)."""
    x0, y0, x1, y1 = (
        min(r[0] for r in free),
        min(r[1] for r in free),
        max(r[2] for r in free),
        max(r[3] for r in free),
    )
    for _ in range(100_000):
        p = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        if in_free(p, free, margin)[0]:
            return float(p[0]), float(p[1])
    raise RuntimeError("free space too small to sample")


def _in_rect(p: tuple[float, float], r: Rect, margin: float) -> bool:
    return r[0] + margin <= p[0] <= r[2] - margin and r[1] + margin <= p[1] <= r[3] - margin


def _point_in(r: Rect, rng: np.random.Generator, margin: float) -> tuple[float, float]:
    return (
        float(rng.uniform(r[0] + margin, r[2] - margin)),
        float(rng.uniform(r[1] + margin, r[3] - margin)),
    )


def _overlap(a: Rect, b: Rect) -> Rect | None:
    r = (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3]))
    return r if r[2] - r[0] > 2 * WAYPOINT_MARGIN and r[3] - r[1] > 2 * WAYPOINT_MARGIN else None


# --------------------------------------------------------------------------- landmarks


def landmark_positions(spec: WorldSpec, rng: np.random.Generator) -> FloatArray:
    """(L, 3) landmark positions of the spec's layout (see the module docstring)."""
    free, n = spec.free, spec.n_landmarks
    layout = spec.landmark_layout
    inset = 0.2
    if layout == "clustered":
        centres = [_uniform_free(free, rng, 1.0) for _ in range(int(rng.integers(2, 6)))]
        sds = rng.uniform(0.6, 1.5, len(centres))

        def candidate() -> tuple[float, float]:
            k = int(rng.integers(len(centres)))
            return (
                centres[k][0] + sds[k] * float(rng.standard_normal()),
                centres[k][1] + sds[k] * float(rng.standard_normal()),
            )
    elif layout == "walls":

        def candidate() -> tuple[float, float]:
            r = free[int(rng.integers(len(free)))]
            side = int(rng.integers(4))
            d = float(rng.uniform(0.2, 0.5))
            t = float(rng.random())
            x = r[0] + t * (r[2] - r[0]) if side < 2 else (r[0] + d if side == 2 else r[2] - d)
            y = r[1] + t * (r[3] - r[1]) if side >= 2 else (r[1] + d if side == 0 else r[3] - d)
            return x, y
    elif layout == "sparse":
        bx = np.asarray(spec.room)
        centre = np.array([(bx[0] + bx[2]) / 2, (bx[1] + bx[3]) / 2])
        phi = float(rng.uniform(-math.pi, math.pi))
        normal = np.array([math.cos(phi), math.sin(phi)])

        def candidate() -> tuple[float, float]:
            while True:
                p = _uniform_free(free, rng, inset)
                if float((np.array(p) - centre) @ normal) > 0.0:
                    return p
    else:  # uniform, and the first half of a symmetric layout

        def candidate() -> tuple[float, float]:
            return _uniform_free(free, rng, inset)

    target = n // 2 if layout == "symmetric" else n
    xy: list[tuple[float, float]] = []
    tries = 0
    while len(xy) < target:
        tries += 1
        if tries > 200_000:
            raise RuntimeError(f"cannot place {n} landmarks ({layout}) in {spec.shape} room")
        p = candidate()
        if not in_free(np.array(p), free, 0.1)[0]:
            continue
        pts = xy if layout != "symmetric" else xy + [_mirror(q, spec.room) for q in xy]
        if layout == "symmetric":
            m = _mirror(p, spec.room)
            if math.dist(p, m) < MIN_LANDMARK_SPACING:
                continue
        if pts and min(math.dist(p, q) for q in pts) < MIN_LANDMARK_SPACING:
            continue
        xy.append(p)
    if layout == "symmetric":
        xy = xy + [_mirror(q, spec.room) for q in xy]
    z = rng.uniform(0.3, 2.5, len(xy))
    return np.column_stack([np.asarray(xy, dtype=np.float64).reshape(-1, 2), z])


def _mirror(p: tuple[float, float], room: Rect) -> tuple[float, float]:
    """``p`` rotated 180 deg about the room's centre."""
    return (room[0] + room[2] - p[0], room[1] + room[3] - p[1])


def appearance_of(spec: WorldSpec) -> np.ndarray | None:
    """Appearance class of each landmark (L,), or None when every landmark looks unique:
    in a symmetric world landmark i and its mirror i + L/2 look the same."""
    if not spec.aliasing:
        return None
    half = spec.n_landmarks // 2
    return np.concatenate([np.arange(half), np.arange(half)]).astype(np.int64)


# --------------------------------------------------------------------------- trajectory

Action = tuple[str, float, float]
"""("goto", x, y) | ("stop", seconds, 0) | ("spin", radians, 0)."""


def plan(spec: WorldSpec, rng: np.random.Generator) -> tuple[list[Action], bool]:
    """The robot's program and whether it repeats (a loop): legs always within one rect."""
    free = spec.free
    m = WAYPOINT_MARGIN
    needed = spec.speed * spec.dt * spec.n_steps * 1.3 + 20.0
    rect = int(rng.integers(len(free)))
    here = _point_in(free[rect], rng, m)
    points = [here]

    def next_point() -> None:
        nonlocal rect, here
        neighbours = [j for j in range(len(free)) if j != rect and _overlap(free[rect], free[j])]
        if neighbours and rng.random() < 0.5:
            j = int(rng.choice(neighbours))
            ov = _overlap(free[rect], free[j])
            assert ov is not None
            points.append(_point_in(ov, rng, m))
            rect = j
        here = _point_in(free[rect], rng, m)
        if math.dist(here, points[-1]) < 1.0:
            return
        points.append(here)

    if spec.trajectory == "loop":
        for _ in range(int(rng.integers(4, 8)) - 1):
            next_point()
        if len(free) > 1:  # out and back keeps every leg inside one rectangle
            points = points + points[-2:0:-1]
        actions: list[Action] = [("goto", x, y) for x, y in points]
        return actions, True
    length = 0.0
    actions = [("goto", *points[0])]
    while length < needed:
        before = len(points)
        next_point()
        for p in points[before:]:
            length += math.dist(p, (actions[-1][1], actions[-1][2]))
            actions.append(("goto", p[0], p[1]))
            if spec.trajectory == "stops" and rng.random() < 0.3:
                if rng.random() < 0.5:
                    actions.append(("stop", float(rng.uniform(2.0, 6.0)), 0.0))
                else:
                    sign = 1.0 if rng.random() < 0.5 else -1.0
                    actions.append(("spin", sign * float(rng.uniform(math.pi, 3 * math.pi)), 0.0))
    return actions, False


def drive_program(
    spec: WorldSpec, actions: list[Action], repeat: bool, rng: np.random.Generator
) -> tuple[FloatArray, FloatArray]:
    """True poses (n, 3) and driven robot-frame increments (n, 3) (row 0 zeros), as
    :func:`clients.sim.trajectory.drive` defines them (a kidnap step's increment is the
    motion driven, not the jump)."""
    n, dt, v = spec.n_steps, spec.dt, spec.speed
    x, y = actions[0][1], actions[0][2]
    first_goto = next(a for a in actions[1:] if a[0] == "goto")
    theta = math.atan2(first_goto[2] - y, first_goto[1] - x)
    poses = np.empty((n, 3))
    driven = np.empty((n, 3))
    poses[0] = driven[0] = (x, y, theta)
    kidnaps = set(spec.kidnap_steps)
    i = 1  # the current action
    left = 0.0  # time or angle left in a stop or spin
    started = False
    for k in range(1, n):
        if i >= len(actions):
            if not repeat:
                raise RuntimeError("the program ended before n_steps")
            i = 0
        kind, a, b = actions[i]
        lin, omega = 0.0, 0.0
        if kind == "goto" and math.hypot(a - x, b - y) < WAYPOINT_TOLERANCE:
            i += 1
            if i >= len(actions) and repeat:
                i = 0
            kind, a, b = actions[min(i, len(actions) - 1)]
        if kind == "goto":
            err = wrap_scalar(math.atan2(b - y, a - x) - theta)
            omega = max(-MAX_TURN_RATE, min(MAX_TURN_RATE, HEADING_GAIN * err))
            lin = v * max(0.0, math.cos(err))  # slow down to turn: no wide U-turns
        else:
            if not started:
                left, started = (a if kind == "stop" else abs(a)), True
            if kind == "spin":
                omega = math.copysign(SPIN_RATE, a)
                left -= SPIN_RATE * dt
            else:
                left -= dt
            if left <= 0.0:
                i += 1
                started = False
        if abs(omega) > 1e-12:
            t2 = theta + omega * dt
            x += lin / omega * (math.sin(t2) - math.sin(theta))
            y -= lin / omega * (math.cos(t2) - math.cos(theta))
            theta = wrap_scalar(t2)
        else:
            x += lin * dt * math.cos(theta)
            y += lin * dt * math.sin(theta)
        driven[k] = (x, y, theta)
        if k in kidnaps:
            x, y, theta = _kidnap_pose(spec, actions, i, rng)
        poses[k] = (x, y, theta)
    increments = np.zeros((n, 3))
    increments[1:] = relative_pose(poses[:-1], driven[1:])
    return poses, increments


def _kidnap_pose(
    spec: WorldSpec, actions: list[Action], i: int, rng: np.random.Generator
) -> tuple[float, float, float]:
    """A random pose in a rectangle that holds the next waypoint (so the leg stays in free
    space), >= 1 m from it, heading uniform."""
    nxt = next((a for a in actions[i:] if a[0] == "goto"), actions[0])
    target = (nxt[1], nxt[2])
    rects = [r for r in spec.free if _in_rect(target, r, 0.0)] or list(spec.free)
    for _ in range(10_000):
        r = rects[int(rng.integers(len(rects)))]
        p = _point_in(r, rng, WAYPOINT_MARGIN)
        if math.dist(p, target) >= 1.0:
            return p[0], p[1], float(rng.uniform(-math.pi, math.pi))
    raise RuntimeError("no free kidnap pose")


# --------------------------------------------------------------------------- beacons


BEACON_PATH_M = 50.0
"""Beacons laid out along the path sit on its first this many metres of legs (a prefix
that does not change with ``n_steps``)."""


def beacon_positions(
    spec: WorldSpec, actions: list[Action], rng: np.random.Generator
) -> FloatArray:
    """(B, 2) beacon positions: along the planned legs, uniform, or at rectangle corners."""
    b = spec.n_beacons
    out: list[tuple[float, float]] = []
    legs = np.array([(a[1], a[2]) for a in actions if a[0] == "goto"], dtype=np.float64)
    if b and spec.beacon_at_start:
        out.append((float(legs[0, 0]), float(legs[0, 1])))
    if spec.beacon_layout == "path":
        s = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(legs, axis=0).T))))
        at = rng.uniform(0.0, min(float(s[-1]), BEACON_PATH_M), 4 * b + 1)
        candidates = [
            (float(np.interp(t, s, legs[:, 0])), float(np.interp(t, s, legs[:, 1]))) for t in at
        ]
    elif spec.beacon_layout == "corners":
        corners = [
            (r[0] + 1.0 if sx == 0 else r[2] - 1.0, r[1] + 1.0 if sy == 0 else r[3] - 1.0)
            for r in spec.free
            for sx in (0, 1)
            for sy in (0, 1)
        ]
        order = rng.permutation(len(corners))
        candidates = [corners[j] for j in order] + [
            _uniform_free(spec.free, rng, 0.5) for _ in range(b)
        ]
    else:
        candidates = [_uniform_free(spec.free, rng, 0.5) for _ in range(b)]
    for p in candidates:
        if len(out) >= b:
            break
        if all(math.dist(p, q) > 0.5 for q in out):
            out.append(p)
    while len(out) < b:
        out.append(_uniform_free(spec.free, rng, 0.5))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def beacon_kinds(spec: WorldSpec, rng: np.random.Generator) -> tuple[str, ...]:
    if spec.beacon_kind == "mixed":
        return tuple(str(k) for k in rng.choice(("ir", "radio"), spec.n_beacons))
    return (spec.beacon_kind,) * spec.n_beacons


# --------------------------------------------------------------------------- the world


def sim_config(spec: WorldSpec) -> SimConfig:
    """The :class:`SimConfig` that carries the spec's sensor and fault figures to
    :mod:`clients.sim.sensors` (its layout fields are unused here)."""
    return SimConfig(
        room=spec.room,
        dt=spec.dt,
        n_steps=spec.n_steps,
        n_landmarks=spec.n_landmarks,
        n_beacons=spec.n_beacons,
        miss_rate=spec.miss_rate,
        false_rate=spec.false_rate,
        outlier_rate=spec.outlier_rate,
        dropout_rate=spec.dropout_rate,
        kidnap_wall_margin=WAYPOINT_MARGIN,
    )


def generate(spec: WorldSpec, noise_seed: int = 0) -> Scenario:
    """Simulate the world of ``spec``; ``noise_seed`` (>= 0) drives the sensor, odometry and
    kidnap draws (the layout and the program come from ``spec.seed`` alone)."""
    if isinstance(noise_seed, bool) or not isinstance(noise_seed, int) or noise_seed < 0:
        raise ValueError(f"noise seed must be a non-negative integer, got {noise_seed!r}")
    layout_rng, plan_rng, beacon_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence([spec.seed, 13]).spawn(3)
    )
    kidnap_rng, odo_rng, sensor_rng, det_rng, clutter_rng = (
        np.random.default_rng(s)
        for s in np.random.SeedSequence([noise_seed, spec.seed, 14]).spawn(5)
    )
    config = sim_config(spec)
    xyz = landmark_positions(spec, layout_rng)
    ids = np.arange(len(xyz), dtype=np.int64)
    actions, repeat = plan(spec, plan_rng)
    poses, increments = drive_program(spec, actions, repeat, kidnap_rng)
    bxy = beacon_positions(spec, actions, beacon_rng)
    beacons = Beacons(
        ids=tuple(f"b{i}" for i in range(spec.n_beacons)),
        xy=bxy,
        radius=np.asarray(spec.beacon_radius, dtype=np.float64).reshape(-1),
        kind=beacon_kinds(spec, beacon_rng),
    )
    observations = landmark_readings(poses, ids, xyz[:, :2], config, sensor_rng)
    detections = beacon_detections(poses, beacons, config, det_rng)
    fault = inject_fault(spec, xyz, ids, beacons, observations, poses, config)
    observations = _with_clutter(fault.observations, poses, xyz[:, :2], spec, config, clutter_rng)
    room = spec.room
    meta = {
        "layout": "generated",
        "generator": GENERATOR,
        "seed": noise_seed,
        "world_seed": spec.seed,
        "world": _spec_json(spec),
        "aliasing": spec.aliasing,
        "kidnap_steps": list(spec.kidnap_steps),
        "faults": [] if fault.record is None else [fault.record],
        "beacon_model": {
            "ir": {"miss_rate": spec.miss_rate, "false_rate": spec.false_rate},
            "radio": {
                "tx_power_dbm": config.tx_power_dbm,
                "path_loss_exponent": config.path_loss_exponent,
                "sigma_db": config.sigma_db,
            },
        },
        "sensor_faults": {
            "outlier_rate": spec.outlier_rate,
            "dropout_rate": spec.dropout_rate,
            "clutter_rate": spec.clutter_rate,
        },
        "longest_blind_s": longest_blind_stretch(observations, spec.n_steps) * spec.dt,
    }
    return Scenario(
        dt=spec.dt,
        n_steps=spec.n_steps,
        room=room,
        sensor=sensor_spec(config),
        odometry_noise=odometry_spec(config),
        landmarks=Landmarks(ids=ids, xyz=xyz, appearance=appearance_of(spec)),
        beacons=beacons,
        odometry=noisy_odometry(increments, config, odo_rng),
        observations=observations,
        detections=detections,
        groundtruth=GroundTruth(t=np.arange(spec.n_steps, dtype=np.float64) * spec.dt, poses=poses),
        meta=meta,
        map_landmarks=fault.map_landmarks,
        map_beacons=fault.map_beacons,
    )


# --------------------------------------------------------------------------- data faults


@dataclass(frozen=True, kw_only=True)
class InjectedFault:
    """What :func:`inject_fault` changed: the filter's map (None: the world's), the readings
    (misread ids) and the ``faults`` record of the scenario (None: the clean world)."""

    map_landmarks: Landmarks | None
    map_beacons: Beacons | None
    observations: Observations
    record: dict[str, Any] | None


def inject_fault(
    spec: WorldSpec,
    xyz: FloatArray,
    ids: np.ndarray,
    beacons: Beacons,
    observations: Observations,
    poses: FloatArray,
    config: SimConfig,
) -> InjectedFault:
    """Apply ``spec.fault`` to the world's map or readings (see the module docstring).

    Args:
        xyz: (L, 3) true landmark positions, world frame; ``ids`` (L,) their ids.
        beacons: the true beacons; ``beacon-off`` picks one whose scope the path enters.
        observations: the true readings (before clutter), sorted by step.
        poses: (n_steps, 3) true poses; a map fault picks landmarks truly in view from them
            at least :data:`FAULT_MIN_READINGS` times (so not the noise seed's dropouts).

    The record: ``kind``, and for a map fault ``landmarks`` (ids) or ``beacon`` (id) with
    ``world_xy`` and ``map_xy`` (rows in that order; a missing landmark has no map row) and,
    for ``map-missing``, ``readings`` (how many true readings name them); for ``id-burst``,
    ``bursts``: each ``start`` and ``end`` step (end exclusive) and its ``readings``, each
    ``step``, ``true_id`` and ``reported_id``. Drawn from a stream of the world seed alone
    (a kidnap's landing, which the noise seed draws, changes what is in view); which
    readings a burst misreads are those the run has in its window."""
    unchanged = InjectedFault(
        map_landmarks=None, map_beacons=None, observations=observations, record=None
    )
    if spec.fault is None:
        return unchanged
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, 15]))
    landmarks = Landmarks(ids=ids, xyz=xyz, appearance=appearance_of(spec))
    reads = _steps_in_view(poses, xyz[:, :2], config)
    seen = np.flatnonzero(reads >= FAULT_MIN_READINGS)
    if seen.size == 0:
        seen = np.flatnonzero(reads == reads.max())
    record: dict[str, Any] = {"kind": spec.fault}
    if spec.fault == "map-swap":
        a, b = _swap_pair(xyz, seen, rng)
        moved = xyz.copy()
        moved[[a, b], :2] = xyz[[b, a], :2]
        record.update(landmarks=[int(ids[a]), int(ids[b])])
        record.update(world_xy=xyz[[a, b], :2].tolist(), map_xy=moved[[a, b], :2].tolist())
        return replace(unchanged, map_landmarks=replace(landmarks, xyz=moved), record=record)
    if spec.fault == "map-moved":
        a = int(rng.choice(seen))
        d = float(rng.uniform(1.0, 2.0))
        moved = xyz.copy()
        moved[a, :2] = _offset_in_free(spec, xyz[a, :2], d, rng)
        record.update(landmarks=[int(ids[a])], offset_m=d)
        record.update(world_xy=[xyz[a, :2].tolist()], map_xy=[moved[a, :2].tolist()])
        return replace(unchanged, map_landmarks=replace(landmarks, xyz=moved), record=record)
    if spec.fault == "map-missing":
        k = min(int(rng.integers(1, 3)), seen.size)
        gone = np.sort(rng.choice(seen, k, replace=False))
        keep = np.setdiff1d(np.arange(len(ids)), gone)
        app = landmarks.appearance
        record.update(landmarks=ids[gone].tolist(), world_xy=xyz[gone, :2].tolist(), map_xy=[])
        record["readings"] = int(np.isin(observations.landmark_id, ids[gone]).sum())
        kept = Landmarks(
            ids=ids[keep], xyz=xyz[keep], appearance=None if app is None else app[keep]
        )
        return replace(unchanged, map_landmarks=kept, record=record)
    if spec.fault == "beacon-off":
        near = np.hypot(*(poses[:, None, :2] - beacons.xy[None, :, :]).T).min(axis=1)
        entered = np.flatnonzero(near <= beacons.radius)  # the robot enters its scope
        j = int(rng.choice(entered if entered.size else np.arange(len(beacons.ids))))
        bid = beacons.ids[j]
        xy = beacons.xy.copy()
        xy[j] = _offset_in_free(spec, beacons.xy[j], BEACON_OFF_M, rng)
        record.update(beacon=bid, offset_m=BEACON_OFF_M)
        record.update(world_xy=[beacons.xy[j].tolist()], map_xy=[xy[j].tolist()])
        return replace(unchanged, map_beacons=replace(beacons, xy=xy), record=record)
    assert spec.fault == "id-burst"
    observations, bursts = _misread_bursts(spec, ids, observations, rng)
    record["bursts"] = bursts
    return replace(unchanged, observations=observations, record=record)


def _steps_in_view(poses: FloatArray, landmark_xy: FloatArray, config: SimConfig) -> np.ndarray:
    """(L,) the number of poses (n, 3) each landmark (L, 2) is in the sensor's view from."""
    g = landmark_xy[None, :, :] - poses[:, None, :2]
    r = np.hypot(g[..., 0], g[..., 1])
    b = wrap_angle(np.arctan2(g[..., 1], g[..., 0]) - poses[:, 2:3])
    half = math.radians(config.fov_deg) / 2.0
    view = (r >= config.min_range) & (r <= config.max_range) & (np.abs(b) <= half)
    return view.sum(axis=0)


BEACON_OFF_M = 1.0
"""How far the ``beacon-off`` fault registers its beacon from the true position (m)."""


def _offset_in_free(
    spec: WorldSpec, xy: FloatArray, d: float, rng: np.random.Generator
) -> FloatArray:
    """(2,) ``xy`` moved ``d`` m in a uniform direction that keeps it in free space (if one
    of 100 draws does; else the last)."""
    for _ in range(100):
        phi = float(rng.uniform(-math.pi, math.pi))
        out = xy + d * np.array([math.cos(phi), math.sin(phi)])
        if in_free(out, spec.free, 0.0)[0]:
            break
    return out


def _swap_pair(xyz: FloatArray, seen: np.ndarray, rng: np.random.Generator) -> tuple[int, int]:
    """Two landmarks, the first read often, the second too if one is 1 m or more away (else
    any such landmark): a swap that moves both by at least 1 m."""
    for a in rng.permutation(seen).tolist():
        d = np.hypot(*(xyz[:, :2] - xyz[a, :2]).T)
        for pool in (np.intersect1d(seen, np.flatnonzero(d >= 1.0)), np.flatnonzero(d >= 1.0)):
            if pool.size:
                return int(a), int(rng.choice(pool))
    raise RuntimeError("no two landmarks 1 m apart to swap")


def _misread_bursts(
    spec: WorldSpec, ids: np.ndarray, obs: Observations, rng: np.random.Generator
) -> tuple[Observations, list[dict[str, Any]]]:
    """``obs`` with 2-4 bursts of misread ids (see :func:`inject_fault`), and their records."""
    window = max(1, round(BURST_S / spec.dt))
    n = spec.n_steps
    steps_with = np.unique(obs.step[(obs.step >= n // 10) & (obs.step < 9 * n // 10 - window)])
    wanted = int(rng.integers(2, 5))
    starts: list[int] = []
    for k in rng.permutation(steps_with).tolist():
        if len(starts) == wanted:
            break
        if all(abs(k - s) >= 2 * window for s in starts):
            starts.append(int(k))
    lids = obs.landmark_id.copy()
    bursts: list[dict[str, Any]] = []
    for start in sorted(starts):
        rows = np.flatnonzero((obs.step >= start) & (obs.step < start + window))
        m = min(int(rng.integers(3, BURST_MAX_MISREADS + 1)), rows.size)
        readings = []
        for row in np.sort(rng.choice(rows, m, replace=False)).tolist():
            step = int(obs.step[row])
            at_step = lids[obs.step == step]
            others = np.setdiff1d(ids, at_step)  # not a landmark read at that step
            if others.size == 0:
                continue
            true_id, reported = int(lids[row]), int(rng.choice(others))
            lids[row] = reported
            readings.append({"step": step, "true_id": true_id, "reported_id": reported})
        bursts.append({"start": start, "end": start + window, "readings": readings})
    return replace(obs, landmark_id=lids), bursts


def _with_clutter(
    obs: Observations,
    poses: FloatArray,
    landmark_xy: FloatArray,
    spec: WorldSpec,
    config: SimConfig,
    rng: np.random.Generator,
) -> Observations:
    """``obs`` plus Poisson(clutter_rate) false readings per step, each naming a landmark
    that is out of view at a uniform range and bearing in the field of view."""
    n = spec.n_steps
    counts = rng.poisson(spec.clutter_rate, n)
    steps = np.repeat(np.arange(n), counts)
    m = len(steps)
    if m == 0 or len(landmark_xy) == 0:
        return obs
    half = math.radians(config.fov_deg) / 2.0
    lm = rng.integers(0, len(landmark_xy), m)
    r = rng.uniform(config.min_range, config.max_range, m)
    b = rng.uniform(-half, half, m)
    # keep only clutter naming a landmark that is not in view (else it is an outlier)
    g = landmark_xy[lm] - poses[steps, :2]
    true_r = np.hypot(g[:, 0], g[:, 1])
    true_b = wrap_angle(np.arctan2(g[:, 1], g[:, 0]) - poses[steps, 2])
    hidden = (true_r > config.max_range) | (np.abs(true_b) > half)
    step = np.concatenate([obs.step, steps[hidden]])
    order = np.argsort(step, kind="stable")
    return Observations(
        step=step[order].astype(np.int64),
        landmark_id=np.concatenate([obs.landmark_id, lm[hidden]])[order].astype(np.int64),
        range=np.concatenate([obs.range, r[hidden]])[order],
        bearing=np.concatenate([obs.bearing, b[hidden]])[order],
    )


def longest_blind_stretch(obs: Observations, n_steps: int) -> int:
    """The longest run of consecutive steps with no landmark reading at all."""
    seen = np.zeros(n_steps + 2, dtype=bool)
    seen[0] = seen[-1] = True  # sentinels: a blind run may start or end the run
    seen[obs.step + 1] = True
    return int(np.diff(np.flatnonzero(seen)).max()) - 1


def _spec_json(spec: WorldSpec) -> dict[str, Any]:
    out = asdict(spec)
    out["free"] = [list(r) for r in spec.free]
    out["beacon_radius"] = list(spec.beacon_radius)
    out["kidnap_steps"] = list(spec.kidnap_steps)
    out["description"] = spec.describe()
    return out


def with_fault(spec: WorldSpec, fault: str | None) -> WorldSpec:
    """``spec`` with the data fault ``fault`` (one of :data:`FAULTS`; None: the clean world)."""
    if fault is not None and fault not in FAULTS:
        raise ValueError(f"fault must be one of {FAULTS}, got {fault!r}")
    if fault == "beacon-off" and spec.n_beacons == 0:
        raise ValueError(f"world {spec.seed} has no beacon to register off its position")
    return replace(spec, fault=fault)


def with_kidnap(spec: WorldSpec, step: int) -> WorldSpec:
    """``spec`` kidnapped at ``step`` (1 <= step < n_steps)."""
    if not 1 <= step < spec.n_steps:
        raise ValueError(f"kidnap step {step} outside [1, {spec.n_steps})")
    return replace(spec, kidnap_steps=(step,))


__all__ = [
    "FAULTS",
    "InjectedFault",
    "WorldSpec",
    "appearance_of",
    "draw_world",
    "generate",
    "in_free",
    "inject_fault",
    "longest_blind_stretch",
    "with_fault",
    "with_kidnap",
]
