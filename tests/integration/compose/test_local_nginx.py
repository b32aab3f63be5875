"""The nginx image's start-up steps as the local stand-in does them (envsubst, resolvers).

Kept while the local replay runs its proxy with local_nginx.py. On the engine the stand-in
image's own entrypoint (deploy/images/nginx/docker-entrypoint.sh, sh and envsubst) renders
the template, and test_compose_engine.py checks the result only through the proxy.
"""

from __future__ import annotations

from pathlib import Path

from .local_nginx import local_resolvers, prepare, render


def test_render_substitutes_only_the_filtered_names_and_leaves_nginx_variables() -> None:
    env = {"REST_PORT": "9000", "HOME": "/root", "REST_UPSTREAM": "server:8080"}
    text = "listen ${REST_PORT}; set $x $REST_UPSTREAM; proxy_pass http://$x; root ${HOME} $host;"
    out = render(text, env, "^REST_")
    assert out == "listen 9000; set $x server:8080; proxy_pass http://$x; root ${HOME} $host;"
    assert render("${HOME}", env) == "/root"  # no filter: every variable of the environment
    assert render("${UNSET} $UNSET", env) == "${UNSET} $UNSET"  # as envsubst: left as it is


def test_local_resolvers_are_the_nameservers_of_resolv_conf(tmp_path: Path) -> None:
    conf = tmp_path / "resolv.conf"
    conf.write_text("# x\nnameserver 10.0.0.2\nsearch lan\nnameserver fd00::1\n")
    assert local_resolvers(conf) == "10.0.0.2 [fd00::1]"
    conf.write_text("search lan\n")
    assert local_resolvers(conf) == "127.0.0.1"
    assert local_resolvers(tmp_path / "missing") == "127.0.0.1"


def test_prepare_renders_every_template_into_conf_d(tmp_path: Path) -> None:
    templates = tmp_path / "t"
    templates.mkdir()
    (templates / "a.conf.template").write_text("resolver ${NGINX_LOCAL_RESOLVERS};\n")
    (templates / "notes.txt").write_text("${NGINX_LOCAL_RESOLVERS}")
    conf = prepare(templates, tmp_path / "w", {"NGINX_ENTRYPOINT_LOCAL_RESOLVERS": "1"})
    rendered = (tmp_path / "w" / "conf.d" / "a.conf").read_text()
    assert rendered.startswith("resolver ") and "${" not in rendered
    assert not (tmp_path / "w" / "conf.d" / "notes.txt").exists()
    assert f"include {tmp_path / 'w' / 'conf.d'}/*.conf;" in conf.read_text()
