"""The shared GUI panel: status, the robot selector and camera, the layers, the map
selector and the history slider (and, without an API token, the write controls too; with
one, each signed-in connection gets its own, see :mod:`web.viewer.actions`).

Its callbacks run on viser's thread pool: they set the viewer's GUI state, never touch
scene nodes. Its ``update_*`` methods run in the render pass and keep the dropdowns and
the status table current."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from server.service.service import UnknownRobot
from server.store.base import StoreError
from web import geometry as geo
from web.viewer.base import Part
from web.viewer.camera import home_camera
from web.viewer.config import (
    AUTO_MAP,
    GUI_MAX_HEIGHT_M,
    GUI_MAX_RADIUS_M,
    HEADING_MODES,
    LAYERS,
    NO_ROBOT,
)
from web.viewer.status import status_html, status_row

if TYPE_CHECKING:
    from web.viewer.app import Viewer


class Panel(Part):
    """The shared GUI panel; its handles are :attr:`Viewer.gui`, by name.

    Args:
        viewer: The composing viewer, whose GUI state (``layers``, ``seconds_ago``,
            ``selected_robot``, ...) the panel's callbacks set.
    """

    def __init__(self, viewer: Viewer) -> None:
        super().__init__(viewer)
        self._status_at = -math.inf
        self._status_text = ""
        self._robot_options: tuple[str, ...] = ()
        self._map_options: tuple[str, ...] = ()

    def reset(self) -> None:
        """Forget what the handles showed (a new viser server: the viewer starts)."""
        self._status_at = -math.inf
        self._status_text = ""
        self._robot_options = ()
        self._map_options = ()

    def build(self) -> None:
        """The shared panel: status, the robot selector, view controls, layers, history;
        and the write controls too when no token is configured (with one, each signed-in
        connection gets its own, see :meth:`Actions.on_client_connect
        <web.viewer.actions.Actions.on_client_connect>`). Called once per viser server,
        by :meth:`Viewer.start`; the handles go in :attr:`Viewer.gui`."""
        server = self.server
        gui = server.gui
        gui.configure_theme(dark_mode=True, show_share_button=False, brand_color=(66, 165, 245))
        cfg = self.config
        room = self.viewer.map_scene.room()
        server.initial_camera.position, server.initial_camera.look_at = home_camera(room)
        g = self.viewer.gui
        open_ = not self.viewer.auth.required
        g["status"] = gui.add_html(status_html([], None, 0, 0.0))
        with gui.add_folder("Robot") as folder:
            g["robot_folder"] = folder
            g["robot"] = gui.add_dropdown("robot", (NO_ROBOT,), initial_value=NO_ROBOT)
            g["follow"] = gui.add_checkbox("camera follows", False)
            g["home"] = gui.add_button("home view")
            if open_:
                self.add_robot_actions(gui, g)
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
                self.add_beacon_form(gui, g)
        with gui.add_folder("History"):
            g["history"] = gui.add_slider(
                "history (s ago)", min=0.0, max=cfg.history_s, step=0.5, initial_value=0.0
            )
        g["action"] = gui.add_html("")
        self._wire_gui()
        if open_:
            self.viewer.actions.wire_writes(g)

    def add_robot_actions(self, gui: Any, h: dict[str, Any]) -> None:
        """The robot write controls (relocalize, kidnap) of a form; wired by
        :meth:`Actions.wire_writes <web.viewer.actions.Actions.wire_writes>`.

        Args:
            gui: The viser GUI to add them to: the shared ``server.gui`` or one
                connection's ``client.gui``.
            h: The form's handles by name, filled in here.
        """
        h["reloc_global"] = gui.add_button("relocalize (global)")
        h["reloc_radius"] = gui.add_number(
            "circle radius (m)", 1.0, min=0.05, max=GUI_MAX_RADIUS_M, step=0.05
        )
        h["reloc_circle"] = gui.add_button("relocalize in circle: click floor")
        h["kidnap"] = gui.add_button("kidnap (random pose)")

    def add_beacon_form(self, gui: Any, h: dict[str, Any]) -> None:
        """The place-beacon fields and button of a form (see :meth:`add_robot_actions`).

        Args:
            gui: The viser GUI to add them to.
            h: The form's handles by name, filled in here.
        """
        h["beacon_id"] = gui.add_text("id (blank: auto)", "")
        h["beacon_kind"] = gui.add_dropdown("kind", ("ir", "radio"), initial_value="ir")
        h["beacon_radius"] = gui.add_number(
            "radius (m)", 1.0, min=0.05, max=GUI_MAX_RADIUS_M, step=0.05
        )
        h["beacon_z"] = gui.add_number(
            "mount height (m)",
            self.config.default_beacon_z,
            min=0.0,
            max=GUI_MAX_HEIGHT_M,
            step=0.1,
        )
        h["place"] = gui.add_button("place beacon: click floor")

    def _wire_gui(self) -> None:
        g = self.viewer.gui

        def on(name: str, fn: Callable[[Any], None]) -> None:
            g[name].on_update(lambda event: fn(event.target.value))

        def set_robot(value: str) -> None:
            self.viewer.selected_robot = None if value == NO_ROBOT else value
            self.viewer.camera.follow_target = None

        def set_follow(value: bool) -> None:
            self.viewer.follow = bool(value)
            self.viewer.camera.follow_target = None

        def set_layer(name: str) -> Callable[[Any], None]:
            return lambda value: self.viewer.layers.__setitem__(name, bool(value))

        on("robot", set_robot)
        on("follow", set_follow)
        for name in LAYERS:
            on(f"layer_{name}", set_layer(name))
        on("heading", lambda v: setattr(self.viewer, "heading_mode", v))
        on("density", lambda v: setattr(self.viewer, "density_shading", bool(v)))
        on("map", lambda v: setattr(self.viewer, "map_choice", v))
        on("history", lambda v: setattr(self.viewer, "seconds_ago", float(v)))
        g["home"].on_click(lambda _: self.viewer.home_view())  # no notification: the view says it

    def update_map_options(self) -> None:
        """The map selector's options: auto and the stored maps (render thread)."""
        handle = self.viewer.gui.get("map")
        if handle is None:
            return
        try:
            ids = tuple(self.service.catalogue.map_ids(100))
        except StoreError:
            return
        options = (AUTO_MAP, *ids)
        if options != self._map_options:
            self._map_options = options
            handle.options = options
            if handle.value not in options:
                handle.value = AUTO_MAP

    def update_robot_options(self, ids: list[str]) -> None:
        """The robot selector's options, and the selected robot if it changed.

        Args:
            ids: The robots the history knows, in their order.
        """
        handle = self.viewer.gui.get("robot")
        options = tuple(ids) if ids else (NO_ROBOT,)
        if handle is None or options == self._robot_options:
            return
        self._robot_options = options
        handle.options = options
        if handle.value not in options or handle.value == NO_ROBOT:
            handle.value = options[0]
        self.viewer.selected_robot = None if handle.value == NO_ROBOT else handle.value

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
            snap = self.history.at(rid, self.viewer.seconds_ago, now)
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
        map_id = self.viewer.map_scene.map_key[0] if self.viewer.map_scene.map_key else None
        text = status_html(
            rows,
            map_id,
            len(self.viewer.map_scene.beacons),
            self.viewer.seconds_ago,
            self.viewer.mapping_scene.mapping_rows(now),
        )
        if text != self._status_text:
            self._status_text = text
            self.viewer.gui["status"].content = text
