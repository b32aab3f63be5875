"""The one id rule of BeaconLoc: robot ids, server instances, map and beacon ids.

An id is 1–64 characters from ``A–Z a–z 0–9 _ -``, the whole string: no ``/``, ``*``,
``$`` or ``?`` (which would change a key expression's meaning) and no trailing newline.
The store wraps :func:`check_id` into its ``InvalidRecord``; the decoder and the key
parser use :func:`is_valid_id`. (A module of its own so that ``messages`` and ``keys``
can both import it without importing each other.)
"""

from __future__ import annotations

import re

ID_PATTERN = re.compile(r"[A-Za-z0-9_-]{1,64}")
"""The id pattern; match it with ``fullmatch`` (:func:`is_valid_id`): ``re.match`` with
``$`` would let a trailing newline through."""


def is_valid_id(value: object) -> bool:
    """Whether ``value`` is a string made entirely of 1–64 of ``[A-Za-z0-9_-]``."""
    return isinstance(value, str) and ID_PATTERN.fullmatch(value) is not None


def check_id(value: str, what: str = "robot id") -> str:
    """Return ``value`` if it is a valid id (:func:`is_valid_id`), else raise ValueError
    saying why (``what`` names the id in the message)."""
    if not isinstance(value, str):
        raise ValueError(f"{what} must be a string, got {type(value).__name__}")
    if not is_valid_id(value):
        raise ValueError(f"{what} {value[:80]!r} must match [A-Za-z0-9_-]{{1,64}}")
    return value
