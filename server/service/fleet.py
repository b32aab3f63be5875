"""The fleet directory: which instance owns a robot, the newest pose report of a robot
another instance localizes, and a way to run a robot command on its owner.

The REST API and the viewer consult a :class:`FleetDirectory` instead of the bus (the
service layer knows nothing of Zenoh). Alone (no shards, no bus, the unit tests) it is
:class:`LocalFleet`: every robot is this instance's, which is exactly the behaviour of a
server without shards. With shards, :class:`server.bus.forward.BusFleet` answers from the
bus (:class:`server.bus.shards.Shards`) and forwards commands over a Zenoh query.
:class:`FleetHandle` lets the composition root hand the API a directory before the bus
has connected (local until then).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Protocol

from server.core.modes import Mode
from server.core.types import FloatArray
from server.protocol.messages import PoseReport, f64_array

COMMAND_OPS = (
    "relocalize",
    "set_map",
    "start_mapping",
    "finish_mapping",
    "cancel_mapping",
    "mapping_status",
    "trajectory",
    "particles",
)
"""The robot commands an instance runs for another (the REST routes' names for them)."""


@dataclass(frozen=True)
class Owner:
    """Who localizes a robot: this instance (``local``), or the instance ``instance``."""

    local: bool
    instance: str | None = None
    """The owner's instance name (None alone: no shards)."""


@dataclass(frozen=True)
class RemotePose:
    """The newest estimate of a robot another instance localizes, as its pose report
    carried it: what this instance knows of that robot (no particles, no mapping session).

    ``mean``: (3,) x, y, θ (m, rad, world frame) of the best mode; ``cov``: (3, 3) the
    covariance covering every mode; ``modes``: the belief's hypotheses (none for a report
    without them); ``shard`` and ``epoch``: the instance that made it, at which ownership
    epoch. ``t`` is the robot time, ``server_time`` the owner's wall clock (Unix s).
    """

    robot_id: str
    seq: int
    t: float
    server_time: float
    mean: FloatArray
    cov: FloatArray
    position_std: float
    heading_std: float
    health: str
    n_particles: int
    map_id: str
    modes: tuple[Mode, ...]
    shard: str
    epoch: int


def remote_pose(report: PoseReport) -> RemotePose:
    """The estimate in another instance's (decoded, validated) pose report: the one
    report→pose conversion of the REST reads, the bridge's hand-over and the viewer.

    Args:
        report: The report, as :func:`server.protocol.messages.decode` returned it.
    """
    return RemotePose(
        robot_id=report.robot_id,
        seq=report.seq,
        t=report.t,
        server_time=report.server_time,
        mean=f64_array("mean", report.mean),
        cov=f64_array("cov", report.cov).reshape(3, 3),
        position_std=report.position_std,
        heading_std=report.heading_std,
        health=report.health,
        n_particles=report.n_particles,
        map_id=report.map_id,
        modes=tuple(
            Mode(
                mean=f64_array(f"modes[{k}].mean", m.mean),
                cov=f64_array(f"modes[{k}].cov", m.cov).reshape(3, 3),
                weight=float(m.weight),
            )
            for k, m in enumerate(report.modes)
        ),
        shard=report.shard,
        epoch=report.epoch,
    )


@dataclass(frozen=True)
class Reply:
    """What a robot command answered: the HTTP status and its JSON body (``{"detail":
    ...}`` for an error), unchanged from the instance that ran it."""

    status: int
    body: Any


class FleetDirectory(Protocol):
    """The robots of the fleet as this instance sees them (thread-safe)."""

    def owner(self, robot_id: str) -> Owner:
        """The robot's owner under the live members (every id has one)."""
        ...

    def report(self, robot_id: str) -> PoseReport | None:
        """The newest pose report of ``robot_id`` seen on the bus (None: none seen)."""
        ...

    def remote_robots(self) -> list[str]:
        """The robots another instance owns whose pose reports were seen here, sorted."""
        ...

    def alive(self, instance: str) -> bool:
        """Whether ``instance`` is a live member of the cluster."""
        ...

    def forward(self, robot_id: str, op: str, body: bytes) -> Reply:
        """Run robot command ``op`` (JSON ``body``, its REST body) on the robot's owner.

        Args:
            robot_id: the robot the command is about.
            op: one of :data:`COMMAND_OPS`.
            body: the command's arguments as JSON (what its REST route takes).

        Returns:
            The owner's reply; 503 (no owner alive, or the robot moving meanwhile) or 504
            (the owner did not answer in time) with a detail naming the owner.
        """
        ...


class LocalFleet:
    """The directory of an instance alone: every robot is its own, nothing is remote."""

    def owner(self, robot_id: str) -> Owner:
        return Owner(local=True)

    def report(self, robot_id: str) -> PoseReport | None:
        return None

    def remote_robots(self) -> list[str]:
        return []

    def alive(self, instance: str) -> bool:
        return False

    def forward(self, robot_id: str, op: str, body: bytes) -> Reply:
        return Reply(503, {"detail": f"robot {robot_id!r}: no other instance to forward to"})


class FleetHandle:
    """A directory that is :class:`LocalFleet` until :meth:`attach` gives it the bus's
    (the server's bus connects in the background, after the API is built)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._inner: FleetDirectory = LocalFleet()

    def attach(self, directory: FleetDirectory) -> None:
        with self._lock:
            self._inner = directory

    def detach(self) -> None:
        with self._lock:
            self._inner = LocalFleet()

    def _get(self) -> FleetDirectory:
        with self._lock:
            return self._inner

    def owner(self, robot_id: str) -> Owner:
        return self._get().owner(robot_id)

    def report(self, robot_id: str) -> PoseReport | None:
        return self._get().report(robot_id)

    def remote_robots(self) -> list[str]:
        return self._get().remote_robots()

    def alive(self, instance: str) -> bool:
        return self._get().alive(instance)

    def forward(self, robot_id: str, op: str, body: bytes) -> Reply:
        return self._get().forward(robot_id, op, body)


def robots_on(fleet: FleetDirectory, map_id: str) -> list[str]:
    """The robots another instance localizes on ``map_id``, by their newest pose reports
    (those silent past the directory's forgetting time are not counted), sorted."""
    return sorted(
        r
        for r in fleet.remote_robots()
        if (rep := fleet.report(r)) is not None and rep.map_id == map_id
    )
