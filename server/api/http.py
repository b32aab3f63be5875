"""HTTP plumbing of the REST API: strict JSON bodies, the body-size limit and the
last-resort 500 (ASGI middleware)."""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request, Response
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("beaconloc.api")


def _no_duplicate_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise json.JSONDecodeError(f"duplicate key {key[:64]!r} in a JSON object", "", 0)
        out[key] = value
    return out


def _no_constant(name: str) -> Any:
    raise json.JSONDecodeError(f"{name} is not a JSON number", "", 0)


class StrictJSONRequest(Request):
    """A request whose JSON body refuses duplicate keys (the last would silently win) and
    the non-standard constants ``NaN``/``Infinity``; FastAPI turns the error into a 422."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                text = body.decode("utf-8")
            except UnicodeDecodeError as err:
                raise json.JSONDecodeError(f"not UTF-8 ({err.reason})", "", err.start) from None
            try:
                self._json = json.loads(
                    text, object_pairs_hook=_no_duplicate_keys, parse_constant=_no_constant
                )
            except RecursionError:
                raise json.JSONDecodeError("nested too deeply", "", 0) from None
        return self._json


class StrictJSONRoute(APIRoute):
    """Routes that read their bodies through :class:`StrictJSONRequest`."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def strict(request: Request) -> Response:
            return await handler(StrictJSONRequest(request.scope, request.receive))

        return strict


class BodyLimit:
    """ASGI middleware: 413 for a body over ``max_bytes``, whether it declares its length
    (refused before it is read) or streams it in chunks (refused once the count passes)."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    def _detail(self) -> str:
        return f"request body over the limit of {self.max_bytes} bytes"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope["headers"]:
            if name == b"content-length" and (not value.isdigit() or int(value) > self.max_bytes):
                response = JSONResponse(status_code=413, content={"detail": self._detail()})
                await response(scope, receive, send)
                return
        # Read the whole body here (FastAPI would buffer it anyway), counting as it comes.
        chunks: list[bytes] = []
        seen = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > self.max_bytes:
                response = JSONResponse(status_code=413, content={"detail": self._detail()})
                await response(scope, receive, send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


class CatchAll:
    """ASGI middleware: an exception no handler took becomes a JSON 500
    ``{"detail": "internal error"}``, logged with its traceback, and is *not* re-raised
    (Starlette's own last-resort handler re-raises, and uvicorn then closes the
    connection, resetting the client's next request on it)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def tracked(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, tracked)
        except Exception:
            log.exception("internal error on %s %s", scope.get("method"), scope.get("path"))
            if started:  # too late for a 500; the response is cut short
                raise
            response = JSONResponse(status_code=500, content={"detail": "internal error"})
            await response(scope, receive, send)
