"""The REST routes of robots (``/api/v1/robots``: status, pose, trajectory, particles,
map, relocalize) and mapping sessions (``/api/v1/mapping``). Poses are (x, y, θ) in
metres and radians, world frame.

Any instance of a cluster answers any of them (:mod:`server.api.fleet`). Reads of a
robot's status and pose on an instance that does not own it come from the newest pose
report its owner published on the bus (``shard`` says which instance localizes it;
``counters`` is then empty); a robot whose owner has published nothing is 404. Every
command, and the reads only the owner holds (trajectory, particles, mapping status), runs
on the owner: forwarded over the bus when it is another instance, its reply unchanged."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse
from pydantic import Field, ValidationError

from server.api import schemas as s
from server.api.deps import Service
from server.api.fleet import Fleet, Op, execute, run_command
from server.api.http import StrictJSONRoute
from server.protocol.messages import PoseReport
from server.service.fleet import FleetDirectory, RemotePose, Reply, remote_pose
from server.service.mapping import MappingStatus
from server.service.service import LocalizationService, RobotStatus, UnknownRobot
from server.service.session import Snapshot


def pose_public(
    snap: Snapshot | RemotePose, shard: str | None = None, epoch: int | None = None
) -> s.PosePublic:
    """The REST pose of a snapshot (or of another instance's estimate): its best mode's
    mean, the covariance covering the belief, and every mode."""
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
        shard=shard,
        epoch=epoch,
        modes=[
            s.ModePublic(
                x=float(m.mean[0]),
                y=float(m.mean[1]),
                theta=float(m.mean[2]),
                covariance=np.asarray(m.cov).tolist(),
                weight=m.weight,
            )
            for m in snap.modes
        ],
    )


def report_pose(rep: PoseReport) -> s.PosePublic:
    """The REST pose of a bus pose report (another instance's estimate)."""
    pose = remote_pose(rep)
    return pose_public(pose, pose.shard or None, pose.epoch)


# ---------------------------------------------------------------------- robots
robots = APIRouter(prefix="/robots", tags=["robots"], route_class=StrictJSONRoute)


def _robot_public(st: RobotStatus, shard: str | None = None) -> s.RobotPublic:
    return s.RobotPublic(
        robot_id=st.robot_id,
        online=st.online,
        map_id=st.map_id,
        health=st.health,  # type: ignore[arg-type]
        last_seen=st.last_seen,
        counters=st.counters,
        pose=None if st.pose is None else pose_public(st.pose, shard),
        unbound_reason=st.unbound_reason,
        shard=shard,
    )


def _report_public(rep: PoseReport, fleet: FleetDirectory) -> s.RobotPublic:
    """A robot another instance localizes, from its newest pose report: online while
    the instance that published it is a live member."""
    return s.RobotPublic(
        robot_id=rep.robot_id,
        online=bool(rep.shard) and fleet.alive(rep.shard),
        map_id=rep.map_id,
        health=rep.health,  # type: ignore[arg-type]
        last_seen=rep.server_time,
        counters={},
        pose=report_pose(rep),
        shard=rep.shard or None,
    )


def _status(svc: LocalizationService, fleet: FleetDirectory, robot_id: str) -> s.RobotPublic:
    """The robot as this instance knows it: its own session when it owns the robot, else
    (or before its session exists) the newest pose report on the bus; ``UnknownRobot``
    when neither."""
    own = fleet.owner(robot_id)
    if own.local:
        try:
            return _robot_public(svc.robot(robot_id), own.instance)
        except UnknownRobot:
            if (rep := fleet.report(robot_id)) is None:
                raise
            return _report_public(rep, fleet)
    rep = fleet.report(robot_id)
    if rep is None:
        raise UnknownRobot(
            f"robot {robot_id!r} is not known: its owner, instance {own.instance!r}, has "
            "published no pose of it"
        )
    return _report_public(rep, fleet)


@robots.get("", response_model=s.RobotList)
async def list_robots(
    svc: Service,
    fleet: Fleet,
    limit: Annotated[int, Query(ge=1, le=1000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> s.RobotList:
    """Every robot of the fleet: this instance's own, and those of the other instances
    seen on the bus (``shard`` says which instance localizes each)."""
    ids = sorted(set(svc.robot_ids()) | set(fleet.remote_robots()))
    items = []
    for rid in ids[offset : offset + limit]:
        try:
            items.append(_status(svc, fleet, rid))
        except UnknownRobot:  # forgotten meanwhile
            continue
        except ValidationError as err:  # one robot's bad report never fails the list
            svc.reject("bad_pose_report", "unconvertible", f"robot {rid!r}: {str(err)[:200]}")
    return s.RobotList(items=items, total=len(ids), limit=limit, offset=offset)


@robots.get("/{robot_id}", response_model=s.RobotPublic)
async def read_robot(robot_id: str, svc: Service, fleet: Fleet) -> s.RobotPublic:
    return _status(svc, fleet, robot_id)


@robots.get("/{robot_id}/pose", response_model=s.PosePublic)
async def read_pose(robot_id: str, svc: Service, fleet: Fleet) -> s.PosePublic | JSONResponse:
    own = fleet.owner(robot_id)
    snap = None
    if own.local:
        try:
            snap = svc.pose(robot_id)
        except UnknownRobot:
            if fleet.report(robot_id) is None:
                raise
    if snap is not None:
        return pose_public(snap, own.instance)
    rep = fleet.report(robot_id)
    if rep is not None:
        return report_pose(rep)
    if not own.local:
        raise UnknownRobot(
            f"robot {robot_id!r} is not known: its owner, instance {own.instance!r}, has "
            "published no pose of it"
        )
    return JSONResponse(
        status_code=404, content={"detail": f"robot {robot_id!r} has no estimate yet"}
    )


class TrajectoryQuery(s.Strict):
    """The trajectory read's arguments (its query parameters, checked again on the owner)."""

    since: Annotated[float, Field(allow_inf_nan=False)] = -1e300
    limit: Annotated[int, Field(ge=1, le=100_000)] = 10_000


class ParticlesQuery(s.Strict):
    """The particles read's argument (its query parameter, checked again on the owner)."""

    n: Annotated[int, Field(ge=1, le=10_000)] = 500


def _trajectory(svc: LocalizationService, robot_id: str, q: TrajectoryQuery) -> s.TrajectoryPublic:
    points = svc.trajectory(robot_id, q.since)[-q.limit :]
    return s.TrajectoryPublic(robot_id=robot_id, points=[list(p) for p in points])


def _particles(svc: LocalizationService, robot_id: str, q: ParticlesQuery) -> s.ParticlesPublic:
    n = q.n
    snap = svc.pose(robot_id)
    if snap is None:
        return s.ParticlesPublic(robot_id=robot_id, particles=[])
    p = snap.particles
    step = max(1, len(p) // n)
    return s.ParticlesPublic(robot_id=robot_id, particles=np.asarray(p[::step][:n]).tolist())


@robots.get("/{robot_id}/trajectory", response_model=s.TrajectoryPublic)
async def read_trajectory(
    robot_id: str,
    svc: Service,
    fleet: Fleet,
    since: Annotated[float, Query(description="robot time (s); only later points")] = -1e300,
    limit: Annotated[int, Query(ge=1, le=100_000)] = 10_000,
) -> Any:
    """The robot's estimated path (from its owner, wherever the call came in)."""
    q = TrajectoryQuery(since=since, limit=limit)
    return await run_command(COMMANDS, svc, fleet, robot_id, "trajectory", q)


@robots.get("/{robot_id}/particles", response_model=s.ParticlesPublic)
async def read_particles(
    robot_id: str, svc: Service, fleet: Fleet, n: Annotated[int, Query(ge=1, le=10_000)] = 500
) -> Any:
    """A subsample of the robot's particles (from its owner, wherever the call came in)."""
    return await run_command(COMMANDS, svc, fleet, robot_id, "particles", ParticlesQuery(n=n))


def _set_map(svc: LocalizationService, robot_id: str, body: s.RobotMapSet) -> s.RobotPublic:
    svc.set_robot_map(robot_id, body.map_id)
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


@robots.put("/{robot_id}/map", response_model=s.RobotPublic)
async def set_robot_map(robot_id: str, body: s.RobotMapSet, svc: Service, fleet: Fleet) -> Any:
    return await run_command(COMMANDS, svc, fleet, robot_id, "set_map", body)


def _relocalize(svc: LocalizationService, robot_id: str, body: s.Relocalize) -> dict[str, str]:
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
    svc.relocalize(
        robot_id, body.mode, center=center, radius=radius, polygon=polygon, pose=pose, cov=cov
    )
    return {"status": "relocalizing", "mode": body.mode}


@robots.post("/{robot_id}/relocalize", status_code=202)
async def relocalize(robot_id: str, body: s.Relocalize, svc: Service, fleet: Fleet) -> Any:
    return await run_command(COMMANDS, svc, fleet, robot_id, "relocalize", body)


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


def _start_mapping(
    svc: LocalizationService, robot_id: str, body: s.MappingStart
) -> s.MappingPublic:
    if body.robot_id != robot_id:  # a forwarded body names its own robot
        raise ValueError(f"robot_id: {body.robot_id!r} is not the command's robot {robot_id!r}")
    pose = (body.start_pose[0], body.start_pose[1], body.start_pose[2])
    return _mapping_public(
        svc.start_mapping(robot_id, body.map_id, start_pose=pose, name=body.name)
    )


@mapping.post("", response_model=s.MappingPublic, status_code=201)
async def start_mapping(body: s.MappingStart, svc: Service, fleet: Fleet) -> Any:
    """Start EKF-SLAM on a live robot's stream into a new or an existing map.

    A new ``map_id`` is created empty; the response's ``map_existed`` says whether the
    map was there already and ``map_landmarks`` how many landmarks it holds. Finishing
    into a map that has landmarks then needs ``{"existing": "merge"}`` or
    ``{"existing": "replace"}`` (see ``POST /mapping/{robot_id}/finish``)."""
    return await run_command(COMMANDS, svc, fleet, body.robot_id, "start_mapping", body)


@mapping.get("/{robot_id}", response_model=s.MappingPublic)
async def read_mapping(robot_id: str, svc: Service, fleet: Fleet) -> Any:
    return await run_command(COMMANDS, svc, fleet, robot_id, "mapping_status", None)


def _finish(
    svc: LocalizationService, robot_id: str, body: s.MappingFinish | None
) -> s.MappingPublic:
    existing = None if body is None else body.existing
    return _mapping_public(svc.finish_mapping(robot_id, save=True, existing=existing))


@mapping.post("/{robot_id}/finish", response_model=s.MappingPublic)
async def finish_mapping(
    robot_id: str, svc: Service, fleet: Fleet, body: s.MappingFinish | None = None
) -> Any:
    """Stop mapping and store the confirmed landmarks into the map.

    Into a new or empty map, no body is needed. A map that already has landmarks is
    never overwritten silently: without a body saying what to do, the call is refused
    with 409 (the detail says how many landmarks the map has) and the session keeps
    running. ``{"existing": "merge"}`` keeps the map's landmarks, fuses those the session
    saw again and adds its new ones; ``{"existing": "replace"}`` stores only the
    session's. The response's ``existing``, ``matched``, ``added``, ``kept`` and
    ``map_landmarks`` say what was stored.
    """
    return await run_command(COMMANDS, svc, fleet, robot_id, "finish_mapping", body)


@mapping.delete("/{robot_id}", response_model=s.MappingPublic)
async def cancel_mapping(robot_id: str, svc: Service, fleet: Fleet) -> Any:
    return await run_command(COMMANDS, svc, fleet, robot_id, "cancel_mapping", None)


# ---------------------------------------------------------------------- commands
COMMANDS: dict[str, Op] = {
    "relocalize": Op(s.Relocalize, _relocalize, 202),
    "set_map": Op(s.RobotMapSet, _set_map),
    "start_mapping": Op(s.MappingStart, _start_mapping, 201),
    "finish_mapping": Op(s.MappingFinish, _finish, optional=True),
    "cancel_mapping": Op(
        None, lambda svc, rid, _: _mapping_public(svc.finish_mapping(rid, save=False))
    ),
    "mapping_status": Op(None, lambda svc, rid, _: _mapping_public(svc.mapping_status(rid))),
    "trajectory": Op(TrajectoryQuery, _trajectory),
    "particles": Op(ParticlesQuery, _particles),
}
"""Every robot command by name (:data:`server.service.fleet.COMMAND_OPS`), run by its
REST route on the owner and by :func:`execute_command` for a forwarded one."""


def execute_command(service: LocalizationService, robot_id: str, op: str, body: bytes) -> Reply:
    """A command forwarded from another instance, run here (see
    :func:`server.api.fleet.execute`)."""
    return execute(COMMANDS, service, robot_id, op, body)
