"""A simulated laser robot for the service's tests: a 6 m × 4 m room with pillars (the
simulator's walls, rasterized into the map's occupancy grid), a loop through it, and its
odometry and lidar scans as bus messages. Composition-layer code: it imports the
simulator (``clients``) and the server's store and protocol."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from clients.sim.lidar import Lidar, LidarSpec
from clients.sim.walls import WallWorld, box_walls, rasterize
from server.protocol.messages import LaserScan, Odometry
from server.store.base import GridRecord, MapRecord, Store

ROOM = (0.0, 0.0, 6.0, 4.0)
DT = 0.1
T0 = 1000.0
SPEC = LidarSpec(n_beams=180, range_max=8.0)


def world() -> WallWorld:
    """The room with two pillars and a stub of wall placed off every symmetry of it."""
    walls = np.vstack(
        [
            box_walls(ROOM),
            box_walls((1.2, 0.8, 1.8, 1.6)),
            box_walls((3.4, 3.0, 3.8, 3.4)),
            [[4.8, 0.0, 4.8, 1.0]],
        ]
    )
    return WallWorld(name="box", segments=walls, outline=ROOM, spaces=(ROOM,))


def grid_record(w: WallWorld) -> GridRecord:
    """The map's occupancy grid of ``w`` as the store holds it."""
    g = rasterize(w, resolution=0.05)
    h, wd = g.data.shape
    return GridRecord(
        width=wd,
        height=h,
        resolution=g.resolution,
        origin=g.origin,
        cells=np.ascontiguousarray(g.data, dtype=np.int8).tobytes(),
    )


def store_room_map(store: Store, map_id: str = "room", *, grid: bool = True) -> None:
    """Map ``map_id``: the room (declared), no landmarks, no beacons, and its grid."""
    store.create_map(MapRecord(id=map_id, name="laser room", room=ROOM))
    if grid:
        store.put_grid(map_id, grid_record(world()))


def truth(n: int) -> np.ndarray:
    """(n, 3) a loop about the room's centre at about 0.4 m/s, heading along the path."""
    t = np.arange(n) * DT
    w = 0.25
    x = 3.0 + 2.0 * np.cos(w * t)
    y = 2.0 + 1.2 * np.sin(w * t)
    theta = np.arctan2(1.2 * np.cos(w * t), -2.0 * np.sin(w * t))
    return np.column_stack([x, y, theta])


@dataclass(frozen=True)
class LaserRun:
    """A robot's run: its true poses (n, 3), the robot-frame odometry increments (n, 3)
    (row k: from pose k-1 to pose k, row 0 zeros) and its scans."""

    truth: np.ndarray
    odometry: np.ndarray
    scans: list[LaserScan]

    def t(self, k: int) -> float:
        return T0 + k * DT

    def odom_message(self, robot_id: str, k: int) -> Odometry:
        dx, dy, dth = (float(v) for v in self.odometry[k])
        return Odometry(robot_id=robot_id, seq=k, t=self.t(k), dx=dx, dy=dy, dtheta=dth)

    def scan_message(self, robot_id: str, k: int) -> LaserScan:
        m = self.scans[k]
        return LaserScan(
            robot_id=robot_id,
            seq=k,
            t=self.t(k),
            ranges=m.ranges,
            angle_min=m.angle_min,
            angle_increment=m.angle_increment,
            range_min=m.range_min,
            range_max=m.range_max,
            sensor_x=m.sensor_x,
            sensor_y=m.sensor_y,
            sensor_theta=m.sensor_theta,
        )


def laser_run(n: int = 300, seed: int = 11) -> LaserRun:
    """``n`` steps of the loop with odometry noise and the simulator's lidar."""
    rng = np.random.default_rng(seed)
    poses = truth(n)
    d = np.diff(poses, axis=0)
    c, s = np.cos(poses[:-1, 2]), np.sin(poses[:-1, 2])
    dth = (d[:, 2] + np.pi) % (2 * np.pi) - np.pi
    u = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dth])
    u = u + rng.normal(0.0, 0.01, u.shape) * np.array([1.0, 1.0, 0.5])
    odometry = np.vstack([np.zeros(3), u])
    lidar = Lidar(SPEC, world())
    scans = [
        lidar.scan(p, rng, k * DT).message(robot_id="", seq=k, t=T0 + k * DT)
        for k, p in enumerate(poses)
    ]
    return LaserRun(truth=poses, odometry=odometry, scans=scans)


def errors(trajectory: list[tuple[float, float, float, float]], run: LaserRun) -> np.ndarray:
    """Position error (m) of each estimate (t, x, y, θ) against the truth at its time."""
    out = []
    for t, x, y, _ in trajectory:
        k = round((t - T0) / DT)
        out.append(float(np.hypot(x - run.truth[k, 0], y - run.truth[k, 1])))
    return np.array(out)
