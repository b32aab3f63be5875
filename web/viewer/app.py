"""The viewer's lifecycle and render loop: :class:`Viewer` owns the viser server and the
render thread, takes the inputs (the service's snapshots, the bus's true poses and beacon
detections), and composes the parts that draw and act (see :mod:`web.viewer`)."""

from __future__ import annotations

import contextlib
import io
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar, cast, overload

from server.bus.base import Bus, Closeable, Sample
from server.protocol.keys import Keys
from server.protocol.messages import BeaconObservations, ProtocolError, Truth, decode
from server.service.fleet import FleetDirectory, LocalFleet
from server.service.service import LocalizationService
from server.service.session import Snapshot
from server.store.base import BeaconKind
from web.auth import ViewerAuth, default_origins, guard_origins, origin_checker
from web.history import History
from web.viewer.actions import Actions
from web.viewer.base import Stage
from web.viewer.camera import Camera
from web.viewer.commands import ServiceCommands
from web.viewer.config import ActionResult, ClickAction, HeadingMode, ViewerConfig
from web.viewer.map_scene import MapScene
from web.viewer.mapping_scene import MappingScene
from web.viewer.panel import Panel
from web.viewer.robot_scene import RobotScene
from web.viewer.state import ViewState

log = logging.getLogger("beaconloc.viewer")

T = TypeVar("T")


class _ViewField(Generic[T]):
    """A viewer attribute that is the view state's field of the same name (the server,
    tests and tools read and set the GUI state on the viewer)."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    @overload
    def __get__(self, obj: None, objtype: type | None = None) -> _ViewField[T]: ...

    @overload
    def __get__(self, obj: Viewer, objtype: type | None = None) -> T: ...

    def __get__(self, obj: Viewer | None, objtype: type | None = None) -> T | _ViewField[T]:
        if obj is None:
            return self
        return cast(T, getattr(obj.view, self.name))

    def __set__(self, obj: Viewer, value: T) -> None:
        setattr(obj.view, self.name, value)


class Viewer:
    """The viser viewer of one :class:`LocalizationService` (see :mod:`web.viewer`).

    Call :meth:`start` to serve it, :meth:`connect_bus` once a bus is open (true poses,
    beacon detections, kidnap), and :meth:`stop` at the end.

    The viewer owns the viser server (on :attr:`stage`), the render thread, the view state
    (:attr:`view`: set by the panel's callbacks and the actions, read by the render pass;
    its fields are also the viewer's attributes of the same name, e.g. ``layers``,
    ``seconds_ago``, ``selected_robot``) and the command port (:attr:`commands`). Its
    parts draw and act, each handed what it needs: :attr:`map_scene`,
    :attr:`robot_scene`, :attr:`mapping_scene` (each with its own scene nodes),
    :attr:`panel`, :attr:`camera` and :attr:`actions` (the only writes, through the
    command port).

    Args:
        service: The service whose robots, maps and mapping sessions are shown; the
            viewer listens to its snapshots and writes through its calls.
        config: The tunables (None: the defaults).
        map_id: The map to show (None: the GUI's choice, else the service's default map,
            else the map of the first robot, else the only map).
        keys: The bus key layout (None: the default :class:`Keys`).
        clock: Monotonic seconds, for the history and the render pass (tests pass a fake).
        api_token: The REST API's token. Set, the shared panel has only read controls;
            each browser connection signs in with the token (a per-connection field) to
            get its own write controls, and every write handler refuses a connection that
            has not (see :mod:`web.auth`). None: every connection may write, as without a
            token on REST. The methods (:meth:`relocalize`, :meth:`kidnap`,
            :meth:`place_beacon`, ...) are the server's own calls and check nothing.
        fleet: The cluster's other instances (None: this server alone). With it, the
            robots other instances localize are drawn from its pose reports (pose,
            2σ ellipse, path; no particles), and a relocalize of one of them is forwarded
            to its owner.
    """

    # The view state's fields, as the viewer's attributes.
    fixed_map: _ViewField[str | None] = _ViewField()
    map_choice: _ViewField[str] = _ViewField()
    mapped_map: _ViewField[str | None] = _ViewField()
    layers: _ViewField[dict[str, bool]] = _ViewField()
    heading_mode: _ViewField[HeadingMode] = _ViewField()
    density_shading: _ViewField[bool] = _ViewField()
    seconds_ago: _ViewField[float] = _ViewField()
    selected_robot: _ViewField[str | None] = _ViewField()
    follow: _ViewField[bool] = _ViewField()
    armed: _ViewField[ClickAction | None] = _ViewField()
    relocalize_radius: _ViewField[float] = _ViewField()
    beacon_id: _ViewField[str] = _ViewField()
    beacon_kind: _ViewField[BeaconKind] = _ViewField()
    beacon_radius: _ViewField[float] = _ViewField()
    beacon_z: _ViewField[float] = _ViewField()
    last_action: _ViewField[str] = _ViewField()

    def __init__(
        self,
        service: LocalizationService,
        config: ViewerConfig | None = None,
        *,
        map_id: str | None = None,
        keys: Keys | None = None,
        clock: Callable[[], float] = time.monotonic,
        api_token: str | None = None,
        fleet: FleetDirectory | None = None,
    ) -> None:
        self.service = service
        self.fleet: FleetDirectory = fleet if fleet is not None else LocalFleet()
        self.auth = ViewerAuth(api_token)
        self.config = cfg = config or ViewerConfig()
        self.clock = clock
        self.history = History(
            seconds=cfg.history_s,
            max_snapshots=cfg.max_snapshots,
            max_path=max(cfg.path_points, 1),
            mapping_keep_s=cfg.mapping_keep_s,
            clock=clock,
        )
        self.view = view = ViewState(fixed_map=map_id, beacon_z=cfg.default_beacon_z)
        self.stage = stage = Stage()
        self._keys = keys or Keys()
        self.commands = ServiceCommands(service, self.fleet, self._keys)
        self.render_passes = 0
        self.loop_passes = 0
        """Times the render thread has gone round (rendering or, idle, not)."""
        self.render_errors = 0
        self.last_render_ms = 0.0
        self._listening = False
        self._running = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._render_lock = threading.RLock()
        self._decls: list[Closeable] = []
        self._origins: tuple[str, ...] = ()
        self._layer_state: dict[str, bool] = {}
        """Root frame (or "labels") → the visibility last applied (render thread)."""
        # the parts, each handed what it needs (and with its own scene nodes)
        self.map_scene = MapScene(stage, view, cfg, service, self.history)
        self.robot_scene = RobotScene(stage, view, cfg, self.history, self.fleet)
        self.mapping_scene = MappingScene(stage, view, cfg, service, self.history)
        self.panel = Panel(
            stage,
            view,
            cfg,
            service,
            self.history,
            self.auth,
            map_status=lambda: (self.map_scene.shown_map, len(self.map_scene.beacons)),
            mapping_rows=self.mapping_scene.mapping_rows,
        )
        self.camera = Camera(stage, view, self.history, room=self.map_scene.room)
        self.actions = Actions(
            stage,
            view,
            self.commands,
            self.auth,
            cfg,
            current_map=self.map_scene.current_map,
            on_beacon_placed=self.map_scene.redraw_soon,
        )

    @property
    def nodes(self) -> dict[str, Any]:
        """Every scene node the viewer made, by name (for tests and tools)."""
        return self.stage.nodes

    @property
    def gui(self) -> dict[str, Any]:
        """The shared panel's GUI handles by name (for tests)."""
        return self.stage.gui

    @property
    def client_gui(self) -> dict[int, dict[str, Any]]:
        """Per connection (viser client id): its own GUI handles (sign-in and, once
        signed in, write controls; only with a token)."""
        return self.actions.client_gui

    # ------------------------------------------------------------------ lifecycle
    @property
    def running(self) -> bool:
        return self._running

    @property
    def port(self) -> int:
        """The port actually bound (after :meth:`start`)."""
        if self.stage.server is None:
            return self.config.port
        return int(self.stage.server.get_port())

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
        return self.stage.server

    def start(self) -> None:
        """Serve the viewer and start the render thread (idempotent): listen to the
        service, open the viser server on ``config.host:config.port`` behind the Origin
        check, make the scene's root frames and build the shared panel.

        Raises:
            RuntimeError: The websocket's Origin check could not be installed (the port is
                freed again).
        """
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
            server = viser.ViserServer(
                host=self.config.host, port=self.config.port, label=self.config.title, verbose=False
            )
        self.stage.server = server
        self._origins = self.config.origins or default_origins(self.config.host, self.port)
        try:
            guard_origins(server, origin_checker(self._origins), self.auth.remember_address)
        except RuntimeError:
            with contextlib.redirect_stdout(io.StringIO()):
                server.stop()
            self.stage.server = None
            raise
        server.on_client_connect(self.actions.on_client_connect)
        server.on_client_disconnect(self.actions.on_client_disconnect)
        self._reset_scene_state()
        self.panel.build(self.map_scene.room())
        gui = self.stage.gui
        gui["home"].on_click(lambda _: self.home_view())  # no notification: the view says it
        if not self.auth.required:
            self.actions.wire_writes(gui)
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
        self.commands.connect(None)
        if self.stage.server is not None:
            with self._render_lock, contextlib.redirect_stdout(io.StringIO()):
                self.stage.server.stop()
            self.stage.server = None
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

    def sync_remote(self) -> None:
        """See :meth:`RobotScene.sync_remote <web.viewer.robot_scene.RobotScene.sync_remote>`
        (render thread)."""
        self.robot_scene.sync_remote()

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
        ``bus`` (called once the bus is open; any thread). The robots of other instances
        come from the fleet directory (:meth:`sync_remote`)."""
        if keys is not None:
            self._keys = keys
        self._decls.append(bus.subscribe(self._keys.all_robots("truth"), self.on_sample))
        self._decls.append(bus.subscribe(self._keys.all_robots("beacons"), self.on_sample))
        self.commands.connect(bus, self._keys)

    # ------------------------------------------------------------------ the parts' calls
    # The public calls of the parts, kept on the viewer (the server, the tests and tools
    # call them here).
    def relocalize(
        self, robot_id: str | None = None, center: tuple[float, float] | None = None
    ) -> ActionResult:
        """See :meth:`Actions.relocalize <web.viewer.actions.Actions.relocalize>`."""
        return self.actions.relocalize(robot_id, center)

    def kidnap(self, robot_id: str | None = None) -> ActionResult:
        """See :meth:`Actions.kidnap <web.viewer.actions.Actions.kidnap>`."""
        return self.actions.kidnap(robot_id)

    def place_beacon(self, x: float, y: float) -> ActionResult:
        """See :meth:`Actions.place_beacon <web.viewer.actions.Actions.place_beacon>`."""
        return self.actions.place_beacon(x, y)

    def arm(self, action: ClickAction | None, client_id: int | None = None) -> None:
        """See :meth:`Actions.arm <web.viewer.actions.Actions.arm>`."""
        self.actions.arm(action, client_id)

    def floor_click(self, x: float, y: float) -> ActionResult:
        """See :meth:`Actions.floor_click <web.viewer.actions.Actions.floor_click>`."""
        return self.actions.floor_click(x, y)

    def _on_click(self, event: Any) -> None:
        """An armed floor click from a browser (see :meth:`Actions.on_click
        <web.viewer.actions.Actions.on_click>`)."""
        self.actions.on_click(event)

    def home_view(self) -> ActionResult:
        """See :meth:`Camera.home_view <web.viewer.camera.Camera.home_view>`."""
        return self.camera.home_view()

    def current_map(self) -> str | None:
        """See :meth:`MapScene.current_map <web.viewer.map_scene.MapScene.current_map>`."""
        return self.map_scene.current_map()

    def lit_beacons(self) -> set[str]:
        """See :meth:`MapScene.lit_beacons <web.viewer.map_scene.MapScene.lit_beacons>`."""
        return self.map_scene.lit_beacons()

    def mapping_sessions(self) -> dict[str, str]:
        """See :meth:`MappingScene.mapping_sessions
        <web.viewer.mapping_scene.MappingScene.mapping_sessions>`."""
        return self.mapping_scene.mapping_sessions()

    def mapping_rows(self, now: float | None = None) -> list[str]:
        """See :meth:`MappingScene.mapping_rows
        <web.viewer.mapping_scene.MappingScene.mapping_rows>`."""
        return self.mapping_scene.mapping_rows(now)

    # ------------------------------------------------------------------ rendering
    def _loop(self) -> None:
        period = 1.0 / self.config.render_hz
        while not self._stop.is_set():
            t0 = time.perf_counter()
            try:
                self.history.trim()
                server = self.stage.server
                watched = server is not None and bool(server.get_clients())
                if watched or not self.config.idle_without_clients:
                    self.render_once()
                else:
                    with self._render_lock:
                        self.sync_remote()
            except Exception:
                self.render_errors += 1
                if self.render_errors <= 3 or self.render_errors % 100 == 0:
                    log.exception("viewer render pass failed (%d so far)", self.render_errors)
            self.loop_passes += 1
            self._stop.wait(max(0.0, period - (time.perf_counter() - t0)))

    def render_once(self) -> float:
        """One render pass: bring every scene node up to date (the render thread calls
        it at ``render_hz`` while a browser watches; without a render thread, call it
        yourself).

        Returns:
            The pass's duration in milliseconds (0.0 if the viewer is not started).
        """
        t0 = time.perf_counter()
        with self._render_lock:
            server = self.stage.server
            if server is None:
                return 0.0
            now = self.clock()
            with server.atomic():
                self.robot_scene.sync_remote()
                if self.mapping_scene.update_sessions(now):
                    self.map_scene.redraw_soon()  # a session stored its map: draw it now
                self.map_scene.update(now)
                self._update_layers()
                ids = self.history.robot_ids()
                self.panel.update_robot_options(ids)
                self.robot_scene.update(now, ids, self.map_scene.shown_map)
                self.mapping_scene.update(now)
                self.map_scene.update_lights()
                self.panel.update_status(now)
                self.camera.update(self.robot_scene.robots)
        self.render_passes += 1
        self.last_render_ms = (time.perf_counter() - t0) * 1e3
        return self.last_render_ms

    def _reset_scene_state(self) -> None:
        self.stage.nodes.clear()
        self.robot_scene.reset()
        self.map_scene.reset()
        self.panel.reset()
        self.mapping_scene.reset()
        self._layer_state = {}
        self.stage.gui.clear()
        self.view.arm(None, None)
        server = self.stage.server
        nodes = self.stage.nodes
        # No shadow maps: little to see on a flat floor, and they double the browser's work.
        server.scene.configure_default_lights(True, cast_shadow=False)
        roots = (
            "/map",
            "/landmarks",
            "/beacons",
            "/particles",
            "/robots",
            "/paths",
            "/truth",
            "/scan",
        )
        for name in (*roots, "/mapping"):
            nodes[name] = server.scene.add_frame(name, show_axes=False)

    def _update_layers(self) -> None:
        layers = self.view.layers
        wanted = {
            "/particles": layers["particles"],
            "/landmarks": layers["landmarks"],
            "/beacons": layers["beacons"],
            "/paths": layers["paths"],
            "/truth": layers["truth"],
            "/mapping": layers["mapping"],
            "/scan": layers["scan"],
        }
        for name, on in wanted.items():
            if self._layer_state.get(name) != on:
                self.stage.nodes[name].visible = on
                self._layer_state[name] = on
        labels = layers["labels"]
        if self._layer_state.get("labels") != labels:
            self._layer_state["labels"] = labels
            self.map_scene.show_labels(labels)
            self.robot_scene.show_labels(labels)
