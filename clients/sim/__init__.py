"""Seeded world simulator that writes scenarios (``beaconloc simulate``).

It shares no code with the estimator: it imports ``server.protocol`` only, never
``server.core`` or ``server.service``.

Worlds with walls and a 2-D lidar live beside it: :mod:`clients.sim.walls` (floor plans as
wall segments, generated layouts, their occupancy grid) and :mod:`clients.sim.lidar` (a
ray-cast scanner with noise and unmapped obstacles, making ``LaserScan`` messages).

The paper layout (the defaults of :class:`SimConfig`; the project's documented experiment
world). Units are metres, seconds, radians unless named ``_deg``; world frame x right, y up.

- Room [xmin, ymin, xmax, ymax] = [0, 0, 16, 12]; dt = 0.1 s; n_steps = 2500 (250 s).
- Trajectory: the closed loop of waypoints (2.5, 2.5), (13.5, 2.5), (13.5, 9.5), (8.0, 6.0),
  (2.5, 9.5), repeated. A unicycle at v = 0.4 m/s with turn rate
  omega = clip(2.0 * heading_error, +-0.8 rad/s), integrated exactly over each step; it
  switches to the next waypoint when within 0.3 m. It starts at the first waypoint facing the
  second. A lap is about 38 m (about 95 s); the path stays at least 1 m from the walls.
- Landmarks: ``rng = default_rng(layout_seed)``, layout_seed = 2013. Positions are drawn
  uniformly in the room inset by 0.3 m and rejected if closer than 0.8 m to an accepted one;
  each accepted one draws z uniform in [0.3, 2.5] m. This sequence defines 100 landmarks
  (and continues for more); a world with N landmarks uses the first N (ids 0..N-1), so the
  20-landmark world is a subset of the 100-landmark one. Default N = 20.
- Beacons: B = 6 of radius 1.0 m, kind 'ir' (or 'radio'), at equal arc-length intervals
  along the first lap of the trajectory, the first at the start position (a ceiling beacon
  above the robot's start); ids "b0", "b1", ...; B may be 0.
- Odometry: the true robot-frame increment plus N(0, 0.005 m) on dx and dy and
  N(0, 2 deg) on dtheta, per step, dtheta wrapped; row 0 zeros.
- Landmark sensor: every landmark with 0.1 m <= true planar range <= 6.0 m and
  |true bearing| <= 45 deg (fov 90 deg), with N(0, 0.008 m) range and N(0, 1 deg) bearing
  noise. Optional faults: ``outlier_rate`` (reading replaced by a uniform range and bearing
  in the field of view) and ``dropout_rate`` (visible landmark not reported), both 0.
- Beacons, IR: detected with probability 1 - miss_rate (0.05) when the true position is
  within the radius; each out-of-scope beacon falsely detected with probability false_rate
  (0.0) per step. Radio: RSSI = -40 - 10 * 2.0 * log10(max(d, 0.1)) + N(0, 3 dB) dBm,
  detected iff RSSI >= -40 - 20 log10(radius) (so the scope is the beacons.csv radius); the
  rssi is recorded for radio detections (NaN for IR).
- Kidnapping (optional ``kidnap_steps``): at such a step the true pose jumps to a uniform
  random pose >= 1.5 m from the walls (and >= 1 m from the current target waypoint); the
  robot continues its loop from there; that step's odometry is the driven increment. Turning
  back from a wall it may then come to 1.5 - 2 * 0.5 = 0.5 m of it (0.5 m turn radius).

``scenario.json`` meta keys: layout ("paper" unless a geometry field differs from its
default, see :data:`LAYOUT_FIELDS`), seed, layout_seed, kidnap_steps, beacon_model
{ir: {miss_rate, false_rate}, radio: {tx_power_dbm, path_loss_exponent, sigma_db,
threshold_dbm}}, sensor_faults {outlier_rate, dropout_rate}, generator.
"""

from clients.sim.config import LAYOUT_FIELDS, PAPER_ROOM, PAPER_WAYPOINTS, SimConfig
from clients.sim.world import beacon_layout, landmark_layout, simulate

__all__ = [
    "LAYOUT_FIELDS",
    "PAPER_ROOM",
    "PAPER_WAYPOINTS",
    "SimConfig",
    "beacon_layout",
    "landmark_layout",
    "simulate",
]
