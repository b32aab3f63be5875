"""Run docker-compose.yml as local processes, where no Docker engine is at hand.

Kept beside tests/integration/test_compose_engine.py, which runs the file on a real engine
(built images, ``--scale``, container kills and restarts, ``down -v``) in CI: this replay is
the fast path (about a minute, no images) that the compose suite, the broken-file launches
and the database password's run use, and it fails, as the engine would, on a broken command,
address, path or healthcheck.

:class:`LocalCompose` reads the compose file (interpolated with the defaults, or the
variables it is given) and starts, for every enabled service in ``depends_on`` order, the
service's *own* command and environment as a process on this machine:

* **What runs.** A service built from this repository runs the Dockerfile's ENTRYPOINT
  (``beaconloc``, here ``python -m beaconloc``) with the service's ``command``; an
  ``entrypoint`` of ``python ...`` runs with this interpreter. The ``eclipse/zenoh`` image
  cannot run here: its ``--config`` file is found through the service's bind mount and
  loaded with the zenoh package (which rejects a bad file), and its listen endpoints are
  served by ``beaconloc router --listen tcp/127.0.0.1:<port>`` instead. The official
  ``postgres`` image runs as its stand-in :mod:`.local_postgres` (Debian's PostgreSQL
  binaries, initialized from the service's own ``POSTGRES_*`` and ``PGDATA``), and its
  ``pg_isready`` healthcheck with Debian's ``pg_isready`` on the mapped port.
* **Addresses.** Each port a service listens on in its container (``ports`` targets,
  ``expose``, a router's listen endpoints) gets a free port on 127.0.0.1. ``<service>:<port>``
  anywhere in an environment value or a command argument becomes ``127.0.0.1:<local port>``
  (``tcp/zenoh:7447``, ``http://server:8080/api/v1``); a bind address ``0.0.0.0`` becomes
  127.0.0.1; a ``*_PORT`` variable holding one of the service's own container ports becomes
  its local port. A ``host:port`` naming no service, or the container's loopback, is an error.
* **Paths.** A volume's target (``/data``) maps to ``<workdir>/volumes/<volume>``, a bind
  mount's to its source in the repository; an absolute path on no mount is an error (it
  would be lost with the container). The container's working directory is
  ``<workdir>/cwd``, with the repository on ``PYTHONPATH`` (the image has it in /app).
  As root, a ``postgres`` service's volumes are temporary directories of the ``postgres``
  user instead (PostgreSQL refuses to run as root, and that user cannot enter the root's
  pytest directories), made when the service starts; :meth:`LocalCompose.close` removes them.
* **Environment.** This shell's ``BEACONLOC_*`` variables are dropped: a process sees only
  what the compose file gives it.
* **Signals.** A service's ``stop_signal`` stops it (SIGTERM without one), then SIGKILL
  after the grace period, as ``docker compose stop`` does.
* **Health.** ``depends_on`` conditions are honoured: ``service_healthy`` runs the service's
  own healthcheck command (mapped like the rest) until it passes,
  ``service_completed_successfully`` waits for exit 0. A service without a healthcheck is
  up once its local ports accept connections.

Every failure raises :class:`LaunchError` naming the service, with the tail of its log
(``<workdir>/logs/<service>.log``). :meth:`LocalCompose.close` stops every process
(SIGTERM, then SIGKILL after the grace period, as ``docker compose down``).
"""

from __future__ import annotations

import hashlib
import os
import pwd
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from beaconloc.stack import free_port
from tests.pgserver import bin_dir as pg_bin_dir
from tests.support import CLUSTER_KEY

from . import composefile as cf
from .local_nginx import nginx_binary

BIND_ANY = ("0.0.0.0", "::", "[::]")


class LaunchError(RuntimeError):
    """A service of the compose file could not be started locally, or did not come up."""


@dataclass
class Plan:
    """How one service runs here."""

    name: str
    argv: list[str]
    env: dict[str, str]
    health: list[str] | None
    health_timeout_s: float
    probe_timeout_s: float
    tcp_ports: list[int]
    depends_on: dict[str, str]
    enabled: bool
    stop_signal: int = signal.SIGTERM
    missing: str = ""
    """Why this machine cannot run the service (then it is not started, unless required)."""


@dataclass
class LocalCompose:
    workdir: Path
    compose_file: Path = cf.COMPOSE_FILE
    variables: Mapping[str, str] = field(default_factory=dict)
    profiles: tuple[str, ...] = ()
    health_timeout_s: float | None = None
    """Overrides the healthcheck's own budget (start_period + interval x retries)."""
    grace_s: float = 10.0

    def __post_init__(self) -> None:
        # the operator's .env holds the cluster key (deploy/README.md); the tests' stacks
        # get the tests' one unless a test passes its own
        self.variables = {"BEACONLOC_CLUSTER_KEY": CLUSTER_KEY, **self.variables}
        self.workdir = Path(self.workdir)
        self.compose_dir = Path(self.compose_file).resolve().parent
        try:
            self.doc = cf.load(Path(self.compose_file), self.variables)
        except cf.ComposeError as err:
            raise LaunchError(f"{self.compose_file}: {err}") from err
        self.services: dict[str, dict[str, Any]] = self.doc["services"]
        self.ports: dict[tuple[str, int], int] = {}
        self._own_dirs: dict[tuple[str, str], Path] = {}  # a postgres service's volumes, as root
        for name, svc in self.services.items():
            try:
                container_ports = cf.listen_ports(name, svc, self.compose_dir)
            except ValueError as err:
                raise LaunchError(str(err)) from err
            for port in sorted(container_ports):
                self.ports[(name, port)] = free_port()
        self.plans = {name: self._plan(name, svc) for name, svc in self.services.items()}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.started: list[str] = []
        self._healthy: set[str] = set()

    # ------------------------------------------------------------------ mapping

    def local_port(self, service: str, container_port: int) -> int:
        return self.ports[(service, container_port)]

    def _mounts(self, name: str, svc: Mapping[str, Any]) -> list[tuple[str, Path]]:
        out = []
        for m in cf.service_volumes(svc):
            if m.kind == "bind":
                local = (self.compose_dir / m.source).resolve()
            elif cf.is_postgres(svc) and os.geteuid() == 0:
                local = self._postgres_dir(name, m.source)
            else:
                local = self.workdir / "volumes" / (m.source or f"{name}-anonymous")
                local.mkdir(parents=True, exist_ok=True)
            out.append((m.target.rstrip("/") or "/", local))
        return sorted(out, key=lambda t: -len(t[0]))

    def _postgres_dir(self, name: str, volume: str) -> Path:
        """The directory of the postgres user that stands in for ``volume`` (as root): named
        after the workdir, made when the service starts, removed by :meth:`close`."""
        key = (name, volume)
        if key not in self._own_dirs:
            tag = hashlib.sha1(str(self.workdir.resolve()).encode()).hexdigest()[:12]
            self._own_dirs[key] = Path(tempfile.gettempdir()) / f"beaconloc-compose-{tag}-{volume}"
        return self._own_dirs[key]

    def _make_own_dirs(self, name: str) -> None:
        for (service, _), path in self._own_dirs.items():
            if service == name and not path.exists():
                path.mkdir(mode=0o700)
                pg = pwd.getpwnam("postgres")
                os.chown(path, pg.pw_uid, pg.pw_gid)

    def map_value(self, name: str, value: str, key: str = "") -> str:
        """``value`` of service ``name`` (an environment value or an argument) as it must
        read here; LaunchError for an address or a path that cannot work."""
        svc = self.services[name]
        at = f"service {name}: {key + '=' if key else ''}{value}"
        out = value
        if out.startswith("/"):
            for target, local in self._mounts(name, svc):
                if out == target or out.startswith(target + "/"):
                    out = str(local) + out[len(target) :]
                    break
            else:
                raise LaunchError(f"{at}: {value} is on no volume or bind mount of {name}")
        if out in BIND_ANY:
            return "127.0.0.1"

        def repl(m: re.Match[str]) -> str:
            host, port = m["host"], int(m["port"])
            if host in self.services:
                local = self.ports.get((host, port))
                if local is None:
                    raise LaunchError(f"{at}: service {host} does not listen on port {port}")
                return f"127.0.0.1:{local}"
            if host in cf.LOOPBACK:
                raise LaunchError(f"{at}: {host} is the container itself, not another service")
            if host in BIND_ANY:
                return m.group(0)
            if not re.fullmatch(r"[\d.]+|\[[0-9A-Fa-f:]+\]", host):
                raise LaunchError(f"{at}: {host!r} is no service of {self.compose_file}")
            return m.group(0)

        out = cf.ADDRESS.sub(repl, out)
        if key.endswith("_PORT") and out.isdigit() and (name, int(out)) in self.ports:
            out = str(self.ports[(name, int(out))])
        return out

    def _program(self, name: str, argv: list[str]) -> list[str]:
        if not argv:
            raise LaunchError(f"service {name}: runs nothing (no entrypoint and no command)")
        if argv[0] == "beaconloc":
            return [sys.executable, "-m", "beaconloc", *argv[1:]]
        if argv[0] in ("python", "python3"):
            return [sys.executable, *argv[1:]]
        if argv[0] == "sh":
            return argv
        if argv[0] == "pg_isready":  # the postgres image's client, on the mapped port
            bins = pg_bin_dir()
            if bins is None or not (bins / "pg_isready").exists():
                raise LaunchError(f"service {name}: no pg_isready (apt-get install postgresql)")
            args = list(argv[1:])
            if "-p" in args[:-1]:
                i = args.index("-p") + 1
                local = self.ports.get((name, int(args[i])))
                if local is None:
                    raise LaunchError(f"service {name}: pg_isready -p {args[i]}: not its port")
                args[i] = str(local)
            return [str(bins / "pg_isready"), *args]
        raise LaunchError(f"service {name}: cannot run {argv[0]!r} on this machine")

    def _plan(self, name: str, svc: dict[str, Any]) -> Plan:
        missing = ""
        env: dict[str, str] = {}
        for key, value in cf.service_environment(svc).items():
            if value is None:
                raise LaunchError(f"service {name}: environment {key} has no value")
            env[key] = self.map_value(name, value, key)
        hc = svc.get("healthcheck") or {}
        try:
            health = cf.healthcheck_argv(svc)
            budget = cf.duration_s(hc.get("start_period"), 0.0) + cf.duration_s(
                hc.get("interval"), 30.0
            ) * int(hc.get("retries", 3))
            probe = cf.duration_s(hc.get("timeout"), 30.0)
        except cf.ComposeError as err:
            raise LaunchError(f"service {name}: {err}") from err
        if cf.is_zenoh(svc):
            try:
                cfg = cf.zenoh_config_of(name, svc, self.compose_dir)
            except ValueError as err:
                raise LaunchError(str(err)) from err
            if cfg["mode"] != "router":
                raise LaunchError(f"service {name}: zenoh mode {cfg['mode']!r} is not 'router'")
            listen = []
            for ep in cfg["listen"]:
                proto, _, port = cf.endpoint_port(ep)
                if proto != "tcp":
                    raise LaunchError(f"service {name}: cannot serve {ep} locally (TCP only)")
                listen += ["--listen", f"tcp/127.0.0.1:{self.ports[(name, port)]}"]
            argv = [sys.executable, "-m", "beaconloc", "router", *listen]
        elif cf.is_postgres(svc):
            env.setdefault("PGDATA", self.map_value(name, cf.POSTGRES_DATA, "PGDATA"))
            port = self.ports.get((name, 5432))
            if port is None:
                raise LaunchError(f"service {name}: postgres listens on 5432: expose it")
            module = "tests.integration.compose.local_postgres"
            argv = [sys.executable, "-m", module, "--port", str(port)]
        elif cf.is_nginx(svc):
            templates = cf.nginx_templates(svc, self.compose_dir)
            if templates is None:
                raise LaunchError(f"service {name}: no templates at {cf.NGINX_TEMPLATES}")
            module = "tests.integration.compose.local_nginx"
            argv = [sys.executable, "-m", module, "--templates", str(templates)]
            argv += ["--workdir", str(self.workdir / f"nginx-{name}")]
            if nginx_binary() is None:
                missing = "no nginx on this machine (apt-get install nginx-light)"
        else:
            argv = self._program(name, [self.map_value(name, a) for a in cf.full_argv(svc)])
        mapped_health = None
        if health is not None:
            mapped_health = self._program(name, [self.map_value(name, a) for a in health])
        return Plan(
            name=name,
            argv=argv,
            env=env,
            health=mapped_health,
            health_timeout_s=min(max(budget, 10.0), 120.0),
            probe_timeout_s=probe,
            tcp_ports=[p for (s, _), p in self.ports.items() if s == name],
            depends_on=cf.depends_on(svc),
            enabled=cf.enabled(svc, self.profiles),
            stop_signal=self._stop_signal(name, svc),
            missing=missing,
        )

    @staticmethod
    def _stop_signal(name: str, svc: Mapping[str, Any]) -> int:
        text = str(svc.get("stop_signal") or "SIGTERM").upper()
        try:
            return int(signal.Signals[text if text.startswith("SIG") else f"SIG{text}"])
        except KeyError:
            raise LaunchError(f"service {name}: unknown stop_signal {text!r}") from None

    def environment(self, name: str) -> dict[str, str]:
        """The full environment of service ``name``'s process."""
        base = {k: v for k, v in os.environ.items() if not k.startswith("BEACONLOC_")}
        path = os.pathsep.join(p for p in (str(cf.ROOT), base.get("PYTHONPATH", "")) if p)
        return {**base, "PYTHONPATH": path, "PYTHONUNBUFFERED": "1", **self.plans[name].env}

    # ------------------------------------------------------------------ processes

    def order(self, *services: str) -> list[str]:
        """The enabled services (or ``services`` and what they depend on), every one after
        what it depends on."""
        done: list[str] = []
        visiting: set[str] = set()

        def visit(name: str, chain: tuple[str, ...]) -> None:
            if name in done:
                return
            if name in visiting:
                raise LaunchError(f"depends_on cycle: {' -> '.join((*chain, name))}")
            if name not in self.plans:
                raise LaunchError(f"service {chain[-1]} depends on unknown service {name}")
            visiting.add(name)
            for dep in self.plans[name].depends_on:
                visit(dep, (*chain, name))
            visiting.discard(name)
            done.append(name)

        for name in services or [n for n, plan in self.plans.items() if self._wanted(plan)]:
            visit(name, ())
        return done

    def _wanted(self, plan: Plan) -> bool:
        """Enabled, and runnable here (a service this machine lacks the program of is left
        out, with a warning, unless ``BEACONLOC_TEST_<SERVICE>_REQUIRED`` is set)."""
        if not plan.enabled:
            return False
        if plan.missing:
            flag = f"BEACONLOC_TEST_{plan.name.upper()}_REQUIRED"
            if os.environ.get(flag):
                raise LaunchError(f"service {plan.name}: {plan.missing} ({flag} is set)")
            warnings.warn(f"service {plan.name} not started: {plan.missing}", stacklevel=3)
            return False
        return True

    def up(self, *services: str, wait: bool = True) -> LocalCompose:
        """Start every enabled service (or ``services`` and what they depend on) in order,
        honouring depends_on, then (unless not ``wait``) wait until each long-running one
        is up (like ``docker compose up --wait``). Stops all on failure."""
        try:
            for name in self.order(*services):
                for dep, condition in self.plans[name].depends_on.items():
                    self._satisfy(dep, condition, name)
                self.start(name)
            for name in self.started if wait else ():
                if self.procs[name].poll() is None:
                    self.wait_up(name)
        except BaseException:
            self.close()
            raise
        return self

    def _satisfy(self, dep: str, condition: str, waiter: str) -> None:
        if condition == "service_started":
            return
        if condition == "service_healthy":
            self.wait_up(dep)
        elif condition == "service_completed_successfully":
            p = self.procs[dep]
            try:
                rc = p.wait(timeout=120)
            except subprocess.TimeoutExpired:
                raise LaunchError(
                    f"service {dep} did not complete within 120 s ({waiter} waits for it)"
                    f"\n{self.log(dep)}"
                ) from None
            if rc != 0:
                raise LaunchError(
                    f"service {dep} ({self.shown(dep)}) exited with {rc}; {waiter} needs it to "
                    f"complete successfully:\n{self.log(dep)}"
                )
        else:
            raise LaunchError(f"service {waiter}: unknown depends_on condition {condition!r}")

    def start(self, name: str) -> subprocess.Popen[bytes]:
        plan = self.plans[name]
        self._make_own_dirs(name)
        cwd = self.workdir / "cwd"
        logs = self.workdir / "logs"
        cwd.mkdir(parents=True, exist_ok=True)
        logs.mkdir(parents=True, exist_ok=True)
        with open(logs / f"{name}.log", "ab") as log:
            log.write(f"--- {time.strftime('%H:%M:%S')} {' '.join(plan.argv)}\n".encode())
            log.flush()
            p = subprocess.Popen(
                plan.argv,
                env=self.environment(name),
                cwd=cwd,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )
        self.procs[name] = p
        self._healthy.discard(name)
        if name not in self.started:
            self.started.append(name)
        return p

    def shown(self, name: str) -> str:
        """The command of service ``name`` as the compose file says it (``beaconloc ...``)."""
        argv = self.plans[name].argv
        if argv[:3] == [sys.executable, "-m", "beaconloc"]:
            return " ".join(["beaconloc", *argv[3:]])
        if argv[:1] == [sys.executable]:
            return " ".join(["python", *argv[1:]])
        return " ".join(argv)

    def wait_up(self, name: str, timeout: float | None = None) -> None:
        """Until service ``name`` passes its healthcheck (or, without one, its local ports
        accept connections); LaunchError if it exits first or the time runs out."""
        if name in self._healthy:
            return
        plan = self.plans[name]
        p = self.procs.get(name)
        if p is None:
            raise LaunchError(f"service {name} was never started")
        budget = timeout or self.health_timeout_s or plan.health_timeout_s
        end = time.monotonic() + budget
        last = "not tried"
        while True:
            rc = p.poll()
            if rc is not None:
                raise LaunchError(
                    f"service {name} ({self.shown(name)}) exited with {rc} before it was "
                    f"up:\n{self.log(name)}"
                )
            ok, last = self._probe(name)
            if ok:
                self._healthy.add(name)
                return
            if time.monotonic() >= end:
                what = "healthy (its healthcheck)" if plan.health else "accepting connections"
                raise LaunchError(
                    f"service {name} was not {what} within {budget:.0f} s; last check: {last}"
                    f"\n{self.log(name)}"
                )
            time.sleep(0.25)

    def probe(self, name: str) -> tuple[bool, str]:
        """Service ``name``'s healthcheck (or port check) once: (passed, its last line)."""
        return self._probe(name)

    def _probe(self, name: str) -> tuple[bool, str]:
        plan = self.plans[name]
        if plan.health is not None:
            try:
                r = subprocess.run(
                    plan.health,
                    env=self.environment(name),
                    cwd=self.workdir / "cwd",
                    capture_output=True,
                    timeout=plan.probe_timeout_s,
                )
            except subprocess.TimeoutExpired:
                return False, f"timed out after {plan.probe_timeout_s:g} s"
            text = (r.stdout + r.stderr).decode(errors="replace").strip().splitlines()
            return r.returncode == 0, (text[-1] if text else f"exit {r.returncode}")
        for port in plan.tcp_ports:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1.0):
                    pass
            except OSError as err:
                return False, f"127.0.0.1:{port}: {err}"
        return True, "ok"

    def stop(self, name: str) -> int | None:
        """Stop service ``name``: its ``stop_signal``, then SIGKILL after the grace period."""
        p = self.procs.get(name)
        if p is None:
            return None
        self._healthy.discard(name)
        if p.poll() is None:
            p.send_signal(self.plans[name].stop_signal)
            try:
                p.wait(timeout=self.grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        return p.returncode

    def running(self, name: str) -> bool:
        p = self.procs.get(name)
        return p is not None and p.poll() is None

    def returncode(self, name: str) -> int | None:
        p = self.procs.get(name)
        return None if p is None else p.poll()

    def log(self, name: str, chars: int = 4000) -> str:
        path = self.workdir / "logs" / f"{name}.log"
        text = path.read_text(errors="replace") if path.exists() else "(no log)"
        return f"--- log of {name} (last {chars} chars) ---\n{text[-chars:]}"

    def close(self) -> None:
        """Stop every process, the last started first; remove the postgres user's
        directories that stood in for volumes (as root)."""
        for name in reversed(self.started):
            try:
                self.stop(name)
            except Exception:  # keep stopping the others
                p = self.procs.get(name)
                if p is not None and p.poll() is None:
                    p.kill()
        for path in self._own_dirs.values():
            shutil.rmtree(path, ignore_errors=True)

    def __enter__(self) -> LocalCompose:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
