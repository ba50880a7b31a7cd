"""The scans' queries, apart from the routes: a page of the scan list, the Idempotency-Key
claims of ``POST /scans``, and the subject documents the console stores. The routes turn what
these return into answers; nothing here knows about HTTP."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta
from typing import Any, Literal

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError

from server.db import Database, IdempotencyRow, ScanRow, SubjectRow, aware_utc, utcnow

IDEMPOTENCY_HOURS = 24  # how long a key answers with its scan
IN_FLIGHT_LIMIT = timedelta(seconds=60)  # a claim older than this with no scan was abandoned


def scans_page(db: Database, limit: int, before_seq: int | None = None, state: str | None = None,
               subject: str | None = None, policy: str | None = None) -> tuple[list[ScanRow], int | None]:  # fmt: skip
    """Up to ``limit`` scans, newest first, older than ``before_seq`` and matching the filters;
    and the ``seq`` to page on from (None on the last page)."""
    query = select(ScanRow).order_by(ScanRow.seq.desc()).limit(limit + 1)
    if before_seq is not None:
        query = query.where(ScanRow.seq < before_seq)
    for column, value in ((ScanRow.state, state), (ScanRow.subject_id, subject), (ScanRow.policy, policy)):
        if value is not None:
            query = query.where(column == value)
    with db.session() as s:
        rows = list(s.scalars(query))
    return rows[:limit], rows[limit - 1].seq if len(rows) > limit else None


@dataclass(frozen=True)
class Claim:
    """What claiming an Idempotency-Key found: ``new`` (now claimed, in flight), ``replay`` (the
    key's scan, ``scan``), ``in_flight`` (another request holds it) or ``reused`` (with another body)."""

    outcome: Literal["new", "replay", "in_flight", "reused"]
    scan: ScanRow | None = None


def claim_idempotency_key(db: Database, caller: str, key: str, body_hash: str) -> Claim:
    """Claim ``key`` for ``caller``'s request with this body; an expired key, or one claimed by a
    request that died before it queued its scan, is claimed afresh."""
    now = utcnow()
    try:
        with db.session() as s:
            row = s.get(IdempotencyRow, (caller, key))
            abandoned = row is not None and row.in_flight and aware_utc(row.created_at) < now - IN_FLIGHT_LIMIT
            if row is not None and (aware_utc(row.created_at) < now - timedelta(hours=IDEMPOTENCY_HOURS) or abandoned):
                s.delete(row)
                s.flush()
                row = None
            if row is None:
                s.add(IdempotencyRow(caller=caller, key=key, body_hash=body_hash))
                return Claim("new")
    except IntegrityError:  # a concurrent request claimed it between our read and our write
        return Claim("in_flight")
    if row.body_hash != body_hash:
        return Claim("reused")
    if row.in_flight:
        return Claim("in_flight")
    with db.session() as s:
        return Claim("replay", s.scalars(select(ScanRow).where(ScanRow.id == row.scan_id)).one())


def release_idempotency_key(db: Database, caller: str, key: str) -> None:
    """Forget a claim whose request was refused: a rejected request leaves no key behind."""
    with db.session() as s:
        s.execute(delete(IdempotencyRow).where(IdempotencyRow.caller == caller, IdempotencyRow.key == key))


def stored_subject(db: Database, subject_id: str) -> dict[str, Any] | None:
    """The subject document the console stores under ``subject_id``, or None."""
    with db.session() as s:
        row = s.get(SubjectRow, subject_id)
    return row.document if row is not None else None
