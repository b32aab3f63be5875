"""The rendezvous assignment of robots to server instances (server.protocol.rendezvous)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from collections import Counter

import pytest

from server.protocol.rendezvous import owner, weight

ROBOTS = [f"r{i}" for i in range(1000)]
THREE = ["alpha", "bravo", "charlie"]


def test_the_owner_is_the_same_in_another_process() -> None:
    # Python's hash() is salted per process; the assignment must not be.
    code = (
        "from server.protocol.rendezvous import owner;"
        f"print(','.join(owner(r, {THREE!r}) for r in {ROBOTS[:200]!r}))"
    )
    outs = set()
    for seed in ("1", "2"):
        out = subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={"PYTHONHASHSEED": seed, **_env()},
        )
        outs.add(out.stdout.strip())
    here = ",".join(owner(r, THREE) for r in ROBOTS[:200])
    assert outs == {here}


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k != "PYTHONHASHSEED"}


def test_a_known_weight_does_not_change() -> None:
    # Pinned: a change of hash would reassign every robot of a running fleet on upgrade.
    assert weight("r1", "alpha") == int.from_bytes(
        hashlib.blake2b(b"alpha\x00r1", digest_size=8).digest(), "big"
    )


def test_order_and_duplicates_of_the_instances_do_not_matter() -> None:
    for r in ROBOTS[:100]:
        assert owner(r, THREE) == owner(r, reversed(THREE)) == owner(r, [*THREE, *THREE])


def test_1000_robots_over_3_instances_are_balanced() -> None:
    counts = Counter(owner(r, THREE) for r in ROBOTS)
    assert set(counts) == set(THREE)
    for n in counts.values():
        assert abs(n - 1000 / 3) <= 0.05 * 1000, counts  # within 5 % of the fleet


def test_a_leaving_instance_moves_only_its_own_robots() -> None:
    before = {r: owner(r, THREE) for r in ROBOTS}
    after = {r: owner(r, ["alpha", "charlie"]) for r in ROBOTS}
    moved = {r for r in ROBOTS if before[r] != after[r]}
    assert moved == {r for r in ROBOTS if before[r] == "bravo"}


def test_a_joining_instance_takes_about_its_share_and_only_for_itself() -> None:
    before = {r: owner(r, THREE) for r in ROBOTS}
    after = {r: owner(r, [*THREE, "delta"]) for r in ROBOTS}
    moved = [r for r in ROBOTS if before[r] != after[r]]
    assert all(after[r] == "delta" for r in moved)
    assert abs(len(moved) - 1000 / 4) <= 0.05 * 1000, len(moved)


def test_one_instance_owns_everything_and_none_is_an_error() -> None:
    assert {owner(r, ["solo"]) for r in ROBOTS} == {"solo"}
    with pytest.raises(ValueError, match="no live instance"):
        owner("r1", [])
