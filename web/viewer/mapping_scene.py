"""The mapping sessions' scene part: per running session (``POST /api/v1/mapping``), the
map as it grows (the EKF's landmark estimates, confirmed green and tentative orange, with
their 2σ ellipses on the floor) and the EKF's robot pose, 2σ ellipse and path (yellow).
Once a session ends and its map is stored, that map is the auto choice of the map scene
(:attr:`MappingScene.mapped_map`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from server.service.service import LocalizationService
from server.service.session import MappingSnapshot, Snapshot
from server.store.base import NotFound
from web import geometry as geo
from web.history import History
from web.viewer.base import ScenePart, Stage
from web.viewer.config import (
    CONFIRMED_COLOUR,
    EKF_POSE_COLOUR,
    MAPPED_MAP_WAIT_S,
    TENTATIVE_COLOUR,
    ViewerConfig,
)
from web.viewer.state import ViewState
from web.viewer.status import mapping_row


@dataclass
class _MappingNodes:
    """The scene nodes of one robot's mapping session and what they last showed."""

    handles: dict[str, Any] = field(default_factory=dict)
    shown: Any = None
    """The :class:`MappingSnapshot` last drawn."""
    path_at: float = -math.inf


class MappingScene(ScenePart):
    """The running mapping sessions and their scene nodes under ``/mapping``.

    Args:
        stage: Where the nodes go.
        view: The view state: its ``seconds_ago`` and ``layers`` choose what is drawn; a
            finished session's stored map becomes its ``mapped_map``.
        config: The tunables.
        service: The service, read for its running sessions and the maps' revisions.
        history: The snapshots (each carries its session's EKF).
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
        self._mappers: dict[str, _MappingNodes] = {}
        self._mapping_active: dict[str, str] = {}
        self._mapping_revision: dict[str, tuple[str, int]] = {}
        """Robot → (map, store revision when its session was first seen)."""
        self._mapped_pending: list[tuple[str, int, float]] = []
        """Ended sessions whose map may yet be stored: (map, revision at start, ended)."""

    def reset(self) -> None:
        """Forget every node (a new viser server: the viewer starts); the sessions seen
        and the map the last one stored are kept."""
        self._mappers.clear()

    def mapping_sessions(self) -> dict[str, str]:
        """The running mapping sessions the last render pass saw: robot id → map id."""
        return dict(self._mapping_active)

    def _revision(self, map_id: str) -> int:
        try:
            return self.service.catalogue.revision(map_id)
        except NotFound:
            return -1

    def update_sessions(self, now: float) -> bool:
        """Poll the service's running sessions (a dict copy, never a worker call); a
        session that ended and stored its map makes that map the auto choice
        (``view.mapped_map``).

        Args:
            now: The viewer's clock (seconds).

        Returns:
            Whether a session's map was found stored in this call (the map scene should
            check its map now).
        """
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
        stored = False
        for map_id, revision, ended in self._mapped_pending:
            if self._revision(map_id) > revision:  # finish stored the landmarks
                self.view.mapped_map = map_id
                stored = True
            elif now - ended < MAPPED_MAP_WAIT_S:
                pending.append((map_id, revision, ended))
        self._mapped_pending = pending
        return stored

    def update(self, now: float) -> None:
        """Draw each running session's EKF at the history position (live: only the
        sessions still running); a finished session's nodes go, its map shows (render
        thread).

        Args:
            now: The viewer's clock (seconds).
        """
        ago = self.view.seconds_ago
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
            if self.view.layers["mapping"]:
                self._draw_mapping(rid, nodes, snap, mapping, now)
        for rid in [r for r in self._mappers if r not in drawn]:  # finished: its map shows
            for name in self._mappers.pop(rid).handles:
                self._remove(name)

    def _make_mapping(self, rid: str) -> _MappingNodes:
        scene = self.server.scene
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
            snap = self.history.at(rid, self.view.seconds_ago, now)
            rows.append(mapping_row(rid, map_id, None if snap is None else snap.mapping))
        return rows
