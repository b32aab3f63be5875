"""``beaconloc bench merge``: time to merge a mapping session's landmarks into a stored
map (:func:`server.core.map_merge.merge_landmarks`, what finishing a session with
``{"existing": "merge"}`` runs), against the map's and the session's size.

Half of each session's landmarks are noisy copies of map landmarks (σ 3 cm), half new.
Median of ``--runs`` calls per size; the map's covariances are 5 cm, the session's 4 cm.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from server.core.map_merge import MapLandmarks, merge_landmarks

SIZES = ((20, 4), (10_000, 500), (100_000, 1_000))


def one_size(
    n_map: int, n_session: int, runs: int, rng: np.random.Generator
) -> tuple[float, int, int, int]:
    """(median seconds, matched, added, kept) of merging a random session into a map."""
    side = np.sqrt(n_map) * 0.5  # about 4 landmarks per m²
    xy = rng.uniform(0.0, side, (n_map, 2))
    stored = MapLandmarks.build(
        np.arange(n_map), xy, np.tile(0.05**2 * np.eye(2), (n_map, 1, 1)), np.full(n_map, 5)
    )
    rows = rng.choice(n_map, n_session // 2, replace=False)
    seen = xy[rows] + rng.normal(0.0, 0.03, (len(rows), 2))
    new = rng.uniform(0.0, side, (n_session - len(rows), 2))
    session = MapLandmarks.build(
        np.arange(n_session) + 10**9,
        np.concatenate([seen, new]),
        np.tile(0.04**2 * np.eye(2), (n_session, 1, 1)),
        np.full(n_session, 3),
    )
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        out = merge_landmarks(stored, session)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out.matched, out.added, out.kept


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=5, help="merges per size; medians")
    p.add_argument("--seed", type=int, default=0, help="seed of the random maps")


def run(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    print(f"bench merge: median of {args.runs} merges per size")
    print("| map landmarks | session landmarks | median ms | matched | added | kept |")
    print("|---|---|---|---|---|---|")
    for n_map, n_session in SIZES:
        t, matched, added, kept = one_size(n_map, n_session, max(1, args.runs), rng)
        print(f"| {n_map:,} | {n_session:,} | {t * 1e3:.1f} | {matched} | {added} | {kept} |")
    return 0
