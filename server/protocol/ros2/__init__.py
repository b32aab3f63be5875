"""ROS 2 over rmw_zenoh: the wire contract of :mod:`server.bus.ros2` (issue 16).

Modules: :mod:`.interfaces` (the type store: Jazzy's standard types, nav2_msgs'
particle cloud and the project's ``beaconloc_msgs`` from their ``.msg`` texts),
:mod:`.typehash` (RIHS01 type hashes, REP-2011, computed from the type descriptions),
:mod:`.cdr` (CDR payloads), :mod:`.wire` (rmw_zenoh key expressions, liveliness tokens,
QoS strings, attachments), :mod:`.convert` (ROS messages ↔ BeaconLoc's),
:mod:`.odometry` (odometry poses → increments aligned with the reading stamps).

Depends on the standard library, numpy, rosbags and :mod:`server.protocol`; not on zenoh
and not on the estimation core.
"""
