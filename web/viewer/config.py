"""The viewer's tunables, constants and the result of a GUI action (no viser, no service)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from web import geometry as geo

HeadingMode = Literal["arrows", "height (Fig. 8)", "off"]
HEADING_MODES: tuple[HeadingMode, ...] = ("arrows", "height (Fig. 8)", "off")
ClickAction = Literal["beacon", "relocalize"]
NO_ROBOT = "(no robots)"
AUTO_MAP = "(auto)"
LAYERS = ("particles", "landmarks", "beacons", "paths", "truth", "mapping", "scan", "labels")
CONFIRMED_COLOUR: geo.RGB = (118, 255, 3)
TENTATIVE_COLOUR: geo.RGB = (255, 145, 0)
EKF_POSE_COLOUR: geo.RGB = (255, 235, 59)
MAPPED_MAP_WAIT_S = 10.0
"""How long after a mapping session ends the viewer waits for its map to be stored."""
GUI_MAX_RADIUS_M = 50.0
GUI_MAX_HEIGHT_M = 10.0
"""Limits of the GUI's number inputs: a hint for the user only. The service and the store
check every value (the REST API's bounds), whatever a websocket message says."""
READ_ONLY = "read-only: sign in with the API token (the 'Sign in' folder) to"


@dataclass(frozen=True, kw_only=True)
class ViewerConfig:
    """Viewer tunables (units: seconds, metres)."""

    host: str = "127.0.0.1"
    port: int = 8081
    """Port of the web page and its websocket (0: any free port; a taken port moves on to
    the next free one, see :attr:`Viewer.port`)."""
    render_hz: float = 10.0
    history_s: float = 30.0
    """How far back the history slider reaches."""
    max_snapshots: int = 1500
    """Ring-buffer size per robot (bounds memory whatever the update rate)."""
    path_points: int = 600
    """Poses of each drawn path (estimated and true), the most recent."""
    path_hz: float = 4.0
    heading_arrows: int = 120
    heading_length: float = 0.3
    particle_size: float = 0.07
    lit_s: float = 1.0
    default_landmark_z: float = 0.5
    default_beacon_z: float = 2.2
    map_check_s: float = 0.5
    max_grid_points: int = 200_000
    """Most points drawn for a map's occupancy grid (its occupied cells; coarser past it)."""
    scan_point_size: float = 0.06
    """Side of a laser scan's beam-end points (m)."""
    mapping_ellipses: int = 150
    """Most landmark ellipses drawn per mapping session (the largest ones)."""
    mapping_ellipse_points: int = 24
    mapping_keep_s: float = 0.5
    """History: a mapping snapshot's landmarks are kept at most this often (memory)."""
    status_hz: float = 2.0
    idle_without_clients: bool = True
    render_thread: bool = True
    """False: no render thread (call :meth:`Viewer.render_once` yourself: tests, bench)."""
    title: str = "BeaconLoc"
    origins: tuple[str, ...] = ()
    """Origins (``http://host:port``) of the pages allowed to open the viewer's websocket;
    empty: the viewer's own address and the loopback names for it (see
    :func:`web.auth.default_origins`)."""


@dataclass(frozen=True)
class ActionResult:
    """What a GUI action did: ``ok`` and a sentence for the user."""

    ok: bool
    message: str
