"""``beaconloc bench worlds``: every strategy on N generated worlds, read against a floor.

World ``S + i`` (i < N) comes from :func:`clients.sim.worlds.draw_world`, simulated with noise
seed 0 for 2500 steps (the paper's sensor and odometry noise). On each world:

- ``none`` (2000 particles, uniform start, beacons ignored), ``paper`` (2000, the paper's
  strategy control), ``full`` (2000, with beacons, filter seeds 0..K-1), ``full-nb`` (2000,
  the beacons withheld, seeds 0..K-1), ``full-800`` (800, with beacons);
- a kidnap run of ``full`` with and without beacons: the same world kidnapped at a random
  step of its middle half (:func:`draw_world` with ``kidnap=True``), run for 45 s after it;
- with ``--faults``, one run of ``full`` (2000, with beacons, seed 0) per data fault of
  :data:`clients.sim.worlds.FAULTS` (:func:`fault_runs`): the same world with a wrong map
  or with bursts of misread ids, read against the world's clean ``full`` run of seed 0
  (:func:`fault_summary`; a burst's start steps come from the scenario's ``faults``);
- the floor (:data:`FLOORS`): (a) ``full`` with 50,000 particles and (b) the EKF given the
  true start and the true associations (:mod:`beaconloc.baseline`). A world's floor
  is the lower of the two, figure by figure. It is cached under ``--cache`` by world, steps
  and a digest of the estimator's and the generator's sources, so it is recomputed only
  when either changes.

Per run, over its steps: mean, median, p95 and max position error; the fraction of steps
over 0.5 m and over 1 m; **false locks**: steps k where the error exceeds 1 m although it
was at most 0.5 m one second before (the error grew past 1 m within 1 s, from a pose the
filter had), and step k is informative (>= 2
landmarks truly in view, or -- for a run that uses beacons -- the robot inside the scope of
a beacon detected at that step), not within 10 s after a kidnap; *confident* false locks
are those where the filter's reported spread was at most 0.5 m (:data:`CONFIDENT_STD_M`).
Kidnap recovery is Fox's
criterion (:func:`server.core.metrics.converged_step`: 0.45 m held for 10 s). Trust, per
run (:func:`beaconloc.evaluate.trust_figures`): ``coverage95``, the share of steps from 1 s
after the first that gave the filter a reading (any, unlike the informative steps above)
whose truth lies in the union of the reported modes' 95 % position ellipses, and
``overconfident_s``, the seconds off by more than 1 m and by more than 3 reported spreads.

The table reports averages over worlds of the per-world figures (max: the worst world),
with mean and p95 as ratios to the floor's; worlds built to alias have their own rows.
Coverage is averaged over worlds beside its worst world's; over-confidence counts the runs
over :data:`OVERCONFIDENT_RUN_S`, with the longest.

One file over 500 lines on purpose: one command (the runs, their scoring, the floor cache
and the report) whose parts change together whenever a figure's definition does."""

from __future__ import annotations

import argparse
import ast
import hashlib
import json
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from beaconloc import overrides as overrides_
from beaconloc.evaluate import evaluate, prepare
from clients.sim.worlds import BURST_S, FAULTS, draw_world, generate
from server.core.metrics import converged_step, position_errors
from server.protocol.scenario import Scenario

STEPS = 2500
KIDNAP_TAIL_STEPS = 450
"""A kidnap run lasts until 45 s after the kidnap (30 s to recover and 10 s held, and more)."""
LOCK_ERROR_M = 1.0
LOCK_FROM_M = 0.5
LOCK_WINDOW_S = 1.0
KIDNAP_GRACE_S = 10.0
CONFIDENT_STD_M = 0.5
"""A false lock is *confident* when the filter's reported position spread at that step is at
most this: it claimed half a metre while off by more than a metre. A lock with a wider
spread is an excursion the filter itself reported as uncertain (a cloud spread over a
beacon's disc of radius 1.5 m has a spread of 0.75 m and an expected error of 1 m)."""
OVERCONFIDENT_RUN_S = 1.0
"""A run over-confident for longer than this (s) is counted in the summary."""
FLOOR_PARTICLES = 50_000
FLOORS = ("floor-pf", "floor-ekf")


@dataclass(frozen=True)
class Run:
    """One filter run of a world: ``key`` names the table row."""

    key: str
    strategy: str
    particles: int
    beacons: bool
    seed: int = 0
    kidnap: bool = False
    fault: str | None = None
    """A data fault of :data:`clients.sim.worlds.FAULTS` injected into the world."""


def fault_runs(has_beacons: bool, particles: int = 2000) -> list[Run]:
    """``full`` with beacons on the world with each data fault, one row per fault (the
    clean reference is the world's ``full`` run of seed 0); ``beacon-off`` needs a beacon."""
    return [
        Run(f, "full", particles, True, fault=f) for f in FAULTS if f != "beacon-off" or has_beacons
    ]


def world_runs(n_seeds: int, has_beacons: bool, particles: int = 2000) -> list[Run]:
    runs = [
        Run("none", "none", particles, False),
        Run("paper", "paper", particles, True),
        *(Run("full", "full", particles, True, s) for s in range(n_seeds)),
        Run("full-800", "full", 800, True),
        Run("kidnap-full", "full", particles, True, kidnap=True),
    ]
    if has_beacons:  # without beacons on the map, withholding them changes nothing
        runs += [Run("full-nb", "full", particles, False, s) for s in range(n_seeds)]
        runs.append(Run("kidnap-full-nb", "full", particles, False, kidnap=True))
    return runs


def world_scenario(
    world_seed: int, *, steps: int, kidnap: bool, fault: str | None = None
) -> Scenario:
    spec = draw_world(world_seed, n_steps=steps, kidnap=kidnap, fault=fault)
    if kidnap:
        k = spec.kidnap_steps[0]
        spec = replace(spec, n_steps=min(steps, k + KIDNAP_TAIL_STEPS))
    return generate(spec, 0)


# --------------------------------------------------------------------------- scoring


def informative_steps(scenario: Scenario, *, beacons: bool) -> np.ndarray:
    """(T,) bool: >= 2 landmarks truly in view, or inside a detected beacon's scope."""
    assert scenario.groundtruth is not None
    truth = scenario.groundtruth.poses
    obs = scenario.observations
    s = scenario.sensor
    rows = {int(i): k for k, i in enumerate(scenario.landmarks.ids)}
    lm = scenario.landmarks.xyz[[rows.get(int(i), 0) for i in obs.landmark_id], :2]
    g = lm - truth[obs.step, :2]
    r = np.hypot(g[:, 0], g[:, 1])
    b = np.mod(np.arctan2(g[:, 1], g[:, 0]) - truth[obs.step, 2] + np.pi, 2 * np.pi) - np.pi
    in_view = (r <= s.max_range) & (r >= s.min_range) & (np.abs(b) <= np.deg2rad(s.fov_deg) / 2)
    count = np.bincount(obs.step[in_view], minlength=scenario.n_steps)
    out = count >= 2
    if beacons and len(scenario.beacons.ids):
        det = scenario.detections
        idx = {bid: k for k, bid in enumerate(scenario.beacons.ids)}
        k = np.array([idx[bid] for bid in det.beacon_id], dtype=np.int64)
        if k.size:
            d = np.hypot(*(scenario.beacons.xy[k] - truth[det.step, :2]).T)
            inside = d <= scenario.beacons.radius[k]
            out[det.step[inside]] = True
    return out


def false_locks(
    errors: np.ndarray, informative: np.ndarray, *, dt: float, kidnaps: list[int]
) -> list[int]:
    """Steps of false locks (see the module docstring)."""
    window = max(1, round(LOCK_WINDOW_S / dt))
    grace = round(KIDNAP_GRACE_S / dt)
    n = errors.shape[0]
    low = errors <= LOCK_FROM_M
    was_low = np.zeros(n, dtype=bool)  # the error was <= LOCK_FROM_M one window before
    was_low[window:] = low[:-window] if n > window else was_low[window:]
    bad = (errors > LOCK_ERROR_M) & was_low & informative
    for k in kidnaps:
        bad[k : k + grace + 1] = False
    # one event per excursion: the first bad step after the error was last low
    steps = np.flatnonzero(bad)
    events: list[int] = []
    for k in steps.tolist():
        if not events or low[events[-1] : k].any():
            events.append(k)
    return events


def burst_jumps(errors: np.ndarray, starts: list[int], *, dt: float) -> list[float]:
    """The largest error within :data:`~clients.sim.worlds.BURST_S` after each burst start in
    ``starts`` whose error passed 1 m there although it was under 0.5 m at the step before
    (the jumps a burst of misread ids caused); one value per such burst, in m."""
    window = max(1, round(BURST_S / dt))
    out = []
    for s in starts:
        before = errors[max(s - 1, 0)]
        after = float(errors[s : s + window].max(initial=0.0))
        if before < LOCK_FROM_M and after > LOCK_ERROR_M:
            out.append(after)
    return out


def fault_times(meta: dict[str, Any]) -> list[int]:
    """The steps at which the scenario's recorded misread bursts start (``faults``)."""
    return sorted(
        int(b["start"])
        for f in meta.get("faults", [])
        if f.get("kind") == "id-burst"
        for b in f["bursts"]
    )


def fault_items(meta: dict[str, Any]) -> list[str]:
    """The map entries a scenario's recorded map fault made wrong, as ``"landmark:<id>"`` or
    ``"beacon:<id>"`` (a missing landmark is not on the map, so not among them)."""
    out = []
    for f in meta.get("faults", []):
        if f.get("kind") in ("map-swap", "map-moved"):
            out += [f"landmark:{int(i)}" for i in f["landmarks"]]
        elif f.get("kind") == "beacon-off":
            out.append(f"beacon:{f['beacon']}")
    return out


def flag_figures(
    prepared: Any, flagged: dict[str, int], items: list[str], *, dt: float
) -> dict[str, Any]:
    """How the run's agreement tallies named the map's wrong entries ``items``
    (:func:`fault_items`): ``flag_s``, the seconds from the first reading of a wrong entry
    to the first step one was called disagreeing (None if none was); ``flags_right`` the
    wrong entries named, ``flags_wrong`` the entries named that were right."""
    sc = prepared.scenario
    first_read: dict[str, int] = {}
    for item in items:
        kind, key = item.split(":", 1)
        if kind == "landmark":
            hit = np.flatnonzero(sc.observations.landmark_id == int(key))
            steps = sc.observations.step[hit]
        else:
            k = prepared.beacons.index(key)
            steps = np.array(
                [i for i, d in enumerate(prepared.detections) if k >= 0 and d.detected[k]]
            )
        if steps.size:
            first_read[item] = int(steps.min())
    named = {i: flagged[i] for i in items if i in flagged}
    out: dict[str, Any] = {
        "flags_right": len(named),
        "flags_wrong": len([i for i in flagged if i not in items]),
        "flag_s": None,
    }
    if named and first_read:
        out["flag_s"] = float((min(named.values()) - min(first_read.values())) * dt)
    return out


def score(
    errors: np.ndarray,
    informative: np.ndarray,
    *,
    dt: float,
    kidnaps: list[int],
    spread: np.ndarray | None = None,
    bursts: list[int] | None = None,
) -> dict[str, Any]:
    """Figures of one run; ``spread`` (T,) the filter's reported position spread, if it
    has one, splits the false locks into confident ones and the rest; ``bursts`` (the
    steps misread bursts start at) adds the jumps they caused (:func:`burst_jumps`)."""
    locks = false_locks(errors, informative, dt=dt, kidnaps=kidnaps)
    confident = locks if spread is None else [k for k in locks if spread[k] <= CONFIDENT_STD_M]
    out: dict[str, Any] = {
        "mean": float(errors.mean()),
        "median": float(np.median(errors)),
        "p95": float(np.percentile(errors, 95)),
        "max": float(errors.max()),
        "over_0_5": float((errors > 0.5).mean()),
        "over_1": float((errors > 1.0).mean()),
        "false_locks": len(locks),
        "false_lock_steps": locks,
        "confident_false_locks": len(confident),
        "informative": float(informative.mean()),
    }
    if bursts is not None:
        jumps = burst_jumps(errors, bursts, dt=dt)
        out.update(bursts=len(bursts), burst_steps=list(bursts), burst_jumps=len(jumps))
        out["burst_jump_max"] = max(jumps, default=None)
    if kidnaps:
        k = kidnaps[0]
        c = converged_step(errors, dt=dt, start=k)
        out["recovery_s"] = None if c is None else (c - k) * dt
        # the first step from which the data could tell where the robot went
        seen = np.flatnonzero(informative[k:])
        out["first_informative_s"] = None if seen.size == 0 else float(seen[0]) * dt
    return out


# --------------------------------------------------------------------------- jobs


def run_job(world_seed: int, run: Run, steps: int, overrides: Sequence[str] = ()) -> dict[str, Any]:
    """One run of one world, scored (executed in a worker process); ``overrides``: the
    ``--set`` settings of the particle filters' presets."""
    scenario = world_scenario(world_seed, steps=steps, kidnap=run.kidnap, fault=run.fault)
    assert scenario.groundtruth is not None
    prepared = prepare(scenario)
    t0 = time.perf_counter()
    trace: Any  # a RunTrace or an EkfTrace: both have mean and position_std
    if run.strategy == "ekf":
        from beaconloc.baseline import evaluate_ekf

        metrics, trace = evaluate_ekf(prepared)
    else:
        metrics, trace = evaluate(
            prepared,
            strategy=run.strategy,  # type: ignore[arg-type]
            n_particles=run.particles,
            seed=run.seed,
            use_beacons=run.beacons,
            overrides=overrides,
        )
    mean, spread = trace.mean, trace.position_std
    wall = time.perf_counter() - t0
    errors = position_errors(mean, scenario.groundtruth.poses)
    kidnaps = [int(k) for k in scenario.meta.get("kidnap_steps", [])]
    informative = informative_steps(scenario, beacons=run.beacons)
    bursts = fault_times(scenario.meta) if run.fault == "id-burst" else None
    out = score(errors, informative, dt=scenario.dt, kidnaps=kidnaps, spread=spread, bursts=bursts)
    out.update(world=world_seed, key=run.key, seed=run.seed, wall_s=wall, fault=run.fault)
    out["unknown_landmark_readings"] = prepared.unknown_landmark_readings
    out["beacons_on_map"] = len(prepared.beacons)
    if run.strategy != "ekf":
        items = fault_items(scenario.meta)
        out.update(flag_figures(prepared, trace.flagged, items, dt=scenario.dt))
        out["fault_items"] = len(items)
    out.update(
        {k: metrics[k] for k in ("coverage95", "overconfident_s", "overconfident_tracking_s")}
    )
    out["errors"] = np.round(errors, 4).astype(np.float32).tolist() if not run.kidnap else None
    return out


FLOOR_ROOTS = (
    "beaconloc/evaluate.py",
    "beaconloc/baseline.py",
    "clients/sim/worlds.py",
)
"""The modules a floor run executes; :func:`floor_digest` follows their imports."""


def floor_sources(root: Path) -> list[Path]:
    """The project's source files that :data:`FLOOR_ROOTS` import, directly or not (the
    estimators, the scenario format and the world generator; not, say, the SLAM filter)."""
    seen: dict[Path, None] = {}
    todo = [root / r for r in FLOOR_ROOTS]
    while todo:
        path = todo.pop()
        if path in seen or not path.is_file():
            continue
        seen[path] = None
        package = path.relative_to(root).parent.parts
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names: list[tuple[str, ...]] = []
            if isinstance(node, ast.ImportFrom):
                base = package[: len(package) - node.level + 1] if node.level else ()
                mod = (*base, *(node.module or "").split(".")) if node.module else base
                names = [tuple(p for p in mod if p)]
                names += [(*names[0], alias.name) for alias in node.names]  # submodules
            elif isinstance(node, ast.Import):
                names = [tuple(alias.name.split(".")) for alias in node.names]
            for parts in names:
                if parts and parts[0] in ("beaconloc", "server", "clients"):
                    todo += [root.joinpath(*parts).with_suffix(".py"), root.joinpath(*parts)]
    files = {p for p in seen if p.suffix == ".py"}
    for p in list(files):  # importing a module runs its packages' __init__ first
        for parent in p.relative_to(root).parents:
            init = root / parent / "__init__.py"
            if parent.parts and init.is_file():
                files.add(init)
    return sorted(files)


def floor_digest() -> str:
    """Digest of the sources a floor depends on (:func:`floor_sources`): a change to any of
    them recomputes the floor, a change elsewhere does not."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for p in floor_sources(root):
        h.update(p.relative_to(root).as_posix().encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def floor_runs() -> list[Run]:
    return [
        Run("floor-pf", "full", FLOOR_PARTICLES, True),
        Run("floor-ekf", "ekf", 0, False),
    ]


# --------------------------------------------------------------------------- summary

ROWS = (
    ("none", "none, 2000"),
    ("paper", "paper, 2000"),
    ("full", "full, 2000, beacons"),
    ("full-800", "full, 800, beacons"),
    ("full-nb", "full, 2000, no beacons"),
    ("floor-pf", "floor (a): full, 50,000"),
    ("floor-ekf", "floor (b): EKF, true start"),
    ("floor", "floor: the lower of (a) and (b) (of those computed)"),
)


def per_world(results: list[dict[str, Any]]) -> dict[int, dict[str, list[dict[str, Any]]]]:
    out: dict[int, dict[str, list[dict[str, Any]]]] = {}
    for r in results:
        out.setdefault(r["world"], {}).setdefault(r["key"], []).append(r)
    for runs in out.values():
        if "full-nb" not in runs and "full" in runs and not runs["full"][0].get("beacons_on_map"):
            # no beacons on the map: withholding them is a no-op (a world with beacons whose
            # full-nb was left out by --only has no such row, rather than full's figures)
            runs["full-nb"] = runs["full"]
            runs["kidnap-full-nb"] = runs.get("kidnap-full", [])
        floors = [runs[k][0] for k in FLOORS if k in runs]
        if floors:
            runs["floor"] = [
                {
                    "mean": min(f["mean"] for f in floors),
                    "p95": min(f["p95"] for f in floors),
                    "median": min(f["median"] for f in floors),
                    "max": min(f["max"] for f in floors),
                    "over_0_5": min(f["over_0_5"] for f in floors),
                    "over_1": min(f["over_1"] for f in floors),
                    "false_locks": min(f["false_locks"] for f in floors),
                    "confident_false_locks": min(
                        f.get("confident_false_locks", f["false_locks"]) for f in floors
                    ),
                }
            ]
    return out


def trust_row(per_world_runs: list[list[dict[str, Any]]]) -> dict[str, Any]:
    """The trust figures of a row from its runs, world by world: ``coverage95`` the mean
    over worlds of each world's mean over its seeds, ``coverage95_min`` the worst world's
    (both None if no run has one), ``overconfident_runs`` the runs over-confident for more
    than :data:`OVERCONFIDENT_RUN_S` and ``overconfident_s_max`` the longest, and
    ``overconfident_tracking_runs``/``overconfident_tracking_s_max`` the same for the part
    of it whose health said ``tracking`` (wrong and sure without a flag). Empty for a
    row whose runs have no trust figures (the floor's figure-by-figure minimum)."""
    runs = [r for rs in per_world_runs for r in rs]
    if not any("overconfident_s" in r for r in runs):
        return {}
    cover = [
        float(np.mean(c))
        for rs in per_world_runs
        if (c := [r["coverage95"] for r in rs if r.get("coverage95") is not None])
    ]
    over = [float(r["overconfident_s"]) for r in runs if "overconfident_s" in r]
    silent = [
        float(r.get("overconfident_tracking_s", r["overconfident_s"]))
        for r in runs
        if "overconfident_s" in r
    ]
    return {
        "coverage95": float(np.mean(cover)) if cover else None,
        "coverage95_min": min(cover) if cover else None,
        "overconfident_runs": sum(o > OVERCONFIDENT_RUN_S for o in over),
        "overconfident_s_max": max(over),
        "overconfident_tracking_runs": sum(o > OVERCONFIDENT_RUN_S for o in silent),
        "overconfident_tracking_s_max": max(silent),
    }


def summarize(
    worlds: dict[int, dict[str, list[dict[str, Any]]]], aliasing: dict[int, bool]
) -> dict[str, Any]:
    summary: dict[str, Any] = {}
    with_pf = {w for w, runs in worlds.items() if "floor-pf" in runs}
    groups = (
        ("worlds", [w for w in worlds if not aliasing[w]]),
        ("whole-floor", [w for w in worlds if not aliasing[w] and w in with_pf]),
        ("aliasing", [w for w in worlds if aliasing[w]]),
    )
    for group, ids in groups:
        rows: dict[str, Any] = {}
        for key, _ in ROWS:
            have = [w for w in ids if key in worlds[w]]
            if not have:
                continue

            # per world: the mean over its seeds
            def avg(field: str, key: str = key, have: list[int] = have) -> np.ndarray:
                return np.array([np.mean([r[field] for r in worlds[w][key]]) for w in have])

            mean, p95 = avg("mean"), avg("p95")
            row = {
                "worlds": len(have),
                "mean": float(mean.mean()),
                "median": float(avg("median").mean()),
                "p95": float(p95.mean()),
                "max": float(avg("max").max()),
                "over_0_5": float(avg("over_0_5").mean()),
                "over_1": float(avg("over_1").mean()),
                "false_locks": int(
                    sum(sum(r["false_locks"] for r in worlds[w][key]) for w in have)
                ),
                "worlds_with_false_locks": int(
                    sum(any(r["false_locks"] for r in worlds[w][key]) for w in have)
                ),
                "confident_false_locks": int(
                    sum(
                        sum(
                            r.get("confident_false_locks", r["false_locks"]) for r in worlds[w][key]
                        )
                        for w in have
                    )
                ),
            }
            row.update(trust_row([worlds[w][key] for w in have]))
            floor_w = [w for w in have if "floor" in worlds[w]]
            if floor_w and key != "floor":
                fm = np.array([worlds[w]["floor"][0]["mean"] for w in floor_w])
                fp = np.array([worlds[w]["floor"][0]["p95"] for w in floor_w])
                sm = np.array([np.mean([r["mean"] for r in worlds[w][key]]) for w in floor_w])
                sp = np.array([np.mean([r["p95"] for r in worlds[w][key]]) for w in floor_w])
                row["mean_over_floor"] = float(sm.mean() / fm.mean())
                row["p95_over_floor"] = float(sp.mean() / fp.mean())
                ratio = sm / np.maximum(fm, 1e-9)
                row["world_ratio_median"] = float(np.median(ratio))
                row["world_ratio_max"] = float(ratio.max())
                row["worst_world"] = int(floor_w[int(np.argmax(ratio))])
            rows[key] = row
        summary[group] = rows
    # beacons never worse than no beacons, world by world (mean over seeds)
    violations = []
    compared = 0
    for w, runs in worlds.items():
        if aliasing[w] or "full" not in runs or runs.get("full-nb", runs["full"]) is runs["full"]:
            continue
        compared += 1
        b = float(np.mean([r["mean"] for r in runs["full"]]))
        nb = float(np.mean([r["mean"] for r in runs["full-nb"]]))
        if b > max(nb * 1.05, nb + 0.01):
            violations.append({"world": w, "beacons": b, "no_beacons": nb})
    summary["beacons_vs_none"] = {"compared": compared, "worse": violations}
    kid: dict[str, Any] = {}
    for key, limit in (("kidnap-full", 5.0), ("kidnap-full-nb", 30.0)):
        times = [
            r.get("recovery_s")
            for w, runs in worlds.items()
            for r in runs.get(key, [])
            if not aliasing[w]
        ]
        ok = [t for t in times if t is not None and t <= limit]
        finite = sorted(t for t in times if t is not None)
        # the filter's own delay: from the first informative step after the kidnap
        delays = [
            None
            if r.get("recovery_s") is None
            else r["recovery_s"] - (r.get("first_informative_s") or 0.0)
            for w, runs in worlds.items()
            for r in runs.get(key, [])
            if not aliasing[w]
        ]
        kid[key] = {
            "worlds": len(times),
            "limit_s": limit,
            "recovered_within": len(ok),
            "never": sum(t is None for t in times),
            "median_s": float(np.median(finite)) if finite else None,
            "p95_s": float(np.percentile(finite, 95)) if finite else None,
            "within_after_informative": sum(d is not None and d <= limit for d in delays),
            "blind_after_kidnap_s_max": max(
                (
                    r.get("first_informative_s") or 0.0
                    for runs in worlds.values()
                    for r in runs.get(key, [])
                ),
                default=0.0,
            ),
            **trust_row([runs.get(key, []) for w, runs in worlds.items() if not aliasing[w]]),
        }
    summary["kidnap"] = kid
    faults = fault_summary(worlds)
    if faults:
        summary["faults"] = faults
    return summary


FAULT_TARGET = 1.2
"""The target of a data fault: a mean error at most this many times the same world's with
a correct map and clean ids."""


def fault_summary(worlds: dict[int, dict[str, list[dict[str, Any]]]]) -> dict[str, Any]:
    """One row per data fault that ran (:func:`fault_runs`), over every world that ran it:
    the averages over worlds of mean, p95 and > 1 m; ``clean_mean`` the same worlds' clean
    ``full`` run of seed 0 (the fault run's filter seed) and ``mean_over_clean`` the ratio
    of the two averages, with the median and worst world's own ratio and the number of
    worlds over :data:`FAULT_TARGET` (None without clean runs); the false locks; for
    ``id-burst`` the bursts, those that caused a jump past 1 m (:func:`burst_jumps`) and the
    largest such error; the unknown readings (``map-missing``); and the trust figures."""
    out: dict[str, Any] = {}
    for key in FAULTS:
        have = sorted(w for w in worlds if key in worlds[w])
        if not have:
            continue
        runs = [worlds[w][key][0] for w in have]
        mean = np.array([r["mean"] for r in runs])
        row: dict[str, Any] = {
            "worlds": len(have),
            "mean": float(mean.mean()),
            "p95": float(np.mean([r["p95"] for r in runs])),
            "max": float(max(r["max"] for r in runs)),
            "over_1": float(np.mean([r["over_1"] for r in runs])),
            "false_locks": int(sum(r["false_locks"] for r in runs)),
            "confident_false_locks": int(sum(r["confident_false_locks"] for r in runs)),
            "unknown_landmark_readings": int(
                sum(r.get("unknown_landmark_readings", 0) for r in runs)
            ),
        }
        clean = {
            w: c[0] for w in have if (c := [r for r in worlds[w].get("full", []) if r["seed"] == 0])
        }
        row["clean_worlds"] = len(clean)
        row["clean_mean"] = row["mean_over_clean"] = None
        if clean:
            fm = np.array([worlds[w][key][0]["mean"] for w in clean])
            cm = np.array([clean[w]["mean"] for w in clean])
            ratio = fm / np.maximum(cm, 1e-9)
            row.update(
                clean_mean=float(cm.mean()),
                mean_over_clean=float(fm.mean() / max(cm.mean(), 1e-9)),
                world_ratio_median=float(np.median(ratio)),
                world_ratio_max=float(ratio.max()),
                worst_world=int(list(clean)[int(np.argmax(ratio))]),
                worlds_over_target=int((ratio > FAULT_TARGET).sum()),
            )
        if any("bursts" in r for r in runs):
            jumps = [r["burst_jump_max"] for r in runs if r.get("burst_jump_max") is not None]
            row.update(
                bursts=int(sum(r.get("bursts", 0) for r in runs)),
                burst_jumps=int(sum(r.get("burst_jumps", 0) for r in runs)),
                burst_jump_max=max(jumps, default=None),
            )
        if any(r.get("fault_items") for r in runs):
            flag_s = [r.get("flag_s") for r in runs if r.get("fault_items")]
            named = [t for t in flag_s if t is not None]
            row.update(
                flag_worlds=len(flag_s),
                flag_named=len(named),
                flag_within_60s=int(sum(t <= 60.0 for t in named)),
                flag_s_median=float(np.median(named)) if named else None,
                flag_s_max=max(named, default=None),
            )
        row["flags_wrong"] = int(sum(r.get("flags_wrong", 0) for r in runs))
        row.update(trust_row([worlds[w][key] for w in have]))
        out[key] = row
    return out


def markdown(
    summary: dict[str, Any], *, count: int, seed: int, n_seeds: int, steps: int = STEPS
) -> str:
    lines = [
        f"{count} generated worlds (world seeds {seed}..{seed + count - 1}), {steps} steps, paper "
        f"sensor and odometry noise; `full` and `full-nb` averaged over {n_seeds} filter seeds.",
        "",
        "| worlds | strategy | mean | ×floor | median | p95 | ×floor | max | >0.5 m | >1 m | "
        "false locks (worlds), confident | world mean/floor: median, max | "
        "coverage95 (worst world) | over-confident > 1 s: runs (max); while `tracking` |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    partial = summary["whole-floor"].get("full", {}).get("worlds", 0) != summary["worlds"].get(
        "full", {}
    ).get("worlds", 0)
    for group, name in (
        ("worlds", "random"),
        ("whole-floor", "random, floor (a) computed"),
        ("aliasing", "built to alias"),
    ):
        if group == "whole-floor" and not partial:
            continue
        rows = summary[group]
        for key, label in ROWS:
            r = rows.get(key)
            if r is None:
                continue
            fm = f"{r['mean_over_floor']:.2f}" if "mean_over_floor" in r else "—"
            fp = f"{r['p95_over_floor']:.2f}" if "p95_over_floor" in r else "—"
            lines.append(
                f"| {name} ({r['worlds']}) | {label} | {r['mean']:.3f} m | {fm} | "
                f"{r['median']:.3f} m | {r['p95']:.3f} m | {fp} | {r['max']:.2f} m | "
                f"{100 * r['over_0_5']:.1f} % | {100 * r['over_1']:.1f} % | "
                f"{r['false_locks']} ({r['worlds_with_false_locks']}), "
                f"{r['confident_false_locks']} | "
                + (
                    f"{r['world_ratio_median']:.2f}, {r['world_ratio_max']:.1f} "
                    f"(world {r['worst_world']}) |"
                    if "world_ratio_median" in r
                    else "— |"
                )
                + " {} | {} |".format(*_trust_cells(r))
            )
    bv = summary["beacons_vs_none"]
    lines += [
        "",
        f"Beacons worse than none (mean over seeds, by more than 5 % or 0.01 m): "
        f"{len(bv['worse'])} of {bv['compared']} worlds with beacons"
        + (
            ": "
            + ", ".join(
                f"world {v['world']} {v['beacons']:.3f} vs {v['no_beacons']:.3f} m"
                for v in bv["worse"]
            )
            if bv["worse"]
            else "."
        ),
    ]
    for key, label in (("kidnap-full", "with beacons"), ("kidnap-full-nb", "without beacons")):
        k = summary["kidnap"][key]
        med = "—" if k["median_s"] is None else f"{k['median_s']:.1f} s"
        p95 = "—" if k["p95_s"] is None else f"{k['p95_s']:.1f} s"
        lines.append(
            f"Kidnap, {label}: recovered within {k['limit_s']:.0f} s on {k['recovered_within']} "
            f"of {k['worlds']} worlds (never: {k['never']}); median {med}, p95 {p95}; "
            f"within {k['limit_s']:.0f} s of the first informative step after the kidnap on "
            f"{k['within_after_informative']} (the longest wait for one: "
            f"{k['blind_after_kidnap_s_max']:.1f} s)"
            + (
                f"; coverage95 {_trust_cells(k)[0]}, over-confident for more than 1 s in "
                f"{k['overconfident_runs']} runs (longest {k['overconfident_s_max']:.1f} s)."
                if "overconfident_runs" in k
                else "."
            )
        )
    if "faults" in summary:
        lines += ["", *fault_markdown(summary["faults"])]
    return "\n".join(lines)


def fault_markdown(faults: dict[str, Any]) -> list[str]:
    """The table of the data-fault rows (:func:`fault_summary`)."""
    lines = [
        f"Data faults (`--faults`): `full`, 2000 particles, beacons, filter seed 0, against "
        f"the same world clean (target: mean ≤ {FAULT_TARGET} × clean). A burst jump: the "
        f"error passed {LOCK_ERROR_M:g} m within {BURST_S:g} s of a burst's start although it "
        f"was under {LOCK_FROM_M:g} m before it.",
        "",
        "| fault | worlds | mean | clean | mean ÷ clean | world ratio: median, max | "
        f"worlds > {FAULT_TARGET} × clean | p95 | max | >1 m | false locks, confident | "
        "burst jumps past 1 m (bursts), max | unknown readings | coverage95 (worst world) | "
        "over-confident > 1 s: runs (max); while `tracking` | named in health: worlds "
        "(within 60 s), median, max s | right entries named wrongly |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in FAULTS:
        r = faults.get(key)
        if r is None:
            continue
        if r["mean_over_clean"] is None:
            clean = ratio = worlds = over = "—"
        else:
            clean = f"{r['clean_mean']:.3f} m"
            ratio = f"{r['mean_over_clean']:.2f}"
            worlds = (
                f"{r['world_ratio_median']:.2f}, {r['world_ratio_max']:.2f} "
                f"(world {r['worst_world']})"
            )
            over = f"{r['worlds_over_target']} of {r['clean_worlds']}"
        if "bursts" in r:
            top = r["burst_jump_max"]
            jumps = f"{r['burst_jumps']} ({r['bursts']}), " + (
                "—" if top is None else f"{top:.2f} m"
            )
        else:
            jumps = "—"
        lines.append(
            f"| {key} | {r['worlds']} | {r['mean']:.3f} m | {clean} | {ratio} | {worlds} | "
            f"{over} | {r['p95']:.3f} m | {r['max']:.2f} m | {100 * r['over_1']:.1f} % | "
            f"{r['false_locks']}, {r['confident_false_locks']} | {jumps} | "
            f"{r['unknown_landmark_readings']} | "
            + "{} | {} |".format(*_trust_cells(r))
            + f" {_flag_cell(r)} | {r.get('flags_wrong', 0)} |"
        )
    return lines


def _flag_cell(r: dict[str, Any]) -> str:
    """ "named of worlds (within 60 s), median, max s" of a fault row, or a dash."""
    if not r.get("flag_worlds"):
        return "—"
    cell = f"{r['flag_named']} of {r['flag_worlds']} ({r['flag_within_60s']})"
    if r["flag_s_median"] is not None:
        cell += f", {r['flag_s_median']:.1f}, {r['flag_s_max']:.1f} s"
    return cell


def _trust_cells(r: dict[str, Any]) -> tuple[str, str]:
    """(coverage, over-confidence) cells of a summary row: "mean % (worst world %)" and
    "runs over 1 s (longest s); of it while `tracking`: runs (longest s)"; dashes for a
    row without trust figures."""
    if "overconfident_runs" not in r:
        return "—", "—"
    cover = (
        "—"
        if r["coverage95"] is None
        else f"{100 * r['coverage95']:.1f} % ({100 * r['coverage95_min']:.1f} %)"
    )
    over = f"{r['overconfident_runs']} ({r['overconfident_s_max']:.1f} s)"
    if "overconfident_tracking_runs" in r:
        over += (
            f"; tracking: {r['overconfident_tracking_runs']} "
            f"({r['overconfident_tracking_s_max']:.1f} s)"
        )
    return cover, over


def plot(worlds: dict[int, dict[str, list[dict[str, Any]]]], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    ids = sorted(worlds)
    fig, ax = plt.subplots(figsize=(10, 4))
    for key, label in ROWS:
        if key == "floor" or not all(key in worlds[w] for w in ids):
            continue
        ys = [np.mean([r["mean"] for r in worlds[w][key]]) for w in ids]
        ax.plot(range(len(ids)), ys, ".", label=label, alpha=0.8)
    if all("floor" in worlds[w] for w in ids):
        ax.plot(
            range(len(ids)),
            [worlds[w]["floor"][0]["mean"] for w in ids],
            "k_",
            ms=10,
            label="floor",
        )
    ax.set_yscale("log")
    ax.set_xlabel("world (sorted by seed)")
    ax.set_ylabel("mean position error, m")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    path = out / "worlds_mean_error.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    fig, ax = plt.subplots(figsize=(6, 4))
    for key, label in ROWS:
        errs = [
            np.asarray(r["errors"])
            for w in ids
            for r in worlds[w].get(key, [])[:1]
            if r.get("errors") is not None
        ]
        if not errs:
            continue
        e = np.sort(np.concatenate(errs))
        ax.plot(e, np.linspace(0, 1, e.size), label=label)
    ax.set_xscale("log")
    ax.set_xlabel("position error, m")
    ax.set_ylabel("fraction of steps")
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = out / "worlds_error_cdf.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    written.append(path)
    return written


# --------------------------------------------------------------------------- command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--count", type=int, default=100, help="number of worlds")
    p.add_argument("--seed", type=int, default=0, help="first world seed")
    p.add_argument("--seeds", type=int, default=3, help="filter seeds of full and full-nb")
    p.add_argument("--steps", type=int, default=STEPS, help="steps per world")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes")
    p.add_argument("--out", type=Path, default=Path("results/worlds"), help="results folder")
    p.add_argument(
        "--cache", type=Path, default=None, help="floor cache folder (default OUT/floor-cache)"
    )
    p.add_argument("--no-floor", action="store_true", help="skip the floor (no ratios)")
    p.add_argument(
        "--floor-pf-worlds",
        type=int,
        default=None,
        metavar="K",
        help="compute floor (a), the 50,000-particle run, on the first K worlds only (about "
        "3 CPU-minutes per world here); the others take floor (b) alone, and the table "
        "gives the K worlds with the whole floor on lines of their own",
    )
    p.add_argument(
        "--ekf-floor-only",
        action="store_true",
        help="floor (b) only: the EKF, without the 50,000-particle run",
    )
    p.add_argument("--only", nargs="+", metavar="KEY", help="run only these rows' runs")
    p.add_argument(
        "--faults",
        action="store_true",
        help="also run the data-fault rows (map-swap, map-moved, map-missing, beacon-off, "
        "id-burst: full, 2000, beacons, each against the world's clean full run of seed 0); "
        "about 5 more runs a world, half as long again",
    )
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    overrides_.add_argument(p)


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    for flag, value, least in (
        ("--count", args.count, 1),
        ("--seeds", args.seeds, 1),
        ("--steps", args.steps, 200),
        ("--jobs", args.jobs, 1),
        ("--seed", args.seed, 0),
    ):
        if value < least:
            print(f"error: {flag} must be at least {least}, got {value}", file=sys.stderr)
            return 2
    problem = overrides_.check(args.overrides)
    if problem is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    cache: Path = args.cache or out / "floor-cache"
    cache.mkdir(parents=True, exist_ok=True)
    digest = floor_digest()
    seeds = range(args.seed, args.seed + args.count)
    specs = {w: draw_world(w, n_steps=args.steps) for w in seeds}
    aliasing = {w: s.aliasing for w, s in specs.items()}
    jobs: list[tuple[int, Run]] = []
    for w in seeds:
        jobs += [(w, r) for r in world_runs(args.seeds, specs[w].n_beacons > 0)]
        if args.faults:
            jobs += [(w, r) for r in fault_runs(specs[w].n_beacons > 0)]
    if args.only:
        jobs = [(w, r) for w, r in jobs if r.key in args.only]
    results: list[dict[str, Any]] = []
    floor_jobs: list[tuple[int, Run, Path]] = []
    if not args.no_floor:
        for w in seeds:
            for r in floor_runs():
                if r.key == "floor-pf" and (
                    args.ekf_floor_only
                    or (args.floor_pf_worlds is not None and w >= args.seed + args.floor_pf_worlds)
                ):
                    continue
                path = cache / f"{r.key}-w{w}-n{args.steps}-{digest}.json"
                if path.exists():
                    results.append(json.loads(path.read_text()))
                else:
                    floor_jobs.append((w, r, path))
    t0 = time.perf_counter()
    bench_s = 0.0
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        # the floor's long runs first, so that they do not trail at the end
        futures: dict[Any, tuple[int, Run, Path | None]] = {
            pool.submit(run_job, w, r, args.steps): (w, r, p) for w, r, p in floor_jobs
        }
        futures.update(
            {pool.submit(run_job, w, r, args.steps, args.overrides): (w, r, None) for w, r in jobs}
        )
        for fut in tqdm(as_completed(futures), total=len(futures), desc="worlds", unit="run"):
            result = fut.result()
            _, r, where = futures[fut]
            if where is not None:
                where.write_text(json.dumps(result))
            else:
                bench_s += result["wall_s"]
            results.append(result)
    wall = time.perf_counter() - t0
    worlds = per_world(results)
    summary = summarize(worlds, aliasing)
    table = markdown(
        summary, count=args.count, seed=args.seed, n_seeds=args.seeds, steps=args.steps
    )
    timing = (
        f"wall {wall:.0f} s with {args.jobs} workers ({len(floor_jobs)} floor runs computed, "
        f"{sum(1 for r in results if r['key'] in FLOORS) - len(floor_jobs)} from the cache); "
        f"the {len(jobs)} strategy runs took {bench_s:.0f} s of CPU "
        f"(≈ {bench_s / args.jobs / 60:.1f} min on {args.jobs} workers without the floor)"
    )
    if args.overrides:
        timing += "; filter runs with --set " + " --set ".join(args.overrides)
    (out / "worlds.md").write_text(table + "\n\n" + timing + "\n")
    slim = [{k: v for k, v in r.items() if k != "errors"} for r in results]
    (out / "worlds.json").write_text(
        json.dumps(
            {
                "count": args.count,
                "seed": args.seed,
                "steps": args.steps,
                "wall_s": wall,
                "overrides": list(args.overrides),
                "summary": summary,
                "worlds": {str(w): specs[w].describe() for w in seeds},
                "runs": slim,
            },
            indent=1,
        )
    )
    if not args.no_plots:
        written = plot(worlds, out)
        print("plots: " + ", ".join(str(p) for p in written))
    print(table)
    print(timing)
    print(f"wrote {out / 'worlds.md'} and {out / 'worlds.json'}")
    return 0
