"""The REST routes of the ROS 2 adapter (``/api/v1/ros2``): the robot namespaces it
serves, listed, added and removed at runtime (:class:`~server.bus.ros2.Ros2Adapter`).

A namespace is checked as the settings check ``BEACONLOC_ROS2_NAMESPACES``
(:func:`~server.protocol.ros2.wire.check_robot_namespace`). Namespaces added here last
until the server stops (the settings name those served from the start). Without the
adapter (``BEACONLOC_ROS2`` off, or the bus not connected yet) every route answers 409
saying so.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response

from server.api import schemas as s
from server.api.deps import run_sync
from server.api.http import StrictJSONRoute
from server.bus.ros2 import (
    SUPPORTED_RMW_ZENOH,
    NamespaceConflict,
    NamespaceNotServed,
    Ros2Adapter,
)
from server.protocol import bounds as b
from server.protocol.ros2.wire import check_robot_namespace

Ros2Source = Callable[[], "Ros2Adapter | str"]
"""What ``create_app`` is given: the running adapter, or why there is none."""

ADAPTER_OFF = (
    "the ROS 2 adapter is off: start the server with BEACONLOC_ROS2=true (or with "
    "BEACONLOC_ROS2_NAMESPACES set) to serve ROS 2 robots"
)


def get_adapter(request: Request) -> Ros2Adapter:
    """The running adapter, or HTTPException 409 saying why there is none. Called in the
    routes' bodies (not as a dependency), so that a bad request is a 422 either way."""
    source: Ros2Source = request.app.state.ros2
    adapter = source()
    if isinstance(adapter, str):
        raise HTTPException(status_code=409, detail=adapter)
    return adapter


NamespacePath = Annotated[
    str,
    Path(
        max_length=b.MAX_ROS2_NAMESPACE_CHARS,
        description="the robot's ROS namespace without its leading '/', e.g. 'robot1' or "
        "'fleet/r1' (for /fleet/r1)",
    ),
]

ros2 = APIRouter(prefix="/ros2", tags=["ros2"], route_class=StrictJSONRoute)


def _listing(adapter: Ros2Adapter, limit: int, offset: int) -> s.Ros2NamespaceList:
    served = list(adapter.namespaces.items())
    items = [s.Ros2Namespace(namespace=ns, robot_id=rid) for ns, rid in served]
    return s.Ros2NamespaceList(
        items=items[offset : offset + limit],
        total=len(items),
        limit=limit,
        offset=offset,
        domain_id=adapter.config.domain_id,
        node_name=adapter.config.node_name,
        rmw_zenoh=SUPPORTED_RMW_ZENOH,
        older_peers=dict(adapter.older_peers),
        laser_scans_received=adapter.laser_scans,
        scan_pose_from_tf=adapter.scan_pose_from_tf,
        scan_pose_from_setting=adapter.scan_pose_from_setting,
    )


@ros2.get("/namespaces", response_model=s.Ros2NamespaceList)
async def list_namespaces(
    request: Request,
    limit: Annotated[int, Query(ge=1, le=1000)] = 1000,
    offset: Annotated[int, Query(ge=0, le=2**31)] = 0,
) -> s.Ros2NamespaceList:
    """The robot namespaces the ROS 2 adapter serves, in the order they were added."""
    return _listing(get_adapter(request), limit, offset)


@ros2.put("/namespaces/{namespace:path}", response_model=s.Ros2Namespace, status_code=201)
async def add_namespace(
    namespace: NamespacePath, request: Request, response: Response
) -> s.Ros2Namespace:
    """Serve the robot of a namespace from now on: subscribe to its ``odom``,
    ``landmarks``, ``beacons``, ``initialpose``, ``scan``, ``tf`` and ``tf_static``,
    publish its ``amcl_pose``, ``particle_cloud`` and ``map → odom``, and show them in the
    ROS graph.

    Args:
        namespace: the robot's ROS namespace (path), e.g. ``robot1`` for ``/robot1``;
            ROS name chunks, at most ``MAX_ROS2_NAMESPACE_CHARS`` characters, its robot
            id (the chunks joined by ``_``) a valid id (422 otherwise).

    Returns:
        ``{"namespace": "/robot1", "robot_id": "robot1"}``: 201 when added, 200 when it
        was served already (PUT is idempotent); 409 when another namespace has the same
        robot id, or when the adapter serves ``max_namespaces`` already.
    """
    adapter = get_adapter(request)
    ns = check_robot_namespace(namespace)
    served = adapter.namespaces
    if ns in served:
        response.status_code = 200
        return s.Ros2Namespace(namespace=ns, robot_id=served[ns])
    try:
        rid = await run_sync(adapter.add_namespace, ns)
    except NamespaceConflict as err:
        raise HTTPException(status_code=409, detail=str(err)) from None
    return s.Ros2Namespace(namespace=ns, robot_id=rid)


@ros2.delete("/namespaces/{namespace:path}", response_model=s.Ros2Namespace)
async def remove_namespace(namespace: NamespacePath, request: Request) -> s.Ros2Namespace:
    """Stop serving the robot of a namespace: its subscriptions and graph tokens are
    undeclared. The service keeps the robot (its map, its last estimate).

    Args:
        namespace: as for ``PUT`` (``robot1`` for ``/robot1``).

    Returns:
        The namespace removed and its robot id; 404 when it is not served.
    """
    adapter = get_adapter(request)
    ns = check_robot_namespace(namespace)
    try:
        rid = await run_sync(adapter.remove_namespace, ns)
    except NamespaceNotServed as err:
        raise HTTPException(status_code=404, detail=str(err)) from None
    return s.Ros2Namespace(namespace=ns, robot_id=rid)
