"""The REST routes of maps (``/api/v1/maps``), their beacons
(``/api/v1/maps/{map_id}/beacons``) and their occupancy grids (``/api/v1/maps/{map_id}/grid``),
through ``service.catalogue``. Positions are metres in the map's world frame."""

from __future__ import annotations

import base64
import re
import time
from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Header, Query, Request, Response

from server.api import schemas as s
from server.api.deps import Service, run_sync
from server.api.fleet import Fleet
from server.api.http import StrictJSONRoute
from server.protocol import gridfile
from server.service.catalogue import MapCatalogue
from server.service.fleet import robots_on
from server.store.base import BeaconRecord, GridInfo, GridRecord, LandmarkRecord, MapRecord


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
        grid=None if info.grid is None else _grid_public(info.grid),
    )


def _grid_public(g: GridInfo) -> s.GridPublic:
    return s.GridPublic(
        width=g.width,
        height=g.height,
        resolution=g.resolution,
        origin=list(g.origin),
        mode=g.mode,
        revision=g.revision,
        updated_at=g.updated_at,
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
async def read_map(map_id: s.PathText, svc: Service) -> s.MapPublic:
    maps = svc.catalogue

    def work() -> s.MapPublic:
        summary = _map_summary(maps, maps.get_map(map_id))
        lms = [_landmark_public(lm) for lm in maps.landmarks(map_id)]
        return s.MapPublic(**summary.model_dump(), landmarks=lms)

    return await run_sync(work)


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="seconds")


@maps.get("/{map_id}/health", response_model=s.MapHealth)
async def read_map_health(
    map_id: s.PathText,
    svc: Service,
    fleet: Fleet,
    limit: Annotated[int, Query(ge=1, le=100_000)] = 1000,
) -> s.MapHealth:
    """Which landmarks and beacons of the map the readings disagree with (a map error or a
    misread id), merged over the robots this instance localizes on it, the disagreeing
    ones first (at most ``limit``). Robots that other instances own are named, not
    gathered (``partial``)."""

    def work() -> s.MapHealth:
        entries, robots = svc.map_health(map_id)  # 404 for an unknown map
        others = robots_on(fleet, map_id)
        instances = sorted(
            {rep.shard for r in others if (rep := fleet.report(r)) is not None and rep.shard}
        )
        items = [
            s.MapHealthEntry(
                kind=e.kind,  # type: ignore[arg-type]
                id=e.id,
                readings=e.readings,
                disagreed=e.disagreed,
                disagreeing_share=e.share,
                disagreeing=e.disagreeing,
                since=_iso(e.first_s),
                disagreeing_since=None
                if e.disagreeing_since_s is None
                else _iso(e.disagreeing_since_s),
                robots=list(e.robots),
                disagreeing_robots=list(e.disagreeing_robots),
                message=e.message,
            )
            for e in entries[:limit]
        ]
        return s.MapHealth(
            map_id=map_id,
            server_time=_iso(time.time()),
            disagreeing=sum(e.disagreeing for e in entries),
            total=len(entries),
            limit=limit,
            items=items,
            robots=robots,
            partial=bool(others),
            other_robots=others,
            instances=instances,
        )

    return await run_sync(work)


@maps.delete("/{map_id}", status_code=204)
async def delete_map(
    map_id: s.PathText,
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
async def upload_landmarks(
    map_id: s.PathText, body: s.LandmarksUpload, svc: Service
) -> s.MapSummary:
    maps = svc.catalogue
    await run_sync(maps.replace_landmarks, map_id, [_landmark_record(lm) for lm in body.landmarks])
    return await run_sync(lambda: _map_summary(maps, maps.get_map(map_id)))


# ---------------------------------------------------------------------- grid
_REVISION_TAG = re.compile(r'\s*"?([0-9]{1,19})"?\s*')
IfMatch = Annotated[
    str | None,
    Header(
        alias="If-Match",
        description='the grid\'s revision as its ETag gives it (`"12"`): required to replace '
        "a grid, optional to delete one; 412 if it is no longer the current one",
    ),
]
GRID_MEDIA = {
    "tar": "application/x-tar",
    "yaml": "application/yaml",
    "pgm": "image/x-portable-graymap",
    "png": "image/png",
}
_GRID_UPLOAD_BODY = {
    "required": True,
    "description": "a tar archive (plain or gzip) of nav2 map_server files: one map YAML "
    "and the PGM or PNG image it names, e.g. `tar c map.yaml map.pgm` of map_saver's output",
    "content": {
        media: {"schema": {"type": "string", "format": "binary"}}
        for media in ("application/x-tar", "application/gzip", "application/octet-stream")
    },
}


def _if_match(value: str | None) -> int | None:
    """The revision an ``If-Match`` header names (None without one); 422 for another form."""
    if value is None:
        return None
    m = _REVISION_TAG.fullmatch(value)
    if m is None:
        raise ValueError(
            f"If-Match: must name one grid revision as its ETag gives it (e.g. '\"12\"'), "
            f"got {value[:40]!r}"
        )
    return int(m.group(1))


def _etag(revision: int) -> dict[str, str]:
    return {"ETag": f'"{revision}"'}


@maps.put(
    "/{map_id}/grid",
    response_model=s.GridPublic,
    openapi_extra={"requestBody": _GRID_UPLOAD_BODY},
)
async def upload_grid(
    map_id: s.PathText, request: Request, svc: Service, if_match: IfMatch = None
) -> Response:
    """Store the map's occupancy grid from nav2 map_server files, sent as one tar archive
    (plain or gzip): ``tar c map.yaml map.pgm | curl -X PUT --data-binary @- ...``. The
    YAML's fields (resolution, origin, negate, thresholds, mode) are read as map_server
    reads them; the image is PGM or PNG, at most 4096 cells a side. A map that has a grid
    keeps it unless ``If-Match`` names its revision (409 without, 412 when stale). The
    answer is the grid's fields, with its new revision as ``ETag``."""
    revision = _if_match(if_match)
    if request.headers.get("content-type", "").startswith("multipart/"):
        raise ValueError(
            "grid upload: send one tar archive of the map YAML and its image as the body "
            "(tar c map.yaml map.pgm | curl -X PUT --data-binary @- -H 'Content-Type: "
            "application/x-tar' ...), not a multipart form"
        )
    maps = svc.catalogue
    await run_sync(maps.get_map, map_id)  # 404 before the body is parsed
    body = await request.body()  # bounded by the app's body limit before it is read

    def work() -> GridRecord:
        grid = gridfile.read_grid_archive(body, file="grid upload")
        return maps.put_grid(map_id, GridRecord.from_grid(grid), if_revision=revision)

    out = await run_sync(work)
    return Response(
        content=_grid_public(out).model_dump_json(),
        media_type="application/json",
        headers=_etag(out.revision),
    )


@maps.get(
    "/{map_id}/grid",
    response_class=Response,
    responses={
        200: {
            "description": "the grid as nav2 map_server files (``format``)",
            "content": {media: {} for media in GRID_MEDIA.values()},
        }
    },
)
async def download_grid(
    map_id: s.PathText,
    svc: Service,
    format: Annotated[
        Literal["tar", "yaml", "pgm", "png"],
        Query(
            description="tar: `<map>.yaml` and `<map>.pgm` in one archive; yaml: the YAML "
            "alone (naming `<map>.pgm`); pgm, png: the image alone"
        ),
    ] = "tar",
) -> Response:
    """The map's occupancy grid as nav2 map_server files, written as map_saver writes
    trinary maps (a grid with values between free and occupied in ``raw`` mode, so that
    the cells read back exactly); ``ETag`` is its revision. Save it with
    ``curl -o lab.tar ...`` and ``tar xf lab.tar``."""
    grid = await run_sync(svc.catalogue.grid, map_id)
    name = map_id

    def work() -> bytes:
        g = grid.to_grid()
        if format == "tar":
            return gridfile.grid_archive(g, name)
        image_format = "png" if format == "png" else "pgm"
        image_name = f"{name}.{image_format}"
        text, image = gridfile.encode_grid_file(
            g, image_name, image_format=image_format, lossless=True
        )
        return text.encode() if format == "yaml" else image

    content = await run_sync(work)
    headers = {
        **_etag(grid.revision),
        "Content-Disposition": f'attachment; filename="{name}.{format}"',
    }
    return Response(content=content, media_type=GRID_MEDIA[format], headers=headers)


@maps.delete("/{map_id}/grid", status_code=204)
async def delete_grid(map_id: s.PathText, svc: Service, if_match: IfMatch = None) -> Response:
    """Delete the map's occupancy grid (its landmarks and beacons stay). With ``If-Match``,
    only if that is still the grid's revision (412 otherwise)."""
    await run_sync(svc.catalogue.delete_grid, map_id, if_revision=_if_match(if_match))
    return Response(status_code=204)


# ---------------------------------------------------------------------- beacons
beacons = APIRouter(prefix="/maps/{map_id}/beacons", tags=["beacons"], route_class=StrictJSONRoute)


@beacons.get("", response_model=s.BeaconList)
async def list_beacons(
    map_id: s.PathText,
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
async def create_beacon(map_id: s.PathText, body: s.BeaconCreate, svc: Service) -> s.BeaconPublic:
    record = BeaconRecord(**body.model_dump())
    out = await run_sync(svc.catalogue.create_beacon, map_id, record)
    return _beacon_public(map_id, out)


@beacons.get("/{beacon_id}", response_model=s.BeaconPublic)
async def read_beacon(map_id: s.PathText, beacon_id: s.PathText, svc: Service) -> s.BeaconPublic:
    out = await run_sync(svc.catalogue.beacon, map_id, beacon_id)
    return _beacon_public(map_id, out)


@beacons.patch("/{beacon_id}", response_model=s.BeaconPublic)
async def update_beacon(
    map_id: s.PathText, beacon_id: s.PathText, body: s.BeaconUpdate, svc: Service
) -> s.BeaconPublic:
    changes = body.model_dump(exclude_unset=True)
    out = await run_sync(svc.catalogue.update_beacon, map_id, beacon_id, **changes)
    return _beacon_public(map_id, out)


@beacons.delete("/{beacon_id}", status_code=204)
async def delete_beacon(map_id: s.PathText, beacon_id: s.PathText, svc: Service) -> Response:
    await run_sync(svc.catalogue.delete_beacon, map_id, beacon_id)
    return Response(status_code=204)
