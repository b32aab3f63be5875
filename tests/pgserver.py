"""A throw-away PostgreSQL server for the tests: Debian's ``postgresql`` binaries
(``initdb``, ``pg_ctl``) on a temporary directory and a free loopback port.

``initdb`` refuses to run as root, so as root the server runs as the ``postgres`` user
(``runuser -u postgres --``) on a directory handed to that user. :func:`find_problem` says
why a server cannot be started here (no binaries, root without a ``postgres`` user), for a
test to skip with that reason; ``BEACONLOC_TEST_PG_REQUIRED=1`` (set by ``.ci/run``) turns
the skip into a failure. The server trusts local connections (user ``beaconloc``), keeps
``fsync`` on (a commit is on disk when it returns, as in production) and each test gets a
database of its own (:meth:`PgServer.new_database`).
"""

from __future__ import annotations

import glob
import itertools
import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

from beaconloc.stack import free_port

USER = "beaconloc"
"""The database superuser the tests connect as."""


def bin_dir() -> Path | None:
    """The directory of ``initdb`` and ``pg_ctl``: ``$BEACONLOC_PG_BIN``, else the newest
    ``/usr/lib/postgresql/<version>/bin`` (Debian), else the ``PATH``'s."""
    env = os.environ.get("BEACONLOC_PG_BIN")
    if env:
        return Path(env)
    found = sorted(
        glob.glob("/usr/lib/postgresql/*/bin/initdb"),
        key=lambda p: int(Path(p).parts[-3]) if Path(p).parts[-3].isdigit() else 0,
    )
    if found:
        return Path(found[-1]).parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


def _run_as() -> list[str]:
    if os.geteuid() != 0:
        return []
    return ["runuser", "-u", "postgres", "--"]


def find_problem() -> str | None:
    """Why no PostgreSQL server can be started here, or None."""
    bins = bin_dir()
    if bins is None or not (bins / "initdb").exists() or not (bins / "pg_ctl").exists():
        return (
            "no PostgreSQL server binaries (initdb, pg_ctl): apt-get install postgresql "
            "(or set BEACONLOC_PG_BIN)"
        )
    if os.geteuid() == 0:
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root, and there is no postgres user for initdb to run as"
        if shutil.which("runuser") is None:
            return "running as root, and runuser is missing (initdb refuses root)"
    return None


class PgServer:
    """One PostgreSQL server on ``127.0.0.1:<port>``; :meth:`stop` removes it."""

    def __init__(self) -> None:
        bins = bin_dir()
        assert bins is not None
        self.bins = bins
        self.dir = Path(tempfile.mkdtemp(prefix="beaconloc-pg-"))
        self.data = self.dir / "data"
        self.port = free_port()
        self._names = itertools.count()
        if os.geteuid() == 0:
            pg = pwd.getpwnam("postgres")
            os.chown(self.dir, pg.pw_uid, pg.pw_gid)
        self._pg(
            "initdb", "-D", str(self.data), "-U", USER, "--auth=trust", "-E", "UTF8",
            "--locale=C", "--no-instructions",
        )  # fmt: skip
        options = (
            f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 "
            "-c max_connections=300 -c fsync=on -c synchronous_commit=on"
        )
        self._pg(
            "pg_ctl", "-D", str(self.data), "-o", options, "-l", str(self.dir / "server.log"),
            "-w", "-t", "60", "start",
        )  # fmt: skip

    def _pg(self, program: str, *args: str) -> None:
        r = subprocess.run(
            [*_run_as(), str(self.bins / program), *args],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        if r.returncode != 0:
            raise RuntimeError(f"{program} failed ({r.returncode}): {r.stderr or r.stdout}")

    def url(self, dbname: str = "postgres") -> str:
        return f"postgresql://{USER}@127.0.0.1:{self.port}/{dbname}"

    def sql(self, statement: str, dbname: str = "postgres") -> None:
        import psycopg

        with psycopg.connect(self.url(dbname), autocommit=True) as conn:
            conn.execute(statement.encode())

    def new_database(self) -> str:
        """A new empty database; returns its URL."""
        name = f"t{next(self._names)}"
        self.sql(f"CREATE DATABASE {name}")
        return self.url(name)

    def log(self) -> str:
        path = self.dir / "server.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self) -> None:
        try:
            self._pg("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)
