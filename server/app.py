"""The console's HTTP API, ``/api/v1`` (docs/api.md; the route × role table is docs/api.md):
the app, its state (settings, database, scan manager, 3D view, session policy, sign-in limiter),
its middleware and its routers (``server/routes/*.py``, one a group).

Every route declares the roles it admits (:func:`server.dependencies.access`); the declaration
is both the check and the ``x-roles`` entry of the OpenAPI document, from which docs/api.md's
table is tested. Handlers are plain functions (FastAPI runs them in its thread pool); the scan
loop runs in the :class:`~server.manager.ScanManager`'s own thread.
"""

from __future__ import annotations

import logging
import sys
from contextlib import asynccontextmanager
from datetime import timedelta

from fastapi import FastAPI, Request

from server import problems
from server.auth import COOKIE, Caller, SessionPolicy, SignInLimiter, authenticate, bootstrap_tokens
from server.db import Database, migrate
from server.dependencies import PREFIX, own_origins
from server.manager import ScanManager
from server.routes import (
    admin,
    catalogue,
    console,
    docs,
    health,
    questionnaires,
    ratings,
    replays,
    robot,
    scans,
    session,
    telemetry,
    view,
)
from server.settings import ServerSettings
from server.webhooks import Webhook, completed_event
from ultradp import __version__

log = logging.getLogger("ultradp.server")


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

    for group in (
        health,
        session,
        scans,
        robot,
        catalogue,
        admin,
        telemetry,
        view,
        replays,
        questionnaires,
        ratings,
        docs,
        console,
    ):  # in this order: the catch-all paths (the 3D view's, the console's) after the rest
        app.include_router(group.router)
    return app
