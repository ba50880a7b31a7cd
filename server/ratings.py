"""Blinded expert rating, as the paper's sonographers scored scan videos without knowing the policy.

A rater opens a session: the server draws recorded scans at random, balanced across policies,
shuffles them and gives each a random id (uuid4: nothing in it derives from the scan). Until the
session closes, everything the rater's routes send (the session document, the cine MP4, headers,
URLs) carries only those ids; the scan, its policy and checkpoint stay in the database. The
rater scores each replay 0–10; closing the session (every replay scored) reveals the scan,
policy and checkpoint behind each id. :func:`summary` aggregates the scores of closed sessions
per policy, apart from the automatic metrics.
"""

from __future__ import annotations

import random
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from sqlalchemy import select

from server.db import Database, RatingItemRow, RatingSessionRow, ScanRow, utc_text, utcnow
from server.manager import TERMINAL, Conflict, NotFound
from server.replays import FRAME_RATE_HZ, cine_mp4, recording
from server.stats import describe

PREFIX = "/api/v1/ratings/sessions"
SCORE_RANGE = (0, 10)
_draw = random.SystemRandom()


def draw(scans: Iterable[tuple[str, str]], size: int) -> list[str]:
    """``size`` scan ids (at most) from ``(scan id, policy)`` pairs, balanced across policies:
    round-robin over the policies in random order, each policy's scans in random order; the
    result shuffled."""
    by_policy: dict[str, list[str]] = {}
    for scan_id, policy in scans:
        by_policy.setdefault(policy, []).append(scan_id)
    queues = [_draw.sample(ids, len(ids)) for ids in _draw.sample(list(by_policy.values()), len(by_policy))]
    chosen: list[str] = []
    while len(chosen) < size and any(queues):
        for queue in queues:
            if queue and len(chosen) < size:
                chosen.append(queue.pop())
    _draw.shuffle(chosen)
    return chosen


def open_session(db: Database, recordings: Path, rater: str, size: int) -> str:
    """A new session of up to ``size`` finished, recorded scans for ``rater`` (a token id); its id.
    :class:`Conflict` (``size``) when no recorded scan exists."""
    with db.session() as s:
        rows = s.scalars(select(ScanRow).where(ScanRow.state.in_(TERMINAL), ScanRow.recording.is_not(None))).all()
    playable = {r.id: r for r in rows if _has_recording(r, recordings)}
    chosen = draw(((r.id, r.policy) for r in playable.values()), size)
    if not chosen:
        raise Conflict("there is no recorded scan to rate yet", "size")
    session_id = str(uuid.uuid4())
    with db.session() as s:
        s.add(RatingSessionRow(id=session_id, rater=rater))
        for position, scan_id in enumerate(chosen):
            row = playable[scan_id]
            s.add(
                RatingItemRow(
                    id=str(uuid.uuid4()),
                    session_id=session_id,
                    position=position,
                    scan_id=row.id,
                    policy=row.policy,
                    checkpoint_hash=row.checkpoint_hash,
                )
            )
    return session_id


def _has_recording(row: ScanRow, recordings: Path) -> bool:
    try:
        recording(row, recordings)
    except (NotFound, Conflict, ValueError, FileNotFoundError):
        return False
    return True


def _session(s, session_id: str, rater: str) -> RatingSessionRow:
    """The rater's own session; any other id (another rater's included) is :class:`NotFound`."""
    row = s.get(RatingSessionRow, session_id[:36])
    if row is None or row.rater != rater:
        raise NotFound(f"no rating session {session_id[:64]!r}", "session_id")
    return row


def _items(s, session_id: str) -> list[RatingItemRow]:
    query = select(RatingItemRow).where(RatingItemRow.session_id == session_id).order_by(RatingItemRow.position)
    return list(s.scalars(query))


def _item(s, session: RatingSessionRow, item_id: str) -> RatingItemRow:
    row = s.get(RatingItemRow, item_id[:36])
    if row is None or row.session_id != session.id:
        raise NotFound(f"no replay {item_id[:64]!r} in this session", "item_id")
    return row


def document(db: Database, session_id: str, rater: str) -> dict[str, Any]:
    """The session as the rater sees it: random ids, the cine's address and each score; once
    closed, also the scan, policy and checkpoint behind each replay."""
    with db.session() as s:
        session = _session(s, session_id, rater)
        items = _items(s, session.id)
    closed = session.closed_at is not None
    out_items = []
    for item in items:
        entry = {
            "id": item.id,
            "position": item.position,
            "video": f"{PREFIX}/{session.id}/items/{item.id}/video",
            "score": item.score,
            "comment": item.comment,
        }
        if closed:
            entry["revealed"] = {
                "scan_id": item.scan_id,
                "policy": item.policy,
                "checkpoint_hash": item.checkpoint_hash,
            }
        out_items.append(entry)
    return {
        "id": session.id,
        "state": "closed" if closed else "open",
        "created_at": utc_text(session.created_at),
        "closed_at": utc_text(session.closed_at) if closed else None,
        "score_range": list(SCORE_RANGE),
        "frame_rate_hz": FRAME_RATE_HZ,
        "items": out_items,
    }


def sessions(db: Database, rater: str) -> list[dict[str, Any]]:
    """The rater's sessions, newest first: id, state, how many replays and how many scored."""
    with db.session() as s:
        rows = s.scalars(
            select(RatingSessionRow).where(RatingSessionRow.rater == rater).order_by(RatingSessionRow.created_at.desc())
        ).all()
        out = []
        for row in rows:
            items = _items(s, row.id)
            out.append(
                {
                    "id": row.id,
                    "state": "closed" if row.closed_at else "open",
                    "items": len(items),
                    "scored": sum(i.score is not None for i in items),
                    "created_at": utc_text(row.created_at),
                }
            )
    return out


def score(db: Database, session_id: str, item_id: str, rater: str, value: int, comment: str | None) -> None:
    """Record (or change) a replay's score while its session is open."""
    with db.session() as s:
        session = _session(s, session_id, rater)
        if session.closed_at is not None:
            raise Conflict("the session is closed; its scores are final", "session_id")
        item = _item(s, session, item_id)
        item.score, item.comment, item.scored_at = value, comment, utcnow()


def close(db: Database, session_id: str, rater: str) -> None:
    """Close the session (every replay scored, else :class:`Conflict` naming the first unscored)."""
    with db.session() as s:
        session = _session(s, session_id, rater)
        if session.closed_at is not None:
            raise Conflict("the session is already closed", "session_id")
        for item in _items(s, session.id):
            if item.score is None:
                raise Conflict(
                    f"replay {item.position + 1} ({item.id}) has no score yet", f"items[{item.position}].score"
                )
        session.closed_at = utcnow()


def blinded_video(db: Database, recordings: Path, session_id: str, item_id: str, rater: str) -> bytes:
    """The replay's ultrasound cine (H.264 MP4, :func:`server.replays.cine_mp4`), whose file
    carries no metadata of the scan (no title, name or id; the route adds no file name, ETag or
    date)."""
    with db.session() as s:
        session = _session(s, session_id, rater)
        item = _item(s, session, item_id)
        scan = s.scalars(select(ScanRow).where(ScanRow.id == item.scan_id)).one()
    return cine_mp4(recording(scan, recordings)).read_bytes()


def summary(db: Database) -> dict[str, Any]:
    """Per policy: mean, spread (sample sd) and n of the scores from closed sessions."""
    with db.session() as s:
        query = (
            select(RatingItemRow.policy, RatingItemRow.score)
            .join(RatingSessionRow, RatingSessionRow.id == RatingItemRow.session_id)
            .where(RatingSessionRow.closed_at.is_not(None))
        )
        rows = s.execute(query).all()
    by_policy: dict[str, list[int]] = {}
    for policy, value in rows:
        by_policy.setdefault(policy, []).append(value)
    return {
        "source": "blinded expert ratings of the ultrasound cine (closed sessions only)",
        "score_range": list(SCORE_RANGE),
        "policies": {policy: describe(values) for policy, values in sorted(by_policy.items())},
    }
