"""The clinicians' web console's static files."""

from __future__ import annotations

import pathlib

from fastapi import APIRouter, Response

from server.problems import Problem

WEB = pathlib.Path(__file__).resolve().parents[2] / "web"  # the repository's web/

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

router = APIRouter()


@router.get("/", include_in_schema=False, openapi_extra={"x-roles": ["public"]})
def root() -> Response:
    """The web console."""
    return Response(status_code=307, headers={"Location": "/console/"})


@router.get("/console/{path:path}", include_in_schema=False, openapi_extra={"x-roles": ["public"]})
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
