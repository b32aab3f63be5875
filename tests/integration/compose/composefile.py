"""Reading docker-compose.yml the way Compose does, and the static checks run on it.

* :func:`load` parses the YAML (merge keys included) and interpolates ``${VAR:-default}``
  and the other forms of the Compose Specification from an explicit mapping (by default
  empty: every variable takes its default, whatever this shell has set).
* The ``service_*`` helpers normalise the short and long syntaxes (environment as list or
  map, ports and volumes as strings or mappings, ``depends_on`` as list or map).
* :func:`problems` runs every check and returns what is wrong, one line each, naming the
  service and the key: the schema, each command against the real argument parser of the
  program it runs, the ``BEACONLOC_*`` variables against the server's settings, the
  addresses against the services that listen on them, images, healthchecks and volumes,
  and the database: the server's ``BEACONLOC_DB_URL`` against the ``postgres`` service
  (its user, database, data volume, healthcheck and authentication).
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import importlib
import io
import json
import re
import shlex
import sys
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
SCHEMA_FILE = HERE / "compose_spec.json"
SCHEMA_SHA256 = "0dc04bd346dcfee1b1419628fff79937bbf076925f298f272a2b490e2b112bac"
"""sha256 of compose_spec.json as it is in the docker-compose 1.29.2 wheel (see its SOURCE)."""

CLIENT_VARIABLES = frozenset({"BEACONLOC_ZENOH_CONNECT", "BEACONLOC_ZENOH_LISTEN"})
"""Read by the clients (clients/transport.py) and the router (server/bus/router.py)."""
FILE_VARIABLES = frozenset({"BEACONLOC_CONFIG_FILE"})
"""Read by server/settings.py itself (the optional config file)."""
SECRET_VARIABLES = frozenset(
    {"BEACONLOC_API_TOKEN", "BEACONLOC_DB_PASSWORD", "BEACONLOC_CLUSTER_KEY"}
)
"""Secrets: interpolated under their own name on purpose (the same token in the operator's
shell or ``.env`` and in the stack), never with a value written in the file."""
SECRET_USERS = {
    "BEACONLOC_API_TOKEN": {"server": "BEACONLOC_API_TOKEN", "setup": "BEACONLOC_API_TOKEN"},
    "BEACONLOC_DB_PASSWORD": {"postgres": "POSTGRES_PASSWORD", "server": "PGPASSWORD"},
    "BEACONLOC_CLUSTER_KEY": {"server": "BEACONLOC_CLUSTER_KEY"},
}
"""The services each secret must reach, and the variable it reaches each as: the server
checks the token, setup sends it; postgres sets the database password, the server's libpq
sends it; every server replica holds the cluster key."""
PENDING_SETTINGS = {"BEACONLOC_VIEWER_PORT": "viewer_port"}
"""Set in docker-compose.yml ahead of the setting that reads it (the viewer, being built):
accepted while ``Settings`` lacks the field, checked like any other once it has it."""
TEST_VARIABLES = frozenset(
    {
        "BEACONLOC_TEST_API",
        "BEACONLOC_TEST_ZENOH",
        "BEACONLOC_TEST_VIEWER",
        "BEACONLOC_TEST_ROBOTS",
        "BEACONLOC_TEST_MAP",
        "BEACONLOC_TEST_PROXY_API",
        "BEACONLOC_TEST_PROXY_VIEWER",
    }
)
"""Read by tests/integration/compose/conftest.py; only the ``tests`` service may set them."""
ZENOH_IMAGE = "eclipse/zenoh"
POSTGRES_IMAGE = "postgres"
"""The official PostgreSQL image (``docker.io/library/postgres``)."""
NGINX_IMAGE = "nginx"
"""The official nginx image (``docker.io/library/nginx``), the REST and viewer proxy."""
NGINX_TEMPLATES = "/etc/nginx/templates"
"""Where the nginx image reads the ``*.template`` files it renders at start."""
POSTGRES_DATA = "/var/lib/postgresql/data"
"""The image's default PGDATA."""
BUS_COMMANDS = frozenset({"server", "robot", "robots", "kidnap", "replay", "record"})
"""beaconloc commands that need the Zenoh router."""
LOOPBACK = ("localhost", "127.0.0.1", "::1", "[::1]")


class ComposeError(ValueError):
    """The compose file cannot be read or interpolated; the message says where and why."""


# --------------------------------------------------------------------------- loading

_DOLLAR = re.compile(
    r"\$(?:(?P<escaped>\$)|\{(?P<braced>[^}]*)\}|(?P<named>[A-Za-z_][A-Za-z0-9_]*))"
)
_BRACED = re.compile(r"(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>.*))?", re.S)


@dataclass(frozen=True)
class VarRef:
    """One ``${NAME<op>arg}`` (or ``$NAME``) in the file, at ``where``."""

    name: str
    op: str | None
    arg: str
    where: str


def load_raw(path: Path = COMPOSE_FILE) -> dict[str, Any]:
    """The YAML document, not interpolated."""
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as err:
        raise ComposeError(f"{path}: not valid YAML: {err}") from err
    except OSError as err:
        raise ComposeError(f"{path}: {err}") from err
    if not isinstance(doc, dict):
        raise ComposeError(f"{path}: the top level must be a mapping")
    return doc


def walk_strings(doc: Any, where: str = "") -> Iterator[tuple[str, str]]:
    """(``where``, string) for every string value (not key) in ``doc``."""
    if isinstance(doc, str):
        yield where, doc
    elif isinstance(doc, dict):
        for k, v in doc.items():
            yield from walk_strings(v, f"{where}.{k}" if where else str(k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from walk_strings(v, f"{where}[{i}]")


def references(doc: Any) -> list[VarRef]:
    """Every variable reference in the string values of ``doc``."""
    out = []
    for where, text in walk_strings(doc):
        for m in _DOLLAR.finditer(text):
            if m["named"]:
                out.append(VarRef(m["named"], None, "", where))
            elif m["braced"] is not None:
                b = _BRACED.fullmatch(m["braced"])
                if b is None:
                    raise ComposeError(f"{where}: invalid interpolation {m.group(0)!r}")
                out.append(VarRef(b["name"], b["op"], b["arg"] or "", where))
    return out


def interpolate_str(text: str, env: Mapping[str, str], where: str) -> str:
    """``text`` with its variables replaced as Compose does; ComposeError for a missing
    required variable (``${VAR:?message}``) or a malformed reference."""

    def repl(m: re.Match[str]) -> str:
        if m["escaped"]:
            return "$"
        if m["named"]:
            return env.get(m["named"], "")
        b = _BRACED.fullmatch(m["braced"])
        if b is None:
            raise ComposeError(f"{where}: invalid interpolation {m.group(0)!r}")
        name, op, arg = b["name"], b["op"], b["arg"] or ""
        value = env.get(name)
        if op is None:
            return value or ""
        if op == ":-":
            return value if value else arg
        if op == "-":
            return value if value is not None else arg
        if op == ":+":
            return arg if value else ""
        if op == "+":
            return arg if value is not None else ""
        if (op == ":?" and not value) or (op == "?" and value is None):
            raise ComposeError(
                f"{where}: required variable {name} is missing a value: {arg or 'not set'}"
            )
        return value or ""

    return _DOLLAR.sub(repl, text)


def interpolate(doc: Any, env: Mapping[str, str], where: str = "") -> Any:
    if isinstance(doc, str):
        return interpolate_str(doc, env, where)
    if isinstance(doc, dict):
        return {k: interpolate(v, env, f"{where}.{k}" if where else str(k)) for k, v in doc.items()}
    if isinstance(doc, list):
        return [interpolate(v, env, f"{where}[{i}]") for i, v in enumerate(doc)]
    return doc


def load(path: Path = COMPOSE_FILE, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The compose file, interpolated from ``env`` (empty by default: the defaults)."""
    doc = interpolate(load_raw(path), env or {})
    services = doc.get("services")
    if not isinstance(services, dict) or not services:
        raise ComposeError(f"{path}: no services")
    for name, svc in services.items():
        if not isinstance(svc, dict):
            raise ComposeError(f"services.{name}: must be a mapping")
    return doc


# --------------------------------------------------------------------------- normalising


@dataclass(frozen=True)
class Port:
    host_ip: str | None
    published: str | None
    target: int


@dataclass(frozen=True)
class Mount:
    kind: str  # "volume" or "bind"
    source: str
    target: str
    read_only: bool


def argv_of(value: Any) -> list[str] | None:
    """A ``command``/``entrypoint`` as a list (the string form is split like a shell)."""
    if value is None:
        return None
    if isinstance(value, str):
        return shlex.split(value)
    return [str(v) for v in value]


def service_environment(svc: Mapping[str, Any]) -> dict[str, str | None]:
    """The ``environment`` of a service; None for a bare ``KEY`` (taken from the host)."""
    env = svc.get("environment") or {}
    out: dict[str, str | None] = {}
    if isinstance(env, dict):
        for k, v in env.items():
            out[str(k)] = None if v is None else str(v)
    else:
        for item in env:
            k, sep, v = str(item).partition("=")
            out[k] = v if sep else None
    return out


def service_ports(svc: Mapping[str, Any]) -> list[Port]:
    out = []
    for p in svc.get("ports") or []:
        if isinstance(p, dict):
            out.append(
                Port(
                    p.get("host_ip"),
                    None if p.get("published") is None else str(p["published"]),
                    int(p["target"]),
                )
            )
            continue
        text = str(p).split("/")[0]
        parts = text.rsplit(":", 2)
        if len(parts) == 3:
            out.append(Port(parts[0], parts[1], int(parts[2])))
        elif len(parts) == 2:
            out.append(Port(None, parts[0], int(parts[1])))
        else:
            out.append(Port(None, None, int(parts[0])))
    return out


def service_volumes(svc: Mapping[str, Any]) -> list[Mount]:
    out = []
    for v in svc.get("volumes") or []:
        if isinstance(v, dict):
            kind = str(v.get("type", "volume"))
            out.append(
                Mount(kind, str(v.get("source", "")), str(v["target"]), bool(v.get("read_only")))
            )
            continue
        parts = str(v).split(":")
        if len(parts) == 1:
            out.append(Mount("volume", "", parts[0], False))
            continue
        source, target = parts[0], parts[1]
        mode = parts[2] if len(parts) > 2 else ""
        kind = "bind" if source.startswith((".", "/", "~")) else "volume"
        out.append(Mount(kind, source, target, "ro" in mode.split(",")))
    return out


def depends_on(svc: Mapping[str, Any]) -> dict[str, str]:
    deps = svc.get("depends_on") or {}
    if isinstance(deps, list):
        return dict.fromkeys((str(d) for d in deps), "service_started")
    return {str(k): str((v or {}).get("condition", "service_started")) for k, v in deps.items()}


def healthcheck_argv(svc: Mapping[str, Any]) -> list[str] | None:
    """The healthcheck ``test`` as an argv, or None when there is none (or it is disabled)."""
    hc = svc.get("healthcheck")
    if not hc or hc.get("disable"):
        return None
    test = hc.get("test")
    if isinstance(test, str):
        return ["sh", "-c", test]
    if not test or test[0] == "NONE":
        return None
    if test[0] == "CMD":
        return [str(t) for t in test[1:]]
    if test[0] == "CMD-SHELL":
        return ["sh", "-c", " ".join(str(t) for t in test[1:])]
    raise ComposeError(f"healthcheck.test must start with CMD, CMD-SHELL or NONE: {test!r}")


def duration_s(text: str | None, default: float) -> float:
    """A Compose duration (``1m30s``, ``500ms``, ``10s``) in seconds."""
    if not text:
        return default
    units = {"us": 1e-6, "ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0}
    parts = re.findall(r"(\d+(?:\.\d+)?)(us|ms|s|m|h)", str(text))
    if not parts or "".join(n + u for n, u in parts) != str(text):
        raise ComposeError(f"not a duration: {text!r}")
    return sum(float(n) * units[u] for n, u in parts)


def image_of(svc: Mapping[str, Any]) -> str:
    return str(svc.get("image", ""))


def is_zenoh(svc: Mapping[str, Any]) -> bool:
    return image_of(svc).split(":")[0] == ZENOH_IMAGE


def is_postgres(svc: Mapping[str, Any]) -> bool:
    name = image_of(svc).split(":")[0]
    return name.removeprefix("docker.io/").removeprefix("library/") == POSTGRES_IMAGE


def is_nginx(svc: Mapping[str, Any]) -> bool:
    name = image_of(svc).split(":")[0]
    return name.removeprefix("docker.io/").removeprefix("library/") == NGINX_IMAGE


def nginx_templates(svc: Mapping[str, Any], compose_dir: Path) -> Path | None:
    """The local directory bind-mounted at the nginx image's template directory."""
    for m in service_volumes(svc):
        if m.kind == "bind" and m.target.rstrip("/") == NGINX_TEMPLATES:
            return (compose_dir / m.source).resolve()
    return None


def postgres_data_dir(svc: Mapping[str, Any]) -> str:
    """Where the postgres image keeps its cluster (``PGDATA``, by default its data dir)."""
    return service_environment(svc).get("PGDATA") or POSTGRES_DATA


def enabled(svc: Mapping[str, Any], profiles: tuple[str, ...] = ()) -> bool:
    wanted = svc.get("profiles") or []
    return not wanted or any(p in profiles for p in wanted)


# --------------------------------------------------------------------------- the Dockerfile


def dockerfile_stages(path: Path = DOCKERFILE) -> dict[str, dict[str, Any]]:
    """Per stage: its FROM (with ARG defaults resolved), USER, ENTRYPOINT, CMD, RUN lines,
    and its COPY and RUN instructions in order (``steps``: ``(word, rest)``)."""
    text = re.sub(r"\\\n", " ", path.read_text())
    args: dict[str, str] = {}
    stages: dict[str, dict[str, Any]] = {}
    current: dict[str, Any] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        word, _, rest = line.partition(" ")
        word = word.upper()
        if word == "ARG" and current is None:
            k, _, v = rest.partition("=")
            args[k.strip()] = v.strip()
        elif word == "FROM":
            m = re.fullmatch(r"(\S+)(?:\s+AS\s+(\S+))?", rest.strip(), re.I)
            if m is None:
                raise ComposeError(f"Dockerfile: cannot read {line!r}")
            image = re.sub(r"\$\{?(\w+)\}?", lambda a: args.get(a[1], ""), m[1])
            name = m[2] or str(len(stages))
            parent = stages.get(image)
            current = {
                "from": image,
                "user": parent["user"] if parent else "root",
                "entrypoint": parent["entrypoint"] if parent else None,
                "cmd": parent["cmd"] if parent else None,
                "run": [],
                "steps": [],
            }
            stages[name] = current
        elif current is not None and word == "USER":
            current["user"] = rest.strip()
        elif current is not None and word in ("ENTRYPOINT", "CMD"):
            value = json.loads(rest) if rest.strip().startswith("[") else ["sh", "-c", rest]
            current[word.lower()] = value
        elif current is not None and word == "RUN":
            current["run"].append(rest)
            current["steps"].append((word, rest))
        elif current is not None and word == "COPY":
            current["steps"].append((word, rest))
    return stages


def image_entrypoint(svc: Mapping[str, Any]) -> tuple[list[str], list[str] | None]:
    """(entrypoint, default command) of a service built from this repository's Dockerfile."""
    build = svc.get("build")
    target = build.get("target") if isinstance(build, dict) else None
    stages = dockerfile_stages()
    stage = stages[target] if target else list(stages.values())[-1]
    return list(stage["entrypoint"] or []), stage["cmd"]


def full_argv(svc: Mapping[str, Any]) -> list[str]:
    """What the container runs: entrypoint + command, the image's where the service has none."""
    entry = argv_of(svc.get("entrypoint"))
    command = argv_of(svc.get("command"))
    if svc.get("build") is not None:
        image_entry, image_cmd = image_entrypoint(svc)
        if entry is None:
            entry = image_entry
            if command is None:
                command = image_cmd
    return [*(entry or []), *(command or [])]


# --------------------------------------------------------------------------- parsers


def zenohd_parser() -> argparse.ArgumentParser:
    """The options of ``zenohd`` 1.x (zenohd/src/main.rs), which the eclipse/zenoh image's
    entrypoint hands its command to."""
    p = argparse.ArgumentParser(prog="zenohd", allow_abbrev=False)  # clap takes no abbreviations
    p.add_argument("-c", "--config")
    p.add_argument("-l", "--listen", action="append", default=[])
    p.add_argument("-e", "--connect", action="append", default=[])
    p.add_argument("-i", "--id")
    p.add_argument("-P", "--plugin", action="append", default=[])
    p.add_argument("--plugin-search-dir", action="append", default=[])
    p.add_argument("--no-timestamp", action="store_true")
    p.add_argument("--no-multicast-scouting", action="store_true")
    p.add_argument("--rest-http-port")
    p.add_argument("--cfg", action="append", default=[])
    p.add_argument("--adminspace-permissions", choices=["r", "w", "rw", "none"])
    return p


def beaconloc_parser() -> argparse.ArgumentParser:
    from beaconloc.cli import build_parser

    return build_parser()


def _module_parser(module: str) -> Callable[[], argparse.ArgumentParser]:
    def make() -> argparse.ArgumentParser:
        if str(ROOT) not in sys.path:
            sys.path.insert(0, str(ROOT))
        parser: argparse.ArgumentParser = importlib.import_module(module).build_parser()
        return parser

    return make


def parse(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``parser.parse_args(argv)``; ValueError with argparse's own message on an error."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            return parser.parse_args(argv)
    except SystemExit as exc:
        lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
        message = lines[-1] if lines else f"exit {exc.code}"
        raise ValueError(message) from None


@dataclass
class Program:
    """What a service runs: ``kind`` is beaconloc, module, pytest, zenohd or postgres."""

    kind: str
    args: list[str]
    namespace: argparse.Namespace | None
    module: str = ""


def program_of(name: str, svc: Mapping[str, Any]) -> Program:
    """Parse what ``svc`` runs with the real parser of its program; ValueError if it does
    not parse (the message names the service) or no parser is known for it."""
    argv = full_argv(svc)
    if is_postgres(svc):
        return Program("postgres", argv, None)  # the image's entrypoint: initdb, then postgres
    if is_nginx(svc):
        return Program("nginx", argv, None)  # the image's entrypoint: templates, then nginx
    if is_zenoh(svc):
        kind, args, make = "zenohd", argv, zenohd_parser
    elif not argv:
        raise ValueError(f"service {name}: runs nothing (no entrypoint and no command)")
    elif argv[0] == "beaconloc":
        kind, args, make = "beaconloc", argv[1:], beaconloc_parser
    elif argv[0] in ("python", "python3") and argv[1:2] == ["-m"] and len(argv) > 2:
        module = argv[2]
        if module == "pytest":
            paths = [a for a in argv[3:] if not a.startswith("-") and "/" in a]
            missing = [a for a in paths if not (ROOT / a).exists()]
            if missing:
                raise ValueError(f"service {name}: pytest paths do not exist: {missing}")
            return Program("pytest", argv[3:], None, module)
        if module == "beaconloc":
            kind, args, make = "beaconloc", argv[3:], beaconloc_parser
        else:
            try:
                parser = _module_parser(module)()
            except (ImportError, AttributeError) as err:
                raise ValueError(f"service {name}: cannot run python -m {module}: {err}") from err
            ns = _parse_or_raise(name, parser, argv[3:], " ".join(argv))
            return Program("module", argv[3:], ns, module)
    else:
        raise ValueError(f"service {name}: no known parser for {argv[0]!r} (argv {argv})")
    ns = _parse_or_raise(name, make(), args, " ".join(argv))
    return Program(kind, args, ns)


def _parse_or_raise(
    name: str, parser: argparse.ArgumentParser, args: list[str], shown: str
) -> argparse.Namespace:
    try:
        return parse(parser, args)
    except ValueError as err:
        raise ValueError(f"service {name}: command `{shown}` does not parse: {err}") from None


# --------------------------------------------------------------------------- zenoh config


def zenoh_config_of(name: str, svc: Mapping[str, Any], compose_dir: Path) -> dict[str, Any]:
    """The router configuration a zenoh service runs with: the file its ``--config`` names,
    found through its bind mount and loaded with the zenoh package (which validates it),
    then its ``--listen`` options. Returns ``mode``, ``listen`` (endpoints), ``multicast``
    and ``path`` (the file on this machine). ValueError when anything does not hold."""
    import zenoh

    ns = _parse_or_raise(name, zenohd_parser(), full_argv(svc), " ".join(full_argv(svc)))
    mode, listen, multicast, host_path = "router", ["tcp/[::]:7447"], True, None
    if ns.config:
        for m in service_volumes(svc):
            if m.kind == "bind" and m.target == ns.config:
                host_path = (compose_dir / m.source).resolve()
        if host_path is None:
            raise ValueError(f"service {name}: --config {ns.config} is not a mounted file")
        if not host_path.is_file():
            raise ValueError(f"service {name}: {host_path} (mounted as {ns.config}) is missing")
        try:
            cfg = zenoh.Config.from_file(str(host_path))
        except Exception as err:  # zenoh.ZError: not JSON5, or not a zenoh config
            raise ValueError(
                f"service {name}: {host_path} is no valid zenoh config: {err}"
            ) from err
        mode = json.loads(cfg.get_json("mode")) or "router"
        raw_listen = json.loads(cfg.get_json("listen/endpoints"))
        listen = raw_listen.get("router", []) if isinstance(raw_listen, dict) else raw_listen
        enabled_ = json.loads(cfg.get_json("scouting/multicast/enabled"))
        multicast = True if enabled_ is None else bool(enabled_)
    if ns.listen:
        listen = list(ns.listen)
    if ns.no_multicast_scouting:
        multicast = False
    return {"mode": mode, "listen": list(listen), "multicast": multicast, "path": host_path}


def endpoint_port(endpoint: str) -> tuple[str, str, int]:
    """(protocol, host, port) of ``tcp/host:port``; ValueError otherwise."""
    m = re.fullmatch(r"(\w+)/(\[[^\]]+\]|[^:/]+):(\d+)(?:[#?].*)?", endpoint.strip())
    if m is None:
        raise ValueError(f"not a zenoh endpoint: {endpoint!r}")
    return m[1], m[2], int(m[3])


def listen_ports(name: str, svc: Mapping[str, Any], compose_dir: Path) -> set[int]:
    """Ports a service listens on inside its container: its ``ports`` targets and
    ``expose``, and for a zenoh router its listen endpoints."""
    ports = {p.target for p in service_ports(svc)}
    ports |= {int(str(e).split("/")[0]) for e in svc.get("expose") or []}
    if is_zenoh(svc):
        ports |= {endpoint_port(e)[2] for e in zenoh_config_of(name, svc, compose_dir)["listen"]}
    return ports


# --------------------------------------------------------------------------- checks

ADDRESS = re.compile(
    r"(?<![\w.\-\]])(?P<host>\[[0-9A-Fa-f:]+\]|[A-Za-z0-9][A-Za-z0-9_.\-]*):(?P<port>\d+)\b"
)


def addresses(text: str) -> list[tuple[str, int]]:
    return [(m["host"], int(m["port"])) for m in ADDRESS.finditer(text)]


def known_variables() -> set[str]:
    from server.settings import Settings

    return (
        {f"BEACONLOC_{f.upper()}" for f in Settings.model_fields}
        | CLIENT_VARIABLES
        | FILE_VARIABLES
    )


def settings_problems(name: str, env: Mapping[str, str | None]) -> list[str]:
    """The server's settings built from ``env`` (pydantic validates every value)."""
    from pydantic import ValidationError

    from server.settings import Settings

    fields = set(Settings.model_fields)
    values = {
        k[len("BEACONLOC_") :].lower(): v
        for k, v in env.items()
        if v is not None and k[len("BEACONLOC_") :].lower() in fields
    }
    try:
        Settings(**values)
    except ValidationError as err:
        return [f"service {name}: invalid setting: {e['loc']} {e['msg']}" for e in err.errors()]
    return []


def schema_problems(doc: Mapping[str, Any]) -> list[str]:
    import jsonschema

    schema = json.loads(SCHEMA_FILE.read_text())
    validator = jsonschema.Draft201909Validator(schema)
    out = []
    for e in sorted(validator.iter_errors(doc), key=lambda e: list(e.absolute_path)):
        where = ".".join(str(p) for p in e.absolute_path) or "(top level)"
        out.append(f"schema: {where}: {e.message}")
    return out


def default_problems(raw: Mapping[str, Any]) -> list[str]:
    """Every variable has a default, and none is named like a setting the containers read
    (it would pull a developer's local value, say a loopback address, into the stack)."""
    out = []
    settings = known_variables() | set(PENDING_SETTINGS) | TEST_VARIABLES
    for ref in references(raw):
        if ref.op not in (":-", "-"):
            out.append(f"{ref.where}: ${{{ref.name}}} has no default (write ${{{ref.name}:-...}})")
        if ref.name in SECRET_VARIABLES:
            if ref.arg:
                out.append(
                    f"{ref.where}: the secret {ref.name} has a default written in the file "
                    f"(write ${{{ref.name}:-}})"
                )
        elif ref.name in settings:
            out.append(
                f"{ref.where}: ${{{ref.name}}} is interpolated from the host, but {ref.name} "
                "is also read by the processes: a local value would leak into the containers"
            )
    return out


def problems(path: Path = COMPOSE_FILE, env: Mapping[str, str] | None = None) -> list[str]:
    """Everything wrong with the compose file at ``path`` (empty when it is fine)."""
    try:
        raw = load_raw(path)
        doc = load(path, env)
    except ComposeError as err:
        return [str(err)]
    compose_dir = Path(path).resolve().parent
    out = schema_problems(doc) + default_problems(raw)
    services: dict[str, dict[str, Any]] = doc["services"]
    volumes = set((doc.get("volumes") or {}).keys())
    known = known_variables()
    listening: dict[str, set[int]] = {}
    for name, svc in services.items():
        try:
            listening[name] = listen_ports(name, svc, compose_dir)
        except ValueError as err:
            out.append(str(err))
            listening[name] = set()
    programs: dict[str, Program] = {}
    for name, svc in services.items():
        try:
            programs[name] = program_of(name, svc)
        except ValueError as err:
            out.append(str(err))
    for name, svc in services.items():
        out += _service_problems(name, svc, services, programs, listening, volumes, known)
        if is_zenoh(svc):
            out += _zenoh_problems(name, svc, compose_dir)
        if is_nginx(svc):
            out += _proxy_problems(name, svc, services, programs, compose_dir)
    if not any(is_nginx(svc) for svc in services.values()):
        out.append(
            "no proxy service (nginx): the server's replicas publish no host port, so the "
            "REST API and the viewer would be unreachable from the host"
        )
    out += _cross_problems(services, programs)
    out += secret_problems(raw)
    return out


def secret_problems(raw: Mapping[str, Any]) -> list[str]:
    """Each secret reaches the services that need it, from the host, not from the file."""
    out = []
    services = raw.get("services") or {}
    for secret, users in SECRET_USERS.items():
        for name, key in users.items():
            env = service_environment(services.get(name) or {})
            value = env.get(key)
            if value is None:
                out.append(
                    f"services.{name}.environment: no {key} (write "
                    f"{key}: ${{{secret}:-}} so that the host's value reaches it)"
                )
            elif value != f"${{{secret}:-}}":
                out.append(
                    f"services.{name}.environment.{key}: {value!r} is not the host's value "
                    f"(write ${{{secret}:-}}; never a secret in the file)"
                )
    return out


def _service_problems(
    name: str,
    svc: dict[str, Any],
    services: dict[str, dict[str, Any]],
    programs: dict[str, Program],
    listening: dict[str, set[int]],
    volumes: set[str],
    known: set[str],
) -> list[str]:
    out = []
    where = f"services.{name}"
    env = service_environment(svc)
    prog = programs.get(name)
    # images: pinned
    image = image_of(svc)
    tag = image.rsplit(":", 1)[1] if ":" in image.rsplit("/", 1)[-1] else ""
    if not image:
        out.append(f"{where}: no image name (a built image needs a pinned name:tag)")
    elif not tag or tag == "latest":
        out.append(f"{where}: image {image!r} is not pinned to a version (no :latest)")
    # environment
    for key, value in env.items():
        if value is None:
            out.append(f"{where}.environment.{key}: no value (it would be taken from the host)")
        if key.startswith("BEACONLOC_"):
            if key in TEST_VARIABLES:
                if prog is None or prog.kind != "pytest":
                    out.append(f"{where}.environment.{key}: only the test runner reads it")
            elif key in PENDING_SETTINGS and key not in known:
                pass  # see PENDING_SETTINGS
            elif key not in known:
                out.append(
                    f"{where}.environment.{key}: no such setting (server/settings.py) or "
                    "client variable; the processes would ignore it"
                )
    if prog is not None and prog.kind == "beaconloc":
        out += settings_problems(name, env)
    # addresses: a service name that listens on that port; never the container's loopback
    texts = [(f"{where}.environment.{k}", v) for k, v in env.items() if v]
    texts += [(f"{where}.command", a) for a in full_argv(svc)]
    for at, text in texts:
        for host, port in addresses(text):
            if host in LOOPBACK:
                out.append(f"{at}: {host}:{port} is the container itself, not another service")
            elif host in services:
                if port not in listening.get(host, set()):
                    out.append(
                        f"{at}: service {host} does not listen on port {port} "
                        f"(it listens on {sorted(listening.get(host, set()))})"
                    )
            elif not re.fullmatch(r"[\d.]+|\[[0-9A-Fa-f:]+\]", host):
                out.append(f"{at}: {host}:{port} names no service of this file")
    # depends_on
    for dep, cond in depends_on(svc).items():
        if dep not in services:
            out.append(f"{where}.depends_on: no service {dep}")
        elif cond == "service_healthy" and healthcheck_argv(services[dep]) is None:
            out.append(f"{where}.depends_on.{dep}: service_healthy, but {dep} has no healthcheck")
    # what each beaconloc command needs
    if prog is not None and prog.kind == "beaconloc" and prog.namespace is not None:
        command = prog.namespace.command
        if command in BUS_COMMANDS:
            connect = getattr(prog.namespace, "connect", None) or []
            if not connect and env.get("BEACONLOC_ZENOH_CONNECT"):
                connect = [env["BEACONLOC_ZENOH_CONNECT"] or ""]
            if not connect:
                out.append(
                    f"{where}: `{command}` has neither --connect nor BEACONLOC_ZENOH_CONNECT: "
                    "it would look for the router at tcp/127.0.0.1:7447, its own container"
                )
            for value in connect:
                for ep in str(value).split(","):
                    try:
                        _, host, port = endpoint_port(ep)
                    except ValueError as err:
                        out.append(f"{where}: {err}")
                        continue
                    if host not in services or not is_zenoh(services[host]):
                        out.append(f"{where}: the router endpoint {ep} is not the zenoh service")
        if command == "server":
            out += _server_problems(name, svc, env, volumes)
            out += _database_problems(name, svc, env, services, volumes)
    if is_postgres(svc):
        out += _postgres_problems(name, svc, volumes)
    return out


def postgres_url_parts(url: str) -> dict[str, str] | None:
    """user, host, port and dbname of a ``postgresql://`` URL (None if it is not one)."""
    m = re.fullmatch(
        r"postgres(?:ql)?://(?:(?P<user>[^:@/]+)(?::[^@/]*)?@)?(?P<host>[^:/?]+)?"
        r"(?::(?P<port>\d+))?(?:/(?P<dbname>[^?]*))?(?:\?.*)?",
        url,
    )
    if m is None:
        return None
    return {k: v or "" for k, v in m.groupdict().items()}


def _database_problems(
    name: str,
    svc: dict[str, Any],
    env: Mapping[str, str | None],
    services: dict[str, dict[str, Any]],
    volumes: set[str],
) -> list[str]:
    """The server's BEACONLOC_DB_URL names a postgres service of this file, as its user and
    database, and the server waits for it to be healthy."""
    url = env.get("BEACONLOC_DB_URL")
    if not url:
        return []
    where = f"services.{name}.environment.BEACONLOC_DB_URL"
    parts = postgres_url_parts(url)
    if parts is None:
        return [f"{where}: {url.split('://')[0]}:// is not a postgresql:// URL"]
    if ":" in url.split("://", 1)[1].split("@", 1)[0] and "@" in url:
        return [f"{where}: a password in the URL (give it as PGPASSWORD from a secret)"]
    db = services.get(parts["host"])
    if db is None or not is_postgres(db):
        return []  # an external database (the address check reports unknown service names)
    out = []
    db_env = service_environment(db)
    user = db_env.get("POSTGRES_USER") or "postgres"
    dbname = db_env.get("POSTGRES_DB") or user
    if (parts["user"] or "") != user:
        out.append(
            f"{where}: user {parts['user']!r} is not {parts['host']}'s POSTGRES_USER {user!r}"
        )
    if parts["dbname"] != dbname:
        out.append(
            f"{where}: database {parts['dbname']!r} is not {parts['host']}'s POSTGRES_DB {dbname!r}"
        )
    if depends_on(svc).get(parts["host"]) != "service_healthy":
        out.append(
            f"services.{name}.depends_on: the server should wait for {parts['host']} to be "
            "healthy (service_healthy): it refuses to start without its database"
        )
    return out


def _postgres_problems(name: str, svc: dict[str, Any], volumes: set[str]) -> list[str]:
    """The postgres service keeps its cluster on a named volume, is healthchecked over TCP,
    and does not trust connections from a published port."""
    out = []
    where = f"services.{name}"
    env = service_environment(svc)
    data = postgres_data_dir(svc)
    mounts = [m for m in service_volumes(svc) if m.kind == "volume" and m.source in volumes]
    if not any(data == m.target.rstrip("/") or data.startswith(m.target.rstrip("/") + "/")
               for m in mounts):  # fmt: skip
        out.append(
            f"{where}: PGDATA {data} is not on a named volume (mounted: "
            f"{[m.target for m in mounts]}): the database would be lost with the container"
        )
    test = healthcheck_argv(svc)
    if test is None:
        out.append(f"{where}: no healthcheck (the server must wait until it accepts connections)")
    elif test[0] != "pg_isready" or "-h" not in test:
        out.append(
            f"{where}.healthcheck: not `pg_isready -h 127.0.0.1` (over TCP: the image's "
            "initialization runs a server on its socket only, which would pass too early)"
        )
    auth = env.get("POSTGRES_HOST_AUTH_METHOD") or "scram-sha-256"
    if auth == "trust" and service_ports(svc):
        out.append(f"{where}.ports: a database that trusts every connection is published")
    if auth != "trust" and not (env.get("POSTGRES_PASSWORD") or env.get("POSTGRES_PASSWORD_FILE")):
        out.append(
            f"{where}.environment: POSTGRES_HOST_AUTH_METHOD {auth} without POSTGRES_PASSWORD: "
            "the image refuses to initialize the database"
        )
    return out


def _server_problems(
    name: str, svc: dict[str, Any], env: Mapping[str, str | None], volumes: set[str]
) -> list[str]:
    out = []
    where = f"services.{name}"
    host = env.get("BEACONLOC_HTTP_HOST") or "127.0.0.1"
    if host in LOOPBACK:
        out.append(
            f"{where}.environment: BEACONLOC_HTTP_HOST is {host}: the REST API would be "
            "unreachable from the other containers and the published port (use 0.0.0.0)"
        )
    port = int(env.get("BEACONLOC_HTTP_PORT") or 8080)
    exposed = {p.target for p in service_ports(svc)}
    exposed |= {int(str(e).split("/")[0]) for e in svc.get("expose") or []}
    if port not in exposed:
        out.append(f"{where}.expose: the REST port {port} (BEACONLOC_HTTP_PORT) is not exposed")
    viewer = env.get("BEACONLOC_VIEWER_PORT")
    if viewer and int(viewer) not in exposed:
        out.append(
            f"{where}.expose: the viewer port {viewer} (BEACONLOC_VIEWER_PORT) is not exposed"
        )
    for p in service_ports(svc):
        if p.published:
            out.append(
                f"{where}.ports: host port {p.published} is published: only one replica could "
                "bind it, so `docker compose up --scale server=N` fails (publish the REST "
                "and viewer ports through the proxy, expose them here)"
            )
    if svc.get("container_name"):
        out.append(f"{where}.container_name: a fixed name allows one replica only (no --scale)")
    db = env.get("BEACONLOC_DB_PATH")
    mounts = [m for m in service_volumes(svc) if m.kind == "volume" and m.source in volumes]
    if env.get("BEACONLOC_DB_URL"):
        pass  # PostgreSQL (it takes precedence): see _database_problems
    elif not db:
        out.append(
            f"{where}.environment: neither BEACONLOC_DB_URL nor BEACONLOC_DB_PATH is set: the "
            "database would be data/beaconloc.db inside the container, lost with it"
        )
    elif not any(db.startswith(m.target.rstrip("/") + "/") for m in mounts):
        out.append(
            f"{where}.environment.BEACONLOC_DB_PATH: {db} is not on a named volume "
            f"(mounted: {[m.target for m in mounts]}): it would be lost with the container"
        )
    test = healthcheck_argv(svc)
    if test is None:
        out.append(f"{where}: no healthcheck")
    elif not any("/readyz" in t for t in test):
        out.append(f"{where}.healthcheck: it does not ask /readyz (store and bus ready)")
    return out


TEMPLATE_VARIABLE = re.compile(r"\$\{([A-Z_][A-Z0-9_]*)\}")
"""A variable the nginx image substitutes (nginx's own variables are lower case)."""
NGINX_LISTEN = re.compile(r"^\s*listen\s+\$\{([A-Z_][A-Z0-9_]*)\}", re.M)


def _servers(
    services: Mapping[str, dict[str, Any]], programs: Mapping[str, Program]
) -> dict[str, dict[str, str | None]]:
    """The services that run ``beaconloc server``, with their environments."""
    return {
        n: service_environment(services[n])
        for n, p in programs.items()
        if p.kind == "beaconloc" and p.namespace is not None and p.namespace.command == "server"
    }


def _proxy_problems(
    name: str,
    svc: dict[str, Any],
    services: dict[str, dict[str, Any]],
    programs: dict[str, Program],
    compose_dir: Path,
) -> list[str]:
    """The nginx proxy renders its templates from its own environment, listens on ports it
    publishes, and passes to the REST (and viewer) port of the server service."""
    out: list[str] = []
    where = f"services.{name}"
    env = service_environment(svc)
    templates = nginx_templates(svc, compose_dir)
    if templates is None:
        return [f"{where}.volumes: no bind mount at {NGINX_TEMPLATES} (the proxy's templates)"]
    found = sorted(templates.glob("*.template")) if templates.is_dir() else []
    if not found:
        return [f"{where}.volumes: {templates} holds no *.template for nginx to render"]
    pattern = env.get("NGINX_ENVSUBST_FILTER") or ""
    given = {k for k, v in env.items() if v is not None}
    if env.get("NGINX_ENTRYPOINT_LOCAL_RESOLVERS"):
        given.add("NGINX_LOCAL_RESOLVERS")  # set by the image's entrypoint
    published = {p.target for p in service_ports(svc) if p.published}
    for path in found:
        text = path.read_text()
        for var in sorted(set(TEMPLATE_VARIABLE.findall(text))):
            if var not in given:
                out.append(f"{where}.environment: {path.name} uses ${{{var}}}, which is not set")
            elif pattern and not re.search(pattern, var):
                out.append(
                    f"{where}.environment.NGINX_ENVSUBST_FILTER: ${{{var}}} of {path.name} "
                    "would not be substituted"
                )
        for var in NGINX_LISTEN.findall(text):
            value = env.get(var) or ""
            if not value.isdigit() or int(value) not in published:
                out.append(
                    f"{where}.ports: {path.name} listens on ${{{var}}} ({value or 'unset'}), "
                    "which is not published"
                )
    servers = _servers(services, programs)
    limit = env.get("REST_BODY_LIMIT")
    if limit is not None:
        from server.settings import Settings

        for n, e in servers.items():
            field = Settings.model_fields["max_body_bytes"]
            want = int(e.get("BEACONLOC_MAX_BODY_BYTES") or field.default)
            if limit != str(want):
                out.append(
                    f"{where}.environment.REST_BODY_LIMIT: {limit} bytes, but the server's "
                    f"max_body_bytes is {want} ({n}): set them equal, so that a body is "
                    "refused, with the same message, by whichever comes first"
                )
    rest_ports = {(n, int(e.get("BEACONLOC_HTTP_PORT") or 8080)) for n, e in servers.items()}
    upstreams = {a for v in env.values() if v for a in addresses(v)}
    if not upstreams & rest_ports:
        out.append(
            f"{where}.environment: no upstream is a server's REST port "
            f"(want one of {sorted(f'{h}:{p}' for h, p in rest_ports)})"
        )
    return out


def _zenoh_problems(name: str, svc: dict[str, Any], compose_dir: Path) -> list[str]:
    out = []
    where = f"services.{name}"
    try:
        cfg = zenoh_config_of(name, svc, compose_dir)
    except ValueError as err:
        return [str(err)]
    if cfg["mode"] != "router":
        out.append(f"{where}: the zenoh config's mode is {cfg['mode']!r}, not 'router'")
    if cfg["multicast"]:
        out.append(f"{where}: multicast scouting is on (containers find the router by name)")
    for ep in cfg["listen"]:
        proto, host, _ = endpoint_port(ep)
        if proto != "tcp":
            out.append(f"{where}: listen endpoint {ep} is not TCP")
        if host in LOOPBACK:
            out.append(f"{where}: listen endpoint {ep} is the container's loopback")
    from importlib.metadata import version

    installed = version("eclipse-zenoh")
    tag = image_of(svc).rsplit(":", 1)[-1]
    if tag != installed:
        out.append(
            f"{where}: image {image_of(svc)} is not the release of the installed "
            f"eclipse-zenoh package ({installed}); the protocol must match"
        )
    return out


def _cross_problems(services: dict[str, dict[str, Any]], programs: dict[str, Program]) -> list[str]:
    """The setup registers the map the server binds robots to, on that server."""
    out = []
    servers = [
        n
        for n, p in programs.items()
        if p.kind == "beaconloc" and p.namespace is not None and p.namespace.command == "server"
    ]
    setups = [n for n, p in programs.items() if p.module == "deploy.register_world"]
    if not servers:
        return ["no service runs `beaconloc server`"]
    if not setups:
        out.append("no service registers the world (python -m deploy.register_world)")
    for s in setups:
        ns = programs[s].namespace
        assert ns is not None
        for srv in servers:
            env = service_environment(services[srv])
            default_map = env.get("BEACONLOC_DEFAULT_MAP")
            if default_map != ns.map_id:
                out.append(
                    f"services.{s}: registers map {ns.map_id!r} but {srv}'s "
                    f"BEACONLOC_DEFAULT_MAP is {default_map!r}"
                )
        for host, port in addresses(ns.api):
            if host in services and host not in servers:
                out.append(f"services.{s}: --api {ns.api} is not the server")
            elif host in servers:
                srv_port = int(
                    service_environment(services[host]).get("BEACONLOC_HTTP_PORT") or 8080
                )
                if port != srv_port:
                    out.append(
                        f"services.{s}: --api port {port} is not {host}'s REST port {srv_port}"
                    )
        if (
            "server" in depends_on(services[s])
            and depends_on(services[s])["server"] != "service_healthy"
        ):
            out.append(f"services.{s}: should wait for the server to be healthy")
    return out


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
