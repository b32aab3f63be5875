"""Rendezvous (highest-random-weight) assignment of robots to server instances.

Every server instance of one cluster computes, for each robot, the same owner from the
same set of live instances, with no coordinator: the instance whose weight
``blake2b(instance, robot_id)`` is the highest. The hash is keyed on the bytes alone
(never Python's salted ``hash()``), so every process, on every machine, agrees. When an
instance leaves, only its robots move (each to its second-highest instance); when one
joins, only the robots it now wins move, all to it (about ``1/(n+1)`` of them).

A rule of the protocol rather than of the server: a client can compute a robot's owner
from the live ``<prefix>/cluster/<cluster>/<instance>`` tokens too (docs/protocol.md §6).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

__all__ = ["owner", "weight"]


def weight(robot_id: str, instance: str) -> int:
    """The 64-bit weight of ``instance`` for ``robot_id`` (the same in every process).

    Args:
        robot_id: the robot's id (the one id rule: ``[A-Za-z0-9_-]{1,64}``).
        instance: a server instance name (the same rule).

    Returns:
        An unsigned 64-bit integer: blake2b (8-byte digest) of ``instance``, a NUL byte
        and ``robot_id``, read big-endian. The NUL keeps ``("ab", "c")`` apart from
        ``("a", "bc")``.
    """
    digest = hashlib.blake2b(
        instance.encode() + b"\x00" + robot_id.encode(), digest_size=8
    ).digest()
    return int.from_bytes(digest, "big")


def owner(robot_id: str, instances: Iterable[str]) -> str:
    """The instance that owns ``robot_id`` among ``instances``.

    Args:
        robot_id: the robot's id.
        instances: the live instances of the cluster (any order; duplicates are harmless).

    Returns:
        The instance of the highest :func:`weight` (a tie, which takes a 64-bit
        collision, goes to the greater name, so the answer never depends on the order).
        ValueError when ``instances`` is empty.
    """
    best: tuple[int, str] | None = None
    for instance in instances:
        key = (weight(robot_id, instance), instance)
        if best is None or key > best:
            best = key
    if best is None:
        raise ValueError(f"no live instance to own robot {robot_id!r}")
    return best[1]
