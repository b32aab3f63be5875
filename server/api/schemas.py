"""Request and response bodies of the REST API (``XxxCreate`` in, ``XxxPublic`` out).

Units: metres, radians, seconds; world frame. Covariances are row-major nested lists.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

Id = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$", examples=["lab-1"])]
Finite = Annotated[float, Field(allow_inf_nan=False)]
MAX_LANDMARKS = 100_000


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LandmarkIn(Strict):
    id: Annotated[int, Field(ge=0, le=2**62)]
    x: Finite
    y: Finite
    z: Finite | None = None
    cov: Annotated[list[list[Finite]], Field(min_length=2, max_length=2)] | None = None
    """2×2 xy covariance (m²)."""
    observations: Annotated[int, Field(ge=0)] = 0
    descriptor: Annotated[str, Field(max_length=4096)] | None = None
    """Base64 of the landmark's visual descriptor (SIFT), where the map has one."""

    @field_validator("cov")
    @classmethod
    def _square(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        if v is not None and any(len(row) != 2 for row in v):
            raise ValueError("cov must be a 2×2 matrix")
        return v


class LandmarkPublic(LandmarkIn):
    pass


class MapCreate(Strict):
    id: Id
    name: str = Field("", max_length=200)
    room: Annotated[list[Finite], Field(min_length=4, max_length=4)] | None = None
    """[xmin, ymin, xmax, ymax] in metres; derived from the landmarks and beacons if absent."""
    landmarks: Annotated[list[LandmarkIn], Field(max_length=MAX_LANDMARKS)] = []

    @field_validator("room")
    @classmethod
    def _ordered(cls, v: list[float] | None) -> list[float] | None:
        if v is not None and not (v[0] < v[2] and v[1] < v[3]):
            raise ValueError("room must be [xmin, ymin, xmax, ymax] with xmin < xmax, ymin < ymax")
        return v


class MapSummary(BaseModel):
    id: str
    name: str
    frame: str
    room: list[float] | None
    source: str
    landmark_count: int
    beacon_count: int
    revision: int
    created_at: float
    updated_at: float


class MapPublic(MapSummary):
    landmarks: list[LandmarkPublic]


class MapList(BaseModel):
    items: list[MapSummary]
    total: int
    limit: int
    offset: int


class LandmarksUpload(Strict):
    landmarks: Annotated[list[LandmarkIn], Field(max_length=MAX_LANDMARKS)]


class MapFileLandmark(BaseModel):
    id: int
    x: float
    y: float
    z: float | None = None
    cov: list[list[float]] | None = None
    observations: int = 0


class MapFile(BaseModel):
    """A map file from ``beaconloc map build`` (format ``beaconloc.map/1``)."""

    format: Literal["beaconloc.map/1"] = "beaconloc.map/1"
    id: Id
    name: str = ""
    frame: str = "world"
    room: list[Finite] | None = None
    source: str = ""
    landmarks: Annotated[list[LandmarkIn], Field(max_length=MAX_LANDMARKS)]


class BeaconCreate(Strict):
    id: Id
    x: Finite
    y: Finite
    z: Finite | None = None
    radius: Annotated[float, Field(gt=0, allow_inf_nan=False)]
    kind: Literal["ir", "radio"] = "ir"
    tx_power_dbm: Finite | None = None
    path_loss_exponent: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    sigma_db: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None


class BeaconUpdate(Strict):
    x: Finite | None = None
    y: Finite | None = None
    z: Finite | None = None
    radius: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    kind: Literal["ir", "radio"] | None = None
    tx_power_dbm: Finite | None = None
    path_loss_exponent: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None
    sigma_db: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None


class BeaconPublic(BeaconCreate):
    model_config = ConfigDict(extra="ignore")
    map_id: str
    created_at: float
    updated_at: float


class BeaconList(BaseModel):
    items: list[BeaconPublic]
    total: int
    limit: int
    offset: int


FiniteOut = Annotated[float, Field(allow_inf_nan=False)]
"""A finite number in a response (no range cap: outputs are not inputs)."""


class PosePublic(BaseModel):
    """A robot's latest estimate. Every number is finite, never null: a filter whose
    particles went non-finite is re-seeded and reported ``lost`` instead (building this
    model from a NaN raises, so it can never be served)."""

    robot_id: str
    t: FiniteOut
    """Robot time (s) of the last update."""
    server_time: FiniteOut
    x: FiniteOut
    y: FiniteOut
    theta: FiniteOut
    cov: Annotated[
        list[Annotated[list[FiniteOut], Field(min_length=3, max_length=3)]],
        Field(min_length=3, max_length=3),
    ]
    """3×3 covariance of (x, y, theta)."""
    position_std: FiniteOut
    heading_std: FiniteOut
    health: Literal["tracking", "uncertain", "lost"]
    n_particles: int
    map_id: str


class RobotPublic(BaseModel):
    """A robot the server knows. ``health`` is ``"unbound"`` (with ``map_id`` and ``pose``
    null and ``unbound_reason`` saying why) after its map was deleted with
    ``DELETE /maps/{map_id}?force=true``: its messages are then rejected (counted as
    ``no_map``) until ``PUT /robots/{robot_id}/map`` gives it a map again."""

    robot_id: str
    online: bool
    map_id: str | None
    health: Literal["tracking", "uncertain", "lost", "unbound"] | None
    last_seen: float
    counters: dict[str, int]
    pose: PosePublic | None
    unbound_reason: str | None = None


class RobotList(BaseModel):
    items: list[RobotPublic]
    total: int = 0
    limit: int = 0
    offset: int = 0


class TrajectoryPublic(BaseModel):
    robot_id: str
    points: list[list[float]]
    """[t, x, y, theta] per update, oldest first."""


class ParticlesPublic(BaseModel):
    robot_id: str
    particles: list[list[float]]
    """[x, y, theta] of a subsample of the particle set."""


class RobotMapSet(Strict):
    map_id: Id


class Circle(Strict):
    x: Finite
    y: Finite
    radius: Annotated[float, Field(gt=0, allow_inf_nan=False)]


class Relocalize(Strict):
    """One of: ``{"mode": "global"}``; ``{"mode": "circle", "circle": {...}}``;
    ``{"mode": "polygon", "polygon": [[x, y], ...]}``; ``{"mode": "pose", "pose": [x, y,
    theta], "cov": 3×3}`` (the initial-pose convention of nav2)."""

    mode: Literal["global", "circle", "polygon", "pose"]
    circle: Circle | None = None
    polygon: Annotated[list[list[Finite]], Field(min_length=3, max_length=1000)] | None = None
    pose: Annotated[list[Finite], Field(min_length=3, max_length=3)] | None = None
    cov: Annotated[list[list[Finite]], Field(min_length=3, max_length=3)] | None = None

    @model_validator(mode="after")
    def _consistent(self) -> Relocalize:
        if self.mode == "circle" and self.circle is None:
            raise ValueError("mode 'circle' needs 'circle': {x, y, radius}")
        if self.mode == "polygon":
            if self.polygon is None or any(len(p) != 2 for p in self.polygon):
                raise ValueError("mode 'polygon' needs 'polygon': [[x, y], ...] (≥ 3 points)")
            xs = [p[0] for p in self.polygon]
            ys = [p[1] for p in self.polygon]
            area = 0.5 * abs(sum(xs[i] * ys[i - 1] - xs[i - 1] * ys[i] for i in range(len(xs))))
            if area <= 1e-9:
                raise ValueError("'polygon' has zero area")
        if self.mode == "pose":
            if self.pose is None or self.cov is None or any(len(r) != 3 for r in self.cov):
                raise ValueError("mode 'pose' needs 'pose': [x, y, theta] and 'cov': 3×3")
            c = self.cov
            if any(abs(c[i][j] - c[j][i]) > 1e-9 for i in range(3) for j in range(3)):
                raise ValueError("'cov' must be symmetric")
            if not _positive_semidefinite(c):
                raise ValueError("'cov' must be positive semi-definite")
        return self


def _positive_semidefinite(c: list[list[float]]) -> bool:
    a, b, d = c[0][0], c[0][1], c[1][1]
    m2 = a * d - b * b
    det = (
        c[0][0] * (c[1][1] * c[2][2] - c[1][2] * c[2][1])
        - c[0][1] * (c[1][0] * c[2][2] - c[1][2] * c[2][0])
        + c[0][2] * (c[1][0] * c[2][1] - c[1][1] * c[2][0])
    )
    return (
        a >= 0 and d >= 0 and c[2][2] >= 0 and m2 >= -1e-12 and det >= -1e-12 and math.isfinite(det)
    )


class Problem(BaseModel):
    """Every 4xx body: what is wrong, and where."""

    detail: str


class MappingStart(Strict):
    robot_id: Id
    map_id: Id
    name: str = Field("", max_length=200)
    start_pose: Annotated[list[Finite], Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    """[x, y, theta] of the robot when mapping starts (the map's anchor)."""


class MappingFinish(Strict):
    """What finishing does to a map that already has landmarks (ignored for a map that
    has none). Without it such a map is refused with 409 and the session keeps running."""

    existing: Literal["replace", "merge"] | None = None
    """``"merge"``: keep the map's landmarks, fuse each one the session saw again (χ²-gated
    nearest neighbour on both covariances, and descriptors where both have them;
    information-weighted mean and covariance, observations summed) and append the
    session's new ones under ids the map does not use. ``"replace"``: store only the
    session's landmarks (the map's others are lost)."""


class MappingPublic(BaseModel):
    robot_id: str
    map_id: str
    frames: int
    landmarks: int
    confirmed: int
    pose: list[float]
    saved: bool
    map_existed: bool = False
    """Whether the target map existed before this mapping session started (False: the
    session created it, empty)."""
    map_landmarks: int = 0
    """Landmarks the target map holds now (after a finish: what was stored)."""
    existing: Literal["new", "replace", "merge"] | None = None
    """After a finish: what was done to the map's landmarks ("new": it had none)."""
    matched: int = 0
    """After a merge: map landmarks the session saw again (fused)."""
    added: int = 0
    """After a finish: session landmarks new to the map."""
    kept: int = 0
    """After a merge: map landmarks the session did not see (kept unchanged)."""
