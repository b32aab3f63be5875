"""Configuration of the simulated world; the defaults are the paper layout (see ``clients.sim``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

PAPER_ROOM: tuple[float, float, float, float] = (0.0, 0.0, 16.0, 12.0)
"""The room [xmin, ymin, xmax, ymax] in metres."""

PAPER_WAYPOINTS: tuple[tuple[float, float], ...] = (
    (2.5, 2.5),
    (13.5, 2.5),
    (13.5, 9.5),
    (8.0, 6.0),
    (2.5, 9.5),
)
"""The closed loop the robot drives, repeated; it starts at the first facing the second."""

DEMO_ROUTES: tuple[tuple[tuple[float, float], ...], ...] = (
    PAPER_WAYPOINTS,
    ((12.0, 10.5), (5.0, 10.5), (5.0, 4.0), (11.0, 4.0)),
    ((12.5, 3.5), (3.5, 8.5), (3.5, 3.5), (12.5, 8.5)),
)
"""Three routes across the paper room for robots that should not follow one another (the
demo's): the paper loop, under all six beacons; a loop through the upper half and the
middle, from the top right heading west; a figure eight over the room's centre, from the
bottom right. Each starts at its first waypoint facing its second; every one stays at
least 1 m from the walls (``tests/test_live_robot.py`` drives them)."""

BEACON_KINDS = ("ir", "radio")

LAYOUT_FIELDS = (
    "room",
    "dt",
    "waypoints",
    "speed",
    "max_turn_rate",
    "heading_gain",
    "waypoint_tolerance",
    "layout_seed",
    "landmark_inset",
    "landmark_min_spacing",
    "landmark_z_range",
)
"""Fields that define the world geometry: the layout is "paper" iff all keep their defaults.

The counts (landmarks, beacons), beacon kind and radius, the noise and the kidnap steps are
experiment parameters and do not make the layout "custom"."""


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Everything :func:`clients.sim.simulate` needs besides the noise seed.

    Lengths in metres, times in seconds, angles as named (``_deg`` in degrees, rates in rad/s).
    Validated on construction (ValueError).
    """

    # --- world and trajectory (the layout) ---
    room: tuple[float, float, float, float] = PAPER_ROOM
    dt: float = 0.1
    n_steps: int = 2500
    waypoints: tuple[tuple[float, float], ...] = PAPER_WAYPOINTS
    speed: float = 0.4
    """Forward speed of the unicycle, m/s (constant)."""
    max_turn_rate: float = 0.8
    """Limit of |omega|, rad/s."""
    heading_gain: float = 2.0
    """omega = clip(heading_gain * heading_error, +-max_turn_rate), 1/s."""
    waypoint_tolerance: float = 0.3
    """Switch to the next waypoint when closer than this, m."""
    layout_seed: int = 2013
    """Seeds the landmark positions (never the noise)."""
    n_landmarks: int = 20
    landmark_inset: float = 0.3
    landmark_min_spacing: float = 0.8
    landmark_z_range: tuple[float, float] = (0.3, 2.5)
    n_beacons: int = 6
    beacon_radius: float = 1.0
    beacon_kind: str = "ir"
    """'ir' or 'radio'."""

    # --- odometry noise, per step ---
    sigma_xy: float = 0.005
    sigma_theta_deg: float = 2.0

    # --- landmark range-bearing sensor ---
    min_range: float = 0.1
    max_range: float = 6.0
    fov_deg: float = 90.0
    """Full horizontal field of view (90 = +-45 deg)."""
    sigma_range: float = 0.008
    sigma_bearing_deg: float = 1.0
    outlier_rate: float = 0.0
    """Probability a reading is replaced by a uniform random range and bearing in the FOV."""
    dropout_rate: float = 0.0
    """Probability a visible landmark is not reported."""

    # --- beacons ---
    miss_rate: float = 0.05
    """IR: probability an in-scope beacon is not detected."""
    false_rate: float = 0.0
    """IR: per-step probability an out-of-scope beacon is detected anyway."""
    tx_power_dbm: float = -40.0
    """Radio: RSSI at 1 m."""
    path_loss_exponent: float = 2.0
    sigma_db: float = 3.0

    # --- kidnapping ---
    kidnap_steps: tuple[int, ...] = ()
    """Steps (1 <= k < n_steps) at which the true pose jumps to a random free pose."""
    kidnap_wall_margin: float = 1.5
    """A kidnap pose is at least this far from every wall, m."""
    kidnap_waypoint_clearance: float = 1.0
    """...and at least this far from the waypoint the robot is heading to (no orbiting), m."""

    def __post_init__(self) -> None:
        xmin, ymin, xmax, ymax = self.room
        _require(xmin < xmax and ymin < ymax, f"room needs xmin < xmax, ymin < ymax: {self.room}")
        _require(self.dt > 0, "dt must be > 0")
        _require(self.n_steps >= 1, "n_steps must be >= 1")
        _require(len(self.waypoints) >= 2, "need at least 2 waypoints")
        _require(self.speed > 0 and self.max_turn_rate > 0, "speed, max_turn_rate must be > 0")
        _require(self.heading_gain > 0, "heading_gain must be > 0")
        _require(self.waypoint_tolerance > 0, "waypoint_tolerance must be > 0")
        _require(self.layout_seed >= 0, "layout_seed must be >= 0")
        _require(self.n_landmarks >= 0 and self.n_beacons >= 0, "counts must be >= 0")
        _require(
            2 * self.landmark_inset < min(xmax - xmin, ymax - ymin), "landmark_inset too large"
        )
        _require(self.landmark_min_spacing >= 0, "landmark_min_spacing must be >= 0")
        _require(self.landmark_z_range[0] <= self.landmark_z_range[1], "bad landmark_z_range")
        _require(self.beacon_radius > 0, "beacon_radius must be > 0")
        _require(self.beacon_kind in BEACON_KINDS, f"beacon_kind must be one of {BEACON_KINDS}")
        _require(self.sigma_xy >= 0 and self.sigma_theta_deg >= 0, "odometry sigmas must be >= 0")
        _require(0 <= self.min_range < self.max_range, "need 0 <= min_range < max_range")
        _require(0 < self.fov_deg <= 360, "fov_deg must be in (0, 360]")
        _require(self.sigma_range >= 0 and self.sigma_bearing_deg >= 0, "sigmas must be >= 0")
        for name in ("outlier_rate", "dropout_rate", "miss_rate", "false_rate"):
            value = getattr(self, name)
            _require(0.0 <= value <= 1.0, f"{name} must be in [0, 1], got {value}")
        _require(self.path_loss_exponent > 0, "path_loss_exponent must be > 0")
        _require(self.sigma_db >= 0, "sigma_db must be >= 0")
        for k in self.kidnap_steps:
            _require(1 <= k < self.n_steps, f"kidnap step {k} outside [1, {self.n_steps})")
        _require(
            2 * self.kidnap_wall_margin < min(xmax - xmin, ymax - ymin),
            "kidnap_wall_margin too large for the room",
        )

    @property
    def radio_threshold_dbm(self) -> float:
        """Radio detection threshold: the mean RSSI at ``beacon_radius``."""
        return self.tx_power_dbm - 10.0 * self.path_loss_exponent * math.log10(self.beacon_radius)

    @property
    def is_paper_layout(self) -> bool:
        """True iff every field of :data:`LAYOUT_FIELDS` has its default value."""
        defaults = {f.name: f.default for f in fields(self)}
        return all(getattr(self, name) == defaults[name] for name in LAYOUT_FIELDS)


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ValueError(message)
