"""Property-based REST run (schemathesis) against the app's own OpenAPI document, in
process over a real SQLite file and a running service with a localized robot: no 5xx,
every status code and body as the document says. Bounded examples, fixed seed.

Left out: schemathesis's ``positive_data_acceptance`` (a schema-valid request must get a
2xx). The document is looser than the validation in places it cannot express (a 2×2
``cov``, a relocalize mode's required fields, the id pattern of path parameters), and
those requests rightly get a 422 that says why."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.specs.openapi.checks import positive_data_acceptance

from clients.sim.config import SimConfig
from clients.sim.world import simulate
from server.api.app import create_app

from .support import Robot, make_stack, wait_for

TOKEN = "schemathesis-token-0123456789"
EXAMPLES = 20


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    world = simulate(SimConfig(n_landmarks=20, n_beacons=6, n_steps=60), 2)
    tmp: Path = tmp_path_factory.mktemp("openapi")
    with make_stack(tmp, world, n_particles=100) as (service, bus):
        robot = Robot(bus, "r1", world)
        robot.run(30)  # a robot with a pose, so its routes can answer 200
        wait_for(lambda: "r1" in service.robot_ids() and service.pose("r1") is not None)
        app = create_app(service, api_token=TOKEN, max_body_bytes=1 << 20)
        yield schemathesis.openapi.from_asgi("/openapi.json", app)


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
