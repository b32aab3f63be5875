"""Fixtures shared by the test folders: ``stack``, real processes on loopback
(see server.experiments.stack). Hypothesis runs without its per-example deadline (200 ms
by default): a busy machine must not fail a test for being slow."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings

from server.experiments.stack import LocalStack

settings.register_profile("beaconloc", deadline=None)
settings.load_profile("beaconloc")


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[LocalStack]:
    s = LocalStack(tmp_path)
    try:
        yield s
    finally:
        s.close()
