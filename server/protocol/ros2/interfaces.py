"""The ROS 2 message types BeaconLoc speaks, in one :class:`rosbags` type store.

* The standard types (``std_msgs``, ``geometry_msgs``, ``nav_msgs``, ``tf2_msgs``, ...)
  come from rosbags' ROS 2 Jazzy store (:data:`ROS_DISTRO`).
* ``nav2_msgs/msg/Particle`` and ``nav2_msgs/msg/ParticleCloud`` (which rosbags lacks)
  are registered from their ``.msg`` text, :data:`NAV2_MSGS` (ros-navigation/navigation2,
  ``nav2_msgs/msg/Particle.msg`` and ``ParticleCloud.msg``).
* The project's own ``beaconloc_msgs`` are registered from the ``.msg`` files of the ROS
  interface package at the top of the repository (:data:`BEACONLOC_MSGS_DIR`): one text
  for the ROS build and for this server.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any, Final

from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from server.protocol.env import msgs_dir_override

_NAME, _ARRAY, _SEQUENCE = 2, 3, 4  # rosbags' Nodetype values

ROS_DISTRO: Final = Stores.ROS2_JAZZY
"""The standard definitions: Jazzy's (the first distribution with RIHS01 type hashes)."""

NAV2_MSGS: Final[dict[str, str]] = {
    "nav2_msgs/msg/Particle": (
        "# This represents an individual particle with weight produced by a particle filter\n"
        "\n"
        "geometry_msgs/Pose pose\n"
        "\n"
        "float64 weight\n"
    ),
    "nav2_msgs/msg/ParticleCloud": (
        "# This represents a particle cloud containing particle poses and weights\n"
        "\n"
        "std_msgs/Header header\n"
        "\n"
        "# Array of particles in the cloud\n"
        "Particle[] particles\n"
    ),
}
"""The ``.msg`` texts of nav2_msgs' particle cloud (navigation2, ``nav2_msgs/msg/``)."""

SERVICES: Final[dict[str, tuple[str, str]]] = {
    "lifecycle_msgs/srv/GetState": ("", "lifecycle_msgs/State current_state\n"),
    "lifecycle_msgs/srv/ChangeState": (
        "lifecycle_msgs/Transition transition\n",
        "bool success\n",
    ),
    "std_srvs/srv/Empty": ("", ""),
    "nav2_msgs/srv/SetInitialPose": ("geometry_msgs/PoseWithCovarianceStamped pose\n", ""),
}
"""The services nav2_amcl offers, ``(request, response)`` ``.srv`` fields (rcl_interfaces'
``lifecycle_msgs``, ``std_srvs``, navigation2's ``nav2_msgs``), registered as rosidl
generates them: ``<Name>_Request``, ``<Name>_Response``, ``<Name>_Event`` (the
``service_msgs/ServiceEventInfo`` and at most one request and one response) and the
service type ``<Name>`` itself (its three messages), whose type hash is the service's."""

BEACONLOC_MSGS_DIR: Final = Path(__file__).resolve().parents[3] / "beaconloc_msgs" / "msg"
"""``beaconloc_msgs/msg/`` of the repository (the ROS interface package)."""

BEACONLOC_PACKAGE: Final = "beaconloc_msgs"

LANDMARK_READINGS: Final = "beaconloc_msgs/msg/LandmarkReadings"
BEACON_DETECTIONS: Final = "beaconloc_msgs/msg/BeaconDetections"
ODOMETRY: Final = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE_STAMPED: Final = "geometry_msgs/msg/PoseWithCovarianceStamped"
PARTICLE_CLOUD: Final = "nav2_msgs/msg/ParticleCloud"
TF_MESSAGE: Final = "tf2_msgs/msg/TFMessage"
LASER_SCAN: Final = "sensor_msgs/msg/LaserScan"
GET_STATE: Final = "lifecycle_msgs/srv/GetState"
CHANGE_STATE: Final = "lifecycle_msgs/srv/ChangeState"
EMPTY_SRV: Final = "std_srvs/srv/Empty"
SET_INITIAL_POSE: Final = "nav2_msgs/srv/SetInitialPose"


def msgs_dir() -> Path:
    """Where the ``beaconloc_msgs`` ``.msg`` files are (``BEACONLOC_MSGS_DIR`` or the
    repository's ``beaconloc_msgs/msg``)."""
    return msgs_dir_override() or BEACONLOC_MSGS_DIR


def beaconloc_msg_texts(directory: Path | None = None) -> dict[str, str]:
    """``{"beaconloc_msgs/msg/<Name>": text}`` for every ``<Name>.msg`` of the package.

    Raises FileNotFoundError when the directory holds no ``.msg`` file."""
    where = directory if directory is not None else msgs_dir()
    texts = {
        f"{BEACONLOC_PACKAGE}/msg/{path.stem}": path.read_text(encoding="utf-8")
        for path in sorted(where.glob("*.msg"))
    }
    if not texts:
        raise FileNotFoundError(f"no beaconloc_msgs .msg files in {where}")
    return texts


def service_texts() -> dict[str, str]:
    """The ``.msg`` texts of :data:`SERVICES`' generated messages, by type name."""
    out = {}
    for name, (request, response) in SERVICES.items():
        out[f"{name}_Request"] = request
        out[f"{name}_Response"] = response
        out[f"{name}_Event"] = (
            "service_msgs/ServiceEventInfo info\n"
            f"{name}_Request[<=1] request\n"
            f"{name}_Response[<=1] response\n"
        )
        out[name] = (
            f"{name}_Request request_message\n"
            f"{name}_Response response_message\n"
            f"{name}_Event event_message\n"
        )
    return out


def msg_texts() -> dict[str, str]:
    """Every ``.msg`` text registered on top of the standard store, by type name."""
    return {**NAV2_MSGS, **service_texts(), **beaconloc_msg_texts()}


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The process's type store: Jazzy's standard types plus :func:`msg_texts`."""
    store = get_typestore(ROS_DISTRO)
    types: dict[str, Any] = {}
    for name, text in msg_texts().items():
        types.update(get_types_from_msg(text, name))
    store.register({_srv_name(k): _srv_fields(v) for k, v in types.items()})
    return store


def _srv_name(name: str) -> str:
    # rosbags reads "pkg/srv/Name" as package "pkg/srv": "pkg/srv/msg/Name" back to rosidl's
    return name.replace("/srv/msg/", "/srv/")


def _srv_fields(definition: Any) -> Any:
    """A parsed definition with the service types' names restored, and the member rosidl
    gives an empty structure (``uint8 structure_needs_at_least_one_member``)."""
    consts, fields = definition

    def fix(desc: Any) -> Any:
        kind, what = desc
        if int(kind) == _NAME:
            return (kind, _srv_name(what))
        if int(kind) in (_ARRAY, _SEQUENCE):
            return (kind, (fix(what[0]), what[1]))
        return desc

    fixed = [(n, fix(d)) for n, d in fields]
    if not fixed:
        fixed = [("structure_needs_at_least_one_member", (Nodetype.BASE, ("uint8", 0)))]
    return (consts, fixed)


def known(type_name: str) -> bool:
    """True if ``type_name`` (``pkg/msg/Name``) is in :func:`typestore`."""
    return type_name in typestore().fielddefs
