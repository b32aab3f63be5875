"""The live 3D web viewer (viser): the map, the beacons and every robot's filter, in a browser.

``Viewer(service).start()`` serves the viewer at ``http://<host>:<port>`` (default
``127.0.0.1:8081``). What it shows, in the world frame with z up (metres):

* the map: landmarks as points at their stored height (0.5 m where unknown), the room
  outline and a floor grid;
* beacons: the scope disc on the floor and a marker where mounted, amber for IR and
  violet for radio, lit (bright) while some robot has detected them within the last
  ``lit_s`` seconds, each labelled with its id;
* per robot, in its own colour: the particle cloud (shaded by local density), short
  heading arrows for a subsample (or, the paper's Fig. 8 view, heading as height), the
  estimated pose with its 2σ ellipse and path, the true pose and path when the robot's
  simulator publishes ``truth``, and the health in the GUI panel;
* per running mapping session (``POST /api/v1/mapping``), the map as it grows: the EKF's
  landmark estimates (confirmed green, tentative orange) at the default landmark height,
  their 2σ ellipses on the floor (the ``mapping_ellipses`` largest), and the EKF's robot
  pose, 2σ ellipse and path (yellow); the sessions are listed in the GUI panel. Once a
  session finishes, the map it saved is the one shown (in the map selector's auto mode).

GUI: layer toggles (the mapping layer among them), a robot selector (the camera can
follow it), relocalize (global, or in a circle around a clicked floor point), kidnap (a
``RobotCommand`` to a simulated robot, over the bus), place a beacon by clicking the
floor (through :meth:`LocalizationService.create_beacon`, the REST API's code path), and
a history slider that shows the state up to ``history_s`` seconds back while the run
goes on.

Access (:mod:`web.auth`). A websocket whose ``Origin`` is not allowed (``origins``;
default: the viewer's own address and its loopback names) is closed before it gets the
scene or is read. With the API token (``api_token``), the shared panel has only the read
controls (view, layers, robot selector, history); each browser connection signs in with
the token in its own "Sign in" folder and then gets its own write controls (relocalize,
kidnap, place beacon), and every write handler and armed floor click checks the calling
connection server-side. The writes go through the service calls of their REST twins
(``relocalize``, ``create_beacon``), which check the values; a refusal is shown to the
connection with the service's message.

Threads. :meth:`Viewer.on_snapshot` is the service listener: it runs on a filter worker
and only stores the snapshot (O(1), under a short lock). A render thread at
``render_hz`` reads the newest state and updates the viser scene nodes in place; it
idles while no browser is connected (a connecting browser gets the current state within
one period). GUI callbacks run on viser's thread pool; they set state and call the
service, never touch scene nodes.
"""

from __future__ import annotations

import contextlib
import html
import io
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from server.bus.base import Bus, Closeable, Sample
from server.protocol.keys import Keys
from server.protocol.messages import (
    BeaconObservations,
    ProtocolError,
    RobotCommand,
    Truth,
    decode,
    encode,
    encoding_of,
)
from server.service.service import LocalizationService, UnknownRobot
from server.service.session import MappingSnapshot, Snapshot
from server.store.base import BeaconKind, BeaconRecord, NotFound, StoreError
from web import geometry as geo
from web.auth import ViewerAuth, default_origins, guard_origins, origin_checker
from web.history import History

log = logging.getLogger("beaconloc.viewer")

HeadingMode = Literal["arrows", "height (Fig. 8)", "off"]
HEADING_MODES: tuple[HeadingMode, ...] = ("arrows", "height (Fig. 8)", "off")
ClickAction = Literal["beacon", "relocalize"]
NO_ROBOT = "(no robots)"
AUTO_MAP = "(auto)"
LAYERS = ("particles", "landmarks", "beacons", "paths", "truth", "mapping", "labels")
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


@dataclass
class _RobotNodes:
    """The scene nodes of one robot and what they last showed."""

    colour: geo.RGB
    handles: dict[str, Any] = field(default_factory=dict)
    seq: int = -1
    mode: tuple[Any, ...] = ()
    label: str = ""
    path_at: float = -math.inf
    path_t: float = math.nan
    truth_path_at: float = -math.inf
    visible: bool = True


@dataclass
class _MappingNodes:
    """The scene nodes of one robot's mapping session and what they last showed."""

    handles: dict[str, Any] = field(default_factory=dict)
    shown: Any = None
    """The :class:`MappingSnapshot` last drawn."""
    path_at: float = -math.inf


@dataclass(frozen=True)
class ActionResult:
    """What a GUI action did: ``ok`` and a sentence for the user."""

    ok: bool
    message: str


class Viewer:
    """The viser viewer of one :class:`LocalizationService` (see the module docstring).

    ``map_id``: the map to show (None: the GUI's choice, else the service's default map,
    else the map of the first robot, else the only map). Call :meth:`start` to serve it,
    :meth:`connect_bus` once a bus is open (true poses, beacon detections, kidnap), and
    :meth:`stop` at the end.

    ``api_token``: the REST API's token. Set, the shared panel has only read controls;
    each browser connection signs in with the token (a per-connection field) to get its
    own write controls, and every write handler refuses a connection that has not (see
    :mod:`web.auth`). None: every connection may write, as without a token on REST. The
    methods (:meth:`relocalize`, :meth:`kidnap`, :meth:`place_beacon`, ...) are the
    server's own calls and check nothing.
    """

    def __init__(
        self,
        service: LocalizationService,
        config: ViewerConfig | None = None,
        *,
        map_id: str | None = None,
        keys: Keys | None = None,
        clock: Callable[[], float] = time.monotonic,
        api_token: str | None = None,
    ) -> None:
        self.service = service
        self.auth = ViewerAuth(api_token)
        self.config = config or ViewerConfig()
        self.fixed_map = map_id
        self.clock = clock
        self.history = History(
            seconds=self.config.history_s,
            max_snapshots=self.config.max_snapshots,
            max_path=max(self.config.path_points, 1),
            mapping_keep_s=self.config.mapping_keep_s,
            clock=clock,
        )
        self._listening = False
        self._running = False
        self._server: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._render_lock = threading.RLock()
        self._state_lock = threading.Lock()
        self._bus: Bus | None = None
        self._keys = keys or Keys()
        self._decls: list[Closeable] = []
        self._cmd_seq = 0
        # scene bookkeeping (render thread, under _render_lock)
        self.nodes: dict[str, Any] = {}
        """Every scene node the viewer made, by name (for tests and tools)."""
        self._robots: dict[str, _RobotNodes] = {}
        self._mappers: dict[str, _MappingNodes] = {}
        self._mapping_active: dict[str, str] = {}
        self._mapping_revision: dict[str, tuple[str, int]] = {}
        """Robot → (map, store revision when its session was first seen)."""
        self._mapped_pending: list[tuple[str, int, float]] = []
        """Ended sessions whose map may yet be stored: (map, revision at start, ended)."""
        self.mapped_map: str | None = None
        """The map the last finished mapping session stored (auto mode shows it)."""
        self._beacons: dict[str, tuple[BeaconRecord, dict[str, Any]]] = {}
        self._lit: set[str] = set()
        self._map_key: tuple[str, int] | None = None
        self._map_checked = -math.inf
        self._status_at = -math.inf
        self._status_text = ""
        self._robot_options: tuple[str, ...] = ()
        self._map_options: tuple[str, ...] = ()
        self._follow_target: tuple[float, float] | None = None
        self._layer_state: dict[str, bool] = {}
        # GUI state (set by callbacks, read by the render pass)
        self.layers: dict[str, bool] = dict.fromkeys(LAYERS, True)
        self.heading_mode: HeadingMode = "arrows"
        self.density_shading = True
        self.seconds_ago = 0.0
        self.selected_robot: str | None = None
        self.follow = False
        self.map_choice = AUTO_MAP
        self.armed: ClickAction | None = None
        self._armed_by: int | None = None
        """The connection that armed the click action (None: the server itself)."""
        self.beacon_radius = 1.0
        self.beacon_kind: BeaconKind = "ir"
        self.beacon_z = self.config.default_beacon_z
        self.beacon_id = ""
        self.relocalize_radius = 1.0
        self.last_action = ""
        self.render_passes = 0
        self.render_errors = 0
        self.last_render_ms = 0.0
        self.gui: dict[str, Any] = {}
        """The GUI handles by name (for tests)."""
        self.client_gui: dict[int, dict[str, Any]] = {}
        """Per connection (viser client id): its own GUI handles (sign-in and, once
        signed in, write controls; only with a token)."""
        self._origins: tuple[str, ...] = ()

    # ------------------------------------------------------------------ lifecycle
    @property
    def running(self) -> bool:
        return self._running

    @property
    def port(self) -> int:
        """The port actually bound (after :meth:`start`)."""
        if self._server is None:
            return self.config.port
        return int(self._server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.config.host}:{self.port}"

    @property
    def origins(self) -> tuple[str, ...]:
        """The Origins allowed to open the websocket (after :meth:`start`)."""
        return self._origins

    @property
    def server(self) -> Any:
        """The :class:`viser.ViserServer` (None until started)."""
        return self._server

    def start(self) -> None:
        """Serve the viewer and start the render thread (idempotent)."""
        if self._running:
            return
        import viser

        if not self._listening:
            self.service.add_listener(self.on_snapshot)
            self._listening = True
        ws_log = logging.getLogger("websockets")
        if ws_log.level == logging.NOTSET:  # one INFO line per browser connection is noise
            ws_log.setLevel(logging.WARNING)
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner
            self._server = viser.ViserServer(
                host=self.config.host, port=self.config.port, label=self.config.title, verbose=False
            )
        self._origins = self.config.origins or default_origins(self.config.host, self.port)
        try:
            guard_origins(self._server, origin_checker(self._origins))
        except RuntimeError:
            with contextlib.redirect_stdout(io.StringIO()):
                self._server.stop()
            self._server = None
            raise
        self._server.on_client_connect(self._on_client_connect)
        self._server.on_client_disconnect(self._on_client_disconnect)
        self._reset_scene_state()
        self._build_gui()
        self._running = True
        self._stop.clear()
        if self.config.render_thread:
            self._thread = threading.Thread(target=self._loop, name="beaconloc-viewer", daemon=True)
            self._thread.start()
        log.info(
            "viewer at %s (%s; websocket Origins %s)",
            self.url,
            "read-only until a browser signs in with the API token"
            if self.auth.required
            else "open: no API token",
            ", ".join(self._origins),
        )

    def stop(self) -> None:
        """Stop rendering, undeclare the bus subscriptions, free the port (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        for d in reversed(self._decls):
            try:
                d.close()
            except Exception:
                log.debug("undeclaring failed", exc_info=True)
        self._decls.clear()
        self._bus = None
        if self._server is not None:
            with self._render_lock, contextlib.redirect_stdout(io.StringIO()):
                self._server.stop()
            self._server = None
        self._running = False

    def __enter__(self) -> Viewer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ inputs
    def on_snapshot(self, snap: Snapshot) -> None:
        """The service listener (a filter worker's thread): store and return, O(1)."""
        self.history.add_snapshot(snap)

    def on_truth(self, msg: Truth) -> None:
        self.history.add_truth(msg.robot_id, msg.t, msg.x, msg.y, msg.theta)

    def on_beacon_detections(self, msg: BeaconObservations) -> None:
        self.history.add_detections(list(msg.ids))

    def on_sample(self, sample: Sample) -> None:
        """A bus sample of ``robot/<id>/truth`` or ``robot/<id>/beacons`` (bus thread)."""
        parsed = self._keys.parse_robot(sample.key)
        if parsed is None:
            return
        robot_id, topic = parsed
        try:
            if topic == "truth":
                truth = decode(Truth, sample.payload)
                if truth.robot_id == robot_id:
                    self.on_truth(truth)
            elif topic == "beacons":
                obs = decode(BeaconObservations, sample.payload)
                if obs.robot_id == robot_id:
                    self.on_beacon_detections(obs)
        except ProtocolError:
            return  # the service counts malformed input; the viewer just ignores it

    def connect_bus(self, bus: Bus, keys: Keys | None = None) -> None:
        """Subscribe to every robot's ``truth`` and ``beacons`` and send commands on
        ``bus`` (called once the bus is open; any thread)."""
        if keys is not None:
            self._keys = keys
        self._decls.append(bus.subscribe(self._keys.all_robots("truth"), self.on_sample))
        self._decls.append(bus.subscribe(self._keys.all_robots("beacons"), self.on_sample))
        self._bus = bus

    # ------------------------------------------------------------------ actions
    def relocalize(
        self, robot_id: str | None = None, center: tuple[float, float] | None = None
    ) -> ActionResult:
        """Relocalize ``robot_id`` (default: the selected robot) globally, or uniformly in
        a circle of ``relocalize_radius`` around ``center``."""
        rid = robot_id or self.selected_robot
        if rid is None:
            return self._done(False, "no robot selected")
        try:
            if center is None:
                self.service.relocalize(rid, "global")
                return self._done(True, f"{rid}: relocalizing globally")
            r = self.relocalize_radius
            self.service.relocalize(rid, "circle", center=center, radius=r)
            return self._done(
                True, f"{rid}: relocalizing within {r:g} m of ({center[0]:.2f}, {center[1]:.2f})"
            )
        except (UnknownRobot, TimeoutError, ValueError) as err:
            return self._done(False, f"{rid}: relocalize failed: {err}")

    def kidnap(self, robot_id: str | None = None) -> ActionResult:
        """Send a simulated robot a kidnap command (teleport to a random free pose)."""
        rid = robot_id or self.selected_robot
        if rid is None:
            return self._done(False, "no robot selected")
        bus = self._bus
        if bus is None:
            return self._done(False, "kidnap needs the bus, which is not connected")
        with self._state_lock:
            seq = self._cmd_seq
            self._cmd_seq += 1
        cmd = RobotCommand(robot_id=rid, seq=seq, t=time.time(), kind="kidnap")
        try:
            bus.publish(
                self._keys.robot(rid, "cmd"), encode(cmd), encoding=encoding_of(RobotCommand)
            )
        except Exception as err:
            return self._done(False, f"{rid}: kidnap not sent: {err}")
        return self._done(True, f"{rid}: kidnap sent (a simulated robot jumps to a random pose)")

    def place_beacon(self, x: float, y: float) -> ActionResult:
        """Register a beacon at (x, y) on the shown map with the GUI's id, kind, radius and
        height, through ``service.create_beacon`` (what ``POST /maps/{id}/beacons`` does)."""
        map_id = self.current_map()
        if map_id is None:
            return self._done(False, "no map to place a beacon on")
        bid = self.beacon_id.strip() or self._free_beacon_id(map_id)
        try:
            record = BeaconRecord(
                id=bid,
                x=float(x),
                y=float(y),
                z=float(self.beacon_z),
                radius=float(self.beacon_radius),
                kind=self.beacon_kind,
            )
            self.service.create_beacon(map_id, record)
        except (StoreError, ValueError) as err:
            return self._done(False, f"beacon {bid} not placed: {err}")
        self._map_checked = -math.inf  # redraw the beacons on the next pass
        return self._done(
            True,
            f"beacon {bid} ({self.beacon_kind}, r {self.beacon_radius:g} m) placed at "
            f"({x:.2f}, {y:.2f}) on {map_id}",
        )

    def arm(self, action: ClickAction | None, client_id: int | None = None) -> None:
        """The next click on the floor places a beacon / relocalizes (None: disarm).
        ``client_id``: the connection that armed it (with a token, only its click runs
        the action)."""
        server = self._server
        with self._state_lock:
            was = self.armed
            self.armed = action
            self._armed_by = client_id if action is not None else None
        if server is None:
            return
        if action is not None and was is None:
            server.scene.on_click()(self._on_click)
        elif action is None and was is not None:
            server.scene.remove_click_callback(self._on_click)
        if action is not None:
            what = "place the beacon" if action == "beacon" else "relocalize around"
            self._done(True, f"click the floor to {what}")

    def home_view(self) -> ActionResult:
        """Stop following and put every browser's camera back on the whole room."""
        self.follow = False
        self._follow_target = None
        handle = self.gui.get("follow")
        if handle is not None and handle.value:
            handle.value = False
        server = self._server
        if server is not None:
            position, look_at = _home_camera(self._room())
            for client in server.get_clients().values():
                with client.atomic():
                    client.camera.position = position  # moves look_at too: set it after
                    client.camera.look_at = look_at
        return ActionResult(True, "home view")

    def floor_click(self, x: float, y: float) -> ActionResult:
        """Run the armed action at floor point (x, y) and disarm."""
        action = self.armed
        self.arm(None)
        if action == "beacon":
            return self.place_beacon(x, y)
        if action == "relocalize":
            return self.relocalize(center=(x, y))
        return ActionResult(False, "no click action armed")

    def _on_click(self, event: Any) -> None:
        client = event.client
        cid = None if client is None else client.client_id
        with self._state_lock:
            owner = self._armed_by
        if self.auth.required and (
            not self.auth.allows(cid) or (owner is not None and cid != owner)
        ):
            what = "place a beacon" if self.armed == "beacon" else "relocalize"
            self._refuse(client, f"{READ_ONLY} {what}")
            return
        hit = floor_point(event.ray_origin, event.ray_direction)
        if hit is None:
            self._done(False, "that click missed the floor")
            return
        result = self.floor_click(*hit)
        self._notify(event.client, result)

    def _done(self, ok: bool, message: str) -> ActionResult:
        self.last_action = message
        (log.info if ok else log.warning)("viewer: %s", message)
        handle = self.gui.get("action")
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
            taken = {b.id for b in self.service.store.list_beacons(map_id, limit=100_000)}
        except StoreError:
            taken = set()
        k = 1
        while f"b-view{k}" in taken:
            k += 1
        return f"b-view{k}"

    # ------------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        """The shared panel: status, the robot selector, view controls, layers, history;
        and the write controls too when no token is configured (with one, each signed-in
        connection gets its own, see :meth:`_on_client_connect`)."""
        server = self._server
        gui = server.gui
        gui.configure_theme(dark_mode=True, show_share_button=False, brand_color=(66, 165, 245))
        cfg = self.config
        room = self._room()
        server.initial_camera.position, server.initial_camera.look_at = _home_camera(room)
        g = self.gui
        open_ = not self.auth.required
        g["status"] = gui.add_html(status_html([], None, 0, 0.0))
        with gui.add_folder("Robot") as folder:
            g["robot_folder"] = folder
            g["robot"] = gui.add_dropdown("robot", (NO_ROBOT,), initial_value=NO_ROBOT)
            g["follow"] = gui.add_checkbox("camera follows", False)
            g["home"] = gui.add_button("home view")
            if open_:
                self._add_robot_actions(gui, g)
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
                self._add_beacon_form(gui, g)
        with gui.add_folder("History"):
            g["history"] = gui.add_slider(
                "history (s ago)", min=0.0, max=cfg.history_s, step=0.5, initial_value=0.0
            )
        g["action"] = gui.add_html("")
        self._wire_gui()
        if open_:
            self._wire_writes(g)

    def _add_robot_actions(self, gui: Any, h: dict[str, Any]) -> None:
        h["reloc_global"] = gui.add_button("relocalize (global)")
        h["reloc_radius"] = gui.add_number(
            "circle radius (m)", 1.0, min=0.05, max=GUI_MAX_RADIUS_M, step=0.05
        )
        h["reloc_circle"] = gui.add_button("relocalize in circle: click floor")
        h["kidnap"] = gui.add_button("kidnap (random pose)")

    def _add_beacon_form(self, gui: Any, h: dict[str, Any]) -> None:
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
        g = self.gui

        def on(name: str, fn: Callable[[Any], None]) -> None:
            g[name].on_update(lambda event: fn(event.target.value))

        def set_robot(value: str) -> None:
            self.selected_robot = None if value == NO_ROBOT else value
            self._follow_target = None

        def set_follow(value: bool) -> None:
            self.follow = bool(value)
            self._follow_target = None

        def set_layer(name: str) -> Callable[[Any], None]:
            return lambda value: self.layers.__setitem__(name, bool(value))

        on("robot", set_robot)
        on("follow", set_follow)
        for name in LAYERS:
            on(f"layer_{name}", set_layer(name))
        on("heading", lambda v: setattr(self, "heading_mode", v))
        on("density", lambda v: setattr(self, "density_shading", bool(v)))
        on("map", lambda v: setattr(self, "map_choice", v))
        on("history", lambda v: setattr(self, "seconds_ago", float(v)))
        g["home"].on_click(lambda _: self.home_view())  # no notification: the view says it

    def _wire_writes(self, h: dict[str, Any]) -> None:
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
        with self._state_lock:
            self.relocalize_radius = float(h["reloc_radius"].value)
            self.beacon_id = str(h["beacon_id"].value)
            kind = h["beacon_kind"].value
            self.beacon_kind = "radio" if kind == "radio" else "ir"
            self.beacon_radius = float(h["beacon_radius"].value)
            self.beacon_z = float(h["beacon_z"].value)

    # --- per connection (only with a token)
    def _on_client_connect(self, client: Any) -> None:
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
        with self._state_lock:
            self.client_gui[client.client_id] = h

    def _on_client_disconnect(self, client: Any) -> None:
        cid = client.client_id
        self.auth.forget(cid)
        with self._state_lock:
            self.client_gui.pop(cid, None)
            owned = self._armed_by == cid
        if owned:
            self.arm(None)

    def _private_order(self) -> float | None:
        """Where a connection's own folders go in the panel: after the Robot folder."""
        folder = self.gui.get("robot_folder")
        return None if folder is None else float(folder.order) + 0.5

    def _unlock(self, client: Any, h: dict[str, Any]) -> None:
        cid = client.client_id
        attempt = str(h["token"].value)
        h["token"].value = ""
        if not self.auth.unlock(cid, attempt):
            log.warning("viewer: a wrong API token from connection %d", cid)
            self._notify(
                client, ActionResult(False, "wrong token: not signed in, the view stays read-only")
            )
            return
        log.info("viewer: connection %d signed in", cid)
        gui = client.gui
        h["signin"].remove()
        with gui.add_folder("Robot actions", order=self._private_order()) as folder:
            h["actions"] = folder
            self._add_robot_actions(gui, h)
            with gui.add_folder("Place beacon"):
                self._add_beacon_form(gui, h)
            h["signout"] = gui.add_button("sign out")
        self._wire_writes(h)
        h["signout"].on_click(lambda event: self._sign_out(event.client, h))
        self._notify(client, ActionResult(True, "signed in: write controls unlocked"))

    def _sign_out(self, client: Any, h: dict[str, Any]) -> None:
        cid = client.client_id
        self.auth.lock(cid)
        with self._state_lock:
            owned = self._armed_by == cid
        if owned:
            self.arm(None)
        h["actions"].remove()
        self._on_client_connect(client)
        self._notify(client, ActionResult(True, "signed out: read-only"))

    # ------------------------------------------------------------------ rendering
    def _loop(self) -> None:
        period = 1.0 / self.config.render_hz
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                self.history.trim()
                server = self._server
                watched = server is not None and bool(server.get_clients())
                if watched or not self.config.idle_without_clients:
                    self.render_once()
            except Exception:
                self.render_errors += 1
                if self.render_errors <= 3 or self.render_errors % 100 == 0:
                    log.exception("viewer render pass failed (%d so far)", self.render_errors)
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def render_once(self) -> float:
        """One render pass: bring every scene node up to date. Returns its duration (ms)."""
        t0 = time.perf_counter()
        with self._render_lock:
            server = self._server
            if server is None:
                return 0.0
            now = self.clock()
            with server.atomic():
                self._update_mapping_sessions(now)
                self._update_map(now)
                self._update_layers()
                self._update_robots(now)
                self._update_mapping(now)
                self._update_beacon_lights()
                self._update_status(now)
                self._update_camera()
        self.render_passes += 1
        self.last_render_ms = (time.perf_counter() - t0) * 1e3
        return self.last_render_ms

    def _reset_scene_state(self) -> None:
        self.nodes.clear()
        self._robots.clear()
        self._beacons.clear()
        self._lit = set()
        self._map_key = None
        self._map_checked = -math.inf
        self._status_at = -math.inf
        self._status_text = ""
        self._robot_options = ()
        self._map_options = ()
        self._mappers.clear()
        self._layer_state = {}
        self.gui = {}
        self.armed = None
        server = self._server
        # No shadow maps: little to see on a flat floor, and they double the browser's work.
        server.scene.configure_default_lights(True, cast_shadow=False)
        roots = ("/map", "/landmarks", "/beacons", "/particles", "/robots", "/paths", "/truth")
        for name in (*roots, "/mapping"):
            self.nodes[name] = server.scene.add_frame(name, show_axes=False)

    # --- the map
    def current_map(self) -> str | None:
        """The map on show (see the class docstring; in auto mode the map the last
        finished mapping session stored comes first)."""
        if self.fixed_map is not None:
            return self.fixed_map
        if self.map_choice != AUTO_MAP:
            return self.map_choice
        if self.mapped_map is not None:
            return self.mapped_map
        if self.service.config.default_map is not None:
            return self.service.config.default_map
        for snap in self.history.latest_all().values():
            return snap.map_id
        maps = self.service.store.list_maps(limit=2)
        return maps[0].id if len(maps) == 1 else None

    def _room(self) -> tuple[float, float, float, float]:
        map_id = self.current_map()
        if map_id is not None:
            with contextlib.suppress(NotFound):
                room = self.service.map_model(map_id).room
                return (float(room[0]), float(room[1]), float(room[2]), float(room[3]))
        return (0.0, 0.0, 16.0, 12.0)

    def _update_map(self, now: float) -> None:
        if now - self._map_checked < self.config.map_check_s:
            return
        self._map_checked = now
        self._update_map_options()
        map_id = self.current_map()
        if map_id is None:
            return
        try:
            key = (map_id, self.service.store.revision(map_id))
        except NotFound:
            if map_id == self.mapped_map:  # deleted since: back to the usual choice
                self.mapped_map = None
            return
        if key == self._map_key:
            return
        first = self._map_key is None or self._map_key[0] != map_id
        self._map_key = key
        self._draw_map(map_id, first)

    def _update_map_options(self) -> None:
        handle = self.gui.get("map")
        if handle is None:
            return
        try:
            ids = tuple(m.id for m in self.service.store.list_maps(limit=100))
        except StoreError:
            return
        options = (AUTO_MAP, *ids)
        if options != self._map_options:
            self._map_options = options
            handle.options = options
            if handle.value not in options:
                handle.value = AUTO_MAP

    def _draw_map(self, map_id: str, first: bool) -> None:
        scene = self._server.scene
        cfg = self.config
        model = self.service.map_model(map_id)
        room = tuple(float(v) for v in model.room)
        xmin, ymin, xmax, ymax = room
        w, h = xmax - xmin, ymax - ymin
        self._add(
            "/map/grid",
            scene.add_grid,
            width=w,
            height=h,
            position=((xmin + xmax) / 2, (ymin + ymax) / 2, 0.0),
            cell_size=0.5,
            section_size=2.0,
            cell_color=(55, 58, 64),
            section_color=(95, 100, 110),
            cell_thickness=0.8,
            section_thickness=1.2,
            plane_color=(30, 32, 36),
            plane_opacity=0.6,
            shadow_opacity=0.0,
        )
        self._add(
            "/map/room",
            scene.add_line_segments,
            points=geo.closed_segments(geo.room_xy((xmin, ymin, xmax, ymax)), 0.005),
            colors=(200, 205, 215),
            thickness=0.05,
        )
        records = self.service.store.get_landmarks(map_id)
        if records:
            pts = np.array(
                [(r.x, r.y, cfg.default_landmark_z if r.z is None else r.z) for r in records],
                dtype=np.float32,
            )
        else:
            pts = np.zeros((0, 3), dtype=np.float32)
        if len(pts):
            self._add(
                "/landmarks/points",
                scene.add_point_cloud,
                points=pts,
                colors=(235, 235, 235),
                point_size=0.16,
                point_shape="circle",
                precision="float32",
            )
            stems = np.zeros((len(pts), 2, 3), dtype=np.float32)
            stems[:, 0, :2] = pts[:, :2]
            stems[:, 1] = pts
            self._add(
                "/landmarks/stems",
                scene.add_line_segments,
                points=stems,
                colors=(110, 112, 120),
                thickness=0.012,
            )
        else:
            for name in ("/landmarks/points", "/landmarks/stems"):
                self._remove(name)
        self._draw_beacons(self.service.store.list_beacons(map_id, limit=100_000))
        if first:
            cam = self._server.initial_camera
            cam.position, cam.look_at = _home_camera((xmin, ymin, xmax, ymax))

    def _draw_beacons(self, records: list[BeaconRecord]) -> None:
        scene = self._server.scene
        wanted = {b.id: b for b in records}
        for bid in list(self._beacons):
            if bid not in wanted or wanted[bid] != self._beacons[bid][0]:
                _, handles = self._beacons.pop(bid)
                for name in handles:
                    self._remove(name)
        for bid, b in wanted.items():
            if bid in self._beacons:
                continue
            colour = geo.BEACON_COLOURS.get(b.kind, (200, 200, 200))
            unlit = geo.dim(colour, 0.45)
            z = self.config.default_beacon_z if b.z is None else b.z
            base = f"/beacons/{bid}"
            verts, faces = geo.disc_mesh((b.x, b.y), b.radius, 0.01)
            handles = {
                f"{base}/disc": self._add(
                    f"{base}/disc",
                    scene.add_mesh_simple,
                    vertices=verts,
                    faces=faces,
                    color=unlit,
                    opacity=0.18,
                    side="double",
                    cast_shadow=False,
                    receive_shadow=False,
                ),
                f"{base}/ring": self._add(
                    f"{base}/ring",
                    scene.add_line_segments,
                    points=geo.closed_segments(geo.circle_xy((b.x, b.y), b.radius), 0.02),
                    colors=unlit,
                    thickness=0.035,
                ),
                f"{base}/stem": self._add(
                    f"{base}/stem",
                    scene.add_line_segments,
                    points=np.array([[[b.x, b.y, 0.0], [b.x, b.y, z]]], dtype=np.float32),
                    colors=unlit,
                    thickness=0.015,
                ),
                f"{base}/marker": self._add(
                    f"{base}/marker",
                    scene.add_icosphere,
                    radius=0.12,
                    color=unlit,
                    position=(b.x, b.y, z),
                    cast_shadow=False,
                    receive_shadow=False,
                ),
                f"{base}/label": self._add(
                    f"{base}/label",
                    scene.add_label,
                    text=f"{bid} ({b.kind.upper() if b.kind == 'ir' else b.kind})",
                    position=(b.x, b.y, z + 0.2),
                    anchor="bottom-center",
                    font_screen_scale=0.8,
                ),
            }
            self._beacons[bid] = (b, handles)
        self._lit = set()  # re-apply the lit state to new nodes

    def _update_beacon_lights(self) -> None:
        lit = self.history.lit(self.config.lit_s, self.seconds_ago) & set(self._beacons)
        if lit == self._lit:
            return
        for bid in lit ^ self._lit:
            b, handles = self._beacons[bid]
            on = bid in lit
            colour = geo.BEACON_COLOURS.get(b.kind, (200, 200, 200))
            shown = geo.lighten(colour, 0.15) if on else geo.dim(colour, 0.45)
            base = f"/beacons/{bid}"
            handles[f"{base}/disc"].color = shown
            handles[f"{base}/disc"].opacity = 0.42 if on else 0.18
            handles[f"{base}/ring"].colors = np.array(shown, dtype=np.uint8)
            handles[f"{base}/stem"].colors = np.array(shown, dtype=np.uint8)
            handles[f"{base}/marker"].color = shown
        self._lit = lit

    def lit_beacons(self) -> set[str]:
        """The beacons drawn lit in the last render pass."""
        return set(self._lit)

    # --- layers
    def _update_layers(self) -> None:
        wanted = {
            "/particles": self.layers["particles"],
            "/landmarks": self.layers["landmarks"],
            "/beacons": self.layers["beacons"],
            "/paths": self.layers["paths"],
            "/truth": self.layers["truth"],
            "/mapping": self.layers["mapping"],
        }
        for name, on in wanted.items():
            if self._layer_state.get(name) != on:
                self.nodes[name].visible = on
                self._layer_state[name] = on
        labels = self.layers["labels"]
        if self._layer_state.get("labels") != labels:
            self._layer_state["labels"] = labels
            for bid in self._beacons:
                self._beacons[bid][1][f"/beacons/{bid}/label"].visible = labels
            for nodes in self._robots.values():
                nodes.handles["label"].visible = labels and nodes.visible

    # --- robots
    def _update_robots(self, now: float) -> None:
        map_id = self._map_key[0] if self._map_key is not None else None
        ids = self.history.robot_ids()
        self._update_robot_options(ids)
        ago = self.seconds_ago
        for rid in ids:
            snap = self.history.at(rid, ago, now)
            if snap is None:
                continue
            nodes = self._robots.get(rid)
            if nodes is None:
                nodes = self._robots[rid] = self._make_robot(rid, snap)
            show = map_id is None or snap.map_id == map_id
            if show != nodes.visible:
                nodes.visible = show
                for key, handle in nodes.handles.items():
                    handle.visible = show and (key != "label" or self.layers["labels"])
            if show:
                self._draw_robot(rid, nodes, snap, now)

    def _update_robot_options(self, ids: list[str]) -> None:
        handle = self.gui.get("robot")
        options = tuple(ids) if ids else (NO_ROBOT,)
        if handle is None or options == self._robot_options:
            return
        self._robot_options = options
        handle.options = options
        if handle.value not in options or handle.value == NO_ROBOT:
            handle.value = options[0]
        self.selected_robot = None if handle.value == NO_ROBOT else handle.value

    def _make_robot(self, rid: str, snap: Snapshot) -> _RobotNodes:
        scene = self._server.scene
        colour = geo.robot_colour(self.history.colour_index(rid))
        nodes = _RobotNodes(colour=colour)
        pts = geo.particle_points(snap.particles, 0.03, False)
        h = nodes.handles
        h["cloud"] = self._add(
            f"/particles/{rid}/cloud",
            scene.add_point_cloud,
            points=pts,
            colors=colour,
            point_size=self.config.particle_size,
            point_shape="circle",
            precision="float32",
        )
        h["headings"] = self._add(
            f"/particles/{rid}/headings",
            scene.add_line_segments,
            points=geo.heading_segments(snap.particles, 0.03, self.config.heading_length, 1),
            colors=geo.dim(colour, 0.8),
            thickness=0.012,
        )
        verts, faces = geo.arrow_mesh()
        h["pose"] = self._add(
            f"/robots/{rid}/pose",
            scene.add_mesh_simple,
            vertices=verts,
            faces=faces,
            color=geo.lighten(colour, 0.1),
            side="double",
            flat_shading=True,
            cast_shadow=False,
            receive_shadow=False,
        )
        h["ellipse"] = self._add(
            f"/robots/{rid}/ellipse",
            scene.add_line_segments,
            points=geo.closed_segments(geo.circle_xy((0.0, 0.0), 0.1), 0.04),
            colors=geo.lighten(colour, 0.3),
            thickness=0.03,
        )
        h["label"] = self._add(
            f"/robots/{rid}/label",
            scene.add_label,
            text=rid,
            position=(0.0, 0.0, 0.6),
            anchor="bottom-center",
            visible=self.layers["labels"],
        )
        h["path"] = self._add(
            f"/paths/{rid}/estimate",
            scene.add_line_segments,
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=colour,
            thickness=0.03,
        )
        outline = geo.closed_segments(geo.arrow_outline(0.55, 0.4), 0.13)
        h["truth"] = self._add(
            f"/truth/{rid}/pose",
            scene.add_line_segments,
            points=outline,
            colors=(250, 250, 250),
            thickness=0.03,
            visible=False,
        )
        h["truth_path"] = self._add(
            f"/truth/{rid}/path",
            scene.add_line_segments,
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=(225, 225, 225),
            thickness=0.015,
            visible=False,
        )
        return nodes

    def _draw_robot(self, rid: str, nodes: _RobotNodes, snap: Snapshot, now: float) -> None:
        cfg = self.config
        h = nodes.handles
        mode = (self.heading_mode, self.density_shading, self.layers["particles"])
        if snap.seq != nodes.seq or mode != nodes.mode:
            fig8 = self.heading_mode == "height (Fig. 8)"
            if self.layers["particles"]:
                cloud = h["cloud"]
                pts = geo.particle_points(snap.particles, 0.03, fig8)
                if self.density_shading:
                    colours = geo.density_colours(snap.particles[:, :2], nodes.colour)
                else:
                    colours = np.array(nodes.colour, dtype=np.uint8)
                cloud.points = pts
                cloud.colors = colours
                arrows = self.heading_mode == "arrows"
                if arrows:
                    h["headings"].points = geo.heading_segments(
                        snap.particles, 0.03, cfg.heading_length, cfg.heading_arrows
                    )
                if h["headings"].visible != arrows:
                    h["headings"].visible = arrows
            x, y, theta = (float(v) for v in snap.mean)
            h["pose"].position = (x, y, 0.0)
            h["pose"].wxyz = geo.yaw_wxyz(theta)
            h["ellipse"].points = geo.closed_segments(geo.ellipse_xy(snap.mean, snap.cov), 0.04)
            h["label"].position = (x, y, 0.55)
            text = f"{rid} · {snap.health}"
            if text != nodes.label:
                h["label"].text = text
                nodes.label = text
            nodes.seq = snap.seq
            nodes.mode = mode
        path_due = now - nodes.path_at >= 1.0 / cfg.path_hz
        if path_due and self.layers["paths"] and snap.t != nodes.path_t:
            self._set_path(h["path"], self.history.path(rid, snap.t, cfg.path_points), 0.02)
            nodes.path_at = now
            nodes.path_t = snap.t
        truth = self.history.truth_at(rid, snap.t)
        if truth is None:
            if h["truth"].visible:
                h["truth"].visible = False
                h["truth_path"].visible = False
            return
        h["truth"].position = (truth[1], truth[2], 0.0)
        h["truth"].wxyz = geo.yaw_wxyz(truth[3])
        if not h["truth"].visible:
            h["truth"].visible = True
        if self.layers["truth"] and now - nodes.truth_path_at >= 1.0 / cfg.path_hz:
            true_xy = self.history.truth_path(rid, snap.t, cfg.path_points)
            self._set_path(h["truth_path"], true_xy, 0.01)
            nodes.truth_path_at = now

    @staticmethod
    def _set_path(handle: Any, xy: np.ndarray, z: float) -> None:
        if len(xy) < 2:
            if handle.visible:
                handle.visible = False
            return
        handle.points = geo.polyline_segments(xy, z)
        if not handle.visible:
            handle.visible = True

    # --- mapping sessions
    def mapping_sessions(self) -> dict[str, str]:
        """The running mapping sessions the last render pass saw: robot id → map id."""
        return dict(self._mapping_active)

    def _revision(self, map_id: str) -> int:
        try:
            return self.service.store.revision(map_id)
        except NotFound:
            return -1

    def _update_mapping_sessions(self, now: float) -> None:
        """Poll the service's running sessions (a dict copy, never a worker call); a
        session that ended and stored its map makes that map the auto choice."""
        active = self.service.mapping_sessions()
        for rid, map_id in active.items():
            known = self._mapping_revision.get(rid)
            if known is None or known[0] != map_id:
                self._mapping_revision[rid] = (map_id, self._revision(map_id))
        for rid in [r for r in self._mapping_revision if r not in active]:
            map_id, revision = self._mapping_revision.pop(rid)
            self._mapped_pending.append((map_id, revision, now))
        self._mapping_active = active
        pending = []
        for map_id, revision, ended in self._mapped_pending:
            if self._revision(map_id) > revision:  # finish stored the landmarks
                self.mapped_map = map_id
                self._map_checked = -math.inf  # draw it in this pass
            elif now - ended < MAPPED_MAP_WAIT_S:
                pending.append((map_id, revision, ended))
        self._mapped_pending = pending

    def _update_mapping(self, now: float) -> None:
        ago = self.seconds_ago
        drawn: set[str] = set()
        for rid in self.history.robot_ids():
            snap = self.history.at(rid, ago, now)
            mapping = None if snap is None else snap.mapping
            if snap is None or mapping is None or (ago <= 0.0 and rid not in self._mapping_active):
                continue
            drawn.add(rid)
            nodes = self._mappers.get(rid)
            if nodes is None:
                nodes = self._mappers[rid] = self._make_mapping(rid)
            if self.layers["mapping"]:
                self._draw_mapping(rid, nodes, snap, mapping, now)
        for rid in [r for r in self._mappers if r not in drawn]:  # finished: its map shows
            for name in self._mappers.pop(rid).handles:
                self._remove(name)

    def _make_mapping(self, rid: str) -> _MappingNodes:
        scene = self._server.scene
        base = f"/mapping/{rid}"
        nodes = _MappingNodes()
        h = nodes.handles
        h[f"{base}/landmarks"] = self._add(
            f"{base}/landmarks",
            scene.add_point_cloud,
            points=np.zeros((1, 3), dtype=np.float32),
            colors=CONFIRMED_COLOUR,
            point_size=0.14,
            point_shape="circle",
            precision="float32",
            visible=False,
        )
        h[f"{base}/ellipses"] = self._add(
            f"{base}/ellipses",
            scene.add_line_segments,
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=CONFIRMED_COLOUR,
            thickness=0.015,
            visible=False,
        )
        h[f"{base}/pose"] = self._add(
            f"{base}/pose",
            scene.add_line_segments,
            points=geo.closed_segments(geo.arrow_outline(0.5, 0.36), 0.16),
            colors=EKF_POSE_COLOUR,
            thickness=0.035,
        )
        h[f"{base}/pose_ellipse"] = self._add(
            f"{base}/pose_ellipse",
            scene.add_line_segments,
            points=geo.closed_segments(geo.circle_xy((0.0, 0.0), 0.1), 0.05),
            colors=EKF_POSE_COLOUR,
            thickness=0.02,
        )
        h[f"{base}/path"] = self._add(
            f"{base}/path",
            scene.add_line_segments,
            points=np.zeros((1, 2, 3), dtype=np.float32),
            colors=geo.dim(EKF_POSE_COLOUR, 0.8),
            thickness=0.025,
            visible=False,
        )
        return nodes

    def _draw_mapping(
        self, rid: str, nodes: _MappingNodes, snap: Snapshot, mapping: MappingSnapshot, now: float
    ) -> None:
        cfg = self.config
        base = f"/mapping/{rid}"
        h = nodes.handles
        if mapping is not nodes.shown:
            lms = mapping.landmarks
            cloud, ellipses = h[f"{base}/landmarks"], h[f"{base}/ellipses"]
            n = len(lms)
            if n:
                pts = np.empty((n, 3), dtype=np.float32)
                pts[:, :2] = lms.xy
                pts[:, 2] = cfg.default_landmark_z
                colours = np.where(
                    lms.confirmed[:, None],
                    np.array(CONFIRMED_COLOUR, dtype=np.uint8),
                    np.array(TENTATIVE_COLOUR, dtype=np.uint8),
                ).astype(np.uint8)
                cloud.points = pts
                cloud.colors = colours
                sel = np.arange(n)
                if n > cfg.mapping_ellipses:  # the largest: the small ones hardly show
                    trace = lms.cov[:, 0, 0] + lms.cov[:, 1, 1]
                    sel = np.sort(np.argsort(-trace, kind="stable")[: cfg.mapping_ellipses])
                k = cfg.mapping_ellipse_points
                segs = geo.ellipses_segments(lms.xy[sel], lms.cov[sel], 0.02, n=k)
                seg_colours = np.repeat(geo.dim_array(colours[sel], 0.8), k, axis=0)
                ellipses.points = segs
                ellipses.colors = np.repeat(seg_colours[:, None, :], 2, axis=1)
            for handle in (cloud, ellipses):
                if handle.visible != bool(n):
                    handle.visible = bool(n)
            x, y, theta = (float(v) for v in mapping.pose)
            h[f"{base}/pose"].position = (x, y, 0.0)
            h[f"{base}/pose"].wxyz = geo.yaw_wxyz(theta)
            h[f"{base}/pose_ellipse"].points = geo.closed_segments(
                geo.ellipse_xy(mapping.pose, mapping.pose_cov), 0.05
            )
            nodes.shown = mapping
        if now - nodes.path_at >= 1.0 / cfg.path_hz:
            path = self.history.mapping_path(rid, snap.t, cfg.path_points)
            self._set_path(h[f"{base}/path"], path, 0.03)
            nodes.path_at = now

    def mapping_rows(self, now: float | None = None) -> list[str]:
        """The status panel's rows of the running mapping sessions."""
        rows = []
        for rid, map_id in self._mapping_active.items():
            snap = self.history.at(rid, self.seconds_ago, now)
            rows.append(mapping_row(rid, map_id, None if snap is None else snap.mapping))
        return rows

    # --- status panel and camera
    def _update_status(self, now: float) -> None:
        if now - self._status_at < 1.0 / self.config.status_hz:
            return
        self._status_at = now
        rows = []
        for rid in self.history.robot_ids():
            snap = self.history.at(rid, self.seconds_ago, now)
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
                )
            )
        map_id = self._map_key[0] if self._map_key else None
        text = status_html(
            rows, map_id, len(self._beacons), self.seconds_ago, self.mapping_rows(now)
        )
        if text != self._status_text:
            self._status_text = text
            self.gui["status"].content = text

    def _update_camera(self) -> None:
        rid = self.selected_robot
        if not self.follow or rid is None:
            self._follow_target = None
            return
        nodes = self._robots.get(rid)
        snap = self.history.at(rid, self.seconds_ago)
        if nodes is None or snap is None:
            return
        x, y = float(snap.mean[0]), float(snap.mean[1])
        prev = self._follow_target
        for client in self._server.get_clients().values():
            cam = client.camera
            # viser moves look_at along with position: set position first, then look_at.
            if prev is None:
                cam.position = (x, y - 5.0, 6.0)
                cam.look_at = (x, y, 0.0)
            elif abs(x - prev[0]) + abs(y - prev[1]) > 1e-3:
                step = np.array([x - prev[0], y - prev[1], 0.0])
                cam.position = np.asarray(cam.position) + step
        self._follow_target = (x, y)

    # --- node bookkeeping
    def _add(self, name: str, factory: Callable[..., Any], **kwargs: Any) -> Any:
        handle = factory(name, **kwargs)
        self.nodes[name] = handle
        return handle

    def _remove(self, name: str) -> None:
        handle = self.nodes.pop(name, None)
        if handle is not None:
            with contextlib.suppress(Exception):
                handle.remove()


def _home_camera(
    room: tuple[float, float, float, float],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """Camera position and target that frame the whole room from the south, above (the
    room left of centre: the GUI panel covers the right of the page)."""
    xmin, ymin, xmax, ymax = room
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    span = max(xmax - xmin, ymax - ymin)
    tx = cx + 0.14 * span
    return (tx, ymin - 0.33 * span, 0.55 * span), (tx, cy - 0.08 * span, 0.0)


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


def _rgb(colour: geo.RGB) -> str:
    return f"rgb({colour[0]},{colour[1]},{colour[2]})"


def status_row(
    robot_id: str, colour: geo.RGB, health: str, online: bool, std: float, n_particles: int
) -> str:
    """One robot's row of the status table (HTML; ids are ``[A-Za-z0-9_-]``)."""
    hc = _rgb(geo.HEALTH_COLOURS.get(health, (200, 200, 200)))
    state = health + ("" if online else " (offline)")
    return (
        f'<tr><td><span style="color:{_rgb(colour)}">&#9632;</span> <b>{html.escape(robot_id)}'
        f'</b></td><td style="color:{hc}">&#9679; {html.escape(state)}</td>'
        f'<td style="text-align:right">{std:.2f} m</td>'
        f'<td style="text-align:right">{n_particles}</td></tr>'
    )


def mapping_row(robot_id: str, map_id: str, mapping: MappingSnapshot | None) -> str:
    """One mapping session's row: robot → map, frames, confirmed + tentative landmarks,
    the EKF's position σ."""
    if mapping is None:
        frames, confirmed, tentative, std = "0", "0", "0", "–"
    else:
        n_conf = int(np.count_nonzero(mapping.landmarks.confirmed))
        frames, confirmed = str(mapping.frames), str(n_conf)
        tentative = str(len(mapping.landmarks) - n_conf)
        c = np.asarray(mapping.pose_cov)
        std = f"{math.sqrt(max(0.0, float(c[0, 0] + c[1, 1]))):.2f} m"
    return (
        f"<tr><td><b>{html.escape(robot_id)}</b> &#8594; {html.escape(map_id)}</td>"
        f'<td style="text-align:right">{frames}</td>'
        f'<td style="text-align:right"><span style="color:{_rgb(CONFIRMED_COLOUR)}">'
        f'{confirmed}</span> + <span style="color:{_rgb(TENTATIVE_COLOUR)}">{tentative}</span>'
        f'</td><td style="text-align:right">{std}</td></tr>'
    )


def status_html(
    rows: list[str],
    map_id: str | None,
    n_beacons: int,
    seconds_ago: float,
    mapping_rows: list[str] | None = None,
) -> str:
    """The status panel: the robots' health table, the running mapping sessions, the map
    and the history position."""
    style = "width:100%;border-collapse:collapse;font-size:0.85em;line-height:1.6"
    parts = ['<div style="padding:0 0.3em">']
    if rows:
        parts.append(
            f'<table style="{style}"><tr style="opacity:0.65"><th align="left">robot</th>'
            '<th align="left">health</th><th align="right">σ xy</th>'
            '<th align="right">particles</th></tr>' + "".join(rows) + "</table>"
        )
    else:
        parts.append('<p style="opacity:0.7;margin:0.3em 0">waiting for robots…</p>')
    if mapping_rows:
        parts.append(
            f'<table style="{style}"><tr style="opacity:0.65"><th align="left">mapping</th>'
            '<th align="right">frames</th><th align="right">landmarks</th>'
            '<th align="right">σ xy</th></tr>' + "".join(mapping_rows) + "</table>"
        )
    if map_id is not None:
        parts.append(
            f'<p style="font-size:0.85em;opacity:0.8;margin:0.3em 0">map <b>'
            f"{html.escape(map_id)}</b>, {n_beacons} beacons</p>"
        )
    if seconds_ago > 0:
        parts.append(
            '<p style="font-size:0.85em;color:rgb(255,193,7);margin:0.3em 0">'
            f"&#9194; showing {seconds_ago:g} s ago (0 = live)</p>"
        )
    parts.append("</div>")
    return "".join(parts)


def action_html(ok: bool, message: str) -> str:
    colour = "rgb(102,187,106)" if ok else "rgb(239,83,80)"
    mark = "&#10004;" if ok else "&#9888;"
    return (
        f'<p style="font-size:0.85em;margin:0.2em 0.3em;color:{colour}">{mark} '
        f"{html.escape(message)}</p>"
    )
