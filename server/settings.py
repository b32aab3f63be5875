"""Server settings: environment variables ``BEACONLOC_<NAME>`` and an optional config file.

Precedence: explicit arguments > environment > the file named by ``BEACONLOC_CONFIG_FILE``
(JSON or TOML) > defaults. Lists (``zenoh_connect``) are JSON in the environment
(``BEACONLOC_ZENOH_CONNECT='["tcp/zenoh:7447"]'``) or comma-separated.
"""

from __future__ import annotations

import json
import os
import socket
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from server.protocol.env import split_list

if TYPE_CHECKING:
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
    """The service's tunables of ``settings`` (:data:`SERVICE_FIELDS`); the rest keep
    ``ServiceConfig``'s defaults."""
    from server.service.config import ServiceConfig

    return ServiceConfig(**{f: getattr(settings, s) for f, s in SERVICE_FIELDS.items()})
