"""The write actions: the only code of the viewer that changes anything (relocalize,
kidnap, place a beacon), and the one path that reaches them from a browser.

Every write from a browser goes through :meth:`Actions.wire_writes` (the write buttons)
or :meth:`Actions.on_click` (an armed floor click): each checks, server-side, that the
calling connection may write (:class:`web.auth.ViewerAuth`) before it runs the action.
The actions write through the command port (:mod:`web.viewer.commands`): the service
calls of their REST twins (``relocalize``, ``create_beacon``), which check the values; a
refusal is shown to the connection with the service's message. A relocalize of a robot
another instance owns is forwarded to it through the fleet directory, the REST call's own
path. Kidnap is a message to the robot itself, so it reaches a robot whoever localizes
it. With an API token, each connection
signs in here, in its own "Sign in" folder, and then gets its own write controls.

The methods (:meth:`Actions.relocalize`, :meth:`Actions.kidnap`, ...) are the server's
own calls and check nothing.
"""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable
from typing import Any

from server.logs import RateLimitedLog
from server.store.base import BeaconRecord, StoreError
from web.auth import ViewerAuth
from web.viewer.base import Stage
from web.viewer.commands import CommandFailed, Commands, NoBus
from web.viewer.config import READ_ONLY, ActionResult, ClickAction, ViewerConfig
from web.viewer.forms import add_beacon_form, add_robot_actions
from web.viewer.state import ViewState
from web.viewer.status import action_html

log = logging.getLogger("beaconloc.viewer")


def floor_point(
    origin: tuple[float, float, float] | None, direction: tuple[float, float, float] | None
) -> tuple[float, float] | None:
    """Where a ray meets the floor z = 0 (None if it never does)."""
    if origin is None or direction is None:
        return None
    oz, dz = float(origin[2]), float(direction[2])
    if abs(dz) < 1e-9:
        return None
    s = -oz / dz
    if s < 0:
        return None
    return (float(origin[0] + s * direction[0]), float(origin[1] + s * direction[1]))


class Actions:
    """The viewer's write actions and the guarded path to them from the browsers.

    Args:
        stage: The viser server (its floor clicks, while an action is armed) and the
            shared panel's handles (``action`` shows what the last action did).
        view: The view state: ``selected_robot``, ``relocalize_radius`` and ``beacon_*``
            fill in what an action leaves out; ``armed`` is the click action.
        commands: The port the writes go through.
        auth: Who may write.
        config: The tunables (the beacon form's first mount height).
        current_map: The map on show (None: none), where a beacon is placed.
        on_beacon_placed: Called after a beacon is stored (the map is redrawn soon).
    """

    def __init__(
        self,
        stage: Stage,
        view: ViewState,
        commands: Commands,
        auth: ViewerAuth,
        config: ViewerConfig,
        *,
        current_map: Callable[[], str | None],
        on_beacon_placed: Callable[[], None],
    ) -> None:
        self.stage = stage
        self.view = view
        self.commands = commands
        self.auth = auth
        self.config = config
        self.current_map = current_map
        self.on_beacon_placed = on_beacon_placed
        self.client_gui: dict[int, dict[str, Any]] = {}
        """Per connection (viser client id): its own GUI handles (sign-in and, once
        signed in, write controls; only with a token)."""
        self._lock = threading.Lock()
        """Guards :attr:`client_gui` (connections come and go on viser's thread pool)."""
        self._refusals = RateLimitedLog(log)
        """Wrong and refused sign-ins: one line per 10 s at most."""

    def relocalize(
        self, robot_id: str | None = None, center: tuple[float, float] | None = None
    ) -> ActionResult:
        """Relocalize ``robot_id`` (default: the selected robot) globally, or uniformly in
        a circle of ``relocalize_radius`` around ``center``, through the command port
        (what the REST relocalize call does, on the instance that owns the robot).

        Args:
            robot_id: The robot to relocalize (None: the GUI's selected robot).
            center: Centre (x, y) of the circle in the world frame (metres); None: a
                global relocalization.

        Returns:
            What happened, as the panel shows it (``ok`` False: no robot selected, an
            unknown robot, or values the service refused).
        """
        rid = robot_id or self.view.selected_robot
        if rid is None:
            return self._done(False, "no robot selected")
        r = self.view.relocalize_radius
        try:
            owner = self.commands.relocalize(rid, center, r)
        except CommandFailed as err:
            where = "" if err.owner is None else f" on {err.owner}"
            return self._done(False, f"{rid}: relocalize failed{where}: {err}")
        on = "" if owner is None else f" (on {owner})"
        if center is None:
            return self._done(True, f"{rid}: relocalizing globally{on}")
        return self._done(
            True,
            f"{rid}: relocalizing within {r:g} m of ({center[0]:.2f}, {center[1]:.2f}){on}",
        )

    def kidnap(self, robot_id: str | None = None) -> ActionResult:
        """Send a simulated robot a kidnap command (teleport to a random free pose): a
        ``RobotCommand`` on ``robot/<id>/cmd`` over the connected bus.

        Args:
            robot_id: The robot to kidnap (None: the GUI's selected robot).

        Returns:
            What happened (``ok`` False: no robot selected, no bus, or publishing failed).
        """
        rid = robot_id or self.view.selected_robot
        if rid is None:
            return self._done(False, "no robot selected")
        try:
            self.commands.kidnap(rid)
        except NoBus as err:
            return self._done(False, str(err))
        except Exception as err:
            return self._done(False, f"{rid}: kidnap not sent: {err}")
        return self._done(True, f"{rid}: kidnap sent (a simulated robot jumps to a random pose)")

    def place_beacon(self, x: float, y: float) -> ActionResult:
        """Register a beacon at (x, y) on the shown map with the GUI's id, kind, radius and
        height, through the command port (what ``POST /maps/{id}/beacons`` does).

        Args:
            x: Beacon position, world frame (metres).
            y: Beacon position, world frame (metres).

        Returns:
            What happened (``ok`` False: no map on show, or a record the store or the
            service refused, e.g. a taken id, with its message).
        """
        map_id = self.current_map()
        if map_id is None:
            return self._done(False, "no map to place a beacon on")
        view = self.view
        bid = view.beacon_id.strip() or self._free_beacon_id(map_id)
        try:
            record = BeaconRecord(
                id=bid,
                x=float(x),
                y=float(y),
                z=float(view.beacon_z),
                radius=float(view.beacon_radius),
                kind=view.beacon_kind,
            )
            self.commands.create_beacon(map_id, record)
        except (StoreError, ValueError) as err:
            return self._done(False, f"beacon {bid} not placed: {err}")
        self.on_beacon_placed()  # redraw the beacons on the next pass
        return self._done(
            True,
            f"beacon {bid} ({view.beacon_kind}, r {view.beacon_radius:g} m) "
            f"placed at ({x:.2f}, {y:.2f}) on {map_id}",
        )

    def arm(self, action: ClickAction | None, client_id: int | None = None) -> None:
        """The next click on the floor places a beacon / relocalizes (None: disarm).

        Args:
            action: ``"beacon"`` or ``"relocalize"``; None disarms.
            client_id: The viser client id of the connection that armed it (with a
                token, only its click runs the action); None: the server itself.
        """
        server = self.stage.server
        was = self.view.arm(action, client_id)
        if server is None:
            return
        if action is not None and was is None:
            server.scene.on_click()(self.on_click)
        elif action is None and was is not None:
            server.scene.remove_click_callback(self.on_click)
        if action is not None:
            what = "place the beacon" if action == "beacon" else "relocalize around"
            self._done(True, f"click the floor to {what}")

    def floor_click(self, x: float, y: float) -> ActionResult:
        """Run the armed action at floor point (x, y) and disarm.

        Args:
            x: The floor point, world frame (metres).
            y: The floor point, world frame (metres).

        Returns:
            What the action did (``ok`` False if none was armed).
        """
        action = self.view.armed
        self.arm(None)
        if action == "beacon":
            return self.place_beacon(x, y)
        if action == "relocalize":
            return self.relocalize(center=(x, y))
        return ActionResult(False, "no click action armed")

    def on_click(self, event: Any) -> None:
        """A click in the scene while an action is armed (viser's thread pool): with a
        token, refused unless the connection has signed in and is the one that armed it;
        else the ray's floor point runs the action.

        Args:
            event: viser's scene pointer event: ``client`` (None: not from a browser),
                ``ray_origin`` and ``ray_direction``, each (3,), world frame.
        """
        client = event.client
        cid = None if client is None else client.client_id
        owner = self.view.armed_owner()
        if self.auth.required and (
            not self.auth.allows(cid) or (owner is not None and cid != owner)
        ):
            what = "place a beacon" if self.view.armed == "beacon" else "relocalize"
            self._refuse(client, f"{READ_ONLY} {what}")
            return
        hit = floor_point(event.ray_origin, event.ray_direction)
        if hit is None:
            self._done(False, "that click missed the floor")
            return
        result = self.floor_click(*hit)
        self._notify(event.client, result)

    def _done(self, ok: bool, message: str) -> ActionResult:
        self.view.last_action = message
        (log.info if ok else log.warning)("viewer: %s", message)
        handle = self.stage.gui.get("action")
        if handle is not None:
            handle.content = action_html(ok, message)
        return ActionResult(ok, message)

    def _refuse(self, client: Any, message: str) -> None:
        """A write from a connection that may not write: tell that connection only."""
        cid = None if client is None else client.client_id
        log.warning("viewer: refused a write from connection %s: %s", cid, message)
        self._notify(client, ActionResult(False, message))

    def _notify(self, client: Any, result: ActionResult) -> None:
        if client is None:
            return
        with contextlib.suppress(Exception):
            client.add_notification(
                "BeaconLoc" if result.ok else "BeaconLoc: failed",
                result.message,
                auto_close_seconds=4.0,
                color="green" if result.ok else "red",
            )

    def _free_beacon_id(self, map_id: str) -> str:
        try:
            taken = self.commands.beacon_ids(map_id)
        except StoreError:
            taken = set()
        k = 1
        while f"b-view{k}" in taken:
            k += 1
        return f"b-view{k}"

    def wire_writes(self, h: dict[str, Any]) -> None:
        """The write buttons of one form (the shared panel's, or one connection's): each
        checks, server-side, that the connection pressing it may write, then takes the
        form's values and runs the action."""

        def write(name: str, what: str, fn: Callable[[int | None], ActionResult | None]) -> None:
            def handler(event: Any) -> None:
                client = event.client
                cid = None if client is None else client.client_id
                if not self.auth.allows(cid):
                    self._refuse(client, f"{READ_ONLY} {what}")
                    return
                self._read_form(h)
                result = fn(cid)
                if result is not None:
                    self._notify(client, result)

            h[name].on_click(handler)

        write("reloc_global", "relocalize", lambda _: self.relocalize())
        write("reloc_circle", "relocalize", lambda cid: self.arm("relocalize", cid))
        write("kidnap", "kidnap", lambda _: self.kidnap())
        write("place", "place a beacon", lambda cid: self.arm("beacon", cid))

    def _read_form(self, h: dict[str, Any]) -> None:
        """The values of a write form, for the action it starts (viser casts them to the
        handles' types; the service checks their ranges)."""
        kind = h["beacon_kind"].value
        self.view.set_form(
            relocalize_radius=float(h["reloc_radius"].value),
            beacon_id=str(h["beacon_id"].value),
            beacon_kind="radio" if kind == "radio" else "ir",
            beacon_radius=float(h["beacon_radius"].value),
            beacon_z=float(h["beacon_z"].value),
        )

    # --- per connection (only with a token)
    def on_client_connect(self, client: Any) -> None:
        """A browser connected (viser's thread pool): with a token, give it the sign-in
        field, in its own GUI (what it types is never sent to the other connections)."""
        if not self.auth.required:
            return
        gui = client.gui
        h: dict[str, Any] = {}
        with gui.add_folder("Sign in", order=self._private_order()) as folder:
            h["signin"] = folder
            h["read_only"] = gui.add_html(
                '<p style="font-size:0.85em;margin:0.2em 0.3em;opacity:0.8">read-only view: '
                "paste the server's API token to relocalize, kidnap and place beacons</p>"
            )
            h["token"] = gui.add_text("API token", "")
            h["unlock"] = gui.add_button("sign in")
        h["unlock"].on_click(lambda event: self._unlock(event.client, h))
        with self._lock:
            self.client_gui[client.client_id] = h

    def on_client_disconnect(self, client: Any) -> None:
        cid = client.client_id
        self.auth.forget(cid)
        with self._lock:
            self.client_gui.pop(cid, None)
        if self.view.armed_owner() == cid:
            self.arm(None)

    def _private_order(self) -> float | None:
        """Where a connection's own folders go in the panel: after the Robot folder."""
        folder = self.stage.gui.get("robot_folder")
        return None if folder is None else float(folder.order) + 0.5

    def _unlock(self, client: Any, h: dict[str, Any]) -> None:
        cid = client.client_id
        attempt = str(h["token"].value)
        h["token"].value = ""
        result = self.auth.sign_in(cid, attempt)
        if not result.ok:
            what = "refused (too many wrong tokens)" if result.limited else "a wrong API token"
            self._refusals.warning("viewer: %s from connection %d", what, cid)
            text = "wrong token: not signed in, the view stays read-only"
            if result.limited:
                text = "too many wrong tokens: not signed in" + (
                    "; reconnect to try again"
                    if result.retry_after_s == float("inf")
                    else f"; try again in {result.retry_after_s:.0f} s"
                )
            self._notify(client, ActionResult(False, text))
            return
        log.info("viewer: connection %d signed in", cid)
        gui = client.gui
        h["signin"].remove()
        with gui.add_folder("Robot actions", order=self._private_order()) as folder:
            h["actions"] = folder
            add_robot_actions(gui, h)
            with gui.add_folder("Place beacon"):
                add_beacon_form(gui, h, self.config.default_beacon_z)
            h["signout"] = gui.add_button("sign out")
        self.wire_writes(h)
        h["signout"].on_click(lambda event: self._sign_out(event.client, h))
        self._notify(client, ActionResult(True, "signed in: write controls unlocked"))

    def _sign_out(self, client: Any, h: dict[str, Any]) -> None:
        cid = client.client_id
        self.auth.lock(cid)
        if self.view.armed_owner() == cid:
            self.arm(None)
        h["actions"].remove()
        self.on_client_connect(client)
        self._notify(client, ActionResult(True, "signed out: read-only"))
