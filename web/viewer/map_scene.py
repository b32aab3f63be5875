"""The map's scene part: the floor grid, the map's occupancy grid (its occupied cells, a
float32 point cloud on the floor), the room outline, the landmarks and the beacons (lit
while detected), and which map is on show (the default-map rule,
:meth:`MapScene.current_map`, and the map selector's options)."""

from __future__ import annotations

import contextlib
import math
from typing import Any

import numpy as np

from server.service.service import LocalizationService
from server.store.base import BeaconRecord, NotFound, StoreError
from web import geometry as geo
from web.history import History
from web.viewer.base import ScenePart, Stage
from web.viewer.camera import home_camera
from web.viewer.config import AUTO_MAP, ViewerConfig
from web.viewer.state import ViewState


class MapScene(ScenePart):
    """The map on show and its scene nodes under ``/map`` (``/map/occupancy``: its
    occupancy grid's occupied cells, when it has one), ``/landmarks`` and ``/beacons``.

    Args:
        stage: Where the nodes go; its ``gui["map"]`` is the map selector.
        view: The view state: its ``fixed_map``, ``map_choice`` and ``mapped_map`` choose
            the map, its ``seconds_ago`` which beacons are lit. A mapped map deleted since
            is cleared from it.
        config: The tunables.
        service: The service, read for the maps (catalogue, map models).
        history: The snapshots (the first robot's map; the beacon detections).
    """

    def __init__(
        self,
        stage: Stage,
        view: ViewState,
        config: ViewerConfig,
        service: LocalizationService,
        history: History,
    ) -> None:
        super().__init__(stage)
        self.view = view
        self.config = config
        self.service = service
        self.history = history
        self.beacons: dict[str, tuple[BeaconRecord, dict[str, Any]]] = {}
        """Beacon id → (the record drawn, its scene nodes by name)."""
        self.map_key: tuple[str, int] | None = None
        """(map id, store revision) last drawn (None: none yet)."""
        self._lit: set[str] = set()
        self._map_checked = -math.inf
        self._map_options: tuple[str, ...] = ()

    def reset(self) -> None:
        """Forget every node (a new viser server: the viewer starts)."""
        self.beacons.clear()
        self._lit = set()
        self.map_key = None
        self._map_checked = -math.inf
        self._map_options = ()

    @property
    def shown_map(self) -> str | None:
        """The map last drawn (None: none yet)."""
        return self.map_key[0] if self.map_key is not None else None

    def redraw_soon(self) -> None:
        """Check the map (and redraw it if it changed) on the next render pass."""
        self._map_checked = -math.inf

    def current_map(self) -> str | None:
        """The map on show: the viewer's ``map_id``, else the GUI's choice, else (auto) the
        map the last finished mapping session stored, else the service's default map,
        else the map of the first robot, else the only map (None: no map to show).

        Returns:
            The map id, or None.
        """
        view = self.view
        if view.fixed_map is not None:
            return view.fixed_map
        if view.map_choice != AUTO_MAP:
            return view.map_choice
        if view.mapped_map is not None:
            return view.mapped_map
        catalogue = self.service.catalogue
        if catalogue.configured_default is not None:
            return catalogue.configured_default
        for snap in self.history.latest_all().values():
            return snap.map_id
        return catalogue.only_map()

    def room(self) -> tuple[float, float, float, float]:
        """The room of the map on show, (xmin, ymin, xmax, ymax) in the world frame
        (metres); 16 m × 12 m from the origin if there is none."""
        map_id = self.current_map()
        if map_id is not None:
            with contextlib.suppress(NotFound):
                room = self.service.map_model(map_id).room
                return (float(room[0]), float(room[1]), float(room[2]), float(room[3]))
        return (0.0, 0.0, 16.0, 12.0)

    def update(self, now: float) -> None:
        """Check the map on show at most every ``map_check_s`` and redraw it when it or
        its store revision changed (render thread).

        Args:
            now: The viewer's clock (seconds).
        """
        if now - self._map_checked < self.config.map_check_s:
            return
        self._map_checked = now
        self.update_map_options()
        map_id = self.current_map()
        if map_id is None:
            return
        try:
            key = (map_id, self.service.catalogue.revision(map_id))
        except NotFound:
            if map_id == self.view.mapped_map:  # deleted since: back to the usual choice
                self.view.mapped_map = None
            return
        if key == self.map_key:
            return
        first = self.map_key is None or self.map_key[0] != map_id
        self.map_key = key
        self._draw_map(map_id, first)

    def update_map_options(self) -> None:
        """The map selector's options: auto and the stored maps (render thread)."""
        handle = self.stage.gui.get("map")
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

    def show_labels(self, on: bool) -> None:
        """Show or hide the beacons' labels (the ``labels`` layer; render thread)."""
        for bid, (_, handles) in self.beacons.items():
            handles[f"/beacons/{bid}/label"].visible = on

    def _draw_map(self, map_id: str, first: bool) -> None:
        scene = self.server.scene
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
        records = self.service.catalogue.landmarks(map_id)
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
        self._draw_beacons(self.service.catalogue.beacons(map_id, limit=100_000))
        extent = self._draw_occupancy(map_id)
        if first:
            view = (xmin, ymin, xmax, ymax)
            if extent is not None:  # the room and the grid together
                view = (
                    min(xmin, extent[0]),
                    min(ymin, extent[1]),
                    max(xmax, extent[2]),
                    max(ymax, extent[3]),
                )
            cam = self.server.initial_camera
            cam.position, cam.look_at = home_camera(view)

    def _draw_occupancy(self, map_id: str) -> tuple[float, float, float, float] | None:
        """The map's occupancy grid as the floor: one float32 point per occupied cell (at
        most ``max_grid_points``, coarser blocks past it) at z = 0.01, square points one
        cell wide. Returns the grid's world extent (None: the map has no grid)."""
        try:
            record = self.service.catalogue.grid(map_id)
        except NotFound:  # no grid (or the map is gone meanwhile)
            self._remove("/map/occupancy")
            return None
        grid = record.to_grid()
        pts, cell = geo.occupied_cell_points(
            grid.cells,
            grid.resolution,
            grid.origin,
            z=0.01,
            max_points=self.config.max_grid_points,
        )
        self._add(
            "/map/occupancy",
            self.server.scene.add_point_cloud,
            points=pts,
            colors=(225, 228, 235),
            point_size=cell,
            point_shape="square",
            precision="float32",
            point_shading="flat",
        )
        return geo.grid_extent(grid.shape, grid.resolution, grid.origin)

    def _draw_beacons(self, records: list[BeaconRecord]) -> None:
        scene = self.server.scene
        wanted = {b.id: b for b in records}
        for bid in list(self.beacons):
            if bid not in wanted or wanted[bid] != self.beacons[bid][0]:
                _, handles = self.beacons.pop(bid)
                for name in handles:
                    self._remove(name)
        for bid, b in wanted.items():
            if bid in self.beacons:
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
            self.beacons[bid] = (b, handles)
        self._lit = set()  # re-apply the lit state to new nodes

    def update_lights(self) -> None:
        """Light the beacons some robot detected within ``lit_s`` (at the history
        position), dim the others (render thread)."""
        lit = self.history.lit(self.config.lit_s, self.view.seconds_ago) & set(self.beacons)
        if lit == self._lit:
            return
        for bid in lit ^ self._lit:
            b, handles = self.beacons[bid]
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
