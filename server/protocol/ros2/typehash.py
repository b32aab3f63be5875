"""RIHS01 type hashes (REP-2011), computed from the type description of a message type.

The type description is what ``rosidl_generator_type_description`` generates and
``type_description_interfaces/msg/TypeDescription`` carries: the type's fields, then every
type it refers to (recursively, sorted by name), each field with its ``FieldType`` (a
type id, an array capacity, a string capacity and the nested type's name). The hash is
SHA-256 over that description as JSON, with the fields' ``default_value`` left out, keys
in declaration order and ``", "``/``": "`` separators, written ``RIHS01_<64 hex>``.

The field definitions are those of :func:`server.protocol.ros2.interfaces.typestore`
(rosbags' parsed ``.msg``/IDL definitions); the description and the hash are built here.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Final

from rosbags.typesys.store import Typestore

from .interfaces import typestore

RIHS01_PREFIX: Final = "RIHS01_"

# type_description_interfaces/msg/FieldType.msg (ros2/rcl_interfaces): the base type ids,
# and the offsets of fixed arrays, bounded sequences and unbounded sequences of them.
FIELD_TYPE_NESTED_TYPE: Final = 1
BASE_TYPE_IDS: Final[dict[str, int]] = {
    "int8": 2,
    "uint8": 3,
    "int16": 4,
    "uint16": 5,
    "int32": 6,
    "uint32": 7,
    "int64": 8,
    "uint64": 9,
    "float32": 10,
    "float64": 11,
    "float128": 12,
    "char": 13,
    "wchar": 14,
    "bool": 15,
    "byte": 16,
    "octet": 16,
    "string": 17,
    "wstring": 18,
}
FIELD_TYPE_BOUNDED_STRING: Final = 21
FIELD_TYPE_BOUNDED_WSTRING: Final = 22
ARRAY_OFFSET: Final = 48
BOUNDED_SEQUENCE_OFFSET: Final = 96
UNBOUNDED_SEQUENCE_OFFSET: Final = 144

# rosbags' node types (rosbags.typesys.base.Nodetype): BASE, NAME, ARRAY, SEQUENCE.
_BASE, _NAME, _ARRAY, _SEQUENCE = 1, 2, 3, 4


def _field_type(desc: Any) -> dict[str, Any]:
    """The ``FieldType`` of one rosbags field descriptor."""
    offset, capacity = 0, 0
    node = int(desc[0])
    if node == _ARRAY:
        (element, capacity), offset = desc[1], ARRAY_OFFSET
    elif node == _SEQUENCE:
        element, bound = desc[1]
        offset = BOUNDED_SEQUENCE_OFFSET if bound else UNBOUNDED_SEQUENCE_OFFSET
        capacity = bound
    else:
        element = desc
    kind, what = int(element[0]), element[1]
    string_capacity = 0
    nested = ""
    if kind == _NAME:
        type_id = FIELD_TYPE_NESTED_TYPE
        nested = what
    else:
        base, bound = what
        if base in ("string", "wstring") and bound:
            type_id = FIELD_TYPE_BOUNDED_STRING if base == "string" else FIELD_TYPE_BOUNDED_WSTRING
            string_capacity = bound
        else:
            type_id = BASE_TYPE_IDS[base]
    return {
        "type_id": offset + type_id,
        "capacity": capacity,
        "string_capacity": string_capacity,
        "nested_type_name": nested,
    }


def individual_description(type_name: str, store: Typestore | None = None) -> dict[str, Any]:
    """The ``IndividualTypeDescription`` of ``type_name`` (its own fields only), without
    the fields' default values. KeyError for a type the store does not hold."""
    st = store if store is not None else typestore()
    _consts, fields = st.fielddefs[type_name]
    return {
        "type_name": type_name,
        "fields": [{"name": name, "type": _field_type(desc)} for name, desc in fields],
    }


def type_description(type_name: str, store: Typestore | None = None) -> dict[str, Any]:
    """The ``TypeDescription`` of ``type_name``: its own description and those of every
    type it refers to, recursively, sorted by type name."""
    st = store if store is not None else typestore()
    main = individual_description(type_name, st)
    seen: dict[str, dict[str, Any]] = {}
    todo = [f["type"]["nested_type_name"] for f in main["fields"]]
    while todo:
        name = todo.pop()
        if not name or name in seen or name == type_name:
            continue
        seen[name] = individual_description(name, st)
        todo.extend(f["type"]["nested_type_name"] for f in seen[name]["fields"])
    return {
        "type_description": main,
        "referenced_type_descriptions": [seen[n] for n in sorted(seen)],
    }


def rihs01(type_name: str, store: Typestore | None = None) -> str:
    """The RIHS01 type hash of ``type_name``, e.g. ``RIHS01_df668c74...`` for
    ``std_msgs/msg/String``.

    Args:
        type_name: ``pkg/msg/Name``, a type of ``store``.
        store: the type store (default: :func:`~server.protocol.ros2.interfaces.typestore`).

    Returns:
        ``"RIHS01_"`` and the 64 hex digits of the SHA-256 of the type description.
    """
    text = json.dumps(
        type_description(type_name, store),
        ensure_ascii=True,
        allow_nan=False,
        separators=(", ", ": "),
        sort_keys=False,
    )
    return RIHS01_PREFIX + hashlib.sha256(text.encode("utf-8")).hexdigest()


_cache: dict[str, str] = {}


def type_hash(type_name: str) -> str:
    """:func:`rihs01` of a type of the default store, computed once."""
    found = _cache.get(type_name)
    if found is None:
        found = _cache[type_name] = rihs01(type_name)
    return found
