"""The one schema-migration runner of every store backend.

Each backend keeps its own ordered list of steps, ``MIGRATIONS`` (``MIGRATIONS[k]`` is the
SQL statements that upgrade schema version ``k`` to ``k + 1``; append, never edit), and the
lists of all backends have the same length: version ``v`` means the same tables, columns
and constraints whichever database holds them (a step that one backend does not need is an
empty tuple there, with a comment saying why). A backend tells the runner how to take its
migration lock, read and write the version, and check a step (:class:`MigrationTarget`):

* SQLite keeps the version in ``PRAGMA user_version`` and takes ``BEGIN IMMEDIATE``;
* PostgreSQL keeps it in the one-row table ``beaconloc_schema`` and takes a transaction-level
  advisory lock, so that servers starting at once upgrade the database exactly once.

:func:`migrate` applies the missing steps in order, each in one transaction together with
its version bump (DDL is transactional in both databases): a failed step leaves the previous
version, whole. A database whose version is newer than the steps this code knows is refused
with ``SchemaVersionError`` and left untouched.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import AbstractContextManager
from typing import Protocol

from .base import SchemaVersionError, StoreError

Steps = Sequence[Sequence[str]]
"""``steps[k]``: the statements that upgrade version ``k`` to ``k + 1``."""


class MigrationTarget(Protocol):
    """What the runner needs of one open database (one connection)."""

    where: str
    """The database as messages name it (a file path, a URL without its password)."""
    errors: tuple[type[BaseException], ...]
    """The driver's error classes; the runner reports them as ``StoreError``."""

    def exclusive(self) -> AbstractContextManager[None]:
        """One transaction holding the database's migration lock: committed when the block
        ends normally, rolled back when it raises."""
        ...

    def version(self) -> int:
        """The schema version stored in the database (0 for an empty database)."""
        ...

    def execute(self, statement: str) -> None: ...

    def verify(self, version: int) -> None:
        """Check the database after step ``version -> version + 1`` ran, before its commit
        (raise one of ``errors`` if it broke something)."""
        ...

    def set_version(self, version: int) -> None: ...


def check_version(where: str, version: int, known: int) -> None:
    """``SchemaVersionError`` if ``version`` is newer than the ``known`` steps."""
    if version > known:
        raise SchemaVersionError(
            f"{where} has schema version {version}, but this BeaconLoc knows only "
            f"versions up to {known}; it was written by a newer BeaconLoc. Upgrade "
            "BeaconLoc to open it (the database was left untouched)."
        )


def migrate(target: MigrationTarget, steps: Steps) -> int:
    """Bring the database of ``target`` to version ``len(steps)``; returns that version.

    Every step runs in its own transaction under the migration lock, and the version is
    read again under it, so that another process upgrading at the same time is seen (its
    steps are not applied twice). ``StoreError`` (``schema migration failed``) when a step
    fails: the database keeps the version before it.
    """
    known = len(steps)
    while True:
        try:
            with target.exclusive():
                version = target.version()
                check_version(target.where, version, known)  # another process may have upgraded
                if version == known:
                    return version
                for statement in steps[version]:
                    target.execute(statement)
                target.verify(version)
                target.set_version(version + 1)
        except target.errors as exc:
            raise StoreError(f"{target.where}: schema migration failed: {exc}") from exc
