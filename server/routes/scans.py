"""Scans: start (idempotent), list, read, abort, heartbeat."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import pathlib
import shutil
from typing import Annotated

from fastapi import APIRouter, Header, Path, Query, Request, Response
from fastapi.responses import JSONResponse

from server import repository
from server.auth import AuthError
from server.db import AuditRow, Database, ScanRow
from server.dependencies import ALL, PREFIX, PRINTABLE, SCAN_ID, STARTERS, STATES, WATCHERS, access, caller_of, links
from server.manager import TERMINAL
from server.problems import Problem
from server.schemas import (
    POLICY_SPEC,
    SUBJECT_ID,
    ScanCreate,
    ScanDetail,
    ScanList,
    ScanSummary,
    scan_detail,
    scan_summary,
)
from ultradp.policies.registry import describe
from ultradp.sim.subject import Subject, load_subject, subject_names

MIN_FREE_BYTES = 256 * 2**20  # a 90 s scan records ≈ 30 MB

router = APIRouter()


@router.post(
    PREFIX + "/scans",
    tags=["scans"],
    status_code=202,
    response_model=ScanDetail,
    **access(*STARTERS),
    responses={
        202: links(
            GetScan=("get", "/scans/{scan_id}", "scan_id"),
            AbortScan=("post", "/scans/{scan_id}/abort", "scan_id"),
            Heartbeat=("post", "/scans/{scan_id}/heartbeat", "scan_id"),
        ),
        409: {"description": "robot stopped, queue full, or the same Idempotency-Key in flight"},
        422: {"description": "an invalid field, or an Idempotency-Key reused with another body"},
    },
)
def start_scan(
    body: ScanCreate,
    request: Request,
    idempotency_key: Annotated[str | None, Header(min_length=1, max_length=200, pattern=PRINTABLE)] = None,
) -> JSONResponse:
    """Queue a scan of a subject with a policy; 202 with its ``Location``."""
    state, caller = request.app.state, caller_of(request)
    db: Database = state.db
    body = body.model_copy(update={"policy": body.policy or state.settings.default_policy})
    body_hash = hashlib.sha256(json.dumps(body.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()
    if idempotency_key is not None:  # a replay answers as the original did, whatever changed since
        claim = repository.claim_idempotency_key(db, caller.token_id, idempotency_key, body_hash)
        if claim.outcome == "replay":
            return _accepted(claim.scan)
        if claim.outcome == "reused":
            raise Problem(422, "this Idempotency-Key was used with a different body", "header.Idempotency-Key")
        if claim.outcome == "in_flight":
            raise Problem(409, "a request with this Idempotency-Key is still in flight", "header.Idempotency-Key")
    try:
        subject = _resolve_subject(db, body.subject)
        _require_disk(state.settings.recordings_dir)
        try:
            policy = describe(body.policy)
        except (KeyError, ValueError) as error:
            raise Problem(422, str(error).strip("'\""), "body.policy") from None
        audit = AuditRow(
            action="scan_start",
            actor=caller.token_id,
            role=caller.role,
            detail={"subject": subject.id, "policy": body.policy},
        )
        row = state.manager.submit(subject, policy, body.options, caller.token_id, idempotency_key, audit)
    except BaseException:
        if idempotency_key is not None:  # a rejected request leaves no key behind
            repository.release_idempotency_key(db, caller.token_id, idempotency_key)
        raise
    return _accepted(row)


@router.get(PREFIX + "/scans", tags=["scans"], response_model=ScanList, **access(*WATCHERS))
def list_scans(
    request: Request,
    state: Annotated[str | None, Query(description=f"one of {', '.join(STATES)}")] = None,
    subject: Annotated[str | None, Query(max_length=64, pattern=SUBJECT_ID)] = None,
    policy: Annotated[str | None, Query(max_length=200, pattern=POLICY_SPEC)] = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
    cursor: Annotated[
        str | None, Query(max_length=100, pattern=PRINTABLE, description="the last page's next_cursor")
    ] = None,
) -> ScanList:
    """Scans, newest first, filtered; cursor pagination."""
    if state is not None and state not in STATES:
        raise Problem(422, f"state {state!r} is not one of {', '.join(STATES)}", "query.state")
    before = _decode_cursor(cursor) if cursor is not None else None
    rows, next_seq = repository.scans_page(request.app.state.db, limit, before, state, subject, policy)
    next_cursor = base64.urlsafe_b64encode(str(next_seq).encode()).decode() if next_seq is not None else None
    manager = request.app.state.manager
    return ScanList(items=[scan_summary(r, manager.live(r.id)) for r in rows], next_cursor=next_cursor)


@router.get(PREFIX + "/scans/{scan_id}", tags=["scans"], response_model=ScanDetail, **access(*WATCHERS))
def get_scan(request: Request, scan_id: Annotated[str, Path(max_length=36, pattern=SCAN_ID)]) -> ScanDetail:
    """One scan: state, end reason, progress, live metrics, safety events, versions, subject snapshot."""
    manager = request.app.state.manager
    return scan_detail(manager.scan_row(scan_id), manager.live(scan_id))


@router.post(
    PREFIX + "/scans/{scan_id}/abort",
    tags=["scans"],
    status_code=202,
    response_model=ScanSummary,
    **access(*ALL),
    responses={409: {"description": "the scan is already terminal"}},
)
def abort_scan(request: Request, scan_id: Annotated[str, Path(max_length=36, pattern=SCAN_ID)]) -> JSONResponse:
    """Abort: a queued scan is cancelled; a running one retracts ≥ 20 mm, then ends ``aborted``."""
    manager, caller = request.app.state.manager, caller_of(request)
    state = manager.abort(scan_id)
    request.app.state.db.audit("scan_abort", caller.token_id, caller.role, scan_id, state=state)
    summary = scan_summary(manager.scan_row(scan_id), manager.live(scan_id))
    if summary.state not in TERMINAL:  # the state the abort put it in, not the one it is leaving
        summary.state = state
    return JSONResponse(summary.model_dump(mode="json"), status_code=202)


@router.post(
    PREFIX + "/scans/{scan_id}/heartbeat",
    tags=["scans"],
    status_code=204,
    **access(*STARTERS),
    responses={409: {"description": "the scan is not running"}},
)
def heartbeat(request: Request, scan_id: Annotated[str, Path(max_length=36, pattern=SCAN_ID)]) -> Response:
    """Keep a scan that asked for heartbeats (``options.heartbeat_timeout_s``) alive."""
    manager = request.app.state.manager
    row = manager.scan_row(scan_id)
    if row.created_by != caller_of(request).token_id:
        raise AuthError(403, "only the client that started a scan sends its heartbeats", "Authorization")
    manager.heartbeat(scan_id)
    return Response(status_code=204)


def _accepted(row: ScanRow) -> JSONResponse:
    body = scan_detail(row, None).model_dump(mode="json")
    return JSONResponse(body, status_code=202, headers={"Location": f"{PREFIX}/scans/{row.id}"})


def _require_disk(recordings: pathlib.Path) -> None:
    """503 while the recordings folder cannot take a scan (unwritable, or under 256 MB free)."""
    try:
        free = shutil.disk_usage(recordings).free
    except OSError:
        free = 0
    if free < MIN_FREE_BYTES or not os.access(recordings, os.W_OK):
        raise Problem(503, "the recordings disk is full or unavailable; retry later", "disk", {"Retry-After": "30"})


def _decode_cursor(cursor: str) -> int:
    try:
        seq = int(base64.urlsafe_b64decode(cursor.encode()).decode())
    except (ValueError, UnicodeDecodeError):
        seq = -1
    if not 0 < seq < 2**62:
        raise Problem(422, f"cursor {cursor!r} is not a cursor this server issued", "query.cursor")
    return seq


def _resolve_subject(db: Database, subject_id: str) -> Subject:
    document = repository.stored_subject(db, subject_id)
    if document is not None:
        return Subject.from_dict(document)
    if subject_id in subject_names():
        return load_subject(subject_id)
    raise Problem(422, f"unknown subject {subject_id!r}; GET {PREFIX}/subjects lists them", "body.subject")
