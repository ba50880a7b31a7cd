"""``ultradp serve`` (the console) and ``ultradp tokens create|revoke|list``.

They reach the ``ultradp`` command through its ``ultradp.commands`` entry points, so the
library never imports the server.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

from server.settings import ServerSettings


def _settings(args: argparse.Namespace, **extra) -> ServerSettings:
    return ServerSettings.from_env(data_dir=args.data, database_url=args.database_url, **extra)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", help="data folder (default var/console, or $ULTRADP_DATA)")
    parser.add_argument("--database-url", help="SQLAlchemy URL (default: SQLite in the data folder, or $DATABASE_URL)")


def add_serve(commands, usage_error: type[Exception]) -> None:
    serve = commands.add_parser("serve", help="the console server: REST API around the live scan loop")
    _common(serve)
    serve.add_argument("--host", default=None, help="bind address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000; 0 picks a free one)")
    serve.add_argument("--unpaced", action="store_true", default=None, help="run scans as fast as possible")
    serve.add_argument("--fault-injection", action="store_true", default=None, help="accept options.faults")
    serve.add_argument(
        "--default-policy",
        default=None,
        help="the policy of a scan that names none, loaded before /readyz says ready (default ultradp-wide)",
    )
    serve.set_defaults(run=lambda args: _serve(args, usage_error))


def _serve(args: argparse.Namespace, usage_error: type[Exception]) -> int:
    import uvicorn

    from server.app import create_app
    from server.logs import configure_logging
    from ultradp.policies.registry import describe

    settings = _settings(
        args,
        host=args.host,
        port=args.port,
        unpaced=args.unpaced,
        fault_injection=args.fault_injection,
        default_policy=args.default_policy,
    )
    try:
        describe(settings.default_policy)
    except (KeyError, ValueError) as error:
        raise usage_error(f"--default-policy {settings.default_policy}: {str(error).strip(chr(39))}") from None
    os.umask(0o077)  # every file the server and its robot process write is the server's user's alone
    configure_logging()
    app = create_app(settings)
    url = f"http://{settings.host}:{settings.port}"
    print(
        f"UltraDP console on {url} (OpenAPI: {url}/api/v1/openapi.json, 3D view: {url}/api/v1/view/ after "
        f"POST /api/v1/session); data in {settings.data_dir}; tokens of the first start in {settings.tokens_file}",
        flush=True,
    )
    # No X-Forwarded-For: uvicorn would otherwise take any loopback client's claimed address as its own, and the
    # sign-in limiter (keyed by address) and the access log with it.
    uvicorn.run(app, host=settings.host, port=settings.port, log_config=None, access_log=True, proxy_headers=False)
    return 0


def add_tokens(commands, usage_error: type[Exception]) -> None:
    tokens = commands.add_parser("tokens", help="console tokens: create, revoke, list")
    verbs = tokens.add_subparsers(dest="verb", required=True)
    create = verbs.add_parser("create", help="a new token; its secret is printed once")
    _common(create)
    create.add_argument("--role", required=True, help="clinician, operator, rater, integration or admin")
    create.add_argument("--name", default="", help="who or what holds it")
    create.add_argument("--days", type=float, default=90.0, help="lifetime (days)")
    revoke = verbs.add_parser("revoke", help="revoke a token by id (its sessions end)")
    _common(revoke)
    revoke.add_argument("token_id")
    listing = verbs.add_parser("list", help="tokens: id, name, role, expiry, revoked (never secrets)")
    _common(listing)
    for parser in (create, revoke, listing):
        parser.set_defaults(run=lambda args: _tokens(args, usage_error))


def _tokens(args: argparse.Namespace, usage_error: type[Exception]) -> int:
    from server.auth import create_token, list_tokens, revoke_token
    from server.db import Database, aware_utc, migrate, utcnow

    settings = _settings(args)
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    migrate(settings.database_url)
    db = Database(settings.database_url)
    if args.verb == "create":
        try:
            secret, row = create_token(db, args.role, args.name or f"{args.role} token", args.days)
        except ValueError as error:
            raise usage_error(str(error)) from None
        db.audit("token_create", None, None, row.id, token_role=row.role, name=row.name)
        print(f"id {row.id} role {row.role} expires {row.expires_at.isoformat()}", file=sys.stderr)
        print(secret)
    elif args.verb == "revoke":
        if not revoke_token(db, args.token_id):
            raise usage_error(f"no live token {args.token_id!r} (see `ultradp tokens list`)")
        db.audit("token_revoke", None, None, args.token_id)
        print(f"revoked {args.token_id}")
    else:
        for row in list_tokens(db):
            state = "revoked" if row.revoked_at else "expired" if aware_utc(row.expires_at) <= utcnow() else "live"
            print(f"{row.id}  {row.role:<11}  {state:<7}  expires {row.expires_at.isoformat()}  {row.name}")
    logging.shutdown()
    return 0
