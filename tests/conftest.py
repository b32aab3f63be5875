"""Fixtures shared by the test folders: ``stack``, real processes on loopback
(see server.experiments.stack)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from server.experiments.stack import LocalStack


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[LocalStack]:
    s = LocalStack(tmp_path)
    try:
        yield s
    finally:
        s.close()
