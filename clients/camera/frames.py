"""Camera frames of a scenario on disk: writer and reader.

Layout, inside a scenario directory (``beaconloc simulate OUT_DIR --camera``)::

    camera/camera.json          the camera and how the frames were made (below)
    camera/rgb/NNNNNN.png       8-bit RGB image at step NNNNNN (6 digits)
    camera/depth/NNNNNN.png     16-bit single-channel depth, millimetres, 0 = no reading

Frames are taken every ``frame_every`` steps (0, K, 2K, ...), rendered at the true pose of
that step. ``camera.json``: ``format`` = ``"beaconloc.camera/1"``, ``width``, ``height``,
``fx``, ``fy``, ``cx``, ``cy`` (pixels; pixel centres at integers), ``mount_height``,
``min_range``, ``max_range`` (m), ``hfov_deg``, ``depth_scale`` (metres per depth unit,
0.001), ``frame_every``, ``n_frames``, ``dark_regions`` ([[xmin, ymin, xmax, ymax, gain],
...]), ``scene_seed``, ``rgb_noise_sigma``. Extra keys are ignored.

A malformed or missing file raises :class:`CameraFormatError` naming the file and the
reason.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from clients.camera.render import CameraModel, Lighting, render
from clients.camera.scene import Scene

FORMAT = "beaconloc.camera/1"
DEPTH_SCALE = 0.001
CAMERA_DIR = "camera"
_FRAME_NAME = re.compile(r"^(\d{6})\.png$")
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1]


class CameraFormatError(ValueError):
    """A camera file is missing or malformed. ``str(err)`` reads ``"<file>: <reason>"``."""

    def __init__(self, file: str | Path, reason: str) -> None:
        self.file = str(file)
        self.reason = reason
        super().__init__(f"{file}: {reason}")


def camera_meta(
    camera: CameraModel, *, frame_every: int, n_frames: int, lighting: Lighting, scene_seed: int
) -> dict[str, Any]:
    """The ``camera.json`` content for these settings."""
    return {
        "format": FORMAT,
        "width": camera.width,
        "height": camera.height,
        "fx": camera.fx,
        "fy": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "mount_height": camera.mount_height,
        "min_range": camera.min_range,
        "max_range": camera.max_range,
        "hfov_deg": camera.hfov_deg,
        "rgb_noise_sigma": camera.rgb_noise_sigma,
        "depth_scale": DEPTH_SCALE,
        "frame_every": frame_every,
        "n_frames": n_frames,
        "dark_regions": [list(r) for r in lighting.dark_regions],
        "scene_seed": scene_seed,
    }


def frame_steps(n_steps: int, frame_every: int) -> range:
    """The steps that get a frame: 0, K, 2K, ... below ``n_steps``."""
    if frame_every < 1:
        raise ValueError(f"frame_every must be >= 1: {frame_every}")
    return range(0, n_steps, frame_every)


def write_frames(
    scenario_dir: str | Path,
    poses: NDArray[np.float64],
    *,
    scene: Scene,
    scene_seed: int,
    camera: CameraModel,
    lighting: Lighting,
    frame_every: int,
    rng: np.random.Generator,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Render the frames of true ``poses`` (n, 3) every ``frame_every`` steps into
    ``scenario_dir/camera`` (stale frames removed); returns the number written."""
    root = Path(scenario_dir) / CAMERA_DIR
    rgb_dir, depth_dir = root / "rgb", root / "depth"
    for d in (rgb_dir, depth_dir):
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.png"):
            old.unlink()
    steps = frame_steps(len(poses), frame_every)
    for i, step in enumerate(steps):
        rgb, depth = render(scene, poses[step], rng, lighting, camera=camera)
        depth_mm = np.rint(depth / DEPTH_SCALE).astype(np.uint16)  # < 65.5 m by construction
        name = f"{step:06d}.png"
        if not cv2.imwrite(str(rgb_dir / name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), _PNG_FAST):
            raise OSError(f"cannot write {rgb_dir / name}")
        if not cv2.imwrite(str(depth_dir / name), depth_mm, _PNG_FAST):
            raise OSError(f"cannot write {depth_dir / name}")
        if progress is not None:
            progress(i + 1, len(steps))
    meta = camera_meta(
        camera,
        frame_every=frame_every,
        n_frames=len(steps),
        lighting=lighting,
        scene_seed=scene_seed,
    )
    (root / "camera.json").write_text(json.dumps(meta, indent=2) + "\n")
    return len(steps)


# --------------------------------------------------------------------------- reading

_NUMBERS = ("fx", "fy", "cx", "cy", "mount_height", "min_range", "max_range", "hfov_deg")
_INTEGERS = ("width", "height", "frame_every", "n_frames", "scene_seed")


def _number(meta: dict[str, Any], key: str, path: Path, *, integer: bool = False) -> Any:
    if key not in meta:
        raise CameraFormatError(path, f"missing key {key!r}")
    value = meta[key]
    ok = isinstance(value, int) if integer else isinstance(value, int | float)
    if isinstance(value, bool) or not ok or not math.isfinite(value):
        kind = "an integer" if integer else "a finite number"
        raise CameraFormatError(path, f"key {key!r} must be {kind}, got {value!r}")
    return value


def load_camera(scenario_dir: str | Path) -> tuple[CameraModel, dict[str, Any]]:
    """The camera of a scenario and its ``camera.json`` (validated; CameraFormatError)."""
    path = Path(scenario_dir) / CAMERA_DIR / "camera.json"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CameraFormatError(
            path, "missing (was the scenario simulated with --camera?)"
        ) from None
    except OSError as err:
        raise CameraFormatError(path, f"unreadable: {err.strerror or err}") from None
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as err:
        raise CameraFormatError(path, f"not JSON: {err.msg} at line {err.lineno}") from None
    if not isinstance(meta, dict):
        raise CameraFormatError(path, "must hold a JSON object")
    if meta.get("format") != FORMAT:
        raise CameraFormatError(path, f"format must be {FORMAT!r}, got {meta.get('format')!r}")
    for key in _NUMBERS:
        _number(meta, key, path)
    for key in _INTEGERS:
        _number(meta, key, path, integer=True)
    scale = _number(meta, "depth_scale", path)
    if scale <= 0:
        raise CameraFormatError(path, f"depth_scale must be > 0, got {scale}")
    if meta["frame_every"] < 1 or meta["n_frames"] < 0:
        raise CameraFormatError(path, "frame_every must be >= 1 and n_frames >= 0")
    regions = meta.get("dark_regions", [])
    if not isinstance(regions, list) or not all(
        isinstance(r, list) and len(r) == 5 and all(isinstance(v, int | float) for v in r)
        for r in regions
    ):
        raise CameraFormatError(
            path, "dark_regions must be a list of [xmin, ymin, xmax, ymax, gain]"
        )
    try:
        camera = CameraModel(
            width=meta["width"],
            height=meta["height"],
            hfov_deg=float(meta["hfov_deg"]),
            mount_height=float(meta["mount_height"]),
            min_range=float(meta["min_range"]),
            max_range=float(meta["max_range"]),
            rgb_noise_sigma=float(meta.get("rgb_noise_sigma", 2.0)),
        )
        Lighting.dark(regions)
    except (ValueError, TypeError) as err:
        raise CameraFormatError(path, str(err)) from None
    for key in ("fx", "fy", "cx", "cy"):
        if abs(float(meta[key]) - getattr(camera, key)) > 1e-6 * max(1.0, abs(meta[key])):
            raise CameraFormatError(
                path,
                f"{key} = {meta[key]} disagrees with width, height and hfov_deg "
                f"(expected {getattr(camera, key)}; this reader models centred pinholes only)",
            )
    return camera, meta


def lighting_of(meta: dict[str, Any]) -> Lighting:
    """The :class:`Lighting` recorded in a ``camera.json``."""
    return Lighting.dark(meta.get("dark_regions", []))


def _steps_in(directory: Path) -> dict[int, Path]:
    if not directory.is_dir():
        raise CameraFormatError(directory, "missing directory")
    found: dict[int, Path] = {}
    for entry in directory.iterdir():
        match = _FRAME_NAME.match(entry.name)
        if match:
            found[int(match.group(1))] = entry
        elif entry.suffix.lower() == ".png":
            raise CameraFormatError(entry, "frame file names must be 6-digit steps (NNNNNN.png)")
    return found


def read_frame(
    rgb_path: Path, depth_path: Path, camera: CameraModel, depth_scale: float
) -> tuple[NDArray[np.uint8], NDArray[np.float32]]:
    """One frame: rgb (H, W, 3) uint8 RGB and depth (H, W) float32 metres."""
    bgr = cv2.imread(str(rgb_path), cv2.IMREAD_UNCHANGED)
    shape = (camera.height, camera.width)
    if bgr is None:
        raise CameraFormatError(rgb_path, "missing or not a readable image")
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3 or bgr.shape[:2] != shape:
        raise CameraFormatError(
            rgb_path,
            f"must be an 8-bit RGB image of {shape[1]} x {shape[0]}, got {bgr.shape} {bgr.dtype}",
        )
    raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise CameraFormatError(depth_path, "missing or not a readable image")
    if raw.dtype != np.uint16 or raw.ndim != 2 or raw.shape != shape:
        raise CameraFormatError(
            depth_path,
            f"must be a 16-bit single-channel image of {shape[1]} x {shape[0]}, "
            f"got {raw.shape} {raw.dtype}",
        )
    rgb = np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)
    return rgb, (raw.astype(np.float32) * np.float32(depth_scale))


def iter_frames(
    scenario_dir: str | Path, *, steps: Sequence[int] | None = None
) -> Iterator[tuple[int, NDArray[np.uint8], NDArray[np.float32]]]:
    """(step, rgb (H, W, 3) uint8, depth (H, W) float32 metres) of each frame, by step.

    ``steps``: only these (each must have a frame). Raises CameraFormatError (camera.json
    malformed, an rgb frame without its depth or the other way round, an unreadable image,
    a wrong size or type, fewer frames than ``n_frames``)."""
    camera, meta = load_camera(scenario_dir)
    root = Path(scenario_dir) / CAMERA_DIR
    rgb_files, depth_files = _steps_in(root / "rgb"), _steps_in(root / "depth")
    for step in sorted(set(rgb_files) ^ set(depth_files)):
        have, lack = ("rgb", "depth") if step in rgb_files else ("depth", "rgb")
        raise CameraFormatError(
            root / lack / f"{step:06d}.png", f"missing (the {have} frame exists)"
        )
    if len(rgb_files) != meta["n_frames"]:
        raise CameraFormatError(
            root / "camera.json", f"n_frames = {meta['n_frames']} but {len(rgb_files)} frames found"
        )
    wanted = sorted(rgb_files) if steps is None else list(steps)
    for step in wanted:
        if step not in rgb_files:
            raise CameraFormatError(root / "rgb" / f"{step:06d}.png", "missing")
        rgb, depth = read_frame(rgb_files[step], depth_files[step], camera, meta["depth_scale"])
        yield step, rgb, depth
