"""Fixtures shared by the test folders: ``stack``, real processes on loopback
(see beaconloc.stack). Hypothesis runs without its per-example deadline (200 ms
by default): a busy machine must not fail a test for being slow.

A run started in the background by a shell without job control (a CI step, a script's
``&``) inherits SIGINT ignored, and so would every process it starts: the demo and the
stack's processes, which the tests stop with SIGINT as Ctrl-C would, then run on until
killed. The run restores SIGINT, so that they start with it.

``pg_server``: one PostgreSQL server per session (tests/pgserver.py) for the tests that run
on both store backends."""

from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest
from hypothesis import settings

from beaconloc.stack import LocalStack
from tests.pgserver import PgServer, find_problem

settings.register_profile("beaconloc", deadline=None)
settings.load_profile("beaconloc")

if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[LocalStack]:
    s = LocalStack(tmp_path)
    try:
        yield s
    finally:
        s.close()


@pytest.fixture(scope="session")
def pg_server() -> Iterator[PgServer]:
    """A PostgreSQL server for the whole session (tests/pgserver.py), stopped at its end;
    skipped, saying why, where none can be started (a failure under .ci/run)."""
    problem = find_problem()
    if problem is not None:
        if os.environ.get("BEACONLOC_TEST_PG_REQUIRED") == "1":
            pytest.fail(f"BEACONLOC_TEST_PG_REQUIRED=1, but {problem}")
        pytest.skip(problem)
    server = PgServer()
    try:
        yield server
    finally:
        server.stop()
