"""docker-compose.yml, the Dockerfile and the router config, checked without Docker.

The file is validated against the Compose Specification's JSON schema (vendored from the
docker-compose 1.29.2 wheel on PyPI, see compose_spec.json.SOURCE.md); every command is
parsed by the real parser of the program it runs (``beaconloc``'s, the setup module's,
zenohd's options); every BEACONLOC_* variable must be a setting the processes read.

Kept beside tests/integration/test_compose_engine.py: an engine runs a file with a variable
nobody reads or an unpinned image without a word, and finds a command that does not parse
only after an image build and an ``up``; these checks take a second and need no engine.
Where docker-compose is installed (as in CI) ``docker-compose config`` checks the schema too.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from importlib.metadata import version

import pytest

from . import composefile as cf


@pytest.fixture(scope="module")
def doc() -> dict:
    return cf.load()


@pytest.fixture(scope="module")
def services(doc: dict) -> dict:
    return doc["services"]


def test_the_file_has_no_problem_at_all() -> None:
    problems = cf.problems()
    assert problems == [], "\n".join(problems)


def test_the_vendored_schema_is_the_one_from_the_docker_compose_wheel() -> None:
    assert cf.sha256(cf.SCHEMA_FILE) == cf.SCHEMA_SHA256
    source = (cf.HERE / "compose_spec.json.SOURCE.md").read_text()
    assert cf.SCHEMA_SHA256 in source and "docker-compose" in source and "1.29.2" in source
    assert json.loads(cf.SCHEMA_FILE.read_text())["title"] == "Compose Specification"


def test_the_file_validates_against_the_compose_specification(doc: dict) -> None:
    assert cf.schema_problems(doc) == []
    assert cf.schema_problems(cf.load_raw()) == []  # before interpolation too


def test_the_schema_check_catches_a_misspelled_key(doc: dict) -> None:
    broken = json.loads(json.dumps(doc))
    broken["services"]["server"]["helthcheck"] = broken["services"]["server"].pop("healthcheck")
    broken["services"]["robots"]["depends_on"]["setup"]["condition"] = "service_done"
    problems = cf.schema_problems(broken)
    assert any("services.server" in p and "helthcheck" in p for p in problems), problems
    assert any("service_done" in p for p in problems), problems


def test_the_services_are_the_stack(services: dict) -> None:
    assert {"zenoh", "postgres", "server", "proxy", "setup", "robots", "tests"} <= set(services)
    assert services["tests"]["profiles"] == ["test"]
    stack = ("zenoh", "postgres", "server", "proxy", "setup", "robots")
    assert all("profiles" not in services[n] for n in stack)


def test_every_command_parses_with_the_parser_of_its_program(services: dict) -> None:
    progs = {name: cf.program_of(name, svc) for name, svc in services.items()}
    assert progs["server"].kind == "beaconloc" and progs["server"].namespace.command == "server"
    robots = progs["robots"].namespace
    assert robots.command == "robots" and robots.count == 3
    assert robots.connect == ["tcp/zenoh:7447"]
    setup = progs["setup"]
    assert setup.module == "deploy.register_world"
    assert setup.namespace.api == "http://server:8080/api/v1"
    assert setup.namespace.map_id == "paper-world"
    assert progs["postgres"].kind == "postgres" and progs["postgres"].args == []  # the image's
    assert progs["zenoh"].kind == "zenohd"
    assert progs["zenoh"].namespace.config == "/etc/zenoh/router.json5"
    assert progs["tests"].kind == "pytest" and progs["tests"].args[0] == "tests/integration/compose"


def test_a_misspelled_command_or_option_does_not_parse(services: dict) -> None:
    server = {**services["server"], "command": ["sever"]}
    with pytest.raises(ValueError, match=r"service server: .*invalid choice: 'sever'"):
        cf.program_of("server", server)
    robots = {**services["robots"], "command": ["robots", "--count", "3", "--conect", "x"]}
    with pytest.raises(ValueError, match=r"service robots: .*--conect"):
        cf.program_of("robots", robots)
    zenoh = {**services["zenoh"], "command": ["--confg", "/etc/zenoh/router.json5"]}
    with pytest.raises(ValueError, match=r"service zenoh: .*--confg"):
        cf.program_of("zenoh", zenoh)


def test_every_beaconloc_variable_is_a_setting_or_a_client_variable(services: dict) -> None:
    from server.settings import Settings

    fields = {f"BEACONLOC_{f.upper()}" for f in Settings.model_fields}
    known = fields | cf.CLIENT_VARIABLES | cf.FILE_VARIABLES
    for name, svc in services.items():
        for key in cf.service_environment(svc):
            if not key.startswith("BEACONLOC_"):
                continue
            if name == "tests":
                assert key in cf.TEST_VARIABLES, key
            elif key in cf.PENDING_SETTINGS and key not in fields:
                continue  # the viewer's setting, not merged yet (see PENDING_SETTINGS)
            else:
                assert key in known, f"services.{name}.environment.{key} is read by nobody"
    env = cf.service_environment(services["server"])
    assert env["BEACONLOC_ZENOH_CONNECT"] == "tcp/zenoh:7447"
    assert env["BEACONLOC_HTTP_HOST"] == "0.0.0.0"
    assert env["BEACONLOC_DB_URL"] == "postgresql://beaconloc@postgres:5432/beaconloc"
    assert "BEACONLOC_DB_PATH" not in env  # the URL would take precedence anyway
    assert env["BEACONLOC_VIEWER_PORT"] == "8081"
    assert cf.settings_problems("server", env) == []


def test_a_variable_nobody_reads_is_reported(services: dict, tmp_path) -> None:
    text = cf.COMPOSE_FILE.read_text().replace("BEACONLOC_DEFAULT_MAP:", "BEACONLOC_DEFAULT_MAPP:")
    path = tmp_path / "docker-compose.yml"
    path.write_text(text)
    shutil.copytree(cf.ROOT / "deploy", tmp_path / "deploy")
    problems = cf.problems(path)
    assert any("BEACONLOC_DEFAULT_MAPP: no such setting" in p for p in problems), problems


def test_every_variable_has_a_default_and_none_is_a_setting_name() -> None:
    raw = cf.load_raw()
    refs = cf.references(raw)
    assert refs, "the file interpolates nothing"
    assert cf.default_problems(raw) == []
    names = {r.name for r in refs}
    assert "BEACONLOC_ZENOH_CONNECT" not in names and "BEACONLOC_DB_PATH" not in names
    assert "BEACONLOC_DB_URL" not in names


def test_the_interpolation_follows_compose() -> None:
    env = {"SET": "v", "EMPTY": ""}
    f = cf.interpolate_str
    assert f("${SET:-d} ${UNSET:-d} ${EMPTY:-d} ${EMPTY-d} $SET $$SET", env, "x") == "v d d  v $SET"
    assert f("${SET:+alt}|${UNSET:+alt}|${EMPTY+alt}", env, "x") == "alt||alt"
    assert f("${SET:?needed}", env, "x") == "v"
    with pytest.raises(cf.ComposeError, match="x: required variable UNSET is missing a value: why"):
        f("${UNSET:?why}", env, "x")
    with pytest.raises(cf.ComposeError, match="invalid interpolation"):
        f("${not valid}", env, "x")


def test_images_are_pinned_and_zenoh_is_the_python_packages_release(services: dict) -> None:
    for name, svc in services.items():
        image = svc["image"]
        assert re.fullmatch(r"[\w./-]+:[\w.-]+", image) and not image.endswith(":latest"), name
    assert services["zenoh"]["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    # the official image, at the major version of Debian's package that the tests run
    assert services["postgres"]["image"] == "postgres:15"
    for name in ("server", "setup", "robots"):
        assert services[name]["build"] == {
            "context": ".",
            "target": "runtime",
            "args": {"PYTHON_IMAGE": "python:3.11-slim-bookworm"},  # the Dockerfile's default
        }
    assert services["tests"]["build"]["target"] == "test"


def test_the_server_is_healthchecked_on_readyz_and_its_database_is_on_a_volume(
    doc: dict, services: dict
) -> None:
    server = services["server"]
    test = cf.healthcheck_argv(server)
    assert test is not None and test[0] == "python" and any("/readyz" in t for t in test)
    db = services["postgres"]
    mounts = cf.service_volumes(db)
    assert cf.Mount("volume", "beaconloc-data", "/var/lib/postgresql/data", False) in mounts
    assert cf.postgres_data_dir(db) == "/var/lib/postgresql/data/pgdata"  # on the volume
    assert "beaconloc-data" in doc["volumes"]
    # The replicas publish nothing (they scale); the proxy publishes REST and the viewer.
    assert cf.service_ports(server) == [] and server["expose"] == ["8080", "8081"]
    proxy = services["proxy"]
    assert {(p.target, p.published) for p in cf.service_ports(proxy)} == {
        (8080, "8080"),
        (8081, "8081"),
    }
    assert cf.depends_on(proxy) == {"server": "service_healthy"}
    assert cf.service_ports(db) == [] and db["expose"] == ["5432"]  # the compose network only
    assert cf.healthcheck_argv(db) == [
        "pg_isready", "-h", "127.0.0.1", "-p", "5432", "-U", "beaconloc", "-d", "beaconloc"
    ]  # fmt: skip
    assert cf.depends_on(server) == {"zenoh": "service_started", "postgres": "service_healthy"}
    assert cf.depends_on(services["setup"]) == {"server": "service_healthy"}
    assert cf.depends_on(services["robots"])["setup"] == "service_completed_successfully"


def test_the_healthcheck_command_fails_when_nothing_answers() -> None:
    """The healthcheck's own code fails on a closed port (the server's readiness is in the
    stack suite, where the launcher runs this very command)."""
    import sys

    from beaconloc.stack import free_port

    test = cf.healthcheck_argv(cf.load()["services"]["server"])
    assert test is not None
    env = {"BEACONLOC_HTTP_PORT": str(free_port()), "PATH": "/usr/bin:/bin"}
    r = subprocess.run([sys.executable, *test[1:]], env=env, capture_output=True, timeout=20)
    assert r.returncode != 0 and b"Connection refused" in r.stderr


def test_the_router_config_is_a_tcp_listener_without_multicast(services: dict) -> None:
    cfg = cf.zenoh_config_of("zenoh", services["zenoh"], cf.ROOT)
    assert cfg["path"] == cf.ROOT / "deploy" / "zenoh" / "router.json5"
    assert cfg == {**cfg, "mode": "router", "listen": ["tcp/0.0.0.0:7447"], "multicast": False}
    assert cf.listen_ports("zenoh", services["zenoh"], cf.ROOT) == {7447}


def test_the_dockerfile_builds_a_non_root_image_with_beaconloc_as_entrypoint() -> None:
    stages = cf.dockerfile_stages()
    runtime = stages["runtime"]
    assert re.fullmatch(r"python:3\.11(\.\d+)?-slim(-\w+)?", runtime["from"]), runtime["from"]
    assert runtime["user"] not in ("root", "0", "")
    assert runtime["entrypoint"] == ["beaconloc"]
    # Exactly the locked set, hashes checked, then the package without resolving anything.
    locked = r"pip install --require-hashes --no-deps -r requirements/{}\.lock(\s|$)"
    assert any(re.search(locked.format("runtime"), run) for run in runtime["run"])
    assert any(re.search(locked.format("dev"), run) for run in stages["test"]["run"])
    package = r"pip install --no-deps --no-build-isolation --no-index \.(\s|$)"
    assert any(re.search(package, run) for run in runtime["run"])
    every_install = [r for st in stages.values() for r in st["run"] if "pip install" in r]
    assert all("--no-deps" in run for run in every_install), every_install
    assert stages["test"]["user"] == runtime["user"]
    text = cf.DOCKERFILE.read_text()
    assert "HEALTHCHECK" not in text  # it is in docker-compose.yml
    assert not re.search(r"localhost|127\.0\.0\.1", text.split("FROM", 1)[1])


def test_the_locked_installs_copy_only_their_lock_file_before_them() -> None:
    """The runtime image's slowest layer (pip installing the locked set, 12+ minutes with
    nothing cached under vfs) is rebuilt whenever a file copied before it changes: only the
    lock it installs may be copied before it, so that editing requirements/debian.txt or
    build.in keeps the layer cached. (The test stage's dev install comes after the package,
    so it is rebuilt with any change to the code; the engine stage does not build it.)"""
    steps = cf.dockerfile_stages()["runtime"]["steps"]
    at = next(i for i, (w, r) in enumerate(steps) if w == "RUN" and "runtime.lock" in r)
    before = [r.split() for w, r in steps[:at] if w == "COPY"]
    sources = [src for argv in before for src in argv[:-1] if not src.startswith("--")]
    assert sources == ["requirements/runtime.lock"], before


def test_the_dockerignore_keeps_local_state_out_of_the_image() -> None:
    lines = {
        ln.strip()
        for ln in (cf.ROOT / ".dockerignore").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    }
    assert {".git", ".venv", "data", "**/__pycache__"} <= lines
    copied = {"server", "clients", "web", "deploy", "tests", "requirements", "pyproject.toml"}
    copied |= {"README.md"}
    assert not copied & lines


@pytest.mark.skipif(
    shutil.which("docker-compose") is None,
    reason="docker-compose is not installed (apt-get install docker-compose: v1 validates "
    "with the same schema, so the schema test above stands in for it)",
)
def test_docker_compose_accepts_the_file() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEACONLOC_")}
    r = subprocess.run(
        ["docker-compose", "-f", str(cf.COMPOSE_FILE), "--profile", "test", "config", "--quiet"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cf.ROOT,
        env=env,
    )
    assert r.returncode == 0, r.stderr
