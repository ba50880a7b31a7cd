"""The comfort questionnaires: a small FHIR R4 base and the summaries."""

from __future__ import annotations

import threading
import uuid
from typing import Any, Literal

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from server import fhir
from server.db import QuestionnaireRow, utcnow
from server.dependencies import PREFIX, QUESTIONNAIRE_ROLES, access, caller_of, links
from server.manager import TERMINAL, NotFound

_QUESTIONNAIRE_WRITES = threading.Lock()  # the one-response-a-scan check and its write, together

router = APIRouter()


fhir_json = {"content": {fhir.MEDIA_TYPE: {}}}
stored_response = {
    "description": "the response as stored",
    "content": {fhir.MEDIA_TYPE: {"schema": fhir.RESPONSE_SCHEMA}},
}
outcome = {
    "description": "an OperationOutcome naming the element",
    "content": {fhir.MEDIA_TYPE: {"schema": fhir.OPERATION_OUTCOME_SCHEMA}},
}


def fhir_response(resource: dict[str, Any], status: int = 200, **headers: str) -> JSONResponse:
    return JSONResponse(resource, status_code=status, media_type=fhir.MEDIA_TYPE, headers=headers or None)


@router.get(
    PREFIX + "/fhir/metadata", tags=["questionnaires"], **access(*QUESTIONNAIRE_ROLES), responses={200: fhir_json}
)
def capability_statement() -> JSONResponse:
    """The FHIR R4 CapabilityStatement of this small FHIR base."""
    return fhir_response(fhir.CAPABILITY_STATEMENT)


@router.get(
    PREFIX + "/fhir/Questionnaire/{questionnaire_id}",
    tags=["questionnaires"],
    **access(*QUESTIONNAIRE_ROLES),
    responses={200: fhir_json, 404: outcome},
)
def questionnaire(questionnaire_id: str) -> JSONResponse:
    """The comfort questionnaire (``ultradp-comfort``) as a FHIR R4 Questionnaire."""
    if questionnaire_id != fhir.QUESTIONNAIRE["id"]:
        return _not_found("Questionnaire", questionnaire_id)
    return fhir_response(fhir.QUESTIONNAIRE)


@router.post(
    PREFIX + "/fhir/QuestionnaireResponse",
    tags=["questionnaires"],
    status_code=201,
    **access(
        *QUESTIONNAIRE_ROLES, body={fhir.MEDIA_TYPE: fhir.RESPONSE_SCHEMA, "application/json": fhir.RESPONSE_SCHEMA}
    ),
    responses={
        200: stored_response,
        201: stored_response | links(ReadResponse=("get", "/fhir/QuestionnaireResponse/{response_id}", "response_id")),
    }
    | {code: outcome for code in (400, 409, 422)},
)
async def create_response(request: Request) -> JSONResponse:
    """Record a QuestionnaireResponse (``application/fhir+json``): strict JSON, valid FHIR R4,
    valid for the questionnaire, linked to its finished scan (``partOf: Procedure/<scan id>``)
    and subject (``subject: Patient/<id>``); faults come back as an OperationOutcome naming
    the element. One response per scan: a second is 409, unless its status is ``amended``,
    which replaces the first (200, same id)."""
    try:
        resource = fhir.parse_response(await request.body())
    except fhir.FhirInvalid as invalid:
        return fhir_response(fhir.operation_outcome(invalid.issues), invalid.status)
    return await run_in_threadpool(_record_response, request, resource)


def _record_response(request: Request, resource: Any) -> JSONResponse:
    manager, caller = request.app.state.manager, caller_of(request)

    def scan_subject(scan_id: str) -> str | None:
        try:
            row = manager.scan_row(scan_id)
        except NotFound:
            return None
        return row.subject_id if row.state in TERMINAL else None

    try:
        scan_id, answers = fhir.validate_response(resource, scan_subject)
    except fhir.FhirInvalid as invalid:
        return fhir_response(fhir.operation_outcome(invalid.issues), invalid.status)
    scan = manager.scan_row(scan_id)
    with _QUESTIONNAIRE_WRITES, request.app.state.db.session() as s:  # one check-then-write at a time
        existing = s.scalars(
            select(QuestionnaireRow)
            .where(QuestionnaireRow.scan_id == scan_id)
            .order_by(QuestionnaireRow.created_at.desc())
        ).first()
        if existing is not None and resource["status"] != "amended":
            return fhir_response(
                fhir.operation_outcome(
                    [
                        fhir.issue(
                            "QuestionnaireResponse.partOf[0].reference",
                            f"scan {scan_id} already has a response "
                            f"({existing.id}); post one with status amended to replace it",
                            "duplicate",
                        )
                    ]
                ),
                409,
            )
        response_id = existing.id if existing is not None else str(uuid.uuid4())
        version = int(existing.resource.get("meta", {}).get("versionId", "1")) + 1 if existing is not None else 1
        stored = {
            **resource,
            "id": response_id,
            "meta": {"versionId": str(version), "lastUpdated": utcnow().isoformat()},
        }
        if existing is None:
            s.add(
                QuestionnaireRow(
                    id=response_id,
                    scan_id=scan_id,
                    subject_id=scan.subject_id,
                    policy=scan.policy,
                    answers=answers,
                    resource=stored,
                    created_by=caller.token_id,
                )
            )
        else:
            existing.answers, existing.resource = answers, stored
    request.app.state.db.audit(
        "questionnaire" if existing is None else "questionnaire_amended",
        caller.token_id,
        caller.role,
        scan_id,
        response=response_id,
    )
    return fhir_response(
        stored, 201 if existing is None else 200, Location=f"{PREFIX}/fhir/QuestionnaireResponse/{response_id}"
    )


@router.get(
    PREFIX + "/fhir/QuestionnaireResponse/{response_id}",
    tags=["questionnaires"],
    **access(*QUESTIONNAIRE_ROLES),
    responses={200: stored_response, 404: outcome},
)
def read_response(request: Request, response_id: str) -> JSONResponse:
    """A recorded QuestionnaireResponse, as stored."""
    with request.app.state.db.session() as s:
        row = s.get(QuestionnaireRow, response_id[:36])
    if row is None:
        return _not_found("QuestionnaireResponse", response_id)
    return fhir_response(row.resource)


def _not_found(resource: str, resource_id: str) -> JSONResponse:
    """404 as FHIR says it: an OperationOutcome naming the id that names nothing."""
    issue = fhir.issue(f"{resource}.id", f"no {resource} {resource_id[:64]!r}", "not-found")
    return fhir_response(fhir.operation_outcome([issue]), 404)


@router.get(
    PREFIX + "/questionnaires/summary",
    tags=["questionnaires"],
    **access(*QUESTIONNAIRE_ROLES),
    responses={200: {"content": {"application/json": {}, "image/png": {}}}},
)
def questionnaire_summary(request: Request, format: Literal["json", "png"] = "json") -> Response:  # noqa: A002
    """Per policy and scale: mean, spread (sample sd) and n of the recorded answers;
    ``format=png``: the same as a bar chart (mean ± sd), as the paper's figure."""
    with request.app.state.db.session() as s:  # one response a scan: its latest
        latest = {
            r.scan_id: (r.policy, r.answers)
            for r in s.scalars(select(QuestionnaireRow).order_by(QuestionnaireRow.created_at))
        }
    document = fhir.summary(list(latest.values()))
    if format == "png":
        return Response(fhir.summary_png(document), media_type="image/png")
    return JSONResponse(document)
