"""What can be scanned and with what: subjects and policies."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Request
from fastapi.responses import JSONResponse
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from server.db import Database, SubjectRow, utc_text
from server.dependencies import PREFIX, WATCHERS, access, caller_of, json_body, links
from server.problems import Problem
from server.schemas import SUBJECT_ID
from ultradp.policies.registry import LEARNED, POLICIES, checkpoint_path
from ultradp.sim.subject import Subject, load_subject, subject_names

router = APIRouter()


@router.get(PREFIX + "/subjects", tags=["subjects"], **access(*WATCHERS))
def subjects(request: Request) -> dict[str, list[dict]]:
    """The shipped subjects and those created here."""
    with request.app.state.db.session() as s:
        created = [
            {"id": r.id, "source": "created", "created_at": utc_text(r.created_at)}
            for r in s.scalars(select(SubjectRow).order_by(SubjectRow.id))
        ]
    return {"items": [{"id": name, "source": "shipped"} for name in subject_names()] + created}


@router.get(PREFIX + "/subjects/{subject_id}", tags=["subjects"], response_model=Subject, **access(*WATCHERS))
def subject(request: Request, subject_id: Annotated[str, Path(max_length=64, pattern=SUBJECT_ID)]) -> dict[str, Any]:
    """One subject document."""
    with request.app.state.db.session() as s:
        row = s.get(SubjectRow, subject_id)
    if row is not None:
        return row.document
    if subject_id in subject_names():
        return load_subject(subject_id).model_dump(mode="json")
    raise Problem(404, f"no subject {subject_id!r}", "path.subject_id")


@router.post(
    PREFIX + "/subjects",
    tags=["subjects"],
    status_code=201,
    **access("clinician", body={"application/json": {"$ref": "#/components/schemas/Subject"}}),
    responses={
        201: {"model": Subject} | links(GetSubject=("get", "/subjects/{subject_id}", "subject_id")),
        409: {"description": "a subject with this id exists"},
    },
)
def create_subject(request: Request, document: Annotated[Any, Depends(json_body)]) -> JSONResponse:
    """Create a subject from a subject document (docs/subject.md); every field is validated,
    and the rules between fields (the artery inside the neck, a neck that fits the body) too."""
    caller = caller_of(request)
    subject = Subject.from_dict(document, source="subject document")
    db: Database = request.app.state.db
    if subject.id in subject_names():
        raise Problem(409, f"subject {subject.id!r} is a shipped subject", "body.id")
    try:
        with db.session() as s:
            s.add(SubjectRow(id=subject.id, document=subject.model_dump(mode="json"), created_by=caller.token_id))
    except IntegrityError:
        raise Problem(409, f"subject {subject.id!r} exists", "body.id") from None
    db.audit("subject_create", caller.token_id, caller.role, subject.id)
    return JSONResponse(
        subject.model_dump(mode="json"), status_code=201, headers={"Location": f"{PREFIX}/subjects/{subject.id}"}
    )


@router.get(PREFIX + "/policies", tags=["policies"], **access(*WATCHERS))
def policies(request: Request) -> dict[str, Any]:
    """The registered policies; learned ones with whether their checkpoint is shipped."""
    items = []
    for name in POLICIES:
        item: dict[str, Any] = {"name": name, "kind": "learned" if name in LEARNED else "scripted"}
        if name in LEARNED:
            item["available"] = checkpoint_path(name).is_file()
        items.append(item)
    return {"default": request.app.state.settings.default_policy, "items": items}
