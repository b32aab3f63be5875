"""The shared GUI panel: status, the robot selector and camera, the layers, the map
selector and the history slider (and, without an API token, the write controls too; with
one, each signed-in connection gets its own, see :mod:`web.viewer.actions`).

Its callbacks run on viser's thread pool: they set the view state, never touch scene
nodes. Its ``update_*`` methods run in the render pass and keep the robot selector and
the status table current (the map selector is the map scene's)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from server.service.service import LocalizationService, UnknownRobot
from web import geometry as geo
from web.auth import ViewerAuth
from web.history import History
from web.viewer.base import Stage
from web.viewer.camera import home_camera
from web.viewer.config import AUTO_MAP, HEADING_MODES, LAYERS, NO_ROBOT, ViewerConfig
from web.viewer.forms import add_beacon_form, add_robot_actions
from web.viewer.state import ViewState
from web.viewer.status import status_html, status_row


class Panel:
    """The shared GUI panel; its handles are ``stage.gui``, by name.

    Args:
        stage: The viser server whose shared GUI this is; the handles go in its ``gui``.
        view: The view state the callbacks set (``layers``, ``seconds_ago``,
            ``selected_robot``, ...).
        config: The tunables.
        service: The service, read for whether a robot is online.
        history: The snapshots the status table shows.
        auth: Who may write: with a token, the shared panel has only the read controls.
        map_status: The map on show and how many beacons it has (None, 0: none yet).
        mapping_rows: The status rows of the running mapping sessions at a time of the
            viewer's clock.
    """

    def __init__(
        self,
        stage: Stage,
        view: ViewState,
        config: ViewerConfig,
        service: LocalizationService,
        history: History,
        auth: ViewerAuth,
        *,
        map_status: Callable[[], tuple[str | None, int]],
        mapping_rows: Callable[[float], list[str]],
    ) -> None:
        self.stage = stage
        self.view = view
        self.config = config
        self.service = service
        self.history = history
        self.auth = auth
        self.map_status = map_status
        self.mapping_rows = mapping_rows
        self._status_at = -math.inf
        self._status_text = ""
        self._robot_options: tuple[str, ...] = ()

    def reset(self) -> None:
        """Forget what the handles showed (a new viser server: the viewer starts)."""
        self._status_at = -math.inf
        self._status_text = ""
        self._robot_options = ()

    def build(self, room: tuple[float, float, float, float]) -> None:
        """The shared panel: status, the robot selector, view controls, layers, history;
        and the write controls too when no token is configured (with one, each signed-in
        connection gets its own, see :meth:`Actions.on_client_connect
        <web.viewer.actions.Actions.on_client_connect>`). Called once per viser server,
        by the viewer's start, which then wires the home button and the write controls;
        the handles go in ``stage.gui``.

        Args:
            room: The room of the map on show, (xmin, ymin, xmax, ymax) in the world frame
                (metres): the browsers' first camera frames it.
        """
        server = self.stage.server
        gui = server.gui
        gui.configure_theme(dark_mode=True, show_share_button=False, brand_color=(66, 165, 245))
        cfg = self.config
        server.initial_camera.position, server.initial_camera.look_at = home_camera(room)
        g = self.stage.gui
        open_ = not self.auth.required
        g["status"] = gui.add_html(status_html([], None, 0, 0.0))
        with gui.add_folder("Robot") as folder:
            g["robot_folder"] = folder
            g["robot"] = gui.add_dropdown("robot", (NO_ROBOT,), initial_value=NO_ROBOT)
            g["follow"] = gui.add_checkbox("camera follows", False)
            g["home"] = gui.add_button("home view")
            if open_:
                add_robot_actions(gui, g)
        with gui.add_folder("Layers"):
            for name in LAYERS:
                g[f"layer_{name}"] = gui.add_checkbox(name, True)
            g["heading"] = gui.add_dropdown(
                "particle heading", HEADING_MODES, initial_value="arrows"
            )
            g["density"] = gui.add_checkbox("shade by density", True)
            g["map"] = gui.add_dropdown("map", (AUTO_MAP,), initial_value=AUTO_MAP)
        if open_:
            with gui.add_folder("Place beacon"):
                add_beacon_form(gui, g, cfg.default_beacon_z)
        with gui.add_folder("History"):
            g["history"] = gui.add_slider(
                "history (s ago)", min=0.0, max=cfg.history_s, step=0.5, initial_value=0.0
            )
        g["action"] = gui.add_html("")
        self._wire_gui()

    def _wire_gui(self) -> None:
        g = self.stage.gui
        view = self.view

        def on(name: str, fn: Callable[[Any], None]) -> None:
            g[name].on_update(lambda event: fn(event.target.value))

        def set_layer(name: str) -> Callable[[Any], None]:
            return lambda value: view.layers.__setitem__(name, bool(value))

        on("robot", lambda v: view.select_robot(None if v == NO_ROBOT else v))
        on("follow", lambda v: view.set_follow(bool(v)))
        for name in LAYERS:
            on(f"layer_{name}", set_layer(name))
        on("heading", lambda v: setattr(view, "heading_mode", v))
        on("density", lambda v: setattr(view, "density_shading", bool(v)))
        on("map", lambda v: setattr(view, "map_choice", v))
        on("history", lambda v: setattr(view, "seconds_ago", float(v)))

    def update_robot_options(self, ids: list[str]) -> None:
        """The robot selector's options, and the selected robot if it changed.

        Args:
            ids: The robots the history knows, in their order.
        """
        handle = self.stage.gui.get("robot")
        options = tuple(ids) if ids else (NO_ROBOT,)
        if handle is None or options == self._robot_options:
            return
        self._robot_options = options
        handle.options = options
        if handle.value not in options or handle.value == NO_ROBOT:
            handle.value = options[0]
        self.view.selected_robot = None if handle.value == NO_ROBOT else handle.value

    def update_status(self, now: float) -> None:
        """The status table, at most ``status_hz`` times a second (render thread).

        Args:
            now: The viewer's clock (seconds).
        """
        if now - self._status_at < 1.0 / self.config.status_hz:
            return
        self._status_at = now
        rows = []
        for rid in self.history.robot_ids():
            snap = self.history.at(rid, self.view.seconds_ago, now)
            if snap is None:
                continue
            try:
                online = self.service.robot(rid).online
            except UnknownRobot:
                online = False
            rows.append(
                status_row(
                    rid,
                    geo.robot_colour(self.history.colour_index(rid)),
                    snap.health,
                    online,
                    snap.position_std,
                    snap.n_particles,
                    snap.modes,
                )
            )
        map_id, n_beacons = self.map_status()
        text = status_html(rows, map_id, n_beacons, self.view.seconds_ago, self.mapping_rows(now))
        if text != self._status_text:
            self._status_text = text
            self.stage.gui["status"].content = text
