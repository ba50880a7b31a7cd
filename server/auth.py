"""Roles, bearer tokens, browser sessions and the Origin rule (docs/api.md).

Tokens are random (256 bits), shown once, and stored only as their SHA-256 with a role and an
expiry. A browser exchanges a token at ``POST /api/v1/session`` for a session cookie (HttpOnly,
SameSite=Strict, a browser-session cookie: gone when the browser closes) that carries the token's
role. The server ends a session itself (:class:`SessionPolicy`): after an idle time without a
request, after an absolute lifetime, when its token expires or is revoked, and at sign-out. A request is
authorised by ``Authorization: Bearer`` or by the cookie; a request whose ``Origin`` is not
the server's own is refused, and a cookie-authorised request that changes state must carry a
matching Origin. Tokens are never read from query strings.
"""

from __future__ import annotations

import hashlib
import ipaddress
import math
import os
import secrets
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

from sqlalchemy import select

from server.db import Database, SessionRow, TokenRow, aware_utc, utcnow

ROLES = ("clinician", "operator", "rater", "integration", "admin")
TOKEN_PREFIX = "udp_"
COOKIE = "ultradp_session"
SAFE_METHODS = ("GET", "HEAD", "OPTIONS")
DEFAULT_TOKEN_DAYS = 90


@dataclass(frozen=True)
class SessionPolicy:
    """How long a browser session lives on the server: ``idle`` without any request, and
    ``lifetime`` from sign-in at most (never past its token's expiry)."""

    idle: timedelta = timedelta(minutes=15)
    lifetime: timedelta = timedelta(hours=12)

    @property
    def touch_every(self) -> timedelta:
        """How stale ``last_seen_at`` may get before a request rewrites it (not a write per request)."""
        return min(timedelta(seconds=30), self.idle / 4)


@dataclass(frozen=True)
class Caller:
    """Who is asking: the token's id (the scope of idempotency keys and the audit's actor) and role."""

    token_id: str
    role: str
    by_cookie: bool = False


class AuthError(Exception):
    """401 (no or bad credentials) or 403 (a foreign Origin, a role not allowed)."""

    def __init__(self, status: int, detail: str, field: str):
        super().__init__(detail)
        self.status, self.detail, self.field = status, detail, field


def digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(db: Database, role: str, name: str, days: float = DEFAULT_TOKEN_DAYS) -> tuple[str, TokenRow]:
    """A new token of ``role``; returns the secret (shown once) and its row."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r}; roles: {', '.join(ROLES)}")
    if not days > 0:
        raise ValueError(f"a token's lifetime must be positive (got {days} days)")
    secret = TOKEN_PREFIX + secrets.token_urlsafe(32)
    row = TokenRow(
        id=str(uuid.uuid4()),
        name=name,
        role=role,
        token_hash=digest(secret),
        expires_at=utcnow() + timedelta(days=days),
    )
    with db.session() as s:
        s.add(row)
    return secret, row


def revoke_token(db: Database, token_id: str) -> bool:
    """Revoke a token and end its sessions; False if there is no such live token."""
    with db.session() as s:
        row = s.get(TokenRow, token_id)
        if row is None or row.revoked_at is not None:
            return False
        row.revoked_at = utcnow()
        for session in s.scalars(select(SessionRow).where(SessionRow.token_id == token_id)):
            s.delete(session)
        return True


def list_tokens(db: Database) -> list[TokenRow]:
    with db.session() as s:
        return list(s.scalars(select(TokenRow).order_by(TokenRow.created_at)))


def bootstrap_tokens(db: Database, path: Path) -> dict[str, str] | None:
    """On the first start (no token at all): one token per role, written once to ``path``
    (mode 0600). Returns the secrets, or None when tokens already exist."""
    with db.session() as s:
        if s.scalars(select(TokenRow).limit(1)).first() is not None:
            return None
    secrets_by_role = {role: create_token(db, role, f"initial {role}")[0] for role in ROLES}
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_symlink() or path.exists():
        path.unlink()  # a file of an earlier database: replaced, never followed if a link
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write("# UltraDP console tokens, one per role; shown once. Revoke with `ultradp tokens revoke`.\n")
        for role, secret in secrets_by_role.items():
            f.write(f"{role}={secret}\n")
    return secrets_by_role


def _live_token(db: Database, secret: str) -> TokenRow | None:
    now = utcnow()
    with db.session() as s:
        row = s.scalars(select(TokenRow).where(TokenRow.token_hash == digest(secret))).first()
    if row is None or row.revoked_at is not None or aware_utc(row.expires_at) <= now:
        return None
    return row


def open_session(db: Database, secret: str, policy: SessionPolicy) -> tuple[str, TokenRow]:
    """A session cookie value for a live token, valid for the policy's lifetime (at most until
    the token expires) while it is used at least every ``policy.idle``."""
    row = _live_token(db, secret)
    if row is None:
        raise AuthError(401, "the token is unknown, revoked or expired", "token")
    cookie, now = secrets.token_urlsafe(32), utcnow()
    with db.session() as s:
        s.add(
            SessionRow(
                cookie_hash=digest(cookie),
                token_id=row.id,
                created_at=now,
                last_seen_at=now,
                expires_at=min(aware_utc(row.expires_at), now + policy.lifetime),
            )
        )
    return cookie, row


class SignInLimiter:
    """Failed sign-ins within ``window_s``, counted per caller: per client address and the
    token's first characters (``per_token``: the caller who keeps mistyping, or guessing, one
    token), and per client address alone (``per_address``: a guesser trying many). Past either,
    :meth:`check` refuses (429) until the oldest failure ages out, so one caller's wrong tokens
    lock out neither another token's holder behind the same proxy nor, with the proxy trusted
    (:func:`client_address`), another address. Tokens are 256-bit random, so this is defence in
    depth against guessing, and it keeps the audit log readable."""

    PREFIX_CHARS = 12  # "udp_" and 8 random characters: 48 bits, one token's, not enough to guess it

    def __init__(
        self,
        per_token: int = 10,
        per_address: int = 30,
        window_s: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.per_token, self.per_address, self.window_s, self.clock = per_token, per_address, window_s, clock
        self._recent: dict[tuple[str, ...], deque[float]] = {}
        self._lock = threading.Lock()

    def _keys(self, address: str, token: str) -> list[tuple[tuple[str, ...], int]]:
        return [((address,), self.per_address), ((address, token[: self.PREFIX_CHARS]), self.per_token)]

    def _pruned(self, key: tuple[str, ...]) -> deque[float]:
        recent = self._recent.setdefault(key, deque())
        while recent and recent[0] <= self.clock() - self.window_s:
            recent.popleft()
        return recent

    def check(self, address: str, token: str) -> None:
        """Raise :class:`TooManyAttempts` if this caller has used up its failures."""
        with self._lock:
            for key, limit in self._keys(address, token):
                recent = self._pruned(key)
                if len(recent) >= limit:
                    raise TooManyAttempts(max(1, math.ceil(recent[0] + self.window_s - self.clock())))

    def failed(self, address: str, token: str) -> None:
        with self._lock:
            for key, _ in self._keys(address, token):
                self._pruned(key).append(self.clock())
            for stale in [k for k, r in self._recent.items() if not r]:
                del self._recent[stale]


def client_address(peer: str | None, forwarded_for: str | None, trusted_proxies: list[str]) -> str:
    """The caller's address: the TCP peer's, unless the peer is a trusted reverse proxy (an address
    or network of ``trusted_proxies``); then the last ``X-Forwarded-For`` entry that no trusted
    proxy added. An untrusted peer's ``X-Forwarded-For`` is ignored: anyone can send one."""
    networks = [ipaddress.ip_network(p, strict=False) for p in trusted_proxies]

    def trusted(address: str) -> bool:
        try:
            return any(ipaddress.ip_address(address) in n for n in networks)
        except ValueError:
            return False

    address = peer or "?"
    if not forwarded_for or not trusted(address):
        return address
    for hop in reversed([h.strip() for h in forwarded_for.split(",") if h.strip()]):
        if not trusted(hop):
            return hop
        address = hop
    return address


class TooManyAttempts(Exception):
    """Too many failed sign-ins from one caller: 429, retry after ``retry_after_s``."""

    def __init__(self, retry_after_s: int):
        super().__init__(f"too many failed sign-ins from this caller; retry in {retry_after_s} s")
        self.retry_after_s = retry_after_s


def close_session(db: Database, cookie: str | None) -> None:
    if not cookie:
        return
    with db.session() as s:
        row = s.get(SessionRow, digest(cookie))
        if row is not None:
            s.delete(row)


def check_origin(origin: str | None, own_origins: set[str]) -> None:
    """Refuse a request from a foreign origin (403); one without an Origin header passes."""
    if origin is not None and origin not in own_origins:
        raise AuthError(403, f"requests from origin {origin!r} are refused", "Origin")


def authenticate(
    db: Database,
    method: str,
    authorization: str | None,
    cookie: str | None,
    origin: str | None,
    own_origins: set[str],
    policy: SessionPolicy,
) -> Caller:
    """The caller of a request, or :class:`AuthError`. A session idle for longer than
    ``policy.idle`` or past its lifetime is deleted and refused."""
    check_origin(origin, own_origins)
    if authorization:
        scheme, _, secret = authorization.partition(" ")
        if scheme.lower() != "bearer" or not secret.strip():
            raise AuthError(401, "the Authorization header must be 'Bearer <token>'", "Authorization")
        row = _live_token(db, secret.strip())
        if row is None:
            raise AuthError(401, "the bearer token is unknown, revoked or expired", "Authorization")
        return Caller(row.id, row.role)
    if cookie:
        if method not in SAFE_METHODS and origin is None:
            raise AuthError(403, "a cookie-authorised request that changes state must carry its Origin", "Origin")
        now, refusal = utcnow(), None
        with db.session() as s:  # committed before any refusal is raised: an ended session stays deleted
            session = s.get(SessionRow, digest(cookie))
            token = s.get(TokenRow, session.token_id) if session else None
            last_seen = aware_utc(session.last_seen_at or session.created_at) if session else now
            if session is None:
                refusal = "the session is unknown or has ended"
            elif aware_utc(session.expires_at) <= now or now - last_seen > policy.idle:
                s.delete(session)  # ended on the server: the cookie opens nothing any more
                refusal = (
                    "the session reached its lifetime"
                    if aware_utc(session.expires_at) <= now
                    else "the session was idle too long"
                )
            elif token is None or token.revoked_at is not None or aware_utc(token.expires_at) <= now:
                refusal = "the session's token is revoked or expired"
            elif now - last_seen > policy.touch_every:
                session.last_seen_at = now
        if refusal is not None:
            raise AuthError(401, f"{refusal}; sign in again", COOKIE)
        return Caller(token.id, token.role, by_cookie=True)
    raise AuthError(401, "authentication required: a bearer token or a session cookie", "Authorization")
