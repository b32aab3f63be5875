"""Server settings: environment variables ``BEACONLOC_<NAME>`` and an optional config file.

Precedence: explicit arguments > environment > the file named by ``BEACONLOC_CONFIG_FILE``
(JSON or TOML) > defaults. Lists (``zenoh_connect``) are JSON in the environment
(``BEACONLOC_ZENOH_CONNECT='["tcp/zenoh:7447"]'``) or comma-separated.
"""

from __future__ import annotations

import json
import os
import re
import socket
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal

from pydantic import Field, SecretStr, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from server.protocol.bounds import MAX_SCAN_BEAMS, MAX_SCAN_RANGE_M
from server.protocol.env import split_list

if TYPE_CHECKING:
    from server.core.laser_model import LikelihoodFieldConfig
    from server.service.config import ServiceConfig


def _file_values() -> dict[str, Any]:
    path = os.environ.get("BEACONLOC_CONFIG_FILE")
    if not path:
        return {}
    p = Path(path)
    text = p.read_text()
    data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    if not isinstance(data, dict):
        raise ValueError(f"{p}: the config file must hold a table/object of settings")
    return data


def _variables(*settings: str) -> str:
    """``laser_z_hit (BEACONLOC_LASER_Z_HIT), ...``: a setting as the config file and the
    environment name it."""
    return ", ".join(f"{s} (BEACONLOC_{s.upper()})" for s in settings)


LASER_FIELDS: Final = {
    "z_hit": "laser_z_hit",
    "z_rand": "laser_z_rand",
    "sigma_hit": "laser_sigma_hit",
    "max_beams": "laser_max_beams",
    "laser_max_range": "laser_max_range",
    "laser_min_range": "laser_min_range",
    "combine": "laser_combine",
    "beam_skip": "laser_beam_skip",
    "beam_skip_distance": "laser_beam_skip_distance",
    "beam_skip_threshold": "laser_beam_skip_threshold",
    "beam_skip_error_threshold": "laser_beam_skip_error_threshold",
}
"""The ``LikelihoodFieldConfig`` fields (``ServiceConfig.laser``) that the settings fill in
(→ the ``Settings`` field): all of them, with its defaults."""


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="BEACONLOC_", extra="ignore")

    zenoh_connect: Annotated[list[str], NoDecode] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Zenoh router endpoints the server connects to (client mode).",
    )
    key_prefix: str = Field("beaconloc", description="Prefix of every Zenoh key.")
    instance: str = Field(
        default_factory=lambda: f"{socket.gethostname()}-{os.getpid()}".replace(".", "-")[:64],
        description="This server's name (its liveliness token).",
    )
    cluster: str = Field(
        "default",
        description="Cluster id shared by the server instances of one deployment, which "
        "share its robots (instances of other clusters on the same router stay apart).",
    )
    shard_subscriptions: Literal["wildcard", "per_robot"] = Field(
        "wildcard",
        description="How a server subscribes to its robots' messages: 'wildcard' (every "
        "robot's, those of robots owned by another instance dropped on the key; robots "
        "without a liveliness token work) or 'per_robot' (only its own robots that hold a "
        "liveliness token).",
    )
    http_host: str = Field("127.0.0.1", description="Address the REST API binds to.")
    http_port: int = Field(8080, ge=0, le=65535, description="Port of the REST API.")
    viewer: bool = Field(True, description="Serve the live 3D web viewer (viser).")
    viewer_port: int = Field(
        8081, ge=0, le=65535, description="Port of the 3D viewer (on http_host; 0: any)."
    )
    viewer_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description=(
            "Origins (scheme://host:port) of the pages allowed to open the viewer's "
            "websocket (empty: the viewer's own http://http_host:viewer_port and the "
            "loopback names for it; list the address users browse to behind a proxy or "
            "a remapped port)."
        ),
    )
    db_path: str = Field("data/beaconloc.db", description="SQLite file of maps and beacons.")
    db_url: SecretStr | None = Field(
        None,
        description=(
            "PostgreSQL database of maps and beacons, a libpq URL "
            "(postgresql://user@host:port/db); when set it takes precedence over db_path, "
            "and several servers may share it. Secret: it may hold a password."
        ),
    )
    default_map: str | None = Field(None, description="Map that new robots localize on.")
    strategy: Literal["none", "paper", "full"] = Field("full", description="Filter strategy.")
    particles: int = Field(1000, ge=10, le=1_000_000, description="Particles per robot.")
    workers: int = Field(1, ge=1, le=64, description="Filter worker threads.")
    hold_s: float = Field(0.05, gt=0, description="Max wait for an incomplete frame (s).")
    batch_window_ms: float = Field(
        5.0,
        ge=0,
        le=1000,
        description=(
            "Frames of one worker's robots ready within this window (ms) are stepped in one "
            "batched filter call (0: each frame at once). 5 ms: from about 40 robots up the "
            "only window that held the load without drops here; with a few robots, 0 gives "
            "a few ms less latency."
        ),
    )
    trajectory_length: int = Field(3000, ge=1, description="Poses kept per robot.")
    offline_after_s: float = Field(5.0, gt=0, description="Silence that marks a robot offline.")
    seed: int | None = Field(None, description="Seed of the filters' RNG (None: entropy).")
    log_level: str = Field("INFO", description="Python logging level.")
    api_token: SecretStr | None = Field(
        None,
        description=(
            "Bearer token that mutating REST calls must carry, and that a viewer browser "
            "signs in with before it may write (unset: both open)."
        ),
    )
    protect_reads: bool = Field(False, description="Reads need the token too.")
    cluster_key: SecretStr | None = Field(
        None,
        description=(
            "The secret shared by the server instances of one cluster (at least 16 "
            "characters), its own and not the API token: membership, pose reports, map "
            "announcements, forwarded commands and their replies are authenticated with it. "
            "A server on a PostgreSQL store (db_url, the store of several instances), or "
            "one that sees another instance, needs it unless trusted_bus is set."
        ),
    )
    trusted_bus: bool = Field(
        False,
        description=(
            "Without a cluster key, run as a cluster anyway: believe every instance's "
            "liveliness token and take unsigned pose reports, announcements and commands "
            "(only for a bus nobody else can reach)."
        ),
    )
    max_body_bytes: int = Field(
        16 * 1024 * 1024, ge=1024, description="Largest REST request body (bytes; 413 above)."
    )
    max_robots: int = Field(
        1000, ge=1, description="Robots served at most (messages of further ones rejected)."
    )
    forget_after_s: float = Field(
        3600.0, gt=0, description="An offline robot silent this long is forgotten (s)."
    )
    max_clock_jump_s: float = Field(
        30.0, gt=0, description="A robot time this far from the robot's latest is a clock jump."
    )
    zenoh_max_payload_bytes: int = Field(
        1 << 20,
        ge=64 * 1024,
        description="Largest Zenoh payload the server accepts (bytes); bigger ones are dropped "
        "before decoding and counted as rejected 'oversize'. The largest valid message "
        "(MAX_READINGS beacon ids, or MAX_FEATURES visual features) is about 0.3 MiB.",
    )
    zenoh_tls_root_ca: str | None = Field(
        None, description="CA certificate (PEM) that the router's TLS certificate must chain to."
    )
    zenoh_tls_cert: str | None = Field(
        None, description="This server's client certificate (PEM) for mutual TLS."
    )
    zenoh_tls_key: str | None = Field(None, description="The private key (PEM) of zenoh_tls_cert.")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        default_factory=list, description="Origins allowed by CORS (none by default)."
    )
    ros2_namespaces: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description=(
            "Namespaces of the ROS 2 robots (rmw_zenoh) served on the bus, e.g. "
            "/robot1,/robot2 (robot ids robot1, robot2); empty: no ROS 2 adapter."
        ),
    )
    ros2: bool | None = Field(
        None,
        description=(
            "Run the ROS 2 adapter: unset, it runs when ros2_namespaces names robots; "
            "true runs it with none (add them at runtime through "
            "PUT /api/v1/ros2/namespaces/...); false never."
        ),
    )
    ros2_domain: int = Field(0, ge=0, le=232, description="ROS_DOMAIN_ID of the ROS 2 robots.")
    ros2_node_name: str | None = Field(
        None,
        pattern=r"^[A-Za-z_][A-Za-z0-9_]*$",
        description="The ROS node this server shows as (one per server or shard); unset: "
        "beaconloc, or beaconloc_<instance> for a shard (a server whose instance is set).",
    )
    ros2_map_frame: str = Field("map", description="ROS frame id of the map ({robot}: its id).")
    ros2_odom_frame: str = Field(
        "odom", description="ROS frame id of a robot's odometry ({robot}: its id)."
    )
    ros2_base_frame: str = Field(
        "base_link",
        description="ROS frame id of a robot's base ({robot}: its id): its laser's pose on "
        "it is taken from tf, base frame -> the scan's frame.",
    )
    ros2_tf_topic: str = Field(
        "tf",
        description="The topic of map -> odom: relative (tf: /tf for the root robot, "
        "<ns>/tf for a namespaced one, as nav2's bringup) or absolute (/tf, shared).",
    )
    ros2_transform_tolerance: float = Field(
        1.0,
        ge=0.0,
        le=60.0,
        description="Seconds map -> odom is post-dated by (nav2_amcl's transform_tolerance).",
    )
    ros2_tf_rate: float = Field(
        10.0,
        ge=0.0,
        le=1000.0,
        description="Republications of a robot's latest map -> odom per second between "
        "estimates (0: only at estimates and odometry messages).",
    )

    # The laser model (nav2_amcl's likelihood field, its parameter names after laser_ and
    # its defaults: LikelihoodFieldConfig's). The bounds of one value are here; what the
    # model itself refuses (z_hit and z_rand both 0) is its own check, run by _laser.
    laser_z_hit: float = Field(
        0.5,
        le=1.0,
        allow_inf_nan=False,
        description="Weight of the laser beams' Gaussian hit term (amcl's z_hit; 0 to 1, "
        "not 0 together with laser_z_rand).",
    )
    laser_z_rand: float = Field(
        0.5,
        le=1.0,
        allow_inf_nan=False,
        description="Weight of the laser beams' uniform random term (amcl's z_rand; 0 to 1).",
    )
    laser_sigma_hit: float = Field(
        0.2,
        ge=0.001,
        le=10.0,
        allow_inf_nan=False,
        description="Standard deviation (m) of the hit term around the nearest wall "
        "(amcl's sigma_hit; 0.001 to 10).",
    )
    laser_max_beams: int = Field(
        60,
        ge=1,
        le=MAX_SCAN_BEAMS,
        description="Beams of a scan the filter weighs at most, evenly spread, first and "
        f"last included (amcl's max_beams; 1 to {MAX_SCAN_BEAMS}, a scan's largest count).",
    )
    laser_max_range: float | None = Field(
        None,
        gt=0.0,
        le=MAX_SCAN_RANGE_M,
        allow_inf_nan=False,
        description="Readings at or beyond this range (m) are not weighed, if it is below "
        "the scan's range_max (amcl's laser_max_range; unset: the scan's own, as amcl's -1).",
    )
    laser_min_range: float | None = Field(
        None,
        ge=0.0,
        le=MAX_SCAN_RANGE_M,
        allow_inf_nan=False,
        description="Readings at or below this range (m) are not weighed, if it is above "
        "the scan's range_min (amcl's laser_min_range; unset: the scan's own, as amcl's "
        "-1); below laser_max_range.",
    )
    laser_combine: Literal["prob", "amcl"] = Field(
        "prob",
        description="How the beams' likelihoods make the scan's: 'prob', their product "
        "(amcl's laser_model_type likelihood_field_prob), or 'amcl', amcl's "
        "log(1 + sum of cubes) (laser_model_type likelihood_field).",
    )
    laser_beam_skip: bool = Field(
        False,
        description="Beam skipping once the filter has converged: a beam that too few "
        "particles put near a wall is left out for all (amcl's do_beamskip).",
    )
    laser_beam_skip_distance: float = Field(
        0.5,
        gt=0.0,
        le=10.0,
        allow_inf_nan=False,
        description="A beam's endpoint this near a wall (m) agrees with the map "
        "(amcl's beam_skip_distance).",
    )
    laser_beam_skip_threshold: float = Field(
        0.3,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="A beam is kept when more than this share of the particles agree on "
        "it (amcl's beam_skip_threshold).",
    )
    laser_beam_skip_error_threshold: float = Field(
        0.9,
        ge=0.0,
        le=1.0,
        allow_inf_nan=False,
        description="If at least this share of the beams would be skipped, every beam is "
        "used: the filter has probably converged to a wrong pose "
        "(amcl's beam_skip_error_threshold).",
    )

    def laser_config(self) -> LikelihoodFieldConfig:
        """The laser model of these settings (:data:`LASER_FIELDS`)."""
        from server.core.laser_model import LikelihoodFieldConfig

        return LikelihoodFieldConfig(**{f: getattr(self, s) for f, s in LASER_FIELDS.items()})

    @field_validator(*LASER_FIELDS.values(), mode="after")
    @classmethod
    def _laser(cls, value: object, info: ValidationInfo) -> object:
        # the laser model's checks, in one place: the value with the laser settings
        # validated before it (declaration order; the model's defaults for the rest), so
        # that a pair (z_hit and z_rand, the two ranges) is judged at its second member;
        # the model refuses what it refuses (LikelihoodFieldConfig.__post_init__)
        from server.core.laser_model import LikelihoodFieldConfig

        given = {s: info.data[s] for s in LASER_FIELDS.values() if s in info.data}
        given[str(info.field_name)] = value
        lo, hi = given.get("laser_min_range"), given.get("laser_max_range")
        if isinstance(lo, int | float) and isinstance(hi, int | float) and not lo < hi:
            raise ValueError(
                f"{_variables('laser_min_range', 'laser_max_range')}: the minimum range "
                f"must be below the maximum, got {lo:g} and {hi:g}"
            )
        try:
            LikelihoodFieldConfig(**{f: given[s] for f, s in LASER_FIELDS.items() if s in given})
        except ValueError as err:
            named = [s for f, s in LASER_FIELDS.items() if re.search(rf"\b{f}\b", str(err))]
            raise ValueError(f"{_variables(*(named or [str(info.field_name)]))}: {err}") from None
        return value

    @field_validator("ros2_tf_topic", mode="after")
    @classmethod
    def _tf_topic(cls, value: str) -> str:
        from server.protocol.ros2.wire import fully_qualified

        fully_qualified("/", value)  # ROS name chunks (WireError, a ValueError, if not)
        return value.strip()

    @field_validator("ros2_namespaces", mode="after")
    @classmethod
    def _namespaces(cls, value: list[str]) -> list[str]:
        # the adapter's rules (REST's additions go through them too): one namespace per
        # robot id, so /fleet/r1 and /fleet_r1 (both robot fleet_r1) are refused here
        from server.bus.ros2 import robot_id_of
        from server.protocol.ros2.wire import check_robot_namespace

        seen: dict[str, str] = {}  # robot id -> namespace
        for ns in (check_robot_namespace(v) for v in value):
            rid = robot_id_of(ns)
            if rid in seen:
                raise ValueError(
                    f"namespace {ns!r} is listed twice"
                    if seen[rid] == ns
                    else f"namespace {ns!r}: robot {rid!r} is named already by {seen[rid]!r}"
                )
            seen[rid] = ns
        return list(seen.values())

    @field_validator(
        "zenoh_connect", "cors_origins", "viewer_origins", "ros2_namespaces", mode="before"
    )
    @classmethod
    def _split(cls, value: object) -> object:
        if isinstance(value, str):
            return split_list(value)  # as the clients read BEACONLOC_ZENOH_CONNECT
        return value

    @field_validator("cluster")
    @classmethod
    def _cluster_id(cls, value: str) -> str:
        from server.protocol.ids import check_id

        return check_id(value, "cluster id")

    @classmethod
    def load(cls, **overrides: Any) -> Settings:
        """Settings from defaults, the config file, the environment, then ``overrides``."""
        file_values = _file_values()
        from_file = {
            k: v for k, v in file_values.items() if f"BEACONLOC_{k.upper()}" not in os.environ
        }
        return cls(**{**from_file, **overrides})


SERVICE_FIELDS: Final = {
    "strategy": "strategy",
    "n_particles": "particles",
    "default_map": "default_map",
    "workers": "workers",
    "hold_s": "hold_s",
    "batch_window_ms": "batch_window_ms",
    "trajectory_length": "trajectory_length",
    "offline_after_s": "offline_after_s",
    "seed": "seed",
    "max_robots": "max_robots",
    "forget_after_s": "forget_after_s",
    "max_clock_jump_s": "max_clock_jump_s",
}
"""The ``ServiceConfig`` fields that the settings fill in (→ the ``Settings`` field)."""

DELIBERATE_DIFFERENCES: Final = {
    "batch_window_ms": "a deployed server batches (5 ms holds the load of many robots); "
    "a ServiceConfig built in code steps each frame at once unless it asks for a window",
}
"""``ServiceConfig`` fields whose default differs from the setting's on purpose (→ why).
Every other field of :data:`SERVICE_FIELDS` has the setting's default."""


def service_config(settings: Settings) -> ServiceConfig:
    """The service's tunables of ``settings`` (:data:`SERVICE_FIELDS`, and the laser model
    of :data:`LASER_FIELDS`); the rest keep ``ServiceConfig``'s defaults."""
    from server.service.config import ServiceConfig

    return ServiceConfig(
        **{f: getattr(settings, s) for f, s in SERVICE_FIELDS.items()},
        laser=settings.laser_config(),
    )
