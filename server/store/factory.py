"""Which store a process opens: PostgreSQL when ``BEACONLOC_DB_URL`` is set, else the SQLite
file ``BEACONLOC_DB_PATH`` (the embedded default of a single server and of ``make demo``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .base import Store

if TYPE_CHECKING:
    from server.settings import Settings


def is_postgres_url(target: str) -> bool:
    """True for a ``postgresql://`` (or ``postgres://``) connection URL."""
    return target.startswith(("postgresql://", "postgres://"))


def open_database(target: str, *, owner: str | None = None) -> Store:
    """The store at ``target``: a ``postgresql://`` URL or a SQLite file path.

    Args:
        target: ``postgresql://user@host:port/db`` (libpq URL; the database must exist,
            its tables are created or upgraded at open), or the path of a SQLite file
            (created with its parent directories if missing; ``":memory:"`` for a
            throw-away database).
        owner: the name of the server that opens it. On SQLite it takes the file's
            one-owner lock (``StoreLocked`` if another live process holds it); on
            PostgreSQL, which several instances share, it names the connections.

    Returns:
        An open ``Store`` (``SqliteStore`` or ``PostgresStore``); ``StoreError`` if it
        cannot be opened, ``SchemaVersionError`` if a newer BeaconLoc wrote it.
    """
    if is_postgres_url(target):
        from .postgres import PostgresStore  # psycopg is loaded only when used

        return PostgresStore(target, application_name=f"beaconloc {owner or 'tool'}")
    from .sqlite import SqliteStore

    return SqliteStore(target, owner=owner)


def store_target(settings: Settings) -> str:
    """The database the settings name: ``db_url`` if set (it takes precedence), else
    ``db_path``."""
    url = settings.db_url.get_secret_value() if settings.db_url is not None else ""
    return url or settings.db_path


def describe_store(settings: Settings) -> str:
    """The database the settings name, for logs: a URL without its password, or the path."""
    target = store_target(settings)
    if is_postgres_url(target):
        from .postgres_schema import redact

        return redact(target)
    return target


def open_store(settings: Settings) -> Store:
    """The store of the server process (its composition root, ``beaconloc.runner``).

    Args:
        settings: ``db_url`` (``BEACONLOC_DB_URL``, a ``postgresql://`` URL) takes
            precedence over ``db_path`` (``BEACONLOC_DB_PATH``, a SQLite file);
            ``instance`` names the owner (SQLite: its one-owner lock).

    Returns:
        The open ``Store``; ``StoreError`` (``StoreLocked`` on a SQLite file another server
        owns) if it cannot be opened.
    """
    url = settings.db_url.get_secret_value() if settings.db_url is not None else ""
    if url and not is_postgres_url(url):
        from .base import StoreError

        shown = url.split("://", 1)[0] + "://…" if "://" in url else "no scheme"  # no password
        raise StoreError(f"BEACONLOC_DB_URL must be a postgresql:// URL (got {shown})")
    return open_database(store_target(settings), owner=settings.instance)
