"""The live 3D web viewer of BeaconLoc (viser): see :mod:`web.viewer`."""

from web.viewer import ActionResult, Viewer, ViewerConfig, floor_point

__all__ = ["ActionResult", "Viewer", "ViewerConfig", "floor_point"]
