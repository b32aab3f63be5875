"""The ``nginx`` image's service, run here: what the image's entrypoint does, with Debian's
``nginx`` binary (``apt-get install nginx-light``).

``python -m tests.integration.compose.local_nginx --templates DIR --workdir DIR`` does what
the official image does at start with the service's own environment: it renders every
``DIR/*.template`` into ``conf.d/`` (``envsubst`` of the environment's variables, only those
matching ``NGINX_ENVSUBST_FILTER`` when it is set, both ``$NAME`` and ``${NAME}``, nginx's
own ``$variables`` left alone), sets ``NGINX_LOCAL_RESOLVERS`` from ``/etc/resolv.conf`` as
``NGINX_ENTRYPOINT_LOCAL_RESOLVERS`` asks, checks the result with ``nginx -t`` and becomes
``nginx`` in the foreground (the launcher's SIGTERM is nginx's fast shutdown). The main
``nginx.conf`` is the image's in substance (one ``http`` block including ``conf.d/*.conf``),
with its paths under the work directory; as root the workers stay root, as the postgres
stand-in's data, the root's pytest directories are not for the ``nobody`` user.

Kept for the compose suite without an engine, the only place where the proxy's pass-through
of the server's errors, its 413 and the websocket's origin check are checked. It runs one
replica on 127.0.0.1, so nginx following replicas through Docker's DNS is
test_compose_engine.py's (``--scale server=3`` behind the stand-in image
deploy/images/nginx). Unlike that image (and the official one), it names 127.0.0.1 as the
resolver when ``resolv.conf`` has none, where they would render an empty ``resolver``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path

NGINX = "nginx"


def nginx_binary() -> str | None:
    """Debian's nginx (None when it is not installed)."""
    return shutil.which(NGINX) or next(
        (p for p in ("/usr/sbin/nginx",) if os.access(p, os.X_OK)), None
    )


def local_resolvers(resolv_conf: Path = Path("/etc/resolv.conf")) -> str:
    """The image's ``NGINX_LOCAL_RESOLVERS``: the nameservers of ``resolv.conf`` (IPv6 ones
    bracketed), or 127.0.0.1 when it names none."""
    try:
        lines = resolv_conf.read_text().splitlines()
    except OSError:
        lines = []
    out = []
    for line in lines:
        parts = line.split()
        if len(parts) >= 2 and parts[0] == "nameserver":
            out.append(f"[{parts[1]}]" if ":" in parts[1] else parts[1])
    return " ".join(out) or "127.0.0.1"


def render(template: str, env: Mapping[str, str], pattern: str = "") -> str:
    """``envsubst`` of the variables of ``env`` whose names match ``pattern`` (all when it
    is empty), as the image's ``20-envsubst-on-templates.sh`` runs it: ``$NAME`` and
    ``${NAME}`` of those names are replaced, every other ``$`` text is left as it is."""
    names = {k for k in env if re.search(pattern, k)} if pattern else set(env)

    def repl(m: re.Match[str]) -> str:
        name = m["braced"] or m["bare"]
        return env[name] if name in names else m.group(0)

    return re.sub(r"\$(?:\{(?P<braced>[A-Za-z_]\w*)\}|(?P<bare>[A-Za-z_]\w*))", repl, template)


def main_conf(workdir: Path) -> str:
    temp = workdir / "temp"
    user = "user root root;\n" if os.geteuid() == 0 else ""
    return (
        f"{user}worker_processes 1;\n"
        f"pid {workdir / 'nginx.pid'};\n"
        "error_log stderr notice;\n"
        "daemon off;\n"
        "events { worker_connections 512; }\n"
        "http {\n"
        f"    access_log {workdir / 'access.log'};\n"
        f"    client_body_temp_path {temp / 'body'};\n"
        f"    proxy_temp_path {temp / 'proxy'};\n"
        f"    fastcgi_temp_path {temp / 'fastcgi'};\n"
        f"    uwsgi_temp_path {temp / 'uwsgi'};\n"
        f"    scgi_temp_path {temp / 'scgi'};\n"
        f"    include {workdir / 'conf.d'}/*.conf;\n"
        "}\n"
    )


def prepare(templates: Path, workdir: Path, env: Mapping[str, str]) -> Path:
    """Render ``templates`` for ``env`` into ``workdir``; the main configuration file."""
    env = dict(env)
    if env.get("NGINX_ENTRYPOINT_LOCAL_RESOLVERS"):
        env["NGINX_LOCAL_RESOLVERS"] = local_resolvers()
    conf_d = workdir / "conf.d"
    conf_d.mkdir(parents=True, exist_ok=True)
    (workdir / "temp").mkdir(exist_ok=True)
    found = sorted(templates.glob("*.template"))
    if not found:
        raise SystemExit(f"local_nginx: no *.template in {templates}")
    for path in found:
        text = render(path.read_text(), env, env.get("NGINX_ENVSUBST_FILTER", ""))
        (conf_d / path.name.removesuffix(".template")).write_text(text)
    conf = workdir / "nginx.conf"
    conf.write_text(main_conf(workdir))
    return conf


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--templates", type=Path, required=True)
    p.add_argument("--workdir", type=Path, required=True)
    args = p.parse_args(argv)
    binary = nginx_binary()
    if binary is None:
        print("local_nginx: no nginx here (apt-get install nginx-light)", file=sys.stderr)
        return 2
    conf = prepare(args.templates, args.workdir, os.environ)
    base = [binary, "-p", str(args.workdir), "-e", "stderr", "-c", str(conf)]
    check = subprocess.run([*base, "-t", "-q"], capture_output=True, text=True)
    if check.returncode != 0:
        print(f"local_nginx: the configuration does not load:\n{check.stderr}", file=sys.stderr)
        return 2
    sys.stdout.flush()
    os.execv(binary, base)
    return 0  # pragma: no cover (execv does not return)


if __name__ == "__main__":
    raise SystemExit(main())
