"""Blinded expert rating sessions and their summary; the per-policy results."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse

from server import ratings, results
from server.dependencies import PREFIX, RESULT_READERS, WATCHERS, access, caller_of
from server.schemas import RatingScore, RatingSessionCreate

router = APIRouter()


# Blinded rating sessions (:mod:`server.ratings`): a rater sees only their own sessions, under random
# ids, and learns the policies when the session closes.
base = PREFIX + "/ratings/sessions"


@router.post(base, tags=["ratings"], status_code=201, **access("rater"))
def open_rating_session(request: Request, body: RatingSessionCreate) -> JSONResponse:
    """A new session of ``size`` recorded scans drawn at random, balanced across policies."""
    state, caller = request.app.state, caller_of(request)
    session_id = ratings.open_session(state.db, state.settings.recordings_dir, caller.token_id, body.size)
    state.db.audit("rating_session", caller.token_id, caller.role, session_id, opened=True)
    return JSONResponse(
        ratings.document(state.db, session_id, caller.token_id),
        status_code=201,
        headers={"Location": f"{base}/{session_id}"},
    )


@router.get(base, tags=["ratings"], **access("rater"))
def list_rating_sessions(request: Request) -> list[dict[str, Any]]:
    """The caller's sessions, newest first."""
    return ratings.sessions(request.app.state.db, caller_of(request).token_id)


@router.get(base + "/{session_id}", tags=["ratings"], **access("rater"))
def rating_session(request: Request, session_id: str) -> JSONResponse:
    """The session: its replays (random ids, cine addresses, scores); once closed, the scan,
    policy and checkpoint behind each."""
    return JSONResponse(ratings.document(request.app.state.db, session_id, caller_of(request).token_id))


@router.get(
    base + "/{session_id}/items/{item_id}/video",
    tags=["ratings"],
    **access("rater"),
    response_class=Response,
    responses={200: {"content": {"video/mp4": {}}}},
)
def rating_video(request: Request, session_id: str, item_id: str) -> Response:
    """The replay's ultrasound cine (H.264 MP4), with nothing of the scan in its bytes or headers."""
    state = request.app.state
    data = ratings.blinded_video(
        state.db, state.settings.recordings_dir, session_id, item_id, caller_of(request).token_id
    )
    return Response(data, media_type="video/mp4", headers={"Cache-Control": "no-store"})


@router.put(base + "/{session_id}/items/{item_id}", tags=["ratings"], **access("rater"))
def rate(request: Request, session_id: str, item_id: str, body: RatingScore) -> JSONResponse:
    """Score (or re-score) one replay while the session is open."""
    db, rater = request.app.state.db, caller_of(request).token_id
    ratings.score(db, session_id, item_id, rater, body.score, body.comment)
    return JSONResponse(ratings.document(db, session_id, rater))


@router.post(base + "/{session_id}/close", tags=["ratings"], **access("rater"))
def close_rating_session(request: Request, session_id: str) -> JSONResponse:
    """Close the session (every replay scored) and reveal the scan, policy and checkpoint of each."""
    db, caller = request.app.state.db, caller_of(request)
    ratings.close(db, session_id, caller.token_id)
    db.audit("rating_session", caller.token_id, caller.role, session_id, closed=True)
    return JSONResponse(ratings.document(db, session_id, caller.token_id))


@router.get(PREFIX + "/results", tags=["results"], **access(*WATCHERS, "admin"))
def policy_results(request: Request) -> dict[str, Any]:
    """Per policy: finished scans, the judge's successes and failures, the success rate, and
    mean/sd/n of the clear-and-centred fraction, the maximum F_z and the duration."""
    return results.policy_results(request.app.state.db)


@router.get(PREFIX + "/ratings/summary", tags=["ratings"], **access(*RESULT_READERS))
def rating_summary(request: Request) -> dict[str, Any]:
    """Per policy: mean, spread (sample sd) and n of the blinded scores (closed sessions only),
    kept apart from the automatic metrics."""
    return ratings.summary(request.app.state.db)
