"""The robots' scene part: per robot, in its own colour, the particle cloud (shaded by
local density) with heading arrows or heading as height (Fig. 8), the estimated pose (the
best mode's mean) with its label and path, one 95 % position ellipse per mode of the
belief (dimmed by the mode's weight, which a label beside it gives while there is more
than one), and the true pose and path when its simulator publishes ``truth``; for the
selected robot, its latest laser scan (the beams' ends) at its estimated pose. A robot
another instance localizes comes from the fleet directory's newest pose report of it
(:meth:`RobotScene.sync_remote`): its pose, modes and path, its label naming that
instance, and one particle at its mean; it is pruned once the directory no longer lists
it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.core.modes import Mode
from server.protocol.messages import PoseReport
from server.service.fleet import FleetDirectory, remote_pose
from server.service.session import Snapshot
from web import geometry as geo
from web.history import History
from web.viewer.base import ScenePart, Stage
from web.viewer.config import ViewerConfig
from web.viewer.state import ViewState
from web.viewer.status import health_text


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
    modes: list[tuple[Any, Any]] = field(default_factory=list)
    """Per mode slot k: its ellipse and weight label nodes (made as modes first need them)."""
    n_modes: int = 0
    """How many of the slots show a mode now (the others are hidden)."""


def shown_modes(snap: Snapshot) -> tuple[Mode, ...]:
    """The modes a snapshot draws: its own, or its estimate as one mode of weight 1 (a
    report without modes)."""
    return snap.modes or (Mode(mean=snap.mean, cov=snap.cov, weight=1.0),)


class RobotScene(ScenePart):
    """Every robot's scene nodes under ``/particles``, ``/robots``, ``/paths`` and
    ``/truth``, and the selected robot's laser scan at ``/scan/points``.

    Args:
        stage: Where the nodes go.
        view: The view state: its ``seconds_ago``, ``layers``, ``heading_mode`` and
            ``density_shading`` choose what is drawn.
        config: The tunables.
        history: The snapshots and true poses drawn; the other instances' robots are
            added to it (:meth:`sync_remote`).
        fleet: The cluster's directory: who owns a robot, the others' pose reports.
    """

    def __init__(
        self,
        stage: Stage,
        view: ViewState,
        config: ViewerConfig,
        history: History,
        fleet: FleetDirectory,
    ) -> None:
        super().__init__(stage)
        self.view = view
        self.config = config
        self.history = history
        self.fleet = fleet
        self.robots: dict[str, _RobotNodes] = {}
        """Robot id → its scene nodes and what they last showed."""
        self.remote: dict[str, str] = {}
        """Robot id → the instance whose report was drawn, for the robots the fleet
        directory lists as other instances' (render thread; shown in the label)."""
        self._remote_seen: dict[str, PoseReport] = {}
        """Robot id → the directory's report last drawn (render thread)."""
        self._scan_drawn: tuple[str, int, object] | None = None
        """(robot, snapshot seq, scan) of the scan last drawn (None: none shown)."""

    def reset(self) -> None:
        """Forget every node (a new viser server: the viewer starts)."""
        self.robots.clear()
        self._scan_drawn = None

    def sync_remote(self) -> None:
        """Draw the robots other instances localize from the fleet directory (its newest,
        highest-epoch, not yet forgotten report of each) and prune those it no longer
        lists (render thread, before the robots' pass). This instance's own robots come
        from its service, with their particles."""
        listed: dict[str, PoseReport] = {}
        for rid in self.fleet.remote_robots():
            rep = self.fleet.report(rid)
            if rep is not None:
                listed[rid] = rep
        for rid, rep in listed.items():
            if self._remote_seen.get(rid) is not rep:
                self._remote_seen[rid] = rep
                self.remote[rid] = rep.shard
                self.history.add_remote(remote_pose(rep))
        for rid in [r for r in self._remote_seen if r not in listed]:
            del self._remote_seen[rid]
            if self.fleet.owner(rid).local:  # handed to this instance: its service draws it
                self.remote.pop(rid, None)
            else:
                self.forget(rid)
                self.history.forget(rid)

    def forget(self, robot_id: str) -> None:
        """Remove the robot's scene nodes (a remote robot the directory no longer lists;
        render thread)."""
        self.remote.pop(robot_id, None)
        nodes = self.robots.pop(robot_id, None)
        if nodes is not None:
            for handle in nodes.handles.values():
                self._remove(str(handle.name))
            for ellipse, weight in nodes.modes:
                self._remove(str(ellipse.name))
                self._remove(str(weight.name))

    def show_labels(self, on: bool) -> None:
        """Show or hide every robot's labels (the ``labels`` layer; render thread)."""
        for nodes in self.robots.values():
            nodes.handles["label"].visible = on and nodes.visible
            self._show_modes(nodes)

    def update(self, now: float, ids: list[str], map_id: str | None) -> None:
        """Draw the robots at the history position; a robot on another map than the one
        shown is hidden (render thread).

        Args:
            now: The viewer's clock (seconds).
            ids: The robots the history knows, in their order.
            map_id: The map on show (None: none yet; every robot is shown).
        """
        ago = self.view.seconds_ago
        for rid in ids:
            snap = self.history.at(rid, ago, now)
            if snap is None:
                continue
            nodes = self.robots.get(rid)
            if nodes is None:
                nodes = self.robots[rid] = self._make_robot(rid, snap)
            show = map_id is None or snap.map_id == map_id
            if show != nodes.visible:
                nodes.visible = show
                for key, handle in nodes.handles.items():
                    handle.visible = show and (key != "label" or self.view.layers["labels"])
                self._show_modes(nodes)
            if show:
                self._draw_robot(rid, nodes, snap, now)
        self._draw_scan(now, map_id)

    def _draw_scan(self, now: float, map_id: str | None) -> None:
        """The selected robot's latest laser scan (its snapshot's, at the history position)
        as the ends of its beams with a return, placed by the snapshot's estimate: where
        the scan falls on the map says how well the estimate fits it. Hidden when the
        robot has no scan or is on another map than the one shown."""
        rid = self.view.selected_robot
        snap = None if rid is None else self.history.at(rid, self.view.seconds_ago, now)
        scan = None if snap is None else snap.scan
        if snap is None or scan is None or (map_id is not None and snap.map_id != map_id):
            handle = self.stage.nodes.get("/scan/points")
            if handle is not None and handle.visible:
                handle.visible = False
            self._scan_drawn = None
            return
        key = (snap.robot_id, snap.seq, scan)
        if self._scan_drawn == key:
            return
        x, y, theta = (float(v) for v in snap.mean)
        pts = geo.scan_points(
            scan.ranges,
            scan.angles,
            scan.range_min,
            scan.range_max,
            scan.sensor_pose,
            (x, y, theta),
        )
        nodes = self.robots.get(snap.robot_id)
        colour = geo.lighten(nodes.colour, 0.35) if nodes is not None else (255, 255, 255)
        self._add(
            "/scan/points",
            self.server.scene.add_point_cloud,
            points=pts,
            colors=colour,
            point_size=self.config.scan_point_size,
            point_shape="circle",
            precision="float32",
        )
        self._scan_drawn = key

    def _make_robot(self, rid: str, snap: Snapshot) -> _RobotNodes:
        scene = self.server.scene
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
        h["label"] = self._add(
            f"/robots/{rid}/label",
            scene.add_label,
            text=rid,
            position=(0.0, 0.0, 0.6),
            anchor="bottom-center",
            visible=self.view.layers["labels"],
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

    def _draw_modes(self, rid: str, nodes: _RobotNodes, modes: tuple[Mode, ...]) -> None:
        """One 95 % position ellipse per mode at z = 0.04, coloured by its weight; with
        more than one mode, each weight as a label at the ellipse's far +y point."""
        scene = self.server.scene
        while len(nodes.modes) < len(modes):
            k = len(nodes.modes)
            ellipse = self._add(
                f"/robots/{rid}/modes/{k}/ellipse",
                scene.add_line_segments,
                points=np.zeros((1, 2, 3), dtype=np.float32),
                colors=geo.lighten(nodes.colour, 0.3),
                thickness=0.03,
            )
            weight = self._add(
                f"/robots/{rid}/modes/{k}/weight",
                scene.add_label,
                text="",
                anchor="bottom-center",
                visible=False,
            )
            nodes.modes.append((ellipse, weight))
        for (ellipse, weight), mode in zip(nodes.modes, modes, strict=False):
            segs = geo.mode_ellipse_segments(mode.mean, mode.cov, 0.04)
            ellipse.points = segs
            colour = np.array(geo.mode_colour(nodes.colour, mode.weight), dtype=np.uint8)
            if not np.array_equal(ellipse.colors, colour):
                ellipse.colors = colour
            top = int(np.argmax(segs[:, 0, 1]))
            weight.position = (float(segs[top, 0, 0]), float(segs[top, 0, 1]), 0.1)
            text = geo.weight_text(mode.weight)
            if weight.text != text:
                weight.text = text
        if len(modes) != nodes.n_modes:
            nodes.n_modes = len(modes)
            self._show_modes(nodes)

    def _show_modes(self, nodes: _RobotNodes) -> None:
        """The mode slots' visibility: the first ``n_modes`` ellipses while the robot is
        shown; their weight labels too when there are several and labels are on."""
        labels = self.view.layers["labels"] and nodes.n_modes > 1
        for k, (ellipse, weight) in enumerate(nodes.modes):
            on = nodes.visible and k < nodes.n_modes
            if ellipse.visible != on:
                ellipse.visible = on
            if weight.visible != (on and labels):
                weight.visible = on and labels

    def _draw_robot(self, rid: str, nodes: _RobotNodes, snap: Snapshot, now: float) -> None:
        cfg = self.config
        h = nodes.handles
        mode = (
            self.view.heading_mode,
            self.view.density_shading,
            self.view.layers["particles"],
        )
        if snap.seq != nodes.seq or mode != nodes.mode:
            fig8 = self.view.heading_mode == "height (Fig. 8)"
            if self.view.layers["particles"]:
                cloud = h["cloud"]
                pts = geo.particle_points(snap.particles, 0.03, fig8)
                if self.view.density_shading:
                    colours = geo.density_colours(snap.particles[:, :2], nodes.colour)
                else:
                    colours = np.array(nodes.colour, dtype=np.uint8)
                cloud.points = pts
                cloud.colors = colours
                arrows = self.view.heading_mode == "arrows"
                if arrows:
                    h["headings"].points = geo.heading_segments(
                        snap.particles, 0.03, cfg.heading_length, cfg.heading_arrows
                    )
                if h["headings"].visible != arrows:
                    h["headings"].visible = arrows
            x, y, theta = (float(v) for v in snap.mean)
            h["pose"].position = (x, y, 0.0)
            h["pose"].wxyz = geo.yaw_wxyz(theta)
            modes = shown_modes(snap)
            self._draw_modes(rid, nodes, modes)
            h["label"].position = (x, y, 0.55)
            remote = not self.fleet.owner(rid).local
            shard = self.remote.get(rid) if remote else None
            state = health_text(snap.health, modes)
            text = f"{rid} · {state}" + (f" · on {shard}" if shard else "")
            if text != nodes.label:
                h["label"].text = text
                nodes.label = text
            nodes.seq = snap.seq
            nodes.mode = mode
        path_due = now - nodes.path_at >= 1.0 / cfg.path_hz
        if path_due and self.view.layers["paths"] and snap.t != nodes.path_t:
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
        if self.view.layers["truth"] and now - nodes.truth_path_at >= 1.0 / cfg.path_hz:
            true_xy = self.history.truth_path(rid, snap.t, cfg.path_points)
            self._set_path(h["truth_path"], true_xy, 0.01)
            nodes.truth_path_at = now
