"""A relocalize request, checked: its mode's arguments against the bounds and the map's
room, turned into the :mod:`server.core.seeding` region the filter is re-seeded in."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from server.core.seeding import Disc, PoseGaussian, Region
from server.core.seeding import Polygon as PolygonRegion
from server.protocol import bounds

RelocalizeMode = Literal["global", "circle", "polygon", "pose"]

RELOCALIZE_ARGS: dict[str, tuple[str, ...]] = {
    "global": (),
    "circle": ("center", "radius"),
    "polygon": ("polygon",),
    "pose": ("pose", "cov"),
}
"""The arguments each mode takes (and needs)."""


def relocalize_region(
    mode: RelocalizeMode,
    room: bounds.Room | None,
    *,
    center: tuple[float, float] | None = None,
    radius: float | None = None,
    polygon: Sequence[tuple[float, float]] | None = None,
    pose: tuple[float, float, float] | None = None,
    cov: Sequence[Sequence[float]] | None = None,
) -> Region | None:
    """The region of a relocalize request (None: global), every value checked against
    :mod:`server.protocol.bounds` and, when the map declares a ``room``, the region
    overlapping it plus its margin: ``ValueError`` saying which argument and why."""
    given = {
        "center": center,
        "radius": radius,
        "polygon": polygon,
        "pose": pose,
        "cov": cov,
    }
    if mode not in RELOCALIZE_ARGS:
        raise ValueError(f"mode: must be one of {', '.join(RELOCALIZE_ARGS)}, got {mode!r}")
    for name, value in given.items():
        if value is not None and name not in RELOCALIZE_ARGS[mode]:
            raise ValueError(f"{name}: does not belong to mode {mode!r}")
        if value is None and name in RELOCALIZE_ARGS[mode]:
            raise ValueError(f"{name}: mode {mode!r} needs it")
    if mode == "circle":
        c = bounds.check_point("center", center)
        r = bounds.check_radius("radius", radius, bounds.MAX_REGION_RADIUS_M)
        if room is not None:
            bounds.check_disc_overlaps_room("circle", c, r, room)
        return Disc(center=c, radius=r)
    if mode == "polygon":
        vertices = bounds.check_polygon("polygon", polygon)
        if room is not None:
            bounds.check_polygon_overlaps_room("polygon", vertices, room)
        return PolygonRegion(vertices=vertices)
    if mode == "pose":
        mean = bounds.check_pose("pose", pose)
        flat = bounds.check_cov("cov", cov, bounds.POSE_VARIANCE_CAPS)
        if room is not None:
            bounds.check_in_room("pose", mean, room)
        rows = (
            (flat[0], flat[1], flat[2]),
            (flat[3], flat[4], flat[5]),
            (flat[6], flat[7], flat[8]),
        )
        return PoseGaussian(mean=mean, cov=rows)
    return None
