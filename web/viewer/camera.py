"""The browsers' cameras: the home view that frames the whole room, and following the
selected robot (the GUI's "camera follows")."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from web.viewer.base import Part
from web.viewer.config import ActionResult

if TYPE_CHECKING:
    from web.viewer.app import Viewer


def home_camera(
    room: tuple[float, float, float, float],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Camera position and target that frame the whole room from the south, above (the
    room left of centre: the GUI panel covers the right of the page)."""
    xmin, ymin, xmax, ymax = room
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    span = max(xmax - xmin, ymax - ymin)
    tx = cx + 0.14 * span
    return (tx, ymin - 0.33 * span, 0.55 * span), (tx, cy - 0.08 * span, 0.0)


class Camera(Part):
    """Every connected browser's camera (viser's ``client.camera``).

    Args:
        viewer: The composing viewer (its ``follow`` and ``selected_robot`` say whom to
            follow).
    """

    def __init__(self, viewer: Viewer) -> None:
        super().__init__(viewer)
        self.follow_target: tuple[float, float] | None = None
        """The robot position the cameras last moved to (None: not following yet)."""

    def home_view(self) -> ActionResult:
        """Stop following and put every browser's camera back on the whole room."""
        self.viewer.follow = False
        self.follow_target = None
        handle = self.viewer.gui.get("follow")
        if handle is not None and handle.value:
            handle.value = False
        server = self.server
        if server is not None:
            position, look_at = home_camera(self.viewer.map_scene.room())
            for client in server.get_clients().values():
                with client.atomic():
                    client.camera.position = position  # moves look_at too: set it after
                    client.camera.look_at = look_at
        return ActionResult(True, "home view")

    def update(self) -> None:
        """With "camera follows" on, move every browser's camera with the selected
        robot's estimate (render thread)."""
        rid = self.viewer.selected_robot
        if not self.viewer.follow or rid is None:
            self.follow_target = None
            return
        nodes = self.viewer.robot_scene.robots.get(rid)
        snap = self.history.at(rid, self.viewer.seconds_ago)
        if nodes is None or snap is None:
            return
        x, y = float(snap.mean[0]), float(snap.mean[1])
        prev = self.follow_target
        for client in self.server.get_clients().values():
            cam = client.camera
            # viser moves look_at along with position: set position first, then look_at.
            if prev is None:
                cam.position = (x, y - 5.0, 6.0)
                cam.look_at = (x, y, 0.0)
            elif abs(x - prev[0]) + abs(y - prev[1]) > 1e-3:
                step = np.array([x - prev[0], y - prev[1], 0.0])
                cam.position = np.asarray(cam.position) + step
        self.follow_target = (x, y)
