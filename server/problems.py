"""RFC 9457 problem details: every error the API returns names the field it is about.

A problem document is ``application/problem+json`` with ``type``, ``title``, ``status``,
``detail`` and ``errors``: a list of ``{"field": ..., "message": ...}`` where ``field`` is a
dotted path into the request (``body.options.seed``, ``header.Idempotency-Key``,
``path.scan_id``, ``query.cursor``).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from http import HTTPStatus

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from sqlalchemy.exc import DataError, DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.auth import AuthError
from server.manager import Conflict, FaultInjectionDisabled, NotFound, Unavailable
from ultradp.documents import DocumentError

log = logging.getLogger("ultradp.server")
MEDIA_TYPE = "application/problem+json"


class Problem(Exception):
    """Raise to answer with a problem document."""

    def __init__(self, status: int, detail: str, field: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status, self.detail, self.field, self.headers = status, detail, field, headers


def problem_response(
    status: int, detail: str, errors: list[dict], headers: dict[str, str] | None = None, instance: str | None = None
) -> JSONResponse:
    title = HTTPStatus(status).phrase
    body = {
        "type": f"https://ultradp.invalid/problems/{status}",
        "title": title,
        "status": status,
        "detail": detail,
        "errors": errors,
    }
    if instance:
        body["instance"] = instance
    return JSONResponse(body, status_code=status, media_type=MEDIA_TYPE, headers=headers)


MAX_BODY_BYTES = 1 << 20  # the largest request body accepted (1 MiB: a subject document is ≈2 kB)


class BodyLimit:
    """ASGI middleware: a request body over ``limit`` bytes is refused with 413 before the route
    runs — by its Content-Length, or, sent without one (chunked), once the bytes pass the limit:
    such a body is read in full (and refused as soon as it passes the limit) before the route
    sees it, so a route that never reads its body (``POST /robot/stop``) never acts on a refused
    request."""

    def __init__(self, app, limit: int = MAX_BODY_BYTES):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None:
            if not declared.isdigit() or int(declared) > self.limit:
                return await self._refuse(scope, receive, send)
            return await self.app(scope, receive, send)  # the server holds the body to its declared length
        chunks, received = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client left mid-body
                return
            chunks.append(message.get("body", b""))
            received += len(chunks[-1])
            if received > self.limit:
                return await self._refuse(scope, receive, send)
            if not message.get("more_body"):
                break
        pending = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def buffered():
            return pending.pop() if pending else await receive()

        await self.app(scope, buffered, send)

    async def _refuse(self, scope, receive, send):
        detail = f"the request body is over {self.limit} bytes"
        response = problem_response(413, detail, [{"field": "body", "message": detail}], instance=scope["path"])
        await response(scope, receive, send)


def _one(status: int, detail: str, field: str, request: Request, headers=None) -> JSONResponse:
    return problem_response(status, detail, [{"field": field, "message": detail}], headers, request.url.path)


def _validation_field(loc: tuple) -> str:
    parts = [str(p) for p in loc]
    if parts and parts[0] == "header" and len(parts) > 1:
        parts[1] = parts[1].replace("_", "-").title()
    return ".".join(parts) if parts else "body"


def flat_routes(routes: list) -> Iterator:
    """The routes of an app whose routers are included (FastAPI includes them lazily: each is one
    entry holding its router); the routers carry full paths, no prefix."""
    for route in routes:
        router = getattr(route, "original_router", None)
        if router is not None:
            yield from flat_routes(router.routes)
        else:
            yield route


def documented_methods(request: Request) -> list[str]:
    """The methods the OpenAPI document gives the request's path (from the routes in it)."""
    path = request.url.path
    methods = {
        method
        for route in flat_routes(request.app.routes)
        if isinstance(route, APIRoute) and route.include_in_schema and route.path_regex.match(path)
        for method in route.methods
    }
    return sorted(methods)


def install(app: FastAPI) -> None:
    """Register the handlers that turn every failure into a problem document, and the body limit."""
    app.add_middleware(BodyLimit)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, error: RequestValidationError):
        errors = []
        for e in error.errors():
            field = _validation_field(tuple(e.get("loc", ())))
            errors.append({"field": field, "message": e.get("msg", "invalid")})
        detail = "; ".join(f"{e['field']}: {e['message']}" for e in errors[:5]) or "the request is invalid"
        return problem_response(422, detail, errors, instance=request.url.path)

    @app.exception_handler(Problem)
    async def _problem(request: Request, error: Problem):
        return _one(error.status, error.detail, error.field, request, error.headers)

    @app.exception_handler(AuthError)
    async def _auth(request: Request, error: AuthError):
        headers = {"WWW-Authenticate": "Bearer"} if error.status == 401 else None
        return _one(error.status, error.detail, error.field, request, headers)

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, error: Conflict):
        return _one(409, error.detail, error.field, request)

    @app.exception_handler(NotFound)
    async def _not_found(request: Request, error: NotFound):
        return _one(404, error.detail, error.field, request)

    @app.exception_handler(FaultInjectionDisabled)
    async def _faults(request: Request, error: FaultInjectionDisabled):
        return _one(422, "fault injection is disabled on this server", "body.options.faults", request)

    @app.exception_handler(DocumentError)
    async def _document(request: Request, error: DocumentError):
        prefix = getattr(error, "field_prefix", "body")
        errors = [
            {"field": f"{prefix}.{field}" if field else prefix, "message": message} for field, message in error.problems
        ]
        detail = "; ".join(e["message"] for e in errors[:5]) or str(error)
        return problem_response(422, f"invalid {error.source}: {detail}", errors, instance=request.url.path)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, error: StarletteHTTPException):
        field = "path" if error.status_code in (404, 405) else "request"
        detail = f"no route {request.method} {request.url.path}" if error.status_code == 404 else str(error.detail)
        headers = getattr(error, "headers", None)
        if error.status_code == 405:  # every method of the path, not only the first route's (RFC 9110 §15.5.6)
            allowed = documented_methods(request)
            detail = f"{request.method} is not a method of {request.url.path}; it has {', '.join(allowed)}"
            headers = {**(headers or {}), "Allow": ", ".join(allowed)}
        return _one(error.status_code, detail, field, request, headers)

    @app.exception_handler(DataError)
    async def _unstorable(request: Request, error: DataError):
        return _one(422, "a value of the request cannot be stored (e.g. a NUL character)", "request", request)

    @app.exception_handler(DBAPIError)
    async def _database_down(request: Request, error: DBAPIError):
        log.error("database unavailable: %s", error.orig)
        return _one(503, "the database is unavailable; retry shortly", "database", request, {"Retry-After": "5"})

    @app.exception_handler(PoolTimeout)
    async def _database_busy(request: Request, error: PoolTimeout):
        return _one(503, "the database is busy; retry shortly", "database", request, {"Retry-After": "2"})

    @app.exception_handler(Unavailable)
    async def _unavailable(request: Request, error: Unavailable):
        return _one(503, str(error), "scan_loop", request, {"Retry-After": "5"})

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, error: Exception):  # never expected: logged, answered as a problem
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _one(500, f"internal error ({type(error).__name__})", "request", request)


# The problem document as the OpenAPI document describes it (components.schemas.Problem).
PROBLEM_SCHEMA = {
    "type": "object",
    "required": ["type", "title", "status", "detail", "errors"],
    "properties": {
        "type": {"type": "string", "description": "https://ultradp.invalid/problems/<status>"},
        "title": {"type": "string", "description": "the status's phrase"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string", "description": "the request's path"},
        "errors": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["field", "message"],
                "properties": {
                    "field": {
                        "type": "string",
                        "description": "body.<…>, query.<…>, path.<…>, header.<…>, or "
                        "the state that refused it (robot, queue, scan_id, safety)",
                    },
                    "message": {"type": "string"},
                },
            },
        },
    },
}
FHIR_MEDIA_TYPE = "application/fhir+json"  # its errors are OperationOutcomes (server.fhir), not problems


def document_errors(schema: dict, session_cookie: str) -> dict:
    """The app's OpenAPI document with what its routes do on error written in: the bearer and
    cookie security schemes, on every operation but the public ones; and the problem documents
    every operation may answer (401 and 403 behind authentication, 404 for a path with an id,
    413 for a body over 1 MiB, 422 for an invalid field, 503 while the database is down), each
    as ``application/problem+json`` with the Problem schema, beside what a route declared."""
    components = schema.setdefault("components", {})
    components.setdefault("schemas", {})["Problem"] = PROBLEM_SCHEMA
    for name in ("HTTPValidationError", "ValidationError"):  # FastAPI's own 422 shape, which the API never sends
        components["schemas"].pop(name, None)
    components["securitySchemes"] = {
        "bearer": {"type": "http", "scheme": "bearer", "description": "a console token (docs/api.md, Tokens)"},
        "session": {
            "type": "apiKey",
            "in": "cookie",
            "name": session_cookie,
            "description": "a browser session from POST /api/v1/session",
        },
    }
    problem = {"application/problem+json": {"schema": {"$ref": "#/components/schemas/Problem"}}}
    for path, item in schema.get("paths", {}).items():
        for method, operation in item.items():
            public = operation.get("x-roles") == ["public"]
            operation["security"] = [] if public else [{"bearer": []}, {"session": []}]
            responses = operation.setdefault("responses", {})
            errors = {"503": "the database is down (Retry-After)"}
            if not public:
                errors |= {
                    "401": "no, a malformed, unknown, revoked or expired credential",
                    "403": "a role this route does not admit, or a foreign Origin",
                }
            if "{" in path:
                errors["404"] = "nothing has that id"
            if method in ("post", "put") or operation.get("parameters"):
                errors["422"] = "an invalid field, named in errors"
            if method in ("post", "put"):
                errors["413"] = "a body over 1 MiB"
            if "requestBody" in operation:
                errors["400"] = "a body that is not JSON text"
            for code, description in errors.items():
                responses.setdefault(code, {"description": description})
            for code, response in responses.items():
                fhir = FHIR_MEDIA_TYPE in response.get("content", {})
                if code[0] in "45" and not fhir:
                    response["content"] = problem
    return schema
