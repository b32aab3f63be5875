"""``BEACONLOC_API_TOKEN`` from the host (the shell, or the ``.env`` file Compose reads)
reaches the ``server`` and the ``setup`` services of docker-compose.yml, and nothing else;
the file holds no secret of its own. ``BEACONLOC_DB_PASSWORD`` likewise reaches ``postgres``
(``POSTGRES_PASSWORD``) and the server (libpq's ``PGPASSWORD``) only.

The token's run is tests/integration/test_compose_engine.py's (a real engine, the token from
``.env``: 401 without it, 201 with it, setup succeeding). The database password's is kept
here, on the stack started as local processes, because the engine runs only the default
``trust``: with ``BEACONLOC_DB_AUTH=scram-sha-256`` the database wants the password and the
server, which sends it, comes up.
"""

from __future__ import annotations

from pathlib import Path

from . import composefile as cf
from .local import LocalCompose
from .test_compose_breakage import broken_copy

TOKEN = "compose-secret-3f9a1c"
SECRET = "BEACONLOC_API_TOKEN"


def test_the_token_reaches_the_server_and_setup_and_only_them() -> None:
    given = cf.load(env={SECRET: TOKEN})["services"]
    for name in ("server", "setup"):
        assert cf.service_environment(given[name]).get(SECRET) == TOKEN, name
    for name in set(given) - {"server", "setup"}:
        assert SECRET not in cf.service_environment(given[name]), name
    unset = cf.load()["services"]  # not set on the host: empty, which the server reads as none
    assert {cf.service_environment(unset[n])[SECRET] for n in ("server", "setup")} == {""}
    assert cf.secret_problems(cf.load_raw()) == []
    assert cf.settings_problems("server", cf.service_environment(given["server"])) == []


def test_a_secret_written_in_the_file_or_not_passed_is_reported(tmp_path: Path) -> None:
    baked = broken_copy(tmp_path, f"{SECRET}: ${{{SECRET}:-}}", f"{SECRET}: ${{{SECRET}:-hunter2}}")
    problems = cf.problems(baked)
    assert any(
        "the secret BEACONLOC_API_TOKEN has a default written in the file" in p for p in problems
    ), problems
    missing = broken_copy(
        tmp_path, f"      {SECRET}: ${{{SECRET}:-}}  # sent on its REST writes\n", ""
    )
    problems = cf.problems(missing)
    assert (
        "services.setup.environment: no BEACONLOC_API_TOKEN (write BEACONLOC_API_TOKEN: "
        "${BEACONLOC_API_TOKEN:-} so that the host's value reaches it)" in problems
    ), problems


DB_PASSWORD = "db-secret-7c2e91"
DB_SECRET = "BEACONLOC_DB_PASSWORD"


def test_the_db_password_reaches_postgres_and_the_server_and_only_them() -> None:
    given = cf.load(env={DB_SECRET: DB_PASSWORD})["services"]
    users = {"postgres": "POSTGRES_PASSWORD", "server": "PGPASSWORD"}
    for name, key in users.items():
        assert cf.service_environment(given[name])[key] == DB_PASSWORD, name
    for name in set(given) - set(users):
        assert DB_PASSWORD not in cf.service_environment(given[name]).values(), name
    unset = cf.load()["services"]
    assert {cf.service_environment(unset[n])[k] for n, k in users.items()} == {""}
    assert cf.problems(env={DB_SECRET: DB_PASSWORD}) == []


def test_with_a_db_password_the_database_wants_it_and_the_server_sends_it(
    tmp_path: Path,
) -> None:
    import psycopg
    import pytest

    stack = LocalCompose(
        tmp_path / "run",
        variables={DB_SECRET: DB_PASSWORD, "BEACONLOC_DB_AUTH": "scram-sha-256"},
    )
    try:
        stack.up("server")  # healthy: /readyz says the store (and the bus) answer
        port = stack.local_port("postgres", 5432)
        url = f"postgresql://beaconloc@127.0.0.1:{port}/beaconloc"
        with pytest.raises(psycopg.OperationalError, match="password"):
            psycopg.connect(url, connect_timeout=5).close()  # no password: refused
        psycopg.connect(url, password=DB_PASSWORD, connect_timeout=5).close()
    finally:
        stack.close()
    assert DB_PASSWORD not in stack.log("server", chars=100_000)
