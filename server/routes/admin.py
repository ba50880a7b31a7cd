"""Administration: the safety limits (tighten, restore the defaults) and the audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from sqlalchemy import select

from server.db import AuditRow, utc_text
from server.dependencies import PREFIX, access, caller_of
from server.manager import current_limits
from server.schemas import SafetyChanges
from ultradp.control.safety import SafetyLimits

router = APIRouter()


@router.get(PREFIX + "/safety", tags=["safety"], response_model=SafetyLimits, **access("admin"))
def get_safety(request: Request) -> SafetyLimits:
    """The safety limits in force (docs/control.md's defaults, possibly tightened)."""
    return current_limits(request.app.state.db)


@router.put(
    PREFIX + "/safety",
    tags=["safety"],
    response_model=SafetyLimits,
    **access("admin"),
    responses={409: {"description": "a scan is queued or running"}},
)
def put_safety(request: Request, body: SafetyChanges) -> SafetyLimits:
    """Tighten limits (only tightening; only while no scan is queued or running)."""
    caller, db, manager = caller_of(request), request.app.state.db, request.app.state.manager
    changes = body.model_dump(exclude_unset=True)
    with manager.between_scans():
        current = current_limits(db)
        try:
            new = current.tightened(changes)
        except Exception as error:
            error.field_prefix = "body"
            raise
        db.put_setting("safety", new.model_dump(mode="json"))
    db.audit("safety_change", caller.token_id, caller.role, detail_changes=changes)
    return new


@router.post(
    PREFIX + "/safety/defaults",
    tags=["safety"],
    response_model=SafetyLimits,
    **access("admin"),
    responses={409: {"description": "a scan is queued or running"}},
)
def restore_safety_defaults(request: Request) -> SafetyLimits:
    """Restore docs/control.md's default limits (only while no scan is queued or running);
    the limits it replaces go into the audit entry."""
    caller, db, manager = caller_of(request), request.app.state.db, request.app.state.manager
    with manager.between_scans():
        replaced = db.get_setting("safety")  # as stored: it may no longer validate
        db.put_setting("safety", {})
    db.audit("safety_defaults", caller.token_id, caller.role, replaced=replaced)
    return SafetyLimits()


@router.get(PREFIX + "/audit", tags=["audit"], **access("admin"))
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
