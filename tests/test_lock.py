"""The lock files agree with pyproject.toml, and the venv holds exactly the locked set.

``requirements/dev.lock`` (everything: runtime, dev extras, the build tools) and
``requirements/runtime.lock`` (what the image runs) are written by ``make lock``. Adding a
dependency to pyproject.toml without locking it, or editing a lock by hand past a bound,
fails here; so does a venv that drifted from the lock (skipped under ``make test-latest``,
which runs the suite unlocked on purpose).
"""

from __future__ import annotations

import importlib.metadata
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from packaging.markers import default_environment
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
DEV_LOCK = ROOT / "requirements" / "dev.lock"
RUNTIME_LOCK = ROOT / "requirements" / "runtime.lock"
BUILD_IN = ROOT / "requirements" / "build.in"

_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==([^\s;\\]+)\s*(;[^\\]*)?\\?$")


@dataclass(frozen=True)
class Pin:
    version: Version
    hashes: int


def read_lock(path: Path) -> dict[str, Pin]:
    """``{canonical name: Pin}`` of a hashed lock file; every entry must carry a hash."""
    pins: dict[str, Pin] = {}
    current: str | None = None
    for n, raw in enumerate(path.read_text().splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("--hash=sha256:"):
            assert current is not None, f"{path.name}:{n}: a hash before any pin"
            pin = pins[current]
            pins[current] = Pin(pin.version, pin.hashes + 1)
            continue
        m = _PIN.match(line)
        assert m, f"{path.name}:{n}: not a `name==version` pin: {line!r}"
        name = canonicalize_name(m.group(1))
        assert name not in pins, f"{path.name}:{n}: {name} pinned twice"
        pins[name] = Pin(Version(m.group(2)), 0)
        current = name
    return pins


def declared(*, dev: bool) -> list[Requirement]:
    """pyproject.toml's dependencies (and dev extras), the build system's and build.in's."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    reqs = [*project["project"]["dependencies"], *project["build-system"]["requires"]]
    if dev:
        reqs += project["project"]["optional-dependencies"]["dev"]
    for raw in BUILD_IN.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if line:
            reqs.append(line)
    return [Requirement(r) for r in reqs]


@pytest.mark.parametrize(("lock", "dev"), [(DEV_LOCK, True), (RUNTIME_LOCK, False)])
def test_every_declared_dependency_is_locked_within_its_bound(lock: Path, dev: bool) -> None:
    pins = read_lock(lock)
    env = default_environment()
    for req in declared(dev=dev):
        if req.marker is not None and not req.marker.evaluate(env):
            continue
        name = canonicalize_name(req.name)
        assert name in pins, f"{req} is declared but not in {lock.name}: run `make lock`"
        version = pins[name].version
        assert req.specifier.contains(version, prereleases=True), (
            f"{lock.name} pins {name}=={version}, outside pyproject's bound {req}"
        )


@pytest.mark.parametrize("lock", [DEV_LOCK, RUNTIME_LOCK])
def test_every_pin_carries_hashes(lock: Path) -> None:
    pins = read_lock(lock)
    assert len(pins) > 10
    assert not [name for name, pin in pins.items() if pin.hashes == 0]


def test_the_runtime_lock_is_the_dev_locks_runtime_part() -> None:
    dev, runtime = read_lock(DEV_LOCK), read_lock(RUNTIME_LOCK)
    assert runtime.keys() <= dev.keys(), sorted(runtime.keys() - dev.keys())
    differ = {n: (runtime[n].version, dev[n].version) for n in runtime}
    assert {n: v for n, v in differ.items() if v[0] != v[1]} == {}
    # The dev tools stay out of the image.
    assert not {"pytest", "mypy", "ruff", "uv"} & runtime.keys()


def test_the_lock_readers_catch_what_they_are_for(tmp_path: Path) -> None:
    bad = tmp_path / "bad.lock"
    bad.write_text("numpy>=1.26 \\\n    --hash=sha256:00\n")
    with pytest.raises(AssertionError, match="not a `name==version` pin"):
        read_lock(bad)
    twice = tmp_path / "twice.lock"
    twice.write_text("numpy==2.0 \\\n    --hash=sha256:00\nNumPy==2.1\n")
    with pytest.raises(AssertionError, match="pinned twice"):
        read_lock(twice)
    ok = tmp_path / "ok.lock"
    ok.write_text("numpy==2.0 ; python_version >= '3.11' \\\n    --hash=sha256:00\nfoo==1\n")
    assert read_lock(ok) == {"numpy": Pin(Version("2.0"), 1), "foo": Pin(Version("1"), 0)}


@pytest.mark.skipif(
    os.environ.get("BEACONLOC_TEST_UNLOCKED") == "1",
    reason="make test-latest runs the suite against unlocked, newest releases on purpose",
)
def test_the_venv_holds_exactly_the_locked_versions() -> None:
    pins = read_lock(DEV_LOCK)
    installed = {
        canonicalize_name(d.metadata["Name"]): Version(d.version)
        for d in importlib.metadata.distributions()
    }
    installed.pop("beaconloc", None)
    wrong = {n: (str(v), str(pins[n].version)) for n, v in installed.items() if n in pins}
    assert {n: v for n, v in wrong.items() if v[0] != v[1]} == {}
    assert sorted(installed.keys() - pins.keys()) == []
    assert sorted(pins.keys() - installed.keys()) == []
