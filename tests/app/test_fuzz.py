"""Property-based fuzzing of the whole public and admin API from its own OpenAPI schema
(schemathesis strategies driven by hypothesis): valid and invalid inputs for every
operation, and the service never answers with a 5xx.

Runs authenticated (so the admin API is reached past its login) on a throwaway database
that already holds a token study and a caption study with a participant, so small ids
exist. schemathesis' own pytest plugin does not support pytest 9 yet, so the operations
are walked here and each gets a hypothesis test of its own.
"""

from __future__ import annotations

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis.generation.case import Case
from study_helpers import ADMIN_TOKEN, consent_and_start, create_study, enter

ADMIN = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
EXAMPLES = 30
"""Examples per operation and mode (every operation, in both modes)."""


def _check(case: Case) -> None:
    response = case.call(headers={**(case.headers or {}), **ADMIN})
    assert response.status_code < 500, (
        f"{case.method} {case.formatted_path} -> {response.status_code}: {response.text[:500]}\n"
        f"{case.as_curl_command()}"
    )
    if response.status_code >= 400 and "json" in response.headers.get("content-type", [""])[0]:
        assert response.json().get("detail"), "a refusal must say why"


@pytest.mark.slow
def test_api_never_answers_5xx(client: TestClient, teams: dict[str, str]) -> None:
    token = create_study(client, ADMIN, conditions=[{"name": "T", "team": teams["human"]}])
    create_study(client, ADMIN, kind="caption", conditions=[])
    consent_and_start(client, enter(client, token["slug"], participant="fuzz"))
    schema = schemathesis.openapi.from_asgi("/openapi.json", client.app)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 10, operations
    fuzzed = 0
    for operation in operations:
        for mode in (schemathesis.GenerationMode.POSITIVE, schemathesis.GenerationMode.NEGATIVE):

            @given(case=operation.as_strategy(generation_mode=mode))
            @settings(
                max_examples=EXAMPLES,
                deadline=None,
                derandomize=True,  # the same examples in CI every run
                database=None,
                suppress_health_check=list(HealthCheck),
            )
            def fuzz(case: Case) -> None:
                _check(case)

            try:
                fuzz()
            except Unsatisfiable:  # nothing to break: an operation without parameters
                assert mode is schemathesis.GenerationMode.NEGATIVE, operation
                continue
            fuzzed += 1
    assert fuzzed > len(operations), fuzzed  # invalid inputs reached most operations too
