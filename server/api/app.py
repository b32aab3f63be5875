"""The REST API: ``create_app(service, ...)`` builds the FastAPI app (no module globals).

Routes live under ``/api/v1`` (maps, beacons, robots); ``/healthz``, ``/readyz`` and
``/metrics`` at the root; OpenAPI at ``/docs``. Every 4xx body is ``{"detail": "..."}``
saying what is wrong and where.
"""

from __future__ import annotations

import base64
import hmac
import json
import logging
from collections.abc import Awaitable, Callable, Coroutine, Sequence
from typing import Annotated, Any, ParamSpec, TypeVar

import anyio
import numpy as np
from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse, PlainTextResponse
from fastapi.routing import APIRoute
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.api import schemas as s
from server.service.catalogue import MapCatalogue
from server.service.mapping import MappingStatus
from server.service.service import LocalizationService, RobotStatus, UnknownRobot
from server.service.session import Snapshot
from server.store.base import (
    BeaconRecord,
    Conflict,
    InvalidRecord,
    LandmarkRecord,
    MapRecord,
    NotFound,
    StoreError,
)

API_PREFIX = "/api/v1"
log = logging.getLogger("beaconloc.api")
P = ParamSpec("P")
T = TypeVar("T")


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


def _service(request: Request) -> LocalizationService:
    svc: LocalizationService = request.app.state.service
    return svc


Service = Annotated[LocalizationService, Depends(_service)]


async def run_sync(fn: Callable[P, T], *args: P.args, **kwargs: P.kwargs) -> T:
    """Run blocking work (store I/O, waiting for a worker) off the event loop."""
    return await anyio.to_thread.run_sync(lambda: fn(*args, **kwargs))


def pose_public(snap: Snapshot) -> s.PosePublic:
    return s.PosePublic(
        robot_id=snap.robot_id,
        t=snap.t,
        server_time=snap.server_time,
        x=float(snap.mean[0]),
        y=float(snap.mean[1]),
        theta=float(snap.mean[2]),
        cov=snap.cov.tolist(),
        position_std=snap.position_std,
        heading_std=snap.heading_std,
        health=snap.health,  # type: ignore[arg-type]
        n_particles=snap.n_particles,
        map_id=snap.map_id,
    )


def _room(values: list[float] | None) -> tuple[float, float, float, float] | None:
    if values is None:
        return None
    if len(values) != 4:
        raise ValueError(f"room: needs 4 numbers [xmin, ymin, xmax, ymax], got {len(values)}")
    return (values[0], values[1], values[2], values[3])


def _landmark_record(lm: s.LandmarkIn) -> LandmarkRecord:
    cov = None if lm.cov is None else tuple(v for row in lm.cov for v in row)
    if lm.descriptor is not None:
        try:
            descriptor = base64.b64decode(lm.descriptor, validate=True)
        except ValueError:
            raise ValueError(f"landmark {lm.id}: 'descriptor' is not valid base64") from None
        return LandmarkRecord(
            id=lm.id,
            x=lm.x,
            y=lm.y,
            z=lm.z,
            cov=cov,  # type: ignore[arg-type]
            observations=lm.observations,
            descriptor=descriptor,
        )
    return LandmarkRecord(id=lm.id, x=lm.x, y=lm.y, z=lm.z, cov=cov, observations=lm.observations)  # type: ignore[arg-type]


def _landmark_public(lm: LandmarkRecord) -> s.LandmarkPublic:
    cov = None if lm.cov is None else [[lm.cov[0], lm.cov[1]], [lm.cov[2], lm.cov[3]]]
    descriptor = None if lm.descriptor is None else base64.b64encode(lm.descriptor).decode()
    return s.LandmarkPublic(
        id=lm.id,
        x=lm.x,
        y=lm.y,
        z=lm.z,
        cov=cov,
        observations=lm.observations,
        descriptor=descriptor,
    )


def _map_summary(maps: MapCatalogue, m: MapRecord) -> s.MapSummary:
    info = maps.info(m)
    return s.MapSummary(
        id=m.id,
        name=m.name,
        frame=m.frame,
        room=None if m.room is None else list(m.room),
        source=m.source,
        landmark_count=info.landmark_count,
        beacon_count=info.beacon_count,
        revision=info.revision,
        created_at=m.created_at,
        updated_at=m.updated_at,
    )


def _beacon_public(map_id: str, b: BeaconRecord) -> s.BeaconPublic:
    return s.BeaconPublic(
        map_id=map_id,
        id=b.id,
        x=b.x,
        y=b.y,
        z=b.z,
        radius=b.radius,
        kind=b.kind,
        tx_power_dbm=b.tx_power_dbm,
        path_loss_exponent=b.path_loss_exponent,
        sigma_db=b.sigma_db,
        created_at=b.created_at,
        updated_at=b.updated_at,
    )


# ---------------------------------------------------------------------- maps
maps = APIRouter(prefix="/maps", tags=["maps"], route_class=StrictJSONRoute)


@maps.get("", response_model=s.MapList)
async def list_maps(
    svc: Service,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> s.MapList:
    maps = svc.catalogue

    def work() -> s.MapList:
        items = [_map_summary(maps, m) for m in maps.maps(limit=limit, offset=offset)]
        return s.MapList(items=items, total=maps.count_maps(), limit=limit, offset=offset)

    return await run_sync(work)


@maps.post("", response_model=s.MapPublic, status_code=201)
async def create_map(body: s.MapCreate, svc: Service) -> s.MapPublic:
    record = MapRecord(id=body.id, name=body.name, room=_room(body.room))
    landmarks = [_landmark_record(lm) for lm in body.landmarks]
    await run_sync(svc.catalogue.create_map, record, landmarks)
    return await read_map(body.id, svc)


@maps.post("/import", response_model=s.MapPublic, status_code=201)
async def import_map(body: s.MapFile, svc: Service) -> s.MapPublic:
    record = MapRecord(
        id=body.id,
        name=body.name,
        frame=body.frame,
        room=_room(body.room),
        source=body.source,
    )
    await run_sync(
        svc.catalogue.create_map, record, [_landmark_record(lm) for lm in body.landmarks]
    )
    return await read_map(body.id, svc)


@maps.get("/{map_id}", response_model=s.MapPublic)
async def read_map(map_id: str, svc: Service) -> s.MapPublic:
    maps = svc.catalogue

    def work() -> s.MapPublic:
        summary = _map_summary(maps, maps.get_map(map_id))
        lms = [_landmark_public(lm) for lm in maps.landmarks(map_id)]
        return s.MapPublic(**summary.model_dump(), landmarks=lms)

    return await run_sync(work)


@maps.delete("/{map_id}", status_code=204)
async def delete_map(
    map_id: str,
    svc: Service,
    force: Annotated[
        bool,
        Query(
            description="delete even while robots localize on the map or mapping sessions "
            "build it: the sessions are cancelled and the robots unbound"
        ),
    ] = False,
) -> Response:
    """Delete a map with its landmarks and beacons.

    Refused with 409 while robots localize on it or mapping sessions build it (the
    detail names them), unless ``force=true``. Forced, its mapping sessions are cancelled
    and its robots are *unbound*: ``GET /robots/{id}`` shows ``map_id: null``,
    ``health: "unbound"`` and ``unbound_reason``; they have no pose; their messages are
    rejected and counted as ``no_map`` until ``PUT /robots/{id}/map`` binds them again.
    """
    await run_sync(svc.catalogue.delete_map, map_id, force=force)
    return Response(status_code=204)


@maps.put("/{map_id}/landmarks", response_model=s.MapSummary)
async def upload_landmarks(map_id: str, body: s.LandmarksUpload, svc: Service) -> s.MapSummary:
    maps = svc.catalogue
    await run_sync(maps.replace_landmarks, map_id, [_landmark_record(lm) for lm in body.landmarks])
    return await run_sync(lambda: _map_summary(maps, maps.get_map(map_id)))


# ---------------------------------------------------------------------- beacons
beacons = APIRouter(prefix="/maps/{map_id}/beacons", tags=["beacons"], route_class=StrictJSONRoute)


@beacons.get("", response_model=s.BeaconList)
async def list_beacons(
    map_id: str,
    svc: Service,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> s.BeaconList:
    maps = svc.catalogue

    def work() -> s.BeaconList:
        items = maps.beacons(map_id, limit=limit, offset=offset)  # 404 for an unknown map
        return s.BeaconList(
            items=[_beacon_public(map_id, b) for b in items],
            total=maps.count_beacons(map_id),
            limit=limit,
            offset=offset,
        )

    return await run_sync(work)


@beacons.post("", response_model=s.BeaconPublic, status_code=201)
async def create_beacon(map_id: str, body: s.BeaconCreate, svc: Service) -> s.BeaconPublic:
    record = BeaconRecord(**body.model_dump())
    out = await run_sync(svc.catalogue.create_beacon, map_id, record)
    return _beacon_public(map_id, out)


@beacons.get("/{beacon_id}", response_model=s.BeaconPublic)
async def read_beacon(map_id: str, beacon_id: str, svc: Service) -> s.BeaconPublic:
    out = await run_sync(svc.catalogue.beacon, map_id, beacon_id)
    return _beacon_public(map_id, out)


@beacons.patch("/{beacon_id}", response_model=s.BeaconPublic)
async def update_beacon(
    map_id: str, beacon_id: str, body: s.BeaconUpdate, svc: Service
) -> s.BeaconPublic:
    changes = body.model_dump(exclude_unset=True)
    out = await run_sync(svc.catalogue.update_beacon, map_id, beacon_id, **changes)
    return _beacon_public(map_id, out)


@beacons.delete("/{beacon_id}", status_code=204)
async def delete_beacon(map_id: str, beacon_id: str, svc: Service) -> Response:
    await run_sync(svc.catalogue.delete_beacon, map_id, beacon_id)
    return Response(status_code=204)


# ---------------------------------------------------------------------- robots
robots = APIRouter(prefix="/robots", tags=["robots"], route_class=StrictJSONRoute)


def _robot_public(st: RobotStatus) -> s.RobotPublic:
    return s.RobotPublic(
        robot_id=st.robot_id,
        online=st.online,
        map_id=st.map_id,
        health=st.health,  # type: ignore[arg-type]
        last_seen=st.last_seen,
        counters=st.counters,
        pose=None if st.pose is None else pose_public(st.pose),
        unbound_reason=st.unbound_reason,
    )


@robots.get("", response_model=s.RobotList)
async def list_robots(
    svc: Service,
    limit: Annotated[int, Query(ge=1, le=1000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> s.RobotList:
    ids = svc.robot_ids()
    items = []
    for rid in ids[offset : offset + limit]:
        try:
            items.append(_robot_public(svc.robot(rid)))
        except UnknownRobot:  # forgotten meanwhile
            continue
    return s.RobotList(items=items, total=len(ids), limit=limit, offset=offset)


@robots.get("/{robot_id}", response_model=s.RobotPublic)
async def read_robot(robot_id: str, svc: Service) -> s.RobotPublic:
    return _robot_public(svc.robot(robot_id))


@robots.get("/{robot_id}/pose", response_model=s.PosePublic)
async def read_pose(robot_id: str, svc: Service) -> s.PosePublic | JSONResponse:
    snap = svc.pose(robot_id)
    if snap is None:
        return JSONResponse(
            status_code=404, content={"detail": f"robot {robot_id!r} has no estimate yet"}
        )
    return pose_public(snap)


@robots.get("/{robot_id}/trajectory", response_model=s.TrajectoryPublic)
async def read_trajectory(
    robot_id: str,
    svc: Service,
    since: Annotated[float, Query(description="robot time (s); only later points")] = -1e300,
    limit: Annotated[int, Query(ge=1, le=100_000)] = 10_000,
) -> s.TrajectoryPublic:
    points = svc.trajectory(robot_id, since)[-limit:]
    return s.TrajectoryPublic(robot_id=robot_id, points=[list(p) for p in points])


@robots.get("/{robot_id}/particles", response_model=s.ParticlesPublic)
async def read_particles(
    robot_id: str, svc: Service, n: Annotated[int, Query(ge=1, le=10_000)] = 500
) -> s.ParticlesPublic:
    snap = svc.pose(robot_id)
    if snap is None:
        return s.ParticlesPublic(robot_id=robot_id, particles=[])
    p = snap.particles
    step = max(1, len(p) // n)
    return s.ParticlesPublic(robot_id=robot_id, particles=np.asarray(p[::step][:n]).tolist())


@robots.put("/{robot_id}/map", response_model=s.RobotPublic)
async def set_robot_map(robot_id: str, body: s.RobotMapSet, svc: Service) -> s.RobotPublic:
    await run_sync(svc.set_robot_map, robot_id, body.map_id)
    try:
        return _robot_public(svc.robot(robot_id))
    except UnknownRobot:
        return s.RobotPublic(
            robot_id=robot_id,
            online=False,
            map_id=body.map_id,
            health=None,
            last_seen=0.0,
            counters={},
            pose=None,
        )


@robots.post("/{robot_id}/relocalize", status_code=202)
async def relocalize(robot_id: str, body: s.Relocalize, svc: Service) -> dict[str, str]:
    # The schema refused fields that do not belong to the mode; pass only the mode's own.
    center: tuple[float, float] | None = None
    radius: float | None = None
    polygon: list[tuple[float, float]] | None = None
    pose: tuple[float, float, float] | None = None
    cov: list[list[float]] | None = None
    if body.mode == "circle" and body.circle is not None:
        center, radius = (body.circle.x, body.circle.y), body.circle.radius
    elif body.mode == "polygon" and body.polygon is not None:
        polygon = [(p[0], p[1]) for p in body.polygon]
    elif body.mode == "pose" and body.pose is not None:
        pose, cov = (body.pose[0], body.pose[1], body.pose[2]), body.cov
    await run_sync(
        svc.relocalize,
        robot_id,
        body.mode,
        center=center,
        radius=radius,
        polygon=polygon,
        pose=pose,
        cov=cov,
    )
    return {"status": "relocalizing", "mode": body.mode}


# ---------------------------------------------------------------------- mapping
mapping = APIRouter(prefix="/mapping", tags=["mapping"], route_class=StrictJSONRoute)


def _mapping_public(st: MappingStatus) -> s.MappingPublic:
    return s.MappingPublic(
        robot_id=st.robot_id,
        map_id=st.map_id,
        frames=st.frames,
        landmarks=st.landmarks,
        confirmed=st.confirmed,
        pose=list(st.pose),
        saved=st.saved,
        map_existed=st.map_existed,
        map_landmarks=st.map_landmarks,
        existing=st.existing,
        matched=st.matched,
        added=st.added,
        kept=st.kept,
    )


@mapping.post("", response_model=s.MappingPublic, status_code=201)
async def start_mapping(body: s.MappingStart, svc: Service) -> s.MappingPublic:
    """Start EKF-SLAM on a live robot's stream into a new or an existing map.

    A new ``map_id`` is created empty; the response's ``map_existed`` says whether the
    map was there already and ``map_landmarks`` how many landmarks it holds. Finishing
    into a map that has landmarks then needs ``{"existing": "merge"}`` or
    ``{"existing": "replace"}`` (see ``POST /mapping/{robot_id}/finish``)."""
    pose = (body.start_pose[0], body.start_pose[1], body.start_pose[2])
    st = await run_sync(
        svc.start_mapping, body.robot_id, body.map_id, start_pose=pose, name=body.name
    )
    return _mapping_public(st)


@mapping.get("/{robot_id}", response_model=s.MappingPublic)
async def read_mapping(robot_id: str, svc: Service) -> s.MappingPublic:
    return _mapping_public(await run_sync(svc.mapping_status, robot_id))


@mapping.post("/{robot_id}/finish", response_model=s.MappingPublic)
async def finish_mapping(
    robot_id: str, svc: Service, body: s.MappingFinish | None = None
) -> s.MappingPublic:
    """Stop mapping and store the confirmed landmarks into the map.

    Into a new or empty map, no body is needed. A map that already has landmarks is
    never overwritten silently: without a body saying what to do, the call is refused
    with 409 (the detail says how many landmarks the map has) and the session keeps
    running. ``{"existing": "merge"}`` keeps the map's landmarks, fuses those the session
    saw again and adds its new ones; ``{"existing": "replace"}`` stores only the
    session's. The response's ``existing``, ``matched``, ``added``, ``kept`` and
    ``map_landmarks`` say what was stored.
    """
    existing = None if body is None else body.existing
    st = await run_sync(svc.finish_mapping, robot_id, save=True, existing=existing)
    return _mapping_public(st)


@mapping.delete("/{robot_id}", response_model=s.MappingPublic)
async def cancel_mapping(robot_id: str, svc: Service) -> s.MappingPublic:
    return _mapping_public(await run_sync(svc.finish_mapping, robot_id, save=False))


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
        404: "no such map, beacon, robot or mapping session",
        409: "it exists already, or conflicts with the current state",
        413: "the request body is over the limit",
        422: "the request is not valid (the detail says which field and why)",
        503: "the store is unavailable",
    }.items()
}
"""Every /api/v1 operation may answer these, each with a ``{"detail": "..."}`` body."""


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


def create_app(
    service: LocalizationService,
    *,
    bus_connected: Callable[[], bool] = lambda: True,
    extra_metrics: Callable[[], dict[str, float]] = dict,
    api_token: str | None = None,
    protect_reads: bool = False,
    max_body_bytes: int = 16 * 1024 * 1024,
    cors_origins: Sequence[str] = (),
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

    Returns:
        The FastAPI app; every 4xx body is ``{"detail": "..."}``.
    """
    app = FastAPI(
        title="BeaconLoc",
        version="1",
        description="Maps, beacons and robot poses of the BeaconLoc localization service.",
    )
    app.state.service = service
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
    for router in (maps, beacons, robots, mapping):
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

    @app.exception_handler(NotFound)
    async def _not_found(_: Request, err: NotFound) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(err)})

    @app.exception_handler(UnknownRobot)
    async def _unknown_robot(_: Request, err: UnknownRobot) -> JSONResponse:
        return JSONResponse(status_code=404, content={"detail": str(err.args[0])})

    @app.exception_handler(Conflict)
    async def _conflict(_: Request, err: Conflict) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(err)})

    @app.exception_handler(InvalidRecord)
    async def _invalid(_: Request, err: InvalidRecord) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": str(err)})

    @app.exception_handler(ValueError)
    async def _value(_: Request, err: ValueError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": str(err)})

    @app.exception_handler(StoreError)
    async def _store(_: Request, err: StoreError) -> JSONResponse:
        return JSONResponse(status_code=503, content={"detail": f"store unavailable: {err}"})

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, err: RequestValidationError) -> JSONResponse:
        parts = []
        for e in err.errors():
            if e.get("type") == "json_invalid":
                parts.append(f"body: invalid JSON: {e.get('ctx', {}).get('error', '')}")
                continue
            where = ".".join(str(x) for x in e.get("loc", ()))
            msg = str(e.get("msg", "")).removeprefix("Value error, ")
            parts.append(f"{where}: {msg}")
        return JSONResponse(status_code=422, content={"detail": "; ".join(parts)})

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
