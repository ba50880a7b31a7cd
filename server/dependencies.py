"""What the routes share: the path prefix, the roles, the authorising dependency (:func:`access`),
the caller of a request, the origins that are the server's own and the WebSocket handshake's
authorisation."""

from __future__ import annotations

import logging
from typing import Annotated, Any

from fastapi import Depends, Path, Request, WebSocket
from starlette.concurrency import run_in_threadpool

from server.auth import COOKIE, ROLES, AuthError, Caller, authenticate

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
