"""The view-state record: what the browsers chose and which map is on show, shared by the
viewer's parts.

The panel's callbacks and the write actions set it (viser's thread pool); the render pass
reads it (the render thread). One field is read and set without the lock (a single
attribute store under the GIL); :attr:`ViewState.lock` guards the changes that must be
seen together (an armed click action and the connection that armed it; a form's values).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

from server.store.base import BeaconKind
from web.viewer.config import AUTO_MAP, LAYERS, ClickAction, HeadingMode


def _all_layers() -> dict[str, bool]:
    return dict.fromkeys(LAYERS, True)


@dataclass(kw_only=True, eq=False)
class ViewState:
    """The viewer's GUI state and the map on show (units: seconds, metres).

    Args:
        fixed_map: The map the viewer was told to show (None: the map selector's choice).
        beacon_z: The place-beacon form's initial mount height (metres).
    """

    fixed_map: str | None = None
    """The map given to the viewer (None: the selector, in its auto mode the default rule)."""
    map_choice: str = AUTO_MAP
    """The map selector's value: a map id, or :data:`AUTO_MAP`."""
    mapped_map: str | None = None
    """The map the last finished mapping session stored (auto mode shows it)."""

    layers: dict[str, bool] = field(default_factory=_all_layers)
    """Layer name (:data:`LAYERS`) → shown."""
    heading_mode: HeadingMode = "arrows"
    density_shading: bool = True
    seconds_ago: float = 0.0
    """The history position (0: live)."""

    selected_robot: str | None = None
    follow: bool = False
    """The cameras follow the selected robot."""
    follow_target: tuple[float, float] | None = None
    """The robot position (x, y) the cameras last moved to (None: not following yet; the
    next follow pass jumps to the robot)."""

    armed: ClickAction | None = None
    """What the next floor click does (None: nothing)."""
    armed_by: int | None = None
    """The connection that armed it (None: the server itself)."""

    relocalize_radius: float = 1.0
    beacon_id: str = ""
    """The place-beacon form's id ("": a free one)."""
    beacon_kind: BeaconKind = "ir"
    beacon_radius: float = 1.0
    beacon_z: float = 2.2
    last_action: str = ""
    """What the last write action said."""

    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def select_robot(self, robot_id: str | None) -> None:
        """Select a robot (None: none); a following camera jumps to it."""
        self.selected_robot = robot_id
        self.follow_target = None

    def set_follow(self, on: bool) -> None:
        """Turn "camera follows" on or off; turned on, the camera jumps to the robot."""
        self.follow = on
        self.follow_target = None

    def arm(self, action: ClickAction | None, by: int | None) -> ClickAction | None:
        """Arm the next floor click (None: disarm), by connection ``by``.

        Returns:
            The action armed before.
        """
        with self.lock:
            was = self.armed
            self.armed = action
            self.armed_by = by if action is not None else None
        return was

    def armed_owner(self) -> int | None:
        """The connection that armed the click action (None: the server, or nothing)."""
        with self.lock:
            return self.armed_by

    def set_form(
        self,
        *,
        relocalize_radius: float,
        beacon_id: str,
        beacon_kind: BeaconKind,
        beacon_radius: float,
        beacon_z: float,
    ) -> None:
        """The values of a write form, all at once (the service checks their ranges)."""
        with self.lock:
            self.relocalize_radius = relocalize_radius
            self.beacon_id = beacon_id
            self.beacon_kind = beacon_kind
            self.beacon_radius = beacon_radius
            self.beacon_z = beacon_z
