"""Property-based REST run (schemathesis) against the app's own OpenAPI document, in
process over a real SQLite file and a running service with a localized robot: no 5xx,
every status code and body as the document says. Bounded examples, fixed seed.

Two runs are in the suite: a walk of every operation with hypothesis-generated bodies, and
schemathesis's *coverage* phase (boundary and off-by-one values of every constraint the
document states, about 1,200 cases). All four phases — examples, coverage, fuzzing,
stateful — run when ``BEACONLOC_SCHEMATHESIS_CASES`` asks for at least that many
generated cases (e.g. ``BEACONLOC_SCHEMATHESIS_CASES=5000 pytest
tests/reliability/test_openapi_property.py -k all_phases -s``; it prints the count).

Left out: schemathesis's ``positive_data_acceptance`` (a schema-valid request must get a
2xx). The document is looser than the validation in places it cannot express (a 2×2
``cov``, a relocalize mode's required fields, the id pattern of path parameters), and
those requests rightly get a 422 that says why."""

from __future__ import annotations

import collections
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.config import SchemathesisConfig
from schemathesis.engine import events, from_schema
from schemathesis.specs.openapi.checks import positive_data_acceptance

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.api.app import create_app

from .support import Robot, make_stack, wait_for

TOKEN = "schemathesis-token-0123456789"
EXAMPLES = 20


CASES_ENV = "BEACONLOC_SCHEMATHESIS_CASES"


@pytest.fixture(scope="module")
def api_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    world = simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=60), 2)
    tmp: Path = tmp_path_factory.mktemp("openapi")
    with make_stack(tmp, world, n_particles=100) as (service, bus):
        robot = Robot(bus, "r1", world)
        robot.run(30)  # a robot with a pose, so its routes can answer 200
        wait_for(lambda: "r1" in service.robot_ids() and service.pose("r1") is not None)
        yield create_app(service, api_token=TOKEN, max_body_bytes=1 << 20)


@pytest.fixture(scope="module")
def api_schema(api_app: Any) -> object:
    return schemathesis.openapi.from_asgi("/openapi.json", api_app)


def run_phases(app: Any, phases: list[str], max_examples: int) -> tuple[dict[str, int], list[str]]:
    """Run schemathesis's engine over ``app`` in the given phases, with the token, every
    check but ``positive_data_acceptance`` (see the module docstring) and a fixed seed.
    Returns the generated cases per phase and one line per failed check or engine error."""
    config = SchemathesisConfig.from_dict(
        {
            "seed": 11,
            "headers": {"Authorization": f"Bearer {TOKEN}"},
            "generation": {"max-examples": max_examples},
            "phases": {
                name: {"enabled": name in phases}
                for name in ("examples", "coverage", "fuzzing", "stateful")
            },
            "checks": {"positive_data_acceptance": {"enabled": False}},
            "workers": 1,
        }
    )
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=config)
    cases: collections.Counter[str] = collections.Counter()
    failures: list[str] = []
    for event in from_schema(schema).execute():
        if isinstance(event, events.ScenarioFinished):
            cases[str(event.phase)] += len(event.recorder.cases)
            for nodes in event.recorder.checks.values():
                failures += [
                    f"{event.label}: {n.name}: {n.failure_info.failure}"[:2000]
                    for n in nodes
                    if n.failure_info is not None
                ]
        elif isinstance(event, events.NonFatalError | events.FatalError):
            failures.append(f"engine error: {event}"[:2000])
    return dict(cases), failures


def test_the_coverage_phase_finds_no_server_error_and_no_schema_violation(api_app: Any) -> None:
    """Boundary values of every stated limit (the bounds of ``server.protocol.bounds``)."""
    cases, failures = run_phases(api_app, ["coverage"], max_examples=5)
    assert cases.get("coverage", 0) >= 500, cases
    assert not failures, "\n\n".join(failures)


@pytest.mark.skipif(
    not os.environ.get(CASES_ENV), reason=f"set {CASES_ENV}=N (N ≥ 1000) to run all phases"
)
def test_all_phases_find_no_server_error_and_no_schema_violation(api_app: Any) -> None:
    wanted = int(os.environ[CASES_ENV])
    max_examples = max(5, wanted // 25)  # ~25 operations; coverage adds ~1,200 more
    phases = ["examples", "coverage", "fuzzing", "stateful"]
    cases, failures = run_phases(api_app, phases, max_examples)
    total = sum(cases.values())
    print(f"schemathesis: {total} cases {cases}, {len(failures)} failures")
    assert total >= wanted, cases
    assert all(cases.get(p, 0) > 0 for p in phases), cases
    assert not failures, "\n\n".join(failures)


def test_the_api_keeps_to_its_openapi_document(api_schema) -> None:
    """Each operation of the document in turn (schemathesis's pytest plugin does not
    load under this pytest, so the operations are walked here; the checks are its own)."""
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 20, [op.label for op in operations]
    failures = []
    for op in operations:

        @settings(
            max_examples=EXAMPLES,
            deadline=None,
            derandomize=True,
            database=None,
            suppress_health_check=list(HealthCheck),
        )
        @given(case=op.as_strategy())
        def check(case) -> None:
            case.call_and_validate(
                headers={"Authorization": f"Bearer {TOKEN}"},
                excluded_checks=[positive_data_acceptance],
            )

        try:
            check()
        except KeyboardInterrupt:
            raise
        except BaseException as err:  # collect every operation's failure, then report all
            failures.append(f"{op.label}: {err}")
    assert not failures, "\n\n".join(failures)
