"""The browsers' cameras: the home view that frames the whole room, and following the
selected robot (the GUI's "camera follows")."""

from __future__ import annotations

from collections.abc import Callable, Container

import numpy as np

from web.history import History
from web.viewer.base import Stage
from web.viewer.config import ActionResult
from web.viewer.state import ViewState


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


class Camera:
    """Every connected browser's camera (viser's ``client.camera``).

    Args:
        stage: The viser server whose clients' cameras move; its ``gui["follow"]`` is the
            "camera follows" checkbox.
        view: The view state: its ``follow`` and ``selected_robot`` say whom to follow,
            its ``seconds_ago`` where; its ``follow_target`` is where the cameras last
            moved to.
        history: The snapshots (the followed robot's estimate).
        room: The room of the map on show, (xmin, ymin, xmax, ymax) in the world frame
            (metres), for the home view.
    """

    def __init__(
        self,
        stage: Stage,
        view: ViewState,
        history: History,
        room: Callable[[], tuple[float, float, float, float]],
    ) -> None:
        self.stage = stage
        self.view = view
        self.history = history
        self.room = room

    def home_view(self) -> ActionResult:
        """Stop following and put every browser's camera back on the whole room."""
        self.view.set_follow(False)
        handle = self.stage.gui.get("follow")
        if handle is not None and handle.value:
            handle.value = False
        server = self.stage.server
        if server is not None:
            position, look_at = home_camera(self.room())
            for client in server.get_clients().values():
                with client.atomic():
                    client.camera.position = position  # moves look_at too: set it after
                    client.camera.look_at = look_at
        return ActionResult(True, "home view")

    def update(self, drawn: Container[str]) -> None:
        """With "camera follows" on, move every browser's camera with the selected
        robot's estimate (render thread).

        Args:
            drawn: The robots the scene has drawn (only one of them is followed).
        """
        view = self.view
        rid = view.selected_robot
        if not view.follow or rid is None:
            view.follow_target = None
            return
        snap = self.history.at(rid, view.seconds_ago)
        if rid not in drawn or snap is None:
            return
        x, y = float(snap.mean[0]), float(snap.mean[1])
        prev = view.follow_target
        for client in self.stage.server.get_clients().values():
            cam = client.camera
            # viser moves look_at along with position: set position first, then look_at.
            if prev is None:
                cam.position = (x, y - 5.0, 6.0)
                cam.look_at = (x, y, 0.0)
            elif abs(x - prev[0]) + abs(y - prev[1]) > 1e-3:
                step = np.array([x - prev[0], y - prev[1], 0.0])
                cam.position = np.asarray(cam.position) + step
        view.follow_target = (x, y)
