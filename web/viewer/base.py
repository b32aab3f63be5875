"""What the viewer's parts draw on: the :class:`Stage` (the viser server, every scene node
by name, the shared panel's GUI handles by name), and the bookkeeping of the scene parts'
nodes (:class:`ScenePart`).

A part gets what it needs handed in by the viewer that composes it (the stage, the
:class:`~web.viewer.state.ViewState`, the config, the history, the service's reads, the
command port, a sibling's answer as a callable); it never sees the viewer or another
part. A part keeps its own state and its own scene nodes; every node it makes is also
listed in :attr:`Stage.nodes` by name (for tests and tools).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from web import geometry as geo


@dataclass(eq=False)
class Stage:
    """The viser server the parts draw in and what they made on it.

    ``server`` is None until the viewer starts and after it stops; ``nodes`` and ``gui``
    are cleared (never replaced) when it starts again.
    """

    server: Any = None
    """The :class:`viser.ViserServer` (None while the viewer is not serving)."""
    nodes: dict[str, Any] = field(default_factory=dict)
    """Every scene node the parts made, by name (render thread)."""
    gui: dict[str, Any] = field(default_factory=dict)
    """The shared panel's GUI handles, by name."""


class ScenePart:
    """A part that owns scene nodes (render thread, under the viewer's render lock).

    Args:
        stage: Where its nodes go (and are listed by name).
    """

    def __init__(self, stage: Stage) -> None:
        self.stage = stage

    @property
    def server(self) -> Any:
        """The viser server (None until the viewer starts)."""
        return self.stage.server

    def _add(self, name: str, factory: Callable[..., Any], **kwargs: Any) -> Any:
        handle = factory(name, **kwargs)
        self.stage.nodes[name] = handle
        return handle

    def _remove(self, name: str) -> None:
        handle = self.stage.nodes.pop(name, None)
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
