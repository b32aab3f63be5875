"""The service's tunables (the server's settings fill these in)."""

from __future__ import annotations

from dataclasses import dataclass, field

from server.core.laser_model import LikelihoodFieldConfig
from server.core.localizer import LocalizerConfig, Strategy


@dataclass(frozen=True, kw_only=True)
class ServiceConfig:
    """Service tunables (``server.settings.service_config`` fills them in from the settings)."""

    strategy: Strategy = "full"
    n_particles: int = 1000
    default_map: str | None = None
    """Map new robots localize on; None: the only map if exactly one exists."""
    workers: int = 1
    hold_s: float = 0.05
    batch_window_ms: float = 0.0
    """Frames of one worker's robots that become ready within this window (ms) are
    stepped in one batched call (``server.core.step_batch``); 0: each at once."""
    trajectory_length: int = 3000
    particle_sample: int = 500
    offline_after_s: float = 5.0
    """A robot silent this long is marked offline (liveliness may say so sooner)."""
    seed: int | None = None
    """Seed of every filter's RNG (with the robot id); None: fresh entropy."""
    max_robots: int = 1000
    """Sessions this server holds at most; messages of further robots are rejected."""
    forget_after_s: float = 3600.0
    """An offline robot silent this long is forgotten (its session and memory freed)."""
    max_clock_jump_s: float = 30.0
    """A message this far (s, robot time) from the robot's latest is a clock jump."""
    clock_reset_after: int = 20
    """Consecutive messages on a new robot clock (and 1 s of wall time) that reset it."""
    max_odometry_step_m: float = 5.0
    """Odometry increments larger than this (m, or π rad in heading) are rejected."""
    max_range_m: float = 1000.0
    """Landmark ranges beyond this (m) are rejected as implausible."""
    base: LocalizerConfig = field(default_factory=LocalizerConfig)
    laser: LikelihoodFieldConfig | None = field(default_factory=LikelihoodFieldConfig)
    """The laser model of every filter (nav2_amcl's likelihood field and its defaults),
    used for the scans of a robot whose map has an occupancy grid; None: scans are never
    used (held for the viewer and counted unused). It replaces ``base.laser``."""
