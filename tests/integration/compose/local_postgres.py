"""The ``postgres`` image's service, run here: what the image's entrypoint does, with
Debian's ``postgresql`` binaries (tests/pgserver.py finds them).

``python -m tests.integration.compose.local_postgres --port PORT`` reads the service's own
environment as the image does (``PGDATA``, ``POSTGRES_USER``, ``POSTGRES_DB``,
``POSTGRES_PASSWORD``, ``POSTGRES_HOST_AUTH_METHOD``): on an empty ``PGDATA`` it runs
``initdb`` (that user as superuser, that authentication for TCP connections, the password
if given: the image's refusal of a password-less non-trust setup included) and creates the
database; then it becomes ``postgres`` in the foreground on ``127.0.0.1:PORT`` (no Unix
socket), so that the launcher's signals reach the server itself (SIGINT: fast shutdown,
the image's STOPSIGNAL). As root it drops to the ``postgres`` user first (PostgreSQL refuses
to run as root), and ``PGDATA`` must be a directory that user may enter.

Kept for the compose suite without an engine, and because it is where the password path
runs (``BEACONLOC_DB_AUTH=scram-sha-256``, and the refusal to initialize without a
password): test_compose_engine.py runs the stand-in image deploy/images/postgres with the
default ``trust`` only, and restarts it under writes. Unlike that image it has no
``POSTGRES_INITDB_ARGS`` or ``/docker-entrypoint-initdb.d`` (the compose file uses neither),
its cluster's locale is C (the image's C.UTF-8, the official image's en_US.utf8), and it
listens on 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import os
import pwd
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from tests.pgserver import bin_dir


def _as_postgres() -> dict[str, object]:
    """``subprocess`` arguments that run a child as the postgres user (when root)."""
    if os.geteuid() != 0:
        return {}
    pg = pwd.getpwnam("postgres")
    return {"user": pg.pw_uid, "group": pg.pw_gid, "extra_groups": []}


def _initialize(bins: Path, data: Path, user: str, db: str, password: str, auth: str) -> None:
    data.mkdir(parents=True, exist_ok=True)
    if os.geteuid() == 0:
        pg = pwd.getpwnam("postgres")
        os.chown(data, pg.pw_uid, pg.pw_gid)
    data.chmod(0o700)
    secrets = Path(tempfile.mkdtemp(prefix="beaconloc-initdb-"))  # not in PGDATA: kept empty
    pwfile = secrets / "pw"
    pwfile.write_text(password + "\n")
    try:
        if os.geteuid() == 0:
            pg = pwd.getpwnam("postgres")
            os.chown(secrets, pg.pw_uid, pg.pw_gid)
            os.chown(pwfile, pg.pw_uid, pg.pw_gid)
        argv = [str(bins / "initdb"), "-D", str(data), "-U", user, "-E", "UTF8", "--locale=C"]
        argv += ["--auth-local=trust", f"--auth-host={auth}", "--no-instructions"]
        if password:
            argv.append(f"--pwfile={pwfile}")
        subprocess.run(argv, check=True, cwd=data, **_as_postgres())  # type: ignore[call-overload]
    finally:
        shutil.rmtree(secrets, ignore_errors=True)
    if db != "postgres":
        single = [str(bins / "postgres"), "--single", "-D", str(data), "postgres"]
        subprocess.run(
            single,
            input=f'CREATE DATABASE "{db}";\n',
            text=True,
            check=True,
            cwd=data,
            stdout=subprocess.DEVNULL,
            **_as_postgres(),  # type: ignore[call-overload]
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--port", type=int, required=True)
    args = p.parse_args(argv)
    bins = bin_dir()
    if bins is None or not (bins / "postgres").exists():
        print("local postgres: no PostgreSQL server binaries (apt-get install postgresql)")
        return 1
    data = Path(os.environ.get("PGDATA") or "")
    if not data.is_absolute():
        print(f"local postgres: PGDATA must be an absolute path, got {str(data)!r}")
        return 1
    user = os.environ.get("POSTGRES_USER") or "postgres"
    db = os.environ.get("POSTGRES_DB") or user
    password = os.environ.get("POSTGRES_PASSWORD") or ""
    auth = os.environ.get("POSTGRES_HOST_AUTH_METHOD") or "scram-sha-256"
    if not (data / "PG_VERSION").exists():
        if auth != "trust" and not password:
            print(  # the image's own refusal
                "Error: Database is uninitialized and superuser password is not specified. "
                "You must specify POSTGRES_PASSWORD to a non-empty value for the superuser."
            )
            return 1
        _initialize(bins, data, user, db, password, auth)
    server = [str(bins / "postgres"), "-D", str(data), "-p", str(args.port)]
    server += ["-c", "listen_addresses=127.0.0.1", "-c", "unix_socket_directories="]
    sys.stdout.flush()
    if os.geteuid() == 0:
        pg = pwd.getpwnam("postgres")
        os.setgroups([])
        os.setgid(pg.pw_gid)
        os.setuid(pg.pw_uid)
    os.chdir(data)
    os.execv(server[0], server)
    return 1  # not reached


if __name__ == "__main__":
    sys.exit(main())
