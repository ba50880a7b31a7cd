"""What the routes share: the path prefix, the roles, the authorising dependency (:func:`access`),
the caller of a request, the origins that are the server's own and the WebSocket handshake's
authorisation."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import Depends, Path, Request, WebSocket
from starlette.concurrency import run_in_threadpool

from server import strict_json
from server.auth import COOKIE, ROLES, AuthError, Caller, authenticate
from server.problems import Problem

log = logging.getLogger("ultradp.server")


PREFIX = "/api/v1"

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

STATES = ("queued", "running", "retracting", "succeeded", "aborted", "failed", "interrupted")


def access(*roles: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
    """The route's admitted roles: an authorising dependency and the ``x-roles`` OpenAPI entry;
    ``body``, for a route that reads its own request body (:mod:`server.strict_json`), documents
    it: ``{media type: JSON schema}``, a required body."""

    def authorise(request: Request) -> Caller:
        caller = request.app.state.authenticate(request)
        if caller.role not in roles:
            raise AuthError(403, f"role {caller.role!r} may not {request.method} {request.url.path}", "Authorization")
        request.state.caller = caller
        return caller

    extra: dict[str, Any] = {"x-roles": list(roles)}
    if body is not None:
        extra["requestBody"] = {"required": True, "content": {media: {"schema": s} for media, s in body.items()}}
    return {"dependencies": [Depends(authorise)], "openapi_extra": extra}


def links(**targets: tuple[str, str, str]) -> dict[str, Any]:
    """A response's OpenAPI links (what a client, or a stateful fuzzer, can call next with what it
    returned): ``name=(method, path template, parameter)``, the parameter taken from the
    response body's ``id``."""
    return {
        "links": {
            name: {
                "operationRef": "#/paths/" + (PREFIX + path).replace("~", "~0").replace("/", "~1") + "/" + method,
                "parameters": {parameter: "$response.body#/id"},
            }
            for name, (method, path, parameter) in targets.items()
        }
    }


async def json_body(request: Request) -> Any:
    """The request body as strict JSON (a route's ``Depends``): 400 for text that is not JSON,
    422 naming the place of a NaN or an infinity."""
    try:
        return strict_json.loads(await request.body(), "body")
    except strict_json.NotJson as error:
        raise Problem(400, str(error), "body") from None
    except strict_json.NotANumber as error:
        raise Problem(422, str(error), error.faults[0][0]) from None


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


WEBSOCKET_ROLES = {
    PREFIX + "/telemetry": WATCHERS,
    PREFIX + "/view": WATCHERS,
    PREFIX + "/view/replay/{replay_id}": WATCHERS,
}  # the table's WebSocket rows


async def authorise_websocket(websocket: WebSocket, route: str) -> Caller | None:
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


async def until_disconnect(websocket: WebSocket) -> None:
    """Return when the client disconnects (what it sends is ignored)."""
    while (await websocket.receive())["type"] != "websocket.disconnect":
        pass
