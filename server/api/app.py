"""The REST API: ``create_app(service, ...)`` builds the FastAPI app (no module globals).

Routes live under ``/api/v1`` (maps and beacons in :mod:`server.api.maps`, robots and
mapping sessions in :mod:`server.api.robots`, the ROS 2 adapter's namespaces in
:mod:`server.api.ros2`); ``/healthz``, ``/readyz`` and ``/metrics``
here at the root; OpenAPI at ``/docs``. Every 4xx body is ``{"detail": "..."}`` saying
what is wrong and where. Strict JSON bodies, the body limit and the last-resort 500 are
:mod:`server.api.http`.
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.api import schemas as s
from server.api.deps import run_sync
from server.api.fleet import PROBLEMS, problem_of, validation_detail
from server.api.http import BodyLimit, CatchAll
from server.api.maps import beacons, maps
from server.api.robots import mapping, robots
from server.api.ros2 import ADAPTER_OFF, Ros2Source
from server.api.ros2 import ros2 as ros2_routes
from server.service.fleet import FleetDirectory, LocalFleet
from server.service.service import LocalizationService

API_PREFIX = "/api/v1"
log = logging.getLogger("beaconloc.api")


# ---------------------------------------------------------------------- health
def _prometheus(svc: LocalizationService, extra: dict[str, float]) -> str:
    m = svc.metrics()
    lines = [
        "# HELP beaconloc_messages_received_total Bus messages accepted, by topic.",
        "# TYPE beaconloc_messages_received_total counter",
    ]
    for topic, n in m.messages_received.items():
        lines.append(f'beaconloc_messages_received_total{{topic="{topic}"}} {n}')
    lines += [
        "# HELP beaconloc_messages_rejected_total Bus messages refused, by reason and kind.",
        "# TYPE beaconloc_messages_rejected_total counter",
    ]
    for (reason, kind), n in sorted(m.messages_rejected_by_kind.items()):
        lines.append(f'beaconloc_messages_rejected_total{{reason="{reason}",kind="{kind}"}} {n}')
    counters = m.session_counters
    dropped = (
        counters.get("late_observations", 0)
        + counters.get("duplicates", 0)
        + sum(m.messages_rejected.values())
    )
    lines += [
        "# HELP beaconloc_messages_dropped_total Messages not applied (late, duplicate, rejected).",
        "# TYPE beaconloc_messages_dropped_total counter",
        f"beaconloc_messages_dropped_total {dropped}",
        "# HELP beaconloc_session_events_total Per-session message accounting, summed.",
        "# TYPE beaconloc_session_events_total counter",
    ]
    for k, v in sorted(counters.items()):
        lines.append(f'beaconloc_session_events_total{{event="{k}"}} {v}')
    lines += [
        "# HELP beaconloc_filter_update_seconds Time spent in filter updates.",
        "# TYPE beaconloc_filter_update_seconds summary",
        f"beaconloc_filter_update_seconds_sum {m.filter_update_seconds_sum:.6f}",
        f"beaconloc_filter_update_seconds_count {m.filter_updates}",
        "# HELP beaconloc_robots Robots known to this server, by state.",
        "# TYPE beaconloc_robots gauge",
        f'beaconloc_robots{{state="online"}} {m.robots_online}',
        f'beaconloc_robots{{state="offline"}} {m.robots_offline}',
        "# HELP beaconloc_robots_forgotten_total Robots dropped after a long silence.",
        "# TYPE beaconloc_robots_forgotten_total counter",
        f"beaconloc_robots_forgotten_total {m.robots_forgotten}",
        "# HELP beaconloc_queue_depth Messages waiting for a worker.",
        "# TYPE beaconloc_queue_depth gauge",
        f"beaconloc_queue_depth {m.queue_depth}",
        "# HELP beaconloc_stored_records_invalid Stored records (maps, landmarks, beacons)"
        " that break the input bounds; logged on start and kept out of the filters.",
        "# TYPE beaconloc_stored_records_invalid gauge",
        f"beaconloc_stored_records_invalid {m.stored_records_invalid}",
        "# HELP beaconloc_laser_scans_unused_total Laser scans validated and held for the"
        " viewer but not used by the filter: their robot's map has no occupancy grid (used"
        ' scans count in beaconloc_messages_received_total{topic="scan"}).',
        "# TYPE beaconloc_laser_scans_unused_total counter",
        f"beaconloc_laser_scans_unused_total {m.laser_scans_unused}",
    ]
    for name, value in extra.items():
        lines += [f"# TYPE beaconloc_{name} gauge", f"beaconloc_{name} {value}"]
    return "\n".join(lines) + "\n"


MUTATING = frozenset({"POST", "PUT", "PATCH", "DELETE"})
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {"model": s.Problem, "description": text}
    for code, text in {
        401: "the token is missing or malformed (only with a token configured)",
        403: "the token is wrong",
        404: "no such map, beacon, robot, mapping session or ROS 2 namespace",
        409: "it exists already, conflicts with the current state, or the ROS 2 adapter is off",
        412: "If-Match names a revision that is no longer the current one",
        413: "the request body is over the limit",
        422: "the request is not valid (the detail says which field and why)",
        503: "the store is unavailable, or no owner of the robot answered (retry)",
        504: "the instance that owns the robot did not answer in time (the detail names it)",
    }.items()
}
"""Every /api/v1 operation may answer these, each with a ``{"detail": "..."}`` body."""


def create_app(
    service: LocalizationService,
    *,
    bus_connected: Callable[[], bool] = lambda: True,
    extra_metrics: Callable[[], dict[str, float]] = dict,
    api_token: str | None = None,
    protect_reads: bool = False,
    max_body_bytes: int = 16 * 1024 * 1024,
    cors_origins: Sequence[str] = (),
    ros2: Ros2Source = lambda: ADAPTER_OFF,
    fleet: FleetDirectory | None = None,
) -> FastAPI:
    """Build the REST API over ``service`` (no module globals: one app per service).

    Routes: maps, beacons, robots and mapping sessions under ``/api/v1`` (maps, beacons
    and landmarks through ``service.catalogue``, robots through the service's methods);
    ``/healthz``, ``/readyz`` and ``/metrics`` at the root; OpenAPI at ``/docs``.
    Positions in requests and responses are metres and radians in the map's world frame.

    Args:
        service: the localization service the routes call (started or not).
        bus_connected: whether the bus is up, for ``/readyz`` (with the store's ping).
        extra_metrics: more gauges for ``/metrics``, ``{name: value}``, each shown as
            ``beaconloc_<name>``.
        api_token: when set, every mutating call under ``/api/v1`` needs
            ``Authorization: Bearer <token>`` (401 when it is missing or malformed, 403
            when it is wrong; compared in constant time).
        protect_reads: with ``api_token``, reads under ``/api/v1`` need the token too.
        max_body_bytes: request bodies over this many bytes get 413.
        cors_origins: origins allowed cross-origin calls; CORS is closed when empty.
        ros2: the ROS 2 adapter whose namespaces ``/api/v1/ros2/namespaces`` lists,
            adds and removes, or a string saying why there is none (those routes then
            answer 409 with it as the detail); called on each request, since the adapter
            starts once the bus connects.
        fleet: the other instances of the cluster (:mod:`server.service.fleet`): the
            robot routes read robots owned elsewhere from their bus pose reports and
            forward robot commands to their owners. None: this instance alone
            (:class:`~server.service.fleet.LocalFleet`).

    Returns:
        The FastAPI app; every 4xx body is ``{"detail": "..."}``.
    """
    app = FastAPI(
        title="BeaconLoc",
        version="1",
        description="Maps, beacons and robot poses of the BeaconLoc localization service.",
    )
    app.state.service = service
    app.state.ros2 = ros2
    app.state.fleet = fleet if fleet is not None else LocalFleet()
    expected = None if api_token is None else api_token.encode()

    @app.middleware("http")
    async def _guard(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        needs_token = request.url.path.startswith(API_PREFIX) and (
            request.method in MUTATING or (protect_reads and request.method != "OPTIONS")
        )
        if expected is not None and needs_token:
            header = request.headers.get("authorization", "")
            scheme, _, given = header.partition(" ")
            if scheme.lower() != "bearer" or not given:
                return JSONResponse(
                    status_code=401,
                    content={"detail": "this call needs 'Authorization: Bearer <token>'"},
                    headers={"WWW-Authenticate": "Bearer"},
                )
            if not hmac.compare_digest(given.strip().encode(), expected):
                return JSONResponse(status_code=403, content={"detail": "the token is not valid"})
        response: Response = await call_next(request)
        return response

    app.add_middleware(BodyLimit, max_bytes=max_body_bytes)  # before any read
    app.add_middleware(CatchAll)  # outside the routes and the guard, inside CORS
    if cors_origins:  # outermost, so refusals carry the CORS headers too
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(cors_origins),
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["authorization", "content-type"],
        )
    for router in (maps, beacons, robots, mapping, ros2_routes):
        app.include_router(router, prefix=API_PREFIX, responses=ERROR_RESPONSES)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, err: StarletteHTTPException) -> Response:
        headers = dict(err.headers or {})
        if err.status_code == 405:  # Allow: every method of the path, not just one route's
            path = request.url.path
            methods = sorted(
                m
                for route in app.router.routes
                if isinstance(route, APIRoute) and route.path_regex.match(path)
                for m in route.methods or ()
            )
            headers["Allow"] = ", ".join(methods)
        if err.status_code in (204, 304):
            return Response(status_code=err.status_code, headers=headers)
        return JSONResponse(
            status_code=err.status_code, content={"detail": err.detail}, headers=headers
        )

    async def _problem(_: Request, err: Exception) -> JSONResponse:
        status, detail = problem_of(err) or (500, "internal error")
        return JSONResponse(status_code=status, content={"detail": detail})

    for exc_type in PROBLEMS:  # one table, shared with forwarded commands
        app.add_exception_handler(exc_type, _problem)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, err: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": validation_detail(err.errors())})

    @app.get("/healthz", tags=["health"])
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    async def readyz() -> JSONResponse:
        store_ok = await run_sync(service.catalogue.ping)
        bus_ok = bus_connected()
        ok = bool(store_ok and bus_ok)
        return JSONResponse(
            status_code=200 if ok else 503,
            content={"ready": ok, "store": bool(store_ok), "bus": bus_ok},
        )

    @app.get("/metrics", tags=["health"], response_class=PlainTextResponse)
    async def metrics() -> PlainTextResponse:
        return PlainTextResponse(
            _prometheus(service, extra_metrics()), media_type="text/plain; version=0.0.4"
        )

    return app
