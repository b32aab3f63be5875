"""Scenarios as rosbag2 bags (MCAP or SQLite) and back, with rosbags.

A bag written by :func:`write_bag` holds, one message per step at the step's stamp:

==========================  =========================================  ===================
topic                       type                                       content
==========================  =========================================  ===================
``/odom``                   ``nav_msgs/msg/Odometry``                  the odometry pose
                                                                       (``odom`` frame),
                                                                       the increments
                                                                       integrated
``/landmarks``              ``beaconloc_msgs/msg/LandmarkReadings``    the step's readings
``/beacons``                ``beaconloc_msgs/msg/BeaconDetections``    its detections
``/truth``                  ``geometry_msgs/msg/PoseStamped``          the true pose (map)
``/beaconloc/scenario``     ``std_msgs/msg/String``                    once: the static
                                                                       parts as JSON (dt,
                                                                       room, sensor, noise,
                                                                       landmarks, beacons,
                                                                       meta)
==========================  =========================================  ===================

:func:`read_bag` turns a bag into a scenario: one step per message of the landmarks topic
(its header stamp), the odometry pose interpolated at each step's stamp and differenced
into increments (:mod:`.odometry`'s interpolation), each beacon message filed at the step
nearest its stamp (within half a step; others are counted as dropped), the truth pose (a
``PoseStamped``, ``PoseWithCovarianceStamped`` or ``Odometry``) interpolated at the steps.
The static parts come from the bag's ``/beaconloc/scenario`` message, or from ``like`` (a
scenario of the same place, e.g. one whose landmarks were surveyed).
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from server.protocol.scenario import (
    BeaconDetections,
    Beacons,
    GroundTruth,
    Landmarks,
    Observations,
    OdometrySpec,
    Scenario,
    SensorSpec,
)

from . import cdr, convert
from . import interfaces as it
from .typehash import type_hash

ODOM_TOPIC: Final = "/odom"
LANDMARKS_TOPIC: Final = "/landmarks"
BEACONS_TOPIC: Final = "/beacons"
TRUTH_TOPIC: Final = "/truth"
STATIC_TOPIC: Final = "/beaconloc/scenario"
STRING: Final = "std_msgs/msg/String"
POSE_STAMPED: Final = "geometry_msgs/msg/PoseStamped"
STORAGES: Final = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
TRUTH_TYPES: Final = (POSE_STAMPED, it.POSE_WITH_COVARIANCE_STAMPED, it.ODOMETRY)


class BagError(ValueError):
    """A bag that cannot become a scenario (a topic missing, of the wrong type, ...)."""


# --------------------------------------------------------------------------- static parts


def static_doc(s: Scenario) -> dict[str, Any]:
    """The static parts of a scenario as JSON-able data (NaN z as null)."""
    lm, bc = s.landmarks, s.beacons
    return {
        "dt": s.dt,
        "room": list(s.room),
        "sensor": s.sensor.__dict__,
        "odometry": s.odometry_noise.__dict__,
        "meta": s.meta,
        "landmarks": {
            "ids": [int(i) for i in lm.ids],
            "xyz": [[None if math.isnan(v) else float(v) for v in row] for row in lm.xyz],
            "appearance": None if lm.appearance is None else [int(a) for a in lm.appearance],
        },
        "beacons": {
            "ids": list(bc.ids),
            "xy": [[float(v) for v in row] for row in bc.xy],
            "radius": [float(r) for r in bc.radius],
            "kind": list(bc.kind),
        },
    }


def _from_static(doc: dict[str, Any], n_steps: int) -> Scenario:
    lm, bc = doc["landmarks"], doc["beacons"]
    xyz = np.array(
        [[math.nan if v is None else v for v in row] for row in lm["xyz"]], dtype=np.float64
    ).reshape(-1, 3)
    return Scenario(
        dt=float(doc["dt"]),
        n_steps=n_steps,
        room=tuple(doc["room"]),
        sensor=SensorSpec(**doc["sensor"]),
        odometry_noise=OdometrySpec(**doc["odometry"]),
        landmarks=Landmarks(
            ids=np.array(lm["ids"], dtype=np.int64),
            xyz=xyz,
            appearance=None
            if lm["appearance"] is None
            else np.array(lm["appearance"], dtype=np.int64),
        ),
        beacons=Beacons(
            ids=tuple(bc["ids"]),
            xy=np.array(bc["xy"], dtype=np.float64).reshape(-1, 2),
            radius=np.array(bc["radius"], dtype=np.float64),
            kind=tuple(bc["kind"]),
        ),
        odometry=np.zeros((n_steps, 3)),
        observations=Observations(
            step=np.zeros(0, np.int64),
            landmark_id=np.zeros(0, np.int64),
            range=np.zeros(0),
            bearing=np.zeros(0),
        ),
        detections=BeaconDetections(step=np.zeros(0, np.int64), beacon_id=(), rssi=np.zeros(0)),
        meta=dict(doc.get("meta", {})),
    )


# --------------------------------------------------------------------------- writing


def step_stamps(s: Scenario) -> np.ndarray:
    """The stamps (s) of a scenario's steps: its ground truth's times when it has them
    (and they increase), else ``k · dt``."""
    gt = s.groundtruth
    if gt is not None and len(gt.t) == s.n_steps and (np.diff(gt.t) > 0).all() and gt.t[0] >= 0:
        return np.asarray(gt.t, dtype=np.float64)
    return np.arange(s.n_steps, dtype=np.float64) * s.dt


def write_bag(scenario: Scenario, path: str | Path, *, storage: str = "mcap") -> int:
    """Write ``scenario`` as a rosbag2 bag directory at ``path`` (which must not exist).

    Args:
        scenario: the scenario (odometry (n, 3) increments; readings; detections; truth).
        path: the bag directory to create.
        storage: ``"mcap"`` or ``"sqlite3"``.

    Returns:
        The number of messages written.
    """
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {', '.join(STORAGES)}, got {storage!r}")
    store = it.typestore()
    stamps = step_stamps(scenario)
    obs, det, gt = scenario.observations, scenario.detections, scenario.groundtruth
    obs_at = _rows_by_step(obs.step, scenario.n_steps)
    det_at = _rows_by_step(det.step, scenario.n_steps)
    count = 0
    with Writer(Path(path), version=9, storage_plugin=STORAGES[storage]) as writer:

        def connection(topic: str, type_name: str) -> Any:
            return writer.add_connection(topic, type_name, typestore=store)

        odom_c = connection(ODOM_TOPIC, it.ODOMETRY)
        lm_c = connection(LANDMARKS_TOPIC, it.LANDMARK_READINGS)
        bc_c = connection(BEACONS_TOPIC, it.BEACON_DETECTIONS)
        truth_c = connection(TRUTH_TOPIC, POSE_STAMPED) if gt is not None else None
        static_c = connection(STATIC_TOPIC, STRING)
        text = json.dumps(static_doc(scenario), allow_nan=False)
        first_ns = round(float(stamps[0]) * 1e9) if len(stamps) else 0
        static = cdr.msg_class(STRING)(data=text)
        writer.write(static_c, first_ns, cdr.encode(static, STRING))
        count += 1
        pose = (0.0, 0.0, 0.0)
        for k in range(scenario.n_steps):
            t = float(stamps[k])
            ns = round(t * 1e9)
            pose = convert.compose(pose, tuple(float(v) for v in scenario.odometry[k]))
            odom = convert.odometry_msg(t, "odom", "base_link", pose)
            writer.write(odom_c, ns, cdr.encode(odom, it.ODOMETRY))
            rows = obs_at[k]
            readings = convert.landmark_readings_msg(
                t, "base_link", obs.landmark_id[rows], obs.range[rows], obs.bearing[rows]
            )
            writer.write(lm_c, ns, cdr.encode(readings, it.LANDMARK_READINGS))
            rows = det_at[k]
            beacons = convert.beacon_detections_msg(
                t, "base_link", [det.beacon_id[i] for i in rows], det.rssi[rows]
            )
            writer.write(bc_c, ns, cdr.encode(beacons, it.BEACON_DETECTIONS))
            count += 3
            if truth_c is not None and gt is not None:
                truth = cdr.msg_class(POSE_STAMPED)(
                    header=convert.header(t, "map"), pose=convert.pose_msg(*gt.poses[k])
                )
                writer.write(truth_c, ns, cdr.encode(truth, POSE_STAMPED))
                count += 1
    return count


def _rows_by_step(steps: np.ndarray, n: int) -> list[np.ndarray]:
    order = np.argsort(steps, kind="stable")
    bounds = np.searchsorted(steps[order], np.arange(n + 1))
    return [order[bounds[k] : bounds[k + 1]] for k in range(n)]


# --------------------------------------------------------------------------- reading


@dataclass(frozen=True)
class BagReport:
    """What :func:`read_bag` made of a bag."""

    steps: int
    odometry_messages: int
    beacon_messages: int
    beacon_messages_dropped: int
    truth_messages: int
    static_from: str

    def summary(self) -> str:
        return (
            f"{self.steps} steps, {self.odometry_messages} odometry messages, "
            f"{self.beacon_messages} beacon messages ({self.beacon_messages_dropped} not "
            f"at a step), {self.truth_messages} truth messages; static parts from "
            f"{self.static_from}"
        )


def _stamp(msg: Any) -> float:
    return convert.stamp_seconds(msg.header.stamp)


def _truth_pose(msg: Any, type_name: str) -> tuple[float, float, float]:
    if type_name == POSE_STAMPED:
        return convert.planar(msg.pose)
    return convert.planar(msg.pose.pose)  # PoseWithCovarianceStamped, Odometry


def _pose_at(times: Sequence[float], poses: Sequence[Any], t: float) -> tuple[float, ...]:
    """The pose at ``t`` interpolated between the samples around it (held at the ends)."""
    i = bisect.bisect_left(times, t)
    if i <= 0:
        return tuple(poses[0])
    if i >= len(times):
        return tuple(poses[-1])
    t0, t1 = times[i - 1], times[i]
    f = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
    return convert.interpolate(poses[i - 1], poses[i], f)


def read_bag(
    path: str | Path,
    *,
    odom_topic: str = ODOM_TOPIC,
    landmarks_topic: str = LANDMARKS_TOPIC,
    beacons_topic: str | None = BEACONS_TOPIC,
    truth_topic: str | None = TRUTH_TOPIC,
    like: Scenario | None = None,
) -> tuple[Scenario, BagReport]:
    """The scenario of a rosbag2 bag (see the module).

    Args:
        path: the bag directory (MCAP or SQLite; rosbags reads either).
        odom_topic: ``nav_msgs/msg/Odometry``.
        landmarks_topic: ``beaconloc_msgs/msg/LandmarkReadings`` (one step each).
        beacons_topic: ``beaconloc_msgs/msg/BeaconDetections``; None or absent: none.
        truth_topic: a pose topic (see the module); None or absent: no ground truth.
        like: the scenario to take the static parts from when the bag has no
            ``/beaconloc/scenario`` message.

    Returns:
        ``(scenario, report)``. BagError when a required topic is missing or mistyped.
    """
    roles = [t for t in (odom_topic, landmarks_topic, beacons_topic, truth_topic) if t]
    if len(set(roles)) != len(roles):
        raise BagError(f"one topic named for two roles: {roles}")
    wanted: dict[str, tuple[str, ...]] = {
        odom_topic: (it.ODOMETRY,),
        landmarks_topic: (it.LANDMARK_READINGS,),
    }
    if beacons_topic:
        wanted[beacons_topic] = (it.BEACON_DETECTIONS,)
    if truth_topic:
        wanted[truth_topic] = TRUTH_TYPES
    wanted.setdefault(STATIC_TOPIC, (STRING,))
    got: dict[str, list[Any]] = {topic: [] for topic in wanted}
    types: dict[str, str] = {}
    try:
        reader = Reader(Path(path))
    except Exception as err:  # rosbags raises its own errors for a missing/bad bag
        raise BagError(f"{path}: {err}") from None
    with reader:
        conns = []
        for c in reader.connections:
            if c.topic not in wanted:
                continue
            if c.msgtype not in wanted[c.topic]:
                raise BagError(
                    f"topic {c.topic} is {c.msgtype}, expected {' or '.join(wanted[c.topic])}"
                )
            if c.msgtype in (it.LANDMARK_READINGS, it.BEACON_DETECTIONS):
                digest = getattr(c, "digest", None) or ""
                if digest.startswith("RIHS01_") and digest != type_hash(c.msgtype):
                    raise BagError(f"topic {c.topic}: {c.msgtype} of another definition")
            types[c.topic] = c.msgtype
            conns.append(c)
        # (no connections would mean every message to rosbags)
        for c, _ns, raw in reader.messages(connections=conns) if conns else ():
            got[c.topic].append(cdr.decode(raw, c.msgtype))
    for topic in (odom_topic, landmarks_topic):
        if not got[topic]:
            raise BagError(f"the bag has no messages on {topic}")
    if got[STATIC_TOPIC]:
        doc = json.loads(got[STATIC_TOPIC][0].data)
        static_from = f"the bag's {STATIC_TOPIC}"
    elif like is not None:
        doc = static_doc(like)
        static_from = "the scenario given"
    else:
        raise BagError(
            f"the bag has no {STATIC_TOPIC} message: give a scenario of the same place for "
            "its landmarks, beacons and sensor"
        )
    readings = sorted(got[landmarks_topic], key=_stamp)
    stamps = [_stamp(m) for m in readings]
    n = len(readings)
    odom = sorted(got[odom_topic], key=_stamp)
    o_t = [_stamp(m) for m in odom]
    o_p = [convert.planar(m.pose.pose) for m in odom]
    at = [_pose_at(o_t, o_p, t) for t in stamps]
    increments = np.zeros((n, 3))
    for k in range(1, n):
        increments[k] = convert.between(at[k - 1], at[k])
    obs_step: list[int] = []
    obs_id: list[int] = []
    obs_r: list[float] = []
    obs_b: list[float] = []
    for k, m in enumerate(readings):
        for r in m.readings:
            obs_step.append(k)
            obs_id.append(int(r.id))
            obs_r.append(float(r.range))
            obs_b.append(float(r.bearing))
    dt = float(doc["dt"]) if got[STATIC_TOPIC] else _median_dt(stamps, float(doc["dt"]))
    det_step: list[int] = []
    det_id: list[str] = []
    det_rssi: list[float] = []
    dropped = 0
    beacon_msgs = got.get(beacons_topic, []) if beacons_topic else []
    for m in beacon_msgs:
        t = _stamp(m)
        i = bisect.bisect_left(stamps, t)
        near = [j for j in (i - 1, i) if 0 <= j < n]
        k = min(near, key=lambda j: abs(stamps[j] - t))
        if abs(stamps[k] - t) > dt / 2 + 1e-9:
            dropped += 1
            continue
        for d in m.detections:
            det_step.append(k)
            det_id.append(str(d.id))
            det_rssi.append(float(d.rssi))
    truth = None
    truth_msgs = got.get(truth_topic, []) if truth_topic else []
    if truth_msgs:
        assert truth_topic is not None
        tt = sorted(truth_msgs, key=_stamp)
        t_t = [_stamp(m) for m in tt]
        t_p = [_truth_pose(m, types[truth_topic]) for m in tt]
        truth = GroundTruth(
            t=np.array(stamps), poses=np.array([_pose_at(t_t, t_p, t) for t in stamps])
        )
    order = np.argsort(np.array(det_step, dtype=np.int64), kind="stable")
    base = _from_static(doc, n)
    scenario = replace(
        base,
        dt=dt,
        odometry=increments,
        observations=Observations(
            step=np.array(obs_step, dtype=np.int64),
            landmark_id=np.array(obs_id, dtype=np.int64),
            range=np.array(obs_r, dtype=np.float64),
            bearing=np.array(obs_b, dtype=np.float64),
        ),
        detections=BeaconDetections(
            step=np.array(det_step, dtype=np.int64)[order],
            beacon_id=tuple(det_id[i] for i in order),
            rssi=np.array(det_rssi, dtype=np.float64)[order],
        ),
        groundtruth=truth,
    )
    report = BagReport(
        steps=n,
        odometry_messages=len(odom),
        beacon_messages=len(beacon_msgs),
        beacon_messages_dropped=dropped,
        truth_messages=len(truth_msgs),
        static_from=static_from,
    )
    return scenario, report


def _median_dt(stamps: Sequence[float], fallback: float) -> float:
    gaps = np.diff(np.asarray(stamps))
    gaps = gaps[gaps > 0]
    return float(np.median(gaps)) if len(gaps) else fallback
