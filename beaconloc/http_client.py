"""The project's HTTP client: one JSON request with the standard library.

Used by the demo, the local stack, the benchmarks and the tests to call the REST API
(no third-party HTTP client, so a command that calls the API imports nothing heavy)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any


def http(
    method: str, url: str, body: Any = None, timeout: float = 5.0, *, token: str | None = None
) -> tuple[int, Any]:
    """One JSON request with the standard library; returns (status, decoded body). With
    ``token``, sent as ``Authorization: Bearer``. An error body that is not JSON (a proxy's
    HTML page, a plain-text 502) is returned as text rather than raised on."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("content-type", "application/json")
    if token:
        req.add_header("authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as resp:
            raw = resp.read()
            return resp.status, json.loads(raw) if raw else None
    except urllib.error.HTTPError as err:
        raw = err.read()
        try:
            return err.code, json.loads(raw) if raw else None
        except ValueError:
            return err.code, raw.decode(errors="replace")
