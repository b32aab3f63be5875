"""The REST routes of robots (``/api/v1/robots``: status, pose, trajectory, particles,
map, relocalize) and mapping sessions (``/api/v1/mapping``). Poses are (x, y, θ) in
metres and radians, world frame."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse

from server.api import schemas as s
from server.api.deps import Service, run_sync
from server.api.http import StrictJSONRoute
from server.service.mapping import MappingStatus
from server.service.service import RobotStatus, UnknownRobot
from server.service.session import Snapshot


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
