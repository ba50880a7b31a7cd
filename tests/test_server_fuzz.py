"""schemathesis against the console's own OpenAPI document, on a live server (a bounded run):
no 500, every 4xx a problem document naming the field, no state changed by a rejected request."""

from __future__ import annotations

import httpx
import pytest
import schemathesis
import sqlalchemy
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from live_server import LiveServer
from schemathesis import GenerationMode

EXAMPLES = 15  # per operation and generation mode: a bounded run for `make test`
ROLES_TRIED = ("clinician", "admin")  # between them every route admits one of the two, or neither


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = LiveServer(tmp_path_factory.mktemp("console"), "--unpaced").start()
    yield server
    server.kill()


@pytest.fixture(scope="module")
def api_schema(live):
    document = httpx.get(f"{live.url}/api/v1/openapi.json", headers={"Authorization": f"Bearer {live.tokens['admin']}"})
    return schemathesis.openapi.from_dict(document.raise_for_status().json())


def snapshot(live: LiveServer) -> dict:
    """What a request could change: rows that exist, settings, keys, tokens, sessions, the audit log
    (not a scan's own progress, which the scan loop moves on its own)."""
    engine = sqlalchemy.create_engine(live.database_url)
    with engine.connect() as c:
        state = {
            "scans": sorted(c.exec_driver_sql("SELECT id, policy, subject_id FROM scans").fetchall()),
            "subjects": sorted(c.exec_driver_sql("SELECT id FROM subjects").fetchall()),
            "keys": sorted(c.exec_driver_sql("SELECT caller, key FROM idempotency_keys").fetchall()),
            "settings": sorted(c.exec_driver_sql("SELECT key, value FROM settings").fetchall()),
            "tokens": sorted(c.exec_driver_sql("SELECT id, revoked_at FROM tokens").fetchall()),
            "sessions": c.exec_driver_sql("SELECT count(*) FROM sessions").scalar(),
            "audit": c.exec_driver_sql("SELECT count(*) FROM audit_log").scalar(),
            "questionnaires": c.exec_driver_sql("SELECT count(*) FROM questionnaire_responses").scalar(),
        }
    engine.dispose()
    return state


def check(case, live: LiveServer) -> None:
    for role in ROLES_TRIED:
        before = snapshot(live)
        response = case.call(base_url=live.url, headers={"Authorization": f"Bearer {live.tokens[role]}"})
        assert response.status_code < 500, (case.as_curl_command(), response.text)
        if 400 <= response.status_code < 500:
            content_type = {k.lower(): v for k, v in response.headers.items()}["content-type"][0]
            if content_type.startswith("application/fhir+json"):  # the FHIR routes answer in FHIR's terms
                outcome = response.json()
                assert outcome["resourceType"] == "OperationOutcome", response.text
                assert outcome["issue"] and all(i["diagnostics"] and i["expression"] for i in outcome["issue"])
            else:
                assert content_type.startswith("application/problem+json"), response.text
                problem = response.json()
                assert problem["status"] == response.status_code and problem["detail"]
                assert problem["errors"] and all(e["field"] and e["message"] for e in problem["errors"]), problem
            assert snapshot(live) == before, (case.as_curl_command(), response.status_code)


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_the_api_never_fails_and_rejections_change_nothing(api_schema, live, mode):
    operations = [result.ok() for result in api_schema.get_all_operations()]
    assert len(operations) >= 15
    fuzzed = 0
    for operation in operations:

        @given(case=operation.as_strategy(mode))
        @settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None)
        def fuzz(case):
            check(case, live)

        try:
            fuzz()
            fuzzed += 1
        except Unsatisfiable:  # negative mode: an operation without parameters has no invalid input
            assert mode == GenerationMode.NEGATIVE
    assert fuzzed >= (len(operations) if mode == GenerationMode.POSITIVE else 8), fuzzed
