"""``beaconloc replay``: publish a recorded or simulated scenario on the bus, as a robot would.

Step k of the scenario becomes, on ``<prefix>/robot/<id>/...`` and in this order: ``odom``
(the odometry row k), ``landmarks`` (the readings of step k, with their landmark ids),
``beacons`` (the detections of step k; an empty list when none) and, if the scenario has a
ground truth, ``truth`` (its pose k). Message time is ``t = t0 + n * dt`` with ``t0`` the
Unix time at start and n the number of steps published before (``n = k`` on the first
pass), and ``seq`` counts from 0 per topic. Steps go out every ``dt / rate`` wall seconds.
With ``loop`` the scenario starts again after its last step, time and seq continuing; the
robot then jumps back to the first pose while its odometry says it did not move (a kidnap,
to a filter). The liveliness token ``<prefix>/robot/<id>/alive`` is held while running.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from clients.transport import (
    Publisher,
    SessionAborted,
    Ticker,
    add_connect_arguments,
    close_quietly,
    connect_endpoints,
    open_session,
    stop_on_signals,
)
from server.protocol.keys import DEFAULT_PREFIX, Keys, check_id
from server.protocol.messages import (
    BeaconObservations,
    LandmarkObservations,
    Odometry,
    Truth,
    f64,
    i64,
)
from server.protocol.scenario import Scenario, ScenarioError, read_scenario

MAX_BURST = 3
"""A late replay publishes at most this many missed steps back to back, then skips ahead."""


@dataclass
class ReplayStats:
    """What :func:`replay_scenario` did: steps published, whole passes over the scenario,
    late ticks and ticks dropped to catch up."""

    steps: int = 0
    passes: int = 0
    overruns: int = 0
    skipped: int = 0


def _step_slices(steps: np.ndarray, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Start and end indices of each step's rows in an array sorted by step."""
    k = np.arange(n_steps)
    return np.searchsorted(steps, k, side="left"), np.searchsorted(steps, k, side="right")


def replay_scenario(
    scenario: Scenario,
    robot_id: str,
    *,
    connect: list[str],
    prefix: str = DEFAULT_PREFIX,
    rate: float = 1.0,
    loop: bool = False,
    stop: threading.Event | None = None,
) -> ReplayStats:
    """Publish ``scenario`` as robot ``robot_id`` (see the module docstring) and return what
    was done. Waits for the router at ``connect``; stops after the last step (unless
    ``loop``), when ``stop`` is set, or on SIGINT/SIGTERM (from the main thread).
    Raises ValueError for an invalid id, prefix or rate.
    """
    check_id(robot_id)
    keys = Keys(prefix)
    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"rate must be a positive number, got {rate!r}")
    stop = stop if stop is not None else threading.Event()
    n, dt = scenario.n_steps, scenario.dt
    obs, det, gt = scenario.observations, scenario.detections, scenario.groundtruth
    obs_lo, obs_hi = _step_slices(obs.step, n)
    det_lo, det_hi = _step_slices(det.step, n)
    key = {t: keys.robot(robot_id, t) for t in ("odom", "landmarks", "beacons", "truth")}
    stats = ReplayStats()

    with stop_on_signals(stop):
        try:
            session = open_session(connect, wait=True, stop=stop)
        except SessionAborted:
            return stats
        publisher = Publisher(session)
        token = None
        try:
            token = session.liveliness().declare_token(keys.robot(robot_id, "alive"))
            ticker = Ticker(dt / rate, max_burst=MAX_BURST)
            t0 = time.time()
            while ticker.wait(stop):
                k = stats.steps % n
                if k == 0 and stats.steps and not loop:
                    break
                seq = stats.steps
                t = t0 + seq * dt
                dx, dy, dtheta = (float(v) for v in scenario.odometry[k])
                publisher.put(
                    key["odom"],
                    Odometry(robot_id=robot_id, seq=seq, t=t, dx=dx, dy=dy, dtheta=dtheta),
                )
                a, b = int(obs_lo[k]), int(obs_hi[k])
                publisher.put(
                    key["landmarks"],
                    LandmarkObservations(
                        robot_id=robot_id,
                        seq=seq,
                        t=t,
                        ids=i64(obs.landmark_id[a:b]),
                        ranges=f64(obs.range[a:b]),
                        bearings=f64(obs.bearing[a:b]),
                    ),
                )
                a, b = int(det_lo[k]), int(det_hi[k])
                publisher.put(
                    key["beacons"],
                    BeaconObservations(
                        robot_id=robot_id,
                        seq=seq,
                        t=t,
                        ids=list(det.beacon_id[a:b]),
                        rssi=f64(det.rssi[a:b]),
                    ),
                )
                if gt is not None:
                    x, y, theta = (float(v) for v in gt.poses[k])
                    publisher.put(
                        key["truth"],
                        Truth(robot_id=robot_id, seq=seq, t=t, x=x, y=y, theta=theta),
                    )
                stats.steps += 1
                if k == n - 1:
                    stats.passes += 1
            stats.overruns, stats.skipped = ticker.overruns, ticker.skipped
        finally:
            close_quietly(token)
            publisher.close()
            close_quietly(session)
    return stats


# --------------------------------------------------------------------------- CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``beaconloc replay``."""
    parser.add_argument("scenario", metavar="SCENARIO_DIR", help="scenario directory to replay")
    parser.add_argument("--robot-id", required=True, help="robot id to publish as")
    add_connect_arguments(parser)
    parser.add_argument("--rate", type=float, default=1.0, metavar="R", help="real-time multiplier")
    parser.add_argument(
        "--loop", action="store_true", help="start again after the last step, until Ctrl-C"
    )


def run(args: argparse.Namespace) -> int:
    """Replay ``args.scenario``; 0 on success, 2 on a bad scenario or options."""
    try:
        check_id(args.robot_id)
        Keys(args.prefix)
        scenario = read_scenario(Path(args.scenario))
    except (ScenarioError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    connect = connect_endpoints(args.connect)
    try:
        stats = replay_scenario(
            scenario,
            args.robot_id,
            connect=connect,
            prefix=args.prefix,
            rate=args.rate,
            loop=args.loop,
        )
    except (ValueError, zenoh.ZError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(
        f"replayed {stats.steps} steps ({stats.passes} full passes) of {args.scenario} as "
        f"{args.robot_id} on {', '.join(connect)}; {stats.overruns} late ticks, "
        f"{stats.skipped} skipped"
    )
    return 0


__all__ = ["ReplayStats", "add_arguments", "replay_scenario", "run"]
