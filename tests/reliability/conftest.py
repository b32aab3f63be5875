"""Fixtures of the reliability tests that run real processes (see server.experiments.stack)."""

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
