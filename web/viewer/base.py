"""What the viewer's parts share: a handle on the :class:`~web.viewer.app.Viewer` that
composes them, and (scene parts) the bookkeeping of the scene nodes they make.

A part keeps its own state and its own scene nodes; the GUI state that callbacks set and
render passes read (layers, history position, selected robot, form values) stays on the
viewer, where every part and the tests see it. Every node a part makes is also listed in
:attr:`Viewer.nodes` by name (for tests and tools).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from web import geometry as geo

if TYPE_CHECKING:
    from server.service.service import LocalizationService
    from web.history import History
    from web.viewer.app import Viewer
    from web.viewer.config import ViewerConfig


class Part:
    """One part of a :class:`Viewer` (its scene parts, GUI panel, camera, write actions).

    Args:
        viewer: The viewer that composes this part; the part reads the viewer's config,
            service, history and GUI state through it.
    """

    def __init__(self, viewer: Viewer) -> None:
        self.viewer = viewer

    @property
    def config(self) -> ViewerConfig:
        return self.viewer.config

    @property
    def service(self) -> LocalizationService:
        return self.viewer.service

    @property
    def history(self) -> History:
        return self.viewer.history

    @property
    def server(self) -> Any:
        """The viewer's :class:`viser.ViserServer` (None until started)."""
        return self.viewer.server


class ScenePart(Part):
    """A part that owns scene nodes (render thread, under the viewer's render lock)."""

    def _add(self, name: str, factory: Callable[..., Any], **kwargs: Any) -> Any:
        handle = factory(name, **kwargs)
        self.viewer.nodes[name] = handle
        return handle

    def _remove(self, name: str) -> None:
        handle = self.viewer.nodes.pop(name, None)
        if handle is not None:
            with contextlib.suppress(Exception):
                handle.remove()

    @staticmethod
    def _set_path(handle: Any, xy: np.ndarray, z: float) -> None:
        if len(xy) < 2:
            if handle.visible:
                handle.visible = False
            return
        handle.points = geo.polyline_segments(xy, z)
        if not handle.visible:
            handle.visible = True
