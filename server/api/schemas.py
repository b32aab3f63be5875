"""Request and response bodies of the REST API (``XxxCreate`` in, ``XxxPublic`` out).

Units: metres, radians, seconds; world frame. Covariances are row-major nested lists.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)

from server.protocol import bounds as b
from server.protocol.messages import MAX_POSE_MODES

Id = Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$", examples=["lab-1"])]
Finite = Annotated[float, Field(allow_inf_nan=False)]
MAX_LANDMARKS = 100_000

# Limits from server.protocol.bounds (one place for every input path); stated in the
# OpenAPI document through the Field constraints.
_C = b.MAX_COORDINATE_M
Coordinate = Annotated[float, Field(ge=-_C, le=_C, allow_inf_nan=False, description="m")]
BeaconRadius = Annotated[
    float, Field(gt=0, le=b.MAX_BEACON_RADIUS_M, allow_inf_nan=False, description="m")
]
RegionRadius = Annotated[
    float, Field(gt=0, le=b.MAX_REGION_RADIUS_M, allow_inf_nan=False, description="m")
]
TxPower = Annotated[
    float,
    Field(ge=b.TX_POWER_DBM[0], le=b.TX_POWER_DBM[1], allow_inf_nan=False, description="dBm"),
]
PathLossExponent = Annotated[
    float,
    Field(ge=b.PATH_LOSS_EXPONENT[0], le=b.PATH_LOSS_EXPONENT[1], allow_inf_nan=False),
]
SigmaDb = Annotated[
    float, Field(ge=b.SIGMA_DB[0], le=b.SIGMA_DB[1], allow_inf_nan=False, description="dB")
]


def _storable(value: str) -> str:
    return b.check_storable("text", value)


Storable = AfterValidator(_storable)
"""No character a store cannot hold (NUL, lone surrogates): 422, on both backends."""
PathText = Annotated[str, Storable]
"""A path parameter that reaches the store (a map or beacon id)."""
Name = Annotated[str, Field(max_length=b.MAX_NAME_CHARS), Storable]
Room = Annotated[list[Coordinate], Field(min_length=4, max_length=4)]
Point = Annotated[list[Coordinate], Field(min_length=2, max_length=2)]
Pose = Annotated[list[Coordinate], Field(min_length=3, max_length=3)]
"""[x, y, theta]: x, y within the coordinate cap, |theta| <= MAX_ANGLE_RAD."""


def _bounded(check: Any, field: str, value: Any) -> Any:
    """Run a ``bounds`` check; its ``BoundsError`` (a ValueError) becomes pydantic's 422."""
    return check(field, value) if value is not None else value


class Strict(BaseModel):
    """Request bodies: unknown fields refused, and no coercion (``"1"`` or ``true`` is not
    a number)."""

    model_config = ConfigDict(extra="forbid", strict=True)


class LandmarkIn(Strict):
    id: Annotated[int, Field(ge=0, le=2**62)]
    x: Coordinate
    y: Coordinate
    z: Coordinate | None = None
    cov: (
        Annotated[
            list[Annotated[list[Finite], Field(min_length=2, max_length=2)]],
            Field(min_length=2, max_length=2),
        ]
        | None
    ) = None
    """2×2 xy covariance (m²): symmetric, positive semi-definite, variances ≤ (10 km)²."""
    observations: Annotated[int, Field(ge=0, le=b.INT64_MAX)] = 0
    descriptor: Annotated[str, Field(max_length=b.MAX_DESCRIPTOR_BASE64_CHARS)] | None = None
    """Base64 of the landmark's SIFT descriptor (128 uint8 or 512 float32 bytes)."""

    @field_validator("cov")
    @classmethod
    def _cov(cls, v: list[list[float]] | None) -> list[list[float]] | None:
        _bounded(lambda f, c: b.check_cov(f, c, b.XY_VARIANCE_CAPS), "cov", v)
        return v


class LandmarkPublic(BaseModel):
    """A stored landmark as it is (no input limits: a row an older version stored is
    shown, not refused)."""

    id: int
    x: float
    y: float
    z: float | None = None
    cov: list[list[float]] | None = None
    observations: int = 0
    descriptor: str | None = None


class MapCreate(Strict):
    id: Id
    name: Name = ""
    room: Room | None = None
    """[xmin, ymin, xmax, ymax] in metres; derived from the landmarks and beacons if absent."""
    landmarks: Annotated[list[LandmarkIn], Field(max_length=MAX_LANDMARKS)] = []

    @field_validator("room")
    @classmethod
    def _ordered(cls, v: list[float] | None) -> list[float] | None:
        _bounded(b.check_room, "room", v)
        return v


class GridPublic(BaseModel):
    """A map's occupancy grid without its cells (``GET /maps/{id}/grid`` gives the files).

    ``origin``: [x, y, yaw] of the lower-left corner of cell (0, 0), metres and radians in
    the map's world frame; ``resolution``: metres per cell; ``mode``: how its image was
    read (nav2 map_server's ``trinary``, ``scale`` or ``raw``); ``revision``: the grid's
    version, which ``PUT`` and ``DELETE`` name in ``If-Match`` (also its ``ETag``)."""

    width: int
    height: int
    resolution: float
    origin: list[float]
    mode: str
    revision: int
    updated_at: float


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
    grid: GridPublic | None = None
    """The map's occupancy grid, if it has one."""


class MapPublic(MapSummary):
    landmarks: list[LandmarkPublic]


class MapList(BaseModel):
    items: list[MapSummary]
    total: int
    limit: int
    offset: int


class LandmarksUpload(Strict):
    landmarks: Annotated[list[LandmarkIn], Field(max_length=MAX_LANDMARKS)]


class MapFile(BaseModel):
    """A map file from ``beaconloc map build`` (format ``beaconloc.map/1``); unknown
    top-level keys are ignored, the same limits as ``MapCreate`` apply."""

    model_config = ConfigDict(extra="ignore", strict=True)
    format: Literal["beaconloc.map/1"] = "beaconloc.map/1"
    id: Id
    name: Name = ""
    frame: Annotated[str, Field(min_length=1, max_length=b.MAX_FRAME_CHARS), Storable] = "world"
    room: Room | None = None
    source: Annotated[str, Field(max_length=b.MAX_SOURCE_CHARS), Storable] = ""
    landmarks: Annotated[list[LandmarkIn], Field(max_length=MAX_LANDMARKS)]

    @field_validator("room")
    @classmethod
    def _ordered(cls, v: list[float] | None) -> list[float] | None:
        _bounded(b.check_room, "room", v)
        return v


class BeaconCreate(Strict):
    id: Id
    x: Coordinate
    y: Coordinate
    z: Coordinate | None = None
    radius: BeaconRadius
    kind: Literal["ir", "radio"] = "ir"
    tx_power_dbm: TxPower | None = None
    path_loss_exponent: PathLossExponent | None = None
    sigma_db: SigmaDb | None = None


class BeaconUpdate(Strict):
    x: Coordinate | None = None
    y: Coordinate | None = None
    z: Coordinate | None = None
    radius: BeaconRadius | None = None
    kind: Literal["ir", "radio"] | None = None
    tx_power_dbm: TxPower | None = None
    path_loss_exponent: PathLossExponent | None = None
    sigma_db: SigmaDb | None = None


class BeaconPublic(BaseModel):
    """A stored beacon as it is (no input limits: see ``LandmarkPublic``)."""

    map_id: str
    id: str
    x: float
    y: float
    z: float | None = None
    radius: float
    kind: Literal["ir", "radio"]
    tx_power_dbm: float | None = None
    path_loss_exponent: float | None = None
    sigma_db: float | None = None
    created_at: float
    updated_at: float


class BeaconList(BaseModel):
    items: list[BeaconPublic]
    total: int
    limit: int
    offset: int


FiniteOut = Annotated[float, Field(allow_inf_nan=False)]
"""A finite number in a response (no range cap: outputs are not inputs)."""


class MapHealthEntry(BaseModel):
    """How the readings of one landmark or beacon agree with the robots' beliefs."""

    kind: Literal["landmark", "beacon"]
    id: str
    readings: int
    """Readings counted: taken while other landmarks of the same frame agreed with the
    belief (so that a disagreement says something about this entry, not the pose)."""
    disagreed: int
    disagreeing_share: FiniteOut
    """``disagreed / readings``, since ``since``."""
    disagreeing: bool
    """A robot's filter calls it disagreeing and leaves its readings out."""
    since: str
    """ISO 8601 (UTC, server clock): the first reading counted."""
    disagreeing_since: str | None
    """ISO 8601 (UTC): when it was called disagreeing (null while it agrees)."""
    robots: list[str]
    disagreeing_robots: list[str]
    message: str


class MapHealth(BaseModel):
    """A map's health: its landmarks and beacons that the readings disagree with first."""

    map_id: str
    server_time: str
    """ISO 8601 (UTC): when this answer was made."""
    disagreeing: int
    """How many entries are disagreeing."""
    total: int
    """How many entries there are (``items`` holds the first ``limit``)."""
    limit: int
    items: list[MapHealthEntry]
    robots: list[str]
    """The robots whose tallies are merged (those this instance localizes on the map)."""
    partial: bool
    """True when other instances of the cluster localize robots on this map: their
    tallies are not in this answer (``other_robots``, ``instances``)."""
    other_robots: list[str]
    instances: list[str]
    """The other instances that own ``other_robots``."""


PoseHealth = Literal["tracking", "uncertain", "ambiguous", "lost"]
"""A pose's health: ``ambiguous`` while more than one of its modes weighs at least 0.1."""
Cov3 = Annotated[
    list[Annotated[list[FiniteOut], Field(min_length=3, max_length=3)]],
    Field(min_length=3, max_length=3),
]
"""A 3×3 covariance of (x, y, theta), row-major nested lists (m², m·rad, rad²)."""


class ModePublic(BaseModel):
    """One hypothesis of a robot's belief: its mean (x, y, theta; m, rad, world frame),
    its 3×3 covariance about that mean, and its weight (its share of the belief, 0..1)."""

    x: FiniteOut
    y: FiniteOut
    theta: FiniteOut
    covariance: Cov3
    weight: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]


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
    cov: Cov3
    """3×3 covariance of (x, y, theta) about (x, y, theta): it covers every mode."""
    position_std: FiniteOut
    heading_std: FiniteOut
    health: PoseHealth
    n_particles: int
    map_id: str
    shard: str | None = None
    """The instance whose filter made this estimate (None: a server without shards)."""
    epoch: int | None = None
    """Its ownership epoch (from the bus pose report; None for this instance's own)."""
    modes: Annotated[list[ModePublic], Field(max_length=MAX_POSE_MODES)] = []
    """The belief's hypotheses, the reported one first, then the others heaviest first (at
    most 8); x, y, theta is the first's mean. Empty only for another instance's report that
    carried none."""


class RobotPublic(BaseModel):
    """A robot the server knows. ``health`` is ``"unbound"`` (with ``map_id`` and ``pose``
    null and ``unbound_reason`` saying why) after its map was deleted with
    ``DELETE /maps/{map_id}?force=true``: its messages are then rejected (counted as
    ``no_map``) until ``PUT /robots/{robot_id}/map`` gives it a map again."""

    robot_id: str
    online: bool
    map_id: str | None
    health: PoseHealth | Literal["unbound"] | None
    last_seen: float
    counters: dict[str, int]
    pose: PosePublic | None
    unbound_reason: str | None = None
    shard: str | None = None
    """The instance that localizes the robot (None: a server without shards). Read on
    another instance, the robot comes from its newest bus pose report: ``counters`` is
    empty and ``online`` says whether that instance is a live member."""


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
    x: Coordinate
    y: Coordinate
    radius: RegionRadius


_MODE_FIELDS = {
    "global": (),
    "circle": ("circle",),
    "polygon": ("polygon",),
    "pose": ("pose", "cov"),
}


class Relocalize(Strict):
    """One of: ``{"mode": "global"}``; ``{"mode": "circle", "circle": {...}}``;
    ``{"mode": "polygon", "polygon": [[x, y], ...]}``; ``{"mode": "pose", "pose": [x, y,
    theta], "cov": 3×3}`` (the initial-pose convention of nav2). A field that does not
    belong to the mode is refused. The region must overlap the robot's map (its room plus
    a margin), which the service checks."""

    mode: Literal["global", "circle", "polygon", "pose"]
    circle: Circle | None = None
    polygon: Annotated[list[Point], Field(min_length=3, max_length=b.MAX_POLYGON_POINTS)] | None = (
        None
    )
    pose: Pose | None = None
    cov: (
        Annotated[
            list[Annotated[list[Finite], Field(min_length=3, max_length=3)]],
            Field(min_length=3, max_length=3),
        ]
        | None
    ) = None
    """3×3 covariance of (x, y, theta): symmetric, positive semi-definite, bounded."""

    @model_validator(mode="after")
    def _consistent(self) -> Relocalize:
        wanted = _MODE_FIELDS[self.mode]
        for name in ("circle", "polygon", "pose", "cov"):
            given = getattr(self, name) is not None
            if given and name not in wanted:
                raise ValueError(f"{name}: does not belong to mode {self.mode!r}")
        if self.mode == "circle" and self.circle is None:
            raise ValueError("mode 'circle' needs 'circle': {x, y, radius}")
        if self.mode == "polygon":
            if self.polygon is None:
                raise ValueError("mode 'polygon' needs 'polygon': [[x, y], ...] (≥ 3 points)")
            b.check_polygon("polygon", self.polygon)
        if self.mode == "pose":
            if self.pose is None or self.cov is None:
                raise ValueError("mode 'pose' needs 'pose': [x, y, theta] and 'cov': 3×3")
            b.check_pose("pose", self.pose)
            b.check_cov("cov", self.cov, b.POSE_VARIANCE_CAPS)
        return self


class Problem(BaseModel):
    """Every 4xx body: what is wrong, and where."""

    detail: str


class MappingStart(Strict):
    robot_id: Id
    map_id: Id
    name: Name = ""
    start_pose: Pose = [0.0, 0.0, 0.0]
    """[x, y, theta] of the robot when mapping starts (the map's anchor)."""

    @field_validator("start_pose")
    @classmethod
    def _pose(cls, v: list[float]) -> list[float]:
        b.check_pose("start_pose", v)
        return v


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


class Ros2Namespace(BaseModel):
    """A robot namespace the ROS 2 adapter serves, and the robot id it localizes as."""

    namespace: str
    """Normalized: ``/robot1``, ``/fleet/r1``."""
    robot_id: str
    """The namespace without its ``/``, chunks joined by ``_``: ``robot1``, ``fleet_r1``."""


class Ros2NamespaceList(BaseModel):
    items: list[Ros2Namespace]
    total: int
    limit: int
    offset: int
    domain_id: int
    """The ROS_DOMAIN_ID served."""
    node_name: str
    """The ROS node the server shows as."""
    rmw_zenoh: str
    """The rmw_zenoh releases the adapter speaks."""
    older_peers: dict[str, str]
    """Peers seen speaking an older rmw_zenoh (their zid or key → why)."""
    laser_scans_received: int
    """LaserScan messages received and handed to the service, which validates them and
    uses them in the robot's filter when its map has an occupancy grid (else holds the
    latest for the viewer, ``beaconloc_laser_scans_unused_total`` on ``/metrics``)."""
    scan_pose_from_tf: int
    """Of those, the scans whose laser pose on the robot came from tf (base frame → the
    scan's ``header.frame_id``)."""
    scan_pose_from_setting: int
    """The scans whose laser pose was the ``scan_sensor_pose`` fallback (tf did not join
    their frame to the base frame yet)."""
