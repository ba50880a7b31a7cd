"""Browser sessions: sign in with a token, who am I, sign out."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from server.auth import COOKIE, AuthError, TooManyAttempts, check_origin, client_address, close_session, open_session
from server.db import Database, TokenRow, aware_utc
from server.dependencies import ALL, PREFIX, access, caller_of, own_origins
from server.problems import Problem
from server.schemas import SessionCreate, SessionInfo

router = APIRouter()


@router.post(
    PREFIX + "/session",
    tags=["session"],
    response_model=SessionInfo,
    openapi_extra={"x-roles": ["public"]},
    responses={
        401: {"description": "the token is unknown, revoked or expired"},
        403: {"description": "a foreign Origin"},
        429: {"description": "too many wrong tokens from this caller (Retry-After)"},
    },
)
def sign_in(body: SessionCreate, request: Request, response: Response) -> SessionInfo:
    """Exchange a token for an HttpOnly, SameSite=Strict browser-session cookie; the server ends
    the session after ``session_idle_minutes`` without a request or ``session_hours`` at most."""
    db: Database = request.app.state.db
    check_origin(request.headers.get("origin"), own_origins(request))
    limiter, peer = request.app.state.sign_in_limiter, request.client.host if request.client else None
    client = client_address(peer, request.headers.get("x-forwarded-for"), request.app.state.settings.trusted_proxies)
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


@router.get(PREFIX + "/session", tags=["session"], response_model=SessionInfo, **access(*ALL))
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


@router.delete(PREFIX + "/session", tags=["session"], status_code=204, **access(*ALL))
def sign_out(request: Request) -> Response:
    """End the browser session (its cookie is cleared)."""
    close_session(request.app.state.db, request.cookies.get(COOKIE))
    response = Response(status_code=204)
    response.delete_cookie(COOKIE, path="/")
    return response
