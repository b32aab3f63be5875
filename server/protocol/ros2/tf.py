"""A robot's own transforms, as far as the adapter needs them: where its laser is on it.

``tf2_msgs/msg/TFMessage`` (``tf_static`` and ``tf``) is validated here, as tf2's
``BufferCore::setTransform`` does and within the protocol's bounds: at most
:data:`MAX_TRANSFORMS` transforms a message and :data:`MAX_FRAME_CHARS` characters a frame
id (a leading ``/`` is dropped, as tf2 drops it), no empty frame id and no frame its own
parent, every number finite, a translation within ``MAX_COORDINATE_M``, a quaternion of
norm² within 0.01 of 1 (then normalized). A message with one bad transform is refused as
a whole (:class:`TfError`), as the bus refuses any message with one bad field.

:class:`TfTree` keeps the latest transform of each child frame (static or dynamic alike:
the latest wins; at most :data:`MAX_FRAMES` frames a robot), and composes the transform of
one frame in another through their nearest common ancestor (base → ... → sensor, or base ←
footprint → sensor). :func:`planar_mount` projects it to the plane: (x, y, yaw) of the
sensor's x axis, with its z axis up, or straight down (an inverted laser: beam angles
mirrored, as amcl's transformation of ``angle_min``/``angle_increment`` into the base frame
mirrors them), or else refused (a tilted laser sees the floor or the ceiling)."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Final

from server.protocol import bounds

MAX_TRANSFORMS: Final = 1000
"""Transforms in one ``TFMessage`` at most (robot_state_publisher sends every fixed joint
of a robot in one; large robots have a few hundred)."""
MAX_FRAME_CHARS: Final = 256
"""Characters of a frame id at most (a prefixed ``fleet/robot1/base_laser_link`` has 30)."""
MAX_FRAMES: Final = 1000
"""Frames kept per robot at most (new ones beyond are refused)."""
MAX_TILT_RAD: Final = 0.05
"""A laser whose z axis is within this angle of the base's z axis (or of its opposite,
upside down) is planar; beyond, it is tilted and its scans are refused."""
QUATERNION_TOLERANCE: Final = 0.01
"""|norm² − 1| allowed of a transform's quaternion (tf2's tolerance)."""


class TfError(ValueError):
    """A transform message refused (``kind``: ``bad_value``, ``bad_frame``,
    ``too_many_transforms``, ``too_many_frames``)."""

    def __init__(self, message: str, kind: str = "bad_value") -> None:
        super().__init__(message)
        self.kind = kind


class NoChain(LookupError):
    """No chain of known transforms joins the two frames (``str()`` says why)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class Tilted(ValueError):
    """A sensor mounted neither upright nor upside down."""


Quaternion = tuple[float, float, float, float]
"""(w, x, y, z), unit."""
Vector = tuple[float, float, float]


@dataclass(frozen=True)
class Transform:
    """A rigid transform: the child frame's rotation ``q`` and origin ``t`` in its parent."""

    q: Quaternion = (1.0, 0.0, 0.0, 0.0)
    t: Vector = (0.0, 0.0, 0.0)

    def rotate(self, v: Vector) -> Vector:
        w, x, y, z = self.q
        # v + 2 w (u × v) + 2 u × (u × v), u = (x, y, z)
        cx = y * v[2] - z * v[1]
        cy = z * v[0] - x * v[2]
        cz = x * v[1] - y * v[0]
        return (
            v[0] + 2.0 * (w * cx + y * cz - z * cy),
            v[1] + 2.0 * (w * cy + z * cx - x * cz),
            v[2] + 2.0 * (w * cz + x * cy - y * cx),
        )

    def compose(self, other: Transform) -> Transform:
        """``self ∘ other``: ``other`` (given in this transform's child frame) in its parent."""
        w1, x1, y1, z1 = self.q
        w2, x2, y2, z2 = other.q
        q = (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        )
        r = self.rotate(other.t)
        return Transform(q, (self.t[0] + r[0], self.t[1] + r[1], self.t[2] + r[2]))

    def inverse(self) -> Transform:
        w, x, y, z = self.q
        conj = Transform((w, -x, -y, -z))
        r = conj.rotate(self.t)
        return Transform(conj.q, (-r[0], -r[1], -r[2]))


@dataclass(frozen=True)
class Edge:
    """One transform: ``child`` placed in ``parent``."""

    parent: str
    child: str
    transform: Transform


@dataclass(frozen=True)
class Mount:
    """A sensor's planar pose in the base frame and whether it is upside down."""

    x: float
    y: float
    yaw: float
    inverted: bool = False


def frame_id(name: str, what: str) -> str:
    """A tf2 frame id: without its leading ``/``; TfError if empty or too long."""
    text = str(name)
    if len(text) > MAX_FRAME_CHARS + 1:
        raise TfError(f"{what}: {len(text)} characters, at most {MAX_FRAME_CHARS}", "bad_frame")
    text = text.removeprefix("/")
    if not text:
        raise TfError(f"{what} is empty", "bad_frame")
    if len(text) > MAX_FRAME_CHARS:
        raise TfError(f"{what}: {len(text)} characters, at most {MAX_FRAME_CHARS}", "bad_frame")
    if not text.isprintable():
        raise TfError(f"{what} {text[:40]!r} holds control characters", "bad_frame")
    return text


def _finite(value: Any, what: str, cap: float | None = None) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise TfError(f"{what} is {v} (must be finite)")
    if cap is not None and abs(v) > cap:
        raise TfError(f"{what} is {v:g}, beyond ±{cap:g}")
    return v


def edges_of(msg: Any) -> list[Edge]:
    """The transforms of a ``tf2_msgs/msg/TFMessage``, validated (TfError: the message
    is refused)."""
    transforms = msg.transforms
    if len(transforms) > MAX_TRANSFORMS:
        raise TfError(
            f"{len(transforms)} transforms, at most {MAX_TRANSFORMS}", "too_many_transforms"
        )
    out = []
    for i, ts in enumerate(transforms):
        parent = frame_id(ts.header.frame_id, f"transforms[{i}].header.frame_id")
        child = frame_id(ts.child_frame_id, f"transforms[{i}].child_frame_id")
        name = f"transforms[{i}] ({parent} -> {child})"
        if parent == child:
            raise TfError(f"{name}: a frame cannot be its own parent", "bad_frame")
        tr, rot = ts.transform.translation, ts.transform.rotation
        cap = bounds.MAX_COORDINATE_M
        t = tuple(_finite(getattr(tr, a), f"{name}: translation.{a}", cap) for a in "xyz")
        w, x, y, z = (_finite(getattr(rot, a), f"{name}: rotation.{a}") for a in "wxyz")
        n2 = w * w + x * x + y * y + z * z
        if abs(n2 - 1.0) > QUATERNION_TOLERANCE:
            raise TfError(f"{name}: rotation of norm² {n2:g}, not a unit quaternion")
        n = math.sqrt(n2)
        q = (w / n, x / n, y / n, z / n)
        out.append(Edge(parent, child, Transform(q, (t[0], t[1], t[2]))))
    return out


class TfTree:
    """The latest transform of each child frame (not thread-safe: the caller locks)."""

    def __init__(self, max_frames: int = MAX_FRAMES) -> None:
        self.max_frames = max_frames
        self._parent: dict[str, Edge] = {}

    def __len__(self) -> int:
        return len(self._parent)

    def parent_of(self, frame: str) -> str | None:
        edge = self._parent.get(frame)
        return None if edge is None else edge.parent

    def update(self, edges: Iterable[Edge]) -> int:
        """Keep ``edges`` (each the latest of its child); TfError ``too_many_frames``, and
        nothing kept, if they would bring the frames past ``max_frames``. Returns how
        many were kept."""
        batch = {e.child: e for e in edges}
        new = sum(1 for c in batch if c not in self._parent)
        if len(self._parent) + new > self.max_frames:
            raise TfError(
                f"{new} new frames beyond the {self.max_frames} kept per robot", "too_many_frames"
            )
        self._parent.update(batch)
        return len(batch)

    def _up(self, frame: str) -> dict[str, Transform]:
        """Each ancestor of ``frame`` (itself included) → ``frame`` in that ancestor."""
        out = {frame: Transform()}
        here, acc = frame, Transform()
        while (edge := self._parent.get(here)) is not None:
            acc = edge.transform.compose(acc)
            here = edge.parent
            if here in out:  # a loop: stop where it closes
                break
            out[here] = acc
        return out

    def lookup(self, base: str, frame: str) -> Transform:
        """``frame`` in ``base``, through their nearest common ancestor (NoChain if none)."""
        if frame == base:
            return Transform()
        target = self._up(frame)
        if frame not in self._parent and base not in self._parent:
            raise NoChain(f"no transform of frame {frame!r} or {base!r} is known")
        here, acc = base, Transform()
        seen = {base}
        while True:
            if here in target:  # acc: base in `here`; target[here]: frame in `here`
                return acc.inverse().compose(target[here])
            edge = self._parent.get(here)
            if edge is None or edge.parent in seen:
                break
            acc = edge.transform.compose(acc)
            here = edge.parent
            seen.add(here)
        if frame not in self._parent:
            raise NoChain(f"no transform of frame {frame!r} is known")
        top = next(reversed(target))
        raise NoChain(f"frame {frame!r} (under {top!r}) is not connected to {base!r}")


def planar_mount(transform: Transform, max_tilt: float = MAX_TILT_RAD) -> Mount:
    """The planar pose of a sensor at ``transform`` in the base frame: the origin's x, y
    and the heading of its x axis; ``inverted`` when its z axis points down. Tilted
    (beyond ``max_tilt`` from up or down): :class:`Tilted`."""
    ex = transform.rotate((1.0, 0.0, 0.0))
    ez = transform.rotate((0.0, 0.0, 1.0))
    tilt = math.acos(max(-1.0, min(1.0, ez[2])))
    if tilt <= max_tilt:
        inverted = False
    elif math.pi - tilt <= max_tilt:
        inverted = True
    else:
        raise Tilted(
            f"its z axis is {tilt:.3f} rad from the base's (at most {max_tilt:g} from up "
            "or from down: a laser mounted upright or upside down)"
        )
    return Mount(transform.t[0], transform.t[1], math.atan2(ex[1], ex[0]), inverted)
