"""Robot commands that run on the robot's owner, wherever the REST call came in.

A robot-scoped command (relocalize, set map, mapping sessions, and the reads only the
owner can answer: trajectory, particles, mapping status) is an :class:`Op`: the pydantic
schema of its arguments (the REST body) and a function over the service. On the owner it
runs directly (:func:`run_command`); on another instance its JSON body is forwarded to
the owner (:meth:`FleetDirectory.forward <server.service.fleet.FleetDirectory.forward>`),
where :func:`execute` validates it again with the same schema, runs the same function
and answers with the status and body the REST caller then gets unchanged. Errors become
statuses by one table (:func:`problem_of`), which the app's exception handlers share.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError

from server.api.deps import run_sync
from server.service.fleet import FleetDirectory, LocalFleet, Reply
from server.service.robots import UnknownRobot
from server.service.service import LocalizationService
from server.store.base import Conflict, InvalidRecord, NotFound, Stale, StoreError

log = logging.getLogger("beaconloc.api")


def get_fleet(request: Request) -> FleetDirectory:
    fleet: FleetDirectory = getattr(request.app.state, "fleet", None) or LocalFleet()
    return fleet


Fleet = Annotated[FleetDirectory, Depends(get_fleet)]


# ---------------------------------------------------------------------- errors
def _detail(err: BaseException) -> str:
    return str(err.args[0]) if err.args else str(err)


def _server_data(err: BaseException) -> str:
    """A pydantic model built inside a route refused the server's own data (a bug or a
    bad record, not the caller's input: request bodies fail before the route runs)."""
    log.error("a response model refused server-side data: %s", str(err)[:500])
    return "internal error: server-side data failed validation"


PROBLEMS: dict[type[Exception], tuple[int, Callable[[BaseException], str]]] = {
    ValidationError: (500, _server_data),  # a ValueError: listed before it
    NotFound: (404, str),
    UnknownRobot: (404, _detail),
    Stale: (412, str),
    Conflict: (409, str),
    InvalidRecord: (422, str),
    ValueError: (422, str),
    StoreError: (503, lambda err: f"store unavailable: {err}"),
}
"""Exception type → (status, its detail): the app's handlers and forwarded commands."""


def problem_of(err: BaseException) -> tuple[int, str] | None:
    """The status and detail of ``err`` by :data:`PROBLEMS` (its most specific class), or
    None for an exception no handler takes (a 500)."""
    for cls in type(err).__mro__:
        entry = PROBLEMS.get(cls)
        if entry is not None:
            return entry[0], entry[1](err)
    return None


def validation_detail(errors: Sequence[Mapping[str, Any]], prefix: str = "") -> str:
    """One line per pydantic error, ``where: what`` (the REST 422 detail)."""
    parts = []
    for e in errors:
        if e.get("type") == "json_invalid":
            parts.append(f"body: invalid JSON: {e.get('ctx', {}).get('error', '')}")
            continue
        where = ".".join(str(x) for x in (*((prefix,) if prefix else ()), *e.get("loc", ())))
        msg = str(e.get("msg", "")).removeprefix("Value error, ")
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)


# ---------------------------------------------------------------------- commands
@dataclass(frozen=True)
class Op:
    """One robot command: ``run(service, robot_id, args)`` with ``args`` of ``schema``
    (None: it takes none; ``optional``: a JSON ``null`` body is allowed) answers
    ``status``."""

    schema: type[BaseModel] | None
    run: Callable[[LocalizationService, str, Any], Any]
    status: int = 200
    optional: bool = False


def _jsonable(result: Any) -> Any:
    if isinstance(result, BaseModel):
        return result.model_dump(mode="json")
    return result


def execute(
    ops: Mapping[str, Op], service: LocalizationService, robot_id: str, op: str, body: bytes
) -> Reply:
    """Run a forwarded command on this instance (the robot's owner), as its REST route
    would: ``body`` is validated with the op's schema, then the op runs.

    Args:
        ops: the command table (:data:`server.api.robots.COMMANDS`).
        service: this instance's service.
        robot_id: the robot (the codec checked the id rule).
        op: the command's name (unknown: 422).
        body: its JSON arguments (``b""`` or ``null``: none).

    Returns:
        The status and JSON body the REST route would have answered.
    """
    entry = ops.get(op)
    if entry is None:
        return Reply(422, {"detail": f"op: {op[:64]!r} is not a known command"})
    try:
        args: Any = None
        if entry.schema is not None and not (entry.optional and body.strip() in (b"", b"null")):
            args = entry.schema.model_validate_json(body)
    except ValidationError as err:
        return Reply(422, {"detail": validation_detail(err.errors(), "body")})
    try:
        result = entry.run(service, robot_id, args)
    except Exception as err:
        problem = problem_of(err)
        if problem is None:
            log.exception("forwarded %s of robot %s failed", op, robot_id)
            return Reply(500, {"detail": "internal error"})
        return Reply(problem[0], {"detail": problem[1]})
    return Reply(entry.status, _jsonable(result))


async def run_command(
    ops: Mapping[str, Op],
    service: LocalizationService,
    fleet: FleetDirectory,
    robot_id: str,
    op: str,
    args: BaseModel | None,
) -> Any:
    """A REST route's command: run here if this instance owns ``robot_id`` (errors go to
    the app's handlers), else forward its arguments to the owner and answer its reply."""
    if fleet.owner(robot_id).local:
        return await run_sync(ops[op].run, service, robot_id, args)
    body = b"null" if args is None else args.model_dump_json(exclude_unset=True).encode()
    reply = await run_sync(fleet.forward, robot_id, op, body)
    return JSONResponse(status_code=reply.status, content=reply.body)


def dumps(body: Any) -> bytes:
    """A reply body as compact JSON bytes."""
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
