"""REST security: every mutating route needs the token (found by walking the app's own
routes, so a new unprotected route fails here), 401 vs 403, the token never logged,
lists capped, bodies bounded (declared or streamed), CORS closed unless configured."""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from server.api.app import API_PREFIX, MUTATING, create_app
from server.service.service import LocalizationService, ServiceConfig
from server.store.sqlite import SqliteStore

TOKEN = "tok-9f4c2e7a1b-only-in-this-test"
GOOD = {"Authorization": f"Bearer {TOKEN}"}


def _service(tmp_path: Path) -> tuple[LocalizationService, SqliteStore]:
    store = SqliteStore(tmp_path / "sec.sqlite")
    service = LocalizationService(store, ServiceConfig(n_particles=50, seed=0))
    service.start()
    return service, store


@pytest.fixture
def svc(tmp_path: Path) -> Iterator[LocalizationService]:
    service, store = _service(tmp_path)
    yield service
    service.stop()
    store.close()


def _routes(app) -> list[tuple[str, str]]:
    """(method, path) of every route, hidden from the docs or not, through included routers."""

    def walk(routes, prefix: str) -> list[tuple[str, str]]:
        out = []
        for r in routes:
            ctx = getattr(r, "include_context", None)
            if ctx is not None:  # FastAPI ≥ 0.16x wraps included routers
                out += walk(ctx.included_router.routes, prefix + ctx.prefix)
            elif isinstance(r, APIRoute) or getattr(r, "methods", None):
                out += [(m, prefix + r.path) for m in sorted(r.methods) if m != "HEAD"]
            else:
                raise AssertionError(f"a route this test cannot see into: {r!r}")
        return out

    found = walk(app.routes, "")
    assert found, "no routes found"
    return found


def _concrete(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "x1", path)


def test_every_mutating_route_needs_the_token_401_then_403(svc: LocalizationService) -> None:
    app = create_app(svc, api_token=TOKEN)
    routes = _routes(app)
    mutating = [(m, p) for m, p in routes if m in MUTATING]
    # The list is among them: maps, beacons, relocalize, mapping sessions.
    paths = {p for _, p in mutating}
    for needed in ("/maps", "/beacons", "/relocalize", "/mapping", "/landmarks", "/map"):
        assert any(needed in p for p in paths), f"no mutating route for {needed}: {paths}"
    assert len(mutating) >= 12, mutating
    with TestClient(app) as c:
        for method, path in mutating:
            assert path.startswith(API_PREFIX), f"{method} {path}: outside the guarded prefix"
            url = _concrete(path)
            for headers in ({}, {"Authorization": "Basic abc"}, {"Authorization": "Bearer"}):
                r = c.request(method, url, json={}, headers=headers)
                assert r.status_code == 401, (method, path, headers, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer"
            for wrong in (TOKEN[:-1], TOKEN + "x", TOKEN.upper(), "x"):
                r = c.request(method, url, json={}, headers={"Authorization": f"Bearer {wrong}"})
                assert r.status_code == 403, (method, path, r.status_code)
            r = c.request(method, url, json={}, headers=GOOD)
            assert r.status_code not in (401, 403), (method, path, r.status_code)
        # Reads stay open by default.
        for method, path in routes:
            if method == "GET" and path.startswith(API_PREFIX):
                assert c.get(_concrete(path)).status_code not in (401, 403), path


def test_protect_reads_guards_every_read_but_not_health(svc: LocalizationService) -> None:
    app = create_app(svc, api_token=TOKEN, protect_reads=True)
    with TestClient(app) as c:
        reads = [p for m, p in _routes(app) if m == "GET" and p.startswith(API_PREFIX)]
        assert len(reads) >= 8
        for path in reads:
            assert c.get(_concrete(path)).status_code == 401, path
            assert c.get(_concrete(path), headers={"Authorization": "Bearer no"}).status_code == 403
            assert c.get(_concrete(path), headers=GOOD).status_code not in (401, 403), path
        for path in ("/healthz", "/readyz", "/metrics"):
            assert c.get(path).status_code == 200, path


def test_the_token_never_reaches_the_logs(
    svc: LocalizationService, caplog: pytest.LogCaptureFixture, capsys: pytest.CaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)  # every logger, every level
    app = create_app(svc, api_token=TOKEN)
    with TestClient(app) as c:
        c.post(f"{API_PREFIX}/maps", json={"id": "lab"}, headers=GOOD)
        c.post(
            f"{API_PREFIX}/maps", json={"id": "lab2"}, headers={"Authorization": f"Bearer {TOKEN}x"}
        )
        c.post(f"{API_PREFIX}/maps", json={"id": TOKEN}, headers=GOOD)  # 422: echoes the id only
        c.delete(f"{API_PREFIX}/maps/nope", headers=GOOD)
        c.get("/metrics")
    out = capsys.readouterr()
    text = caplog.text + out.out + out.err
    assert caplog.records, "nothing was logged: the capture is not working"
    assert TOKEN not in text
    assert TOKEN[:12] not in text


def test_the_settings_never_show_the_token(monkeypatch: pytest.MonkeyPatch) -> None:
    from server.settings import Settings

    monkeypatch.setenv("BEACONLOC_API_TOKEN", TOKEN)
    s = Settings.load()
    assert s.api_token is not None and s.api_token.get_secret_value() == TOKEN
    assert TOKEN not in repr(s) and TOKEN not in str(s) and TOKEN not in s.model_dump_json()


def test_list_endpoints_are_capped(svc: LocalizationService) -> None:
    app = create_app(svc)
    spec = app.openapi()
    with TestClient(app) as c:
        capped = 0
        for path, ops in spec["paths"].items():
            get = ops.get("get")
            if get is None:
                continue
            content = get["responses"].get("200", {}).get("content", {})
            schema_ref = content.get("application/json", {}).get("schema", {})
            if "$ref" not in schema_ref:  # plain types (healthz and the like)
                continue
            model = spec["components"]["schemas"][schema_ref["$ref"].rsplit("/", 1)[1]]
            lists = [k for k in model["properties"] if k in ("items", "points", "particles")]
            if not lists or path.endswith(
                "/{map_id}"
            ):  # a map with its landmarks: bounded on upload
                continue
            params = {p["name"]: p for p in get.get("parameters", [])}
            cap = params.get("limit") or params.get("n")
            assert cap is not None, f"GET {path} returns a list without a limit"
            maximum = cap["schema"].get("maximum")
            assert maximum is not None and maximum <= 100_000, (path, cap)
            url = _concrete(path)
            assert c.get(url, params={cap["name"]: maximum + 1}).status_code == 422, path
            capped += 1
        assert capped >= 5


def test_bodies_are_bounded_declared_or_streamed(svc: LocalizationService) -> None:
    app = create_app(svc, api_token=TOKEN, max_body_bytes=4096)
    big = b'{"id": "big", "name": "' + b"a" * 10_000 + b'"}'

    def chunks() -> Iterator[bytes]:  # no content-length: chunked transfer
        for i in range(0, len(big), 1000):
            yield big[i : i + 1000]

    with TestClient(app) as c:
        headers = {**GOOD, "content-type": "application/json"}
        r = c.post(f"{API_PREFIX}/maps", content=big, headers=headers)
        assert r.status_code == 413 and "limit" in r.json()["detail"]
        r = c.post(f"{API_PREFIX}/maps", content=chunks(), headers=headers)
        assert r.status_code == 413, r.text
        r = c.post(f"{API_PREFIX}/maps", content=b'{"id": "ok"}', headers=headers)
        assert r.status_code == 201, r.text
        r = c.post(
            f"{API_PREFIX}/maps",
            content=b'{"id": "x"}',
            headers={**headers, "content-length": "-1"},
        )
        assert r.status_code in (400, 413)
        assert c.get(f"{API_PREFIX}/maps").json()["total"] == 1


def test_cors_is_closed_by_default_and_opens_only_to_named_origins(
    svc: LocalizationService,
) -> None:
    evil = {"Origin": "https://evil.example", "Access-Control-Request-Method": "POST"}
    with TestClient(create_app(svc)) as c:
        r = c.options(f"{API_PREFIX}/maps", headers=evil)
        assert "access-control-allow-origin" not in r.headers
        r = c.get(f"{API_PREFIX}/maps", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers
    app = create_app(svc, api_token=TOKEN, cors_origins=["https://ops.example"])
    with TestClient(app) as c:
        ok = {"Origin": "https://ops.example", "Access-Control-Request-Method": "POST"}
        r = c.options(f"{API_PREFIX}/maps", headers=ok)
        assert r.headers.get("access-control-allow-origin") == "https://ops.example"
        r = c.options(f"{API_PREFIX}/maps", headers=evil)
        assert r.headers.get("access-control-allow-origin") != "https://evil.example"
        r = c.post(
            f"{API_PREFIX}/maps", json={"id": "m"}, headers={"Origin": "https://ops.example"}
        )
        assert r.status_code == 401  # CORS never stands in for the token
