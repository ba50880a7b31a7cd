"""The console's HTTP API, ``/api/v1`` (docs/api.md; the route × role table is docs/api.md).

Every route declares the roles it admits (:func:`access`); the declaration is both the check
and the ``x-roles`` entry of the OpenAPI document, from which docs/api.md's table is tested.
Handlers are plain functions (FastAPI runs them in its thread pool); the scan loop runs in the
:class:`~server.manager.ScanManager`'s own thread.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import hashlib
import json
import logging
import os
import pathlib
import re
import shutil
import sys
import threading
import uuid
from contextlib import asynccontextmanager
from datetime import timedelta
from typing import Annotated, Any, Literal

import httpx
import websockets.asyncio.client
from fastapi import Depends, FastAPI, Header, Path, Query, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.responses import FileResponse, JSONResponse
from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError
from starlette.concurrency import run_in_threadpool

from server import dicom, fhir, problems, ratings, replays, results
from server.auth import (
    COOKIE,
    ROLES,
    AuthError,
    Caller,
    SessionPolicy,
    SignInLimiter,
    TooManyAttempts,
    authenticate,
    bootstrap_tokens,
    check_origin,
    client_address,
    close_session,
    open_session,
)
from server.db import (
    AuditRow,
    Database,
    IdempotencyRow,
    QuestionnaireRow,
    ScanRow,
    SubjectRow,
    TokenRow,
    aware_utc,
    migrate,
    utc_text,
    utcnow,
)
from server.manager import TERMINAL, NotFound, ScanManager, current_limits
from server.problems import Problem
from server.schemas import (
    POLICY_SPEC,
    SUBJECT_ID,
    RatingScore,
    RatingSessionCreate,
    RobotAbort,
    RobotStatus,
    ScanCreate,
    ScanDetail,
    ScanList,
    ScanSummary,
    SessionCreate,
    SessionInfo,
    ViewReplayCreate,
    ViewReplayTime,
    scan_detail,
    scan_summary,
)
from server.settings import ServerSettings
from server.webhooks import Webhook, completed_event
from ultradp import __version__
from ultradp.control.safety import SafetyLimits
from ultradp.policies.registry import LEARNED, POLICIES, checkpoint_path, describe
from ultradp.sim.subject import Subject, load_subject, subject_names

log = logging.getLogger("ultradp.server")
PREFIX = "/api/v1"
IDEMPOTENCY_HOURS = 24
IN_FLIGHT_LIMIT = timedelta(seconds=60)  # a claim older than this with no scan was abandoned
MIN_FREE_BYTES = 256 * 2**20  # a 90 s scan records ≈ 30 MB
ALL = ROLES
WATCHERS = ("clinician", "operator", "integration")
STARTERS = ("clinician", "integration")
QUESTIONNAIRE_ROLES = ("clinician", "integration")  # record, submit and read questionnaires (docs/api.md)
RESULT_READERS = ("clinician", "operator", "integration", "admin", "rater")  # the blinded ratings' summary
SCAN_ID = r"^[A-Za-z0-9-]+$"  # a UUID; anything else of these characters is a 404
# The replays' scan id is looked up, never validated into a 422 or used as a path: anything that
# names no scan (a traversal, an absurd id) is a 404.
LookedUpId = Annotated[str, Path(description="the scan's id")]
PRINTABLE = r"^[\x21-\x7e]+$"  # visible ASCII: no NUL, no spaces
VIEW_FILE = re.compile(r"(?:[A-Za-z0-9_.-]+/)*[A-Za-z0-9_.-]*")  # a Viser client file (or its folder's index)
VIEW_FILE_MAX = 200  # characters
STATES = ("queued", "running", "retracting", "succeeded", "aborted", "failed", "interrupted")


_QUESTIONNAIRE_WRITES = threading.Lock()  # the one-response-a-scan check and its write, together


def access(*roles: str) -> dict[str, Any]:
    """The route's admitted roles: an authorising dependency and the ``x-roles`` OpenAPI entry."""

    def authorise(request: Request) -> Caller:
        caller = request.app.state.authenticate(request)
        if caller.role not in roles:
            raise AuthError(403, f"role {caller.role!r} may not {request.method} {request.url.path}", "Authorization")
        request.state.caller = caller
        return caller

    return {"dependencies": [Depends(authorise)], "openapi_extra": {"x-roles": list(roles)}}


def own_origins(request: Request | WebSocket) -> set[str]:
    """The origins a browser shows for this server: its loopback names and bind address at its
    port, and the configured ``allowed_origins``; never the request's own Host header, which a
    DNS-rebinding page controls."""
    settings = request.app.state.settings
    names = {"127.0.0.1", "localhost", "[::1]"} | ({settings.host} if settings.host not in ("0.0.0.0", "::") else set())
    return {f"{scheme}://{name}:{settings.port}" for name in names for scheme in ("http", "https")} | set(
        settings.allowed_origins
    )


def caller_of(request: Request) -> Caller:
    return request.state.caller


def create_app(settings: ServerSettings, manager: ScanManager | None = None) -> FastAPI:
    """The app for ``settings``; ``manager`` replaces the default scan manager (tests)."""
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    settings.data_dir.chmod(0o700)  # the database and the recordings name patients: the server's user only

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        migrate(settings.database_url)
        created = bootstrap_tokens(db, settings.tokens_file)
        if created:
            log.warning("first start: one token per role written to %s (mode 0600)", settings.tokens_file)
            if sys.stdout.isatty():  # shown to the person who started it, never to a log file
                print("\n".join(f"  {role:<12} {secret}" for role, secret in created.items()), flush=True)
        if settings.view:
            from server.view import LiveView

            app.state.manager.view = app.state.view = LiveView()
        app.state.manager.start()
        yield
        app.state.manager.shutdown()
        if app.state.view is not None:
            app.state.view.close()

    db = Database(settings.database_url)
    app = FastAPI(
        title="UltraDP console",
        version=__version__,
        lifespan=lifespan,
        openapi_url=None,
        docs_url=None,
        redoc_url=None,
        description="Start, abort and follow robotic carotid ultrasound scans.",
    )
    app.state.settings, app.state.db, app.state.view = settings, db, None
    app.state.manager = manager or ScanManager(
        db,
        settings.recordings_dir,
        paced=not settings.unpaced,
        queue_size=settings.queue_size,
        fault_injection=settings.fault_injection,
        default_policy=settings.default_policy,
    )

    app.state.session_policy = SessionPolicy(
        idle=timedelta(minutes=settings.session_idle_minutes), lifetime=timedelta(hours=settings.session_hours)
    )

    def authenticate_request(request: Request) -> Caller:
        return authenticate(
            db,
            request.method,
            request.headers.get("authorization"),
            request.cookies.get(COOKIE),
            request.headers.get("origin"),
            own_origins(request),
            app.state.session_policy,
        )

    if settings.webhook_url:
        webhook = Webhook(settings.webhook_url)
        app.state.manager.on_ended = lambda row: webhook.send(completed_event(row))
    app.state.authenticate = authenticate_request
    app.state.sign_in_limiter = SignInLimiter()
    problems.install(app)

    @app.middleware("http")
    async def no_store(request: Request, call_next):
        """Every answer of the API (scans, subjects, recordings, questionnaires) may carry a
        patient's data: no cache, shared or private, keeps it, unless a route says otherwise."""
        response = await call_next(request)
        if request.url.path.startswith(PREFIX + "/"):
            response.headers.setdefault("Cache-Control", "no-store")
        return response

    api = app  # routes carry the full path: the route × role test enumerates app.routes
    _health_routes(app)
    _session_routes(api)
    _scan_routes(api)
    _robot_routes(api)
    _catalogue_routes(api)
    _admin_routes(api)
    _telemetry_routes(api)
    _view_routes(api)
    _replay_routes(api)
    _questionnaire_routes(api)
    _rating_routes(api)
    _doc_routes(api, app)
    _console_routes(app)
    return app


# ------------------------------------------------------------------------------------ health
def _health_routes(app: FastAPI) -> None:
    @app.get("/healthz", tags=["health"], openapi_extra={"x-roles": ["public"]})
    def healthz() -> dict[str, str]:
        """The process answers."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"], openapi_extra={"x-roles": ["public"]})
    def readyz(request: Request) -> JSONResponse:
        """The database answers, the recordings folder is writable, the scan loop runs and the robot
        process waits for scans with the default policy loaded and warmed (the first scan starts at
        once)."""
        state = request.app.state
        robot = state.manager.robot_process
        checks = {
            "database": True,
            "recordings": True,
            "scan_loop": state.manager.alive,
            "robot": robot.ready,
            "default_policy": robot.ready and robot.warm_error is None,
        }
        try:
            state.db.ping()
        except Exception:
            checks["database"] = False
        probe = state.settings.recordings_dir / ".ready"
        try:
            probe.write_text("ok")
            probe.unlink()
        except OSError:
            checks["recordings"] = False
        ready = all(checks.values())
        body = {"status": "ready" if ready else "unavailable", "checks": checks}
        return JSONResponse(body, status_code=200 if ready else 503, headers=None if ready else {"Retry-After": "5"})


# ----------------------------------------------------------------------------------- sessions
def _session_routes(api: FastAPI) -> None:
    @api.post(PREFIX + "/session", tags=["session"], response_model=SessionInfo, openapi_extra={"x-roles": ["public"]})
    def sign_in(body: SessionCreate, request: Request, response: Response) -> SessionInfo:
        """Exchange a token for an HttpOnly, SameSite=Strict browser-session cookie; the server ends
        the session after ``session_idle_minutes`` without a request or ``session_hours`` at most."""
        db: Database = request.app.state.db
        check_origin(request.headers.get("origin"), own_origins(request))
        limiter, peer = request.app.state.sign_in_limiter, request.client.host if request.client else None
        client = client_address(
            peer, request.headers.get("x-forwarded-for"), request.app.state.settings.trusted_proxies
        )
        try:
            limiter.check(client, body.token)
        except TooManyAttempts as refused:
            raise Problem(429, str(refused), "body.token", {"Retry-After": str(refused.retry_after_s)}) from None
        try:
            cookie, token = open_session(db, body.token, request.app.state.session_policy)
        except AuthError:
            limiter.failed(client, body.token)
            raise
        response.set_cookie(COOKIE, cookie, httponly=True, samesite="strict", path="/",
                            secure=request.url.scheme == "https")  # fmt: skip  # no max_age: gone with the browser
        db.audit("sign_in", token.id, token.role)
        return _session_info(request, token)

    @api.get(PREFIX + "/session", tags=["session"], response_model=SessionInfo, **access(*ALL))
    def whoami(request: Request) -> SessionInfo:
        """Who the caller is: the role and name of the token behind the cookie (or header)."""
        with request.app.state.db.session() as s:
            token = s.get(TokenRow, caller_of(request).token_id)
        return _session_info(request, token)

    def _session_info(request: Request, token: TokenRow) -> SessionInfo:
        return SessionInfo(
            role=token.role,
            token_name=token.name,
            expires_at=aware_utc(token.expires_at),
            idle_minutes=request.app.state.settings.session_idle_minutes,
        )

    @api.delete(PREFIX + "/session", tags=["session"], status_code=204, **access(*ALL))
    def sign_out(request: Request) -> Response:
        """End the browser session (its cookie is cleared)."""
        close_session(request.app.state.db, request.cookies.get(COOKIE))
        response = Response(status_code=204)
        response.delete_cookie(COOKIE, path="/")
        return response


# -------------------------------------------------------------------------------------- scans
def _scan_routes(api: FastAPI) -> None:
    @api.post(
        PREFIX + "/scans",
        tags=["scans"],
        status_code=202,
        response_model=ScanDetail,
        **access(*STARTERS),
        responses={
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
            replay = _claim_key(db, caller.token_id, idempotency_key, body_hash)
            if replay is not None:
                return _accepted(replay)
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
                with db.session() as s:
                    s.execute(
                        delete(IdempotencyRow).where(
                            IdempotencyRow.caller == caller.token_id, IdempotencyRow.key == idempotency_key
                        )
                    )
            raise
        return _accepted(row)

    @api.get(PREFIX + "/scans", tags=["scans"], response_model=ScanList, **access(*WATCHERS))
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
        query = select(ScanRow).order_by(ScanRow.seq.desc()).limit(limit + 1)
        if cursor is not None:
            query = query.where(ScanRow.seq < _decode_cursor(cursor))
        if state is not None:
            query = query.where(ScanRow.state == state)
        if subject is not None:
            query = query.where(ScanRow.subject_id == subject)
        if policy is not None:
            query = query.where(ScanRow.policy == policy)
        with request.app.state.db.session() as s:
            rows = list(s.scalars(query))
        more = len(rows) > limit
        rows = rows[:limit]
        next_cursor = base64.urlsafe_b64encode(str(rows[-1].seq).encode()).decode() if more else None
        manager = request.app.state.manager
        return ScanList(items=[scan_summary(r, manager.live(r.id)) for r in rows], next_cursor=next_cursor)

    @api.get(PREFIX + "/scans/{scan_id}", tags=["scans"], response_model=ScanDetail, **access(*WATCHERS))
    def get_scan(request: Request, scan_id: Annotated[str, Path(max_length=36, pattern=SCAN_ID)]) -> ScanDetail:
        """One scan: state, end reason, progress, live metrics, safety events, versions, subject snapshot."""
        manager = request.app.state.manager
        return scan_detail(manager.scan_row(scan_id), manager.live(scan_id))

    @api.post(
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

    @api.post(PREFIX + "/scans/{scan_id}/heartbeat", tags=["scans"], status_code=204, **access(*STARTERS))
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


def _claim_key(db: Database, caller: str, key: str, body_hash: str) -> ScanRow | None:
    """Claim an Idempotency-Key: None if it is new (now in flight); the original scan for a replay."""
    cutoff = utcnow() - timedelta(hours=IDEMPOTENCY_HOURS)
    try:
        with db.session() as s:
            row = s.get(IdempotencyRow, (caller, key))
            abandoned = row is not None and row.in_flight and aware_utc(row.created_at) < utcnow() - IN_FLIGHT_LIMIT
            if row is not None and (aware_utc(row.created_at) < cutoff or abandoned):
                s.delete(row)  # expired, or claimed by a request that died before it queued its scan
                s.flush()
                row = None
            if row is None:
                s.add(IdempotencyRow(caller=caller, key=key, body_hash=body_hash))
                return None
    except IntegrityError:  # a concurrent request claimed it between our read and our write
        raise Problem(409, "a request with this Idempotency-Key is still in flight", "header.Idempotency-Key") from None
    if row.body_hash != body_hash:
        raise Problem(422, "this Idempotency-Key was used with a different body", "header.Idempotency-Key")
    if row.in_flight:
        raise Problem(409, "a request with this Idempotency-Key is still in flight", "header.Idempotency-Key")
    with db.session() as s:
        return s.scalars(select(ScanRow).where(ScanRow.id == row.scan_id)).one()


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
    with db.session() as s:
        row = s.get(SubjectRow, subject_id)
    if row is not None:
        return Subject.from_dict(row.document)
    if subject_id in subject_names():
        return load_subject(subject_id)
    raise Problem(422, f"unknown subject {subject_id!r}; GET {PREFIX}/subjects lists them", "body.subject")


# -------------------------------------------------------------------------------------- robot
def _robot_routes(api: FastAPI) -> None:
    @api.get(PREFIX + "/robot", tags=["robot"], response_model=RobotStatus, **access(*WATCHERS, "admin"))
    def robot(request: Request) -> RobotStatus:
        """The robot: latched stop, the scan it runs, the queue."""
        return RobotStatus(**request.app.state.manager.robot())

    @api.post(PREFIX + "/robot/abort", tags=["robot"], status_code=202, response_model=RobotAbort, **access(*ALL))
    def abort_robot(request: Request) -> JSONResponse:
        """Abort whatever the robot does: the running scan retracts (``abort_request``), every queued
        scan is cancelled; no latch. The console's Abort button and Esc call this."""
        caller = caller_of(request)
        status = request.app.state.manager.abort_all()
        request.app.state.db.audit(
            "robot_abort", caller.token_id, caller.role, status["aborted"], cancelled=status["cancelled"]
        )
        return JSONResponse(RobotAbort(**status).model_dump(mode="json"), status_code=202)

    @api.post(PREFIX + "/robot/stop", tags=["robot"], status_code=202, response_model=RobotStatus, **access(*ALL))
    def stop(request: Request) -> JSONResponse:
        """Latch the robot stopped: the queue is cancelled, a running scan retracts; new scans get 409 until reset."""
        caller = caller_of(request)
        status = request.app.state.manager.stop_robot(caller.token_id)
        request.app.state.db.audit("robot_stop", caller.token_id, caller.role)
        return JSONResponse(RobotStatus(**status).model_dump(mode="json"), status_code=202)

    @api.post(
        PREFIX + "/robot/reset",
        tags=["robot"],
        response_model=RobotStatus,
        **access("clinician", "admin"),
        responses={409: {"description": "a scan is still retracting"}},
    )
    def reset(request: Request) -> RobotStatus:
        """Release a latched stop once nothing moves."""
        caller = caller_of(request)
        status = request.app.state.manager.reset_robot()
        request.app.state.db.audit("robot_reset", caller.token_id, caller.role)
        return RobotStatus(**status)


# ---------------------------------------------------------------------------- subjects, policies
def _catalogue_routes(api: FastAPI) -> None:
    @api.get(PREFIX + "/subjects", tags=["subjects"], **access(*WATCHERS))
    def subjects(request: Request) -> dict[str, list[dict]]:
        """The shipped subjects and those created here."""
        with request.app.state.db.session() as s:
            created = [
                {"id": r.id, "source": "created", "created_at": utc_text(r.created_at)}
                for r in s.scalars(select(SubjectRow).order_by(SubjectRow.id))
            ]
        return {"items": [{"id": name, "source": "shipped"} for name in subject_names()] + created}

    @api.get(PREFIX + "/subjects/{subject_id}", tags=["subjects"], **access(*WATCHERS))
    def subject(
        request: Request, subject_id: Annotated[str, Path(max_length=64, pattern=SUBJECT_ID)]
    ) -> dict[str, Any]:
        """One subject document."""
        with request.app.state.db.session() as s:
            row = s.get(SubjectRow, subject_id)
        if row is not None:
            return row.document
        if subject_id in subject_names():
            return load_subject(subject_id).model_dump(mode="json")
        raise Problem(404, f"no subject {subject_id!r}", "path.subject_id")

    @api.post(
        PREFIX + "/subjects",
        tags=["subjects"],
        status_code=201,
        **access("clinician"),
        responses={409: {"description": "a subject with this id exists"}},
    )
    def create_subject(request: Request, document: dict[str, Any]) -> JSONResponse:
        """Create a subject from a subject document (docs/subject.md); every field is validated."""
        caller = caller_of(request)
        subject = Subject.from_dict(document, source="subject document")
        db: Database = request.app.state.db
        if subject.id in subject_names():
            raise Problem(409, f"subject {subject.id!r} is a shipped subject", "body.id")
        try:
            with db.session() as s:
                s.add(SubjectRow(id=subject.id, document=subject.model_dump(mode="json"), created_by=caller.token_id))
        except IntegrityError:
            raise Problem(409, f"subject {subject.id!r} exists", "body.id") from None
        db.audit("subject_create", caller.token_id, caller.role, subject.id)
        return JSONResponse(
            subject.model_dump(mode="json"), status_code=201, headers={"Location": f"{PREFIX}/subjects/{subject.id}"}
        )

    @api.get(PREFIX + "/policies", tags=["policies"], **access(*WATCHERS))
    def policies(request: Request) -> dict[str, Any]:
        """The registered policies; learned ones with whether their checkpoint is shipped."""
        items = []
        for name in POLICIES:
            item: dict[str, Any] = {"name": name, "kind": "learned" if name in LEARNED else "scripted"}
            if name in LEARNED:
                item["available"] = checkpoint_path(name).is_file()
            items.append(item)
        return {"default": request.app.state.settings.default_policy, "items": items}


# --------------------------------------------------------------------------------------- admin
def _admin_routes(api: FastAPI) -> None:
    @api.get(PREFIX + "/safety", tags=["safety"], **access("admin"))
    def get_safety(request: Request) -> dict[str, Any]:
        """The safety limits in force (docs/control.md's defaults, possibly tightened)."""
        return current_limits(request.app.state.db).model_dump(mode="json")

    @api.put(
        PREFIX + "/safety",
        tags=["safety"],
        **access("admin"),
        responses={409: {"description": "a scan is queued or running"}},
    )
    def put_safety(request: Request, changes: dict[str, Any]) -> dict[str, Any]:
        """Tighten limits (only tightening; only while no scan is queued or running)."""
        caller, db, manager = caller_of(request), request.app.state.db, request.app.state.manager
        with manager.between_scans():
            current = current_limits(db)
            try:
                new = current.tightened(changes)
            except Exception as error:
                error.field_prefix = "body"
                raise
            db.put_setting("safety", new.model_dump(mode="json"))
        db.audit("safety_change", caller.token_id, caller.role, detail_changes=changes)
        return new.model_dump(mode="json")

    @api.post(
        PREFIX + "/safety/defaults",
        tags=["safety"],
        **access("admin"),
        responses={409: {"description": "a scan is queued or running"}},
    )
    def restore_safety_defaults(request: Request) -> dict[str, Any]:
        """Restore docs/control.md's default limits (only while no scan is queued or running);
        the limits it replaces go into the audit entry."""
        caller, db, manager = caller_of(request), request.app.state.db, request.app.state.manager
        with manager.between_scans():
            replaced = db.get_setting("safety")  # as stored: it may no longer validate
            db.put_setting("safety", {})
        db.audit("safety_defaults", caller.token_id, caller.role, replaced=replaced)
        return SafetyLimits().model_dump(mode="json")

    @api.get(PREFIX + "/audit", tags=["audit"], **access("admin"))
    def audit(request: Request, limit: Annotated[int, Query(ge=1, le=500)] = 100) -> dict[str, list[dict]]:
        """The newest audit entries."""
        with request.app.state.db.session() as s:
            rows = list(s.scalars(select(AuditRow).order_by(AuditRow.id.desc()).limit(limit)))
        return {
            "items": [
                {
                    "at": utc_text(r.at),
                    "actor": r.actor,
                    "role": r.role,
                    "action": r.action,
                    "target": r.target,
                    "detail": r.detail,
                }
                for r in rows
            ]
        }


# ---------------------------------------------------------------------------------- telemetry
WEBSOCKET_ROLES = {
    PREFIX + "/telemetry": WATCHERS,
    PREFIX + "/view": WATCHERS,
    PREFIX + "/view/replay/{replay_id}": WATCHERS,
}  # the table's WebSocket rows


async def _authorise_websocket(websocket: WebSocket, route: str) -> Caller | None:
    """The caller of a WebSocket upgrade of ``route`` (its path template; bearer header or
    cookie; Origin rule), or None after refusing the handshake (a 403)."""
    state = websocket.app.state
    try:
        caller = await run_in_threadpool(
            authenticate,
            state.db,
            "GET",
            websocket.headers.get("authorization"),
            websocket.cookies.get(COOKIE),
            websocket.headers.get("origin"),
            own_origins(websocket),
            state.session_policy,
        )
        if caller.role not in WEBSOCKET_ROLES[route]:
            raise AuthError(403, f"role {caller.role!r} may not watch scans", "Authorization")
    except AuthError as error:
        log.info("websocket %s refused: %s", websocket.scope["path"], error.detail)
        await websocket.close(code=1008, reason=error.detail[:120])
        return None
    return caller


def _telemetry_routes(api: FastAPI) -> None:
    @api.websocket(PREFIX + "/telemetry")
    async def telemetry(websocket: WebSocket, since: Annotated[int | None, Query(ge=0)] = None) -> None:
        """The stream (server.telemetry): a ``hello`` with the current and oldest kept ``seq``, then
        events (every one after ``since``, in order) and frames (newest wins), as JSON messages."""
        caller = await _authorise_websocket(websocket, PREFIX + "/telemetry")
        if caller is None:
            return
        hub = websocket.app.state.manager.telemetry
        await websocket.accept()
        subscriber = hub.subscribe(since)
        # A client that leaves is noticed at once, not at the next message (which, between scans,
        # may never come: the handler would outlive its client and hold up the server's shutdown).
        left = asyncio.create_task(_until_disconnect(websocket))
        try:
            await websocket.send_json(
                {"type": "hello", "seq": hub.seq, "oldest_seq": hub.oldest_seq(), "role": caller.role}
            )
            while True:
                message = asyncio.create_task(subscriber.next())
                await asyncio.wait((message, left), return_when=asyncio.FIRST_COMPLETED)
                if left.done():
                    message.cancel()
                    return
                if message.result() is None:
                    await websocket.close(code=1013, reason="too slow for the event stream: reconnect with since=")
                    return
                await websocket.send_json(message.result())
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            left.cancel()
            hub.unsubscribe(subscriber)


async def _until_disconnect(websocket: WebSocket) -> None:
    """Return when the client disconnects (what it sends is ignored)."""
    while (await websocket.receive())["type"] != "websocket.disconnect":
        pass


# ------------------------------------------------------------------------------------ replays
def _replay_routes(api: FastAPI) -> None:
    def recorded(request: Request, scan_id: str) -> tuple[ScanRow, Any]:
        if len(scan_id) > 64:
            raise NotFound(f"no scan {scan_id[:64]!r}…", "scan_id")
        row = request.app.state.manager.scan_row(scan_id)
        return row, replays.recording(row, request.app.state.settings.recordings_dir)

    missing = {404: {"description": "no such scan, or no recording"}, 409: {"description": "the scan still runs"}}

    @api.get(PREFIX + "/scans/{scan_id}/replay", tags=["replays"], **access(*WATCHERS), responses=missing)
    def replay(request: Request, scan_id: LookedUpId) -> JSONResponse:
        """The recorded scan: per observation (10 Hz) time, probe pose, wrench and executed action;
        the controller traces (100 Hz); safety events, metrics, summary and the judge's verdict.
        Images: ``/replay/frames/{index}``; the ultrasound cine: ``/video``."""
        row, episode = recorded(request, scan_id)
        return JSONResponse(replays.replay_document(row, episode))

    @api.get(
        PREFIX + "/scans/{scan_id}/replay/frames/{index}",
        tags=["replays"],
        **access(*WATCHERS),
        response_class=Response,
        responses={**missing, 200: {"content": {"image/jpeg": {}}}},
    )
    def replay_frame(
        request: Request,
        scan_id: LookedUpId,
        index: int,
        image: Annotated[Literal["ultrasound", "camera"], Query()] = "ultrasound",
    ) -> Response:
        """Observation ``index``'s ultrasound (or ``image=camera``: wrist camera) image as JPEG."""
        _, episode = recorded(request, scan_id)
        return Response(replays.frame_jpeg(episode, index, image), media_type="image/jpeg")

    @api.get(
        PREFIX + "/scans/{scan_id}/dicom",
        tags=["replays"],
        **access(*WATCHERS),
        response_class=Response,
        responses={**missing, 200: {"content": {"application/dicom": {}}}},
    )
    def dicom_export(request: Request, scan_id: LookedUpId) -> Response:
        """The ultrasound cine as a DICOM Ultrasound Multi-frame Image (Part 10 file): frame time,
        the probe's physical spacing (US Region Calibration), identifiers from the subject, UIDs
        stable across re-export."""
        row, episode = recorded(request, scan_id)
        caller = caller_of(request)
        request.app.state.db.audit("scan_export", caller.token_id, caller.role, row.id, format="dicom")
        return Response(
            dicom.export(row, episode),
            media_type="application/dicom",
            headers={"Content-Disposition": f'attachment; filename="{row.id}.dcm"'},
        )

    @api.get(
        PREFIX + "/scans/{scan_id}/video",
        tags=["replays"],
        **access(*WATCHERS),
        response_class=FileResponse,
        responses={**missing, 200: {"content": {"video/mp4": {}}}},
    )
    def video(request: Request, scan_id: LookedUpId) -> FileResponse:
        """The ultrasound cine as H.264 MP4 (yuv420p) at 10 frames/s, one frame per observation."""
        row, episode = recorded(request, scan_id)
        return FileResponse(replays.cine_mp4(episode), media_type="video/mp4", filename=f"{row.id}.mp4")


# ----------------------------------------------------------------------------- questionnaires
def _questionnaire_routes(api: FastAPI) -> None:
    fhir_json = {"content": {fhir.MEDIA_TYPE: {}}}

    def fhir_response(resource: dict[str, Any], status: int = 200, **headers: str) -> JSONResponse:
        return JSONResponse(resource, status_code=status, media_type=fhir.MEDIA_TYPE, headers=headers or None)

    @api.get(
        PREFIX + "/fhir/metadata", tags=["questionnaires"], **access(*QUESTIONNAIRE_ROLES), responses={200: fhir_json}
    )
    def capability_statement() -> JSONResponse:
        """The FHIR R4 CapabilityStatement of this small FHIR base."""
        return fhir_response(fhir.CAPABILITY_STATEMENT)

    @api.get(
        PREFIX + "/fhir/Questionnaire/{questionnaire_id}",
        tags=["questionnaires"],
        **access(*QUESTIONNAIRE_ROLES),
        responses={200: fhir_json},
    )
    def questionnaire(questionnaire_id: str) -> JSONResponse:
        """The comfort questionnaire (``ultradp-comfort``) as a FHIR R4 Questionnaire."""
        if questionnaire_id != fhir.QUESTIONNAIRE["id"]:
            return fhir_response(
                fhir.operation_outcome(
                    [fhir.issue("Questionnaire.id", f"no Questionnaire {questionnaire_id[:64]!r}", "not-found")]
                ),
                404,
            )
        return fhir_response(fhir.QUESTIONNAIRE)

    @api.post(
        PREFIX + "/fhir/QuestionnaireResponse",
        tags=["questionnaires"],
        status_code=201,
        **access(*QUESTIONNAIRE_ROLES),
        responses={code: fhir_json for code in (200, 201, 400, 409, 422)},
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

    @api.get(
        PREFIX + "/fhir/QuestionnaireResponse/{response_id}",
        tags=["questionnaires"],
        **access(*QUESTIONNAIRE_ROLES),
        responses={200: fhir_json, 404: fhir_json},
    )
    def read_response(request: Request, response_id: str) -> JSONResponse:
        """A recorded QuestionnaireResponse, as stored."""
        with request.app.state.db.session() as s:
            row = s.get(QuestionnaireRow, response_id[:36])
        if row is None:
            return fhir_response(
                fhir.operation_outcome(
                    [
                        fhir.issue(
                            "QuestionnaireResponse.id", f"no QuestionnaireResponse {response_id[:64]!r}", "not-found"
                        )
                    ]
                ),
                404,
            )
        return fhir_response(row.resource)

    @api.get(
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


# ------------------------------------------------------------------------------ blinded rating
def _rating_routes(api: FastAPI) -> None:
    """Blinded rating sessions (:mod:`server.ratings`): a rater sees only their own sessions, under
    random ids, and learns the policies when the session closes."""
    base = PREFIX + "/ratings/sessions"

    @api.post(base, tags=["ratings"], status_code=201, **access("rater"))
    def open_rating_session(request: Request, body: RatingSessionCreate) -> JSONResponse:
        """A new session of ``size`` recorded scans drawn at random, balanced across policies."""
        state, caller = request.app.state, caller_of(request)
        session_id = ratings.open_session(state.db, state.settings.recordings_dir, caller.token_id, body.size)
        state.db.audit("rating_session", caller.token_id, caller.role, session_id, opened=True)
        return JSONResponse(
            ratings.document(state.db, session_id, caller.token_id),
            status_code=201,
            headers={"Location": f"{base}/{session_id}"},
        )

    @api.get(base, tags=["ratings"], **access("rater"))
    def list_rating_sessions(request: Request) -> list[dict[str, Any]]:
        """The caller's sessions, newest first."""
        return ratings.sessions(request.app.state.db, caller_of(request).token_id)

    @api.get(base + "/{session_id}", tags=["ratings"], **access("rater"))
    def rating_session(request: Request, session_id: str) -> JSONResponse:
        """The session: its replays (random ids, cine addresses, scores); once closed, the scan,
        policy and checkpoint behind each."""
        return JSONResponse(ratings.document(request.app.state.db, session_id, caller_of(request).token_id))

    @api.get(
        base + "/{session_id}/items/{item_id}/video",
        tags=["ratings"],
        **access("rater"),
        response_class=Response,
        responses={200: {"content": {"video/mp4": {}}}},
    )
    def rating_video(request: Request, session_id: str, item_id: str) -> Response:
        """The replay's ultrasound cine (H.264 MP4), with nothing of the scan in its bytes or headers."""
        state = request.app.state
        data = ratings.blinded_video(
            state.db, state.settings.recordings_dir, session_id, item_id, caller_of(request).token_id
        )
        return Response(data, media_type="video/mp4", headers={"Cache-Control": "no-store"})

    @api.put(base + "/{session_id}/items/{item_id}", tags=["ratings"], **access("rater"))
    def rate(request: Request, session_id: str, item_id: str, body: RatingScore) -> JSONResponse:
        """Score (or re-score) one replay while the session is open."""
        db, rater = request.app.state.db, caller_of(request).token_id
        ratings.score(db, session_id, item_id, rater, body.score, body.comment)
        return JSONResponse(ratings.document(db, session_id, rater))

    @api.post(base + "/{session_id}/close", tags=["ratings"], **access("rater"))
    def close_rating_session(request: Request, session_id: str) -> JSONResponse:
        """Close the session (every replay scored) and reveal the scan, policy and checkpoint of each."""
        db, caller = request.app.state.db, caller_of(request)
        ratings.close(db, session_id, caller.token_id)
        db.audit("rating_session", caller.token_id, caller.role, session_id, closed=True)
        return JSONResponse(ratings.document(db, session_id, caller.token_id))

    @api.get(PREFIX + "/results", tags=["results"], **access(*WATCHERS, "admin"))
    def policy_results(request: Request) -> dict[str, Any]:
        """Per policy: finished scans, the judge's successes and failures, the success rate, and
        mean/sd/n of the clear-and-centred fraction, the maximum F_z and the duration."""
        return results.policy_results(request.app.state.db)

    @api.get(PREFIX + "/ratings/summary", tags=["ratings"], **access(*RESULT_READERS))
    def rating_summary(request: Request) -> dict[str, Any]:
        """Per policy: mean, spread (sample sd) and n of the blinded scores (closed sessions only),
        kept apart from the automatic metrics."""
        return ratings.summary(request.app.state.db)


# ------------------------------------------------------------------------------------ 3D view
def _view_routes(api: FastAPI) -> None:
    def running_view(state: Any, field: str):
        if state.view is None:
            raise Problem(404, "the 3D view is not running on this server", field)
        return state.view

    def owned_replay(request: Request, replay_id: str):
        view = running_view(request.app.state, "replay_id")
        if view.replay(replay_id[:64], caller_of(request).token_id) is None:
            raise NotFound(f"no replay {replay_id[:64]!r} of yours in the 3D view", "replay_id")
        return view

    async def viser_page(view: Any, path: str) -> Response:
        """Viser's file at ``path``; a path that could name no file of Viser's (a ``..``, a NUL, an
        absurd length), and any error Viser answers, is a problem document."""
        if len(path) > VIEW_FILE_MAX or not VIEW_FILE.fullmatch(path) or ".." in path.split("/"):
            raise Problem(404, f"no 3D-view file {path[:64]!r}", "path")
        from server.view import VIEW_SECRET_HEADER  # with Viser, loaded only where the view runs

        try:
            async with httpx.AsyncClient(timeout=10) as client:
                upstream = await client.get(
                    f"http://127.0.0.1:{view.port}/{path}", headers={VIEW_SECRET_HEADER: view.secret}
                )
        except httpx.HTTPError:
            raise Problem(502, "the 3D view did not answer", "path") from None
        if upstream.status_code >= 500:
            raise Problem(502, f"the 3D view failed ({upstream.status_code})", "path")
        if upstream.status_code >= 400:
            raise Problem(404, f"no 3D-view file {path[:64]!r}", "path")
        media = upstream.headers.get("content-type", "application/octet-stream")
        return Response(
            upstream.content,
            status_code=upstream.status_code,
            media_type=media,
            headers={"Cache-Control": "no-store", "Content-Security-Policy": VIEW_POLICY},
        )

    @api.post(
        PREFIX + "/view/replays",
        tags=["view"],
        status_code=201,
        **access(*WATCHERS),
        responses={404: {"description": "no such scan, or no recording"}, 409: {"description": "the scan still runs"}},
    )
    def open_view_replay(request: Request, body: ViewReplayCreate) -> dict[str, Any]:
        """Replay a recorded scan in a 3D-view scene of its own: the page to open (``page``) has
        a timeline slider; ``PUT …/time`` moves it too, so a web page's timeline drives it."""
        from server.view import ReplayTrack  # with Viser, loaded only where the view runs

        view = running_view(request.app.state, "body.scan_id")
        row = request.app.state.manager.scan_row(body.scan_id)
        episode = replays.recording(row, request.app.state.settings.recordings_dir)
        track = ReplayTrack.from_episode(row.id, episode)
        replay_id = view.open_replay(caller_of(request).token_id, track)
        return {
            "id": replay_id,
            "scan_id": row.id,
            "page": f"{PREFIX}/view/replay/{replay_id}/",
            "frames": len(track.frames),
            "duration_s": track.duration_s,
        }

    @api.put(PREFIX + "/view/replays/{replay_id}/time", tags=["view"], **access(*WATCHERS))
    def seek_view_replay(request: Request, replay_id: str, body: ViewReplayTime) -> dict[str, float]:
        """Show the replay at ``t`` (s from the scan's start, clipped to the recording) in every
        scene of it; returns the time shown."""
        return {"t": owned_replay(request, replay_id).seek(replay_id, body.t)}

    @api.get(
        PREFIX + "/view/replay/{replay_id}/{path:path}", tags=["view"], include_in_schema=False, **access(*WATCHERS)
    )
    async def view_replay_page(request: Request, replay_id: str, path: str) -> Response:
        """The Viser client for one replay (its websocket, below, tells the view which replay)."""
        return await viser_page(owned_replay(request, replay_id), path)

    @api.get(PREFIX + "/view/{path:path}", tags=["view"], include_in_schema=False, **access(*WATCHERS))
    async def view_page(request: Request, path: str) -> Response:
        """The Viser client (one self-contained page), fetched from Viser on 127.0.0.1."""
        return await viser_page(running_view(request.app.state, "path"), path)

    @api.websocket(PREFIX + "/view")
    async def view_socket(websocket: WebSocket) -> None:
        """The live page's websocket, forwarded both ways to Viser's (same origin as the page)."""
        await forward_view(websocket, None)

    @api.websocket(PREFIX + "/view/replay/{replay_id}")
    async def view_replay_socket(websocket: WebSocket, replay_id: str) -> None:
        """A replay page's websocket: its client gets a scene that replays ``replay_id``."""
        await forward_view(websocket, replay_id)

    connecting = asyncio.Lock()  # one Viser client connects at a time, so each gets its own scene

    async def forward_view(websocket: WebSocket, replay_id: str | None) -> None:
        caller = await _authorise_websocket(
            websocket, PREFIX + ("/view" if replay_id is None else "/view/replay/{replay_id}")
        )
        if caller is None:
            return
        view = websocket.app.state.view
        if view is None or (replay_id is not None and view.replay(replay_id[:64], caller.token_id) is None):
            detail = "the 3D view is not running" if view is None else f"no replay {replay_id[:64]!r} of yours"
            await websocket.send_denial_response(
                problems.problem_response(
                    404, detail, [{"field": "path" if view is None else "replay_id", "message": detail}]
                )
            )
            return
        offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
        # The page's socket opens at once (with Viser's protocol, the one it offers), so what the page
        # sends first, its camera, waits here rather than being dropped by a page that is not yet
        # connected. Viser counts a client as connected at that first camera message; the next client
        # waits until then (at most 15 s), so each scene goes to the page it was meant for.
        from server.view import VIEW_SECRET_HEADER

        await websocket.accept(subprotocol=offered[0] if offered else None)
        await connecting.acquire()
        try:
            view.expect(replay_id)
            upstream = await websockets.asyncio.client.connect(
                f"ws://127.0.0.1:{view.port}",
                max_size=None,
                subprotocols=offered or None,
                open_timeout=10,
                additional_headers={VIEW_SECRET_HEADER: view.secret},
            )
        except BaseException:
            connecting.release()
            with contextlib.suppress(RuntimeError, WebSocketDisconnect):
                await websocket.close(code=1011, reason="the 3D view did not answer")
            raise

        async def release_when_connected() -> None:  # or when this client goes first
            try:
                await asyncio.to_thread(view.wait_connected, 15.0)
            finally:
                connecting.release()

        async def downstream() -> None:
            async for message in upstream:
                if isinstance(message, bytes):
                    await websocket.send_bytes(message)
                else:
                    await websocket.send_text(message)

        async def upstream_pump() -> None:
            while True:
                message = await websocket.receive()
                if message["type"] == "websocket.disconnect":
                    return
                await upstream.send(message["bytes"] if message.get("bytes") is not None else message["text"])

        releasing = asyncio.create_task(release_when_connected())
        tasks = [asyncio.create_task(downstream()), asyncio.create_task(upstream_pump())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for task in (*tasks, releasing):
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)  # a side that closed first is no error
            await upstream.close()
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close()


def _doc_routes(api: FastAPI, app: FastAPI) -> None:
    @api.get(PREFIX + "/openapi.json", tags=["docs"], include_in_schema=False, **access(*ALL))
    def openapi() -> dict[str, Any]:
        """The OpenAPI document: each operation's admitted roles under ``x-roles``, its security
        schemes and the problem documents it may answer (:func:`server.problems.document_errors`)."""
        schema = app.openapi()  # built once and kept by FastAPI; completed once
        if "securitySchemes" not in schema.get("components", {}):
            problems.document_errors(schema, COOKIE)
        return schema


# ------------------------------------------------------------------------------ the web console
WEB = pathlib.Path(__file__).resolve().parents[1] / "web"
WEB_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css",
    ".json": "application/json",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
# The page loads only its own scripts, styles, images and media, talks only to this origin and
# frames only the 3D view (same origin); nothing inline.
CONSOLE_POLICY = (
    "default-src 'self'; img-src 'self' data: blob:; media-src 'self' blob:; frame-src 'self'; "
    "connect-src 'self'; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"
)

# Viser's page is one inline, compressed script that it decodes and evaluates, so its policy must
# allow inline script and eval; it still may talk only to this origin (its websocket included),
# load nothing from elsewhere, and be framed only by the console.
VIEW_POLICY = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' 'unsafe-eval' 'wasm-unsafe-eval' blob:; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
    "worker-src 'self' blob:; connect-src 'self' blob: data:; object-src 'none'; base-uri 'none'; "
    "form-action 'none'; frame-ancestors 'self'"
)


def _console_routes(app: FastAPI) -> None:
    @app.get("/", include_in_schema=False, openapi_extra={"x-roles": ["public"]})
    def root() -> Response:
        """The web console."""
        return Response(status_code=307, headers={"Location": "/console/"})

    @app.get("/console/{path:path}", include_in_schema=False, openapi_extra={"x-roles": ["public"]})
    def console_file(path: str) -> Response:
        """The web console's static files (``web/``): public, as they hold no data; everything
        they show comes from the authenticated API."""
        try:
            file = (WEB / (path or "index.html")).resolve()
            found = file.is_relative_to(WEB) and file.is_file() and file.suffix in WEB_TYPES
        except (OSError, ValueError):  # a name too long for the file system, a NUL byte
            found = False
        if not found:
            raise Problem(404, f"no console file {path[:64]!r}", "path")
        return Response(
            file.read_bytes(),
            media_type=WEB_TYPES[file.suffix],
            headers={
                "Cache-Control": "no-cache",
                "Content-Security-Policy": CONSOLE_POLICY,
                "X-Content-Type-Options": "nosniff",
            },
        )
