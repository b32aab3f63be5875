"""Simulated robots on the bus (``beaconloc robot``, ``beaconloc robots``, ``beaconloc kidnap``).

Each robot is a :class:`clients.sim.live.LiveRobot` in the simulator's world and publishes,
at every step of ``dt`` (0.1 s) and in this order, on ``<prefix>/robot/<id>/...``:
``odom`` (:class:`Odometry`), ``landmarks`` (:class:`LandmarkObservations`), ``beacons``
(:class:`BeaconObservations`, an empty list when none is detected) and ``truth``
(:class:`Truth`). Message time is ``t = t0 + n * dt`` with ``t0`` the Unix time at start and
``n`` the tick count (sim seconds: a restart never goes back in time; at ``rate`` r the
robot clock runs r times faster than the wall clock). With ``--camera`` each robot also
renders its RGB-D camera at ``--camera-rate`` (2 Hz: every 5th step; robot i's frames are
offset by i steps so that robots do not render in the same tick), runs the SIFT front end
(:mod:`clients.camera`) and publishes ``features`` (:class:`VisualFeatures`, robot-frame
points and uint8 descriptors) after ``beacons``, before ``truth``, at that step's time. A
frame costs about 30 ms of the loop's thread (render + extract, ``beaconloc bench camera``).
With ``--lidar`` (off by default) each robot also scans the walls of its room with a
ray-cast 2-D lidar (:mod:`clients.sim.lidar`; ``--lidar-beams`` beams over a full turn, up
to 12 m, with range noise, dropouts and ``--lidar-people`` people walking about that the
map does not hold) at ``--lidar-rate`` (10 Hz: every step) and publishes ``scan``
(:class:`LaserScan`) after ``landmarks`` (or ``features``), before ``beacons``, at that
step's time; the server does not subscribe to it yet. A 360-beam scan costs about 0.5 ms.
``seq`` counts from 0 per robot and topic. While running each robot holds the liveliness
token ``<prefix>/robot/<id>/alive`` and obeys :class:`RobotCommand` messages on
``<prefix>/robot/<id>/cmd`` (kind ``kidnap``: teleport at the next step to (x, y, theta),
or to a random free pose when all three are omitted).

One file over 500 lines on purpose: three commands (robot, robots, kidnap) over one robot
loop and its publisher."""

from __future__ import annotations

import argparse
import logging
import math
import queue
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import zenoh

from clients.sim.config import BEACON_KINDS, DEMO_ROUTES, SimConfig
from clients.sim.lidar import Lidar, LidarSpec, LiveLidar, draw_clutter, lidar_rng, scan_period
from clients.sim.live import LiveRobot, LiveStep
from clients.sim.walls import box_world
from clients.transport import (
    Publisher,
    SessionAborted,
    Ticker,
    add_connect_arguments,
    close_quietly,
    connect_endpoints,
    has_subscribers,
    open_session,
    payload_bytes,
    stop_on_signals,
)
from server.protocol.keys import DEFAULT_PREFIX, Keys, check_id
from server.protocol.messages import (
    MAX_FEATURES,
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    ProtocolError,
    RobotCommand,
    Truth,
    decode,
    f64,
    i64,
)

if TYPE_CHECKING:  # OpenCV is loaded only when robots have a camera
    from clients.camera.live import LiveCamera
    from clients.camera.render import Lighting

log = logging.getLogger(__name__)

SPREAD_STEPS = 37
SPREAD_CYCLE = 370
"""Robot i starts (i * SPREAD_STEPS) % SPREAD_CYCLE steps into the loop (bounded start-up)."""
ROUTES: dict[str, tuple[tuple[tuple[float, float], ...], ...] | None] = {
    "paper": None,
    "demo": DEMO_ROUTES,
}
"""``robots --routes``: ``paper``, every robot drives the world's loop, robot i
(i * SPREAD_STEPS) % SPREAD_CYCLE steps in; ``demo``, robot i drives route i % 3 of
:data:`~clients.sim.config.DEMO_ROUTES` from that route's start (robots sharing a route
spread along it the same way)."""
PHASE_GROUPS = 10
"""Slots per tick over which the robots' messages are spread."""
"""Robot i (0-based) starts i * 37 steps (3.7 s) into the loop, so robots are spread out."""

MAX_BURST = 3
"""A late loop runs at most this many missed ticks back to back, then skips ahead."""

Pose = tuple[float, float, float]


@dataclass(frozen=True, kw_only=True)
class RobotCamera:
    """The robots' camera: frames at ``rate_hz``, ``dark_regions`` (xmin, ymin, xmax, ymax,
    gain) in the world, the textured scene of ``scene_seed``, at most ``max_features``
    features per frame."""

    rate_hz: float = 2.0
    dark_regions: tuple[tuple[float, float, float, float, float], ...] = ()
    scene_seed: int = 0
    max_features: int = 150


@dataclass(frozen=True, kw_only=True)
class RobotLidar:
    """The robots' lidar: ``beams`` over a full turn at ``rate_hz`` (at most one scan a
    step), ``people`` people and ``boxes`` moved boxes (neither on the map) placed from
    ``clutter_seed`` in the robots' room, the same for every robot."""

    rate_hz: float = 10.0
    beams: int = 360
    people: int = 2
    boxes: int = 0
    clutter_seed: int = 0


@dataclass
class RunStats:
    """What :func:`run_robots` did: ticks run, late ticks, ticks dropped, commands obeyed
    and commands rejected (malformed, or for a robot not run here)."""

    ticks: int = 0
    overruns: int = 0
    skipped: int = 0
    commands: int = 0
    rejected: int = 0
    per_robot_steps: dict[str, int] = field(default_factory=dict)


def world_config(
    *, n_landmarks: int = 20, n_beacons: int = 6, beacon_kind: str = "ir"
) -> SimConfig:
    """The :class:`SimConfig` of the robots' world: the paper layout with these counts
    (the same world as ``beaconloc simulate --landmarks N --beacons B --beacon-kind K``)."""
    return SimConfig(n_landmarks=n_landmarks, n_beacons=n_beacons, beacon_kind=beacon_kind)


def command_pose(command: RobotCommand) -> Pose | None:
    """The target of a kidnap command: (x, y, theta), or None for a random free pose.

    Raises ValueError unless x, y and theta are all given (finite) or all omitted.
    """
    values = (command.x, command.y, command.theta)
    if all(v is None for v in values):
        return None
    if any(v is None for v in values):
        raise ValueError("a kidnap command needs all of x, y, theta or none of them")
    x, y, theta = (float(v) for v in values if v is not None)
    if not all(math.isfinite(v) for v in (x, y, theta)):
        raise ValueError("kidnap x, y, theta must be finite")
    return (x, y, theta)


class _Outlet:
    """Publishes one robot's streams, with its own per-topic seq counters."""

    def __init__(
        self, robot_id: str, keys: Keys, publisher: Publisher, *, camera: bool = False
    ) -> None:
        self.robot_id = robot_id
        self.camera = camera
        self._publisher = publisher
        self._keys = {
            topic: keys.robot(robot_id, topic)
            for topic in ("odom", "landmarks", "beacons", "features", "scan", "truth")
        }
        self._seq = dict.fromkeys(self._keys, 0)

    def _next(self, topic: str) -> int:
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        return seq

    def publish(self, step: LiveStep, t: float) -> None:
        """Publish ``step`` with message time ``t`` (s): odom; then the landmark readings
        with ids (a robot without a camera) or the camera's features when the step has a
        frame (a robot with one: it has no id oracle); then the lidar's scan when the step
        has one; then beacons, then truth. Features and scans go before the beacons of
        their step, so the server, which applies a step once its beacons are in, always has
        them (one session keeps its publications in order)."""
        rid, put = self.robot_id, self._publisher.put
        dx, dy, dtheta = (float(v) for v in step.odometry)
        put(
            self._keys["odom"],
            Odometry(robot_id=rid, seq=self._next("odom"), t=t, dx=dx, dy=dy, dtheta=dtheta),
        )
        if not self.camera:
            put(
                self._keys["landmarks"],
                LandmarkObservations(
                    robot_id=rid,
                    seq=self._next("landmarks"),
                    t=t,
                    ids=i64(step.landmark_ids),
                    ranges=f64(step.ranges),
                    bearings=f64(step.bearings),
                ),
            )
        if step.features is not None:
            from clients.camera.live import features_message

            put(
                self._keys["features"],
                features_message(step.features, robot_id=rid, seq=self._next("features"), t=t),
            )
        if step.scan is not None:
            put(
                self._keys["scan"],
                step.scan.message(robot_id=rid, seq=self._next("scan"), t=t),
            )
        put(
            self._keys["beacons"],
            BeaconObservations(
                robot_id=rid,
                seq=self._next("beacons"),
                t=t,
                ids=list(step.beacon_ids),
                rssi=f64(step.rssi),
            ),
        )
        x, y, theta = (float(v) for v in step.true_pose)
        put(
            self._keys["truth"],
            Truth(robot_id=rid, seq=self._next("truth"), t=t, x=x, y=y, theta=theta),
        )


def run_robots(
    robot_ids: list[str],
    *,
    connect: list[str],
    prefix: str = DEFAULT_PREFIX,
    rate: float = 1.0,
    seed: int = 0,
    n_landmarks: int = 20,
    n_beacons: int = 6,
    beacon_kind: str = "ir",
    duration: float | None = None,
    stop: threading.Event | None = None,
    camera: RobotCamera | None = None,
    routes: Sequence[Sequence[tuple[float, float]]] | None = None,
    lidar: RobotLidar | None = None,
) -> RunStats:
    """Run simulated robots on the bus until stopped; return what happened.

    One Zenoh session (waiting for the router at ``connect``), one :class:`LiveRobot` per id:
    robot i uses noise seed ``seed + i`` and starts ``(i * SPREAD_STEPS) % SPREAD_CYCLE``
    steps into the loop. A single loop ticks every ``dt / rate`` wall seconds (``rate`` 2.0
    runs twice as fast as real time) and publishes every robot's step, the robots spread
    over the tick in PHASE_GROUPS slots (see the module docstring).
    Stops when ``stop`` is set, after ``duration`` wall seconds, or on SIGINT/SIGTERM (when
    called from the main thread); then undeclares the tokens and closes the session.
    ``camera``: give every robot an RGB-D camera (see the module docstring). ``routes``:
    robot i drives ``routes[i % len(routes)]`` (waypoints, m, world frame) from its start,
    robots sharing a route ``(i // len(routes)) * SPREAD_STEPS`` steps apart (None: every
    robot the world's loop, as above); not with a camera, whose scene is laid out clear of
    the world's loop only. ``lidar``: give every robot a lidar scanning the room's walls
    (see the module docstring; None, the default: no scans).
    Raises ValueError for invalid arguments (nothing is opened then).
    """
    ids = [check_id(r) for r in robot_ids]
    if not ids:
        raise ValueError("no robot ids")
    if len(set(ids)) != len(ids):
        raise ValueError(f"robot ids must be unique: {ids}")
    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"rate must be a positive number, got {rate!r}")
    if duration is not None and not duration >= 0:
        raise ValueError(f"duration must be >= 0 s, got {duration!r}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if routes is not None and camera is not None:
        raise ValueError("robots with a camera drive the world's loop (its scene is clear of it)")
    if routes is not None and not routes:
        raise ValueError("routes must not be empty")
    keys = Keys(prefix)
    config = world_config(n_landmarks=n_landmarks, n_beacons=n_beacons, beacon_kind=beacon_kind)
    cameras = _cameras(camera, config, seed, len(ids)) if camera is not None else None
    lidars = _lidars(lidar, config, seed, len(ids)) if lidar is not None else None
    robots: dict[str, LiveRobot] = {}
    for i, rid in enumerate(ids):
        if routes is None:
            robot, ahead = LiveRobot(config, seed + i), i
        else:
            route = routes[i % len(routes)]
            robot, ahead = LiveRobot(config, seed + i, route=route), i // len(routes)
        for _ in range((ahead * SPREAD_STEPS) % SPREAD_CYCLE):
            robot.step()
        if cameras is not None:  # attached after the fast-forward: no frames rendered for it
            robot.camera = cameras[i]
        if lidars is not None:  # the same: no scans drawn for the fast-forward
            robot.lidar = lidars[i]
        robots[rid] = robot

    stop = stop if stop is not None else threading.Event()
    stats = RunStats(per_robot_steps=dict.fromkeys(ids, 0))
    commands: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()

    def on_command(sample: zenoh.Sample) -> None:  # Zenoh thread: hand over, return
        commands.put((str(sample.key_expr), payload_bytes(sample)))

    with stop_on_signals(stop):
        try:
            session = open_session(connect, wait=True, stop=stop)
        except SessionAborted:
            return stats
        publisher = Publisher(session)
        tokens: list[zenoh.LivelinessToken] = []
        subscriber = None
        try:
            tokens = [session.liveliness().declare_token(keys.robot(rid, "alive")) for rid in ids]
            subscriber = session.declare_subscriber(keys.all_robots("cmd"), on_command)
            outlets = {
                rid: _Outlet(rid, keys, publisher, camera=cameras is not None) for rid in ids
            }
            ticker = Ticker(config.dt / rate, max_burst=MAX_BURST)
            t0 = time.time()
            start = time.monotonic()
            period = config.dt / rate
            groups = _phase_groups(ids)
            while ticker.wait(stop):
                tick_start = time.monotonic()
                if duration is not None and tick_start - start >= duration:
                    break
                _apply_commands(commands, robots, keys, stats)
                t = t0 + stats.ticks * config.dt
                # Independent robots are not synchronized: spread their messages over the
                # period in PHASE_GROUPS slots instead of publishing them in one burst.
                stopping = False
                for g, group in enumerate(groups):
                    if g and not stopping:  # a stop mid-tick still completes the tick
                        due = tick_start + g * period / len(groups)
                        stopping = stop.wait(max(0.0, due - time.monotonic()))
                    for rid in group:
                        outlets[rid].publish(robots[rid].step(), t)
                        stats.per_robot_steps[rid] += 1
                stats.ticks += 1
            stats.overruns, stats.skipped = ticker.overruns, ticker.skipped
        finally:
            close_quietly(subscriber, *tokens)
            publisher.close()
            close_quietly(session)
    return stats


def _cameras(camera: RobotCamera, config: SimConfig, seed: int, n: int) -> list[LiveCamera]:
    """One :class:`LiveCamera` per robot, sharing one scene; robot i: noise seed
    ``seed + i``, frames offset by i steps. ValueError if the camera options are invalid."""
    from clients.camera.live import LiveCamera, camera_rng
    from clients.camera.scene import make_scene

    every, lighting = _check_camera(camera, config.dt)
    scene = make_scene(camera.scene_seed, room=config.room, waypoints=config.waypoints)
    return [
        LiveCamera(
            scene,
            camera_rng(seed + i),
            frame_every=every,
            phase=i,
            lighting=lighting,
            max_features=camera.max_features,
        )
        for i in range(n)
    ]


def _lidars(lidar: RobotLidar, config: SimConfig, seed: int, n: int) -> list[LiveLidar]:
    """One :class:`LiveLidar` per robot in the room of ``config`` (its four walls), sharing
    its clutter; robot i: noise seed ``seed + i``, scans offset by i steps. ValueError if
    the lidar options are invalid."""
    every, spec = _check_lidar(lidar, config.dt)
    world = box_world(config.room)
    clutter = draw_clutter(
        world, np.random.default_rng(lidar.clutter_seed), n_people=lidar.people, n_boxes=lidar.boxes
    )
    scanner = Lidar(spec, world, clutter)
    return [LiveLidar(scanner, lidar_rng(seed + i), scan_every=every, phase=i) for i in range(n)]


def _check_lidar(lidar: RobotLidar, dt: float) -> tuple[int, LidarSpec]:
    """Steps between scans and the scanner of ``lidar``; ValueError if invalid."""
    if lidar.people < 0 or lidar.boxes < 0 or lidar.clutter_seed < 0:
        raise ValueError("lidar people, boxes and clutter seed must be >= 0")
    return scan_period(lidar.rate_hz, dt), LidarSpec(n_beams=lidar.beams)


def _check_camera(camera: RobotCamera, dt: float) -> tuple[int, Lighting]:
    """Steps between frames and the lighting of ``camera``; ValueError if invalid."""
    from clients.camera.live import frame_period
    from clients.camera.render import Lighting

    if camera.scene_seed < 0:
        raise ValueError(f"scene seed must be >= 0, got {camera.scene_seed}")
    if not 0 <= camera.max_features <= MAX_FEATURES:
        raise ValueError(f"max features must be in [0, {MAX_FEATURES}], got {camera.max_features}")
    return frame_period(camera.rate_hz, dt), Lighting.dark(camera.dark_regions)


def _phase_groups(ids: list[str]) -> list[list[str]]:
    """The robots in at most PHASE_GROUPS round-robin groups (one per slot of a tick)."""
    n = min(PHASE_GROUPS, len(ids))
    return [ids[g::n] for g in range(n)]


def _apply_commands(
    commands: queue.SimpleQueue[tuple[str, bytes]],
    robots: dict[str, LiveRobot],
    keys: Keys,
    stats: RunStats,
) -> None:
    """Apply the commands received since the last tick (on the loop's thread)."""
    while True:
        try:
            key, payload = commands.get_nowait()
        except queue.Empty:
            return
        parsed = keys.parse_robot(key)
        if parsed is None or parsed[0] not in robots:
            continue  # a command for a robot run elsewhere
        rid = parsed[0]
        try:
            command = decode(RobotCommand, payload)
            if command.robot_id != rid:
                raise ValueError(f"robot_id {command.robot_id!r} does not match the key {key!r}")
            if command.kind != "kidnap":
                raise ValueError(f"unknown command {command.kind!r}")
            robots[rid].kidnap(command_pose(command))
        except (ProtocolError, ValueError) as err:
            stats.rejected += 1
            log.warning("ignored command on %s: %s", key, err)
            continue
        stats.commands += 1


def send_kidnap(
    connect: list[str],
    robot_id: str,
    pose: tuple[float, float, float] | None = None,
    *,
    prefix: str = DEFAULT_PREFIX,
    wait_for_robot: float = 2.0,
) -> bool:
    """Publish a kidnap :class:`RobotCommand` to ``robot_id``: to ``pose`` (x m, y m,
    theta rad, world frame), or to a random free pose when None.

    Fails at once (``zenoh.ZError``) if no router is reachable at ``connect``. Waits up to
    ``wait_for_robot`` s for the robot: its liveliness token and a subscriber of its ``cmd``
    key. Returns whether the robot is alive (the command is sent either way).
    """
    keys = Keys(prefix)
    key = keys.robot(robot_id, "cmd")
    x, y, theta = pose if pose is not None else (None, None, None)
    command = RobotCommand(
        robot_id=robot_id, seq=0, t=time.time(), kind="kidnap", x=x, y=y, theta=theta
    )
    command_pose(command)  # validate before opening anything
    session = open_session(connect, wait=False)
    publisher = Publisher(session)
    try:
        zpub = publisher.declare(key, RobotCommand)
        deadline = time.monotonic() + wait_for_robot
        alive = robot_alive(session, keys, robot_id)
        while not (alive and has_subscribers(zpub)) and time.monotonic() < deadline:
            time.sleep(0.02)
            alive = alive or robot_alive(session, keys, robot_id)
        publisher.put(key, command)
        return alive
    finally:
        publisher.close()
        close_quietly(session)


def robot_alive(session: zenoh.Session, keys: Keys, robot_id: str, timeout: float = 1.0) -> bool:
    """Whether ``robot_id``'s liveliness token ``<prefix>/robot/<id>/alive`` is declared."""
    replies = session.liveliness().get(keys.robot(robot_id, "alive"), timeout=timeout)
    return any(reply.ok is not None for reply in replies)


# --------------------------------------------------------------------------- CLI


def _add_common_arguments(parser: argparse.ArgumentParser) -> None:
    defaults = SimConfig()
    add_connect_arguments(parser)
    parser.add_argument(
        "--rate",
        type=float,
        default=1.0,
        metavar="R",
        help="real-time multiplier (2.0: twice as fast as real time)",
    )
    parser.add_argument(
        "--seed", type=int, default=0, metavar="S", help="noise seed (robot i uses S + i)"
    )
    parser.add_argument(
        "--landmarks", type=int, default=defaults.n_landmarks, metavar="N", help="landmarks"
    )
    parser.add_argument(
        "--beacons", type=int, default=defaults.n_beacons, metavar="B", help="beacons"
    )
    parser.add_argument("--beacon-kind", choices=BEACON_KINDS, default=defaults.beacon_kind)
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S wall-clock seconds (default: run until Ctrl-C)",
    )
    cam = parser.add_argument_group("camera (RGB-D + SIFT features on robot/<id>/features)")
    cam.add_argument("--camera", action="store_true", help="render the camera, publish features")
    cam.add_argument(
        "--camera-rate", type=float, default=2.0, metavar="HZ", help="frames per sim second"
    )
    cam.add_argument(
        "--dark-region",
        action="append",
        default=[],
        metavar="XMIN,YMIN,XMAX,YMAX[,GAIN]",
        help="dim surfaces seen in this world rectangle (gain 0.08 by default); repeatable",
    )
    cam.add_argument("--scene-seed", type=int, default=0, metavar="S", help="textured scene seed")
    cam.add_argument(
        "--max-features", type=int, default=150, metavar="N", help="features per frame"
    )
    lid = parser.add_argument_group("lidar (2-D laser scans on robot/<id>/scan)")
    lid.add_argument("--lidar", action="store_true", help="scan the room's walls, publish scans")
    lid.add_argument(
        "--lidar-rate", type=float, default=10.0, metavar="HZ", help="scans per sim second"
    )
    lid.add_argument("--lidar-beams", type=int, default=360, metavar="N", help="beams per scan")
    lid.add_argument(
        "--lidar-people", type=int, default=2, metavar="N", help="people walking (not on the map)"
    )
    lid.add_argument(
        "--lidar-boxes", type=int, default=0, metavar="N", help="moved boxes (not on the map)"
    )


def _lidar_from_args(args: argparse.Namespace) -> RobotLidar | None:
    """The :class:`RobotLidar` of the options, None without ``--lidar``."""
    if not args.lidar:
        return None
    return RobotLidar(
        rate_hz=args.lidar_rate,
        beams=args.lidar_beams,
        people=args.lidar_people,
        boxes=args.lidar_boxes,
    )


def _camera_from_args(args: argparse.Namespace) -> RobotCamera | None:
    """The :class:`RobotCamera` of the options, None without ``--camera`` (ValueError)."""
    if not args.camera:
        if args.dark_region:
            raise ValueError("--dark-region needs --camera")
        return None
    from clients.sim.cli import parse_dark_region

    regions: Sequence[list[float]] = [parse_dark_region(r) for r in args.dark_region]
    return RobotCamera(
        rate_hz=args.camera_rate,
        dark_regions=tuple((r[0], r[1], r[2], r[3], r[4]) for r in regions),
        scene_seed=args.scene_seed,
        max_features=args.max_features,
    )


def add_robot_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``beaconloc robot``: one simulated robot."""
    parser.add_argument("--id", required=True, dest="robot_id", help="robot id")
    _add_common_arguments(parser)


def add_robots_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``beaconloc robots``: N simulated robots <id-prefix>1..<id-prefix>N."""
    parser.add_argument("--count", type=int, required=True, metavar="N", help="number of robots")
    parser.add_argument("--id-prefix", default="r", help="robot ids are <id-prefix>1..N")
    parser.add_argument(
        "--routes",
        choices=tuple(ROUTES),
        default="paper",
        help="paper: all drive the world's loop, one behind the other; demo: three routes "
        "across the room, each from its own start",
    )
    _add_common_arguments(parser)


def _run(ids: list[str], args: argparse.Namespace) -> int:
    connect = connect_endpoints(args.connect)
    try:
        for rid in ids:
            check_id(rid)
        Keys(args.prefix)
        config = world_config(
            n_landmarks=args.landmarks, n_beacons=args.beacons, beacon_kind=args.beacon_kind
        )
        camera = _camera_from_args(args)
        if camera is not None:
            _check_camera(camera, config.dt)  # before connecting
        lidar = _lidar_from_args(args)
        if lidar is not None:
            _check_lidar(lidar, config.dt)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"robots {', '.join(ids)} on {', '.join(connect)} under {args.prefix}/robot/ "
        f"at {args.rate}x real time (Ctrl-C to stop)",
        flush=True,
    )
    try:
        stats = run_robots(
            ids,
            connect=connect,
            prefix=args.prefix,
            rate=args.rate,
            seed=args.seed,
            n_landmarks=args.landmarks,
            n_beacons=args.beacons,
            beacon_kind=args.beacon_kind,
            duration=args.duration,
            camera=camera,
            routes=ROUTES[getattr(args, "routes", "paper")],
            lidar=lidar,
        )
    except (ValueError, zenoh.ZError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"stopped after {stats.ticks} steps per robot: {stats.overruns} late ticks, "
        f"{stats.skipped} skipped, {stats.commands} commands applied, {stats.rejected} rejected"
    )
    return 0


def run_robot(args: argparse.Namespace) -> int:
    """``beaconloc robot``: run one robot until Ctrl-C or ``--duration``; 2 on bad options."""
    return _run([args.robot_id], args)


def run_robots_cmd(args: argparse.Namespace) -> int:
    """``beaconloc robots``: run ``--count`` robots in one process; 2 on bad options."""
    if args.count < 1:
        print("error: --count must be >= 1", file=sys.stderr)
        return 2
    return _run([f"{args.id_prefix}{i}" for i in range(1, args.count + 1)], args)


def add_kidnap_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``beaconloc kidnap``: teleport a simulated robot."""
    parser.add_argument("--id", required=True, dest="robot_id", help="robot id")
    add_connect_arguments(parser)
    parser.add_argument("--x", type=float, default=None, help="target x, m (world frame)")
    parser.add_argument("--y", type=float, default=None, help="target y, m (world frame)")
    parser.add_argument(
        "--theta", type=float, default=None, help="target heading, rad (world frame)"
    )


def run_kidnap(args: argparse.Namespace) -> int:
    """``beaconloc kidnap``: send the command; 0 sent, 1 no robot listening, 2 error."""
    values = (args.x, args.y, args.theta)
    if any(v is None for v in values) and not all(v is None for v in values):
        print("error: give all of --x --y --theta, or none (random pose)", file=sys.stderr)
        return 2
    pose = None if args.x is None else (float(args.x), float(args.y), float(args.theta))
    try:
        matched = send_kidnap(
            connect_endpoints(args.connect), args.robot_id, pose, prefix=args.prefix
        )
    except (ValueError, zenoh.ZError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    target = "a random free pose" if pose is None else f"({pose[0]}, {pose[1]}, {pose[2]})"
    if not matched:
        print(f"warning: no robot {args.robot_id} is listening; sent anyway", file=sys.stderr)
        return 1
    print(f"kidnapped {args.robot_id} to {target}")
    return 0


__all__ = [
    "SPREAD_STEPS",
    "RobotCamera",
    "RobotLidar",
    "RunStats",
    "add_kidnap_arguments",
    "add_robot_arguments",
    "add_robots_arguments",
    "command_pose",
    "robot_alive",
    "run_kidnap",
    "run_robot",
    "run_robots",
    "run_robots_cmd",
    "send_kidnap",
    "world_config",
]
