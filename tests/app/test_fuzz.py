"""Property-based fuzzing of the whole public and admin API from its own OpenAPI schema
(schemathesis strategies driven by hypothesis): valid and invalid inputs for every
operation, with and without the admin's bearer token, and every schemathesis check that
applies: no 5xx, each status code and content type documented, each body (errors included)
matching its declared schema, invalid data refused and valid data accepted.

Runs on a throwaway database that already holds a token study and a caption study with a
participant, so small ids exist. schemathesis' own pytest plugin does not support pytest 9
yet, so the operations are walked here and each gets a hypothesis test of its own.
"""

from __future__ import annotations

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.case import Case
from schemathesis.schemas import APIOperation
from study_helpers import ADMIN_TOKEN, consent_and_start, create_study, enter

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
EXAMPLES = 40
"""Examples per operation, mode and credential (every operation, four ways: about a minute)."""
MODES = (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE)
CHECKS = schemathesis.Config.from_dict(
    {
        "checks": {
            "positive_data_acceptance": {"expected-statuses": ["2xx", 401, 404, 409, 422, 429]}
        }
    }
)
"""Every built-in check, as configured by default, but one: schema-valid data may also get
401 (no token), 404 (no such study, team or image), 409 (a started study), 429 (a quota)
or 422, from the rules JSON Schema cannot state (two *different* images, a caption that is
empty once invisible characters are removed, a token study needs a group); each with the
error body, which the other checks hold to the schema."""


def _fuzz(
    operation: APIOperation, mode: schemathesis.GenerationMode, credentials: dict[str, str]
) -> None:
    """Run ``EXAMPLES`` generated cases of ``operation`` through every check."""

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        derandomize=True,  # the same examples in CI every run
        database=None,
        suppress_health_check=list(HealthCheck),
    )
    def fuzz(case: Case) -> None:
        case.call_and_validate(headers={**dict(case.headers or {}), **credentials})

    fuzz()


@pytest.mark.slow
def test_api_conforms_to_its_schema_under_fuzzing(
    client: TestClient, teams: dict[str, str]
) -> None:
    token = create_study(client, ADMIN, conditions=[{"name": "T", "team": teams["human"]}])
    create_study(client, ADMIN, kind="caption", conditions=[])
    consent_and_start(client, enter(client, token["slug"], participant="fuzz"))
    schema = schemathesis.openapi.from_asgi("/openapi.json", client.app, config=CHECKS)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10, operations
    fuzzed, failures = 0, []
    for operation in operations:
        for mode in MODES:
            for credentials in (ADMIN, {}):
                try:
                    _fuzz(operation, mode, credentials)
                except Unsatisfiable:  # nothing to break: an operation without parameters
                    assert mode is schemathesis.GenerationMode.NEGATIVE, operation
                    continue
                except (Exception, BaseExceptionGroup) as exc:  # all findings, not the first
                    failures.append(f"{operation.label} {mode.value} {bool(credentials)}: {exc}")
                fuzzed += 1
    assert not failures, "\n\n".join(failures)
    assert fuzzed > 2 * len(operations), fuzzed  # invalid inputs reached most operations too
