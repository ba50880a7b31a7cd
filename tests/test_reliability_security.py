"""The campaign's security rows (reliability.security), all of them, on a live console of their
own (≈ 1 min): every row holds and makes the requests it should; and the judges themselves
refuse what they must (a refusal that is no problem document, a secret or a personal field in a
log line)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from reliability.security import LOG_ROW, PERSONAL, ROWS, Row, app_routes, log_secrets, refusal, security_checks
from server.auth import ROLES


@pytest.fixture(scope="module")
def checks(tmp_path_factory):
    return security_checks(tmp_path_factory.mktemp("security"))


def test_every_security_row_holds(checks, tmp_path):
    rows = {row["id"]: row for row in checks["rows"]}
    assert list(rows) == [row_id for row_id, _, _ in ROWS] + [LOG_ROW[0]]
    for row in rows.values():
        assert row["held"] and not row["failures"], (row["id"], row["failures"])
    assert checks["held"]
    routes = app_routes(tmp_path / "enumerate")
    guarded = [roles for roles in routes.values() if roles != ["public"]]
    assert rows["auth-matrix"]["cases"] == sum(4 + len(set(ROLES) - set(roles)) for roles in guarded)
    assert rows["oversized"]["cases"] == 2 * sum(method in ("POST", "PUT") for method, _ in routes)
    assert rows["sign-in-rate"]["cases"] >= 50 and rows["traversal"]["cases"] >= 90
    assert rows["log-secrets"]["cases"] > 100  # lines read: the console logged every request


def test_a_refusal_must_be_a_problem_document_naming_a_field():
    problem = '{"status": 403, "detail": "no", "errors": [{"field": "Origin", "message": "no"}]}'
    assert refusal(403, "application/problem+json", problem, (401, 403)) is None
    assert "200" in refusal(200, "application/json", '{"items": []}', (401, 403))
    assert "as application/json" in refusal(403, "application/json", problem, (403,))
    assert "naming no field" in refusal(403, "application/problem+json", problem.replace("Origin", ""), (403,))
    assert "not a problem document" in refusal(404, "application/problem+json", "NOT FOUND", (404,))


def test_the_log_scan_finds_tokens_cookies_and_personal_fields(tmp_path):
    log = tmp_path / "server.log"
    lines = [
        'INFO uvicorn.access: 127.0.0.1:5 - "GET /api/v1/scans HTTP/1.1" 200',
        "INFO the cookie was s3cr3t-cookie-value",
        "DEBUG Authorization: Bearer udp_abc",
        f"INFO subject {{'age_years': {PERSONAL['age_years']}}}",
        f'INFO {{"sex": "{PERSONAL["sex"]}"}}',
        f"INFO bmi={PERSONAL['bmi']}",
        "INFO a subject of age 41.0, female",
    ]
    log.write_text("\n".join(lines) + "\n")
    row = Row(*LOG_ROW)
    log_secrets(SimpleNamespace(server=SimpleNamespace(log=log), secrets=["s3cr3t-cookie-value"]), row)
    assert row.cases == len(lines)
    assert [failure.split(":")[0] for failure in row.failures] == [f"server.log line {n}" for n in (2, 3, 4, 5, 6)]
    assert not row.result()["held"]
