"""The simulated RGB-D camera and the robot-side SIFT front end (issue 6).

It imports ``server.protocol`` at most, never ``server.core`` or ``server.service``; every
random draw comes from a passed ``numpy.random.Generator``.

- :mod:`clients.camera.scene`: :func:`make_scene`, the procedural textured room of the
  simulator's world (walls with posters, interior objects, floor, ceiling).
- :mod:`clients.camera.render`: :class:`CameraModel`, :class:`Lighting`, :func:`render`
  (RGB + Kinect-like depth, ray cast in numpy).
- :mod:`clients.camera.frontend`: :func:`extract` -> :class:`Features` (SIFT, depth, 3-D
  points in the robot frame).
- :mod:`clients.camera.frames`: the frames of a scenario on disk
  (:func:`write_frames`, :func:`load_camera`, :func:`iter_frames`).
- :mod:`clients.camera.bench`: ``beaconloc bench camera``.
"""

from clients.camera.frames import CameraFormatError as CameraFormatError
from clients.camera.frames import iter_frames as iter_frames
from clients.camera.frames import load_camera as load_camera
from clients.camera.frames import write_frames as write_frames
from clients.camera.frontend import DEFAULT_OPTIONS as DEFAULT_OPTIONS
from clients.camera.frontend import Features as Features
from clients.camera.frontend import SiftOptions as SiftOptions
from clients.camera.frontend import extract as extract
from clients.camera.render import CameraModel as CameraModel
from clients.camera.render import Lighting as Lighting
from clients.camera.render import depth_sigma as depth_sigma
from clients.camera.render import render as render
from clients.camera.scene import Rect as Rect
from clients.camera.scene import Scene as Scene
from clients.camera.scene import make_scene as make_scene

__all__ = [
    "DEFAULT_OPTIONS",
    "CameraFormatError",
    "CameraModel",
    "Features",
    "Lighting",
    "Rect",
    "Scene",
    "SiftOptions",
    "depth_sigma",
    "extract",
    "iter_frames",
    "load_camera",
    "make_scene",
    "render",
    "write_frames",
]
