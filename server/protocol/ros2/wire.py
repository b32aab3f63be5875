"""The rmw_zenoh wire format: data key expressions, liveliness tokens, QoS strings and
the attachment (ros2/rmw_zenoh ``docs/design.md``).

* Data: ``<domain_id>/<fully qualified name without its leading />/<DDS type name>/<type
  hash>``, e.g. ``0/robot1/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...``.
* Graph: liveliness tokens ``@ros2_lv/<domain_id>/<zid>/<node_id>/<entity_id>/<kind>/
  <enclave>/<namespace>/<node name>[/<topic>/<DDS type name>/<type hash>/<qos>]``, names
  mangled (every ``/`` → ``%``; an empty name → ``%``); kinds ``NN`` (node), ``MP``
  (publisher), ``MS`` (subscription), ``SS``/``SC`` (service server/client).
* QoS: ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,
  <ns>:<liveliness>,<lease s>,<ns>``, each value left empty when it is rmw_zenoh's
  default (reliable, volatile, keep-last 42, infinite durations, automatic liveliness),
  except the durability, which this server always writes: an empty one meant
  TRANSIENT_LOCAL before rmw_zenoh 0.2.3 (Jazzy), VOLATILE since.
* Attachment of every sample: int64 LE sequence number, int64 LE source timestamp (ns
  since the Unix epoch), uint8 gid length (16), the 16 gid bytes.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from typing import Final

import xxhash

from server.protocol.bounds import MAX_ROS2_NAMESPACE_CHARS
from server.protocol.ids import is_valid_id

ADMIN_SPACE: Final = "@ros2_lv"
NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT = "NN", "MP", "MS", "SS", "SC"
ENTITY_KINDS: Final = (NODE, PUBLISHER, SUBSCRIPTION, SERVICE, CLIENT)
GID_SIZE: Final = 16
ATTACHMENT_SIZE: Final = 8 + 8 + 1 + GID_SIZE

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class WireError(ValueError):
    """A key expression, token or attachment that is not rmw_zenoh's."""


# --------------------------------------------------------------------------- names


def dds_type_name(type_name: str) -> str:
    """``pkg/msg/Name`` → ``pkg::msg::dds_::Name_`` (the DDS name rmw_zenoh keys carry)."""
    parts = type_name.split("/")
    if len(parts) != 3 or not all(_NAME_RE.match(p) for p in parts):
        raise WireError(f"type name {type_name!r} is not pkg/msg/Name")
    pkg, kind, name = parts
    return f"{pkg}::{kind}::dds_::{name}_"


def ros_type_name(dds_name: str) -> str:
    """``pkg::msg::dds_::Name_`` → ``pkg/msg/Name``."""
    parts = dds_name.split("::")
    if len(parts) != 4 or parts[2] != "dds_" or not parts[3].endswith("_"):
        raise WireError(f"{dds_name!r} is not a DDS type name pkg::msg::dds_::Name_")
    return f"{parts[0]}/{parts[1]}/{parts[3][:-1]}"


def check_name(name: str, what: str = "name") -> str:
    """A ROS name chunk (``[A-Za-z_][A-Za-z0-9_]*``): ``name``, or WireError."""
    if not _NAME_RE.match(name):
        raise WireError(f"{what} {name!r} is not a ROS name ([A-Za-z_][A-Za-z0-9_]*)")
    return name


def normalize_namespace(namespace: str) -> str:
    """``robot1``, ``/robot1/`` → ``/robot1``; ``""`` and ``/`` → ``/``. Each chunk must
    be a ROS name (WireError if not)."""
    chunks = [c for c in namespace.strip().split("/") if c]
    for c in chunks:
        check_name(c, "namespace chunk")
    return "/" + "/".join(chunks)


ROOT_NAMESPACE: Final = "/"
ROOT_ROBOT_ID: Final = "root"
"""The robot id of the robot served at the root namespace (nav2's single-robot layout:
``/amcl_pose``, ``/initialpose``, ``/odom``)."""


def namespace_robot_id(namespace: str) -> str:
    """The robot id of a normalized namespace: its chunks joined by ``_`` (``/fleet/r1`` →
    ``fleet_r1``), :data:`ROOT_ROBOT_ID` for ``/`` (unchecked: see
    :func:`check_robot_namespace`)."""
    if namespace == ROOT_NAMESPACE:
        return ROOT_ROBOT_ID
    return namespace.strip("/").replace("/", "_")


def check_robot_namespace(namespace: str) -> str:
    """The one check of a robot's namespace (settings, REST and the adapter): at most
    ``MAX_ROS2_NAMESPACE_CHARS`` characters, ROS name chunks (or none: ``/``, the root
    robot of nav2's single-robot layout), and its robot id (:func:`namespace_robot_id`) a
    valid id. Returns it normalized (``robot1/`` → ``/robot1``; ``""`` → ``/``), else
    WireError (a ValueError) saying why."""
    if not isinstance(namespace, str):
        raise WireError(f"a ROS 2 robot namespace must be a string, got {type(namespace).__name__}")
    if len(namespace) > MAX_ROS2_NAMESPACE_CHARS:
        raise WireError(
            f"a ROS 2 robot namespace must be at most {MAX_ROS2_NAMESPACE_CHARS} characters, "
            f"got {len(namespace)}"
        )
    ns = normalize_namespace(namespace)
    robot_id = namespace_robot_id(ns)
    if not is_valid_id(robot_id):
        raise WireError(
            f"namespace {ns[:80]!r}: its robot id {robot_id[:80]!r} must match "
            "[A-Za-z0-9_-]{1,64}"
        )
    return ns


def fully_qualified(namespace: str, topic: str) -> str:
    """The fully qualified name of ``topic`` in ``namespace``: an absolute topic (``/tf``)
    stays as it is, a relative one goes under the namespace (``odom`` in ``/robot1`` →
    ``/robot1/odom``)."""
    chunks = [c for c in topic.split("/") if c]
    if not chunks:
        raise WireError(f"topic {topic!r} is empty")
    for c in chunks:
        check_name(c, "topic chunk")
    if topic.startswith("/"):
        return "/" + "/".join(chunks)
    ns = normalize_namespace(namespace)
    return ns.rstrip("/") + "/" + "/".join(chunks)


def mangle(name: str) -> str:
    """A name as one key chunk: ``/`` → ``%``; the empty name → ``%``."""
    return name.replace("/", "%") if name else "%"


def demangle(chunk: str) -> str:
    """The inverse of :func:`mangle` (``%`` → ``/``)."""
    return chunk.replace("%", "/")


# --------------------------------------------------------------------------- data keys


def topic_key(domain_id: int, fq_name: str, type_name: str, type_hash: str) -> str:
    """The data key expression of a topic.

    Args:
        domain_id: ``ROS_DOMAIN_ID`` (0..232 in ROS; any int ≥ 0 here).
        fq_name: the fully qualified topic name, e.g. ``/robot1/odom``.
        type_name: ``pkg/msg/Name``.
        type_hash: ``RIHS01_<hex>`` (or ``TypeHashNotSupported`` before Jazzy).

    Returns:
        e.g. ``0/robot1/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9...``.
    """
    if domain_id < 0:
        raise WireError(f"domain id {domain_id} is negative")
    if not fq_name.startswith("/"):
        raise WireError(f"topic {fq_name!r} is not fully qualified")
    return f"{domain_id}/{fq_name.strip('/')}/{dds_type_name(type_name)}/{type_hash}"


@dataclass(frozen=True)
class TopicKey:
    """A parsed data key: ``fq_name`` with its leading ``/``, ``type_name`` ``pkg/msg/Name``."""

    domain_id: int
    fq_name: str
    type_name: str
    type_hash: str


def parse_topic_key(key: str) -> TopicKey:
    """:class:`TopicKey` of a data key expression (WireError if it is not one)."""
    chunks = key.split("/")
    if len(chunks) < 4 or not chunks[0].isdigit() or any(not c for c in chunks):
        raise WireError(f"{key[:200]!r} is not an rmw_zenoh data key")
    return TopicKey(
        domain_id=int(chunks[0]),
        fq_name="/" + "/".join(chunks[1:-2]),
        type_name=ros_type_name(chunks[-2]),
        type_hash=chunks[-1],
    )


# --------------------------------------------------------------------------- QoS

RELIABLE, BEST_EFFORT = 1, 2
TRANSIENT_LOCAL, VOLATILE = 1, 2
KEEP_LAST, KEEP_ALL = 1, 2
AUTOMATIC = 1


@dataclass(frozen=True)
class Qos:
    """An endpoint's QoS as rmw_zenoh encodes it (rmw enum values; durations ``(s, ns)``,
    None: infinite, the default). Defaults: rmw_zenoh's (``qos.cpp``)."""

    reliability: int = RELIABLE
    durability: int = VOLATILE
    history: int = KEEP_LAST
    depth: int = 42
    deadline: tuple[int, int] | None = None
    lifespan: tuple[int, int] | None = None
    liveliness: int = AUTOMATIC
    lease: tuple[int, int] | None = None

    def keyexpr(self) -> str:
        """The compact form of a token, e.g. ``:2:,10:,:,:,,`` (depth 10, the rest default;
        the durability written out, so that every rmw_zenoh release reads it the same)."""
        d = Qos()

        def v(value: object, default: object) -> str:
            return "" if value == default else str(value)

        def dur(value: tuple[int, int] | None, default: tuple[int, int] | None) -> str:
            if value == default or value is None:
                return ","
            return f"{value[0]},{value[1]}"

        return ":".join(
            [
                v(self.reliability, d.reliability),
                str(self.durability),
                f"{v(self.history, d.history)},{v(self.depth, d.depth)}",
                dur(self.deadline, d.deadline),
                dur(self.lifespan, d.lifespan),
                f"{v(self.liveliness, d.liveliness)},{dur(self.lease, d.lease)}",
            ]
        )

    @classmethod
    def parse(cls, text: str) -> Qos:
        """The inverse of :meth:`keyexpr` (WireError for a malformed string)."""
        parts = text.split(":")
        try:
            history = parts[2].split(",")
            deadline, lifespan = parts[3].split(","), parts[4].split(",")
            live = parts[5].split(",")
            if len(parts) != 6 or len(history) != 2 or len(live) != 3:
                raise ValueError
            if len(deadline) != 2 or len(lifespan) != 2:
                raise ValueError
            d = cls()

            def num(s: str, default: int) -> int:
                return default if s == "" else int(s)

            def dur(pair: list[str]) -> tuple[int, int] | None:
                if pair == ["", ""]:
                    return None
                return (num(pair[0], 0), num(pair[1], 0))

            return cls(
                reliability=num(parts[0], d.reliability),
                durability=num(parts[1], d.durability),
                history=num(history[0], d.history),
                depth=num(history[1], d.depth),
                deadline=dur(deadline),
                lifespan=dur(lifespan),
                liveliness=num(live[0], d.liveliness),
                lease=dur(live[1:]),
            )
        except (ValueError, IndexError):
            raise WireError(f"{text!r} is not an rmw_zenoh QoS string") from None


# --------------------------------------------------------------------------- tokens


@dataclass(frozen=True)
class Token:
    """One rmw_zenoh liveliness token (a node, or an endpoint of one). Names are the
    unmangled ROS names: ``namespace`` ``/`` for none, ``topic`` fully qualified."""

    domain_id: int
    zid: str
    node_id: str
    entity_id: str
    kind: str
    namespace: str
    node_name: str
    enclave: str = "/"
    topic: str | None = None
    type_name: str | None = None
    type_hash: str | None = None
    qos: Qos | None = field(default=None)

    def key(self) -> str:
        """The token's key expression."""
        if self.kind not in ENTITY_KINDS:
            raise WireError(f"entity kind {self.kind!r} is not one of {ENTITY_KINDS}")
        ns = "" if self.namespace == "/" else self.namespace
        enclave = "" if self.enclave == "/" else self.enclave
        chunks = [
            ADMIN_SPACE,
            str(self.domain_id),
            self.zid,
            self.node_id,
            self.entity_id,
            self.kind,
            mangle(enclave),
            mangle(ns),
            mangle(self.node_name),
        ]
        if self.kind != NODE:
            if self.topic is None or self.type_name is None or self.type_hash is None:
                raise WireError(f"a {self.kind} token needs its topic, type and hash")
            chunks += [
                mangle(self.topic),
                dds_type_name(self.type_name),
                self.type_hash,
                (self.qos or Qos()).keyexpr(),
            ]
        return "/".join(chunks)


def parse_token(key: str) -> Token:
    """The :class:`Token` of a liveliness key expression, checked as rmw_zenoh's
    ``Entity::make`` checks it (WireError otherwise)."""
    parts = key.split("/")
    if len(parts) < 9 or any(not p for p in parts) or parts[0] != ADMIN_SPACE:
        raise WireError(f"{key[:200]!r} is not an rmw_zenoh liveliness token")
    kind = parts[5]
    if kind not in ENTITY_KINDS:
        raise WireError(f"{key[:200]!r}: unknown entity kind {kind!r}")
    if not parts[1].isdigit():
        raise WireError(f"{key[:200]!r}: domain {parts[1]!r} is not a number")
    ns = demangle(parts[7])
    enclave = demangle(parts[6])
    token = Token(
        domain_id=int(parts[1]),
        zid=parts[2],
        node_id=parts[3],
        entity_id=parts[4],
        kind=kind,
        namespace=ns if ns else "/",
        enclave=enclave if enclave else "/",
        node_name=demangle(parts[8]),
    )
    if kind == NODE:
        if len(parts) != 9:
            raise WireError(f"{key[:200]!r}: a node token has 9 chunks")
        return token
    if len(parts) != 13:
        raise WireError(f"{key[:200]!r}: an endpoint token has 13 chunks")
    return Token(
        **{
            **token.__dict__,
            "topic": demangle(parts[9]),
            "type_name": ros_type_name(parts[10]),
            "type_hash": parts[11],
            "qos": Qos.parse(parts[12]),
        }
    )


def domain_tokens(domain_id: int) -> str:
    """The key expression of every token of a domain, ``@ros2_lv/<domain_id>/**``."""
    return f"{ADMIN_SPACE}/{domain_id}/**"


# --------------------------------------------------------------------------- attachment


@dataclass(frozen=True)
class Attachment:
    """The attachment of an rmw_zenoh sample."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        """The 33 bytes (for a 16-byte gid) rmw_zenoh attaches."""
        if len(self.gid) > 255:
            raise WireError(f"a gid of {len(self.gid)} bytes does not fit")
        return (
            struct.pack("<qqB", self.sequence_number, self.source_timestamp_ns, len(self.gid))
            + self.gid
        )

    @classmethod
    def decode(cls, data: bytes) -> Attachment:
        """The attachment of ``data`` (WireError if it is short or its length is off)."""
        if len(data) < 17:
            raise WireError(f"an attachment of {len(data)} bytes is too short")
        seq, stamp, n = struct.unpack_from("<qqB", data)
        if len(data) != 17 + n:
            raise WireError(f"attachment: gid of {n} bytes in {len(data)} bytes")
        return cls(seq, stamp, bytes(data[17:]))


def gid_of(token_key: str) -> bytes:
    """The 16-byte gid of an entity, as rmw_zenoh derives it from its liveliness token
    (``liveliness_utils.cpp``, ``Entity``): the XXH3-128 hash (seed 0) of the token's key
    expression, its low 64 bits then its high 64 bits, each little-endian. So a sample's
    ``message_info.publisher_gid`` equals what ``ros2 topic info -v`` shows for it."""
    return xxhash.xxh3_128_intdigest(token_key.encode()).to_bytes(GID_SIZE, "little")
