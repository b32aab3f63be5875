"""The robot's true motion: a unicycle following the waypoint loop with a heading controller.

At every step k >= 1 the controller looks at pose k-1: if it is within ``waypoint_tolerance``
of the target waypoint the target advances (cyclically); then, with heading error e (target
bearing minus heading, wrapped), it applies v = ``speed`` and
omega = clip(``heading_gain`` * e, +-``max_turn_rate``) for one ``dt``, integrated exactly along
the arc, giving pose k. Pose 0 is the first waypoint, facing the second; the first target is
the second waypoint.
"""

from __future__ import annotations

import math

import numpy as np

from clients.sim.config import SimConfig
from clients.sim.geometry import FloatArray, relative_pose
from server.protocol.angles import wrap_scalar

Pose = tuple[float, float, float]


def start_pose(config: SimConfig) -> Pose:
    """(x, y, theta) at step 0: the first waypoint, facing the second."""
    (x0, y0), (x1, y1) = config.waypoints[0], config.waypoints[1]
    return (x0, y0, math.atan2(y1 - y0, x1 - x0))


def advance(config: SimConfig, pose: Pose, target: int) -> tuple[Pose, int]:
    """One controller step from ``pose`` toward waypoint index ``target``.

    Returns the next pose (theta wrapped) and the target index in force during the step.
    """
    x, y, theta = pose
    waypoints = config.waypoints
    tx, ty = waypoints[target]
    for _ in range(len(waypoints)):
        if math.hypot(tx - x, ty - y) >= config.waypoint_tolerance:
            break
        target = (target + 1) % len(waypoints)
        tx, ty = waypoints[target]
    error = wrap_scalar(math.atan2(ty - y, tx - x) - theta)
    omega = max(-config.max_turn_rate, min(config.max_turn_rate, config.heading_gain * error))
    v, dt = config.speed, config.dt
    if abs(omega) > 1e-12:
        theta_next = theta + omega * dt
        x += v / omega * (math.sin(theta_next) - math.sin(theta))
        y -= v / omega * (math.cos(theta_next) - math.cos(theta))
    else:
        theta_next = theta
        x += v * dt * math.cos(theta)
        y += v * dt * math.sin(theta)
    return (x, y, wrap_scalar(theta_next)), target


def first_lap(config: SimConfig) -> FloatArray:
    """Positions of the nominal (never kidnapped) trajectory over its first lap.

    From pose 0 to the last pose before the robot, back at the first waypoint, turns toward
    the second. Shape (m, 2), world frame. Independent of ``n_steps``.
    """
    waypoints = np.asarray(config.waypoints, dtype=np.float64)
    closed = np.vstack([waypoints, waypoints[:1]])
    perimeter = float(np.hypot(*np.diff(closed, axis=0).T).sum())
    max_steps = 10 * math.ceil(perimeter / (config.speed * config.dt)) + 10_000
    pose = start_pose(config)
    target = 1
    points = [pose[:2]]
    for _ in range(max_steps):
        previous = target
        pose, target = advance(config, pose, target)
        if previous == 0 and target != 0:
            return np.array(points, dtype=np.float64)
        points.append(pose[:2])
    raise RuntimeError("the waypoint controller does not close a lap")


def kidnap_pose(config: SimConfig, rng: np.random.Generator, target: tuple[float, float]) -> Pose:
    """A uniform random pose >= ``kidnap_wall_margin`` from the walls and
    >= ``kidnap_waypoint_clearance`` from ``target``, heading uniform in (-pi, pi]."""
    xmin, ymin, xmax, ymax = config.room
    m = config.kidnap_wall_margin
    for _ in range(10_000):
        x = float(rng.uniform(xmin + m, xmax - m))
        y = float(rng.uniform(ymin + m, ymax - m))
        theta = wrap_scalar(float(rng.uniform(-math.pi, math.pi)))
        if math.hypot(x - target[0], y - target[1]) >= config.kidnap_waypoint_clearance:
            return (x, y, theta)
    raise RuntimeError("no free kidnap pose found")


def drive(config: SimConfig, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """True poses and true robot-frame increments for ``config.n_steps`` steps.

    ``rng`` draws the kidnap poses only (unused without ``kidnap_steps``). Returns ``poses``,
    shape (n_steps, 3), world frame, theta wrapped; and ``increments``, shape (n_steps, 3),
    row 0 zeros, row k the motion from pose k-1 to pose k in the frame of pose k-1 -- except
    at a kidnap step k, where it is the motion the robot drove, not the jump.
    """
    n = config.n_steps
    kidnaps = set(config.kidnap_steps)
    poses = np.empty((n, 3), dtype=np.float64)
    driven = np.empty((n, 3), dtype=np.float64)  # pose k before any jump at step k
    pose = start_pose(config)
    poses[0] = driven[0] = pose
    target = 1
    for k in range(1, n):
        pose, target = advance(config, pose, target)
        driven[k] = pose
        if k in kidnaps:
            pose = kidnap_pose(config, rng, config.waypoints[target])
        poses[k] = pose
    increments = np.zeros((n, 3), dtype=np.float64)
    increments[1:] = relative_pose(poses[:-1], driven[1:])
    return poses, increments
