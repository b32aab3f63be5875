"""``beaconloc record``: record one robot's sensor streams from the bus into a scenario.

It subscribes to ``<prefix>/robot/<id>/{odom,landmarks,beacons,truth}`` and, when it stops
(Ctrl-C/SIGTERM, ``--duration`` wall seconds, or ``--steps`` N odometry messages), writes a
scenario directory (:func:`server.protocol.scenario.write_scenario`):

- one step per odometry message, in order of message time t; the increment of the first
  message is dropped (step 0 of a scenario is zeros: there is no earlier pose);
- ``dt`` is the median spacing of the odometry times, rounded to the microsecond;
- landmark readings and beacon detections go to the step whose time is nearest to theirs,
  if within dt/2 (else they are dropped and counted). Readings of landmark ids that the
  world's map does not know (such as -1, "unknown") and detections of unknown beacons are
  dropped and counted too, since a scenario's readings must name mapped landmarks;
- the ground truth comes from the ``truth`` messages (matched the same way) if every step
  has one; otherwise the recording has no groundtruth.csv.

The map cannot be inferred from readings, so ``--world WORLD`` names a scenario directory
describing the world the robot moves in: its landmarks.csv, beacons.csv, room, and sensor
and odometry noise specs (scenario.json ``sensor`` and ``odometry``, plus the
``beacon_model``, ``sensor_faults``, ``layout`` and ``layout_seed`` meta keys) are copied into
the recording. For ``beaconloc robot`` that is the world written by ``beaconloc simulate``
with the same ``--landmarks``, ``--beacons`` and ``--beacon-kind`` (any ``--steps``).
"""

from __future__ import annotations

import argparse
import math
import queue
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from clients.transport import (
    SessionAborted,
    add_connect_arguments,
    close_quietly,
    connect_endpoints,
    open_session,
    payload_bytes,
    stop_on_signals,
)
from server.protocol.angles import wrap_angle
from server.protocol.keys import DEFAULT_PREFIX, Keys, check_id
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    ProtocolError,
    Truth,
    decode,
    f64_array,
    i64_array,
)
from server.protocol.scenario import (
    BeaconDetections,
    GroundTruth,
    Observations,
    Scenario,
    ScenarioError,
    read_scenario,
    write_scenario,
)

GENERATOR = "beaconloc record"
GRACE_S = 0.25
"""After the stop, keep listening this long (wall s) for the last step's readings and truth;
odometry arriving then is ignored."""

WORLD_META_KEYS = ("layout", "layout_seed", "beacon_model", "sensor_faults")
"""Meta keys of the world scenario that describe the world and sensors, copied over."""

TOPICS = ("odom", "landmarks", "beacons", "truth")


class RecordError(ValueError):
    """Nothing usable was recorded (no odometry message)."""


@dataclass
class Recording:
    """A recorded scenario and the bookkeeping of how it was made.

    ``received``: messages decoded per topic; ``invalid``: payloads that failed to decode
    (or named another robot); ``unmatched``: messages per topic with no step within dt/2
    (odometry: duplicates of an earlier time); ``outside``: messages before the first or
    after the last step (the recorder started or stopped mid-step; expected);
    ``unknown_landmarks`` / ``unknown_beacons``: readings / detections of ids not in the
    world.
    """

    scenario: Scenario
    received: dict[str, int] = field(default_factory=dict)
    invalid: int = 0
    unmatched: dict[str, int] = field(default_factory=dict)
    outside: dict[str, int] = field(default_factory=dict)
    unknown_landmarks: int = 0
    unknown_beacons: int = 0


def _wrapped(angles: np.ndarray) -> np.ndarray:
    """Angles (rad) with those outside [-pi, pi] wrapped into (-pi, pi]; the others are kept
    bit for bit (a scenario file rejects unwrapped angles)."""
    a = np.asarray(angles, dtype=np.float64)
    outside = np.abs(a) > math.pi
    if not outside.any():
        return a
    return np.where(outside, wrap_angle(a), a)


def _nearest_steps(times: np.ndarray, t: np.ndarray, tolerance: float) -> np.ndarray:
    """For each t, the index of the nearest of the sorted ``times`` within ``tolerance``;
    else -1 if t lies within the recorded span, -2 if before its first or after its last step
    (the recorder joined or left in the middle of a step: expected, not a loss)."""
    if len(t) == 0:
        return np.zeros(0, dtype=np.int64)
    right = np.clip(np.searchsorted(times, t), 0, len(times) - 1)
    left = np.clip(right - 1, 0, len(times) - 1)
    pick = np.where(np.abs(times[left] - t) <= np.abs(times[right] - t), left, right)
    outside = (t < times[0] - tolerance) | (t > times[-1] + tolerance)
    miss = np.where(outside, -2, -1)
    return np.where(np.abs(times[pick] - t) <= tolerance, pick, miss).astype(np.int64)


def build_recording(
    world: Scenario,
    odometry: Sequence[Odometry],
    landmarks: Sequence[LandmarkObservations] = (),
    beacons: Sequence[BeaconObservations] = (),
    truths: Sequence[Truth] = (),
    *,
    meta: dict[str, Any] | None = None,
) -> Recording:
    """Assemble decoded messages into a scenario in the world of ``world`` (see the module
    docstring for the rules). ``meta`` is added to the scenario's meta. Raises
    :class:`RecordError` if there is no odometry."""
    if not odometry:
        raise RecordError("no odometry message was received: nothing to record")
    unmatched = dict.fromkeys(TOPICS, 0)
    outside = dict.fromkeys(TOPICS, 0)
    ordered: list[Odometry] = []
    for omsg in sorted(odometry, key=lambda m: (m.t, m.seq)):
        if ordered and omsg.t == ordered[-1].t:
            unmatched["odom"] += 1
            continue
        ordered.append(omsg)
    n = len(ordered)
    times = np.array([m.t for m in ordered], dtype=np.float64)
    dt = round(float(np.median(np.diff(times))), 6) if n > 1 else float(world.dt)
    if not dt > 0:
        dt = float(world.dt)
    tolerance = dt / 2
    odo = np.array([(m.dx, m.dy, m.dtheta) for m in ordered], dtype=np.float64).reshape(n, 3)
    odo[0] = 0.0
    odo[:, 2] = _wrapped(odo[:, 2])

    # Landmark readings.
    known_landmarks = set(world.landmarks.ids.tolist())
    lm_msgs = sorted(landmarks, key=lambda m: (m.t, m.seq))
    lm_step = _nearest_steps(times, np.array([m.t for m in lm_msgs], dtype=np.float64), tolerance)
    steps: list[np.ndarray] = []
    ids: list[np.ndarray] = []
    ranges: list[np.ndarray] = []
    bearings: list[np.ndarray] = []
    unknown_landmarks = 0
    for msg, k in zip(lm_msgs, lm_step.tolist(), strict=True):
        if k < 0:
            (unmatched if k == -1 else outside)["landmarks"] += 1
            continue
        lid = i64_array("ids", msg.ids)
        keep = np.array([int(i) in known_landmarks for i in lid.tolist()], dtype=bool)
        unknown_landmarks += int((~keep).sum()) if len(keep) else 0
        steps.append(np.full(int(keep.sum()), k, dtype=np.int64))
        ids.append(lid[keep])
        ranges.append(f64_array("ranges", msg.ranges)[keep])
        bearings.append(_wrapped(f64_array("bearings", msg.bearings)[keep]))
    obs_step = np.concatenate(steps) if steps else np.zeros(0, dtype=np.int64)
    order = np.argsort(obs_step, kind="stable")
    observations = Observations(
        step=obs_step[order],
        landmark_id=(np.concatenate(ids) if ids else np.zeros(0, dtype=np.int64))[order],
        range=(np.concatenate(ranges) if ranges else np.zeros(0))[order],
        bearing=(np.concatenate(bearings) if bearings else np.zeros(0))[order],
    )

    # Beacon detections.
    known_beacons = set(world.beacons.ids)
    bc_msgs = sorted(beacons, key=lambda m: (m.t, m.seq))
    bc_step = _nearest_steps(times, np.array([m.t for m in bc_msgs], dtype=np.float64), tolerance)
    det_step: list[int] = []
    det_id: list[str] = []
    det_rssi: list[float] = []
    unknown_beacons = 0
    for bmsg, k in zip(bc_msgs, bc_step.tolist(), strict=True):
        if k < 0:
            (unmatched if k == -1 else outside)["beacons"] += 1
            continue
        rssi = f64_array("rssi", bmsg.rssi).tolist()
        for bid, value in zip(bmsg.ids, rssi, strict=True):
            if bid not in known_beacons:
                unknown_beacons += 1
                continue
            det_step.append(k)
            det_id.append(bid)
            det_rssi.append(value)
    det_order = np.argsort(np.array(det_step, dtype=np.int64), kind="stable")
    detections = BeaconDetections(
        step=np.array(det_step, dtype=np.int64)[det_order],
        beacon_id=tuple(det_id[i] for i in det_order.tolist()),
        rssi=np.array(det_rssi, dtype=np.float64)[det_order],
    )

    # Ground truth, if every step has one (the first truth message of a step wins).
    tr_msgs = sorted(truths, key=lambda m: (m.t, m.seq))
    tr_step = _nearest_steps(times, np.array([m.t for m in tr_msgs], dtype=np.float64), tolerance)
    poses = np.full((n, 3), np.nan)
    for tmsg, k in zip(tr_msgs, tr_step.tolist(), strict=True):
        if k < 0:
            (unmatched if k == -1 else outside)["truth"] += 1
        elif math.isnan(poses[k, 0]):
            poses[k] = (tmsg.x, tmsg.y, tmsg.theta)
    groundtruth = None
    if not np.isnan(poses).any():
        poses[:, 2] = _wrapped(poses[:, 2])
        groundtruth = GroundTruth(t=times - times[0], poses=poses)

    scenario_meta: dict[str, Any] = {
        key: world.meta[key] for key in WORLD_META_KEYS if key in world.meta
    }
    scenario_meta.update({"generator": GENERATOR, "t0": float(times[0])})
    scenario_meta.update(meta or {})
    scenario = Scenario(
        dt=dt,
        n_steps=n,
        room=world.room,
        sensor=world.sensor,
        odometry_noise=world.odometry_noise,
        landmarks=world.landmarks,
        beacons=world.beacons,
        odometry=odo,
        observations=observations,
        detections=detections,
        groundtruth=groundtruth,
        meta=scenario_meta,
    )
    return Recording(
        scenario=scenario,
        received={
            "odom": len(odometry),
            "landmarks": len(landmarks),
            "beacons": len(beacons),
            "truth": len(truths),
        },
        unmatched=unmatched,
        outside=outside,
        unknown_landmarks=unknown_landmarks,
        unknown_beacons=unknown_beacons,
    )


def record_scenario(
    robot_id: str,
    world: Scenario,
    *,
    connect: list[str],
    prefix: str = DEFAULT_PREFIX,
    duration: float | None = None,
    steps: int | None = None,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    meta: dict[str, Any] | None = None,
) -> Recording:
    """Record ``robot_id``'s streams until ``stop`` is set, ``duration`` wall seconds have
    passed since subscribing, ``steps`` odometry messages have arrived, or SIGINT/SIGTERM
    (from the main thread); then listen :data:`GRACE_S` more for the last step's other
    messages, close the session and build the recording (:func:`build_recording`).

    Waits for the router at ``connect``; ``ready`` is set once subscribed. Raises
    :class:`RecordError` if no odometry arrived, ValueError for invalid arguments.
    """
    check_id(robot_id)
    keys = Keys(prefix)
    if steps is not None and steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if duration is not None and not duration >= 0:
        raise ValueError(f"duration must be >= 0 s, got {duration!r}")
    stop = stop if stop is not None else threading.Event()
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    decoders: dict[str, type] = {
        "odom": Odometry,
        "landmarks": LandmarkObservations,
        "beacons": BeaconObservations,
        "truth": Truth,
    }
    received: dict[str, list[Any]] = {topic: [] for topic in TOPICS}
    invalid = 0

    def subscriber_for(topic: str) -> Any:
        def on_sample(sample: zenoh.Sample) -> None:  # Zenoh thread: hand over, return
            inbox.put((topic, payload_bytes(sample)))

        return on_sample

    with stop_on_signals(stop):
        try:
            session = open_session(connect, wait=True, stop=stop)
        except SessionAborted:
            raise RecordError("stopped before the router answered: nothing recorded") from None
        subscribers: list[Any] = []
        try:
            subscribers = [
                session.declare_subscriber(keys.robot(robot_id, topic), subscriber_for(topic))
                for topic in TOPICS
            ]
            if ready is not None:
                ready.set()
            start = time.monotonic()
            stopping_at: float | None = None
            while stopping_at is None or time.monotonic() < stopping_at + GRACE_S:
                if stopping_at is None and (
                    stop.is_set()
                    or (duration is not None and time.monotonic() - start >= duration)
                    or (steps is not None and len(received["odom"]) >= steps)
                ):
                    stopping_at = time.monotonic()
                try:
                    topic, payload = inbox.get(timeout=0.02)
                except queue.Empty:
                    continue
                if topic == "odom" and stopping_at is not None:
                    continue  # a step after the stop
                try:
                    message = decode(decoders[topic], payload)
                except ProtocolError:
                    invalid += 1
                    continue
                if message.robot_id != robot_id:
                    invalid += 1
                    continue
                received[topic].append(message)
        finally:
            close_quietly(*subscribers)
            close_quietly(session)
    recording = build_recording(
        world,
        received["odom"],
        received["landmarks"],
        received["beacons"],
        received["truth"],
        meta={"robot_id": robot_id, **(meta or {})},
    )
    recording.invalid = invalid
    return recording


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``beaconloc record``."""
    parser.add_argument("--robot-id", required=True, help="robot whose streams to record")
    parser.add_argument(
        "-o", "--out", required=True, metavar="DIR", help="scenario directory to write"
    )
    parser.add_argument(
        "--world",
        required=True,
        metavar="WORLD",
        help="scenario directory of the robot's world: its landmarks.csv, beacons.csv, room "
        "and sensor/odometry specs are copied into the recording (e.g. `beaconloc simulate` "
        "output with the robot's --landmarks/--beacons/--beacon-kind)",
    )
    add_connect_arguments(parser)
    parser.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop after S wall seconds"
    )
    parser.add_argument(
        "--steps", type=int, default=None, metavar="N", help="stop after N odometry messages"
    )
    parser.add_argument("--force", action="store_true", help="overwrite an existing scenario")


def run(args: argparse.Namespace) -> int:
    """Record until stopped, write the scenario to ``args.out`` and print a one-line summary.

    Returns 0, 1 if nothing was recorded, or 2 on bad options or a bad world.
    """
    out = Path(args.out)
    try:
        check_id(args.robot_id)
        Keys(args.prefix)
        world = read_scenario(Path(args.world))
    except (ScenarioError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if (out / "scenario.json").exists() and not args.force:
        print(f"error: {out} already holds a scenario; pass --force to overwrite", file=sys.stderr)
        return 2
    connect = connect_endpoints(args.connect)
    try:
        recording = record_scenario(
            args.robot_id,
            world,
            connect=connect,
            prefix=args.prefix,
            duration=args.duration,
            steps=args.steps,
            meta={"world": str(args.world)},
        )
    except RecordError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (ValueError, zenoh.ZError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    write_scenario(out, recording.scenario)
    sc = recording.scenario
    dropped = sum(recording.unmatched.values()) + recording.invalid
    outside = sum(recording.outside.values())
    print(
        f"recorded {out}: {sc.n_steps} steps of {args.robot_id} (dt {sc.dt} s), "
        f"{len(sc.observations.step)} readings, {len(sc.detections.step)} detections, "
        f"groundtruth {'yes' if sc.groundtruth is not None else 'no'}; dropped {dropped} "
        f"messages (+{outside} outside the recorded steps), "
        f"{recording.unknown_landmarks} unknown-landmark readings, "
        f"{recording.unknown_beacons} unknown-beacon detections"
    )
    return 0


__all__ = [
    "GRACE_S",
    "RecordError",
    "Recording",
    "add_arguments",
    "build_recording",
    "record_scenario",
    "run",
]
