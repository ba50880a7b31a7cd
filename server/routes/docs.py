"""The OpenAPI document."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from server import problems
from server.auth import COOKIE
from server.dependencies import ALL, PREFIX, access

router = APIRouter()


@router.get(PREFIX + "/openapi.json", tags=["docs"], include_in_schema=False, **access(*ALL))
def openapi(request: Request) -> dict[str, Any]:
    """The OpenAPI document: each operation's admitted roles under ``x-roles``, its security
    schemes and the problem documents it may answer (:func:`server.problems.document_errors`)."""
    schema = request.app.openapi()  # built once and kept by FastAPI; completed once
    if "securitySchemes" not in schema.get("components", {}):
        problems.document_errors(schema, COOKIE)
    return schema
